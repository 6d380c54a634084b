//! Software rasterizer for contact sheets: shaded (optionally colour/texture) meshes
//! seen through a perspective (OpenCV intrinsics and pose) or fitted orthographic
//! camera, the built-in bitmap font, contact-sheet layout and PNG encoding.

pub mod font;
mod render;
mod sheet;
#[cfg(test)]
mod tests;

pub use render::{render, sample_texture_at_projection, sample_texture_uv, Camera, Pose, RenderOutput, RenderParams};
pub use sheet::{contact_sheet, render_tiles, SheetParams};

use std::fmt;

/// Errors of the raster kernels.
#[derive(Debug)]
pub enum RasterError {
    /// A parameter is outside its valid range.
    BadParameter(String),
    /// The mesh data are inconsistent (index out of range, colour count, non-finite).
    BadMesh(String),
    /// PNG encoding failed.
    Encode(String),
}

impl fmt::Display for RasterError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RasterError::BadParameter(s) => write!(f, "bad render parameter: {s}"),
            RasterError::BadMesh(s) => write!(f, "bad mesh for rendering: {s}"),
            RasterError::Encode(s) => write!(f, "PNG encoding failed: {s}"),
        }
    }
}

impl std::error::Error for RasterError {}

/// An 8-bit RGB image, rows top to bottom, `data.len() == 3 * width * height`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rgb8Image {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl Rgb8Image {
    /// An image filled with one colour.
    pub fn new(width: u32, height: u32, color: [u8; 3]) -> Self {
        let n = width as usize * height as usize;
        let mut data = Vec::with_capacity(3 * n);
        for _ in 0..n {
            data.extend_from_slice(&color);
        }
        Rgb8Image { width, height, data }
    }

    /// The pixel at (x, y), or `None` outside the image.
    pub fn get(&self, x: i64, y: i64) -> Option<[u8; 3]> {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return None;
        }
        let o = 3 * (y as usize * self.width as usize + x as usize);
        Some([self.data[o], self.data[o + 1], self.data[o + 2]])
    }

    /// Sets the pixel at (x, y); coordinates outside the image are ignored.
    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return;
        }
        let o = 3 * (y as usize * self.width as usize + x as usize);
        self.data[o..o + 3].copy_from_slice(&c);
    }

    /// Blends colour `c` over the pixel at (x, y) with opacity `alpha` in [0, 1].
    pub fn blend(&mut self, x: i64, y: i64, c: [u8; 3], alpha: f32) {
        if let Some(old) = self.get(x, y) {
            let a = alpha.clamp(0.0, 1.0);
            let mix = |o: u8, n: u8| (o as f32 + (n as f32 - o as f32) * a).round().clamp(0.0, 255.0) as u8;
            self.put(x, y, [mix(old[0], c[0]), mix(old[1], c[1]), mix(old[2], c[2])]);
        }
    }

    /// Fills the axis-aligned rectangle [x0, x0 + w) x [y0, y0 + h) (clipped).
    pub fn fill_rect(&mut self, x0: i64, y0: i64, w: i64, h: i64, c: [u8; 3]) {
        for y in y0.max(0)..(y0 + h).min(self.height as i64) {
            for x in x0.max(0)..(x0 + w).min(self.width as i64) {
                self.put(x, y, c);
            }
        }
    }

    /// Copies `src` with its top-left corner at (x0, y0) (clipped).
    pub fn blit(&mut self, src: &Rgb8Image, x0: i64, y0: i64) {
        for y in 0..src.height as i64 {
            for x in 0..src.width as i64 {
                if let Some(c) = src.get(x, y) {
                    self.put(x0 + x, y0 + y, c);
                }
            }
        }
    }
}

/// Encodes an image as PNG (8-bit RGB) into bytes.
pub fn encode_png(img: &Rgb8Image) -> Result<Vec<u8>, RasterError> {
    use image::ImageEncoder;
    if img.data.len() != 3 * img.width as usize * img.height as usize || img.width == 0 || img.height == 0 {
        return Err(RasterError::Encode(format!(
            "image of {}x{} has {} bytes; expected {} and a non-zero size",
            img.width,
            img.height,
            img.data.len(),
            3 * img.width as usize * img.height as usize
        )));
    }
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&img.data, img.width, img.height, image::ExtendedColorType::Rgb8)
        .map_err(|e| RasterError::Encode(e.to_string()))?;
    Ok(out)
}
