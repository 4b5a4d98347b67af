//! Temporal fusion and ego-motion on synth sequences with exact truth: the share of hole
//! pixels filled from other frames and their error, the hole error of fusion then inpainting
//! against inpainting alone, and ICP's relative pose error against synth's exact poses.

use std::time::Instant;

use crate::error::Result;
use crate::frame::Frame;
use crate::fusion::{Fusion, FusionConfig};
use crate::inpaint::Inpainter;
use crate::pose::{self, Iso, PoseSample, PoseSource, SampleKind};
use crate::synth::{self, Motion, Sequence, Split, SynthConfig, SynthInput};

#[derive(Clone, Debug)]
pub struct FusionEvalConfig {
    pub split: Split,
    pub scenes: usize,
    pub frames: usize,
    pub width: usize,
    pub height: usize,
    /// The frames' input disparity: drawn noise, or our matcher on the rendered pair (which
    /// fattens obstacles' outlines onto the background beside them, as a real matcher does).
    pub input: SynthInput,
    pub fusion: FusionConfig,
}

/// Hole pixels with truth, their mean absolute error, and the share within the fusion vote's
/// own tolerance (0.5 px + 3 %).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct HoleError {
    pub pixels: u64,
    pub mae_px: f64,
    pub within_tolerance: f64,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct PoseError {
    pub steps: u64,
    /// Mean and worst translation error per step, in % of the step's translation.
    pub translation_pct_mean: f64,
    pub translation_pct_max: f64,
    /// Mean and worst rotation error per step, degrees.
    pub rotation_deg_mean: f64,
    pub rotation_deg_max: f64,
    /// Over 10-frame spans: mean translation error (m and % of the distance) and rotation (°).
    pub drift10_m: f64,
    pub drift10_pct: f64,
    pub drift10_deg: f64,
}

/// The hole figures over one kind of obstacle's pixels: what fusion does behind traffic that
/// moves, and behind obstacles that stand still (parked cars, waiting pedestrians), whose
/// background a forward-moving camera sees little of.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ObstacleKind {
    pub kind: String,
    pub hole_px: u64,
    pub fused_share: f64,
    pub truly_seen_share: f64,
    pub fusion_then_inpainter: HoleError,
    pub inpainter_alone: HoleError,
    pub ratio: f64,
}

/// ICP's error on one sequence: where a split's mean comes from.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct SequencePoseError {
    pub seed: u64,
    pub error: PoseError,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct FusionEval {
    pub sequences: String,
    pub inpainter: String,
    pub window: usize,
    pub pose_source: PoseSource,
    /// Hole pixels with truth.
    pub hole_px: u64,
    /// Of those, filled from other frames (share) and their error.
    pub fused_share: f64,
    pub fused: HoleError,
    /// All hole pixels (an unfilled one costs its whole disparity): fusion then the
    /// inpainter, and the inpainter alone.
    pub fusion_then_inpainter: HoleError,
    pub inpainter_alone: HoleError,
    pub ratio: f64,
    /// Hole pixels whose hidden background some frame of the window truly saw, by synth's
    /// exact geometry and poses: the background point lands in that frame's image, on no
    /// obstacle, and nothing lies in front of it there. What any fusion could fill at most.
    pub truly_seen_share: f64,
    /// The ratio if every truly seen pixel were filled exactly and the rest kept the errors
    /// of fusion then the inpainter: how far fusion alone can move it on these sequences.
    pub ratio_if_seen_exact: f64,
    /// The same figures split by whether the obstacle moves (moving, then standing still).
    pub by_obstacle: Vec<ObstacleKind>,
    /// Steps of the estimated ego-motion (the "ICP" figures) taken from the camera images and
    /// by ICP: images only where the frames have them (matcher-made input).
    pub estimated_steps: (u64, u64),
    /// ICP ego-motion against the exact poses, over all sequences and per sequence.
    pub icp: PoseError,
    pub icp_per_sequence: Vec<SequencePoseError>,
    /// Fusion stage time per frame (ego-motion from the log's /tf, ICP check included).
    pub fusion_ms_per_frame: f64,
    /// The same with ICP alone for ego-motion and a window of ±1 frame (the run that gives
    /// the ICP figures).
    pub icp_ms_per_frame: f64,
}

