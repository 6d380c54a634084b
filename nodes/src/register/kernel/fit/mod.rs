//! Non-rigid registration of a model mesh to a scan with a cubic B-spline FFD,
//! with feature points as hard constraints.
//!
//! # Energy
//!
//! Following Huang, Paragios and Metaxas (MICCAI 2003) and the paper's §3, both
//! shapes are embedded as distance functions and the FFD minimises the sum of
//! squared differences between the two embeddings over a narrow band around
//! the model surface. The model's embedding is known in closed form near its
//! surface: the point `x_i + o n_i` (vertex `x_i`, unit normal `n_i`, offset
//! `o`) has signed distance `o`. These offset points are the paper's "clones
//! positioned coherently in the volumetric embedding". The scan's embedding
//! `D` is the point-to-plane signed distance of [`crate::register::kernel::distance`]. With FFD
//! displacements `d` moving a point `p` to `T(p) = p + W(p) d`, the energy is
//!
//! ```text
//! E(d) = (1/N) sum_s rho(D(T(p_s)) - o_s)  +  lambda * B(d) / V
//! ```
//!
//! over the `N` band samples `p_s = x_i + o_s n_i`, `o_s` in `clone_offsets`.
//! `rho` is the robust loss ([`RobustLoss`]); a sample whose match is rejected
//! (farther than `max_distance`, on the scan rim, across a hole) contributes
//! the constant `rho(max_distance)` so that energies stay comparable when the
//! set of matches changes (a trimmed loss). `B(d)` is the exact bending energy
//! of the FFD, integrated over the lattice cells that contain samples (volume
//! `V`), so that the energy is a density independent of the lattice size.
//!
//! # Solver
//!
//! Levenberg-Marquardt on the Gauss-Newton model with IRLS weights: each step
//! solves `(H + mu m I) delta = -g` where `H = (1/N) sum w_s J_s^T J_s +
//! lambda K / V`, `J_s = n_s^T W(p_s)` (one row of 64 x 3 entries, `n_s` the
//! scan normal at the match), `m` the mean diagonal of `H`. The normal
//! equations are assembled cell by cell (all samples in a lattice cell share
//! the same 64 control points, so each cell contributes one dense 192 x 192
//! block, computed by a matrix product), stored as a sparse lower triangle and
//! factorised by faer's sparse Cholesky (the symbolic analysis is done once per
//! lattice level). Only control points that influence a sample or a
//! constraint are unknowns.
//!
//! Feature points are hard constraints. A constrained vertex moves linearly in
//! `d` (`T(x_c) = x_c + W(x_c) d`), so `T(x_c) = t_c` is a linear equality
//! `A d = b`. Every step solves the equality-constrained problem exactly by
//! the Schur complement of the KKT system: with `Y = H^-1 A^T` and `z = -H^-1
//! g`, the multipliers solve `(A Y) mu = A z - (b - A d)` and the step is
//! `delta = z - Y mu`. The first step of the first level moves onto the
//! constraint set (it is accepted whatever the energy does); later steps stay
//! on it. The refined lattices represent the same deformation exactly, so the
//! constraints stay satisfied across levels.
//!
//! Levels: the lattice starts coarse and is refined (cells halved along every
//! axis whose cells stay above `min_cell_size`, exact B-spline subdivision)
//! `levels - 1` times; each level starts from the
//! previous level's deformation.
//!
//! Determinism: per-sample work runs in parallel on the caller's rayon pool
//! and is collected in order; every sum is then taken sequentially in a fixed
//! order. faer gets `Par::rayon(pool size)` (its supernodal factorisation and
//! triangular solves split work without changing any summation order in our
//! runs; see `solver_par`). The result was bit-identical with 1 and 2 threads
//! in every test and benchmark run.
//!
//! A rejected step is halved (backtracking, no new factorisation) up to
//! `max_lm_retries` times; the damping adapts between iterations.
//!
//! Large levels (at least `solver.pcg_min_unknowns` unknowns) solve the same
//! constrained step iteratively instead: projected conjugate gradients with
//! a multigrid preconditioner over coarser lattices (see the `pcg` module).
//!
//! Tracking: `fit_with_scan` reuses a scan distance function built by the
//! caller; `FitParams::initial` starts from a given deformation (e.g. the
//! previous frame's) and `FitParams::temporal_weight` adds the prior
//! `w |d - d_init|^2 / n` toward it.

use crate::register::kernel::distance::{DistanceError, RobustLoss, ScanDistance, ScanDistanceParams};
use crate::register::kernel::ffd::{FfdError, Lattice, PointWeights, Subdivide};
use crate::register::kernel::rigid::{icp, procrustes, IcpParams, RigidError, ScaleMode, Similarity};
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, SymbolicCholesky, SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side};
use nalgebra::{DMatrix, DVector, Vector3};
use rayon::prelude::*;
use std::fmt;

mod mesh;
mod pcg;
pub mod synthetic;
pub use mesh::{folded_triangles, vertex_normals};
pub use pcg::SolverParams;

/// Errors of the registration.
#[derive(Debug, Clone, PartialEq)]
pub enum RegisterError {
    /// The model mesh is unusable.
    BadModel(String),
    /// A constraint refers to a missing vertex or has a non-finite target.
    BadConstraint { index: usize, reason: String },
    /// A parameter is out of range.
    BadParameter(String),
    /// The scan's distance function could not be built.
    Distance(DistanceError),
    /// The FFD lattice could not be built.
    Ffd(FfdError),
    /// The constraints cannot be met together (e.g. two targets for one
    /// point, or more constraints than the lattice can follow).
    DegenerateConstraints(String),
    /// The linear solver failed.
    Solver(String),
}

impl fmt::Display for RegisterError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RegisterError::BadModel(s) => write!(f, "invalid model mesh: {s}"),
            RegisterError::BadConstraint { index, reason } => {
                write!(f, "feature constraint {index} is invalid: {reason}")
            }
            RegisterError::BadParameter(s) => write!(f, "invalid registration parameter: {s}"),
            RegisterError::Distance(e) => write!(f, "scan distance function: {e}"),
            RegisterError::Ffd(e) => write!(f, "FFD lattice: {e}"),
            RegisterError::DegenerateConstraints(s) => {
                write!(f, "the feature constraints cannot all be met by the FFD: {s}")
            }
            RegisterError::Solver(s) => write!(f, "linear solver failed: {s}"),
        }
    }
}

impl std::error::Error for RegisterError {}

impl From<DistanceError> for RegisterError {
    fn from(e: DistanceError) -> Self {
        RegisterError::Distance(e)
    }
}

impl From<FfdError> for RegisterError {
    fn from(e: FfdError) -> Self {
        RegisterError::Ffd(e)
    }
}

/// How the first (coarsest) lattice is sized.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LatticeStart {
    /// Explicit cell counts per axis.
    Cells([usize; 3]),
    /// Cells of about this size (mm) over the padded model bounding box.
    CellSize(f64),
}

/// Parameters of [`fit`].
#[derive(Debug, Clone, PartialEq)]
pub struct FitParams {
    /// The coarsest lattice. Default: cells of about 40 mm (a face of
    /// 160 x 220 x 100 mm gets 5 x 6 x 3 cells).
    pub lattice: LatticeStart,
    /// Number of lattice levels (each doubles the cells per axis). Default 3,
    /// so the finest cells are about 10 mm.
    pub levels: usize,
    /// Refinement stops along an axis once its cells would become smaller
    /// than this (mm). Default `[4, 4, 25]`: a single-camera scan is a 2.5-D
    /// surface, the band samples span only a few mm in depth, so a fine
    /// lattice along z adds unknowns (and Cholesky fill) without adding
    /// useful freedom; x and y are refined down to the finest level.
    pub min_cell_size: [f64; 3],
    /// Extra margin (mm) around the model's bounding box, on top of the
    /// largest clone offset. Default 5 mm.
    pub padding: f64,
    /// Offsets (mm) of the narrow-band samples along the model normals; 0 is
    /// the surface itself. Default `[-1.5, 0, 1.5]`.
    pub clone_offsets: Vec<f64>,
    /// Use every `sample_stride`-th model vertex as a band sample (1 = all).
    /// Default 1.
    pub sample_stride: usize,
    /// On each level, at most this many band samples per lattice cell are
    /// used (evenly spread, each standing for the ones it replaces). Coarse
    /// cells hold hundreds of samples that add cost but no information.
    /// Default 64 (one per control point of the cell).
    pub max_samples_per_cell: usize,
    /// Weight `lambda` of the bending energy density (mm^4). Default 20.
    pub smoothness: f64,
    /// Robust loss on the distance residuals. Default Huber with k = 1 mm.
    pub loss: RobustLoss,
    /// Matches farther than this (mm) are rejected (trimmed). Default 10 mm.
    pub max_distance: f64,
    /// Reject matches on the scan rim or across holes. Default true.
    pub reject_rim: bool,
    /// Scan distance function parameters.
    pub distance: ScanDistanceParams,
    /// Maximum LM iterations per level. Default 10.
    pub max_iterations: usize,
    /// Stop a level when an accepted step decreases the energy by less than
    /// this fraction of its variable part (the energy less the constant
    /// charged for rejected samples). Default 1e-3.
    pub rel_energy_tol: f64,
    /// Stop a level when no band sample moves more than this (mm) in a step.
    /// Default 0.01 mm.
    pub step_tol: f64,
    /// Initial LM damping, relative to the mean diagonal of H. Default 1e-3.
    pub lm_damping: f64,
    /// Step halvings allowed per iteration (backtracking) before the level
    /// stops. Default 3.
    pub max_lm_retries: usize,
    /// Linear solver of the LM steps (direct or iterative per level).
    pub solver: SolverParams,
    /// Start from this deformation instead of the identity: a lattice and
    /// its control displacements (e.g. the previous frame's
    /// `FitResult::lattice` and `displacements`). The first level then runs
    /// on this lattice and `lattice` is ignored; each further level halves
    /// its cells as usual. Default `None`.
    pub initial: Option<(Lattice, Vec<f64>)>,
    /// Weight `lambda_t` (1/mm^2 after the normalisation below) of the
    /// temporal prior `lambda_t * |d - d_init|^2 / n`, the mean squared
    /// change of the `n` active control displacements with respect to
    /// `initial` (refined exactly to each level), or to no displacement at all
    /// without `initial` (the model as given is the prior: a tracker's start).
    /// Default 0 (off).
    pub temporal_weight: f64,
    /// Weight `tau` (1/mm^2) of `tau * sum_s m_s |(I - n_s n_s^T) u_s|^2 / n`:
    /// the part of each matched surface sample's displacement `u_s` (from the
    /// model as given) that lies along the scan (`n_s` the scan normal at its
    /// match, `m_s` its multiplicity). The distance data see motion along the
    /// normals only, and bending energy is blind to sliding that keeps the
    /// lattice smooth; this term holds the surface where the data leave it
    /// free without resisting its motion along the normals. Default 0 (off).
    pub tangential_weight: f64,
    /// Per model vertex, a factor (>= 0) on `tangential_weight` for the
    /// samples of that vertex (its surface sample and clones): a caller that
    /// knows where sliding is plausible (a tracker, where the scan changed)
    /// frees the surface there and holds it elsewhere. Empty: 1 everywhere.
    pub tangential_vertex_weights: Vec<f64>,
}

