//! The capture folder of SPEC §4: what a scanner writes and `load.capture` reads.
//!
//! ```text
//! capture/
//!   calibration.toml
//!   <subject>/img_00000.png ...   camera images in capture order, 8- or 16-bit grey
//!   <subject>/texture_00000.png   optional colour images, one per 3-D frame
//!   <subject>/landmarks.csv       optional: name,u,v (clicked on frame 0)
//! ```
//!
//! Conventions fixed here: stored image values are the camera counts themselves,
//! 0..=2^bit_depth - 1, unscaled (a 12-bit image in a 16-bit PNG has values up to 4095).
//! `save_capture` writes 16-bit PNGs when bit_depth > 8 and 8-bit PNGs otherwise;
//! `load_capture` accepts 8-bit PNGs only when bit_depth <= 8. Textures are 8-bit RGB
//! PNGs (grey or RGBA textures are converted to RGB on load). Subjects are the
//! sub-folders of the capture folder, in name order.

mod calib;

use crate::rig::Rig;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{DynamicImage, ImageBuffer, Luma, Rgb};
use std::path::{Path, PathBuf};

pub use calib::{parse_calibration, write_calibration};

/// A camera image: `width * height` values, row-major, of which `bit_depth` bits are
/// meaningful.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image16 {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Meaningful bits: values run 0..=2^bit_depth - 1.
    pub bit_depth: u32,
    /// Row-major values.
    pub data: Vec<u16>,
}

/// An 8-bit RGB colour image, row-major, channels interleaved.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `3 * width * height` bytes, R G B per pixel.
    pub data: Vec<u8>,
}

/// One subject's recording.
#[derive(Clone, Debug, PartialEq)]
pub struct SubjectCapture {
    /// Folder name of the subject.
    pub name: String,
    /// Camera images in capture order.
    pub images: Vec<Image16>,
    /// Colour images, one per 3-D frame (may be empty).
    pub textures: Vec<RgbImage>,
    /// Clicked feature points on frame 0: (name, u, v) in camera pixels.
    pub landmarks: Vec<(String, f64, f64)>,
}

/// A whole capture folder.
#[derive(Clone, Debug, PartialEq)]
pub struct Capture {
    /// The calibration.
    pub rig: Rig,
    /// The subjects, in name order.
    pub subjects: Vec<SubjectCapture>,
}

/// Errors of reading or writing a capture folder. Each names the file concerned.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// calibration.toml is absent.
    #[error("{}: missing calibration file", .0.display())]
    MissingCalibration(PathBuf),
    /// calibration.toml is not valid TOML.
    #[error("{}: not valid TOML: {message}", .path.display())]
    CalibrationSyntax { path: PathBuf, message: String },
    /// A calibration field is missing or has a bad value.
    #[error("{}: field `{field}`: {message}", .path.display())]
    BadField { path: PathBuf, field: String, message: String },
    /// The capture folder has no subject sub-folder.
    #[error("{}: no subject folders in the capture", .0.display())]
    NoSubjects(PathBuf),
    /// A subject folder has no camera images.
    #[error("{}: no camera images (img_00000.png ...)", .0.display())]
    NoImages(PathBuf),
    /// An image is absent from the numbering (the path is the missing file).
    #[error("{}: missing image (the images must be numbered without gaps from 00000)", .0.display())]
    MissingImage(PathBuf),
    /// The number of images is not a whole number of pattern blocks.
    #[error("{}: {count} images is not a whole number of pattern blocks of {per_block}", .path.display())]
    IncompleteBlock { path: PathBuf, count: usize, per_block: usize },
    /// An image does not have the camera's size.
    #[error("{}: image is {found_w}x{found_h}, the camera is {want_w}x{want_h}", .path.display())]
    WrongSize { path: PathBuf, found_w: u32, found_h: u32, want_w: u32, want_h: u32 },
    /// An image's bit depth or values do not fit the calibration's bit_depth.
    #[error("{}: {message}", .path.display())]
    WrongBitDepth { path: PathBuf, message: String },
    /// A PNG could not be read or is of an unusable kind.
    #[error("{}: cannot read image: {message}", .path.display())]
    BadImage { path: PathBuf, message: String },
    /// landmarks.csv names a point that is not a known feature point.
    #[error("{}: unknown landmark name `{name}`", .path.display())]
    UnknownLandmark { path: PathBuf, name: String },
    /// landmarks.csv is malformed.
    #[error("{}: line {line}: {message}", .path.display())]
    BadLandmarks { path: PathBuf, line: usize, message: String },
    /// The capture to be saved is inconsistent.
    #[error("{}: cannot save: {message}", .path.display())]
    Invalid { path: PathBuf, message: String },
    /// Decoding the capture would need more memory than allowed (estimated from the
    /// PNG headers before any image is decoded).
    #[error("{}", faceflow_engine::table::too_large(.path, "the capture", *.need, *.limit))]
    TooLarge { path: PathBuf, need: u64, limit: u64 },
    /// A file-system error.
    #[error("{}: {message}", .path.display())]
    Io { path: PathBuf, message: String },
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> CaptureError {
    CaptureError::Io { path: path.to_path_buf(), message: e.to_string() }
}

