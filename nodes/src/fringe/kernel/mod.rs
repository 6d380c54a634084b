//! `fringe.decode`: phase-shifting decoding of structured-light images to 3-D points.
//!
//! Pipeline for one 3-D frame (P camera images, one per pattern of the calibration):
//! 1. [`phase::wrapped_phase`] per fringe set: N-step wrapped phase, offset A,
//!    modulation B and a validity mask;
//! 2. absolute fringe order, either
//!    - [`UnwrapMethod::Temporal`]: hierarchical over the sets, longest period first
//!      ([`temporal`]); the coarsest set is absolute by itself when its period covers
//!      the projector, otherwise it is unwrapped spatially and made absolute as below;
//!    - [`UnwrapMethod::Spatial`]: one set, quality-guided unwrapping ([`spatial`]) and
//!      the order of each group from the cross marker or the working-distance prior
//!      ([`absolute`]); groups that neither reaches are dropped and counted;
//! 3. triangulation of the camera ray with the projector column plane
//!    ([`triangulate`]); points outside the projector, outside `depth_range` or
//!    non-finite are filtered, so no NaN or infinity ever leaves.
//!
//! When every pixel's order follows from its own phases (temporal, with a coarsest set
//! that covers the projector), the three steps run a row at a time instead of over
//! whole-frame maps (`rows.rs`); the points are the same bit for bit. The per-pixel passes
//! are branch-free loops over rows, compiled for the baseline, for AVX2 and for AVX-512
//! and picked at run time by `simd_dispatch!`, with the same bits whichever runs.
//!
//! Windows: a 3-D frame starting at camera image `s` uses images `s .. s+P`; image
//! `s+m` shows pattern `(s+m) mod P`. Block mode uses `s = f P`, sliding mode `s = f`
//! (the paper's 120 Hz mode); [`Decoder::decode`] takes `s` and undoes the rotation.

/// Defines `fn $name(args) -> ret` that runs `$imp(args)` (an `#[inline(always)]`
/// function, so that its loops are compiled into the caller) from an AVX-512 build when
/// the CPU has it (F, BW, VL and DQ), else from an AVX2 build when it has that, else from
/// the baseline build, picked at run time and capped by [`simd::cap`]. Only the vector
/// width differs: the same IEEE operations in the same order, so the same bits (see
/// ARCHITECTURE.md).
macro_rules! simd_dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident $(<$($g:ident : $b:path),*>)? ($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? => $imp:path) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name $(<$($g: $b),*>)? ($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx512 $(<$($g: $b),*>)? ($($arg: $ty),*) $(-> $ret)? {
                    $imp($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2 $(<$($g: $b),*>)? ($($arg: $ty),*) $(-> $ret)? {
                    $imp($($arg),*)
                }
                use $crate::fringe::kernel::simd;
                let level = simd::cap().min(simd::detected());
                if level == simd::Level::Avx512 {
                    // SAFETY: the CPU has these AVX-512 subsets (`simd::detected`).
                    return unsafe { avx512($($arg),*) };
                }
                if level == simd::Level::Avx2 {
                    // SAFETY: the CPU has AVX2 (`simd::detected`).
                    return unsafe { avx2($($arg),*) };
                }
            }
            $imp($($arg),*)
        }
    };
}

/// Which build of the `simd_dispatch!` kernels runs.
pub mod simd {
    use std::cell::Cell;

    /// A build of the dispatched kernels, narrowest first.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
    pub enum Level {
        /// The x86-64 baseline (SSE2), or the only build on other targets.
        Portable,
        Avx2,
        Avx512,
    }

    thread_local! {
        static CAP: Cell<Level> = const { Cell::new(Level::Avx512) };
    }

    /// The widest build this CPU runs: [`Level::Avx512`] with AVX-512 F, BW, VL and DQ,
    /// else [`Level::Avx2`] with AVX2, else [`Level::Portable`].
    pub fn detected() -> Level {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
                && std::arch::is_x86_feature_detected!("avx512vl")
                && std::arch::is_x86_feature_detected!("avx512dq")
            {
                return Level::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                return Level::Avx2;
            }
        }
        Level::Portable
    }

    /// The widest build a dispatcher may pick on the calling thread; it runs
    /// `cap().min(detected())`. [`Level::Avx512`] unless [`with_cap`] lowers it.
    pub fn cap() -> Level {
        CAP.with(Cell::get)
    }

    /// The builds above the portable one that this CPU runs, narrowest first: what a
    /// test compares with the portable code (empty on a CPU without AVX2).
    pub fn vector_levels() -> Vec<Level> {
        [Level::Avx2, Level::Avx512].into_iter().filter(|&l| l <= detected()).collect()
    }

    /// Runs `f` with the dispatchers it calls on this thread capped at `level`: how
    /// tests run every build the CPU has on the same input. Dispatchers that `f`'s
    /// rayon tasks call on the pool's workers are not capped, so call it from a thread
    /// outside the pool (a test's own thread) and on passes called directly; on a pool
    /// worker, tasks it steals while waiting would run capped too.
    pub fn with_cap<R>(level: Level, f: impl FnOnce() -> R) -> R {
        struct Restore(Level);
        impl Drop for Restore {
            fn drop(&mut self) {
                CAP.with(|c| c.set(self.0));
            }
        }
        let _restore = Restore(CAP.with(|c| c.replace(level)));
        f()
    }
}