impl Default for FitParams {
    fn default() -> Self {
        Self {
            lattice: LatticeStart::CellSize(40.0),
            levels: 3,
            min_cell_size: [4.0, 4.0, 25.0],
            padding: 5.0,
            clone_offsets: vec![-1.5, 0.0, 1.5],
            sample_stride: 1,
            max_samples_per_cell: 64,
            smoothness: 20.0,
            loss: RobustLoss::Huber { k: 1.0 },
            max_distance: 10.0,
            reject_rim: true,
            distance: ScanDistanceParams::default(),
            max_iterations: 10,
            rel_energy_tol: 1e-3,
            step_tol: 1e-2,
            lm_damping: 1e-3,
            max_lm_retries: 3,
            solver: SolverParams::default(),
            initial: None,
            temporal_weight: 0.0,
            tangential_weight: 0.0,
            tangential_vertex_weights: Vec::new(),
        }
    }
}

impl FitParams {
    /// A faster preset for per-frame fine tracking, where the start is
    /// already close (the coarse tracking result): two lattice levels
    /// (finest cells about 20 mm), at most 5 iterations per level and at
    /// most 32 samples per cell.
    pub fn tracking() -> Self {
        Self { levels: 2, max_iterations: 5, max_samples_per_cell: 32, ..Self::default() }
    }

    /// A finer preset: four lattice levels (finest x/y cells about 5 mm),
    /// for expression detail (nose sides, lips, eyelids). The two finest
    /// levels use the iterative solver with the default threshold.
    pub fn detailed() -> Self {
        Self { levels: 4, ..Self::default() }
    }

    fn validate(&self) -> Result<(), RegisterError> {
        let bad = |s: String| Err(RegisterError::BadParameter(s));
        self.solver.validate().map_err(RegisterError::BadParameter)?;
        if !(self.tangential_weight.is_finite() && self.tangential_weight >= 0.0) {
            return bad(format!("tangential_weight must be >= 0, got {}", self.tangential_weight));
        }
        if let Some((i, w)) =
            self.tangential_vertex_weights.iter().enumerate().find(|(_, w)| !(w.is_finite() && **w >= 0.0))
        {
            return bad(format!("tangential_vertex_weights[{i}] must be finite and >= 0, got {w}"));
        }
        if !(self.temporal_weight.is_finite() && self.temporal_weight >= 0.0) {
            return bad(format!("temporal_weight must be >= 0, got {}", self.temporal_weight));
        }
        if let Some((lat, d)) = &self.initial {
            if d.len() != lat.num_params() || d.iter().any(|x| !x.is_finite()) {
                return bad(format!(
                    "initial displacements must be {} finite values, got {}",
                    lat.num_params(),
                    d.len()
                ));
            }
        }
        match self.lattice {
            LatticeStart::Cells(c) if c.contains(&0) => return bad(format!("lattice cells must be >= 1, got {c:?}")),
            LatticeStart::CellSize(s) if !(s.is_finite() && s > 0.0) => {
                return bad(format!("lattice cell size must be positive, got {s}"))
            }
            _ => {}
        }
        if self.levels == 0 || self.levels > 8 {
            return bad(format!("levels must be in 1..=8, got {}", self.levels));
        }
        if self.min_cell_size.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
            return bad(format!("min_cell_size must be >= 0, got {:?}", self.min_cell_size));
        }
        if !(self.padding.is_finite() && self.padding >= 0.0) {
            return bad(format!("padding must be >= 0, got {}", self.padding));
        }
        if self.clone_offsets.is_empty() || self.clone_offsets.iter().any(|o| !o.is_finite()) {
            return bad("clone_offsets must be a non-empty list of finite offsets".into());
        }
        if self.max_samples_per_cell == 0 {
            return bad("max_samples_per_cell must be >= 1".into());
        }
        if self.sample_stride == 0 {
            return bad("sample_stride must be >= 1".into());
        }
        if !(self.smoothness.is_finite() && self.smoothness >= 0.0) {
            return bad(format!("smoothness must be >= 0, got {}", self.smoothness));
        }
        self.loss.validate().map_err(RegisterError::BadParameter)?;
        if !(self.max_distance.is_finite() && self.max_distance > 0.0) {
            return bad(format!("max_distance must be positive, got {}", self.max_distance));
        }
        if !(self.rel_energy_tol.is_finite() && self.rel_energy_tol >= 0.0) {
            return bad("rel_energy_tol must be >= 0".into());
        }
        if !(self.step_tol.is_finite() && self.step_tol >= 0.0) {
            return bad("step_tol must be >= 0".into());
        }
        if !(self.lm_damping.is_finite() && self.lm_damping > 0.0) {
            return bad("lm_damping must be positive".into());
        }
        Ok(())
    }
}

/// Per-level summary.
#[derive(Debug, Clone, PartialEq)]
pub struct LevelReport {
    /// Cells per axis.
    pub cells: [usize; 3],
    /// Control points that were unknowns.
    pub active_nodes: usize,
    /// Lattice cells containing samples.
    pub active_cells: usize,
    /// Accepted iterations.
    pub iterations: usize,
    /// Sparse Cholesky factorisations (one per iteration tried).
    pub factorizations: usize,
    /// Unknowns of the linear system (3 per active control point).
    pub unknowns: usize,
    /// Stored entries of the Cholesky factor (for an iterative level: of
    /// the factor of its coarsest multigrid level).
    pub factor_nonzeros: usize,
    /// Whether the level used the iterative solver (projected PCG).
    pub iterative: bool,
    /// Total CG iterations of the level (0 for a direct level).
    pub cg_iterations: usize,
    /// Unknowns per level of the multigrid hierarchy below an iterative
    /// level (finest first; empty for a direct level).
    pub multigrid_unknowns: Vec<usize>,
    /// Energy at the end of the level.
    pub energy: f64,
}

/// Result of [`fit`].
#[derive(Debug, Clone, PartialEq)]
pub struct FitResult {
    /// Deformed model vertices.
    pub vertices: Vec<[f64; 3]>,
    /// The finest lattice and its control displacements: the deformation.
    pub lattice: Lattice,
    /// Control displacements of `lattice`.
    pub displacements: Vec<f64>,
    /// Total accepted iterations over all levels.
    pub iterations: usize,
    /// Energy at the start and after every accepted iteration (levels
    /// concatenated; the energy is comparable within a level).
    pub energy: Vec<f64>,
    /// Largest distance (mm) between a constrained vertex and its target.
    pub constraint_residual_max: f64,
    /// Fraction of surface samples (offset 0) with a usable match at the end.
    pub inlier_fraction: f64,
    /// Mean absolute signed distance (mm) of the usable surface samples.
    pub mean_abs_distance: f64,
    /// Per-level summaries.
    pub levels: Vec<LevelReport>,
}

/// One band sample.
#[derive(Clone, Copy)]
struct Sample {
    pos: Vector3<f64>,
    /// The model's unit normal at the sample's vertex (toward the camera).
    normal: Vector3<f64>,
    value: f64,
    surface: bool,
    /// Factor on the tangential weight (`FitParams::tangential_vertex_weights`).
    tangential: f64,
}