/// A synth frame as the pipeline's reader would hand it on, with its /tf samples.
pub fn frame_of(seq: &Sequence, i: usize, f: synth::SynthFrame) -> Frame {
    let mut poses = Vec::new();
    let sample = |kind, topic: &str, parent: &str, child: &str, t: Iso| PoseSample {
        topic: topic.into(),
        kind,
        stamp_ns: f.stamp_ns,
        parent: parent.into(),
        child: child.into(),
        transform: t,
    };
    if i == 0 {
        poses.push(sample(
            SampleKind::TfStatic,
            synth::TOPIC_TF_STATIC,
            synth::FRAME_BASE,
            synth::FRAME_CAMERA,
            synth::camera_mount(&seq.scene),
        ));
    }
    poses.push(sample(
        SampleKind::Tf,
        synth::TOPIC_TF,
        synth::FRAME_MAP,
        synth::FRAME_BASE,
        seq.base_in_map(i),
    ));
    Frame {
        index: i as u64,
        log_time: f.stamp_ns,
        stamp: f.stamp_ns,
        topic: synth::TOPIC_DISPARITY.into(),
        frame_id: synth::FRAME_CAMERA.into(),
        disparity: f.disparity,
        mask: Some(f.mask),
        mask_expected: true,
        camera: f.camera,
        // Rendered for matcher-made input: a log of a matcher's disparity carries the left
        // camera's images beside it.
        images: f.images.map(|(left, _)| {
            Box::new(crate::frame::StereoImages {
                left,
                right: None,
                colour: None,
            })
        }),
        confidence: None,
        poses,
        fused: None,
        pose: None,
        context: false,
    }
}

/// The instance ids (as a synth frame names each object: class·1000 + instance) of the
/// scene's obstacles that move.
fn moving_ids(seq: &Sequence) -> std::collections::HashSet<u16> {
    seq.scene
        .objects
        .iter()
        .filter(|o| o.is_obstacle() && o.velocity.iter().any(|v| *v != 0.0))
        .map(|o| o.class * 1000 + o.instance % 1000)
        .collect()
}

/// One frame as synth rendered it: its truth for the hole errors and the visibility truth.
struct TrueView {
    /// The hidden background's exact disparity.
    background: crate::Disparity,
    visible: crate::Disparity,
    instances: crate::disparity::Grid<u16>,
    camera: crate::calib::StereoCamera,
    /// Camera → map.
    pose: Iso,
}

