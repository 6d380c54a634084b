//! Figures: 2-D line/scatter plots, grouped bar charts and 3-D curves in an
//! orthographic view, with axes, 1-2-5 ticks, labels, legends and a distinct palette,
//! drawn into RGB8 images with the built-in bitmap font (no font or plotting crates).

mod draw;
mod plot2d;
mod plot3d;
#[cfg(test)]
mod tests;

pub use plot2d::{bar_chart, layout2d, plot2d, Axes2d, BarGroup, LegendEntry, Plot};
pub use plot3d::{plot3d, project3d, Axes3d, Plot3d, Plot3dParams, Series3d, View3d};

use std::fmt;

/// Errors of the plot kernels.
#[derive(Debug)]
pub enum PlotError {
    /// A parameter is outside its valid range.
    BadParameter(String),
    /// The data cannot be plotted (empty, non-finite).
    BadData(String),
}

impl fmt::Display for PlotError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PlotError::BadParameter(s) => write!(f, "bad plot parameter: {s}"),
            PlotError::BadData(s) => write!(f, "cannot plot the data: {s}"),
        }
    }
}

impl std::error::Error for PlotError {}

/// The ten-colour "tab10" palette (as in matplotlib): distinct hues that stay
/// distinguishable in print and for most colour-vision deficiencies at this count.
pub const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// The palette colour of series `i` (cycling after ten).
pub fn palette(i: usize) -> [u8; 3] {
    PALETTE[i % PALETTE.len()]
}

/// Point marker shapes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Marker {
    None,
    Circle,
    Square,
    Triangle,
    Diamond,
    Cross,
    Plus,
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeriesStyle {
    /// A polyline through the points in order.
    Line,
    /// Markers only.
    Scatter,
    /// A polyline with a marker at every point.
    LineMarkers,
}

/// One 2-D data series.
#[derive(Debug, Clone, PartialEq)]
pub struct Series2d {
    /// Legend text (empty: not listed in the legend).
    pub name: String,
    pub points: Vec<[f64; 2]>,
    pub style: SeriesStyle,
    /// Colour; default the palette colour of the series index.
    pub color: Option<[u8; 3]>,
    /// Line width in pixels; default 2.
    pub line_width: f64,
    pub marker: Marker,
    /// Marker diameter in pixels; default 7.
    pub marker_size: f64,
}

impl Series2d {
    /// A line series with default styling.
    pub fn line(name: &str, points: Vec<[f64; 2]>) -> Self {
        Series2d {
            name: name.into(),
            points,
            style: SeriesStyle::Line,
            color: None,
            line_width: 2.0,
            marker: Marker::None,
            marker_size: 7.0,
        }
    }

    /// A scatter series with circle markers.
    pub fn scatter(name: &str, points: Vec<[f64; 2]>) -> Self {
        Series2d {
            name: name.into(),
            points,
            style: SeriesStyle::Scatter,
            color: None,
            line_width: 2.0,
            marker: Marker::Circle,
            marker_size: 7.0,
        }
    }
}

/// Where the legend goes (inside the plot area).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LegendPosition {
    None,
    TopRight,
    TopLeft,
    BottomRight,
    BottomLeft,
}

/// Common figure parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct PlotParams {
    /// Image size; default 800 x 600.
    pub width: u32,
    pub height: u32,
    pub title: Option<String>,
    pub x_label: String,
    pub y_label: String,
    /// Axis ranges; default the data range padded by 5% per side.
    pub x_range: Option<(f64, f64)>,
    pub y_range: Option<(f64, f64)>,
    /// Approximate number of tick intervals per axis; default 6.
    pub target_ticks: usize,
    /// Light grid lines at the ticks; default true.
    pub grid: bool,
    /// Legend placement; default top right.
    pub legend: LegendPosition,
    /// Integer font scale for tick labels, axis titles and legend; default 2.
    pub font_scale: u32,
    /// Background colour; default white.
    pub background: [u8; 3],
}

impl Default for PlotParams {
    fn default() -> Self {
        PlotParams {
            width: 800,
            height: 600,
            title: None,
            x_label: String::new(),
            y_label: String::new(),
            x_range: None,
            y_range: None,
            target_ticks: 6,
            grid: true,
            legend: LegendPosition::TopRight,
            font_scale: 2,
            background: [255, 255, 255],
        }
    }
}