/// Name of camera image i.
pub fn image_file_name(i: usize) -> String {
    format!("img_{i:05}.png")
}

/// Name of texture image i.
pub fn texture_file_name(i: usize) -> String {
    format!("texture_{i:05}.png")
}

/// Writes a capture folder. `dir` must be absent or empty (nothing is overwritten, so
/// stale images of an earlier capture cannot mix into this one). The capture is checked
/// first with the same rules `load_capture` applies.
pub fn save_capture(dir: &Path, cap: &Capture) -> Result<(), CaptureError> {
    let invalid = |path: &Path, message: String| CaptureError::Invalid { path: path.to_path_buf(), message };
    if dir.exists() {
        let mut it = std::fs::read_dir(dir).map_err(|e| io_err(dir, e))?;
        if it.next().is_some() {
            return Err(invalid(dir, "the folder exists and is not empty".into()));
        }
    }
    let rig = &cap.rig;
    let toml_text = write_calibration(rig);
    // The calibration must read back as the same rig.
    let back = parse_calibration(&toml_text, &dir.join("calibration.toml"))?;
    if &back != rig {
        return Err(invalid(dir, "the calibration does not survive a TOML round trip".into()));
    }
    if cap.subjects.is_empty() {
        return Err(CaptureError::NoSubjects(dir.to_path_buf()));
    }
    let per_block = rig.patterns_per_block();
    let max = max_value(rig.bit_depth);
    for s in &cap.subjects {
        let ok_name = !s.name.is_empty() && s.name != "." && s.name != ".." && !s.name.contains(['/', '\\', '\0']);
        if !ok_name {
            return Err(invalid(dir, format!("subject name `{}` is not a folder name", s.name)));
        }
        let sdir = dir.join(&s.name);
        if s.images.is_empty() {
            return Err(CaptureError::NoImages(sdir));
        }
        if s.images.len() % per_block != 0 {
            return Err(CaptureError::IncompleteBlock { path: sdir, count: s.images.len(), per_block });
        }
        for (i, im) in s.images.iter().enumerate() {
            let p = sdir.join(image_file_name(i));
            if im.width != rig.camera.width || im.height != rig.camera.height {
                return Err(CaptureError::WrongSize {
                    path: p,
                    found_w: im.width,
                    found_h: im.height,
                    want_w: rig.camera.width,
                    want_h: rig.camera.height,
                });
            }
            if im.data.len() != im.width as usize * im.height as usize {
                return Err(invalid(&p, format!("{} values for {}x{}", im.data.len(), im.width, im.height)));
            }
            if let Some(v) = im.data.iter().find(|&&v| v > max) {
                return Err(CaptureError::WrongBitDepth {
                    path: p,
                    message: format!("value {v} exceeds 2^{} - 1 = {max}", rig.bit_depth),
                });
            }
        }
        for (i, t) in s.textures.iter().enumerate() {
            if t.data.len() != 3 * t.width as usize * t.height as usize || t.width == 0 || t.height == 0 {
                return Err(invalid(&sdir.join(texture_file_name(i)), "texture data does not match its size".into()));
            }
        }
        for (name, u, v) in &s.landmarks {
            if name.is_empty() || name.contains([',', '\n', '\r', '"']) || name != name.trim() {
                return Err(invalid(&sdir.join("landmarks.csv"), format!("landmark name `{name}` cannot be stored")));
            }
            if !u.is_finite() || !v.is_finite() {
                return Err(invalid(&sdir.join("landmarks.csv"), format!("landmark `{name}` is not finite")));
            }
        }
    }
    std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    let cpath = dir.join("calibration.toml");
    std::fs::write(&cpath, toml_text).map_err(|e| io_err(&cpath, e))?;
    for s in &cap.subjects {
        let sdir = dir.join(&s.name);
        std::fs::create_dir_all(&sdir).map_err(|e| io_err(&sdir, e))?;
        for (i, im) in s.images.iter().enumerate() {
            let p = sdir.join(image_file_name(i));
            let dynimg = if rig.bit_depth <= 8 {
                let buf: ImageBuffer<Luma<u8>, Vec<u8>> =
                    ImageBuffer::from_raw(im.width, im.height, im.data.iter().map(|&v| v as u8).collect())
                        .ok_or_else(|| invalid(&p, "bad image buffer".into()))?;
                DynamicImage::ImageLuma8(buf)
            } else {
                let buf: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(im.width, im.height, im.data.clone())
                    .ok_or_else(|| invalid(&p, "bad image buffer".into()))?;
                DynamicImage::ImageLuma16(buf)
            };
            write_png(&p, &dynimg)?;
        }
        for (i, t) in s.textures.iter().enumerate() {
            let p = sdir.join(texture_file_name(i));
            let buf: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::from_raw(t.width, t.height, t.data.clone())
                .ok_or_else(|| invalid(&p, "bad texture buffer".into()))?;
            write_png(&p, &DynamicImage::ImageRgb8(buf))?;
        }
        if !s.landmarks.is_empty() {
            let p = sdir.join("landmarks.csv");
            let mut text = String::from("name,u,v\n");
            for (name, u, v) in &s.landmarks {
                // Rust's Display of f64 is the shortest string that parses back to the
                // same value, so the round trip is exact.
                text.push_str(&format!("{name},{u},{v}\n"));
            }
            std::fs::write(&p, text).map_err(|e| io_err(&p, e))?;
        }
    }
    Ok(())
}