/// Fits the model to the scan. See the module documentation for the energy
/// and the solver. `constraints` are `(model vertex index, target position)`
/// pairs that the result meets exactly (to solver precision). Runs on the
/// caller's rayon pool; the result does not depend on its size.
pub fn fit(
    model_vertices: &[[f64; 3]],
    model_faces: &[[u32; 3]],
    scan_points: &[[f64; 3]],
    constraints: &[(usize, [f64; 3])],
    params: &FitParams,
) -> Result<FitResult, RegisterError> {
    params.validate()?;
    let scan = ScanDistance::build(scan_points, &params.distance)?;
    fit_with_scan(model_vertices, model_faces, &scan, constraints, params)
}

/// [`fit`] against an already built scan distance function (so a tracker
/// can build it once per frame and reuse it for several fits).
/// `params.distance` is not used.
pub fn fit_with_scan(
    model_vertices: &[[f64; 3]],
    model_faces: &[[u32; 3]],
    scan: &ScanDistance,
    constraints: &[(usize, [f64; 3])],
    params: &FitParams,
) -> Result<FitResult, RegisterError> {
    params.validate()?;
    let normals = vertex_normals(model_vertices, model_faces)?;
    for (i, (v, t)) in constraints.iter().enumerate() {
        if *v >= model_vertices.len() {
            return Err(RegisterError::BadConstraint {
                index: i,
                reason: format!("vertex {v} does not exist (the model has {} vertices)", model_vertices.len()),
            });
        }
        if !t.iter().all(|x| x.is_finite()) {
            return Err(RegisterError::BadConstraint { index: i, reason: "target is not finite".into() });
        }
    }
    // Band samples.
    let tw = &params.tangential_vertex_weights;
    if !tw.is_empty() && tw.len() != model_vertices.len() {
        return Err(RegisterError::BadParameter(format!(
            "tangential_vertex_weights has {} entries for {} model vertices",
            tw.len(),
            model_vertices.len()
        )));
    }
    let mut samples = Vec::new();
    for i in (0..model_vertices.len()).step_by(params.sample_stride) {
        let x = v3(&model_vertices[i]);
        let n = normals[i];
        if n == Vector3::zeros() {
            continue;
        }
        let tangential = tw.get(i).copied().unwrap_or(1.0);
        for &o in &params.clone_offsets {
            samples.push(Sample { pos: x + o * n, normal: n, value: o, surface: o == 0.0, tangential });
        }
    }
    if samples.is_empty() {
        return Err(RegisterError::BadModel("no vertex has a normal (are the faces empty?)".into()));
    }

    // Coarsest lattice.
    let max_off = params.clone_offsets.iter().fold(0.0f64, |a, o| a.max(o.abs()));
    let pad = params.padding + max_off;
    let cells0 = match params.lattice {
        LatticeStart::Cells(c) => c,
        LatticeStart::CellSize(s) => {
            let mut lo = [f64::INFINITY; 3];
            let mut hi = [f64::NEG_INFINITY; 3];
            for p in model_vertices {
                for a in 0..3 {
                    lo[a] = lo[a].min(p[a]);
                    hi[a] = hi[a].max(p[a]);
                }
            }
            let mut c = [1usize; 3];
            for a in 0..3 {
                c[a] = (((hi[a] - lo[a] + 2.0 * pad) / s).ceil() as usize).clamp(1, 64);
            }
            c
        }
    };
    let (mut lattice, mut d) = match &params.initial {
        Some((lat, d0)) => (lat.clone(), d0.clone()),
        None => {
            let lat = Lattice::around_points(model_vertices, cells0, pad)?;
            let n = lat.num_params();
            (lat, vec![0.0; n])
        }
    };
    // The temporal prior's reference, refined along with the lattice.
    let mut d_ref: Option<Vec<f64>> = (params.temporal_weight > 0.0).then(|| d.clone());

    let cons: Vec<(Vector3<f64>, Vector3<f64>)> =
        constraints.iter().map(|(v, t)| (v3(&model_vertices[*v]), v3(t))).collect();

    let mut energy_log = Vec::new();
    let mut levels = Vec::new();
    let mut total_iters = 0;
    let mut first_step_free = !cons.is_empty();
    for level in 0..params.levels {
        if level > 0 {
            let axes: [Subdivide; 3] = std::array::from_fn(|a| {
                if lattice.spacing[a] / 2.0 >= params.min_cell_size[a] {
                    Subdivide::Halve
                } else {
                    Subdivide::Keep
                }
            });
            if let Some(r) = &d_ref {
                d_ref = Some(lattice.refine_axes(r, axes)?.1);
            }
            let (l2, d2) = lattice.refine_axes(&d, axes)?;
            lattice = l2;
            d = d2;
        }
        let report = run_level(
            &lattice,
            &mut d,
            d_ref.as_deref(),
            &samples,
            &cons,
            scan,
            params,
            &mut energy_log,
            &mut first_step_free,
        )?;
        total_iters += report.iterations;
        levels.push(report);
    }

    let vertices = lattice.deform(&d, model_vertices)?;
    if vertices.iter().any(|p| !p.iter().all(|x| x.is_finite())) {
        return Err(RegisterError::Solver("the deformation produced non-finite vertices".into()));
    }
    let constraint_residual_max =
        constraints.iter().map(|(v, t)| (v3(&vertices[*v]) - v3(t)).norm()).fold(0.0, f64::max);
    // Final surface statistics.
    let surf: Vec<[f64; 3]> = samples
        .iter()
        .filter(|s| s.surface)
        .map(|s| {
            let y = lattice.deform_point(&d, &s.pos).unwrap_or(s.pos);
            [y[0], y[1], y[2]]
        })
        .collect();
    let matches = scan.query_many(&surf);
    let mut n_ok = 0usize;
    let mut sum = 0.0;
    for m in &matches {
        if (m.usable() || !params.reject_rim) && m.signed.abs() <= params.max_distance {
            n_ok += 1;
            sum += m.signed.abs();
        }
    }
    Ok(FitResult {
        vertices,
        lattice,
        displacements: d,
        iterations: total_iters,
        energy: energy_log,
        constraint_residual_max,
        inlier_fraction: if matches.is_empty() { 0.0 } else { n_ok as f64 / matches.len() as f64 },
        mean_abs_distance: if n_ok > 0 { sum / n_ok as f64 } else { 0.0 },
        levels,
    })
}

/// Parameters of [`fit_initial`].
#[derive(Debug, Clone, PartialEq)]
pub struct InitialFitParams {
    /// Whether the landmark alignment estimates a scale. Default: estimate
    /// (the generic model and a subject differ in size).
    pub scale: ScaleMode,
    /// Rigid ICP refinement after the landmark alignment.
    pub icp: IcpParams,
    /// The FFD fit.
    pub fit: FitParams,
    /// A landmark whose distance from its target after the similarity alignment
    /// exceeds this (mm) is an outlier (a bad click, or a lift onto a wrong depth):
    /// the worst one is dropped and the alignment refitted, until none exceeds it or
    /// 4 remain. Dropped landmarks are not FFD constraints either. Default 15 mm:
    /// well above the spread a generic model and a subject's face differ by at the
    /// feature points (about 2-6 mm), well below a wrong fringe order (tens of mm).
    pub landmark_outlier_mm: f64,
}

impl Default for InitialFitParams {
    fn default() -> Self {
        Self {
            scale: ScaleMode::Estimate,
            icp: IcpParams::default(),
            fit: FitParams::default(),
            landmark_outlier_mm: 15.0,
        }
    }
}

/// Result of [`fit_initial`].
#[derive(Debug, Clone, PartialEq)]
pub struct InitialFitResult {
    /// Landmark (Procrustes) transform of the model.
    pub landmark_transform: Similarity,
    /// Transform after ICP refinement (applied to the original model).
    pub rigid_transform: Similarity,
    /// ICP iterations.
    pub icp_iterations: usize,
    /// The FFD fit of the rigidly aligned model.
    pub fit: FitResult,
    /// Landmarks dropped as outliers of the alignment: (index into `constraints`,
    /// its distance from its target after the final alignment, mm), in the order
    /// they were dropped.
    pub rejected: Vec<(usize, f64)>,
    /// Largest distance of a kept landmark from its target after the alignment (mm).
    pub landmark_residual_max: f64,
}

