//! Contact sheets: a grid of tiles with a title and row/column labels.

use super::font::{draw_text, text_height, text_width, ADVANCE};
use super::{render, Camera, RasterError, RenderParams, Rgb8Image};

/// Layout of [`contact_sheet`].
#[derive(Debug, Clone, PartialEq)]
pub struct SheetParams {
    /// Title centred above the grid; default none.
    pub title: Option<String>,
    /// One label per row, drawn left of the row (empty vector: no label column).
    pub row_labels: Vec<String>,
    /// One label per column, drawn above the column (empty vector: no label row).
    pub col_labels: Vec<String>,
    /// Outer margin in pixels; default 16.
    pub margin: u32,
    /// Gap between tiles and between labels and tiles, in pixels; default 6.
    pub gap: u32,
    /// Integer scale of the 5x7 font for labels; default 2 (14 px high glyphs).
    pub font_scale: u32,
    /// Integer scale of the title font; default 3.
    pub title_scale: u32,
    /// Sheet background; default white.
    pub background: [u8; 3],
    /// Text colour; default black.
    pub text_color: [u8; 3],
}

impl Default for SheetParams {
    fn default() -> Self {
        SheetParams {
            title: None,
            row_labels: Vec::new(),
            col_labels: Vec::new(),
            margin: 16,
            gap: 6,
            font_scale: 2,
            title_scale: 3,
            background: [255, 255, 255],
            text_color: [0, 0, 0],
        }
    }
}

/// Lays out `tiles` (row-major, at most `rows * cols`; missing trailing cells stay
/// blank) in a grid. Cells take the largest tile's size and smaller tiles are centred.
/// Column labels are centred above their column; row labels are right-aligned in a
/// column left of the grid and centred vertically on their row. Text is clipped to the
/// sheet, never wrapped.
pub fn contact_sheet(
    tiles: &[Rgb8Image],
    rows: usize,
    cols: usize,
    params: &SheetParams,
) -> Result<Rgb8Image, RasterError> {
    let p = params;
    if rows == 0 || cols == 0 {
        return Err(RasterError::BadParameter("a contact sheet needs at least one row and one column".into()));
    }
    if tiles.len() > rows * cols {
        return Err(RasterError::BadParameter(format!("{} tiles do not fit a {rows} x {cols} grid", tiles.len())));
    }
    if !p.row_labels.is_empty() && p.row_labels.len() != rows {
        return Err(RasterError::BadParameter(format!("{} row labels for {rows} rows", p.row_labels.len())));
    }
    if !p.col_labels.is_empty() && p.col_labels.len() != cols {
        return Err(RasterError::BadParameter(format!("{} column labels for {cols} columns", p.col_labels.len())));
    }
    if p.font_scale == 0 || p.font_scale > 16 || p.title_scale == 0 || p.title_scale > 16 {
        return Err(RasterError::BadParameter("font scales must be in 1..=16".into()));
    }
    for (i, t) in tiles.iter().enumerate() {
        if t.data.len() != 3 * t.width as usize * t.height as usize {
            return Err(RasterError::BadParameter(format!("tile {i} has an inconsistent size")));
        }
    }
    let cw = tiles.iter().map(|t| t.width).max().unwrap_or(64).max(1) as i64;
    let ch = tiles.iter().map(|t| t.height).max().unwrap_or(64).max(1) as i64;
    let (m, g) = (p.margin as i64, p.gap as i64);
    let fs = p.font_scale;
    let label_h = text_height(fs) as i64;
    let title_h = p.title.as_ref().map(|_| text_height(p.title_scale) as i64 + 2 * g).unwrap_or(0);
    let col_h = if p.col_labels.is_empty() { 0 } else { label_h + g };
    let row_w =
        p.row_labels.iter().map(|l| text_width(l, fs) as i64).max().map(|w| w + g + ADVANCE as i64).unwrap_or(0);
    let grid_w = cols as i64 * cw + (cols as i64 - 1) * g;
    let grid_h = rows as i64 * ch + (rows as i64 - 1) * g;
    let width = 2 * m + row_w + grid_w;
    let height = 2 * m + title_h + col_h + grid_h;
    if width > 65535 || height > 65535 {
        return Err(RasterError::BadParameter(format!("contact sheet of {width}x{height} pixels is too large")));
    }
    let mut img = Rgb8Image::new(width as u32, height as u32, p.background);
    if let Some(t) = &p.title {
        let tw = text_width(t, p.title_scale) as i64;
        draw_text(&mut img, (width - tw) / 2, m + g / 2, t, p.title_scale, p.text_color);
    }
    let gx = m + row_w;
    let gy = m + title_h + col_h;
    for (c, l) in p.col_labels.iter().enumerate() {
        let x = gx + c as i64 * (cw + g) + (cw - text_width(l, fs) as i64) / 2;
        draw_text(&mut img, x, gy - g - label_h, l, fs, p.text_color);
    }
    for (r, l) in p.row_labels.iter().enumerate() {
        let x = gx - ADVANCE as i64 - text_width(l, fs) as i64;
        let y = gy + r as i64 * (ch + g) + (ch - label_h) / 2;
        draw_text(&mut img, x, y, l, fs, p.text_color);
    }
    for (i, t) in tiles.iter().enumerate() {
        let (r, c) = ((i / cols) as i64, (i % cols) as i64);
        let x = gx + c * (cw + g) + (cw - t.width as i64) / 2;
        let y = gy + r * (ch + g) + (ch - t.height as i64) / 2;
        img.blit(t, x, y);
    }
    Ok(img)
}

/// Renders several frames of one topology with one camera, in parallel over frames (on
/// the caller's rayon pool; each render is deterministic, so the tiles are too), e.g. the
/// tiles of a morph grid or tracking snapshots for [`contact_sheet`]. `colors`, when
/// given, has one colour array per frame. Fit the camera to all frames with
/// [`Camera::orthographic_fit_all`] so that the tiles share one scale.
pub fn render_tiles(
    frames: &[&[[f32; 3]]],
    triangles: &[[u32; 3]],
    colors: Option<&[&[[u8; 3]]]>,
    camera: &Camera,
    params: &RenderParams,
) -> Result<Vec<Rgb8Image>, RasterError> {
    use rayon::prelude::*;
    if let Some(c) = colors {
        if c.len() != frames.len() {
            return Err(RasterError::BadParameter(format!("{} colour arrays for {} frames", c.len(), frames.len())));
        }
    }
    frames
        .par_iter()
        .enumerate()
        .map(|(i, f)| {
            render(f, triangles, None, colors.map(|c| c[i]), camera, params).map(|o| o.image).map_err(|e| match e {
                RasterError::BadMesh(s) => RasterError::BadMesh(format!("frame {i}: {s}")),
                other => other,
            })
        })
        .collect()
}