fn write_png(path: &Path, img: &DynamicImage) -> Result<(), CaptureError> {
    let file = std::fs::File::create(path).map_err(|e| io_err(path, e))?;
    let w = std::io::BufWriter::new(file);
    let enc = PngEncoder::new_with_quality(w, CompressionType::Default, FilterType::Adaptive);
    img.write_with_encoder(enc).map_err(|e| io_err(path, e))
}

fn max_value(bit_depth: u32) -> u16 {
    ((1u32 << bit_depth.min(16)) - 1) as u16
}

/// Reads a capture folder, checking it against SPEC §4. `known_landmark_names`, when
/// given, is the list of feature-point names landmarks.csv may use.
pub fn load_capture(dir: &Path, known_landmark_names: Option<&[&str]>) -> Result<Capture, CaptureError> {
    let cpath = dir.join("calibration.toml");
    if !cpath.is_file() {
        return Err(CaptureError::MissingCalibration(cpath));
    }
    let text = std::fs::read_to_string(&cpath).map_err(|e| io_err(&cpath, e))?;
    let rig = parse_calibration(&text, &cpath)?;
    let mut names: Vec<String> = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| io_err(dir, e))? {
        let entry = entry.map_err(|e| io_err(dir, e))?;
        if entry.file_type().map_err(|e| io_err(&entry.path(), e))?.is_dir() {
            match entry.file_name().into_string() {
                Ok(n) if !n.starts_with('.') => names.push(n),
                Ok(_) => {}
                Err(n) => {
                    return Err(CaptureError::Invalid {
                        path: dir.join(n),
                        message: "subject folder name is not UTF-8".into(),
                    })
                }
            }
        }
    }
    names.sort();
    if names.is_empty() {
        return Err(CaptureError::NoSubjects(dir.to_path_buf()));
    }
    check_memory(dir, &names)?;
    let subjects = names
        .into_iter()
        .map(|name| load_subject(dir, name, &rig, known_landmark_names))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Capture { rig, subjects })
}