pub mod absolute;
pub mod error;
pub mod phase;
mod rows;
pub mod spatial;
pub mod synthetic;
pub mod temporal;
pub mod triangulate;

#[cfg(test)]
mod tests;

use rayon::prelude::*;
use std::f64::consts::TAU;

pub use absolute::{MarkerHit, MarkerParams, MarkerSearch};
pub use error::DecodeError;
pub use phase::{MaskParams, MotionTable, PhaseKernel, PhaseMap, Sample};
pub use spatial::{Groups, SpatialParams, NO_GROUP};
pub use temporal::TemporalParams;
pub use triangulate::{triangulate, Triangulator};

use crate::rig::Rig;

/// How the absolute phase is obtained.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UnwrapMethod {
    /// Multi-frequency, hierarchical over all sets.
    Temporal,
    /// Quality-guided spatial unwrapping of one set, absolute order from its marker or
    /// the working-distance prior.
    Spatial,
}

/// Which images form a 3-D frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WindowMode {
    /// P consecutive images per frame (the paper's 40 Hz mode).
    Block,
    /// Each new image with the P-1 before it (the paper's 120 Hz mode).
    Sliding,
}

/// What happens to spatial groups the marker does not reach.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Unresolved {
    /// Drop their pixels (counted in [`DecodeStats::pixels_dropped`]).
    Drop,
    /// Give them the order from the working-distance prior (needs
    /// `working_distance` in the calibration; dropped otherwise).
    Prior,
}

/// Decoder configuration. Defaults are those of `DecodeConfig::default()`.
#[derive(Clone, Debug, PartialEq)]
pub struct DecodeConfig {
    /// Default [`UnwrapMethod::Spatial`] (the paper's single 3-step set).
    pub unwrap: UnwrapMethod,
    pub mask: MaskParams,
    pub spatial: SpatialParams,
    pub temporal: TemporalParams,
    pub marker: MarkerParams,
    /// Groups without the marker. Default [`Unresolved::Drop`]: the prior is only
    /// reliable within half a fringe period of depth (see [`absolute`]). Sets without a
    /// marker always use the prior.
    pub unresolved: Unresolved,
    /// Set used by the spatial path; `None` (default) picks the set with a marker and,
    /// among those (or if none has one), the shortest period.
    pub spatial_set: Option<usize>,
    /// Accepted camera depth z of points, mm. Default [50, 10000].
    pub depth_range: [f64; 2],
    /// Motion compensation ([`Decoder::decode_with`]): the largest phase velocity,
    /// radians per camera image, that is compensated; pixels faster than this keep the
    /// plain phase. Default 0.2 (below pi / 2P for one or two 3-step sets, so a rate
    /// measured over two blocks cannot have wrapped). 0 turns compensation off.
    pub max_phase_rate: f32,
}

impl Default for DecodeConfig {
    fn default() -> Self {
        DecodeConfig {
            unwrap: UnwrapMethod::Spatial,
            mask: MaskParams::default(),
            spatial: SpatialParams::default(),
            temporal: TemporalParams::default(),
            marker: MarkerParams::default(),
            unresolved: Unresolved::Drop,
            spatial_set: None,
            depth_range: [50.0, 10_000.0],
            max_phase_rate: 0.2,
        }
    }
}

/// Decoded points of one 3-D frame, structure of arrays in raster order of the pixels.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Points {
    pub u: Vec<u16>,
    pub v: Vec<u16>,
    /// Camera-frame coordinates, mm.
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub z: Vec<f32>,
    /// Fringe modulation B of the triangulated set, fraction of full scale.
    pub quality: Vec<f32>,
}