impl PlotParams {
    pub(crate) fn check(&self) -> Result<(), PlotError> {
        if self.width < 64 || self.height < 64 || self.width > 16384 || self.height > 16384 {
            return Err(PlotError::BadParameter(format!(
                "figure size {}x{} must be in 64..=16384",
                self.width, self.height
            )));
        }
        if self.font_scale == 0 || self.font_scale > 8 {
            return Err(PlotError::BadParameter("font_scale must be in 1..=8".into()));
        }
        if self.target_ticks == 0 || self.target_ticks > 50 {
            return Err(PlotError::BadParameter("target_ticks must be in 1..=50".into()));
        }
        for (n, r) in [("x_range", self.x_range), ("y_range", self.y_range)] {
            if let Some((a, b)) = r {
                if !(a.is_finite() && b.is_finite() && b > a) {
                    return Err(PlotError::BadParameter(format!("{n} ({a}, {b}) must be finite and increasing")));
                }
            }
        }
        Ok(())
    }
}

/// The "nice" tick spacing for a range as (mantissa, exponent): mantissa 1, 2 or 5 and
/// step = mantissa * 10^exponent, the 1-2-5 value closest on a log scale to
/// `span / target` intervals.
fn nice_step_parts(span: f64, target: usize) -> (i64, i32) {
    if !(span.is_finite() && span > 0.0) {
        return (1, 0);
    }
    let raw = span / target.max(1) as f64;
    let mut e = raw.log10().floor() as i32;
    let frac = raw / 10f64.powi(e);
    // Geometric midpoints between 1, 2, 5 and 10.
    let m = if frac < 2f64.sqrt() {
        1
    } else if frac < 10f64.sqrt() {
        2
    } else if frac < 50f64.sqrt() {
        5
    } else {
        e += 1;
        1
    };
    (m, e)
}

/// `n * 10^e`, correctly rounded for moderate exponents (division by the exact power of
/// ten for negative exponents, so 3 * 10^-1 is exactly the double nearest 0.3).
fn scaled(n: i64, e: i32) -> f64 {
    if e >= 0 {
        n as f64 * 10f64.powi(e)
    } else {
        n as f64 / 10f64.powi(-e)
    }
}

/// The "nice" tick spacing for a range: the 1-2-5 value (times a power of ten) closest,
/// on a log scale, to `span / target` intervals. Returns 1 for a non-positive span.
pub fn nice_step(span: f64, target: usize) -> f64 {
    let (m, e) = nice_step_parts(span, target);
    scaled(m, e)
}

/// Tick positions at multiples of [`nice_step`] inside [lo, hi] (inclusive, with a
/// tolerance of 1e-9 steps). Each value is computed as an integer times a power of ten,
/// so ticks are the doubles nearest the decimal values (0.3, not 0.30000000000000004),
/// and zero is exactly zero.
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite() && hi > lo) {
        return Vec::new();
    }
    let (m, e) = nice_step_parts(hi - lo, target);
    let step = scaled(m, e);
    let k0 = (lo / step - 1e-9).ceil();
    let k1 = (hi / step + 1e-9).floor();
    if !(k1 - k0 <= 1000.0 && k0.abs() < 1e15 && k1.abs() < 1e15) {
        return Vec::new();
    }
    (k0 as i64..=k1 as i64).map(|k| scaled(k * m, e) + 0.0).collect()
}

/// Formats a tick value with just enough decimals for the step (exponent notation for
/// very large or small magnitudes).
pub fn format_tick(v: f64, step: f64) -> String {
    let big = v.abs().max(step.abs());
    if big >= 1e6 || (step.abs() < 1e-4 && step != 0.0) {
        if v == 0.0 {
            return "0".into();
        }
        // Enough mantissa digits to tell neighbouring ticks apart.
        let d = (v.abs().log10().floor() - step.abs().log10().floor()).clamp(1.0, 15.0) as usize;
        return format!("{v:.d$e}");
    }
    let decimals = if step >= 1.0 { 0 } else { (-step.log10().floor()) as usize };
    let s = format!("{v:.decimals$}");
    // Avoid "-0" / "-0.00".
    if s.trim_start_matches('-').chars().all(|c| c == '0' || c == '.') {
        s.trim_start_matches('-').to_string()
    } else {
        s
    }
}

/// Data range of some values, padded by `pad` (a fraction of the span) on both sides;
/// a degenerate range becomes value +- max(1, |value| / 10).
pub(crate) fn padded_range(values: impl Iterator<Item = f64>, pad: f64) -> Option<(f64, f64)> {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for v in values {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !(lo.is_finite() && hi.is_finite()) {
        return None;
    }
    if hi - lo <= 1e-12 * lo.abs().max(hi.abs()).max(1e-300) {
        let d = (lo.abs() / 10.0).max(1.0);
        return Some((lo - d, hi + d));
    }
    let p = (hi - lo) * pad;
    Some((lo - p, hi + p))
}