/// Refuses a capture whose images and textures, as their PNG headers give their sizes,
/// would need more memory than `input_memory_limit` (each camera value is held twice,
/// as decoded and in the capture table; each texture likewise). Headers that cannot be
/// read are left for the loader to report in order.
fn check_memory(dir: &Path, names: &[String]) -> Result<(), CaptureError> {
    let limit = faceflow_engine::table::input_memory_limit();
    let mut need = 0u64;
    for name in names {
        let sdir = dir.join(name);
        for (prefix, bytes_per_pixel) in [("img_", 4u64), ("texture_", 6)] {
            for n in numbered_files(&sdir, prefix)? {
                let p = sdir.join(format!("{prefix}{n:05}.png"));
                if let Ok((w, h)) = png_size(&p) {
                    need = need.saturating_add(u64::from(w) * u64::from(h) * bytes_per_pixel);
                }
            }
        }
    }
    if need > limit {
        return Err(CaptureError::TooLarge { path: dir.to_path_buf(), need, limit });
    }
    Ok(())
}

/// Width and height from a PNG's header, without decoding it.
fn png_size(p: &Path) -> Result<(u32, u32), CaptureError> {
    let mut reader = image::ImageReader::open(p).map_err(|e| io_err(p, e))?;
    reader.set_format(image::ImageFormat::Png);
    reader.into_dimensions().map_err(|e| CaptureError::BadImage { path: p.to_path_buf(), message: e.to_string() })
}

/// Numbers n of files `<prefix>n.png` in a folder, sorted, with the largest seen.
fn numbered_files(sdir: &Path, prefix: &str) -> Result<Vec<usize>, CaptureError> {
    let mut nums = Vec::new();
    for entry in std::fs::read_dir(sdir).map_err(|e| io_err(sdir, e))? {
        let entry = entry.map_err(|e| io_err(sdir, e))?;
        let Ok(name) = entry.file_name().into_string() else {
            continue;
        };
        let Some(rest) = name.strip_prefix(prefix).and_then(|r| r.strip_suffix(".png")) else {
            continue;
        };
        if rest.len() >= 5 && rest.bytes().all(|b| b.is_ascii_digit()) {
            if let Ok(n) = rest.parse::<usize>() {
                nums.push(n);
            }
        }
    }
    nums.sort_unstable();
    nums.dedup();
    Ok(nums)
}

/// The first number missing from 0..=max, if any.
fn first_gap(nums: &[usize]) -> Option<usize> {
    nums.iter().enumerate().find(|(i, &n)| *i != n).map(|(i, _)| i)
}