/// The initial fit of §3: similarity from the landmark pairs (at least 3),
/// outliers of that alignment dropped one by one (see
/// [`InitialFitParams::landmark_outlier_mm`]), rigid trimmed point-to-plane
/// ICP, then the constrained FFD fit. The kept landmark pairs are also the
/// FFD's hard constraints.
pub fn fit_initial(
    model_vertices: &[[f64; 3]],
    model_faces: &[[u32; 3]],
    scan_points: &[[f64; 3]],
    constraints: &[(usize, [f64; 3])],
    params: &InitialFitParams,
) -> Result<InitialFitResult, RegisterError> {
    for (i, (v, _)) in constraints.iter().enumerate() {
        if *v >= model_vertices.len() {
            return Err(RegisterError::BadConstraint { index: i, reason: format!("vertex {v} does not exist") });
        }
    }
    if params.landmark_outlier_mm.is_nan() || params.landmark_outlier_mm <= 0.0 {
        return Err(RegisterError::BadParameter("landmark_outlier_mm must be positive".into()));
    }
    let rigid_err =
        |e: RigidError| RegisterError::BadConstraint { index: 0, reason: format!("landmark alignment: {e}") };
    // Similarity from the landmarks, dropping the worst outlier until none is left.
    let mut keep: Vec<usize> = (0..constraints.len()).collect();
    let mut rejected = Vec::new();
    let (landmark, residual_max) = loop {
        let src: Vec<[f64; 3]> = keep.iter().map(|&i| model_vertices[constraints[i].0]).collect();
        let dst: Vec<[f64; 3]> = keep.iter().map(|&i| constraints[i].1).collect();
        let t = procrustes(&src, &dst, params.scale).map_err(rigid_err)?;
        let res: Vec<f64> = t.apply_all(&src).iter().zip(&dst).map(|(a, b)| (v3(a) - v3(b)).norm()).collect();
        // The worst (the lowest index among equals, so the choice is deterministic).
        let (w, r) = res.iter().enumerate().fold((0, f64::NEG_INFINITY), |m, (k, &r)| if r > m.1 { (k, r) } else { m });
        if r <= params.landmark_outlier_mm || keep.len() <= 4 {
            break (t, r.max(0.0));
        }
        rejected.push(keep.remove(w));
    };
    let kept: Vec<(usize, [f64; 3])> = keep.iter().map(|&i| constraints[i]).collect();
    let rejected: Vec<(usize, f64)> = rejected
        .into_iter()
        .map(|i| {
            let p = landmark.apply_all(&[model_vertices[constraints[i].0]])[0];
            (i, (v3(&p) - v3(&constraints[i].1)).norm())
        })
        .collect();
    let scan = ScanDistance::build(scan_points, &params.fit.distance)?;
    let icp_res = icp(model_vertices, &scan, &landmark, &params.icp)
        .map_err(|e| RegisterError::BadParameter(format!("ICP: {e}")))?;
    let aligned = icp_res.transform.apply_all(model_vertices);
    let fitted = fit_with_scan(&aligned, model_faces, &scan, &kept, &params.fit)?;
    Ok(InitialFitResult {
        landmark_transform: landmark,
        rigid_transform: icp_res.transform,
        icp_iterations: icp_res.iterations,
        fit: fitted,
        rejected,
        landmark_residual_max: residual_max,
    })
}

fn v3(p: &[f64; 3]) -> Vector3<f64> {
    Vector3::new(p[0], p[1], p[2])
}

/// Everything about one lattice level that does not change between iterations.
struct LevelSystem {
    /// The samples used on this level (ids into the band samples), grouped
    /// by cell; per used sample its multiplicity (how many samples of its
    /// cell it stands for) and its weights on this lattice.
    kept: Vec<u32>,
    mult: Vec<f64>,
    /// Per used sample, its factor on the tangential weight.
    tang: Vec<f64>,
    total_mult: f64,
    weights: Vec<PointWeights>,
    /// Active cells (flat indices, increasing); the used samples of cell
    /// `ci` are `cell_start[ci]..cell_start[ci + 1]`.
    cells: Vec<u32>,
    cell_start: Vec<usize>,
    /// Flat node index -> active index (u32::MAX when inactive).
    active_of: Vec<u32>,
    active_nodes: Vec<u32>,
    /// Block pattern (3x3 blocks, lower triangle by blocks): for each cell,
    /// block position of pair (l, m), m >= l, in pair order.
    cell_blocks: Vec<u32>,
    /// Block pattern by columns: block column `a` holds the blocks
    /// `block_col_ptr[a]..block_col_ptr[a + 1]` (rows `b >= a`, increasing;
    /// the diagonal block first).
    block_col_ptr: Vec<usize>,
    /// Full block-row view for matrix-vector products: row `a` has entries
    /// `row_ptr[a]..row_ptr[a + 1]`, each a block column, the stored block's
    /// position and whether the stored block is used transposed.
    row_ptr: Vec<usize>,
    row_col: Vec<u32>,
    row_pos: Vec<u32>,
    row_transposed: Vec<bool>,
    /// Block row of each stored block (the columns' rows concatenated).
    block_row: Vec<u32>,
    /// Scalar CSC lower-triangle pattern and its value source (only built
    /// for levels solved by Cholesky).
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    scalar_src: Vec<u32>,
    symbolic: Option<SymbolicCholesky<usize>>,
    /// Scale of the bending term (lambda / V).
    bend_scale: f64,
    /// Bending matrix of one cell (one component), scaled by lambda / V.
    bend: Vec<f64>,
    /// Constant block values of the bending term.
    bend_blocks: Vec<f64>,
    /// Constraint weights on this lattice.
    cons_weights: Vec<PointWeights>,
}

#[cfg(test)]
fn build_level(
    lattice: &Lattice,
    samples: &[Sample],
    cons: &[(Vector3<f64>, Vector3<f64>)],
    lambda: f64,
    max_per_cell: usize,
) -> Result<LevelSystem, RegisterError> {
    build_level_opts(lattice, samples, cons, lambda, max_per_cell, &LevelOptions::default())
}

/// Options of [`build_level_opts`] used by the multigrid hierarchy.
struct LevelOptions<'a> {
    /// Multiplicity of each input sample (default 1).
    sample_mult: Option<&'a [f64]>,
    /// Override of the total multiplicity (the `N` of the energy).
    total_mult: Option<f64>,
    /// Override of the bending scale `lambda / V`.
    bend_scale: Option<f64>,
    /// Build the scalar pattern and the symbolic Cholesky.
    symbolic: bool,
}

impl Default for LevelOptions<'_> {
    fn default() -> Self {
        Self { sample_mult: None, total_mult: None, bend_scale: None, symbolic: true }
    }
}

