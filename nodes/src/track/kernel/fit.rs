//! Per-frame fit of the coarse rig to one scan.
//!
//! Energy, over the fit vertices `F` (vertices away from the mesh's open
//! boundaries), with `r_i` the signed point-to-plane distance of the posed,
//! deformed vertex `x_i` to the scan (`ScanDistance`):
//!
//! `E = (1/|F|) sum_i c_i + lambda_t sum_k (u_k (p_k - q_k))^2 + lambda_0 sum_k (u_k p_k)^2`,
//!
//! `c_i = rho(r_i)` for an accepted match and `rho(max_distance)` for a
//! rejected one (trimmed loss, continuous at the threshold), `q` the prior
//! (previous frame's) parameters, `u_k` the main-feature displacement per
//! unit of parameter `k` (so both priors are in mm^2 of feature motion, on
//! the same scale as the mean squared residual), `p` inside box bounds.
//!
//! With an [`ImageTerm`] (the frame's texture and the first frame's intensity at
//! every rig vertex), the energy gains `lambda (1/|F|) sum_v min(rho_I(r_v), cap_I)`
//! over the fit vertices with a reference, `r_v = (I(pi(x_v)) - c_v) / sigma`: the
//! image term of the paper's coarse tracker (optical flow as a model-based cue,
//! Goldenstein, Vogler and Metaxas 2003). Its Gauss-Newton rows are
//! `sigma^-1 grad I^T J_pi J_v`; a vertex takes part when it is visible at the
//! linearisation point (not grazing, the decoded depth at its pixel within the
//! tolerance of its own) and keeps taking part at the trial point while its pixels
//! are usable, as an accepted match keeps its status.
//!
//! A match is rejected when the nearest scan point is on the rim of the scan
//! or of a hole, or the query is off the surface (`ScanMatch::usable`), when
//! `|r| > max_distance`, when the nearest point is farther than
//! `max_euclidean`, when the posed model normal (base normal rotated by the
//! pose) and the scan normal differ by more than `max_normal_angle_deg`, or
//! when the model normal faces away from the camera by more than
//! `max_view_angle_deg`.
//!
//! Solver: Levenberg-Marquardt on the IRLS Gauss-Newton model
//! `(H + mu diag(H)) delta = -g`, where `H = (1/|F|) sum w_i a_i a_i^T` +
//! prior terms, `a_i = n_i^T J_i` (scan normal times the rig Jacobian),
//! `w_i = rho'(r_i)/(2 r_i)`. Parameters at a bound whose gradient pushes out
//! are held fixed for the step (projected LM), the others are clamped after
//! it. A trial is judged with the accept/reject decisions of its
//! linearisation point. The result is deterministic: the only parallel part
//! is `ScanDistance::query_many` (order kept); every sum runs in vertex order.

use crate::register::kernel::distance::{RobustLoss, ScanDistance, ScanMatch};
use crate::register::kernel::rigid::Similarity;
use crate::rig::Camera;
use crate::track::kernel::photometric::{self, PhotometricParams, TextureFrame};
use crate::track::kernel::rig::{
    apply_pose_increment, validate_pose, CoarseRig, NUM_PARAMS, NUM_POSE, NUM_VARS, PARAMS,
};
use crate::track::kernel::TrackError;
use nalgebra::{DMatrix, DVector, Vector3};
use rayon::prelude::*;

/// Weights and limits of the image term (see [`ImageTerm`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ImageParams {
    /// Weight `lambda` of the image term against the point-to-plane term (both
    /// averaged over the fit vertices). 0 turns the term off.
    pub weight: f64,
    /// Intensity (0..1) per unit of residual: `r = (I - c) / sigma`.
    pub sigma: f64,
    /// Huber threshold of the image residuals, in units of `sigma`.
    pub huber: f64,
    /// A vertex whose residual exceeds this (units of `sigma`) at the
    /// linearisation point is left out of the step (it costs a constant).
    pub max_residual: f64,
    /// A vertex is occluded where the decoded depth at its pixel differs from
    /// its own by more than this (mm).
    pub depth_tolerance: f64,
    /// A vertex is grazing where |cos| between its normal and its camera ray is
    /// below this.
    pub min_cos: f64,
}

