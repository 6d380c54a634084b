//! Expression styles: weight curves over time for the ARKit shapes of the ICT model.

use super::SynthError;
use serde::{Deserialize, Serialize};

/// An auxiliary shape that joins the primary expression with its own gain and delay.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuxShape {
    /// ARKit shape name. A base name without side ("cheekSquint") means both `_L` and `_R`
    /// with the style's asymmetry; a sided name ("eyeSquint_L") or an unsided shape
    /// ("jawOpen") is used as is (a sided name still gets its side's asymmetry gain).
    pub shape: String,
    /// Peak weight relative to the style's intensity: 0.5.
    pub gain: f64,
    /// Time shift of this shape's curve after the primary curve, seconds: 0.
    pub delay_s: f64,
}

impl Default for AuxShape {
    fn default() -> Self {
        AuxShape { shape: String::new(), gain: 0.5, delay_s: 0.0 }
    }
}

/// A subject's style of one expression. Plain numbers and strings with defaults, so it
/// can be written in a graph file; defaults are those of style "s1".
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Style {
    /// Free label.
    pub name: String,
    /// "smile" (mouthSmile_L/R), "raise_eyebrows" (browInnerUp_L/R, browOuterUp_L/R) or
    /// "neutral" (no primary shape; auxiliary shapes only).
    pub expression: String,
    /// Peak weight of the primary shapes on the stronger side, in [0, 1.5].
    pub intensity: f64,
    /// In [-1, 1]. a > 0 scales the right (-X) side by 1 - a, a < 0 scales the left side
    /// by 1 + a; the other side keeps the full intensity.
    pub asymmetry: f64,
    /// Time the expression starts leaving neutral, s.
    pub start_s: f64,
    /// Rise time neutral -> peak, s (> 0).
    pub onset_s: f64,
    /// Hold time at peak, s (>= 0).
    pub apex_s: f64,
    /// Fall time peak -> neutral, s (> 0).
    pub release_s: f64,
    pub aux: Vec<AuxShape>,
}

impl Default for Style {
    fn default() -> Self {
        Style::named("s1").unwrap_or_else(|| Style {
            name: String::new(),
            expression: "neutral".into(),
            intensity: 0.0,
            asymmetry: 0.0,
            start_s: 0.0,
            onset_s: 1.0,
            apex_s: 0.0,
            release_s: 1.0,
            aux: Vec::new(),
        })
    }
}

fn aux(shape: &str, gain: f64, delay_s: f64) -> AuxShape {
    AuxShape { shape: shape.into(), gain, delay_s }
}

#[allow(clippy::too_many_arguments)]
fn style(
    name: &str,
    expression: &str,
    intensity: f64,
    asymmetry: f64,
    start_s: f64,
    onset_s: f64,
    apex_s: f64,
    release_s: f64,
    aux: Vec<AuxShape>,
) -> Style {
    Style {
        name: name.into(),
        expression: expression.into(),
        intensity,
        asymmetry,
        start_s,
        onset_s,
        apex_s,
        release_s,
        aux,
    }
}

/// Names accepted by [`Style::named`].
pub const NAMED_STYLES: [&str; 6] = ["s1", "s2", "s3", "brows1", "brows2", "brows3"];

impl Style {
    /// The built-in styles: three smiles and three brow raises, distinct in intensity,
    /// asymmetry, timing and auxiliary shapes (see API.md).
    pub fn named(name: &str) -> Option<Style> {
        Some(match name {
            "s1" => style(
                "s1",
                "smile",
                0.8,
                0.0,
                0.2,
                0.6,
                0.6,
                0.8,
                vec![aux("cheekSquint", 0.5, 0.08), aux("eyeSquint", 0.3, 0.12)],
            ),
            "s2" => style(
                "s2",
                "smile",
                1.0,
                0.3,
                0.1,
                0.35,
                0.3,
                0.5,
                vec![
                    aux("cheekSquint", 0.8, 0.0),
                    aux("mouthDimple", 0.4, 0.05),
                    aux("jawOpen", 0.15, 0.05),
                    aux("mouthStretch", 0.2, 0.0),
                ],
            ),
            "s3" => style(
                "s3",
                "smile",
                0.6,
                -0.2,
                0.3,
                1.0,
                1.0,
                1.2,
                vec![aux("eyeSquint", 0.5, 0.25), aux("mouthUpperUp", 0.25, 0.1)],
            ),
            "brows1" => {
                style("brows1", "raise_eyebrows", 0.9, 0.0, 0.2, 0.4, 0.6, 0.6, vec![aux("eyeWide", 0.4, 0.05)])
            }
            "brows2" => {
                style("brows2", "raise_eyebrows", 1.0, 0.2, 0.1, 0.25, 0.3, 0.4, vec![aux("eyeWide", 0.7, 0.02)])
            }
            "brows3" => {
                style("brows3", "raise_eyebrows", 0.7, -0.3, 0.3, 0.7, 0.9, 1.0, vec![aux("eyeWide", 0.2, 0.2)])
            }
            _ => return None,
        })
    }

    /// Time after which every weight is zero again (start + onset + apex + release +
    /// the largest auxiliary delay).
    pub fn end_s(&self) -> f64 {
        let d = self.aux.iter().map(|a| a.delay_s).fold(0.0, f64::max);
        self.start_s + self.onset_s + self.apex_s + self.release_s + d
    }

