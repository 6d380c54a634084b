//! The typed error of the fringe decoder.

use std::fmt;

/// Everything that can go wrong while decoding fringe images. Each message names the
/// quantity that is wrong and what was expected, so that a researcher can fix the input.
#[derive(Clone, Debug, PartialEq)]
pub enum DecodeError {
    /// The calibration cannot be used (zero size, non-finite intrinsics, no fringe set...).
    BadCalibration(String),
    /// A configuration value is out of its documented range.
    BadConfig(String),
    /// The number of images handed to a window does not match the pattern count.
    ImageCount { expected: usize, got: usize },
    /// One image does not have width x height samples.
    ImageSize { index: usize, expected: usize, got: usize },
    /// A raster handed to a kernel does not have width x height samples.
    RasterSize { what: &'static str, expected: usize, got: usize },
    /// A set has fewer than three phase steps.
    TooFewSteps { set: usize, steps: usize },
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DecodeError::BadCalibration(m) => write!(f, "unusable calibration: {m}"),
            DecodeError::BadConfig(m) => write!(f, "bad decoder configuration: {m}"),
            DecodeError::ImageCount { expected, got } => {
                write!(f, "a 3-D frame needs {expected} camera images (one per pattern of the calibration), got {got}")
            }
            DecodeError::ImageSize { index, expected, got } => write!(
                f,
                "camera image {index} of the window has {got} samples, the calibration's camera size gives {expected}"
            ),
            DecodeError::RasterSize { what, expected, got } => {
                write!(f, "{what} has {got} samples, expected width x height = {expected}")
            }
            DecodeError::TooFewSteps { set, steps } => {
                write!(f, "fringe set {set} has {steps} phase steps; N-step phase shifting needs at least 3")
            }
        }
    }
}

impl std::error::Error for DecodeError {}

/// Checks that a raster has `width * height` samples.
pub(crate) fn check_len(what: &'static str, got: usize, width: usize, height: usize) -> Result<(), DecodeError> {
    let expected = width * height;
    if got != expected {
        return Err(DecodeError::RasterSize { what, expected, got });
    }
    Ok(())
}
