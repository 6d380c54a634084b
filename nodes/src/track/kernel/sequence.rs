//! Sequence tracking with a per-frame quality record and recovery.
//!
//! Each frame is fitted from the last good frame's solution, with the temporal
//! prior toward that solution. The fit is judged by its inlier fraction, the
//! RMS residual of its inliers and the size of the head-pose jump from the
//! last good frame. A frame that fails is fitted again with a coarser search
//! (pose only from the last good solution, then everything); if that fails
//! too, the frame is flagged `Lost` and its result is the last good solution
//! (re-posed vertices of it, never a diverged fit). After a lost frame the
//! next frame starts directly with the coarser search.

use crate::register::kernel::distance::ScanDistance;
use crate::register::kernel::rigid::Similarity;
use crate::track::kernel::fit::{fit_frame_with_image, FitConfig, FitResult, ImageTerm, Unknowns};
use crate::track::kernel::rig::{validate_pose, CoarseRig, NUM_PARAMS};
use crate::track::kernel::TrackError;

/// Parameters of sequence tracking.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackConfig {
    /// The per-frame fit.
    pub fit: FitConfig,
    /// LM iterations of the pose-only stage of a re-acquisition. Default 15.
    pub reacquire_pose_iterations: usize,
    /// A frame with fewer inliers (fraction of the fit vertices, see
    /// `FitResult::inlier_fraction`) is lost. Default 0.15: frontal synthetic
    /// frames give 0.8-0.9, half a face 0.30, a frame of noise 0.22.
    pub min_inlier_fraction: f64,
    /// A frame whose inlier RMS residual exceeds this (mm) is lost.
    /// Default 0.9 mm: rig-made frames give 0.06-0.08 mm, ICT-made smiles
    /// up to 0.65 mm (what the coarse rig cannot represent), a frame of
    /// noise ~1.0 mm (residuals spread over the +-2 mm inlier window).
    pub max_rms: f64,
    /// Together with `suspect_rms`: a frame with fewer inliers than this
    /// *and* an inlier RMS above `suspect_rms` is lost (few matches, and
    /// those poorly fitted: noise, or a wrong surface). Default 0.5.
    pub suspect_inlier_fraction: f64,
    /// See `suspect_inlier_fraction`. Default 0.5 mm.
    pub suspect_rms: f64,
    /// Largest head rotation (degrees) from the last good frame. Default 20.
    pub max_rotation_jump_deg: f64,
    /// Largest head translation (mm) from the last good frame. Default 40.
    pub max_translation_jump: f64,
}

impl Default for TrackConfig {
    fn default() -> Self {
        Self {
            fit: FitConfig::default(),
            reacquire_pose_iterations: 15,
            min_inlier_fraction: 0.15,
            max_rms: 0.9,
            suspect_inlier_fraction: 0.5,
            suspect_rms: 0.5,
            max_rotation_jump_deg: 20.0,
            max_translation_jump: 40.0,
        }
    }
}

impl TrackConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), TrackError> {
        self.fit.validate()?;
        for (name, v) in [
            ("min_inlier_fraction", self.min_inlier_fraction),
            ("suspect_inlier_fraction", self.suspect_inlier_fraction),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(TrackError::BadParameter(format!("{name} must be in [0, 1], got {v}")));
            }
        }
        for (name, v) in [
            ("max_rms", self.max_rms),
            ("suspect_rms", self.suspect_rms),
            ("max_rotation_jump_deg", self.max_rotation_jump_deg),
            ("max_translation_jump", self.max_translation_jump),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(TrackError::BadParameter(format!("{name} must be finite and positive, got {v}")));
            }
        }
        Ok(())
    }
}

/// Why a frame was not accepted.
#[derive(Debug, Clone, PartialEq)]
pub enum LostReason {
    /// Inlier fraction below `min_inlier_fraction`.
    TooFewInliers,
    /// Inlier RMS above `max_rms`.
    ResidualTooLarge,
    /// Few inliers and those poorly fitted (`suspect_*` limits).
    Unreliable,
    /// The head moved more than the jump limits from the last good frame.
    PoseJump,
    /// The fit itself failed (message).
    FitFailed(String),
}

/// Status of a frame.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameStatus {
    /// Fitted; the result is this frame's fit.
    Ok,
    /// Not fitted; the result is the last good solution.
    Lost(LostReason),
}

