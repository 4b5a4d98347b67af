//! Temporal fusion: before anything is generated, hole pixels are filled from what the frames
//! around them measured. Each neighbour within ±K frames is warped into the current frame
//! (z-buffered, obstacles of every frame left out), and a hole pixel takes a value only where
//! the views that see it agree. What no frame saw is left to the inpainter.
//!
//! Ego-motion between consecutive frames comes from the log's poses (`/tf`, odometry, a pose
//! topic) or from ICP; a log pose that disagrees with ICP, a missing transform, a time jump or
//! a change of camera is warned about with its topic and stamp, and the stage falls back to
//! ICP or to no fusion across that frame. State depends only on the window.

pub mod icp;
pub mod vo;

use std::collections::VecDeque;

use crate::disparity::{Grid, Mask};
use crate::frame::{Frame, FramePose};
use crate::pose::{self, Iso, PoseSource, PoseTracker};

#[derive(Clone, Debug)]
pub struct FusionConfig {
    /// Frames on each side (`--fusion-window`); 0 turns fusion off.
    pub window: usize,
    pub pose_source: PoseSource,
    /// Views agree when their disparities differ by at most `tolerance_px + tolerance_rel·d`.
    pub tolerance_px: f32,
    pub tolerance_rel: f32,
    /// Agreeing views a pixel needs where several neighbours saw it (the nearest such group
    /// wins).
    pub min_views: usize,
    /// A pixel that one neighbour alone saw takes that view: nothing contradicts it, and
    /// behind a parked car the frames nearest to it are often the only ones that see past it.
    /// Off (`--fusion-require-agreement`), such pixels are left to the inpainter.
    pub lone_view: bool,
    /// A stamp gap longer than this between consecutive frames is a time jump, ns.
    pub max_gap_ns: u64,
    /// An ICP step faster than this (m/s) is taken as ICP locked onto repeated structure, not
    /// motion: the frame is not fused with the ones before, and the next step starts afresh.
    pub max_speed: f64,
    /// Obstacle masks of the neighbours are grown by this many pixels first (a matcher
    /// fattens objects' outlines).
    pub mask_dilate: usize,
    /// Fill invalid pixels too (as `--fill-invalid` does for the inpainter).
    pub fill_invalid: bool,
    /// A log pose whose step differs from ICP's by more than this (m, degrees; plus 10 % of
    /// the step across it and 50 % along it) is not used where the data fit it worse.
    pub max_disagreement: (f64, f64),
    /// Where both frames of a step have camera images (logs the matcher made disparity for)
    /// and the log gives no pose, the step comes from tracking image corners
    /// ([`vo`]) instead of ICP, which a matcher's disparity misleads (RESULTS.md); ICP
    /// remains where tracking fails.
    pub visual_odometry: bool,
    pub vo: vo::VoConfig,
    /// Whether log poses are checked against ICP at all (`--trust-log-poses` turns it off).
    /// On disparity a matcher made ICP settles short of the step, and the check then sets
    /// exact poses aside for its own (RESULTS.md).
    pub check_log_poses: bool,
    pub icp: icp::IcpConfig,
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            window: 10,
            pose_source: PoseSource::Auto,
            tolerance_px: 0.5,
            tolerance_rel: 0.03,
            min_views: 2,
            lone_view: true,
            max_gap_ns: 1_000_000_000,
            // Above any road vehicle's speed.
            max_speed: 70.0,
            mask_dilate: 3,
            fill_invalid: false,
            max_disagreement: (0.1, 0.5),
            check_log_poses: true,
            visual_odometry: true,
            vo: vo::VoConfig::default(),
            icp: icp::IcpConfig::default(),
        }
    }
}

impl FusionConfig {
    pub fn enabled(&self) -> bool {
        self.window > 0 && self.pose_source != PoseSource::None
    }

    /// How far two views at disparity `d` may differ and still agree.
    fn tolerance(&self, d: f32) -> f32 {
        self.tolerance_px + self.tolerance_rel * d
    }
}

/// What the stage did over a run.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct FusionReport {
    /// Frame steps whose motion came from the log's poses, from ICP, or that had none.
    pub steps_log: u64,
    pub steps_icp: u64,
    /// Steps whose motion came from the camera images (`FusionConfig::visual_odometry`).
    #[serde(default)]
    pub steps_vo: u64,
    pub steps_none: u64,
    /// Log poses set aside for ICP's (missing transform, disagreement).
    pub fallbacks: u64,
    /// Hole pixels filled from other frames, and hole pixels seen (before fusion).
    pub fused_px: u64,
    pub hole_px: u64,
    pub warnings: Vec<String>,
}

/// Tiles of a frame's measured, obstacle-free disparity, for culling the warp (8 px culls
/// more than 16 at little cost; at 4 the corner projections cost more than they cull).
const TILE: usize = 8;