impl Points {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.u.len()
    }
    /// True when no point was decoded.
    pub fn is_empty(&self) -> bool {
        self.u.is_empty()
    }
    fn with_capacity(n: usize) -> Points {
        Points {
            u: Vec::with_capacity(n),
            v: Vec::with_capacity(n),
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            z: Vec::with_capacity(n),
            quality: Vec::with_capacity(n),
        }
    }
    /// Concatenates blocks of points in order, into buffers of the exact total size.
    fn join(blocks: Vec<Points>) -> Points {
        let total: usize = blocks.iter().map(Points::len).sum();
        let mut out = Points::with_capacity(total);
        for mut r in blocks {
            out.append(&mut r);
        }
        out
    }
    /// Room for `n` more points in every column.
    fn reserve(&mut self, n: usize) {
        self.u.reserve(n);
        self.v.reserve(n);
        self.x.reserve(n);
        self.y.reserve(n);
        self.z.reserve(n);
        self.quality.reserve(n);
    }
    /// Sets the length of every column to `n`.
    ///
    /// # Safety
    /// `n` is within every column's capacity, and every column's slots below `n` are
    /// initialised ([`Vec::set_len`]'s contract, for all six).
    unsafe fn set_len(&mut self, n: usize) {
        // SAFETY: the caller's contract, column by column.
        unsafe {
            self.u.set_len(n);
            self.v.set_len(n);
            self.x.set_len(n);
            self.y.set_len(n);
            self.z.set_len(n);
            self.quality.set_len(n);
        }
    }
    fn append(&mut self, o: &mut Points) {
        self.u.append(&mut o.u);
        self.v.append(&mut o.v);
        self.x.append(&mut o.x);
        self.y.append(&mut o.y);
        self.z.append(&mut o.z);
        self.quality.append(&mut o.quality);
    }
}

/// What happened while decoding one frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DecodeStats {
    /// Pixels passing the mask (of all sets used).
    pub valid_pixels: usize,
    /// Spatial groups (after dropping those below `min_group_size`).
    pub groups: usize,
    /// Groups whose order came from the marker (0 when it was not found; more than 1
    /// when its arm touches several groups that agree with it).
    pub groups_marker: usize,
    /// Groups whose order came from the working-distance prior.
    pub groups_prior: usize,
    /// Groups dropped because neither marker nor prior fixed their order.
    pub groups_dropped: usize,
    /// Valid pixels dropped: too small groups, unresolved groups, temporal
    /// inconsistency.
    pub pixels_dropped: usize,
    /// Pixels whose triangulation failed or fell outside the projector or depth range.
    pub pixels_rejected: usize,
    /// The marker, when one was searched for and found.
    pub marker: Option<MarkerHit>,
}

/// The triangulated set's wrapped phase of one window, for motion compensation
/// ([`Decoder::window_phase`]).
#[derive(Clone, Debug, PartialEq)]
pub struct WindowPhase {
    /// The window's instant, a capture image index ([`Decoder::instant_image`]).
    pub instant: usize,
    /// Wrapped phase per pixel, NaN where the mask rejects the pixel.
    pub phase: Vec<f32>,
}

/// Result of one 3-D frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Decoded {
    pub points: Points,
    pub stats: DecodeStats,
}

/// First camera image of every 3-D frame of a capture of `n_images` images with `p`
/// patterns per block. Block mode ignores a trailing partial block.
pub fn window_starts(n_images: usize, p: usize, mode: WindowMode) -> Vec<usize> {
    if p == 0 || n_images < p {
        return Vec::new();
    }
    match mode {
        WindowMode::Block => (0..n_images / p).map(|f| f * p).collect(),
        WindowMode::Sliding => (0..=n_images - p).collect(),
    }
}

/// A decoder prepared for one calibration and configuration (ray table, marker
/// candidates), reusable for every frame.
#[derive(Clone, Debug)]
pub struct Decoder {
    rig: Rig,
    cfg: DecodeConfig,
    tri: Triangulator,
    /// First pattern index of each set.
    set_start: Vec<usize>,
    /// Marker search per set (None without marker or when it never enters the image).
    search: Vec<Option<MarkerSearch>>,
    /// Set indices by decreasing period.
    by_period: Vec<usize>,
    spatial_set: usize,
    /// The N-step kernel of each set.
    kernels: Vec<PhaseKernel>,
    /// Motion-compensation table of the triangulated set per pattern rotation
    /// (`first_image mod P`), built on first use.
    motion: Vec<std::sync::OnceLock<Option<MotionTable>>>,
}