impl Default for ImageParams {
    fn default() -> Self {
        ImageParams { weight: 1.0, sigma: 0.01, huber: 2.0, max_residual: 10.0, depth_tolerance: 0.5, min_cos: 0.3 }
    }
}

impl ImageParams {
    /// The visibility tests as the texture term's parameters (the reference intensities
    /// are taken with the same tests).
    pub fn visibility(&self) -> PhotometricParams {
        PhotometricParams {
            depth_tolerance: self.depth_tolerance,
            min_cos: self.min_cos,
            ..PhotometricParams::default()
        }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), TrackError> {
        let pos = |x: f64| x.is_finite() && x > 0.0;
        if !(self.weight.is_finite() && self.weight >= 0.0) {
            return Err(TrackError::BadParameter(format!("image weight must be finite and >= 0, got {}", self.weight)));
        }
        if !pos(self.sigma) || !pos(self.huber) || !pos(self.max_residual) || !pos(self.depth_tolerance) {
            return Err(TrackError::BadParameter(
                "image sigma, huber, max_residual and depth_tolerance must be finite and > 0".into(),
            ));
        }
        if !(0.0..1.0).contains(&self.min_cos) {
            return Err(TrackError::BadParameter(format!("image min_cos {} must lie in [0, 1)", self.min_cos)));
        }
        Ok(())
    }
}

/// The image term of the coarse fit: the model-based optical flow of the
/// paper's coarse tracker (Goldenstein, Vogler and Metaxas 2003, after DeCarlo
/// and Metaxas 2000). Every fit vertex with a reference intensity `c_v` (the
/// first frame's texture where the base mesh's vertex falls) keeps it in this
/// frame's texture `I`: `lambda (1/|F|) sum_v min(rho((I(pi(x_v)) - c_v) / sigma), cap)`,
/// with `pi` the calibrated projection and `rho` Huber's loss. The distance data
/// see the motion along the surface's normals only; this term sees the motion
/// along the skin, across the texture's iso-lines.
#[derive(Debug, Clone, Copy)]
pub struct ImageTerm<'a> {
    /// The camera that took the texture (its calibration, lens distortion included).
    pub camera: &'a Camera,
    /// This frame's texture, smoothed, with its gradient.
    pub frame: &'a TextureFrame,
    /// Reference intensity per rig vertex (`None`: not seen in the first frame).
    pub refs: &'a [Option<f64>],
    /// Weights and limits.
    pub params: &'a ImageParams,
}

/// Which unknowns a fit solves for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unknowns {
    /// Expression parameters and head pose.
    All,
    /// Head pose only (parameters held at their initial values): used to
    /// re-acquire lock.
    PoseOnly,
}