fn load_subject(dir: &Path, name: String, rig: &Rig, known: Option<&[&str]>) -> Result<SubjectCapture, CaptureError> {
    let sdir = dir.join(&name);
    let nums = numbered_files(&sdir, "img_")?;
    if nums.is_empty() {
        return Err(CaptureError::NoImages(sdir));
    }
    if let Some(g) = first_gap(&nums) {
        return Err(CaptureError::MissingImage(sdir.join(image_file_name(g))));
    }
    let per_block = rig.patterns_per_block();
    if nums.len() % per_block != 0 {
        return Err(CaptureError::IncompleteBlock { path: sdir, count: nums.len(), per_block });
    }
    let max = max_value(rig.bit_depth);
    let mut images = Vec::with_capacity(nums.len());
    for i in 0..nums.len() {
        let p = sdir.join(image_file_name(i));
        // The size from the header first: a wrong or absurd size is refused before
        // anything is decoded.
        let (w, h) = png_size(&p)?;
        if (w, h) != (rig.camera.width, rig.camera.height) {
            return Err(CaptureError::WrongSize {
                path: p,
                found_w: w,
                found_h: h,
                want_w: rig.camera.width,
                want_h: rig.camera.height,
            });
        }
        let img = read_png(&p)?;
        let data: Vec<u16> = match img {
            DynamicImage::ImageLuma16(b) => b.into_raw(),
            DynamicImage::ImageLuma8(b) => {
                if rig.bit_depth > 8 {
                    return Err(CaptureError::WrongBitDepth {
                        path: p,
                        message: format!("8-bit PNG, but the calibration's bit_depth is {}", rig.bit_depth),
                    });
                }
                b.into_raw().into_iter().map(u16::from).collect()
            }
            other => {
                return Err(CaptureError::BadImage {
                    path: p,
                    message: format!("{:?} image; camera images must be 8- or 16-bit greyscale", other.color()),
                })
            }
        };
        if let Some(v) = data.iter().find(|&&v| v > max) {
            return Err(CaptureError::WrongBitDepth {
                path: p,
                message: format!("value {v} exceeds 2^{} - 1 = {max} (bit_depth {})", rig.bit_depth, rig.bit_depth),
            });
        }
        images.push(Image16 { width: w, height: h, bit_depth: rig.bit_depth, data });
    }
    let tnums = numbered_files(&sdir, "texture_")?;
    if let Some(g) = first_gap(&tnums) {
        return Err(CaptureError::MissingImage(sdir.join(texture_file_name(g))));
    }
    let mut textures = Vec::with_capacity(tnums.len());
    for i in 0..tnums.len() {
        let p = sdir.join(texture_file_name(i));
        let img = read_png(&p)?;
        let rgb = img.to_rgb8();
        textures.push(RgbImage { width: rgb.width(), height: rgb.height(), data: rgb.into_raw() });
    }
    let lpath = sdir.join("landmarks.csv");
    let landmarks = if lpath.is_file() {
        let text = std::fs::read_to_string(&lpath).map_err(|e| io_err(&lpath, e))?;
        parse_landmarks(&text, &lpath, known)?
    } else {
        Vec::new()
    };
    Ok(SubjectCapture { name, images, textures, landmarks })
}

fn read_png(p: &Path) -> Result<DynamicImage, CaptureError> {
    let reader = image::ImageReader::open(p).map_err(|e| io_err(p, e))?;
    let mut reader = reader;
    reader.set_format(image::ImageFormat::Png);
    reader.decode().map_err(|e| CaptureError::BadImage { path: p.to_path_buf(), message: e.to_string() })
}

/// Parses landmarks.csv: a `name,u,v` header, then one `name,u,v` row per point.
pub fn parse_landmarks(
    text: &str,
    path: &Path,
    known: Option<&[&str]>,
) -> Result<Vec<(String, f64, f64)>, CaptureError> {
    let bad = |line: usize, message: String| CaptureError::BadLandmarks { path: path.to_path_buf(), line, message };
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    match lines.next() {
        Some((_, h)) if h.split(',').map(str::trim).eq(["name", "u", "v"]) => {}
        Some((i, h)) => return Err(bad(i + 1, format!("header `{h}` is not `name,u,v`"))),
        None => return Err(bad(1, "empty file, expected the header `name,u,v`".into())),
    }
    let mut out: Vec<(String, f64, f64)> = Vec::new();
    for (i, l) in lines {
        let f: Vec<&str> = l.split(',').map(str::trim).collect();
        if f.len() != 3 {
            return Err(bad(i + 1, format!("{} fields, expected name,u,v", f.len())));
        }
        let num = |s: &str, what: &str| {
            s.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(i + 1, format!("{what} `{s}` is not a finite number")))
        };
        let (u, v) = (num(f[1], "u")?, num(f[2], "v")?);
        let name = f[0].to_string();
        if name.is_empty() {
            return Err(bad(i + 1, "empty landmark name".into()));
        }
        if let Some(k) = known {
            if !k.contains(&name.as_str()) {
                return Err(CaptureError::UnknownLandmark { path: path.to_path_buf(), name });
            }
        }
        if out.iter().any(|(n, _, _)| *n == name) {
            return Err(bad(i + 1, format!("landmark `{name}` appears twice")));
        }
        out.push((name, u, v));
    }
    Ok(out)
}

#[cfg(test)]
mod tests;