impl Decoder {
    /// Validates the calibration against the configuration and precomputes tables.
    pub fn new(rig: &Rig, cfg: &DecodeConfig) -> Result<Decoder, DecodeError> {
        cfg.mask.validate()?;
        if rig.fringes.is_empty() {
            return Err(DecodeError::BadCalibration("no fringe set".into()));
        }
        if !(1..=16).contains(&rig.bit_depth) {
            return Err(DecodeError::BadCalibration(format!("bit depth {} outside 1..=16", rig.bit_depth)));
        }
        for (i, s) in rig.fringes.iter().enumerate() {
            if s.steps < 3 {
                return Err(DecodeError::TooFewSteps { set: i, steps: s.steps as usize });
            }
            if !(s.period.is_finite() && s.period > 0.0) {
                return Err(DecodeError::BadCalibration(format!(
                    "fringe set {i} has period {}; it must be positive",
                    s.period
                )));
            }
        }
        let [z0, z1] = cfg.depth_range;
        if !(z0.is_finite() && z1.is_finite() && z0 >= 0.0 && z1 > z0) {
            return Err(DecodeError::BadConfig("depth_range must be [near, far] with 0 <= near < far".into()));
        }
        if let Some(wd) = rig.working_distance {
            if !(wd.is_finite() && wd > 0.0) {
                return Err(DecodeError::BadCalibration("working_distance must be positive".into()));
            }
        }
        if rig.camera.width > 65_536 || rig.camera.height > 65_536 {
            return Err(DecodeError::BadCalibration(
                "camera images wider or taller than 65536 pixels do not fit the UInt16 pixel columns of the points table".into(),
            ));
        }
        let tri = Triangulator::new(rig)?;
        let set_start = (0..rig.fringes.len()).map(|s| rig.set_start(s)).collect();
        let search = rig
            .fringes
            .iter()
            .map(|s| {
                s.marker.as_ref().and_then(|m| MarkerSearch::new(&rig.camera, &rig.projector, m, s.period, &cfg.marker))
            })
            .collect();
        let mut by_period: Vec<usize> = (0..rig.fringes.len()).collect();
        by_period.sort_by(|&a, &b| rig.fringes[b].period.total_cmp(&rig.fringes[a].period).then(a.cmp(&b)));
        let spatial_set = match cfg.spatial_set {
            Some(i) if i < rig.fringes.len() => i,
            Some(i) => {
                return Err(DecodeError::BadConfig(format!(
                    "spatial_set {i} but the calibration has {} sets",
                    rig.fringes.len()
                )))
            }
            None => {
                let with_marker: Vec<usize> =
                    by_period.iter().copied().filter(|&i| rig.fringes[i].marker.is_some()).collect();
                let pool = if with_marker.is_empty() { &by_period } else { &with_marker };
                *pool.last().unwrap_or(&0)
            }
        };
        let full_scale = rig.full_scale() as f32;
        let kernels = rig.fringes.iter().map(|s| PhaseKernel::new(s.steps as usize, full_scale, &cfg.mask)).collect();
        if !(cfg.max_phase_rate.is_finite() && cfg.max_phase_rate >= 0.0) {
            return Err(DecodeError::BadConfig(format!(
                "max_phase_rate must be finite and >= 0, not {}",
                cfg.max_phase_rate
            )));
        }
        let motion = (0..rig.patterns_per_block()).map(|_| std::sync::OnceLock::new()).collect();
        let d = Decoder {
            rig: rig.clone(),
            cfg: cfg.clone(),
            tri,
            set_start,
            search,
            by_period,
            spatial_set,
            kernels,
            motion,
        };
        // A path that can never give absolute phase is a configuration error.
        let needs_reference = match cfg.unwrap {
            UnwrapMethod::Spatial => Some(d.spatial_set),
            UnwrapMethod::Temporal => {
                let c = d.by_period[0];
                if d.covers_projector(c) {
                    None
                } else {
                    Some(c)
                }
            }
        };
        if let Some(s) = needs_reference {
            if rig.fringes[s].marker.is_none() && rig.working_distance.is_none() {
                return Err(DecodeError::BadConfig(format!(
                    "fringe set {s} needs an absolute reference but has no marker and the calibration gives no working_distance{}",
                    if cfg.unwrap == UnwrapMethod::Temporal {
                        " (or add a set whose period covers the projector width)"
                    } else {
                        ""
                    }
                )));
            }
        }
        Ok(d)
    }

    fn covers_projector(&self, set: usize) -> bool {
        self.rig.fringes[set].period >= self.rig.projector.width as f64 - 1.0
    }

    /// The calibration this decoder was built for.
    pub fn rig(&self) -> &Rig {
        &self.rig
    }

    /// The ray table.
    pub fn triangulator(&self) -> &Triangulator {
        &self.tri
    }

    /// Patterns per block, P.
    pub fn patterns(&self) -> usize {
        self.rig.patterns_per_block()
    }

    /// The fringe set whose phase the points are triangulated from: the spatial set, or
    /// the finest set of a temporal decode (the coarser sets only pick its order).
    pub fn triangulated_set(&self) -> usize {
        match self.cfg.unwrap {
            UnwrapMethod::Spatial => self.spatial_set,
            UnwrapMethod::Temporal => *self.by_period.last().expect("at least one set"),
        }
    }

    /// The instant of the points of the window starting at capture image `first_image`,
    /// as a camera image: the middle of the images of the [triangulated
    /// set](Self::triangulated_set) in that window (the lower middle for an even step
    /// count). Their depth is that set's phase, so a moving surface is measured there,
    /// not at the middle of the whole window: with two 3-step sets, fine set first,
    /// the block's images 0-2 give the depth and its middle is image 1, where the
    /// window's middle is image 2 (8.3 ms later at 120 images/s).
    pub fn instant_image(&self, first_image: usize) -> usize {
        let p = self.patterns();
        let set = self.triangulated_set();
        // The window's images of that set, in increasing order.
        let at: Vec<usize> =
            (first_image..first_image + p).filter(|&i| self.rig.pattern_of_image(i).0 == set).collect();
        at[(at.len() - 1) / 2]
    }