/// Hole pixels per chunk of the parallel merge.
const MERGE_CHUNK: usize = 4096;

struct Entry {
    frame: Frame,
    /// Dilated obstacle mask; None when the frame has no mask (it then contributes nothing).
    exclude: Option<Mask>,
    /// Per tile: (min, max) disparity of its usable pixels; min > max when none.
    tiles: Vec<(f32, f32)>,
    /// This camera → the previous entry's camera; None where the chain breaks. Known once
    /// the entry's `frame.pose` is set.
    step: Option<Iso>,
    /// Number in stream order, naming the entry's ICP surface.
    id: u64,
}

pub struct Fusion {
    cfg: FusionConfig,
    tracker: PoseTracker,
    buf: VecDeque<Entry>,
    /// Index in `buf` of the next frame to emit.
    center: usize,
    /// ICP's surfaces of the latest entries that needed them (a stale one lends its buffers
    /// to the next).
    surfaces: PerStep<icp::Surface>,
    /// The image odometry's pyramids of the latest entries' left images (each frame's serves
    /// the step into it and the step out of it).
    pyramids: PerStep<vo::Pyramid>,
    /// Id of the next entry.
    next_id: u64,
    /// Whether the disparity was measured for sub-pixel locking (once a run: a log's matcher
    /// does not change).
    locking_checked: bool,
    /// The previous step: where ICP starts when the log has no pose.
    last_motion: Option<Iso>,
    /// Chained pose for the output `/tf`.
    odom: Iso,
    /// The camera's pose in the log's root, when the step just found came from the log.
    anchor: Option<Iso>,
    report: FusionReport,
}

/// Sub-pixel locking ([`crate::Disparity::subpixel_locking`]) above which ICP is warned about:
/// drawn-noise synth disparity is at 0.8–1.0, our matcher's at 3.6–5.4 on synth and 2.6 on
/// the KITTI frame, OpenCV StereoSGBM's 4.7 there.
const LOCKED: f64 = 2.0;

/// Root frame of the poses written to the output `/tf`.
pub const ODOM_FRAME: &str = "depthfill_odom";

impl Fusion {
    pub fn new(cfg: FusionConfig) -> Self {
        Fusion {
            cfg,
            tracker: PoseTracker::default(),
            buf: VecDeque::new(),
            center: 0,
            surfaces: PerStep::default(),
            pyramids: PerStep::default(),
            next_id: 0,
            locking_checked: false,
            last_motion: None,
            odom: Iso::identity(),
            anchor: None,
            report: FusionReport::default(),
        }
    }

    pub fn report(&self) -> &FusionReport {
        &self.report
    }

    fn warn(&mut self, msg: String) {
        tracing::warn!("{msg}");
        if self.report.warnings.len() < 20 {
            self.report.warnings.push(msg);
        }
    }

    /// Takes the next frame (in stream order); returns the frames now complete.
    pub fn push(&mut self, mut frame: Frame) -> Vec<Frame> {
        for s in std::mem::take(&mut frame.poses) {
            self.tracker.add(s);
        }
        // A log without a mask topic has nothing to fuse into (unless invalid pixels are
        // filled too): its frames pass at once, without ego-motion.
        if !self.cfg.enabled() || (!frame.mask_expected && !self.cfg.fill_invalid) {
            return vec![frame];
        }
        // The previous frame's motion is resolved now: the poses logged up to this frame
        // are known.
        self.resolve_last();
        let exclude = frame
            .mask
            .as_ref()
            .map(|m| exclusion(&frame.disparity, m, &self.cfg));
        let tiles = tiles(&frame, exclude.as_ref());
        // The pose is this stage's to set: it marks the entry resolved.
        frame.pose = None;
        self.buf.push_back(Entry {
            frame,
            exclude,
            tiles,
            step: None,
            id: self.next_id,
        });
        self.next_id += 1;
        self.emit(false)
    }

    /// End of the stream: the frames still held.
    pub fn finish(&mut self) -> Vec<Frame> {
        if !self.cfg.enabled() {
            return Vec::new();
        }
        self.resolve_last();
        self.emit(true)
    }

    fn emit(&mut self, all: bool) -> Vec<Frame> {
        let k = self.cfg.window;
        let mut out = Vec::new();
        // A frame is complete once K resolved frames follow it.
        while self.center < self.buf.len() {
            let resolved_after = self
                .buf
                .iter()
                .skip(self.center + 1)
                .filter(|e| e.resolved())
                .count();
            if !all && resolved_after < k {
                break;
            }
            let fused = self.fuse(self.center);
            let e = &mut self.buf[self.center];
            // The neighbours need the disparity and mask only: the images move on.
            let (images, confidence) = (e.frame.images.take(), e.frame.confidence.take());
            let mut f = e.frame.clone();
            (f.images, f.confidence) = (images, confidence);
            f.fused = fused.map(Box::new);
            out.push(f);
            self.center += 1;
            while self.center > k {
                self.buf.pop_front();
                self.center -= 1;
            }
        }
        out
    }