fn build_level_opts(
    lattice: &Lattice,
    samples: &[Sample],
    cons: &[(Vector3<f64>, Vector3<f64>)],
    lambda: f64,
    max_per_cell: usize,
    opts: &LevelOptions,
) -> Result<LevelSystem, RegisterError> {
    let in_mult = |s: u32| opts.sample_mult.map_or(1.0, |m| m[s as usize]);
    let all_weights: Vec<PointWeights> = samples.par_iter().map(|s| lattice.weights(&s.pos)).collect();
    let weights = &all_weights;
    let cons_weights: Vec<PointWeights> = cons.iter().map(|(x, _)| lattice.weights(x)).collect();
    let nc = lattice.num_cells();
    // Group samples by cell (counting sort keeps sample order inside a cell).
    let mut count = vec![0usize; nc + 1];
    for w in weights.iter() {
        count[w.cell as usize + 1] += 1;
    }
    let mut is_active_cell = vec![false; nc];
    for w in weights.iter().chain(cons_weights.iter()) {
        is_active_cell[w.cell as usize] = true;
    }
    let cells: Vec<u32> = (0..nc as u32).filter(|c| is_active_cell[*c as usize]).collect();
    let mut start_all = vec![0usize; nc + 1];
    for c in 0..nc {
        start_all[c + 1] = start_all[c] + count[c + 1];
    }
    let mut fill = start_all.clone();
    let mut sorted = vec![0u32; weights.len()];
    for (i, w) in weights.iter().enumerate() {
        sorted[fill[w.cell as usize]] = i as u32;
        fill[w.cell as usize] += 1;
    }
    // Keep at most `max_per_cell` samples per cell, evenly spread in sample
    // order, each standing for count / kept samples.
    let mut cell_start = Vec::with_capacity(cells.len() + 1);
    let mut kept = Vec::with_capacity(weights.len());
    let mut mult = Vec::with_capacity(weights.len());
    cell_start.push(0);
    for &c in &cells {
        let c = c as usize;
        let all = &sorted[start_all[c]..start_all[c + 1]];
        if all.len() <= max_per_cell {
            kept.extend_from_slice(all);
            mult.extend(all.iter().map(|&s| in_mult(s)));
        } else {
            // Each kept sample stands for its share of the cell's total
            // multiplicity.
            let cell_total: f64 = all.iter().map(|&s| in_mult(s)).sum();
            let picked: Vec<u32> = (0..max_per_cell).map(|k| all[k * all.len() / max_per_cell]).collect();
            let picked_total: f64 = picked.iter().map(|&s| in_mult(s)).sum();
            let f = cell_total / picked_total;
            for s in picked {
                kept.push(s);
                mult.push(f * in_mult(s));
            }
        }
        cell_start.push(kept.len());
    }
    let total_mult: f64 = opts.total_mult.unwrap_or_else(|| mult.iter().sum());
    let weights: Vec<PointWeights> = kept.iter().map(|&s| all_weights[s as usize]).collect();

    // Active nodes.
    let nn = lattice.num_nodes();
    let cell_coord = |c: u32| {
        let c = c as usize;
        let cx = lattice.cells[0];
        let cy = lattice.cells[1];
        [c % cx, (c / cx) % cy, c / (cx * cy)]
    };
    let mut active_of = vec![u32::MAX; nn];
    for &c in &cells {
        for n in lattice.cell_nodes(cell_coord(c)) {
            active_of[n as usize] = 0;
        }
    }
    let mut active_nodes = Vec::new();
    for (n, slot) in active_of.iter_mut().enumerate() {
        if *slot == 0 {
            *slot = active_nodes.len() as u32;
            active_nodes.push(n as u32);
        }
    }
    let na = active_nodes.len();

    // Block pattern: for each active node (block column a), the sorted block
    // rows b >= a that share a cell with it.
    let mut cols: Vec<Vec<u32>> = vec![Vec::new(); na];
    for &c in &cells {
        let nodes = lattice.cell_nodes(cell_coord(c));
        for l in 0..64 {
            let a = active_of[nodes[l] as usize];
            for m in l..64 {
                cols[a as usize].push(active_of[nodes[m] as usize]);
            }
        }
    }
    let mut block_col_ptr = vec![0usize; na + 1];
    for (a, col) in cols.iter_mut().enumerate() {
        col.sort_unstable();
        col.dedup();
        block_col_ptr[a + 1] = block_col_ptr[a] + col.len();
    }
    let n_blocks = block_col_ptr[na];
    let block_pos = |a: u32, b: u32, cols: &Vec<Vec<u32>>| -> u32 {
        let col = &cols[a as usize];
        let k = col.binary_search(&b).expect("block in pattern");
        (block_col_ptr[a as usize] + k) as u32
    };
    let mut cell_blocks = Vec::with_capacity(cells.len() * 2080);
    for &c in &cells {
        let nodes = lattice.cell_nodes(cell_coord(c));
        for l in 0..64 {
            let a = active_of[nodes[l] as usize];
            for m in l..64 {
                cell_blocks.push(block_pos(a, active_of[nodes[m] as usize], &cols));
            }
        }
    }

    let block_row: Vec<u32> = cols.iter().flatten().copied().collect();
    // Full block-row view: block (b, a), b >= a, at `pos` serves row b
    // directly and row a (when b != a) transposed.
    let mut row_count = vec![0usize; na + 1];
    for a in 0..na {
        for &b in &cols[a] {
            row_count[b as usize + 1] += 1;
            if b as usize != a {
                row_count[a + 1] += 1;
            }
        }
    }
    let mut row_ptr = vec![0usize; na + 1];
    for a in 0..na {
        row_ptr[a + 1] = row_ptr[a] + row_count[a + 1];
    }
    let n_ent = row_ptr[na];
    let mut row_fill = row_ptr.clone();
    let mut row_col = vec![0u32; n_ent];
    let mut row_pos = vec![0u32; n_ent];
    let mut row_transposed = vec![false; n_ent];
    for a in 0..na {
        for (k, &b) in cols[a].iter().enumerate() {
            let pos = (block_col_ptr[a] + k) as u32;
            let e = row_fill[b as usize];
            row_fill[b as usize] += 1;
            row_col[e] = a as u32;
            row_pos[e] = pos;
            if b as usize != a {
                let e = row_fill[a];
                row_fill[a] += 1;
                row_col[e] = b;
                row_pos[e] = pos;
                row_transposed[e] = true;
            }
        }
    }
    drop(cols);

    // Bending term, scaled by lambda / V (V = volume of the active cells).
    let cell_vol = lattice.spacing[0] * lattice.spacing[1] * lattice.spacing[2];
    let vol = cell_vol * cells.len().max(1) as f64;
    let scale = opts.bend_scale.unwrap_or(lambda / vol);
    let bend: Vec<f64> = lattice.cell_bending_matrix().into_iter().map(|k| k * scale).collect();
    let mut bend_blocks = vec![0.0; 9 * n_blocks];
    for ci in 0..cells.len() {
        let cb = &cell_blocks[ci * 2080..(ci + 1) * 2080];
        let mut p = 0;
        for l in 0..64 {
            for m in l..64 {
                let pos = cb[p] as usize;
                p += 1;
                let k = bend[l * 64 + m];
                for c in 0..3 {
                    bend_blocks[9 * pos + 4 * c] += k;
                }
            }
        }
    }
    let tang: Vec<f64> = kept.iter().map(|&s| samples[s as usize].tangential).collect();
    let mut sys = LevelSystem {
        kept,
        mult,
        tang,
        total_mult,
        weights,
        cells,
        cell_start,
        active_of,
        active_nodes,
        cell_blocks,
        block_col_ptr,
        block_row,
        row_ptr,
        row_col,
        row_pos,
        row_transposed,
        col_ptr: Vec::new(),
        row_idx: Vec::new(),
        scalar_src: Vec::new(),
        symbolic: None,
        bend_scale: scale,
        bend,
        bend_blocks,
        cons_weights,
    };
    if opts.symbolic {
        symbolic_for(lattice, &mut sys)?;
    }
    Ok(sys)
}

/// Builds the scalar lower-triangle pattern of a level and its symbolic
/// Cholesky (geometric nested-dissection order).
fn symbolic_for(lattice: &Lattice, sys: &mut LevelSystem) -> Result<(), RegisterError> {
    let na = sys.active_nodes.len();
    let block_col_ptr = &sys.block_col_ptr;
    // Scalar CSC (lower triangle). Block (b, a) entry (c1, c2) is
    // H[3b + c1, 3a + c2] and lives at block value 9 * pos + 3 * c1 + c2.
    let n = 3 * na;
    let mut col_ptr = vec![0usize; n + 1];
    let mut row_idx = Vec::new();
    let mut scalar_src = Vec::new();
    for a in 0..na {
        for c2 in 0..3 {
            for pos in block_col_ptr[a]..block_col_ptr[a + 1] {
                let b = sys.block_row[pos];
                for c1 in 0..3 {
                    if b as usize == a && c1 < c2 {
                        continue;
                    }
                    row_idx.push(3 * b as usize + c1);
                    scalar_src.push((9 * pos + 3 * c1 + c2) as u32);
                }
            }
            col_ptr[3 * a + c2 + 1] = row_idx.len();
        }
    }
    let sym = SymbolicSparseColMat::new_checked(n, n, col_ptr.clone(), None, row_idx.clone());
    // Fill-reducing order: geometric nested dissection of the lattice.
    let dims = lattice.dims();
    let coords: Vec<[usize; 3]> = sys
        .active_nodes
        .iter()
        .map(|&nd| {
            let nd = nd as usize;
            [nd % dims[0], (nd / dims[0]) % dims[1], nd / (dims[0] * dims[1])]
        })
        .collect();
    let mut node_order = Vec::with_capacity(na);
    nested_dissection(&coords, (0..na as u32).collect(), &mut node_order);
    let mut fwd = Vec::with_capacity(n);
    for &a in &node_order {
        for c in 0..3 {
            fwd.push(3 * a as usize + c);
        }
    }
    let mut inv = vec![0usize; n];
    for (i, &f) in fwd.iter().enumerate() {
        inv[f] = i;
    }
    let symbolic = factorize_symbolic_cholesky(
        sym.as_ref(),
        Side::Lower,
        SymmetricOrdering::Custom(faer::perm::PermRef::new_checked(&fwd, &inv, n)),
        CholeskySymbolicParams::default(),
    )
    .map_err(|e| RegisterError::Solver(format!("symbolic Cholesky: {e:?}")))?;
    sys.col_ptr = col_ptr;
    sys.row_idx = row_idx;
    sys.scalar_src = scalar_src;
    sys.symbolic = Some(symbolic);
    Ok(())
}

/// Geometric nested dissection of lattice nodes (indices into `coords`):
/// nodes interact when they are at most 3 apart along every axis, so a slab
/// 3 nodes thick separates the two halves of a box. Appends the elimination
/// order to `out`: both halves recursively, then the separator.
fn nested_dissection(coords: &[[usize; 3]], nodes: Vec<u32>, out: &mut Vec<u32>) {
    if nodes.len() <= 48 {
        out.extend_from_slice(&nodes);
        return;
    }
    let mut lo = [usize::MAX; 3];
    let mut hi = [0usize; 3];
    for &a in &nodes {
        for ax in 0..3 {
            lo[ax] = lo[ax].min(coords[a as usize][ax]);
            hi[ax] = hi[ax].max(coords[a as usize][ax]);
        }
    }
    let ax = (0..3).max_by_key(|&ax| (hi[ax] - lo[ax], 3 - ax)).unwrap_or(0);
    if hi[ax] - lo[ax] < 7 {
        out.extend_from_slice(&nodes);
        return;
    }
    let mid = (lo[ax] + hi[ax]) / 2;
    let (mut left, mut right, mut sep) = (Vec::new(), Vec::new(), Vec::new());
    for a in nodes {
        let c = coords[a as usize][ax];
        if c + 1 < mid {
            left.push(a);
        } else if c > mid + 1 {
            right.push(a);
        } else {
            sep.push(a);
        }
    }
    nested_dissection(coords, left, out);
    nested_dissection(coords, right, out);
    out.extend_from_slice(&sep);
}

/// Per-sample evaluation at the current displacements.
#[derive(Clone, Copy)]
struct Eval {
    /// Residual `D(T(p)) - o`.
    r: f64,
    /// The match is used: not on the rim or across a hole (when rejected
    /// there) and within `max_distance`.
    usable: bool,
    normal: Vector3<f64>,
    /// The match is along the sample's camera ray (the line-of-sight fallback).
    sight: bool,
    /// Deformed sample position.
    pos: Vector3<f64>,
    /// The sample's displacement by the lattice (`pos` minus its rest position).
    u: Vector3<f64>,
}