    /// When each step of set `s` is taken, in camera images after the window's
    /// [instant](Self::instant_image), for the window starting at capture image
    /// `first_image` (step order, as [`MotionTable::new`] takes them).
    pub fn step_offsets(&self, first_image: usize, s: usize) -> Vec<f64> {
        let p = self.patterns();
        let rot = first_image % p;
        let instant = (self.instant_image(first_image) - first_image) as f64;
        (0..self.rig.fringes[s].steps as usize)
            .map(|k| ((self.set_start[s] + k + p - rot) % p) as f64 - instant)
            .collect()
    }

    /// The wrapped phase of the [triangulated set](Self::triangulated_set) of the window
    /// starting at capture image `first_image` (NaN where the mask rejects a pixel) and
    /// its instant: what [`phase_rate_between`](Self::phase_rate_between) takes. A
    /// sequence decoder computes it once per window and gives it to both neighbours.
    pub fn window_phase<T: Sample>(&self, images: &[&[T]], first_image: usize) -> Result<WindowPhase, DecodeError> {
        self.check(images)?;
        let s = self.triangulated_set();
        let steps = self.steps_of(images, first_image, s);
        let w = self.tri.width.max(1);
        let mut phase = vec![0f32; self.tri.width * self.tri.height];
        // Row by row, with the offset, modulation and mask in buffers of one row.
        phase.par_chunks_mut(w).enumerate().for_each_init(
            || (vec![0f32; w], vec![0f32; w], vec![false; w]),
            |(of, md, mk), (j, ph)| {
                let n = ph.len();
                self.kernels[s].span(&steps, j * w, ph, &mut of[..n], &mut md[..n], &mut mk[..n]);
                for (p, &ok) in ph.iter_mut().zip(mk.iter()) {
                    *p = if ok { *p } else { f32::NAN };
                }
            },
        );
        Ok(WindowPhase { instant: self.instant_image(first_image), phase })
    }

    /// Phase velocity of the [triangulated set](Self::triangulated_set) at every pixel,
    /// radians per camera image, between two other windows of the same sequence
    /// ([`window_phase`](Self::window_phase)), `after` later than `before`. At each pixel
    /// valid in both it is the wrapped phase difference over the camera images between
    /// their instants, so a surface may move up to half a fringe period between them;
    /// elsewhere, and where the rate exceeds [`DecodeConfig::max_phase_rate`] in absolute
    /// value (a pixel the surface's edge crossed, whose phases are of different points),
    /// it is 0: no compensation. An error when compensation is off (`max_phase_rate` 0),
    /// when `after` is not later, or when a phase raster is not of the camera's size.
    pub fn phase_rate_between(&self, before: &WindowPhase, after: &WindowPhase) -> Result<Vec<f32>, DecodeError> {
        let max_rate = self.max_phase_rate()?;
        let (w, h) = (self.tri.width, self.tri.height);
        phase::check_raster("window phase", before.phase.len(), w, h)?;
        phase::check_raster("window phase", after.phase.len(), w, h)?;
        let (t0, t1) = (before.instant, after.instant);
        if t1 <= t0 {
            return Err(DecodeError::BadConfig(format!(
                "phase rate: the later window's instant (image {t1}) is not after the earlier's (image {t0})"
            )));
        }
        let inv_span = 1.0 / (t1 - t0) as f32;
        let mut rate = vec![0f32; w * h];
        rate.par_chunks_mut(w.max(1)).enumerate().for_each(|(j, row)| {
            let (a, b) = (&before.phase[j * w..j * w + row.len()], &after.phase[j * w..j * w + row.len()]);
            phase::rate_span(a, b, inv_span, max_rate, row);
        });
        Ok(rate)
    }

    /// [`phase_rate_between`](Self::phase_rate_between) of two windows given as
    /// `(images, first_image)`, as [`decode`](Self::decode) takes them.
    pub fn phase_rate<T: Sample>(
        &self,
        before: (&[&[T]], usize),
        after: (&[&[T]], usize),
    ) -> Result<Vec<f32>, DecodeError> {
        self.max_phase_rate()?;
        self.phase_rate_between(&self.window_phase(before.0, before.1)?, &self.window_phase(after.0, after.1)?)
    }

    /// [`DecodeConfig::max_phase_rate`], or an error when motion compensation is off.
    fn max_phase_rate(&self) -> Result<f32, DecodeError> {
        match self.cfg.max_phase_rate {
            r if r > 0.0 => Ok(r),
            _ => Err(DecodeError::BadConfig(
                "phase rate asked for with motion compensation off (max_phase_rate = 0)".into(),
            )),
        }
    }