    /// Checks the numbers and resolves shape names against the model's expression names.
    pub fn resolve(&self, expression_names: &[String]) -> Result<ResolvedStyle, SynthError> {
        let bad = |m: String| SynthError::Style(format!("style '{}': {m}", self.name));
        let fin = |x: f64| x.is_finite();
        if !(fin(self.intensity) && (0.0..=1.5).contains(&self.intensity)) {
            return Err(bad(format!("intensity {} must be in [0, 1.5]", self.intensity)));
        }
        if !(fin(self.asymmetry) && (-1.0..=1.0).contains(&self.asymmetry)) {
            return Err(bad(format!("asymmetry {} must be in [-1, 1]", self.asymmetry)));
        }
        if !(fin(self.start_s) && self.start_s >= 0.0 && fin(self.apex_s) && self.apex_s >= 0.0) {
            return Err(bad("start_s and apex_s must be finite and >= 0".into()));
        }
        if !(fin(self.onset_s) && self.onset_s > 0.0 && fin(self.release_s) && self.release_s > 0.0) {
            return Err(bad("onset_s and release_s must be finite and > 0".into()));
        }
        let find = |n: &str| expression_names.iter().position(|x| x == n);
        let side_gain_l = if self.asymmetry < 0.0 { 1.0 + self.asymmetry } else { 1.0 };
        let side_gain_r = if self.asymmetry > 0.0 { 1.0 - self.asymmetry } else { 1.0 };
        let mut terms = Vec::new();
        let add = |shape: &str, gain: f64, delay: f64, terms: &mut Vec<Term>| -> Result<(), SynthError> {
            let l = format!("{shape}_L");
            let r = format!("{shape}_R");
            if let (Some(il), Some(ir)) = (find(&l), find(&r)) {
                terms.push(Term { shape: il, gain: gain * side_gain_l, delay_s: delay });
                terms.push(Term { shape: ir, gain: gain * side_gain_r, delay_s: delay });
            } else if let Some(i) = find(shape) {
                let g = if shape.ends_with("_L") {
                    side_gain_l
                } else if shape.ends_with("_R") {
                    side_gain_r
                } else {
                    1.0
                };
                terms.push(Term { shape: i, gain: gain * g, delay_s: delay });
            } else {
                return Err(bad(format!(
                    "unknown shape '{shape}' (the model has {} ARKit shapes, e.g. mouthSmile_L)",
                    expression_names.len()
                )));
            }
            Ok(())
        };
        let primaries: &[&str] = match self.expression.as_str() {
            "smile" => &["mouthSmile"],
            "raise_eyebrows" => &["browInnerUp", "browOuterUp"],
            "neutral" => &[],
            other => return Err(bad(format!("unknown expression '{other}' (smile, raise_eyebrows, neutral)"))),
        };
        for p in primaries {
            add(p, self.intensity, 0.0, &mut terms)?;
        }
        for a in &self.aux {
            if !(fin(a.gain) && (0.0..=2.0).contains(&a.gain)) {
                return Err(bad(format!("aux '{}': gain {} must be in [0, 2]", a.shape, a.gain)));
            }
            if !(fin(a.delay_s) && a.delay_s >= 0.0) {
                return Err(bad(format!("aux '{}': delay_s must be finite and >= 0", a.shape)));
            }
            add(&a.shape, self.intensity * a.gain, a.delay_s, &mut terms)?;
        }
        Ok(ResolvedStyle {
            n_shapes: expression_names.len(),
            start_s: self.start_s,
            onset_s: self.onset_s,
            apex_s: self.apex_s,
            release_s: self.release_s,
            terms,
        })
    }
}

/// One weighted, delayed shape of a resolved style.
#[derive(Clone, Debug, PartialEq)]
pub struct Term {
    pub shape: usize,
    pub gain: f64,
    pub delay_s: f64,
}

/// A style with its shape names resolved to indices.
#[derive(Clone, Debug, PartialEq)]
pub struct ResolvedStyle {
    pub n_shapes: usize,
    pub start_s: f64,
    pub onset_s: f64,
    pub apex_s: f64,
    pub release_s: f64,
    pub terms: Vec<Term>,
}

/// Quintic smootherstep 6x^5 - 15x^4 + 10x^3 on [0, 1], clamped outside: C2.
pub fn smootherstep(x: f64) -> f64 {
    if x <= 0.0 {
        0.0
    } else if x >= 1.0 {
        1.0
    } else {
        (x * x * x * (x * (6.0 * x - 15.0) + 10.0)).clamp(0.0, 1.0)
    }
}

impl ResolvedStyle {
    /// Envelope neutral (0) -> peak (1) -> neutral (0) at time t (s), before delays.
    /// A non-finite t gives 0 (callers that take times from users reject them earlier).
    pub fn envelope(&self, t: f64) -> f64 {
        if !t.is_finite() {
            return 0.0;
        }
        let rise = smootherstep((t - self.start_s) / self.onset_s);
        let fall_start = self.start_s + self.onset_s + self.apex_s;
        let fall = smootherstep((t - fall_start) / self.release_s);
        rise * (1.0 - fall)
    }

    /// Dense expression weights (one per model shape) at time t. Terms on the same
    /// shape add up, in term order.
    pub fn weights_at(&self, t: f64) -> Vec<f64> {
        let mut w = vec![0.0; self.n_shapes];
        for term in &self.terms {
            w[term.shape] += term.gain * self.envelope(t - term.delay_s);
        }
        w
    }
}

/// Sum of several resolved styles' weights at time t (e.g. a smile followed by a brow
/// raise), in the given order.
pub fn combined_weights_at(styles: &[ResolvedStyle], n_shapes: usize, t: f64) -> Vec<f64> {
    let mut w = vec![0.0; n_shapes];
    for s in styles {
        for (a, b) in w.iter_mut().zip(s.weights_at(t)) {
            *a += b;
        }
    }
    w
}