/// For each hole pixel `px` of frame `c`: whether a frame within ±`window` saw its hidden
/// background point, on no obstacle of its own and with its true surface there within the
/// vote's tolerance (0.5 px + 3 %) of the point.
fn truly_seen(views: &[TrueView], c: usize, window: usize, px: &[usize]) -> Vec<bool> {
    use rayon::prelude::*;
    let cur = &views[c];
    let truth = &cur.background;
    let w = truth.width;
    let cam = cur.camera;
    let (lo, hi) = (c.saturating_sub(window), (c + window).min(views.len() - 1));
    let to_nb: Vec<(usize, Iso)> = (lo..=hi)
        .filter(|&j| j != c)
        .map(|j| (j, views[j].pose.inverse() * cur.pose))
        .collect();
    px.par_iter()
        .map(|&p| {
            let Some(z) = cam.depth(truth.data[p]).map(f64::from) else {
                return false;
            };
            let (u, v) = ((p % w) as f64, (p / w) as f64);
            let x = nalgebra::Point3::new((u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z);
            to_nb.iter().any(|(j, t)| {
                let nb = &views[*j];
                let q = t * x;
                if q.z <= 0.1 {
                    return false;
                }
                let nc = nb.camera;
                let (pu, pv) = (
                    (nc.fx * q.x / q.z + nc.cx).round(),
                    (nc.fy * q.y / q.z + nc.cy).round(),
                );
                if pu < 0.0 || pv < 0.0 || pu >= w as f64 || pv >= truth.height as f64 {
                    return false;
                }
                let i = pv as usize * w + pu as usize;
                let dj = nc.disparity(q.z) as f32;
                nb.instances.data[i] == 0 && (nb.visible.data[i] - dj).abs() <= 0.5 + 0.03 * dj
            })
        })
        .collect()
}

fn add_error(e: &mut HoleError, filled: &crate::Disparity, truth: &crate::Disparity, px: &[usize]) {
    for &i in px {
        let t = truth.data[i];
        let v = filled.data[i];
        let err = if v > 0.0 { (v - t).abs() } else { t };
        e.mae_px += err as f64;
        e.within_tolerance += (err <= 0.5 + 0.03 * t) as u8 as f64;
        e.pixels += 1;
    }
}

fn finish(e: &mut HoleError) {
    e.mae_px /= e.pixels.max(1) as f64;
    e.within_tolerance /= e.pixels.max(1) as f64;
}

pub fn evaluate(cfg: &FusionEvalConfig, inpainter: &dyn Inpainter) -> Result<FusionEval> {
    let mut out = FusionEval {
        sequences: format!(
            "synth {} split, {} sequences × {} frames, {}×{}, varied motion, moving and parked \
             obstacles",
            cfg.split.name(),
            cfg.scenes,
            cfg.frames,
            cfg.width,
            cfg.height
        ),
        inpainter: inpainter.name(),
        window: cfg.fusion.window,
        pose_source: cfg.fusion.pose_source,
        ..FusionEval::default()
    };
    let mut fusion_s = 0.0;
    let mut icp_s = 0.0;
    let mut pose_err = PoseAcc::default();
    let (mut seen_px, mut unseen_err) = (0u64, HoleError::default());
    let mut kinds = [
        ObstacleKind {
            kind: "moving".into(),
            ..ObstacleKind::default()
        },
        ObstacleKind {
            kind: "standing still".into(),
            ..ObstacleKind::default()
        },
    ];
    // Pixels fused and pixels some neighbour saw, per kind.
    let (mut kind_fused, mut kind_seen) = ([0u64; 2], [0u64; 2]);
    for k in 0..cfg.scenes {
        let seq = Sequence::new(SynthConfig {
            width: cfg.width,
            height: cfg.height,
            frames: cfg.frames,
            seed: cfg.split.seed_offset() + k as u64,
            motion: Motion::Varied,
            input: cfg.input,
            ..SynthConfig::default()
        })?;
        let moving = moving_ids(&seq);
        let mut movers: Vec<Vec<bool>> = Vec::new();
        let mut fusion = Fusion::new(cfg.fusion.clone());
        let mut icp = Fusion::new(FusionConfig {
            window: 1,
            pose_source: PoseSource::Icp,
            ..cfg.fusion.clone()
        });
        let mut fused_frames = Vec::new();
        let mut icp_frames = Vec::new();
        let mut views = Vec::new();
        for i in 0..cfg.frames {
            let f = seq.frame(i);
            views.push(TrueView {
                background: f.ground_truth.clone(),
                visible: f.visible.clone(),
                instances: f.instances.clone(),
                camera: f.camera,
                pose: seq.camera_in_map(i),
            });
            movers.push(
                f.instances
                    .data
                    .iter()
                    .map(|id| *id != 0 && moving.contains(id))
                    .collect(),
            );
            let frame = frame_of(&seq, i, f);
            let t = Instant::now();
            icp_frames.extend(icp.push(frame.clone()));
            icp_s += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let r = fusion.push(frame);
            fusion_s += t.elapsed().as_secs_f64();
            fused_frames.extend(r);
        }
        let t = Instant::now();
        fused_frames.extend(fusion.finish());
        fusion_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        icp_frames.extend(icp.finish());
        icp_s += t.elapsed().as_secs_f64();
        out.estimated_steps.0 += icp.report().steps_vo;
        out.estimated_steps.1 += icp.report().steps_icp;
        let exact: Vec<Iso> = views.iter().map(|v| v.pose).collect();
        let est: Vec<Option<Iso>> = icp_frames
            .iter()
            .map(|f| f.pose.as_ref().map(|p| p.transform))
            .collect();
        let mut one = PoseAcc::default();
        one.add(&exact, &est);
        out.icp_per_sequence.push(SequencePoseError {
            seed: seq.cfg.seed,
            error: one.summary(),
        });
        pose_err.append(one);
        for frame in fused_frames {
            let i = frame.index as usize;
            let truth = &views[i].background;
            let mask = frame.mask.clone().expect("synth frames have masks");
            let px: Vec<usize> = (0..mask.data.len())
                .filter(|&p| mask.data[p] != 0 && truth.data[p] > 0.0)
                .collect();
            out.hole_px += px.len() as u64;
            if let Some(fz) = &frame.fused {
                let fpx: Vec<usize> = px.iter().copied().filter(|&p| fz.data[p] > 0.0).collect();
                add_error(&mut out.fused, fz, truth, &fpx);
            }
            let mut alone = frame.clone();
            alone.fused = None;
            let with = crate::pipeline::fill_frame(inpainter, frame, false)?;
            add_error(&mut out.fusion_then_inpainter, &with.filled, truth, &px);
            let seen = truly_seen(&views, i, cfg.fusion.window, &px);
            let unseen: Vec<usize> = px
                .iter()
                .zip(&seen)
                .filter(|(_, &s)| !s)
                .map(|(&p, _)| p)
                .collect();
            seen_px += (px.len() - unseen.len()) as u64;
            add_error(&mut unseen_err, &with.filled, truth, &unseen);
            let without = crate::pipeline::fill_frame(inpainter, alone, false)?;
            add_error(&mut out.inpainter_alone, &without.filled, truth, &px);
            for (k, kind) in kinds.iter_mut().enumerate() {
                let (kpx, kseen): (Vec<usize>, Vec<bool>) = px
                    .iter()
                    .zip(&seen)
                    .filter(|(&p, _)| movers[i][p] == (k == 0))
                    .unzip();
                kind.hole_px += kpx.len() as u64;
                add_error(&mut kind.fusion_then_inpainter, &with.filled, truth, &kpx);
                add_error(&mut kind.inpainter_alone, &without.filled, truth, &kpx);
                kind_fused[k] += kpx.iter().filter(|&&p| with.fused_px.data[p] != 0).count() as u64;
                kind_seen[k] += kseen.iter().filter(|&&s| s).count() as u64;
            }
        }
    }
    out.fused_share = out.fused.pixels as f64 / out.hole_px.max(1) as f64;
    finish(&mut out.fused);
    finish(&mut out.fusion_then_inpainter);
    finish(&mut out.inpainter_alone);
    out.ratio = out.fusion_then_inpainter.mae_px / out.inpainter_alone.mae_px.max(1e-12);
    out.truly_seen_share = seen_px as f64 / out.hole_px.max(1) as f64;
    // Summed errors, both over all hole pixels: unseen_err.mae_px is not yet divided.
    out.ratio_if_seen_exact =
        unseen_err.mae_px / (out.inpainter_alone.mae_px * out.hole_px.max(1) as f64).max(1e-12);
    for (k, mut kind) in kinds.into_iter().enumerate() {
        let n = kind.hole_px.max(1) as f64;
        kind.fused_share = kind_fused[k] as f64 / n;
        kind.truly_seen_share = kind_seen[k] as f64 / n;
        finish(&mut kind.fusion_then_inpainter);
        finish(&mut kind.inpainter_alone);
        kind.ratio = kind.fusion_then_inpainter.mae_px / kind.inpainter_alone.mae_px.max(1e-12);
        out.by_obstacle.push(kind);
    }
    out.icp = pose_err.summary();
    out.fusion_ms_per_frame = fusion_s * 1e3 / (cfg.scenes * cfg.frames).max(1) as f64;
    out.icp_ms_per_frame = icp_s * 1e3 / (cfg.scenes * cfg.frames).max(1) as f64;
    Ok(out)
}

#[derive(Default)]
struct PoseAcc {
    steps: u64,
    t_pct: Vec<f64>,
    r_deg: Vec<f64>,
    d_m: Vec<f64>,
    d_pct: Vec<f64>,
    d_deg: Vec<f64>,
}

impl PoseAcc {
    /// `exact` and `est` are camera → root poses per frame (different roots).
    fn add(&mut self, exact: &[Iso], est: &[Option<Iso>]) {
        let rel = |p: &[Iso], a: usize, b: usize| p[a].inverse() * p[b];
        let span = |a: usize, b: usize| -> Option<(f64, f64, f64)> {
            let (ea, eb) = (est.get(a).copied()??, est.get(b).copied()??);
            let truth = rel(exact, a, b);
            let e = truth.inverse() * (ea.inverse() * eb);
            Some((
                e.translation.vector.norm(),
                truth.translation.vector.norm(),
                pose::angle_deg(&e),
            ))
        };
        for i in 1..exact.len() {
            if let Some((et, tt, er)) = span(i - 1, i) {
                self.steps += 1;
                tracing::debug!(
                    step = i,
                    error_m = et,
                    step_m = tt,
                    error_deg = er,
                    "ICP step"
                );
                self.t_pct.push(100.0 * et / tt.max(1e-9));
                self.r_deg.push(er);
            }
            if i >= 10 {
                if let Some((et, tt, er)) = span(i - 10, i) {
                    self.d_m.push(et);
                    self.d_pct.push(100.0 * et / tt.max(1e-9));
                    self.d_deg.push(er);
                }
            }
        }
    }

    /// One sequence's steps and spans joined to the split's.
    fn append(&mut self, mut other: PoseAcc) {
        self.steps += other.steps;
        self.t_pct.append(&mut other.t_pct);
        self.r_deg.append(&mut other.r_deg);
        self.d_m.append(&mut other.d_m);
        self.d_pct.append(&mut other.d_pct);
        self.d_deg.append(&mut other.d_deg);
    }

    fn summary(&self) -> PoseError {
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
        PoseError {
            steps: self.steps,
            translation_pct_mean: mean(&self.t_pct),
            translation_pct_max: max(&self.t_pct),
            rotation_deg_mean: mean(&self.r_deg),
            rotation_deg_max: max(&self.r_deg),
            drift10_m: mean(&self.d_m),
            drift10_pct: mean(&self.d_pct),
            drift10_deg: mean(&self.d_deg),
        }
    }
}

/// The report as a Markdown table.
pub fn markdown(e: &FusionEval) -> String {
    // The estimated ego-motion is ICP's unless the frames had images to track.
    let est = if e.estimated_steps.0 > 0 {
        "image odometry"
    } else {
        "ICP"
    };
    let mut per_seq = format!(
        "\n| sequence (seed) | {est} translation error per step, mean / max | rotation, mean / max |\n\
         |---|---|---|\n",
    );
    for q in &e.icp_per_sequence {
        per_seq += &format!(
            "| {} | {:.2} % / {:.2} % | {:.3}° / {:.3}° |\n",
            q.seed,
            q.error.translation_pct_mean,
            q.error.translation_pct_max,
            q.error.rotation_deg_mean,
            q.error.rotation_deg_max
        );
    }
    let table = format!(
        "## Temporal fusion ({})\n\n\
         Window ±{}, poses: {:?}, inpainter: {}.\n\n\
         | figure | value |\n|---|---|\n\
         | hole pixels with truth | {} |\n\
         | filled from other frames | {:.1} % |\n\
         | their MAE | {:.3} px |\n\
         | of them within 0.5 px + 3 % of the truth | {:.1} % |\n\
         | hole MAE, fusion then inpainter | {:.3} px |\n\
         | hole MAE, inpainter alone | {:.3} px |\n\
         | ratio | {:.2}× |\n\
         | hole pixels some frame of the window truly saw (what fusion could fill at most) | {:.1} % |\n\
         | ratio if every truly seen pixel were exact | {:.2}× |\n\
         | estimated ego-motion, steps from the camera images / by ICP | {} / {} |\n\
         | {est} translation error per step (mean / max) | {:.2} % / {:.2} % |\n\
         | {est} rotation error per step (mean / max) | {:.3}° / {:.3}° |\n\
         | {est} drift over 10 frames | {:.3} m ({:.2} %), {:.3}° |\n\
         | fusion stage | {:.1} ms/frame |\n\
         | fusion stage, {est} alone for ego-motion, window ±1 | {:.1} ms/frame |\n",
        e.sequences,
        e.window,
        e.pose_source,
        e.inpainter,
        e.hole_px,
        100.0 * e.fused_share,
        e.fused.mae_px,
        100.0 * e.fused.within_tolerance,
        e.fusion_then_inpainter.mae_px,
        e.inpainter_alone.mae_px,
        e.ratio,
        100.0 * e.truly_seen_share,
        e.ratio_if_seen_exact,
        e.estimated_steps.0,
        e.estimated_steps.1,
        e.icp.translation_pct_mean,
        e.icp.translation_pct_max,
        e.icp.rotation_deg_mean,
        e.icp.rotation_deg_max,
        e.icp.drift10_m,
        e.icp.drift10_pct,
        e.icp.drift10_deg,
        e.fusion_ms_per_frame,
        e.icp_ms_per_frame
    );
    let mut kinds = String::from(
        "\n| obstacles | hole pixels | filled from other frames | truly seen by a frame of the window | hole MAE, fusion then inpainter | inpainter alone | ratio |\n\
         |---|---|---|---|---|---|---|\n",
    );
    for k in &e.by_obstacle {
        kinds += &format!(
            "| {} | {} | {:.1} % | {:.1} % | {:.3} px | {:.3} px | {:.2}× |\n",
            k.kind,
            k.hole_px,
            100.0 * k.fused_share,
            100.0 * k.truly_seen_share,
            k.fusion_then_inpainter.mae_px,
            k.inpainter_alone.mae_px,
            k.ratio
        );
    }
    table + &kinds + &per_seq
}