    /// The motion-compensation table of the window starting at `first_image` (its
    /// pattern rotation), or `None` when compensation is off or has no solution.
    fn motion_table(&self, first_image: usize) -> Option<&MotionTable> {
        if self.cfg.max_phase_rate <= 0.0 {
            return None;
        }
        let rot = first_image % self.patterns().max(1);
        self.motion
            .get(rot)?
            .get_or_init(|| {
                MotionTable::new(&self.step_offsets(first_image, self.triangulated_set()), self.cfg.max_phase_rate)
            })
            .as_ref()
    }

    /// [`MotionTable::apply`] over the whole map `m` of set `s`, rows in parallel.
    fn compensate<T: Sample>(
        &self,
        m: &mut PhaseMap,
        images: &[&[T]],
        first_image: usize,
        s: usize,
        table: &MotionTable,
        rate: &[f32],
    ) {
        let steps = self.steps_of(images, first_image, s);
        let w = m.width.max(1);
        let mask = &m.mask;
        m.phase.par_chunks_mut(w).enumerate().for_each(|(j, ph)| {
            let r = j * w..j * w + ph.len();
            table.apply(&steps, j * w, &rate[r.clone()], &mask[r], ph);
        });
    }

    /// N-step analysis of set `s`, compensated for the motion when `motion` (a rate and
    /// its table) is given.
    fn phase_at_instant<T: Sample>(
        &self,
        images: &[&[T]],
        first_image: usize,
        s: usize,
        motion: Option<(&[f32], &MotionTable)>,
    ) -> Result<PhaseMap, DecodeError> {
        let mut m = self.phase_of(images, first_image, s)?;
        if let Some((r, table)) = motion {
            self.compensate(&mut m, images, first_image, s, table, r);
        }
        Ok(m)
    }

    /// N-step analysis of set `s` of a window starting at image `first_image`.
    pub fn set_phase<T: Sample>(&self, images: &[&[T]], first_image: usize, s: usize) -> Result<PhaseMap, DecodeError> {
        self.check(images)?;
        self.phase_of(images, first_image, s)
    }

    /// [`set_phase`](Self::set_phase) of the triangulated set with the motion
    /// compensation [`decode_with`](Self::decode_with) applies for `rate` (the phase a
    /// decode unwraps; for diagnostics). Without compensation (`max_phase_rate` 0) it
    /// is the plain phase.
    pub fn compensated_phase<T: Sample>(
        &self,
        images: &[&[T]],
        first_image: usize,
        rate: &[f32],
    ) -> Result<PhaseMap, DecodeError> {
        self.check(images)?;
        phase::check_raster("phase rate", rate.len(), self.tri.width, self.tri.height)?;
        let motion = self.motion_table(first_image).map(|t| (rate, t));
        self.phase_at_instant(images, first_image, self.triangulated_set(), motion)
    }

    fn check<T: Sample>(&self, images: &[&[T]]) -> Result<(), DecodeError> {
        let p = self.patterns();
        if images.len() != p {
            return Err(DecodeError::ImageCount { expected: p, got: images.len() });
        }
        let npix = self.tri.width * self.tri.height;
        for (index, im) in images.iter().enumerate() {
            if im.len() != npix {
                return Err(DecodeError::ImageSize { index, expected: npix, got: im.len() });
            }
        }
        Ok(())
    }

    fn phase_of<T: Sample>(&self, images: &[&[T]], first_image: usize, s: usize) -> Result<PhaseMap, DecodeError> {
        Ok(self.kernels[s].map(&self.steps_of(images, first_image, s), self.tri.width, self.tri.height))
    }