    /// Finds the motion of the newest entry relative to the one before.
    fn resolve_last(&mut self) {
        let n = self.buf.len();
        if n == 0 || self.buf[n - 1].resolved() {
            return;
        }
        self.anchor = None;
        let step = self.motion(n - 1);
        self.last_motion = step;
        // Where the log gives the camera's pose, the output pose is that pose (so
        // `depthfill_odom` is the log's root, and a fleet unit's poses match a whole run's);
        // elsewhere the steps chain on: P_this = P_prev · (this → prev).
        match (self.anchor.take(), &step) {
            (Some(p), _) => self.odom = p,
            (None, Some(s)) => self.odom *= s,
            (None, None) => {
                if let Some(p) = self.log_pose(n - 1) {
                    self.odom = p;
                }
            }
        }
        let odom = self.odom;
        let e = &mut self.buf[n - 1];
        e.step = step;
        e.frame.pose = Some(Box::new(FramePose {
            root: ODOM_FRAME.into(),
            transform: odom,
        }));
    }

    /// Warns where ICP is to run on a frame without camera images whose disparity locks to
    /// whole pixels the way a stereo matcher's sub-pixel fit does: on such disparity ICP's
    /// steps fall well short (RESULTS.md), and nothing else here can tell. Measured on the
    /// first such frame with enough valid pixels, not on every frame.
    fn warn_locking(&mut self, i: usize) {
        let f = &self.buf[i].frame;
        if self.locking_checked || f.images.is_some() {
            return;
        }
        let Some(k) = f.disparity.subpixel_locking() else {
            return;
        };
        self.locking_checked = true;
        if k <= LOCKED {
            return;
        }
        let what = f.describe();
        self.warn(format!(
            "{what}: the disparity locks to whole pixels ({k:.1}× as many values near a whole \
             pixel as near a half), as a stereo matcher's does, and ICP's ego-motion on such \
             disparity falls well short of the steps; give the left camera images \
             (--image-topic) or, with good poses in the log, --trust-log-poses"
        ));
    }

    /// Computes ICP's surfaces of entries `i - 1` and `i` where they are not at hand. They
    /// are made only when ICP runs: a step from the camera images or a trusted log pose
    /// needs none.
    fn make_surfaces(&mut self, i: usize) {
        let (prev, cur) = (&self.buf[i - 1], &self.buf[i]);
        for e in [prev, cur] {
            self.surfaces.ensure([prev.id, cur.id], e.id, |spare| {
                icp::surface_in(
                    &e.frame.disparity,
                    e.exclude.as_ref(),
                    &e.frame.camera,
                    self.cfg.icp.max_depth,
                    spare,
                )
            });
        }
    }

    /// ICP's surfaces of entries `i` and `i - 1` (source and target), once
    /// [`Self::make_surfaces`] made them.
    fn surfaces(&self, i: usize) -> (&icp::Surface, &icp::Surface) {
        let of = |k: usize| {
            self.surfaces
                .get(self.buf[k].id)
                .expect("made by make_surfaces")
        };
        (of(i), of(i - 1))
    }

    /// Whether steps are to come from the log's poses.
    fn log_wanted(&self) -> bool {
        matches!(self.cfg.pose_source, PoseSource::Tf | PoseSource::Odom)
            || (self.cfg.pose_source == PoseSource::Auto
                && (self.tracker.has_tf() || self.tracker.has_odom() || self.tracker.has_pose()))
    }

    /// Entry `i`'s camera pose from the log, where poses come from it.
    fn log_pose(&self, i: usize) -> Option<Iso> {
        if !self.log_wanted() {
            return None;
        }
        let f = &self.buf[i].frame;
        self.tracker
            .camera_pose(&f.frame_id, f.stamp, self.cfg.pose_source)
            .ok()
            .map(|p| p.transform)
    }