fn evaluate(sys: &LevelSystem, samples: &[Sample], d: &[f64], scan: &ScanDistance, params: &FitParams) -> Vec<Eval> {
    evaluate_against(sys, samples, d, scan, params, None)
}

/// [`evaluate`], at an LM trial point when `kinds` holds the linearisation
/// point's evaluation: each sample then keeps the kind of match it had there.
/// A line-of-sight match is evaluated along the sample's new ray (the full
/// cap, `max_distance`, when the ray no longer sees a decoded point within
/// the limits), a nearest-point match without the fallback. Otherwise a step
/// could lower the energy by moving samples from their ray match onto a rim
/// point's plane, whose rejection the trial does not see.
fn evaluate_against(
    sys: &LevelSystem,
    samples: &[Sample],
    d: &[f64],
    scan: &ScanDistance,
    params: &FitParams,
    kinds: Option<&[Eval]>,
) -> Vec<Eval> {
    sys.kept
        .par_iter()
        .zip(sys.weights.par_iter())
        .enumerate()
        .map(|(i, (&k, w))| {
            let s = &samples[k as usize];
            let u = crate::register::kernel::ffd::apply_weights(w, d);
            let y = s.pos + u;
            let m = match kinds.map(|e| &e[i]) {
                None => scan.query_or_along_ray(&y, &s.normal),
                Some(e) if !e.sight => scan.query(&y),
                Some(e) => match scan.query_along_ray(&y, f64::NAN, Some(&s.normal)) {
                    Some(m) => m,
                    None => {
                        return Eval { r: params.max_distance, usable: false, normal: e.normal, pos: y, u, sight: true }
                    }
                },
            };
            let r = m.signed - s.value;
            let usable = (!params.reject_rim || m.usable()) && r.abs() <= params.max_distance;
            Eval { r, usable, normal: m.normal, pos: y, u, sight: m.line_of_sight }
        })
        .collect()
}

/// Energy of an evaluation, with the rejection decisions taken from `mask`
/// (the evaluation itself, or the linearisation point of an LM trial, so
/// that a trial is not judged by matches that merely changed status). The
/// residual is clamped at `max_distance`, where the loss meets the constant
/// charged for rejected samples. Sequential sum in sample order. Returns
/// (total, constant part from rejected samples).
fn energy(
    sys: &LevelSystem,
    lattice: &Lattice,
    evals: &[Eval],
    mask: &[Eval],
    d: &[f64],
    params: &FitParams,
) -> (f64, f64) {
    let cap = params.loss.rho(params.max_distance);
    let tau = params.tangential_weight;
    let mut data = 0.0;
    let mut rejected = 0.0;
    for (((e, m), &w), &t) in evals.iter().zip(mask.iter()).zip(sys.mult.iter()).zip(sys.tang.iter()) {
        if m.usable {
            data += w * params.loss.rho(e.r.clamp(-params.max_distance, params.max_distance));
            if tau > 0.0 {
                data += w * tau * t * tangential(&m.normal, &e.u).norm_squared();
            }
        } else {
            rejected += w;
        }
    }
    let n = sys.total_mult;
    let fixed = cap * rejected / n;
    (data / n + fixed + bending(sys, lattice, d), fixed)
}

/// The part of displacement `u` along the plane with normal `n`: `(I - n n^T) u`.
fn tangential(n: &Vector3<f64>, u: &Vector3<f64>) -> Vector3<f64> {
    u - n * n.dot(u)
}

/// Scaled bending energy over the active cells.
fn bending(sys: &LevelSystem, lattice: &Lattice, d: &[f64]) -> f64 {
    let cx = lattice.cells[0];
    let cy = lattice.cells[1];
    let mut e = 0.0;
    for &c in &sys.cells {
        let c = c as usize;
        let nodes = lattice.cell_nodes([c % cx, (c / cx) % cy, c / (cx * cy)]);
        for comp in 0..3 {
            let mut v = [0.0; 64];
            for l in 0..64 {
                v[l] = d[nodes[l] as usize * 3 + comp];
            }
            for l in 0..64 {
                if v[l] == 0.0 {
                    continue;
                }
                let row = &sys.bend[l * 64..(l + 1) * 64];
                let mut s = 0.0;
                for m in 0..64 {
                    s += row[m] * v[m];
                }
                e += v[l] * s;
            }
        }
    }
    e
}

/// Assembled normal equations: block values of H and the gradient g over the
/// active unknowns.
///
/// A sample's Jacobian row is `n^T (x) w` (scan normal times its 64 B-spline
/// weights), so its contribution to the block of nodes (l, m) is
/// `omega w_l w_m n n^T`. Cells are processed in parallel in fixed chunks,
/// each into its own buffer, and the buffers are added in cell order.
fn assemble(
    sys: &LevelSystem,
    lattice: &Lattice,
    evals: &[Eval],
    d: &[f64],
    params: &FitParams,
) -> (Vec<f64>, Vec<f64>) {
    let inv_n = 1.0 / sys.total_mult;
    let na = sys.active_nodes.len();
    let mut blocks = sys.bend_blocks.clone();
    let mut g = vec![0.0; 3 * na];
    let cx = lattice.cells[0];
    let cy = lattice.cells[1];
    let chunk = 32;
    let ncell = sys.cells.len();
    let mut start = 0;
    while start < ncell {
        let end = (start + chunk).min(ncell);
        let locals: Vec<Option<(Vec<f64>, [f64; 192])>> = (start..end)
            .into_par_iter()
            .map(|ci| {
                let used: Vec<usize> =
                    (sys.cell_start[ci]..sys.cell_start[ci + 1]).filter(|&s| evals[s].usable).collect();
                if used.is_empty() {
                    return None;
                }
                let m = used.len();
                // U: 64 x m weights; C: (6 * 64) x m, block k = U scaled by
                // the k-th unique entry of omega n n^T per sample. Then
                // C U^T stacks the six 64 x 64 matrices sum_i c_ik w_i w_i^T.
                let mut u = DMatrix::<f64>::zeros(64, m);
                let mut cm = DMatrix::<f64>::zeros(384, m);
                let mut gl = [0.0; 192];
                for (i, &s) in used.iter().enumerate() {
                    let e = &evals[s];
                    let om = params.loss.irls_weight(e.r) * inv_n * sys.mult[s];
                    let n = e.normal;
                    let mut c = [
                        om * n[0] * n[0],
                        om * n[1] * n[0],
                        om * n[1] * n[1],
                        om * n[2] * n[0],
                        om * n[2] * n[1],
                        om * n[2] * n[2],
                    ];
                    // The tangential term: tau (I - n n^T) in the same six entries,
                    // its (half) gradient tau w (I - n n^T) u below.
                    let ta = params.tangential_weight * inv_n * sys.mult[s] * sys.tang[s];
                    let tg = if ta > 0.0 {
                        let p = [
                            1.0 - n[0] * n[0],
                            -n[1] * n[0],
                            1.0 - n[1] * n[1],
                            -n[2] * n[0],
                            -n[2] * n[1],
                            1.0 - n[2] * n[2],
                        ];
                        for k in 0..6 {
                            c[k] += ta * p[k];
                        }
                        ta * tangential(&n, &e.u)
                    } else {
                        Vector3::zeros()
                    };
                    let w = &sys.weights[s].w;
                    let orr = om * e.r;
                    let ucol = u.column_mut(i);
                    let uslice = ucol.data.into_slice_mut();
                    uslice.copy_from_slice(w);
                    let ccol = cm.column_mut(i);
                    let cs = ccol.data.into_slice_mut();
                    for k in 0..6 {
                        for l in 0..64 {
                            cs[64 * k + l] = c[k] * w[l];
                        }
                    }
                    for l in 0..64 {
                        let wl = orr * w[l];
                        gl[3 * l] += wl * n[0] + w[l] * tg[0];
                        gl[3 * l + 1] += wl * n[1] + w[l] * tg[1];
                        gl[3 * l + 2] += wl * n[2] + w[l] * tg[2];
                    }
                }
                let prod = &cm * u.transpose();
                // Repack the lower pairs (l <= m) x 6 entries.
                let mut h = vec![0.0; 2080 * 6];
                let mut p = 0;
                for l in 0..64 {
                    for mm in l..64 {
                        for k in 0..6 {
                            h[6 * p + k] = prod[(64 * k + mm, l)];
                        }
                        p += 1;
                    }
                }
                Some((h, gl))
            })
            .collect();
        for (k, loc) in locals.into_iter().enumerate() {
            let ci = start + k;
            let c = sys.cells[ci] as usize;
            let nodes = lattice.cell_nodes([c % cx, (c / cx) % cy, c / (cx * cy)]);
            let cb = &sys.cell_blocks[ci * 2080..(ci + 1) * 2080];
            if let Some((h, gl)) = loc {
                for (p, &bp) in cb.iter().enumerate() {
                    let pos = bp as usize * 9;
                    let hp = &h[6 * p..6 * p + 6];
                    // Symmetric 3x3 block from its 6 unique entries.
                    let bl = &mut blocks[pos..pos + 9];
                    bl[0] += hp[0];
                    bl[1] += hp[1];
                    bl[2] += hp[3];
                    bl[3] += hp[1];
                    bl[4] += hp[2];
                    bl[5] += hp[4];
                    bl[6] += hp[3];
                    bl[7] += hp[4];
                    bl[8] += hp[5];
                }
                for l in 0..64 {
                    let a = sys.active_of[nodes[l] as usize] as usize;
                    for c1 in 0..3 {
                        g[3 * a + c1] += gl[3 * l + c1];
                    }
                }
            }
            // Bending gradient K d for this cell.
            for comp in 0..3 {
                let mut v = [0.0; 64];
                for l in 0..64 {
                    v[l] = d[nodes[l] as usize * 3 + comp];
                }
                if v.iter().all(|x| *x == 0.0) {
                    continue;
                }
                for (l, &node) in nodes.iter().enumerate() {
                    let row = &sys.bend[l * 64..(l + 1) * 64];
                    let mut s = 0.0;
                    for m in 0..64 {
                        s += row[m] * v[m];
                    }
                    let a = sys.active_of[node as usize] as usize;
                    g[3 * a + comp] += s;
                }
            }
        }
        start = end;
    }
    (blocks, g)
}