    /// The step images of set `s` in a window starting at capture image `first_image`:
    /// pattern index q sits at window position (q - first_image) mod P.
    fn steps_of<'a, T: Sample>(&self, images: &[&'a [T]], first_image: usize, s: usize) -> Vec<&'a [T]> {
        let p = self.patterns();
        let rot = first_image % p;
        (0..self.rig.fringes[s].steps as usize).map(|k| images[(self.set_start[s] + k + p - rot) % p]).collect()
    }

    /// Decodes one 3-D frame. `images` are the P camera images of the window in capture
    /// order, `first_image` the capture index of the first of them (any integer for
    /// sliding windows; a multiple of P for blocks).
    ///
    /// Errors only on a wrong image count or size; images that carry no usable fringe
    /// (all dark, saturated, or inconsistent with the calibration) give an empty or
    /// reduced point set, with the reasons counted in [`DecodeStats`].
    pub fn decode<T: Sample>(&self, images: &[&[T]], first_image: usize) -> Result<Decoded, DecodeError> {
        self.decode_hinted(images, first_image, None)
    }

    /// [`decode`](Self::decode), and where the search along the epipolar line accepts no
    /// cross, a second search near candidate `hint` (another frame's accepted cross,
    /// [`MarkerHit::candidate_index`]) on the cross's vertical arms alone
    /// ([`MarkerSearch::find_near`]), under the same phase check. A sequence decoder
    /// passes the cross of a neighbouring frame: the horizontal arms can fall into a
    /// shadow for a few frames while the vertical one stays lit.
    pub fn decode_hinted<T: Sample>(
        &self,
        images: &[&[T]],
        first_image: usize,
        hint: Option<usize>,
    ) -> Result<Decoded, DecodeError> {
        self.decode_with(images, first_image, hint, None)
    }

    /// [`decode_hinted`](Self::decode_hinted) with motion compensation: `rate` is the
    /// phase velocity of the [triangulated set](Self::triangulated_set) at every pixel,
    /// radians per camera image (from [`phase_rate`](Self::phase_rate)), and that set's
    /// wrapped phase is taken at the window's [instant](Self::instant_image) by
    /// [`MotionTable::apply`] before it is unwrapped and triangulated. The coarser sets
    /// of a temporal decode only pick fringe orders and are left as they are. `None`,
    /// or a configuration with `max_phase_rate` 0, is the plain decode.
    pub fn decode_with<T: Sample>(
        &self,
        images: &[&[T]],
        first_image: usize,
        hint: Option<usize>,
        rate: Option<&[f32]>,
    ) -> Result<Decoded, DecodeError> {
        self.check(images)?;
        if let Some(r) = rate {
            phase::check_raster("phase rate", r.len(), self.tri.width, self.tri.height)?;
        }
        let motion = rate.and_then(|r| self.motion_table(first_image).map(|t| (r, t)));
        let mut stats = DecodeStats::default();
        let (w, h) = (self.tri.width, self.tri.height);
        let n = w * h;
        // (phase map of the triangulated set, absolute order, validity)
        let (fine, order, valid) = match self.cfg.unwrap {
            UnwrapMethod::Spatial => {
                let s = self.spatial_set;
                let m = self.phase_at_instant(images, first_image, s, motion)?;
                stats.valid_pixels = m.mask.iter().filter(|&&b| b).count();
                let (order, valid) = self.spatial_absolute(&m, s, hint, &mut stats)?;
                (m, order, valid)
            }
            UnwrapMethod::Temporal if self.covers_projector(self.by_period[0]) => {
                let points = rows::decode_temporal(self, images, first_image, motion, &mut stats);
                return Ok(Decoded { points, stats });
            }
            UnwrapMethod::Temporal => {
                // Only the triangulated (finest, last) set is compensated.
                let fine_set = self.triangulated_set();
                let maps: Vec<PhaseMap> = self
                    .by_period
                    .iter()
                    .map(|&s| self.phase_at_instant(images, first_image, s, motion.filter(|_| s == fine_set)))
                    .collect::<Result<_, _>>()?;
                // Valid in every set, with offsets that agree with the coarsest set's.
                let mut mask: Vec<bool> = maps[0].mask.clone();
                for m in &maps[1..] {
                    phase::and_valid(&mut mask, &m.mask, &m.offset, &maps[0].offset, self.cfg.mask.max_offset_change);
                }
                stats.valid_pixels = mask.iter().filter(|&&b| b).count();
                let c = self.by_period[0];
                let mut order = if self.covers_projector(c) {
                    temporal::coarsest_order(
                        &maps[0].phase,
                        &mask,
                        self.rig.fringes[c].period,
                        self.rig.projector.width as f64,
                    )
                    .unwrap_or_else(|| vec![0; n])
                } else {
                    let mut m0 = maps[0].clone();
                    m0.mask = mask.clone();
                    let (o, v) = self.spatial_absolute(&m0, c, hint, &mut stats)?;
                    mask = v;
                    o
                };
                for i in 1..maps.len() {
                    let (sc, sf) = (self.by_period[i - 1], self.by_period[i]);
                    order = temporal::refine_order(
                        &maps[i - 1].phase,
                        &order,
                        self.rig.fringes[sc].period,
                        &maps[i].phase,
                        self.rig.fringes[sf].period,
                        &mut mask,
                        w,
                        h,
                        &self.cfg.temporal,
                    )?;
                }
                let resolved = mask.iter().filter(|&&b| b).count();
                stats.pixels_dropped = stats.valid_pixels - resolved;
                let fine = maps.into_iter().last().expect("at least one set");
                (fine, order, mask)
            }
        };
        let set = self.triangulated_set();
        let points = self.triangulate_all(&fine, &order, &valid, self.rig.fringes[set].period, &mut stats);
        Ok(Decoded { points, stats })
    }

    /// Spatial unwrapping of set `s` (using `m.mask`) plus absolute orders; `hint` as in
    /// [`decode_hinted`](Self::decode_hinted).
    fn spatial_absolute(
        &self,
        m: &PhaseMap,
        s: usize,
        hint: Option<usize>,
        stats: &mut DecodeStats,
    ) -> Result<(Vec<i32>, Vec<bool>), DecodeError> {
        let (w, h) = (m.width, m.height);
        let g = spatial::unwrap_spatial(&m.phase, &m.mask, w, h, &self.cfg.spatial)?;
        stats.groups = g.sizes.len();
        let mut offset: Vec<Option<i32>> = vec![None; g.sizes.len()];
        let set = &self.rig.fringes[s];
        if let Some(search) = &self.search[s] {
            // The first candidate whose group phase agrees with the marker's (in the
            // group most of its arm's rows touch): `(placed, hit)`, with the orders of
            // every group beside the arm that agrees too (`absolute::placed_groups`).
            let accept = |hits: Vec<MarkerHit>| {
                hits.into_iter().find_map(|mut hit| {
                    let orders = search.group_orders(&hit, m, &g, &self.cfg.marker);
                    hit.phase_residual = orders.first()?.2;
                    let placed = absolute::placed_groups(&orders, self.cfg.marker.max_phase_residual);
                    (!placed.is_empty()).then_some((placed, hit))
                })
            };
            // Best score first along the epipolar line; then, with a hint, nearest first
            // on the vertical arms alone.
            let accepted = accept(search.find(m, &self.cfg.marker))
                .or_else(|| hint.and_then(|h| accept(search.find_near(m, &self.cfg.marker, h))));
            if let Some((placed, hit)) = accepted {
                for (label, k) in placed {
                    offset[label as usize] = Some(k);
                    stats.groups_marker += 1;
                }
                stats.marker = Some(hit);
            }
        }
        let use_prior = set.marker.is_none() || self.cfg.unresolved == Unresolved::Prior;
        if let (true, Some(wd)) = (use_prior, self.rig.working_distance) {
            for (label, o) in offset.iter_mut().enumerate() {
                if o.is_none() {
                    *o = absolute::prior_order(
                        label as u32,
                        &m.phase,
                        &g,
                        &self.tri,
                        set.period,
                        self.rig.projector.width as f64,
                        wd,
                    );
                    if o.is_some() {
                        stats.groups_prior += 1;
                    }
                }
            }
        }
        stats.groups_dropped = offset.iter().filter(|o| o.is_none()).count();
        let mut order = vec![0i32; w * h];
        let mut valid = vec![false; w * h];
        let kept: usize = order
            .par_chunks_mut(w)
            .zip(valid.par_chunks_mut(w))
            .enumerate()
            .map(|(j, (o, v))| {
                let mut kept = 0;
                for i in 0..w {
                    let p = j * w + i;
                    let l = g.label[p];
                    if l == NO_GROUP {
                        continue;
                    }
                    if let Some(k) = offset[l as usize] {
                        o[i] = g.order[p] + k;
                        v[i] = true;
                        kept += 1;
                    }
                }
                kept
            })
            .sum();
        let before = m.mask.iter().filter(|&&b| b).count();
        stats.pixels_dropped += before - kept;
        Ok((order, valid))
    }

    fn triangulate_all(
        &self,
        m: &PhaseMap,
        order: &[i32],
        valid: &[bool],
        period: f64,
        stats: &mut DecodeStats,
    ) -> Points {
        let w = m.width;
        let lim = self.limits(period);
        // Blocks of rows in parallel (few allocations: each block's buffers are sized
        // to its valid pixels up front), joined in raster order into buffers of the exact
        // total size.
        const ROWS: usize = 16;
        let blocks: Vec<(Points, usize)> = (0..m.height.div_ceil(ROWS))
            .into_par_iter()
            .map(|b| {
                let (j0, j1) = (b * ROWS, ((b + 1) * ROWS).min(m.height));
                let cap = valid[j0 * w..j1 * w].iter().filter(|&&v| v).count();
                let mut out = rows::BlockPoints::new(cap);
                let (mut xyz, mut keep) = (vec![0f32; 3 * w], vec![false; w]);
                let mut kept = 0usize;
                for j in j0..j1 {
                    let r = j * w..(j + 1) * w;
                    kept += rows::triangulate_row(
                        &lim,
                        &self.tri,
                        j * w,
                        &m.phase[r.clone()],
                        &order[r.clone()],
                        &m.modulation[r.clone()],
                        &valid[r.clone()],
                        &mut xyz,
                        &mut keep,
                    );
                    out.push_row(j, &xyz, &m.modulation[j * w..(j + 1) * w], &keep);
                }
                // Valid pixels the triangulation did not accept.
                (out.finish(), cap - kept)
            })
            .collect();
        let mut parts = Vec::with_capacity(blocks.len());
        for (pts, rejected) in blocks {
            parts.push(pts);
            stats.pixels_rejected += rejected;
        }
        Points::join(parts)
    }

    /// What [`triangulate_all`](Self::triangulate_all) accepts for a set of period
    /// `period`.
    fn limits(&self, period: f64) -> rows::Limits {
        let [z0, z1] = self.cfg.depth_range;
        rows::Limits { columns: self.rig.projector.width as f64, z0, z1, scale: period / TAU }
    }
}