/// Per-frame quality record (of the fit that was attempted last on the frame,
/// even when the frame is lost).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameQuality {
    /// Inliers over fit vertices.
    pub inlier_fraction: f64,
    /// RMS point-to-plane residual of the inliers (mm).
    pub rms: f64,
    /// Accepted LM iterations (all stages of the frame).
    pub iterations: usize,
    /// The last fit stopped by a tolerance.
    pub converged: bool,
    /// Whether the coarser search (pose only, then everything) was used.
    pub reacquired: bool,
    /// Inlier fraction relative to the last good frame's (1 for the first
    /// frame). Informational: a frame with half the face missing is still
    /// fitted (the missing half is held by the temporal prior) but has a
    /// coverage near 0.35; the integrator may down-weight such frames.
    pub coverage: f64,
    /// Ok or lost (with the reason).
    pub status: FrameStatus,
}

impl FrameQuality {
    /// True for a fitted frame.
    pub fn ok(&self) -> bool {
        self.status == FrameStatus::Ok
    }
}

/// The tracker's answer for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameResult {
    /// Parameters (this frame's fit, or the last good ones if lost).
    pub params: Vec<f64>,
    /// Head pose (model frame -> camera frame).
    pub pose: Similarity,
    /// Coarse vertices in the camera frame.
    pub vertices: Vec<[f64; 3]>,
    /// Quality record.
    pub quality: FrameQuality,
}

/// Frame-by-frame tracker state.
#[derive(Debug, Clone)]
pub struct Tracker<'a> {
    rig: &'a CoarseRig,
    cfg: TrackConfig,
    params: Vec<f64>,
    pose: Similarity,
    vertices: Vec<[f64; 3]>,
    need_reacquire: bool,
    inlier_fraction: Option<f64>,
}

fn rotation_angle_deg(a: &Similarity, b: &Similarity) -> f64 {
    let r = a.rotation * b.rotation.transpose();
    let c = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    c.acos().to_degrees()
}

impl<'a> Tracker<'a> {
    /// A tracker starting from `init_params` (usually all 0, neutral) and
    /// the caller's initial pose. The first frame is fitted with the coarser
    /// search (pose only, then everything).
    pub fn new(
        rig: &'a CoarseRig,
        init_params: &[f64],
        init_pose: &Similarity,
        cfg: &TrackConfig,
    ) -> Result<Self, TrackError> {
        cfg.validate()?;
        validate_pose(init_pose)?;
        let vertices = rig.deform(init_params, init_pose)?;
        Ok(Self {
            rig,
            cfg: cfg.clone(),
            params: init_params.to_vec(),
            pose: *init_pose,
            vertices,
            need_reacquire: true,
            inlier_fraction: None,
        })
    }

    /// The last good parameters and pose.
    pub fn last_good(&self) -> (&[f64], &Similarity) {
        (&self.params, &self.pose)
    }

    fn judge(&self, r: &FitResult) -> Option<LostReason> {
        if r.inlier_fraction < self.cfg.min_inlier_fraction {
            return Some(LostReason::TooFewInliers);
        }
        if r.rms > self.cfg.max_rms {
            return Some(LostReason::ResidualTooLarge);
        }
        if r.inlier_fraction < self.cfg.suspect_inlier_fraction && r.rms > self.cfg.suspect_rms {
            return Some(LostReason::Unreliable);
        }
        if rotation_angle_deg(&r.pose, &self.pose) > self.cfg.max_rotation_jump_deg
            || (r.pose.translation - self.pose.translation).norm() > self.cfg.max_translation_jump
        {
            return Some(LostReason::PoseJump);
        }
        None
    }

    fn full(
        &self,
        params: &[f64],
        pose: &Similarity,
        scan: &ScanDistance,
        image: Option<&ImageTerm<'_>>,
    ) -> Result<FitResult, TrackError> {
        fit_frame_with_image(self.rig, scan, image, params, pose, &self.params, Unknowns::All, &self.cfg.fit)
    }

    fn reacquire(&self, scan: &ScanDistance, image: Option<&ImageTerm<'_>>) -> Result<(FitResult, usize), TrackError> {
        let mut pcfg = self.cfg.fit.clone();
        pcfg.max_iterations = self.cfg.reacquire_pose_iterations;
        let a = fit_frame_with_image(
            self.rig,
            scan,
            image,
            &self.params,
            &self.pose,
            &self.params,
            Unknowns::PoseOnly,
            &pcfg,
        )?;
        let b = self.full(&self.params, &a.pose, scan, image)?;
        let it = a.iterations + b.iterations;
        Ok((b, it))
    }