/// Solves the damped, equality-constrained step. Returns the step over the
/// active unknowns.
#[allow(clippy::too_many_arguments)]
fn constrained_step(
    sys: &LevelSystem,
    blocks: &[f64],
    g: &[f64],
    mu: f64,
    cons_rhs: &[f64],
    l_values: &mut Vec<f64>,
) -> Result<Vec<f64>, RegisterError> {
    let n = 3 * sys.active_nodes.len();
    factorize_into(sys, blocks, mu, l_values)?;
    let symbolic = symbolic_of(sys)?;
    let nc = sys.cons_weights.len();
    let ncols = 1 + 3 * nc;
    let par = solver_par();
    let req = symbolic.solve_in_place_scratch::<f64>(ncols, par);
    let mut mem = MemBuffer::try_new(req)
        .map_err(|_| RegisterError::Solver("out of memory for the Cholesky workspace".into()))?;
    let stack = MemStack::new(&mut mem);
    // With H = P^T L L^T P: forward-solve X = L^-1 P [-g | A^T] (one column
    // for the gradient, 3 per constraint). Then S = A H^-1 A^T = X_A^T X_A,
    // A z = X_A^T x_g, and the step is P^T L^-T (x_g - X_A mu).
    let mut rhs = vec![0.0; n * ncols];
    for i in 0..n {
        rhs[i] = -g[i];
    }
    for (j, pw) in sys.cons_weights.iter().enumerate() {
        for c in 0..3 {
            let col = 1 + 3 * j + c;
            for l in 0..64 {
                let act = sys.active_of[pw.nodes[l] as usize] as usize;
                rhs[col * n + 3 * act + c] += pw.w[l];
            }
        }
    }
    let perm_fwd: Option<Vec<usize>> = symbolic.perm().map(|p| p.arrays().0.to_vec());
    let perm_inv: Option<Vec<usize>> = symbolic.perm().map(|p| p.arrays().1.to_vec());
    let mut x = vec![0.0; n * ncols];
    for col in 0..ncols {
        let src = &rhs[col * n..(col + 1) * n];
        let dst = &mut x[col * n..(col + 1) * n];
        match &perm_fwd {
            Some(f) => {
                for i in 0..n {
                    dst[i] = src[f[i]];
                }
            }
            None => dst.copy_from_slice(src),
        }
    }
    drop(rhs);
    triangular(sys, l_values, &mut x, n, ncols, Tri::Forward, par, stack);
    let m = 3 * nc;
    let mut y = x[0..n].to_vec();
    if m > 0 {
        let xa = |k: usize| &x[(1 + k) * n..(2 + k) * n];
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).fold(0.0, |s, (p, q)| s + p * q);
        let mut s_mat = DMatrix::<f64>::zeros(m, m);
        for k in 0..m {
            for i in 0..=k {
                let v = dot(xa(i), xa(k));
                s_mat[(i, k)] = v;
                s_mat[(k, i)] = v;
            }
        }
        let rhs_mu = DVector::from_iterator(m, (0..m).map(|i| dot(xa(i), &y) - cons_rhs[i]));
        let chol = s_mat.cholesky().ok_or_else(|| {
            RegisterError::DegenerateConstraints(
                "the constraint system is singular (duplicate or conflicting feature points?)".into(),
            )
        })?;
        let mu_v = chol.solve(&rhs_mu);
        for k in 0..m {
            let f = mu_v[k];
            let col = xa(k);
            for i in 0..n {
                y[i] -= f * col[i];
            }
        }
    }
    triangular(sys, l_values, &mut y, n, 1, Tri::Backward, par, stack);
    let mut step = vec![0.0; n];
    match &perm_inv {
        Some(inv) => {
            for i in 0..n {
                step[i] = y[inv[i]];
            }
        }
        None => step.copy_from_slice(&y),
    }
    Ok(step)
}

fn symbolic_of(sys: &LevelSystem) -> Result<&SymbolicCholesky<usize>, RegisterError> {
    sys.symbolic.as_ref().ok_or_else(|| RegisterError::Solver("no symbolic factorisation for this level".into()))
}

/// Numeric Cholesky of `H + mu I` (H from its block values) into `l_values`.
fn factorize_into(sys: &LevelSystem, blocks: &[f64], mu: f64, l_values: &mut Vec<f64>) -> Result<(), RegisterError> {
    let symbolic = symbolic_of(sys)?;
    let n = 3 * sys.active_nodes.len();
    let mut vals: Vec<f64> = sys.scalar_src.iter().map(|&s| blocks[s as usize]).collect();
    // Damping on the diagonal (the first stored entry of each column is its
    // diagonal: rows are sorted and the diagonal block comes first).
    for j in 0..n {
        let k = sys.col_ptr[j];
        debug_assert_eq!(sys.row_idx[k], j);
        vals[k] += mu;
    }
    let a = SparseColMatRef::new(SymbolicSparseColMatRef::new_checked(n, n, &sys.col_ptr, None, &sys.row_idx), &vals);
    l_values.resize(symbolic.len_val(), 0.0);
    let par = solver_par();
    let req = symbolic.factorize_numeric_llt_scratch::<f64>(par, Default::default());
    let mut mem = MemBuffer::try_new(req)
        .map_err(|_| RegisterError::Solver("out of memory for the Cholesky workspace".into()))?;
    let stack = MemStack::new(&mut mem);
    symbolic
        .factorize_numeric_llt::<f64>(
            l_values,
            a,
            Side::Lower,
            LltRegularization::default(),
            par,
            stack,
            Default::default(),
        )
        .map_err(|e| RegisterError::Solver(format!("normal equations not positive definite: {e:?}")))?;
    Ok(())
}

/// Numeric Cholesky of `H + mu I`; returns the factor values.
fn factorize(sys: &LevelSystem, blocks: &[f64], mu: f64) -> Result<Vec<f64>, RegisterError> {
    let mut lv = Vec::new();
    factorize_into(sys, blocks, mu, &mut lv)?;
    Ok(lv)
}

/// Solves `(H + mu I) x = b` in place with a factor from `factorize`
/// (`x` holds `b` on entry). A level without a factorisation leaves `x`
/// unchanged.
fn solve_factored(sys: &LevelSystem, l_values: &[f64], x: &mut [f64]) {
    solve_factored_multi(sys, l_values, x, 1);
}

/// `solve_factored` for `ncols` right-hand sides stored column-major.
fn solve_factored_multi(sys: &LevelSystem, l_values: &[f64], x: &mut [f64], ncols: usize) {
    let Some(symbolic) = sys.symbolic.as_ref() else {
        return;
    };
    let n = 3 * sys.active_nodes.len();
    if ncols == 0 || x.len() != n * ncols {
        return;
    }
    let par = solver_par();
    let req = symbolic.solve_in_place_scratch::<f64>(ncols, par);
    let Ok(mut mem) = MemBuffer::try_new(req) else {
        return;
    };
    let stack = MemStack::new(&mut mem);
    let mut y = vec![0.0; n * ncols];
    for c in 0..ncols {
        let (src, dst) = (&x[c * n..(c + 1) * n], &mut y[c * n..(c + 1) * n]);
        match symbolic.perm() {
            Some(p) => {
                let f = p.arrays().0;
                for i in 0..n {
                    dst[i] = src[f[i]];
                }
            }
            None => dst.copy_from_slice(src),
        }
    }
    triangular(sys, l_values, &mut y, n, ncols, Tri::Forward, par, stack);
    triangular(sys, l_values, &mut y, n, ncols, Tri::Backward, par, stack);
    for c in 0..ncols {
        let (src, dst) = (&y[c * n..(c + 1) * n], &mut x[c * n..(c + 1) * n]);
        match symbolic.perm() {
            Some(p) => {
                let inv = p.arrays().1;
                for i in 0..n {
                    dst[i] = src[inv[i]];
                }
            }
            None => dst.copy_from_slice(src),
        }
    }
}