    /// This camera → previous camera for entry `i`, or None (with a warning where it is a
    /// fault of the log rather than its start).
    fn motion(&mut self, i: usize) -> Option<Iso> {
        if i == 0 {
            return None;
        }
        let (prev, cur) = (&self.buf[i - 1].frame, &self.buf[i].frame);
        let what = cur.describe();
        let (prev_stamp, cur_stamp) = (prev.stamp, cur.stamp);
        if prev.disparity.width != cur.disparity.width
            || prev.disparity.height != cur.disparity.height
            || prev.frame_id != cur.frame_id
            || prev.camera != cur.camera
        {
            self.warn(format!(
                "{what}: the camera or frame size changed; not fused with the frames before"
            ));
            self.report.steps_none += 1;
            return None;
        }
        if cur.stamp <= prev.stamp || cur.stamp - prev.stamp > self.cfg.max_gap_ns {
            self.warn(format!(
                "{what}: stamp {} ns after the previous frame's {} ns (a time jump or frames out \
                 of order); not fused with the frames before",
                cur.stamp, prev.stamp
            ));
            self.report.steps_none += 1;
            return None;
        }
        let mut from_log = None;
        if self.log_wanted() {
            let (fid, ps, cs) = (cur.frame_id.clone(), prev.stamp, cur.stamp);
            let src = self.cfg.pose_source;
            match (
                self.tracker.camera_pose(&fid, ps, src),
                self.tracker.camera_pose(&fid, cs, src),
            ) {
                (Ok(a), Ok(b)) if a.root == b.root => {
                    from_log = Some((a.transform.inverse() * b.transform, b.source, b.transform))
                }
                (Ok(a), Ok(b)) => {
                    let msg = format!(
                        "{what}: poses in different roots ({} and {}); using ICP",
                        a.root, b.root
                    );
                    self.report.fallbacks += 1;
                    self.warn(msg);
                }
                (Err(e), _) | (_, Err(e)) => {
                    self.report.fallbacks += 1;
                    self.warn(format!("{what}: no pose from the log ({e}); using ICP"));
                }
            }
        }
        // Where the frames have camera images, a log pose is checked against their step
        // instead of ICP's, which the matcher's disparity misleads.
        if let (Some((log, source, pose)), true, true) = (
            &from_log,
            self.cfg.visual_odometry,
            self.cfg.check_log_poses,
        ) {
            if let Some(t) = self.visual_step(i) {
                let (off, dt, da) = self.disagree(log, &t);
                if off {
                    self.report.fallbacks += 1;
                    self.report.steps_vo += 1;
                    self.warn(format!(
                        "{what}: the step from {source} differs from the camera images' by \
                         {dt:.3} m and {da:.2}°; using the images'"
                    ));
                    return Some(t);
                }
                self.report.steps_log += 1;
                self.anchor = Some(*pose);
                return Some(*log);
            }
        }
        if from_log.is_none() && self.cfg.visual_odometry {
            if let Some(t) = self.visual_step(i) {
                if speed(&t, prev_stamp, cur_stamp) <= self.cfg.max_speed {
                    self.report.steps_vo += 1;
                    return Some(t);
                }
            }
        }
        // Checking a log pose starts at it and needs only a coarser fit. Down a straight
        // street the forward translation is weakly constrained, so a pose wrong only in the
        // distance driven can pass; errors across the street, in height or in rotation are
        // caught.
        let trusted = from_log.is_some() && !self.cfg.check_log_poses;
        if !trusted {
            self.warn_locking(i);
            self.make_surfaces(i);
        }
        let icp = (!trusted).then(|| self.surfaces(i)).and_then(|(src, dst)| {
            match (&from_log, &self.last_motion) {
                (Some((log, _, _)), _) => icp::align(src, dst, log, &self.cfg.icp.check()),
                (None, Some(prev)) => icp::align_symmetric(src, dst, prev, &self.cfg.icp),
                (None, None) => icp::align_from_rest(src, dst, &self.cfg.icp),
            }
        });
        match (from_log, icp) {
            (Some((log, source, pose)), Some(icp)) => {
                let (off, dt, da) = self.disagree(&log, &icp.transform);
                // ICP can settle wrong where the street leaves a direction unconstrained: the
                // log pose is set aside only when the data fit it clearly worse.
                let fits_worse = || {
                    let (src, dst) = self.surfaces(i);
                    let (n_log, c_log) = icp::fit_at(src, dst, &log, &self.cfg.icp);
                    let (n_icp, c_icp) = icp::fit_at(src, dst, &icp.transform, &self.cfg.icp);
                    n_log * 20 < n_icp * 19 || c_log > 1.25 * c_icp
                };
                if off && fits_worse() {
                    self.report.fallbacks += 1;
                    self.warn(format!(
                        "{what}: the step from {source} differs from ICP's by {dt:.3} m and \
                         {da:.2}°; using ICP"
                    ));
                    // Refined with the full fit from the check's result.
                    let (src, dst) = self.surfaces(i);
                    let full = icp::align(src, dst, &icp.transform, &self.cfg.icp)
                        .map_or(icp.transform, |f| f.transform);
                    self.report.steps_icp += 1;
                    Some(full)
                } else {
                    self.report.steps_log += 1;
                    self.anchor = Some(pose);
                    Some(log)
                }
            }
            (Some((log, _, pose)), None) => {
                self.report.steps_log += 1;
                self.anchor = Some(pose);
                Some(log)
            }
            (None, Some(icp)) => {
                let speed = speed(&icp.transform, prev_stamp, cur_stamp);
                if speed > self.cfg.max_speed {
                    self.report.steps_none += 1;
                    self.warn(format!(
                        "{what}: ICP's step is {:.2} m in {:.0} ms ({speed:.0} m/s), not a \
                         vehicle's motion; not fused with the frames before",
                        icp.transform.translation.vector.norm(),
                        (cur_stamp - prev_stamp) as f64 * 1e-6
                    ));
                    return None;
                }
                self.report.steps_icp += 1;
                Some(icp.transform)
            }
            (None, None) => {
                self.report.steps_none += 1;
                self.warn(format!(
                    "{what}: no ego-motion (too few measured points for ICP); not fused with \
                     the frames before"
                ));
                None
            }
        }
    }

