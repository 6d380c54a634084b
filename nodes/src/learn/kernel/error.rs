//! The error type shared by every kernel of the `learn` stage.

use std::fmt;

/// Everything that can go wrong in the learning kernels. Each variant carries enough
/// context for a researcher to see which input was wrong and why.
#[derive(Debug, Clone, PartialEq)]
pub enum LearnError {
    /// A buffer's length does not match the shape that was declared for it.
    Shape {
        /// What was being checked.
        what: String,
        /// The expected size.
        expected: usize,
        /// The size that was given.
        got: usize,
    },
    /// An input contained NaN or infinity.
    NonFinite {
        /// Which input.
        what: String,
    },
    /// A parameter is outside its valid range.
    Parameter {
        /// Which parameter, and why it is invalid.
        message: String,
    },
    /// The data are degenerate for the requested operation (for example all frames identical).
    Degenerate {
        /// What is degenerate.
        message: String,
    },
    /// Inputs that do not fit together (e.g. a base mesh of another topology than the model).
    Input {
        /// What does not fit.
        message: String,
    },
    /// A numerical factorisation or iteration failed.
    Numerical {
        /// What failed.
        message: String,
    },
}

impl fmt::Display for LearnError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LearnError::Shape { what, expected, got } => {
                write!(f, "shape mismatch in {what}: expected {expected}, got {got}")
            }
            LearnError::NonFinite { what } => {
                write!(f, "{what} contains NaN or infinite values")
            }
            LearnError::Parameter { message } => write!(f, "invalid parameter: {message}"),
            LearnError::Degenerate { message } => write!(f, "degenerate input: {message}"),
            LearnError::Input { message } => write!(f, "{message}"),
            LearnError::Numerical { message } => write!(f, "numerical failure: {message}"),
        }
    }
}

impl std::error::Error for LearnError {}

/// Shorthand result type of this stage.
pub type Result<T> = std::result::Result<T, LearnError>;

pub(crate) fn param(message: impl Into<String>) -> LearnError {
    LearnError::Parameter { message: message.into() }
}

pub(crate) fn input(message: impl Into<String>) -> LearnError {
    LearnError::Input { message: message.into() }
}

pub(crate) fn degenerate(message: impl Into<String>) -> LearnError {
    LearnError::Degenerate { message: message.into() }
}

pub(crate) fn numerical(message: impl Into<String>) -> LearnError {
    LearnError::Numerical { message: message.into() }
}

pub(crate) fn check_finite(what: &str, data: &[f64]) -> Result<()> {
    if data.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(LearnError::NonFinite { what: what.into() })
    }
}

pub(crate) fn check_mat_finite(what: &str, m: faer::MatRef<'_, f64>) -> Result<()> {
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            if !m[(i, j)].is_finite() {
                return Err(LearnError::NonFinite { what: what.into() });
            }
        }
    }
    Ok(())
}