    /// Records a frame that could not even be looked at (its scan is unusable,
    /// e.g. too few points to build a distance function): flagged lost with the
    /// message, the last good solution kept, the next frame re-acquires.
    pub fn lost_frame(&mut self, why: &str) -> FrameResult {
        self.need_reacquire = true;
        FrameResult {
            params: self.params.clone(),
            pose: self.pose,
            vertices: self.vertices.clone(),
            quality: FrameQuality {
                inlier_fraction: 0.0,
                rms: 0.0,
                iterations: 0,
                converged: false,
                reacquired: false,
                coverage: 0.0,
                status: FrameStatus::Lost(LostReason::FitFailed(why.to_string())),
            },
        }
    }

    /// Tracks one frame (the scan's distance function is built by the
    /// caller).
    pub fn track_frame(&mut self, scan: &ScanDistance) -> FrameResult {
        self.track_frame_with_image(scan, None)
    }

    /// [`track_frame`](Self::track_frame) with the image term of the frame's
    /// texture in every fit of the frame.
    pub fn track_frame_with_image(&mut self, scan: &ScanDistance, image: Option<&ImageTerm<'_>>) -> FrameResult {
        let mut iterations = 0;
        let mut reacquired = false;
        let mut last: Option<Result<FitResult, TrackError>> = None;
        let mut verdict: Option<LostReason> = Some(LostReason::FitFailed("not fitted".into()));
        if !self.need_reacquire {
            let r = self.full(&self.params, &self.pose, scan, image);
            if let Ok(f) = &r {
                iterations += f.iterations;
                verdict = self.judge(f);
            }
            last = Some(r);
        }
        if verdict.is_some() {
            reacquired = true;
            let r = self.reacquire(scan, image);
            let r = match r {
                Ok((f, it)) => {
                    iterations += it;
                    verdict = self.judge(&f);
                    Ok(f)
                }
                Err(e) => {
                    verdict = Some(LostReason::FitFailed(e.to_string()));
                    Err(e)
                }
            };
            last = Some(r);
        }
        let (inlier_fraction, rms, converged) = match &last {
            Some(Ok(f)) => (f.inlier_fraction, f.rms, f.converged),
            _ => (0.0, 0.0, false),
        };
        let coverage = match self.inlier_fraction {
            Some(prev) if prev > 0.0 => inlier_fraction / prev,
            _ => 1.0,
        };
        match (verdict, last) {
            (None, Some(Ok(f))) => {
                self.params.clone_from(&f.params);
                self.pose = f.pose;
                self.vertices.clone_from(&f.vertices);
                self.need_reacquire = false;
                self.inlier_fraction = Some(inlier_fraction);
                FrameResult {
                    params: f.params,
                    pose: f.pose,
                    vertices: f.vertices,
                    quality: FrameQuality {
                        inlier_fraction,
                        rms,
                        iterations,
                        converged,
                        reacquired,
                        coverage,
                        status: FrameStatus::Ok,
                    },
                }
            }
            (v, _) => {
                self.need_reacquire = true;
                let reason = v.unwrap_or(LostReason::FitFailed("no fit".into()));
                FrameResult {
                    params: self.params.clone(),
                    pose: self.pose,
                    vertices: self.vertices.clone(),
                    quality: FrameQuality {
                        inlier_fraction,
                        rms,
                        iterations,
                        converged,
                        reacquired,
                        coverage,
                        status: FrameStatus::Lost(reason),
                    },
                }
            }
        }
    }
}

/// Tracks a sequence of scans (distance functions built by the caller, one
/// per frame), starting from `init_params` and `init_pose`.
pub fn track_sequence(
    rig: &CoarseRig,
    scans: &[ScanDistance],
    init_params: &[f64],
    init_pose: &Similarity,
    cfg: &TrackConfig,
) -> Result<Vec<FrameResult>, TrackError> {
    if init_params.len() != NUM_PARAMS {
        return Err(TrackError::SizeMismatch {
            what: "initial parameters",
            expected: NUM_PARAMS,
            got: init_params.len(),
        });
    }
    let mut t = Tracker::new(rig, init_params, init_pose, cfg)?;
    Ok(scans.iter().map(|s| t.track_frame(s)).collect())
}

/// The parameter curves of a tracked sequence: one row per frame, one column
/// per parameter (names in [`PARAMS`](crate::track::kernel::rig::PARAMS) order), plus
/// whether the frame was fitted. Lost frames repeat the last good values.
pub fn parameter_table(results: &[FrameResult]) -> (Vec<&'static str>, Vec<(Vec<f64>, bool)>) {
    let names = crate::track::kernel::rig::PARAMS.iter().map(|p| p.name).collect();
    let rows = results.iter().map(|r| (r.params.clone(), r.quality.ok())).collect();
    (names, rows)
}