    /// Whether a log's step and an estimated one disagree, with their distance (m) and angle
    /// (°) apart. Along the step ICP itself errs by up to about a tenth of it on streets that
    /// pin the forward motion only by a few poles and edges (RESULTS.md), so there the two
    /// may differ by half a step before the log pose is questioned; across it, and in
    /// rotation, the estimates are tight.
    fn disagree(&self, log: &Iso, est: &Iso) -> (bool, f64, f64) {
        let d = est.inverse() * log;
        let (dt, da) = (d.translation.vector.norm(), pose::angle_deg(&d));
        let (max_t, max_a) = self.cfg.max_disagreement;
        let step = log.translation.vector;
        let dir = step
            .try_normalize(1e-9)
            .unwrap_or_else(nalgebra::Vector3::z);
        let along = d.translation.vector.dot(&dir);
        let across = (d.translation.vector - dir * along).norm();
        let off = across > max_t + 0.1 * step.norm()
            || along.abs() > max_t + 0.5 * step.norm()
            || da > max_a;
        (off, dt, da)
    }

    /// Entry `i`'s step from the camera images of it and the entry before, where both have
    /// them and enough corners track.
    fn visual_step(&mut self, i: usize) -> Option<Iso> {
        let (prev, cur) = (&self.buf[i - 1], &self.buf[i]);
        let (a, b) = (prev.frame.images.as_ref()?, cur.frame.images.as_ref()?);
        for (e, im) in [(prev, a), (cur, b)] {
            self.pyramids.ensure([prev.id, cur.id], e.id, |_| {
                vo::Pyramid::new(&im.left, self.cfg.vo.levels)
            });
        }
        let guess = self.last_motion.unwrap_or_else(Iso::identity);
        vo::step(
            self.pyramids.get(prev.id)?,
            &prev.frame.disparity,
            prev.exclude.as_ref(),
            self.pyramids.get(cur.id)?,
            &cur.frame.camera,
            &guess,
            &self.cfg.vo,
        )
        .map(|(t, _)| t)
    }

    /// Neighbour `j` camera → camera `c`, chained through the steps between them.
    fn relative(&self, c: usize, j: usize) -> Option<Iso> {
        let mut t = Iso::identity();
        if j < c {
            for i in (j + 1..=c).rev() {
                t *= self.buf[i].step?.inverse();
            }
        } else {
            for i in c + 1..=j {
                t *= self.buf[i].step?;
            }
        }
        Some(t)
    }

