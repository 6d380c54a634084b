//! calibration.toml (SPEC §4): reading with a precise error for every field, and
//! writing in SPEC's layout with floats that read back bit-identically.

use super::CaptureError;
use crate::rig::{Camera, FringeSet, Marker, Projector, Rig};
use std::path::Path;
use toml::{Table, Value};

struct Ctx<'a> {
    path: &'a Path,
}

impl Ctx<'_> {
    fn err(&self, field: &str, message: impl Into<String>) -> CaptureError {
        CaptureError::BadField { path: self.path.to_path_buf(), field: field.to_string(), message: message.into() }
    }

    fn table<'t>(&self, t: &'t Table, key: &str, field: &str) -> Result<&'t Table, CaptureError> {
        match t.get(key) {
            Some(Value::Table(x)) => Ok(x),
            Some(_) => Err(self.err(field, "must be a table")),
            None => Err(self.err(field, "missing table")),
        }
    }

    fn num_value(&self, v: &Value, field: &str) -> Result<f64, CaptureError> {
        let x = match v {
            Value::Float(f) => *f,
            Value::Integer(i) => *i as f64,
            _ => return Err(self.err(field, "must be a number")),
        };
        if !x.is_finite() {
            return Err(self.err(field, "must be finite"));
        }
        Ok(x)
    }

    fn num(&self, t: &Table, key: &str, field: &str) -> Result<f64, CaptureError> {
        match t.get(key) {
            Some(v) => self.num_value(v, field),
            None => Err(self.err(field, "missing")),
        }
    }

    fn positive(&self, t: &Table, key: &str, field: &str) -> Result<f64, CaptureError> {
        let x = self.num(t, key, field)?;
        if x <= 0.0 {
            return Err(self.err(field, format!("must be > 0, found {x}")));
        }
        Ok(x)
    }

    fn uint(&self, t: &Table, key: &str, field: &str, lo: i64, hi: i64) -> Result<u32, CaptureError> {
        match t.get(key) {
            Some(Value::Integer(i)) if (lo..=hi).contains(i) => Ok(*i as u32),
            Some(Value::Integer(i)) => Err(self.err(field, format!("must be in {lo}..={hi}, found {i}"))),
            Some(_) => Err(self.err(field, "must be an integer")),
            None => Err(self.err(field, "missing")),
        }
    }

    fn array(&self, t: &Table, key: &str, field: &str, n: usize) -> Result<Vec<f64>, CaptureError> {
        match t.get(key) {
            Some(Value::Array(a)) if a.len() == n => {
                a.iter().enumerate().map(|(i, v)| self.num_value(v, &format!("{field}[{i}]"))).collect()
            }
            Some(Value::Array(a)) => Err(self.err(field, format!("must have {n} numbers, found {}", a.len()))),
            Some(_) => Err(self.err(field, format!("must be an array of {n} numbers"))),
            None => Err(self.err(field, "missing")),
        }
    }

    fn no_unknown(&self, t: &Table, allowed: &[&str], prefix: &str) -> Result<(), CaptureError> {
        for k in t.keys() {
            if !allowed.contains(&k.as_str()) {
                let field = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                return Err(self.err(&field, format!("unknown field (known: {})", allowed.join(", "))));
            }
        }
        Ok(())
    }
}