/// Parameters of the per-frame fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FitConfig {
    /// Robust loss of the point-to-plane residuals. Default `Huber { k: 0.5 }`:
    /// quadratic up to 10x the scan noise (0.05 mm), linear beyond, so the
    /// parts of an expression the coarse rig cannot represent do not dominate.
    pub loss: RobustLoss,
    /// Matches with `|r|` above this (mm) are rejected. Default 10 mm: a frame
    /// starts within a few mm of the answer at 30+ fps capture, and a
    /// sequence starting mid-expression has residuals of several mm.
    pub max_distance: f64,
    /// Matches whose nearest scan point is farther than this (mm) are
    /// rejected. Default 15 mm.
    pub max_euclidean: f64,
    /// Reject matches at the rim of the scan / of holes, or off the surface.
    /// Default true.
    pub reject_rim: bool,
    /// Largest angle (degrees) between the posed model normal and the scan
    /// normal. Default 60 (standard ICP normal compatibility).
    pub max_normal_angle_deg: f64,
    /// Largest angle (degrees) between the posed model normal and the
    /// direction to the camera. Default 84: silhouette vertices are seen at a
    /// grazing angle and match the scan's rim.
    pub max_view_angle_deg: f64,
    /// Vertices within this many edge rings of an open boundary (face oval,
    /// inner lips, eyes) are not fitted. Default 1.
    pub boundary_rings: usize,
    /// Weight of the temporal prior toward the previous frame's parameters
    /// (per mm^2 of main-feature motion, relative to the mean squared
    /// residual). Default 1e-5: a parameter's data term is ~1e-3 per mm^2
    /// (its field moves a few % of the fit vertices), so the bias stays ~1 %
    /// of the frame-to-frame change, while parameters without data (half the
    /// face missing) stay at the previous frame. 1e-4 biased single-frame
    /// recovery by 5-40 % (measured).
    pub temporal_weight: f64,
    /// Weight of the prior toward 0 (neutral). Default 1e-6: only keeps
    /// nearly collinear combinations (pull vs stretch, brow raise vs lower)
    /// from drifting.
    pub zero_weight: f64,
    /// Box bounds per parameter. Default: the `lower`/`upper` of
    /// [`PARAMS`](crate::track::kernel::rig::PARAMS).
    pub bounds: [(f64, f64); NUM_PARAMS],
    /// Largest number of LM iterations. Default 30.
    pub max_iterations: usize,
    /// Convergence: an accepted step moving no fit vertex more than this
    /// (mm). Default 1e-3 mm (1/50 of the scan noise).
    pub step_tol: f64,
    /// Convergence: (actual or Gauss-Newton-predicted) energy decrease below
    /// this fraction of the variable part of the energy (the part not made of
    /// rejected matches' constant cost). Default 1e-4.
    pub rel_energy_tol: f64,
    /// Initial Marquardt damping (relative to diag(H)). Default 1e-3.
    pub initial_damping: f64,
    /// Damping increases (x4) per iteration before giving up. Default 8.
    pub max_lm_retries: usize,
    /// Residual (mm) below which an accepted match counts as an inlier in the
    /// quality record. Default 2 mm.
    pub inlier_distance: f64,
}

impl Default for FitConfig {
    fn default() -> Self {
        let mut bounds = [(0.0, 0.0); NUM_PARAMS];
        for (b, p) in bounds.iter_mut().zip(PARAMS.iter()) {
            *b = (p.lower, p.upper);
        }
        Self {
            loss: RobustLoss::Huber { k: 0.5 },
            max_distance: 10.0,
            max_euclidean: 15.0,
            reject_rim: true,
            max_normal_angle_deg: 60.0,
            max_view_angle_deg: 84.0,
            boundary_rings: 1,
            temporal_weight: 1e-5,
            zero_weight: 1e-6,
            bounds,
            max_iterations: 30,
            step_tol: 1e-3,
            rel_energy_tol: 1e-4,
            initial_damping: 1e-3,
            max_lm_retries: 8,
            inlier_distance: 2.0,
        }
    }
}

impl FitConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), TrackError> {
        self.loss.validate().map_err(TrackError::BadParameter)?;
        let pos = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(TrackError::BadParameter(format!("{name} must be finite and positive, got {v}")))
            }
        };
        let nonneg = |name: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(TrackError::BadParameter(format!("{name} must be finite and non-negative, got {v}")))
            }
        };
        pos("max_distance", self.max_distance)?;
        pos("max_euclidean", self.max_euclidean)?;
        pos("inlier_distance", self.inlier_distance)?;
        pos("step_tol", self.step_tol)?;
        pos("initial_damping", self.initial_damping)?;
        nonneg("rel_energy_tol", self.rel_energy_tol)?;
        nonneg("temporal_weight", self.temporal_weight)?;
        nonneg("zero_weight", self.zero_weight)?;
        for (name, a) in
            [("max_normal_angle_deg", self.max_normal_angle_deg), ("max_view_angle_deg", self.max_view_angle_deg)]
        {
            if !(a > 0.0 && a <= 180.0) {
                return Err(TrackError::BadParameter(format!("{name} must be in (0, 180], got {a}")));
            }
        }
        for (k, (lo, hi)) in self.bounds.iter().enumerate() {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(TrackError::BadParameter(format!(
                    "bounds of {} must be finite with lower <= upper, got [{lo}, {hi}]",
                    PARAMS[k].name
                )));
            }
        }
        Ok(())
    }
}