    /// Disparity filled from the neighbours at hole pixels of entry `c` (0 elsewhere), or
    /// None when the frame has no hole.
    fn fuse(&mut self, c: usize) -> Option<Grid<f32>> {
        let cur = &self.buf[c].frame;
        let hole =
            crate::pipeline::hole_mask(&cur.disparity, cur.mask.as_ref(), self.cfg.fill_invalid)?;
        let (w, h) = (hole.width, hole.height);
        // Hole pixels are numbered in raster order: the z-buffers and the candidates are
        // indexed by that number, so their size and every pass over them follow the hole,
        // not the frame.
        let mut slot = vec![u32::MAX; w * h];
        let mut pix = Vec::new();
        for (i, &m) in hole.data.iter().enumerate() {
            if m != 0 {
                slot[i] = pix.len() as u32;
                pix.push(i as u32);
            }
        }
        let n_hole = pix.len();
        if n_hole == 0 {
            return None;
        }
        self.report.hole_px += n_hole as u64;
        let lo = c.saturating_sub(self.cfg.window);
        let hi = (c + self.cfg.window).min(self.buf.len() - 1);
        let views = hi - lo;
        let mut cands = vec![0.0f32; n_hole * views.max(1)];
        let mut count = vec![0u8; n_hole];
        let cam = cur.camera;
        let occ = HoleTiles::new(&hole);
        // Neighbours into their own z-buffers, as many side by side as there are workers
        // (so memory holds that many buffers, not the window's). The vote sorts its
        // candidates, so the merge order does not matter.
        let jobs: Vec<(usize, Iso)> = (lo..=hi)
            .filter(|&j| j != c && self.buf[j].exclude.is_some())
            .filter_map(|j| Some((j, self.relative(c, j)?)))
            .collect();
        let workers = rayon::current_num_threads().max(1);
        let mut zbufs = vec![vec![0.0f32; n_hole]; workers.min(jobs.len())];
        for group in jobs.chunks(workers) {
            use rayon::prelude::*;
            let buf = &self.buf;
            zbufs
                .par_iter_mut()
                .zip(group.par_iter())
                .for_each(|(zbuf, (j, t))| {
                    zbuf.fill(0.0);
                    warp_into(&buf[*j], t, &cam, &slot, &occ, zbuf);
                });
            // Merged into the candidates in chunks of hole pixels side by side; each pixel
            // takes the group's views in order, so the result does not depend on the split.
            let zbufs = &zbufs[..group.len()];
            let cfg = &self.cfg;
            count
                .par_chunks_mut(MERGE_CHUNK)
                .zip(cands.par_chunks_mut(MERGE_CHUNK * views.max(1)))
                .zip(pix.par_chunks(MERGE_CHUNK))
                .enumerate()
                .for_each(|(ci, ((count, cands), pix))| {
                    let base = ci * MERGE_CHUNK;
                    for zbuf in zbufs {
                        let zs = &zbuf[base..base + pix.len()];
                        for (s, (&z, &i)) in zs.iter().zip(pix).enumerate() {
                            if z <= 0.0 {
                                continue;
                            }
                            // A background point in front of what this frame measured there
                            // is impossible.
                            let d_cur = cur.disparity.data[i as usize];
                            if d_cur > 0.0 && z > d_cur + cfg.tolerance(d_cur) {
                                continue;
                            }
                            let k = count[s] as usize;
                            cands[s * views + k] = z;
                            count[s] += 1;
                        }
                    }
                });
        }
        let mut out = Grid {
            width: w,
            height: h,
            data: vec![0.0f32; w * h],
        };
        // The vote, hole pixels side by side; each sorts its own candidates in place.
        let values: Vec<f32> = {
            use rayon::prelude::*;
            let cfg = &self.cfg;
            count
                .par_iter()
                .zip(cands.par_chunks_mut(views.max(1)))
                .map(|(&n, c)| {
                    let n = n as usize;
                    if n == 1 && cfg.lone_view {
                        return c[0];
                    }
                    if n < cfg.min_views {
                        return 0.0;
                    }
                    vote(cfg, &mut c[..n]).unwrap_or(0.0)
                })
                .collect()
        };
        let mut fused = 0u64;
        for (&i, &d) in pix.iter().zip(&values) {
            if d > 0.0 {
                out.data[i as usize] = d;
                fused += 1;
            }
        }
        self.report.fused_px += fused;
        Some(out)
    }
}

/// What a step derives from each of its two entries (ICP's surfaces, the image pyramids), by
/// entry id, kept for the next step, which shares one entry: two at most.
struct PerStep<T>(Vec<(u64, T)>);

impl<T> Default for PerStep<T> {
    fn default() -> Self {
        PerStep(Vec::new())
    }
}

impl<T> PerStep<T> {
    fn get(&self, id: u64) -> Option<&T> {
        self.0.iter().find(|(j, _)| *j == id).map(|(_, v)| v)
    }

    /// Makes entry `id`'s value where it is not at hand, for a step between the entries
    /// `step`. `make` gets one that no entry of the step needs any more, if there is one, to
    /// write into.
    fn ensure(&mut self, step: [u64; 2], id: u64, make: impl FnOnce(Option<T>) -> T) {
        if self.get(id).is_some() {
            return;
        }
        let stale = self
            .0
            .iter()
            .position(|(j, _)| !step.contains(j))
            .map(|j| self.0.swap_remove(j).1);
        let v = make(stale);
        self.0.push((id, v));
    }
}

/// How fast (m/s) a step `t` between frames stamped `prev` and `cur` (ns) moves the camera.
fn speed(t: &Iso, prev: u64, cur: u64) -> f64 {
    t.translation.vector.norm() / ((cur - prev) as f64 * 1e-9)
}