/// Parallelism handed to faer: the caller's rayon pool size.
fn solver_par() -> Par {
    let t = rayon::current_num_threads();
    if t <= 1 {
        Par::Seq
    } else {
        Par::rayon(t)
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Tri {
    Forward,
    Backward,
}

#[allow(clippy::too_many_arguments)]
/// In-place triangular solve with the Cholesky factor L (`Forward`: L x = b,
/// `Backward`: L^T x = b), on already permuted right-hand sides.
fn triangular(
    sys: &LevelSystem,
    l_values: &[f64],
    x: &mut [f64],
    n: usize,
    ncols: usize,
    which: Tri,
    par: Par,
    stack: &mut MemStack,
) {
    use faer::sparse::linalg::cholesky::{simplicial, supernodal, SymbolicCholeskyRaw};
    use faer::sparse::linalg::triangular_solve;
    let xm = MatMut::from_column_major_slice_mut(x, n, ncols);
    let Some(symbolic) = sys.symbolic.as_ref() else {
        return;
    };
    match symbolic.raw() {
        SymbolicCholeskyRaw::Supernodal(sn) => {
            let f = supernodal::SupernodalLltRef::<'_, usize, f64>::new(sn, l_values);
            match which {
                Tri::Forward => f.l_solve_with_conj(Conj::No, xm, par, stack),
                Tri::Backward => f.l_transpose_solve_with_conj(Conj::No, xm, par, stack),
            }
        }
        SymbolicCholeskyRaw::Simplicial(sp) => {
            let f = simplicial::SimplicialLltRef::<'_, usize, f64>::new(sp, l_values);
            let l = SparseColMatRef::<'_, usize, f64>::new(sp.factor(), f.values());
            match which {
                Tri::Forward => triangular_solve::solve_lower_triangular_in_place(l, Conj::No, xm, par),
                Tri::Backward => triangular_solve::solve_lower_triangular_transpose_in_place(l, Conj::No, xm, par),
            }
        }
    }
}

/// Constraint residual `b - A d` (3 per constraint).
fn constraint_residual(sys: &LevelSystem, cons: &[(Vector3<f64>, Vector3<f64>)], d: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(3 * cons.len());
    for ((x, t), pw) in cons.iter().zip(sys.cons_weights.iter()) {
        let y = x + crate::register::kernel::ffd::apply_weights(pw, d);
        for c in 0..3 {
            out.push(t[c] - y[c]);
        }
    }
    out
}

/// Temporal prior `w * |d - d_ref|^2 / n` over the active unknowns.
fn temporal(sys: &LevelSystem, d: &[f64], d_ref: Option<&[f64]>, w: f64) -> f64 {
    let Some(r) = d_ref else { return 0.0 };
    if w == 0.0 {
        return 0.0;
    }
    let mut s = 0.0;
    for &nd in &sys.active_nodes {
        for c in 0..3 {
            let i = 3 * nd as usize + c;
            s += (d[i] - r[i]).powi(2);
        }
    }
    w * s / (3 * sys.active_nodes.len()).max(1) as f64
}

#[allow(clippy::too_many_arguments)]
fn run_level(
    lattice: &Lattice,
    d: &mut Vec<f64>,
    d_ref: Option<&[f64]>,
    samples: &[Sample],
    cons: &[(Vector3<f64>, Vector3<f64>)],
    scan: &ScanDistance,
    params: &FitParams,
    energy_log: &mut Vec<f64>,
    first_step_free: &mut bool,
) -> Result<LevelReport, RegisterError> {
    let mut sys = build_level_opts(
        lattice,
        samples,
        cons,
        params.smoothness,
        params.max_samples_per_cell,
        &LevelOptions { symbolic: false, ..Default::default() },
    )?;
    let n = 3 * sys.active_nodes.len();
    let iterative = n >= params.solver.pcg_min_unknowns;
    let hierarchy = if iterative {
        let h = pcg::build_hierarchy(lattice, &sys, samples, cons, params)?;
        if h.is_empty() {
            // Nothing coarser to precondition with: solve directly.
            symbolic_for(lattice, &mut sys)?;
        }
        h
    } else {
        symbolic_for(lattice, &mut sys)?;
        Vec::new()
    };
    let iterative = iterative && !hierarchy.is_empty();
    let tw = params.temporal_weight;
    let t_diag = if d_ref.is_some() { tw / n.max(1) as f64 } else { 0.0 };
    let energy_of = |ev: &[Eval], mask: &[Eval], dd: &[f64]| {
        let (e, f) = energy(&sys, lattice, ev, mask, dd, params);
        (e + temporal(&sys, dd, d_ref, tw), f)
    };
    let mut evals = evaluate(&sys, samples, d, scan, params);
    let (mut e_cur, mut e_fixed) = energy_of(&evals, &evals, d);
    energy_log.push(e_cur);
    let mut lambda_lm = params.lm_damping;
    let mut iters = 0;
    let mut factorizations = 0;
    let mut cg_iterations = 0;
    let mut l_values = Vec::new();
    let mut prev_step: Option<Vec<f64>> = None;
    let mut lmax_cache = Vec::new();
    'outer: for _ in 0..params.max_iterations {
        let (mut blocks, mut g) = assemble(&sys, lattice, &evals, d, params);
        if let (Some(r), true) = (d_ref, t_diag > 0.0) {
            for (a, &nd) in sys.active_nodes.iter().enumerate() {
                let p = 9 * sys.block_col_ptr[a];
                for c in 0..3 {
                    let i = 3 * nd as usize + c;
                    g[3 * a + c] += t_diag * (d[i] - r[i]);
                    blocks[p + 4 * c] += t_diag;
                }
            }
        }
        let mut diag_mean = 0.0;
        for a in 0..n / 3 {
            let p = 9 * sys.block_col_ptr[a];
            for c in 0..3 {
                diag_mean += blocks[p + 4 * c];
            }
        }
        diag_mean = (diag_mean / n.max(1) as f64).max(1e-300);
        let cres = constraint_residual(&sys, cons, d);
        let mu = lambda_lm * diag_mean;
        let step = if iterative {
            let r = pcg::pcg_step(
                &sys,
                &hierarchy,
                &blocks,
                &g,
                mu,
                &cres,
                &evals,
                t_diag,
                prev_step.as_deref(),
                &mut lmax_cache,
                params,
            )?;
            cg_iterations += r.iterations;
            r.step
        } else {
            constrained_step(&sys, &blocks, &g, mu, &cres, &mut l_values)?
        };
        factorizations += 1;
        if step.iter().any(|x| !x.is_finite()) {
            return Err(RegisterError::Solver("the step is not finite".into()));
        }
        // Backtracking on the step length (the step keeps A delta = 0 once
        // the constraints are met, so any fraction of it stays feasible);
        // no new factorisation is needed for a shorter trial.
        let mut alpha = 1.0;
        let mut retries = 0;
        loop {
            let mut d_new = d.clone();
            for (a, &node) in sys.active_nodes.iter().enumerate() {
                for c in 0..3 {
                    d_new[node as usize * 3 + c] += alpha * step[3 * a + c];
                }
            }
            let ev_new = evaluate_against(&sys, samples, &d_new, scan, params, Some(&evals));
            // Largest motion of a band sample caused by the step.
            let max_step = ev_new.iter().zip(evals.iter()).fold(0.0f64, |m, (a, b)| m.max((a.pos - b.pos).norm()));
            let (e_trial, _) = energy_of(&ev_new, &evals, &d_new);
            if e_trial <= e_cur || *first_step_free {
                let variable = (e_cur - e_fixed).max(1e-300);
                let rel = (e_cur - e_trial) / variable;
                let was_free = *first_step_free;
                *first_step_free = false;
                *d = d_new;
                // The accepted point is the next linearisation point: with the
                // line-of-sight fallback, samples may change the kind of match there.
                evals = if scan.has_line_of_sight() { evaluate(&sys, samples, d, scan, params) } else { ev_new };
                let (e, f) = energy_of(&evals, &evals, d);
                e_cur = e;
                e_fixed = f;
                energy_log.push(e_cur);
                iters += 1;
                lambda_lm = if retries == 0 { (lambda_lm / 3.0).max(1e-9) } else { lambda_lm * 2.0 };
                prev_step = Some(step.iter().map(|x| alpha * x).collect());
                if !was_free && (rel < params.rel_energy_tol || max_step < params.step_tol) {
                    break 'outer;
                }
                break;
            }
            // A rejected step whose energy change is within the relative
            // tolerance means the level has converged to noise level.
            let variable = (e_cur - e_fixed).max(1e-300);
            if (e_trial - e_cur) <= params.rel_energy_tol * variable {
                break 'outer;
            }
            retries += 1;
            alpha *= 0.5;
            if retries > params.max_lm_retries || max_step < params.step_tol {
                break 'outer;
            }
        }
    }
    let factor_nonzeros = match hierarchy.last() {
        Some(c) => c.factor_len(),
        None => sys.symbolic.as_ref().map_or(0, |s| s.len_val()),
    };
    Ok(LevelReport {
        cells: lattice.cells,
        active_nodes: sys.active_nodes.len(),
        active_cells: sys.cells.len(),
        iterations: iters,
        factorizations,
        unknowns: n,
        factor_nonzeros,
        iterative,
        cg_iterations,
        multigrid_unknowns: hierarchy.iter().map(|c| c.unknowns()).collect(),
        energy: e_cur,
    })
}

#[cfg(test)]
mod tests;