/// Result of one per-frame fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FitResult {
    /// Fitted parameters.
    pub params: Vec<f64>,
    /// Fitted head pose (model frame -> camera frame).
    pub pose: Similarity,
    /// All coarse vertices, posed and deformed (camera frame).
    pub vertices: Vec<[f64; 3]>,
    /// Accepted LM iterations.
    pub iterations: usize,
    /// Stopped by a tolerance (rather than the iteration limit or a failed
    /// damping search with a non-negligible step).
    pub converged: bool,
    /// Final energy.
    pub energy: f64,
    /// Number of fit vertices.
    pub fit_vertices: usize,
    /// Accepted matches with `|r| <= inlier_distance`, over the fit vertices.
    pub inlier_fraction: f64,
    /// RMS point-to-plane residual of those inliers (mm).
    pub rms: f64,
}

struct Lin {
    pos: Vec<[f64; 3]>,
    matches: Vec<ScanMatch>,
    /// Per fit vertex with a reference whose projection falls on usable pixels.
    img: Vec<Option<ImageSample>>,
}

/// The image residual of one fit vertex.
#[derive(Debug, Clone, Copy)]
struct ImageSample {
    /// `(I - c) / sigma`.
    r: f64,
    /// Its gradient per pixel.
    grad: [f64; 2],
    /// Not grazing, and the decoded depth at its pixel agrees with its own (it
    /// is not occluded): a residual takes part in a step only when visible at
    /// the linearisation point, and keeps taking part at the step's trial
    /// point as long as its pixels are usable (a visibility flip under a small
    /// motion must not make the energy jump).
    visible: bool,
}

struct Ctx<'a> {
    rig: &'a CoarseRig,
    scan: &'a ScanDistance,
    cfg: &'a FitConfig,
    idx: &'a [u32],
    prior: &'a [f64],
    cos_normal: f64,
    cos_view: f64,
    cap: f64,
    image: Option<ImageTerm<'a>>,
    /// The image term's visibility tests (depth tolerance, grazing angle).
    visibility: PhotometricParams,
    /// Cost of one image residual at `max_residual` (the trimmed loss's cap).
    img_cap: f64,
}