/// The value the views agree on: the nearest group of at least `min_views` views within the
/// tolerance. In a static world a surface that two views saw on this pixel's ray hides
/// whatever lies behind it, however many views saw past it from elsewhere.
fn vote(cfg: &FusionConfig, c: &mut [f32]) -> Option<f32> {
    c.sort_by(|a, b| b.total_cmp(a));
    for i in 0..c.len() {
        let tol = cfg.tolerance(c[i]);
        let n = c[i..].iter().take_while(|&&x| c[i] - x <= tol).count();
        if n >= cfg.min_views {
            return Some(c[i + n / 2]);
        }
    }
    None
}

impl Entry {
    /// Whether its motion has been worked out (every resolved entry has a pose).
    fn resolved(&self) -> bool {
        self.frame.pose.is_some()
    }
}

/// The pixels of a frame that fusion takes nothing from: its obstacles, and the ring of
/// `mask_dilate` pixels around them except where a pixel there lies clearly behind every
/// measured obstacle pixel near it. A matcher fattens an obstacle's outline onto the
/// background beside it, and a segmentation may stop short of the outline: both leave the
/// obstacle's disparity in the ring, which this test catches. A ring pixel behind the obstacle
/// by more than twice the vote's tolerance is background seen past it, and that is what the
/// frames around a hole see of the background just behind its obstacle.
fn exclusion(d: &crate::Disparity, m: &Mask, cfg: &FusionConfig) -> Mask {
    use rayon::prelude::*;
    let r = cfg.mask_dilate;
    let ring = crate::disparity::dilate(m, r);
    let (w, h) = (d.width, d.height);
    let mut out = ring.clone();
    out.data
        .par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(y, row)| {
            for (x, o) in row.iter_mut().enumerate() {
                let i = y * w + x;
                let disp = d.data[i];
                if ring.data[i] == 0 || m.data[i] != 0 || disp <= 0.0 {
                    continue;
                }
                // The farthest measured obstacle pixel within the ring's reach.
                let mut farthest = f32::MAX;
                for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                    let (ms, ds) = (&m.data[yy * w..(yy + 1) * w], &d.data[yy * w..(yy + 1) * w]);
                    for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                        if ms[xx] != 0 && ds[xx] > 0.0 {
                            farthest = farthest.min(ds[xx]);
                        }
                    }
                }
                if farthest < f32::MAX && disp + 2.0 * cfg.tolerance(farthest) < farthest {
                    *o = 0;
                }
            }
        });
    out
}

fn tiles(frame: &Frame, exclude: Option<&Mask>) -> Vec<(f32, f32)> {
    let d = &frame.disparity;
    let (tw, th) = (d.width.div_ceil(TILE), d.height.div_ceil(TILE));
    let mut t = vec![(f32::MAX, f32::MIN); tw * th];
    let Some(ex) = exclude else {
        return t;
    };
    use rayon::prelude::*;
    let w = d.width;
    t.par_chunks_mut(tw).enumerate().for_each(|(ty, trow)| {
        for v in ty * TILE..((ty + 1) * TILE).min(d.height) {
            let (row, ex) = (&d.data[v * w..(v + 1) * w], &ex.data[v * w..(v + 1) * w]);
            for (u, (&x, &m)) in row.iter().zip(ex).enumerate() {
                if x > 0.0 && m == 0 {
                    let e = &mut trow[u / TILE];
                    e.0 = e.0.min(x);
                    e.1 = e.1.max(x);
                }
            }
        }
    });
    t
}

/// Which tiles of the current frame hold hole pixels, as a summed-area table.
struct HoleTiles {
    tw: usize,
    th: usize,
    sum: Vec<u32>,
}

impl HoleTiles {
    fn new(hole: &Mask) -> Self {
        let (tw, th) = (hole.width.div_ceil(TILE), hole.height.div_ceil(TILE));
        let mut occ = vec![0u32; tw * th];
        for (v, row) in hole.data.chunks_exact(hole.width).enumerate() {
            let o = &mut occ[(v / TILE) * tw..(v / TILE + 1) * tw];
            for (u, &m) in row.iter().enumerate() {
                if m != 0 {
                    o[u / TILE] = 1;
                }
            }
        }
        let mut sum = vec![0u32; (tw + 1) * (th + 1)];
        for y in 0..th {
            for x in 0..tw {
                sum[(y + 1) * (tw + 1) + x + 1] =
                    occ[y * tw + x] + sum[y * (tw + 1) + x + 1] + sum[(y + 1) * (tw + 1) + x]
                        - sum[y * (tw + 1) + x];
            }
        }
        HoleTiles { tw, th, sum }
    }