/// Parses calibration.toml text; `path` is used in error messages only.
pub fn parse_calibration(text: &str, path: &Path) -> Result<Rig, CaptureError> {
    let root: Table = text.parse().map_err(|e: toml::de::Error| CaptureError::CalibrationSyntax {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let c = Ctx { path };
    c.no_unknown(&root, &["camera", "projector", "capture", "fringes"], "")?;

    let cam = c.table(&root, "camera", "camera")?;
    c.no_unknown(cam, &["width", "height", "fx", "fy", "cx", "cy", "distortion"], "camera")?;
    let dist = c.array(cam, "distortion", "camera.distortion", 5)?;
    let camera = Camera {
        width: c.uint(cam, "width", "camera.width", 1, 65535)?,
        height: c.uint(cam, "height", "camera.height", 1, 65535)?,
        fx: c.positive(cam, "fx", "camera.fx")?,
        fy: c.positive(cam, "fy", "camera.fy")?,
        cx: c.num(cam, "cx", "camera.cx")?,
        cy: c.num(cam, "cy", "camera.cy")?,
        distortion: [dist[0], dist[1], dist[2], dist[3], dist[4]],
    };

    let pr = c.table(&root, "projector", "projector")?;
    c.no_unknown(pr, &["width", "height", "fx", "fy", "cx", "cy", "rotation", "translation"], "projector")?;
    let rows = match pr.get("rotation") {
        Some(Value::Array(a)) if a.len() == 3 => a,
        Some(_) => return Err(c.err("projector.rotation", "must be a 3 x 3 array of arrays")),
        None => return Err(c.err("projector.rotation", "missing")),
    };
    let mut rotation = [[0.0; 3]; 3];
    for (i, row) in rows.iter().enumerate() {
        let field = format!("projector.rotation[{i}]");
        let Value::Array(r) = row else {
            return Err(c.err(&field, "must be an array of 3 numbers"));
        };
        if r.len() != 3 {
            return Err(c.err(&field, format!("must have 3 numbers, found {}", r.len())));
        }
        for (j, v) in r.iter().enumerate() {
            rotation[i][j] = c.num_value(v, &format!("projector.rotation[{i}][{j}]"))?;
        }
    }
    // R must be a rotation (orthonormal, det +1) to a tolerance of a calibration.
    let mut worst: f64 = 0.0;
    for a in 0..3 {
        for b in 0..3 {
            let s: f64 = (0..3).map(|k| rotation[a][k] * rotation[b][k]).sum();
            worst = worst.max((s - if a == b { 1.0 } else { 0.0 }).abs());
        }
    }
    let r = rotation;
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    if worst > 1e-6 || det < 0.0 {
        return Err(
            c.err("projector.rotation", format!("is not a rotation (|R R^T - I| = {worst:.2e}, det = {det:.6})"))
        );
    }
    let t = c.array(pr, "translation", "projector.translation", 3)?;
    let projector = Projector {
        width: c.uint(pr, "width", "projector.width", 1, 65535)?,
        height: c.uint(pr, "height", "projector.height", 1, 65535)?,
        fx: c.positive(pr, "fx", "projector.fx")?,
        fy: c.positive(pr, "fy", "projector.fy")?,
        cx: c.num(pr, "cx", "projector.cx")?,
        cy: c.num(pr, "cy", "projector.cy")?,
        rotation,
        translation: [t[0], t[1], t[2]],
    };

    let cap = c.table(&root, "capture", "capture")?;
    c.no_unknown(cap, &["camera_fps", "bit_depth", "working_distance"], "capture")?;
    let camera_fps = c.positive(cap, "camera_fps", "capture.camera_fps")?;
    let bit_depth = c.uint(cap, "bit_depth", "capture.bit_depth", 1, 16)?;
    let working_distance = match cap.get("working_distance") {
        None => None,
        Some(_) => Some(c.positive(cap, "working_distance", "capture.working_distance")?),
    };

    let sets = match root.get("fringes") {
        Some(Value::Array(a)) if !a.is_empty() => a,
        Some(Value::Array(_)) => return Err(c.err("fringes", "needs at least one [[fringes]] set")),
        Some(_) => return Err(c.err("fringes", "must be an array of tables ([[fringes]])")),
        None => return Err(c.err("fringes", "missing: at least one [[fringes]] set")),
    };
    let mut fringes = Vec::with_capacity(sets.len());
    for (i, s) in sets.iter().enumerate() {
        let pre = format!("fringes[{i}]");
        let Value::Table(s) = s else {
            return Err(c.err(&pre, "must be a table"));
        };
        c.no_unknown(s, &["period", "steps", "marker", "marker_arm", "marker_width"], &pre)?;
        let period = c.positive(s, "period", &format!("{pre}.period"))?;
        let steps = c.uint(s, "steps", &format!("{pre}.steps"), 3, 64)?;
        let marker = match s.get("marker") {
            None => {
                for k in ["marker_arm", "marker_width"] {
                    if s.contains_key(k) {
                        return Err(c.err(&format!("{pre}.{k}"), "given without `marker`"));
                    }
                }
                None
            }
            Some(_) => {
                let m = c.array(s, "marker", &format!("{pre}.marker"), 2)?;
                Some(Marker {
                    center: [m[0], m[1]],
                    arm: c.positive(s, "marker_arm", &format!("{pre}.marker_arm"))?,
                    width: c.positive(s, "marker_width", &format!("{pre}.marker_width"))?,
                })
            }
        };
        fringes.push(FringeSet { period, steps, marker });
    }
    Ok(Rig { camera, projector, camera_fps, bit_depth, working_distance, fringes })
}

/// Shortest decimal that parses back to exactly `x`, always with a decimal point or
/// exponent so TOML reads it as a float.
fn f(x: f64) -> String {
    let s = format!("{x:?}");
    if s.contains(['.', 'e', 'E', 'n', 'i']) {
        s
    } else {
        format!("{s}.0")
    }
}

fn arr(xs: &[f64]) -> String {
    format!("[{}]", xs.iter().map(|&x| f(x)).collect::<Vec<_>>().join(", "))
}

/// Writes a rig as calibration.toml text in SPEC §4's layout.
pub fn write_calibration(rig: &Rig) -> String {
    let c = &rig.camera;
    let p = &rig.projector;
    let mut s = String::new();
    s.push_str("[camera]      # pinhole + OpenCV distortion (k1, k2, p1, p2, k3)\n");
    s.push_str(&format!("width = {}\nheight = {}\n", c.width, c.height));
    s.push_str(&format!("fx = {}\nfy = {}\ncx = {}\ncy = {}\n", f(c.fx), f(c.fy), f(c.cx), f(c.cy)));
    s.push_str(&format!("distortion = {}\n\n", arr(&c.distortion)));
    s.push_str("[projector]   # an inverse camera; X_p = R * X_c + t maps camera-frame points (mm)\n");
    s.push_str(&format!("width = {}\nheight = {}\n", p.width, p.height));
    s.push_str(&format!("fx = {}\nfy = {}\ncx = {}\ncy = {}\n", f(p.fx), f(p.fy), f(p.cx), f(p.cy)));
    s.push_str(&format!("rotation = [{}, {}, {}]\n", arr(&p.rotation[0]), arr(&p.rotation[1]), arr(&p.rotation[2])));
    s.push_str(&format!("translation = {}\n\n", arr(&p.translation)));
    s.push_str("[capture]\n");
    s.push_str(&format!("camera_fps = {}\n", f(rig.camera_fps)));
    s.push_str(&format!(
        "bit_depth = {}        # meaningful bits: stored values run from 0 to 2^bit_depth - 1\n",
        rig.bit_depth
    ));
    if let Some(wd) = rig.working_distance {
        s.push_str(&format!("working_distance = {}   # mm\n", f(wd)));
    }
    for set in &rig.fringes {
        s.push_str("\n[[fringes]]\n");
        s.push_str(&format!("period = {}\nsteps = {}\n", f(set.period), set.steps));
        if let Some(m) = &set.marker {
            s.push_str(&format!("marker = {}\n", arr(&m.center)));
            s.push_str(&format!("marker_arm = {}\nmarker_width = {}\n", f(m.arm), f(m.width)));
        }
    }
    s
}