impl Ctx<'_> {
    fn eval(&self, params: &[f64], pose: &Similarity) -> Result<Lin, TrackError> {
        let e = self.rig.evaluate(params, pose, Some(self.idx), false)?;
        let matches = self.scan.query_many(&e.vertices);
        let img = match &self.image {
            None => Vec::new(),
            Some(t) => {
                let inv_s = 1.0 / t.params.sigma;
                self.idx
                    .par_iter()
                    .zip(&e.vertices)
                    .map(|(&v, x)| {
                        let c = t.refs[v as usize]?;
                        let n = pose.rotation * self.rig.base_normals()[v as usize];
                        let l = photometric::look(t.camera, t.frame, *x, [n.x, n.y, n.z], &self.visibility)?;
                        let g = l.grad;
                        Some(ImageSample {
                            r: (l.val - c) * inv_s,
                            grad: [g[0] * inv_s, g[1] * inv_s],
                            visible: l.visible,
                        })
                    })
                    .collect()
            }
        };
        Ok(Lin { pos: e.vertices, matches, img })
    }

    /// Which fit vertices' image residuals take part in a step linearised at `lin`.
    fn accept_image(&self, lin: &Lin) -> Vec<bool> {
        match &self.image {
            None => Vec::new(),
            Some(t) => {
                lin.img.iter().map(|o| o.is_some_and(|x| x.visible && x.r.abs() <= t.params.max_residual)).collect()
            }
        }
    }

    /// The image term's share of the energy (before the 1/|F|), with the
    /// decisions `active` of the linearisation point.
    fn image_cost(&self, lin: &Lin, active: &[bool]) -> f64 {
        let Some(t) = &self.image else { return 0.0 };
        let loss = RobustLoss::Huber { k: t.params.huber };
        let mut s = 0.0;
        for (row, &a) in active.iter().enumerate() {
            s += match (a, lin.img.get(row).copied().flatten()) {
                (true, Some(x)) => loss.rho(x.r).min(self.img_cap),
                _ => self.img_cap,
            };
        }
        t.params.weight * s
    }

    /// The constant part of the energy: rejected matches and image residuals.
    fn constant_cost(&self, active: &[bool], active_img: &[bool]) -> f64 {
        let rejected = active.iter().filter(|a| !**a).count() as f64;
        let img = match &self.image {
            Some(t) => t.params.weight * self.img_cap * active_img.iter().filter(|a| !**a).count() as f64,
            None => 0.0,
        };
        (self.cap * rejected + img) / active.len() as f64
    }

    /// Whether the match of fit vertex `row` is accepted.
    fn accept(&self, row: usize, lin: &Lin, pose: &Similarity) -> bool {
        let m = &lin.matches[row];
        if !m.signed.is_finite() || m.signed.abs() > self.cfg.max_distance {
            return false;
        }
        if self.cfg.reject_rim && !m.usable() {
            return false;
        }
        if m.euclidean > self.cfg.max_euclidean {
            return false;
        }
        let nm = pose.rotation * self.rig.base_normals()[self.idx[row] as usize];
        if nm.dot(&m.normal) < self.cos_normal {
            return false;
        }
        let x = Vector3::new(lin.pos[row][0], lin.pos[row][1], lin.pos[row][2]);
        let l = x.norm();
        if l > 0.0 && -nm.dot(&x) / l < self.cos_view {
            return false;
        }
        true
    }

    fn prior_energy(&self, params: &[f64]) -> f64 {
        let u = self.rig.unit_mm();
        let mut e = 0.0;
        for k in 0..NUM_PARAMS {
            let a = u[k] * (params[k] - self.prior[k]);
            let b = u[k] * params[k];
            e += self.cfg.temporal_weight * a * a + self.cfg.zero_weight * b * b;
        }
        e
    }

    /// Energy of `lin` with the acceptance decisions `active` (matches) and
    /// `active_img` (image residuals).
    fn energy(&self, lin: &Lin, active: &[bool], active_img: &[bool], params: &[f64]) -> f64 {
        let mut s = 0.0;
        for (row, &a) in active.iter().enumerate() {
            let c = if a {
                // An accepted match keeps its status at the trial point (its
                // rim flag may flip under a small motion; that must not make
                // the energy jump).
                let m = &lin.matches[row];
                if m.signed.is_finite() {
                    self.cfg.loss.rho(m.signed).min(self.cap)
                } else {
                    self.cap
                }
            } else {
                self.cap
            };
            s += c;
        }
        (s + self.image_cost(lin, active_img)) / active.len() as f64 + self.prior_energy(params)
    }

    /// The part of the energy not made of rejected matches' and image
    /// residuals' constant cost.
    fn energy_variable(&self, active: &[bool], active_img: &[bool], energy: f64) -> f64 {
        (energy - self.constant_cost(active, active_img)).max(1e-300)
    }
}

/// Adds one residual's Gauss-Newton row to the lower triangle of `h` and to `g`: the
/// row is `a = dir^T J` (`jr` the vertex's 3 x NUM_VARS Jacobian, row-major), the
/// residual `r`, its IRLS weight `w`. `a` is scratch space.
fn add_row(
    h: &mut DMatrix<f64>,
    g: &mut DVector<f64>,
    a: &mut [f64; NUM_VARS],
    jr: &[f64],
    dir: [f64; 3],
    w: f64,
    r: f64,
) {
    for (j, aj) in a.iter_mut().enumerate() {
        *aj = dir[0] * jr[j] + dir[1] * jr[NUM_VARS + j] + dir[2] * jr[2 * NUM_VARS + j];
    }
    for j in 0..NUM_VARS {
        if a[j] == 0.0 {
            continue;
        }
        let wa = w * a[j];
        g[j] += wa * r;
        for l in 0..=j {
            h[(j, l)] += wa * a[l];
        }
    }
}