    /// Whether the pixel box [u0, u1] × [v0, v1] (clipped) touches a tile with a hole pixel.
    fn any(&self, u0: f32, u1: f32, v0: f32, v1: f32) -> bool {
        let clip = |x: f32, n: usize| (x.max(0.0) as usize / TILE).min(n);
        let (x0, x1) = (clip(u0, self.tw), clip(u1, self.tw - 1) + 1);
        let (y0, y1) = (clip(v0, self.th), clip(v1, self.th - 1) + 1);
        if u1 < 0.0 || v1 < 0.0 || x0 >= x1 || y0 >= y1 {
            return false;
        }
        let s = |x: usize, y: usize| self.sum[y * (self.tw + 1) + x];
        s(x1, y1) + s(x0, y0) > s(x0, y1) + s(x1, y0)
    }
}

/// Forward-warps neighbour `nb`'s usable pixels into the current frame, keeping the nearest
/// disparity per hole pixel in `zbuf[slot[pixel]]` (`u32::MAX`: not a hole pixel). Tiles
/// whose 8 corners (in pixel and disparity range) project onto no tile holding a hole pixel
/// are skipped: the projection of that convex frustum piece lies within the corners' hull.
fn warp_into(
    nb: &Entry,
    t: &Iso,
    cam: &crate::calib::StereoCamera,
    slot: &[u32],
    occ: &HoleTiles,
    zbuf: &mut [f32],
) {
    let Some(excl) = nb.exclude.as_ref() else {
        return;
    };
    let d = &nb.frame.disparity;
    let ncam = nb.frame.camera;
    let nfb = (ncam.fx * ncam.baseline) as f32;
    let ndoffs = ncam.doffs as f32;
    let (w, h) = (d.width, d.height);
    let tw = w.div_ceil(TILE);
    let rot = t.rotation.to_rotation_matrix();
    let m = rot.matrix().cast::<f32>();
    let tr = t.translation.vector.cast::<f32>();
    let (fx, fy, cx, cy) = (cam.fx as f32, cam.fy as f32, cam.cx as f32, cam.cy as f32);
    let fb = (cam.fx * cam.baseline) as f32;
    let doffs = cam.doffs as f32;
    let ax: Vec<f32> = (0..=w)
        .map(|u| (u as f32 - ncam.cx as f32) / ncam.fx as f32)
        .collect();
    let by = |v: usize| (v as f32 - ncam.cy as f32) / ncam.fy as f32;
    // Point at (u, v) with disparity `disp`, in the current camera.
    let warp = |a: f32, b: f32, disp: f32| {
        let z = nfb / (disp + ndoffs);
        let q = m * nalgebra::Vector3::new(a * z, b * z, z) + tr;
        (q, z)
    };
    for (ti, &(dmin, dmax)) in nb.tiles.iter().enumerate() {
        if dmin > dmax {
            continue;
        }
        let (tu, tv) = ((ti % tw) * TILE, (ti / tw) * TILE);
        let (tu1, tv1) = ((tu + TILE).min(w), (tv + TILE).min(h));
        let mut behind = false;
        let (mut pu0, mut pu1, mut pv0, mut pv1) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
        for cu in [tu, tu1] {
            for cv in [tv, tv1] {
                for cd in [dmin, dmax] {
                    let (q, _) = warp(ax[cu], by(cv), cd);
                    if q.z <= 0.1 {
                        behind = true;
                        continue;
                    }
                    let (pu, pv) = (fx * q.x / q.z + cx, fy * q.y / q.z + cy);
                    (pu0, pu1, pv0, pv1) = (pu0.min(pu), pu1.max(pu), pv0.min(pv), pv1.max(pv));
                }
            }
        }
        if !behind && !occ.any(pu0 - 2.0, pu1 + 2.0, pv0 - 2.0, pv1 + 2.0) {
            continue;
        }
        for v in tv..tv1 {
            let b = by(v);
            for (u, &a) in ax.iter().enumerate().take(tu1).skip(tu) {
                let i = v * w + u;
                let disp = d.data[i];
                if disp <= 0.0 || excl.data[i] != 0 {
                    continue;
                }
                let (q, z) = warp(a, b, disp);
                if q.z <= 0.1 {
                    continue;
                }
                let inv = 1.0 / q.z;
                let (pu, pv) = (fx * q.x * inv + cx, fy * q.y * inv + cy);
                let dt = fb * inv - doffs;
                if dt <= 0.0 {
                    continue;
                }
                // Closer than it was, a pixel covers more of this frame: splat it.
                let s = icp::nearest((z * inv) as f64).clamp(1, 3);
                let half = (s - 1) as f32 / 2.0;
                let (su, sv) = (
                    icp::nearest((pu - half) as f64),
                    icp::nearest((pv - half) as f64),
                );
                for y in sv..sv + s {
                    for x in su..su + s {
                        if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                            continue;
                        }
                        let k = slot[y as usize * w + x as usize];
                        if k == u32::MAX {
                            continue;
                        }
                        let zb = &mut zbuf[k as usize];
                        if dt > *zb {
                            *zb = dt;
                        }
                    }
                }
            }
        }
    }
}