fn check_scan_params(params: &[f64], what: &'static str) -> Result<(), TrackError> {
    if params.len() != NUM_PARAMS {
        return Err(TrackError::SizeMismatch { what, expected: NUM_PARAMS, got: params.len() });
    }
    if let Some(i) = params.iter().position(|v| !v.is_finite()) {
        return Err(TrackError::NonFinite { what, index: i });
    }
    Ok(())
}

/// Fits the rig to one scan, starting from `init_params` / `init_pose`, with
/// the temporal prior toward `prior_params` (the previous frame's solution;
/// pass the initial parameters when there is none).
pub fn fit_frame(
    rig: &CoarseRig,
    scan: &ScanDistance,
    init_params: &[f64],
    init_pose: &Similarity,
    prior_params: &[f64],
    unknowns: Unknowns,
    cfg: &FitConfig,
) -> Result<FitResult, TrackError> {
    fit_frame_with_image(rig, scan, None, init_params, init_pose, prior_params, unknowns, cfg)
}

/// [`fit_frame`] with the image term `image` added to the energy (none, or a
/// weight of 0: the same fit).
#[allow(clippy::too_many_arguments)]
pub fn fit_frame_with_image(
    rig: &CoarseRig,
    scan: &ScanDistance,
    image: Option<&ImageTerm<'_>>,
    init_params: &[f64],
    init_pose: &Similarity,
    prior_params: &[f64],
    unknowns: Unknowns,
    cfg: &FitConfig,
) -> Result<FitResult, TrackError> {
    cfg.validate()?;
    let image = match image {
        Some(t) => {
            t.params.validate()?;
            if t.refs.len() != rig.num_vertices() {
                return Err(TrackError::SizeMismatch {
                    what: "image reference intensities",
                    expected: rig.num_vertices(),
                    got: t.refs.len(),
                });
            }
            (t.params.weight > 0.0).then_some(*t)
        }
        None => None,
    };
    check_scan_params(init_params, "initial parameter")?;
    check_scan_params(prior_params, "prior parameter")?;
    validate_pose(init_pose)?;
    let idx = rig.interior_vertices(cfg.boundary_rings);
    if idx.len() < 10 {
        return Err(TrackError::Degenerate(format!("only {} vertices are away from the mesh boundary", idx.len())));
    }
    let ctx = Ctx {
        rig,
        scan,
        cfg,
        idx: &idx,
        prior: prior_params,
        cos_normal: cfg.max_normal_angle_deg.to_radians().cos(),
        cos_view: cfg.max_view_angle_deg.to_radians().cos(),
        cap: cfg.loss.rho(cfg.max_distance),
        image,
        visibility: image.map_or_else(PhotometricParams::default, |t| t.params.visibility()),
        img_cap: image.map_or(0.0, |t| RobustLoss::Huber { k: t.params.huber }.rho(t.params.max_residual)),
    };
    let nf = idx.len();
    let inv_n = 1.0 / nf as f64;
    let mut params: Vec<f64> =
        init_params.iter().zip(cfg.bounds.iter()).map(|(p, (lo, hi))| p.clamp(*lo, *hi)).collect();
    let mut pose = *init_pose;
    let free: Vec<bool> = (0..NUM_VARS).map(|j| unknowns == Unknowns::All || j >= NUM_PARAMS).collect();
    let unit = *rig.unit_mm();

    let mut lin = ctx.eval(&params, &pose)?;
    let mut active: Vec<bool> = (0..nf).map(|r| ctx.accept(r, &lin, &pose)).collect();
    let mut active_img = ctx.accept_image(&lin);
    let mut energy = ctx.energy(&lin, &active, &active_img, &params);
    let mut mu = cfg.initial_damping;
    let mut iterations = 0;
    let mut converged = false;

    for _ in 0..cfg.max_iterations {
        // Gauss-Newton model at the current state.
        let jac = rig.evaluate(&params, &pose, Some(&idx), true)?.jacobian;
        let mut h = DMatrix::<f64>::zeros(NUM_VARS, NUM_VARS);
        let mut g = DVector::<f64>::zeros(NUM_VARS);
        let mut a = [0.0; NUM_VARS];
        for row in 0..nf {
            if !active[row] {
                continue;
            }
            let m = &lin.matches[row];
            let w = cfg.loss.irls_weight(m.signed) * inv_n;
            let jr = &jac[3 * row * NUM_VARS..3 * (row + 1) * NUM_VARS];
            add_row(&mut h, &mut g, &mut a, jr, [m.normal.x, m.normal.y, m.normal.z], w, m.signed);
        }
        if let Some(t) = &ctx.image {
            let loss = RobustLoss::Huber { k: t.params.huber };
            for row in 0..nf {
                let Some(ImageSample { r, grad: gp, .. }) = lin.img[row] else { continue };
                if !active_img[row] {
                    continue;
                }
                let Some(jp) = photometric::projection_jacobian(t.camera, lin.pos[row]) else { continue };
                // Intensity (over sigma) per mm of the vertex's motion.
                let gx = [
                    gp[0] * jp[0][0] + gp[1] * jp[1][0],
                    gp[0] * jp[0][1] + gp[1] * jp[1][1],
                    gp[0] * jp[0][2] + gp[1] * jp[1][2],
                ];
                let w = t.params.weight * loss.irls_weight(r) * inv_n;
                let jr = &jac[3 * row * NUM_VARS..3 * (row + 1) * NUM_VARS];
                add_row(&mut h, &mut g, &mut a, jr, gx, w, r);
            }
        }
        for j in 0..NUM_VARS {
            for l in 0..j {
                h[(l, j)] = h[(j, l)];
            }
        }
        for k in 0..NUM_PARAMS {
            let u2 = unit[k] * unit[k];
            h[(k, k)] += (cfg.temporal_weight + cfg.zero_weight) * u2;
            g[k] += cfg.temporal_weight * u2 * (params[k] - prior_params[k]) + cfg.zero_weight * u2 * params[k];
        }
        // Free set: requested unknowns, minus parameters held at a bound.
        let mut fv: Vec<usize> = Vec::with_capacity(NUM_VARS);
        for j in 0..NUM_VARS {
            if !free[j] {
                continue;
            }
            if j < NUM_PARAMS {
                let (lo, hi) = cfg.bounds[j];
                if (params[j] <= lo && g[j] > 0.0) || (params[j] >= hi && g[j] < 0.0) {
                    continue;
                }
            }
            fv.push(j);
        }
        let m = fv.len();
        if m == 0 {
            converged = true;
            break;
        }
        let mean_diag = fv.iter().map(|&j| h[(j, j)]).sum::<f64>() / m as f64;
        let floor = 1e-12 * mean_diag.max(1e-300);
        let mut accepted = false;
        let mut last_step_mm = f64::INFINITY;
        let mut best_increase = f64::INFINITY;
        for _ in 0..=cfg.max_lm_retries {
            let mut hs = DMatrix::<f64>::zeros(m, m);
            let mut gs = DVector::<f64>::zeros(m);
            for (a_, &ja) in fv.iter().enumerate() {
                gs[a_] = -g[ja];
                for (b_, &jb) in fv.iter().enumerate() {
                    hs[(a_, b_)] = h[(ja, jb)];
                }
                let d = h[(ja, ja)].max(floor);
                hs[(a_, a_)] += mu * d + floor;
            }
            let Some(ch) = hs.cholesky() else {
                mu *= 4.0;
                continue;
            };
            let ds = ch.solve(&gs);
            if ds.iter().any(|v| !v.is_finite()) {
                mu *= 4.0;
                continue;
            }
            let mut delta = [0.0; NUM_VARS];
            for (a_, &j) in fv.iter().enumerate() {
                delta[j] = ds[a_];
            }
            let mut tp = params.clone();
            for k in 0..NUM_PARAMS {
                let (lo, hi) = cfg.bounds[k];
                tp[k] = (params[k] + delta[k]).clamp(lo, hi);
                delta[k] = tp[k] - params[k];
            }
            let mut inc = [0.0; NUM_POSE];
            inc.copy_from_slice(&delta[NUM_PARAMS..]);
            let tpose = apply_pose_increment(&pose, &inc);
            // Largest fit-vertex motion predicted by the linear model.
            let mut step_mm: f64 = 0.0;
            for row in 0..nf {
                let jr = &jac[3 * row * NUM_VARS..3 * (row + 1) * NUM_VARS];
                let mut d2 = 0.0;
                for c in 0..3 {
                    let s: f64 = (0..NUM_VARS).map(|j| jr[c * NUM_VARS + j] * delta[j]).sum();
                    d2 += s * s;
                }
                step_mm = step_mm.max(d2.sqrt());
            }
            last_step_mm = step_mm;
            // Decrease predicted by the (undamped) Gauss-Newton model; the
            // energy carries a factor 2 that `h` and `g` drop.
            let mut gd = 0.0;
            let mut dhd = 0.0;
            for j in 0..NUM_VARS {
                if delta[j] == 0.0 {
                    continue;
                }
                gd += g[j] * delta[j];
                for l in 0..NUM_VARS {
                    dhd += delta[j] * h[(j, l)] * delta[l];
                }
            }
            let predicted = -(2.0 * gd + dhd);
            let variable = ctx.energy_variable(&active, &active_img, energy);
            let tiny = predicted <= cfg.rel_energy_tol * variable;
            let tlin = ctx.eval(&tp, &tpose)?;
            let te = ctx.energy(&tlin, &active, &active_img, &tp);
            if te.is_finite() && te < energy {
                let old = energy;
                params = tp;
                pose = tpose;
                lin = tlin;
                active = (0..nf).map(|r| ctx.accept(r, &lin, &pose)).collect();
                active_img = ctx.accept_image(&lin);
                energy = ctx.energy(&lin, &active, &active_img, &params);
                mu = (mu / 3.0).max(1e-12);
                iterations += 1;
                accepted = true;
                if step_mm < cfg.step_tol || tiny || (old - te) <= cfg.rel_energy_tol * variable {
                    converged = true;
                }
                break;
            }
            best_increase = best_increase.min(te - energy);
            mu *= 4.0;
            if step_mm < cfg.step_tol || tiny {
                // The model predicts no useful decrease: converged up to the
                // resolution of the distance function.
                last_step_mm = 0.0;
                break;
            }
        }
        if !accepted {
            // No decrease: a minimum up to the resolution of the step.
            // No decrease: converged if the step was negligible or the
            // energy is flat to within the resolution of the distance
            // function (nearest-plane switching makes it piecewise).
            converged = last_step_mm < cfg.step_tol
                || best_increase <= cfg.rel_energy_tol * ctx.energy_variable(&active, &active_img, energy);
            break;
        }
        if converged {
            break;
        }
    }

    let mut count = 0usize;
    let mut ss = 0.0;
    for row in 0..nf {
        if ctx.accept(row, &lin, &pose) && lin.matches[row].signed.abs() <= cfg.inlier_distance {
            count += 1;
            ss += lin.matches[row].signed * lin.matches[row].signed;
        }
    }
    let vertices = rig.deform(&params, &pose)?;
    if vertices.iter().flatten().any(|v| !v.is_finite()) || !energy.is_finite() {
        return Err(TrackError::Degenerate("the fit produced non-finite vertices".into()));
    }
    Ok(FitResult {
        params,
        pose,
        vertices,
        iterations,
        converged,
        energy,
        fit_vertices: nf,
        inlier_fraction: count as f64 / nf as f64,
        rms: if count > 0 { (ss / count as f64).sqrt() } else { 0.0 },
    })
}
