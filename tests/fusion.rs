//! Temporal fusion and ego-motion: what other frames measured fills the holes, obstacles are
//! never fused in, and every fault of the pose data is warned about instead of filling wrong.

mod common;

use common::*;
use depthfill::eval::fusion::frame_of;
use depthfill::frame::Frame;
use depthfill::fusion::{Fusion, FusionConfig};
use depthfill::pose::PoseSource;
use depthfill::synth::{scene, Motion, Sequence, Split, SynthConfig};
use std::process::Command;

fn sequence(motion: Motion, speed: f32, frames: usize, seed: u64) -> Sequence {
    Sequence::new(SynthConfig {
        width: 480,
        height: 240,
        frames,
        seed: Split::Test.seed_offset() + seed,
        speed,
        motion,
        ..SynthConfig::default()
    })
    .unwrap()
}

fn frames(seq: &Sequence) -> Vec<Frame> {
    (0..seq.cfg.frames)
        .map(|i| frame_of(seq, i, seq.frame(i)))
        .collect()
}

/// A camera parked before the static scenery of test scene 5, its obstacles taken away.
fn parked_camera(frames: usize) -> Sequence {
    let mut seq = sequence(Motion::Straight, 0.0, frames, 5);
    seq.scene.objects.retain(|o| !o.is_obstacle());
    seq
}

/// The exact background disparity of every frame.
fn truths(seq: &Sequence) -> Vec<depthfill::Disparity> {
    (0..seq.cfg.frames)
        .map(|i| seq.frame(i).ground_truth)
        .collect()
}

fn fuse_all(
    cfg: FusionConfig,
    frames: Vec<Frame>,
) -> (Vec<Frame>, depthfill::fusion::FusionReport) {
    let mut f = Fusion::new(cfg);
    let mut out = Vec::new();
    for fr in frames {
        out.extend(f.push(fr));
    }
    out.extend(f.finish());
    (out, f.report().clone())
}

fn window(k: usize, source: PoseSource) -> FusionConfig {
    FusionConfig {
        window: k,
        pose_source: source,
        ..FusionConfig::default()
    }
}

/// (fused pixels, mean |fused − truth|, share within 0.5 px + 3 %) over frames with truth.
fn fused_error(out: &[Frame], truth: &[depthfill::Disparity]) -> (usize, f64, f64) {
    let (mut n, mut sum, mut close) = (0usize, 0.0f64, 0usize);
    for f in out {
        let Some(fz) = &f.fused else { continue };
        let t = &truth[f.index as usize];
        for (v, g) in fz.data.iter().zip(&t.data) {
            if *v > 0.0 && *g > 0.0 {
                n += 1;
                sum += (v - g).abs() as f64;
                close += ((v - g).abs() <= 0.5 + 0.03 * g) as usize;
            }
        }
    }
    (n, sum / n.max(1) as f64, close as f64 / n.max(1) as f64)
}

#[test]
fn a_camera_moving_past_a_static_scene_fuses_the_truth_within_the_matchers_noise() {
    let mut seq = sequence(Motion::Varied, 8.0, 16, 3);
    for o in seq.scene.objects.iter_mut() {
        o.velocity = [0.0; 3];
    }
    // Cars that drove ahead of the camera would now stand in its lane.
    seq.clear_ego_path();
    let truth: Vec<_> = (0..16).map(|i| seq.frame(i).ground_truth).collect();
    for source in [PoseSource::Auto, PoseSource::Icp] {
        let (out, report) = fuse_all(window(4, source), frames(&seq));
        assert_eq!(out.len(), 16, "every frame comes out, in order");
        assert!(out.windows(2).all(|w| w[0].index + 1 == w[1].index));
        let (n, mae, close) = fused_error(&out, &truth);
        assert!(
            n > 1000,
            "{source:?}: the moving viewpoint uncovers background ({n} px)"
        );
        assert!(mae < 0.3, "{source:?}: fused MAE {mae:.3} px");
        assert!(close > 0.95, "{source:?}: {close:.3} within tolerance");
        assert!(report.warnings.is_empty(), "{:?}", report.warnings);
        match source {
            PoseSource::Auto => assert_eq!(report.steps_log, 15, "poses from /tf"),
            _ => assert_eq!(report.steps_icp, 15, "poses from ICP"),
        }
    }
}

#[test]
fn a_car_moving_across_a_static_scene_uncovers_background_that_is_fused_and_is_never_fused_itself()
{
    // A parked camera; one car crossing the street 14 m ahead in front of the scenery.
    let mut seq = parked_camera(12);
    let o = seq.pose(0).origin;
    let z = 14.0;
    seq.scene.objects.push(scene::Object {
        parts: vec![scene::Shape::Box {
            min: [o[0] - 4.0, 0.2, o[2] + z],
            max: [o[0] - 1.5, 1.6, o[2] + z + 1.8],
        }],
        class: scene::CAR,
        instance: 1,
        velocity: [4.0, 0.0, 0.0],
    });
    let truth: Vec<_> = (0..12).map(|i| seq.frame(i).ground_truth).collect();
    // The car's far face: everything of the car is at this disparity or nearer.
    let car_far = (seq.camera.fx * seq.camera.baseline / (z as f64 + 1.8)) as f32;
    let (out, report) = fuse_all(window(5, PoseSource::Auto), frames(&seq));
    let (n, mae, close) = fused_error(&out, &truth);
    let hole: usize = out.iter().map(|f| f.mask.as_ref().unwrap().count()).sum();
    assert!(
        n * 3 > hole,
        "most background behind the moving car is seen in other frames: {n} of {hole}"
    );
    assert!(mae < 0.3 && close > 0.95, "MAE {mae:.3}, {close:.3} close");
    for f in &out {
        let fz = f.fused.as_ref().unwrap();
        let top = fz.data.iter().copied().fold(0.0f32, f32::max);
        assert!(
            top <= car_far * 1.03 + 0.5,
            "frame {}: fused {top} px, the car is at {car_far} px and nearer",
            f.index
        );
    }
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
}

#[test]
fn a_pixel_one_neighbour_alone_saw_takes_its_view_unless_agreement_is_required() {
    // A parked camera before static scenery; frame 1 has a box masked out. Frame 0 sees the
    // box's background; frame 2 has the same box masked (lone), or sees it too (both).
    let seq = parked_camera(3);
    let truth = truths(&seq);
    let boxed = |f: &mut Frame| {
        let m = f.mask.as_mut().unwrap();
        for v in 100..160 {
            for u in 200..280 {
                m.data[v * m.width + u] = 255;
            }
        }
    };
    // The box's pixels that frame 0 measured (sky and speckles excepted).
    let f0 = seq.frame(0).disparity;
    let hole = (100..160)
        .flat_map(|v| (200..280).map(move |u| v * f0.width + u))
        .filter(|&i| f0.data[i] > 0.0)
        .count();
    assert!(
        hole > 2000,
        "the box is mostly measured background ({hole} px)"
    );
    for (lone, require_agreement, expect_fused) in [
        (true, false, true),
        (true, true, false),
        (false, true, true),
    ] {
        let mut fr = frames(&seq);
        boxed(&mut fr[1]);
        if lone {
            boxed(&mut fr[2]);
        }
        let cfg = FusionConfig {
            lone_view: !require_agreement,
            ..window(1, PoseSource::Auto)
        };
        let (out, report) = fuse_all(cfg, fr);
        let n = out[1]
            .fused
            .as_ref()
            .map_or(0, |fz| fz.data.iter().filter(|v| **v > 0.0).count());
        let what = format!("one view: {lone}, agreement required: {require_agreement}");
        if expect_fused {
            assert!(n * 10 > hole * 9, "{what}: {n} of {hole} px fused");
            let (_, mae, close) = fused_error(&out[1..2], &truth);
            assert!(
                mae < 0.3 && close > 0.95,
                "{what}: MAE {mae:.3}, {close:.3} close"
            );
        } else {
            assert_eq!(n, 0, "{what}: nothing fused");
        }
        assert!(report.warnings.is_empty(), "{what}: {:?}", report.warnings);
    }
}

#[test]
fn an_outline_the_matcher_fattened_is_never_fused_and_background_beside_an_obstacle_is() {
    // A parked camera before static scenery. In frame 0 a box (disparity 60) stands at
    // columns 200..240 and is masked; the matcher fattened it 3 px onto the background to its
    // right in the upper rows, not in the lower ones. In frame 1 the box has moved right to
    // 220..260, so frame 0 saw the background of frame 1's columns 240..260.
    let seq = parked_camera(2);
    let truth = truths(&seq);
    let mut fr = frames(&seq);
    let measured0 = fr[0].disparity.clone();
    let w = fr[0].disparity.width;
    let (rows, upper) = (100..160, 100..130);
    let place = |f: &mut Frame, cols: std::ops::Range<usize>, fattened: usize| {
        for v in rows.clone() {
            for u in cols.start..cols.end + fattened * upper.contains(&v) as usize {
                f.disparity.data[v * w + u] = 60.0;
                if u < cols.end {
                    f.mask.as_mut().unwrap().data[v * w + u] = 255;
                }
            }
        }
    };
    place(&mut fr[0], 200..240, 3);
    place(&mut fr[1], 220..260, 0);
    let (out, report) = fuse_all(window(1, PoseSource::Auto), fr);
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    let fz = out[1].fused.as_ref().expect("frame 1 has a hole");
    let (mut beside, mut measured_beside) = (0, 0);
    for v in rows.clone() {
        for u in 220..260 {
            let (i, d) = (v * w + u, fz.data[v * w + u]);
            let t = truth[1].data[i];
            if d > 0.0 {
                assert!(
                    (d - t).abs() <= 0.5 + 0.03 * t,
                    "({u}, {v}) fused {d}, truth {t}: an obstacle's disparity was fused"
                );
            }
            // The three columns next to frame 0's box, in the rows it was not fattened in.
            if !upper.contains(&v) && (240..243).contains(&u) && measured0.data[i] > 0.0 {
                measured_beside += 1;
                beside += (d > 0.0) as usize;
            }
        }
    }
    assert!(
        measured_beside > 50,
        "{measured_beside} background pixels beside the box"
    );
    assert!(
        beside * 10 >= measured_beside * 9,
        "{beside} of the {measured_beside} background pixels beside frame 0's box fused"
    );
}

/// Mean translation error per step of the poses `out` carries, in % of the true step.
fn step_error_pct(seq: &Sequence, out: &[Frame]) -> f64 {
    let mut sum = 0.0;
    for i in 1..out.len() {
        let (a, b) = (
            out[i - 1].pose.as_ref().unwrap().transform,
            out[i].pose.as_ref().unwrap().transform,
        );
        let est = (a.inverse() * b).translation.vector;
        let truth = (seq.camera_in_map(i - 1).inverse() * seq.camera_in_map(i))
            .translation
            .vector;
        sum += 100.0 * (est - truth).norm() / truth.norm();
    }
    sum / (out.len() - 1) as f64
}

/// Val street 1000001 as a log of camera images would give it: our matcher's disparity and
/// the rectified pair.
fn image_street(frames: usize) -> Sequence {
    val_1000001(640, 192, frames, depthfill::synth::SynthInput::Matcher)
}

#[test]
fn on_disparity_the_matcher_made_the_camera_images_give_the_step_icp_misses() {
    // ICP on the matcher's disparity settles far short of each step; tracking the left
    // image's corners does not.
    let seq = image_street(7);
    let fr = frames(&seq);
    assert!(fr.iter().all(|f| f.images.is_some()));
    let (out, r) = fuse_all(window(1, PoseSource::Icp), fr.clone());
    assert_eq!((r.steps_vo, r.steps_icp), (6, 0), "{:?}", r.warnings);
    let with_images = step_error_pct(&seq, &out);
    let without: Vec<Frame> = fr
        .into_iter()
        .map(|mut f| {
            f.images = None;
            f
        })
        .collect();
    let (out, r) = fuse_all(window(1, PoseSource::Icp), without);
    assert_eq!((r.steps_vo, r.steps_icp), (0, 6));
    // Without the images ICP has only the matcher's disparity, and the run says so once.
    assert_eq!(r.warnings.len(), 1, "{:?}", r.warnings);
    warned_with_stamps(&r, "locks to whole pixels");
    assert!(r.warnings[0].contains("--image-topic"), "{:?}", r.warnings);
    let icp = step_error_pct(&seq, &out);
    assert!(
        with_images < 5.0 && icp > 10.0 * with_images,
        "error per step: {with_images:.2} % from the images, {icp:.2} % by ICP"
    );
}

#[test]
fn a_log_pose_that_disagrees_with_the_images_is_set_aside_for_their_step() {
    let seq = image_street(6);
    let exact = frames(&seq);
    let (_, r) = fuse_all(window(3, PoseSource::Tf), exact.clone());
    assert_eq!(
        (r.steps_log, r.fallbacks),
        (5, 0),
        "exact /tf: {:?}",
        r.warnings
    );
    // /tf has the car drift half a metre to the left every frame.
    let mut fr = exact;
    for (i, f) in fr.iter_mut().enumerate() {
        for s in f.poses.iter_mut() {
            if s.kind == depthfill::pose::SampleKind::Tf {
                s.transform.translation.vector.y += 0.5 * i as f64;
            }
        }
    }
    let (out, r) = fuse_all(window(3, PoseSource::Tf), fr);
    assert_eq!(
        (r.steps_log, r.steps_vo, r.fallbacks),
        (0, 5, 5),
        "{:?}",
        r.warnings
    );
    warned_with_stamps(&r, "differs from the camera images'");
    assert!(step_error_pct(&seq, &out) < 5.0);
}

#[test]
fn images_with_nothing_to_track_leave_the_step_to_icp() {
    let seq = sequence(Motion::Varied, 8.0, 4, 3);
    let (plain, _) = fuse_all(window(1, PoseSource::Icp), frames(&seq));
    let fr: Vec<Frame> = frames(&seq)
        .into_iter()
        .map(|mut f| {
            let (w, h) = (f.disparity.width, f.disparity.height);
            let flat = depthfill::stereo::Grey {
                width: w,
                height: h,
                data: vec![30000; w * h],
            };
            f.images = Some(Box::new(depthfill::frame::StereoImages {
                left: flat,
                right: None,
                colour: None,
            }));
            f
        })
        .collect();
    let (out, r) = fuse_all(window(1, PoseSource::Icp), fr);
    assert_eq!((r.steps_vo, r.steps_icp), (0, 3), "{:?}", r.warnings);
    for (a, b) in out.iter().zip(&plain) {
        assert_eq!(
            a.pose.as_ref().unwrap().transform,
            b.pose.as_ref().unwrap().transform
        );
    }
}

#[test]
fn neighbours_without_a_mask_contribute_nothing() {
    let seq = sequence(Motion::Varied, 8.0, 7, 3);
    let mut fr = frames(&seq);
    for (i, f) in fr.iter_mut().enumerate() {
        if i != 3 {
            f.mask = None;
        }
    }
    let (out, _) = fuse_all(window(3, PoseSource::Auto), fr);
    let center = &out[3];
    assert!(center.mask.is_some());
    let fused = center.fused.as_ref().unwrap();
    assert!(
        fused.data.iter().all(|v| *v == 0.0),
        "their obstacles are unknown"
    );
}

#[test]
fn a_frame_depends_only_on_its_window() {
    let seq = sequence(Motion::Varied, 8.0, 14, 4);
    let all = frames(&seq);
    let (whole, _) = fuse_all(window(3, PoseSource::Auto), all.clone());
    // Frames 5..=13 only (the log read from a later start): frame 10's window is the same.
    let mut part: Vec<Frame> = all[5..].to_vec();
    // The static mount came with frame 0: a reader starting later still finds it.
    part[0].poses.splice(0..0, all[0].poses.iter().cloned());
    let (tail, _) = fuse_all(window(3, PoseSource::Auto), part);
    let a = whole.iter().find(|f| f.index == 10).unwrap();
    let b = tail.iter().find(|f| f.index == 10).unwrap();
    assert_eq!(a.fused, b.fused);
}

/// Runs fusion and returns the report; the fused frames must still be sane.
fn faulty(frames: Vec<Frame>, source: PoseSource) -> depthfill::fusion::FusionReport {
    let n = frames.len();
    let (out, report) = fuse_all(window(3, source), frames);
    assert_eq!(out.len(), n);
    report
}

#[test]
fn a_tf_tree_without_a_path_to_the_camera_is_warned_about_and_icp_takes_over() {
    let seq = sequence(Motion::Varied, 8.0, 6, 3);
    let mut fr = frames(&seq);
    for f in fr.iter_mut() {
        f.frame_id = "front_stereo_optical".into();
    }
    let r = faulty(fr, PoseSource::Auto);
    assert_eq!(r.steps_icp, 5);
    assert!(r.fallbacks >= 5);
    let w = &r.warnings[0];
    assert!(
        w.contains("/stereo/disparity")
            && w.contains("stamp")
            && w.contains("front_stereo_optical"),
        "{w}"
    );
}

#[test]
fn a_pose_source_that_disagrees_with_icp_is_set_aside() {
    let seq = sequence(Motion::Varied, 8.0, 6, 3);
    let mut fr = frames(&seq);
    // /tf has the car drift half a metre to the left every frame, and climb 0.2 m.
    for (i, f) in fr.iter_mut().enumerate() {
        for s in f.poses.iter_mut() {
            if s.kind == depthfill::pose::SampleKind::Tf {
                s.transform.translation.vector.y += 0.5 * i as f64;
                s.transform.translation.vector.z += 0.2 * i as f64;
            }
        }
    }
    let r = faulty(fr.clone(), PoseSource::Tf);
    assert_eq!(r.steps_log, 0);
    assert_eq!(r.steps_icp, 5);
    assert!(
        r.warnings.iter().all(|w| w.contains("differs from ICP")),
        "{:?}",
        r.warnings
    );
    // Trusted (`--trust-log-poses`), the log's poses are taken as they are: the user's
    // localisation over ICP, and the output /tf follows the log.
    let cfg = FusionConfig {
        check_log_poses: false,
        ..window(3, PoseSource::Tf)
    };
    let (out, r) = fuse_all(cfg, fr);
    assert_eq!((r.steps_log, r.steps_icp, r.fallbacks), (5, 0, 0));
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);
    let (p1, p5) = (
        out[1].pose.as_ref().unwrap().transform,
        out[5].pose.as_ref().unwrap().transform,
    );
    let climb = (p5.translation.vector - p1.translation.vector).z;
    assert!(
        (climb - 0.8).abs() < 0.05,
        "the output poses climb with the log's: {climb:.3} m from frame 1 to 5"
    );
}

#[test]
fn a_time_jump_or_frames_out_of_order_break_the_chain_with_a_warning() {
    let seq = sequence(Motion::Varied, 8.0, 8, 3);
    let mut fr = frames(&seq);
    for f in fr.iter_mut().skip(4) {
        f.stamp += 5_000_000_000;
    }
    let r = faulty(fr, PoseSource::Icp);
    assert_eq!(r.steps_none, 1);
    assert!(r.warnings[0].contains("time jump"), "{:?}", r.warnings);

    let mut fr = frames(&seq);
    fr.swap(3, 4);
    let r = faulty(fr, PoseSource::Icp);
    assert!(r.steps_none >= 1);
    assert!(
        r.warnings.iter().any(|w| w.contains("out of order")),
        "{:?}",
        r.warnings
    );
}

/// Every warning of the run says `what` and names the frame's stamp.
fn warned_with_stamps(r: &depthfill::fusion::FusionReport, what: &str) {
    assert!(
        r.warnings
            .iter()
            .all(|w| w.contains(what) && w.contains("stamp")),
        "{:?}",
        r.warnings
    );
}

#[test]
fn an_icp_step_no_vehicle_could_make_breaks_the_chain_with_a_warning() {
    // The frames 1 ms apart: ICP finds the real step of about 0.8 m, hundreds of m/s.
    let seq = sequence(Motion::Varied, 8.0, 5, 3);
    let mut fr = frames(&seq);
    let t0 = fr[0].stamp;
    for (i, f) in fr.iter_mut().enumerate() {
        f.stamp = t0 + i as u64 * 1_000_000;
    }
    let r = faulty(fr, PoseSource::Icp);
    assert_eq!((r.steps_icp, r.steps_none), (0, 4), "{:?}", r.warnings);
    warned_with_stamps(&r, "not a vehicle's motion");
}

/// Val scene 1000001 at 1242×375 with varied motion: a street whose near side parked vans hide.
fn val_street(frames: usize) -> Sequence {
    val_1000001(1242, 375, frames, depthfill::synth::SynthInput::Noise)
}

/// Val scene 1000001 with varied motion.
fn val_1000001(
    width: usize,
    height: usize,
    frames: usize,
    input: depthfill::synth::SynthInput,
) -> Sequence {
    Sequence::new(SynthConfig {
        width,
        height,
        frames,
        seed: Split::Val.seed_offset() + 1,
        motion: Motion::Varied,
        input,
        ..SynthConfig::default()
    })
    .unwrap()
}

/// Frame `i`'s surface for ICP, its obstacles (dilated by 3 px) as regions, which ICP uses
/// only where it finds them static.
fn icp_surface(
    seq: &Sequence,
    i: usize,
    cfg: &depthfill::fusion::icp::IcpConfig,
) -> depthfill::fusion::icp::Surface {
    let f = seq.frame(i);
    let m = depthfill::disparity::dilate(&f.mask, 3);
    depthfill::fusion::icp::surface(&f.disparity, Some(&m), &f.camera, cfg.max_depth)
}

#[test]
fn icp_from_rest_does_not_lock_onto_repeated_structure() {
    // Found on a val scene: from a 3 m start ICP settled on 2.97 m (truth 0.90 m) with 14 %
    // fewer matched points and a lower mean cost, and the chain ran away from there.
    use depthfill::fusion::icp;
    let (seq, cfg) = (val_street(2), icp::IcpConfig::default());
    let surf = |i: usize| icp_surface(&seq, i, &cfg);
    let truth = seq.camera_in_map(0).inverse() * seq.camera_in_map(1);
    let fit = icp::align_from_rest(&surf(1), &surf(0), &cfg).unwrap();
    let err = (truth.inverse() * fit.transform).translation.vector.norm();
    assert!(
        err < 0.03 * truth.translation.vector.norm(),
        "step {:?}, truth {:?}",
        fit.transform.translation.vector,
        truth.translation.vector
    );
}

/// The pipeline on a synth log with its /tf: points and pixels carry their provenance, the
/// poses used go out on /tf, the summary counts each source, and an independent reader
/// decodes all of it.
#[test]
fn a_run_with_fusion_writes_provenance_and_poses_that_standard_tools_read() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("street.mcap");
    run_ok(
        bin()
            .args([
                "synth", "--frames", "12", "--width", "320", "--height", "160",
            ])
            .args(["--motion", "varied", "--split", "test", "--out"])
            .arg(&log),
    );
    let out = dir.path().join("out.mcap");
    let summary = dir.path().join("summary.json");
    let ply = dir.path().join("ply");
    run_ok(
        bin()
            .arg("run")
            .arg(&log)
            .args([
                "--inpainter",
                "classical:harmonic",
                "--no-progress",
                "--no-rerun",
            ])
            .args(["--fusion-window", "4", "--out"])
            .arg(&out)
            .arg("--ply-dir")
            .arg(&ply)
            .arg("--summary-json")
            .arg(&summary),
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(s["fusion"]["steps_log"], 11, "{}", s["fusion"]);
    let fused = s["sources"]["fused"].as_u64().unwrap();
    let generated = s["sources"]["generated"].as_u64().unwrap();
    assert!(fused > 0 && generated > 0, "{}", s["sources"]);

    let read = read_output(&py, &out);
    let pc = &read["topics"]["/depthfill/points"];
    let per_msg: u64 = pc["sources"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c[1].as_u64().unwrap())
        .sum();
    assert_eq!(
        per_msg, fused,
        "the clouds' source field counts what the summary counts"
    );
    let prov = &read["topics"]["/depthfill/provenance"];
    let codes: u64 = prov["codes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.get("1").and_then(|v| v.as_u64()).unwrap_or(0))
        .sum();
    assert!(codes >= fused, "provenance images mark the fused pixels");
    let tf = &read["topics"]["/tf"];
    assert_eq!(tf["stamps"], pc["stamps"], "a pose per frame");
    assert!(tf["edges"]
        .as_array()
        .unwrap()
        .iter()
        .all(|e| e == &serde_json::json!(["depthfill_odom", "stereo_left_optical"])));
    assert!(tf["quaternion_norms"]
        .as_array()
        .unwrap()
        .iter()
        .all(|q| (q.as_f64().unwrap() - 1.0).abs() < 1e-6));
    // PLY points carry the same codes.
    let first = std::fs::read_dir(&ply)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.to_string_lossy().contains("cloud"))
        .unwrap();
    let head = std::fs::read(&first).unwrap();
    let text = String::from_utf8_lossy(&head[..400.min(head.len())]);
    assert!(
        text.contains("property uchar filled\nproperty uchar source\n"),
        "{text}"
    );
}

/// Memory is bounded by the fusion window, not the log: once a log is long enough to fill the
/// window (±10 frames) and the stages after it, 40 and 400 frames peak within 15 %.
#[test]
fn peak_memory_with_fusion_does_not_grow_with_log_length() {
    let dir = tempfile::tempdir().unwrap();
    let mut peaks = Vec::new();
    for frames in [40, 400] {
        let log = dir.path().join(format!("s{frames}.mcap"));
        run_ok(
            bin()
                .args([
                    "synth", "--width", "320", "--height", "160", "--motion", "varied",
                ])
                .args(["--frames", &frames.to_string(), "--out"])
                .arg(&log),
        );
        let summary = dir.path().join(format!("s{frames}.json"));
        run_ok(
            bin()
                .arg("run")
                .arg(&log)
                .args([
                    "--inpainter",
                    "classical:row",
                    "--no-progress",
                    "--no-rerun",
                ])
                .args(["--fusion-window", "10", "--mesh", "none", "--summary-json"])
                .arg(&summary)
                .arg("--out")
                .arg(dir.path().join(format!("o{frames}.mcap"))),
        );
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
        assert_eq!(s["frames_written"], frames);
        match s["peak_rss_mib"].as_f64() {
            Some(p) => peaks.push(p),
            None => return, // not Linux
        }
    }
    assert!(
        peaks[1] <= peaks[0] * 1.15,
        "peak RSS {:.1} MiB for 40 frames, {:.1} MiB for 400",
        peaks[0],
        peaks[1]
    );
}

#[test]
fn parked_cars_that_stand_still_pin_the_forward_motion_the_background_leaves_loose() {
    // Val scene 1000001 has a parking strip with cars along it. Within 40 m (a matcher that
    // measures no farther, say) its background leaves the forward motion loose; the far
    // end of the street would pin it too. The steps are chained as the fusion stage chains
    // them, each fitted both ways from the one before, once on the background alone and once
    // with the obstacle regions ICP finds static.
    use depthfill::fusion::icp;
    const N: usize = 16;
    let seq = val_street(N);
    let with = icp::IcpConfig {
        max_depth: 40.0,
        ..icp::IcpConfig::default()
    };
    let without = icp::IcpConfig {
        static_obstacles: false,
        ..with.clone()
    };
    let surfaces: Vec<_> = (0..N).map(|i| icp_surface(&seq, i, &with)).collect();
    let step = |i: usize| seq.camera_in_map(i - 1).inverse() * seq.camera_in_map(i);
    let mean_error = |cfg: &icp::IcpConfig| {
        let (mut prev, mut sum) = (step(1), 0.0);
        for i in 2..N {
            let fit = icp::align_symmetric(&surfaces[i], &surfaces[i - 1], &prev, cfg).unwrap();
            let truth = step(i);
            sum += (truth.inverse() * fit.transform).translation.vector.norm()
                / truth.translation.vector.norm();
            prev = fit.transform;
        }
        sum / (N - 2) as f64
    };
    let (e_with, e_without) = (mean_error(&with), mean_error(&without));
    // Measured: 0.20 % with, 0.39 % without.
    assert!(
        e_with < 0.7 * e_without,
        "mean error per step: {:.3} % with static obstacles, {:.3} % without",
        100.0 * e_with,
        100.0 * e_without
    );
}

#[test]
fn symmetric_icp_is_its_own_inverse_and_cancels_one_directions_bias() {
    // Val scene 1000001, steps 4 and 5, started from the true previous step, on the
    // background alone: the fit one way is 0.4 % and 1.3 % off the step, both ways 0.4 % and
    // 0.6 %.
    use depthfill::fusion::icp;
    let cfg = icp::IcpConfig {
        static_obstacles: false,
        ..icp::IcpConfig::default()
    };
    let seq = val_street(6);
    let surf = |i: usize| icp_surface(&seq, i, &cfg);
    let step = |i: usize| seq.camera_in_map(i - 1).inverse() * seq.camera_in_map(i);
    let (mut one_way, mut both_ways) = (0.0, 0.0);
    for i in [4, 5] {
        let (src, dst) = (surf(i), surf(i - 1));
        // Started from the previous step, as a chain of steps is.
        let init = step(i - 1);
        let truth = step(i);
        let err = |t: &depthfill::pose::Iso| (truth.inverse() * t).translation.vector.norm();
        let fwd = icp::align(&src, &dst, &init, &cfg).unwrap();
        let sym = icp::align_symmetric(&src, &dst, &init, &cfg).unwrap();
        let swapped = icp::align_symmetric(&dst, &src, &init.inverse(), &cfg).unwrap();
        let round_trip = sym.transform * swapped.transform;
        assert!(
            round_trip.translation.vector.norm() < 1e-3,
            "step {i}: the fit both ways and its swap are not inverses: {:?}",
            round_trip.translation.vector
        );
        one_way += err(&fwd.transform) / truth.translation.vector.norm();
        both_ways += err(&sym.transform) / truth.translation.vector.norm();
    }
    assert!(
        both_ways < 0.7 * one_way,
        "relative error summed over the steps: both ways {both_ways:.4}, one way {one_way:.4}"
    );
}

#[test]
fn the_fusion_report_gives_icps_error_per_sequence_and_they_make_up_the_split() {
    use depthfill::eval::fusion::{evaluate, FusionEvalConfig};
    let cfg = FusionEvalConfig {
        split: Split::Val,
        scenes: 2,
        frames: 5,
        width: 320,
        height: 160,
        input: depthfill::synth::SynthInput::Noise,
        fusion: FusionConfig::default(),
    };
    let e = evaluate(&cfg, &depthfill::inpaint::classical::RowBackground).unwrap();
    let seeds: Vec<u64> = e.icp_per_sequence.iter().map(|q| q.seed).collect();
    assert_eq!(seeds, [1_000_000, 1_000_001]);
    let steps: u64 = e.icp_per_sequence.iter().map(|q| q.error.steps).sum();
    assert_eq!(steps, e.icp.steps);
    assert!(steps > 0, "ICP fitted the steps");
    let weighted: f64 = e
        .icp_per_sequence
        .iter()
        .map(|q| q.error.translation_pct_mean * q.error.steps as f64)
        .sum::<f64>()
        / steps as f64;
    assert!((weighted - e.icp.translation_pct_mean).abs() < 1e-9);
    let worst = e
        .icp_per_sequence
        .iter()
        .map(|q| q.error.translation_pct_max)
        .fold(0.0, f64::max);
    assert_eq!(worst, e.icp.translation_pct_max);
    assert!(depthfill::eval::fusion::markdown(&e).contains("| 1000001 |"));

    // The hole figures split by obstacle motion make up the whole.
    let kinds: Vec<&str> = e.by_obstacle.iter().map(|k| k.kind.as_str()).collect();
    assert_eq!(kinds, ["moving", "standing still"]);
    let px: u64 = e.by_obstacle.iter().map(|k| k.hole_px).sum();
    assert_eq!(px, e.hole_px);
    assert!(
        e.by_obstacle.iter().all(|k| k.hole_px > 0),
        "these streets have both moving and parked obstacles: {:?}",
        e.by_obstacle
    );
    let weighted = |f: &dyn Fn(&depthfill::eval::fusion::ObstacleKind) -> f64| {
        e.by_obstacle
            .iter()
            .map(|k| f(k) * k.hole_px as f64)
            .sum::<f64>()
            / px as f64
    };
    let with = weighted(&|k| k.fusion_then_inpainter.mae_px);
    let alone = weighted(&|k| k.inpainter_alone.mae_px);
    assert!((with - e.fusion_then_inpainter.mae_px).abs() < 1e-9);
    assert!((alone - e.inpainter_alone.mae_px).abs() < 1e-9);
    assert!((weighted(&|k| k.fused_share) - e.fused_share).abs() < 1e-9);
    assert!((weighted(&|k| k.truly_seen_share) - e.truly_seen_share).abs() < 1e-9);
    // The visibility truth bounds what fusion got right: a pixel fused within tolerance of
    // its background was seen by some frame (the slack is the splat's rounding).
    assert!(
        e.truly_seen_share >= e.fused_share * e.fused.within_tolerance - 0.02,
        "truly seen {:.3}, fused {:.3} ({:.3} within tolerance)",
        e.truly_seen_share,
        e.fused_share,
        e.fused.within_tolerance
    );
}

/// A recording of a stereo matcher's disparity beside the left camera's rectified images
/// (what a stereo_image_proc log holds): the fusion stage takes the ego-motion from the
/// images, since ICP on a matcher's disparity settles near no motion. Without poses in the
/// log the steps come from the images; with the exact `/tf` every pose is kept, none set
/// aside for a misled ICP. The points carry the image's colours.
#[test]
fn a_disparity_log_with_the_left_camera_images_takes_its_ego_motion_from_them() {
    let Some(py) = python() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let with_tf = dir.path().join("matched.mcap");
    run_ok(
        bin()
            .args([
                "synth", "--input", "matcher", "--motion", "varied", "--split", "val",
            ])
            .args([
                "--seed", "1", "--frames", "8", "--width", "640", "--height", "192",
            ])
            .arg("--out")
            .arg(&with_tf),
    );
    // The same log as a recorder without the vehicle's poses wrote it.
    let no_tf = dir.path().join("no_tf.mcap");
    let dropped = json(&run_ok(
        Command::new(&py)
            .arg(root().join("tests/python/drop_topics.py"))
            .args([&with_tf, &no_tf])
            .args(["/tf", "/tf_static"]),
    ));
    assert_eq!(dropped["dropped"], 9, "{dropped}");
    for (log, name) in [(&no_tf, "no_tf"), (&with_tf, "with_tf")] {
        let (out, summary) = (
            dir.path().join(format!("{name}_out.mcap")),
            dir.path().join(format!("{name}.json")),
        );
        let r = run_ok(
            bin()
                .arg("run")
                .arg(log)
                .args([
                    "--inpainter",
                    "classical:harmonic",
                    "--no-rerun",
                    "--no-progress",
                ])
                .arg("--out")
                .arg(&out)
                .arg("--summary-json")
                .arg(&summary),
        );
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(
            err.contains("camera images /stereo/left/image_rect"),
            "{name}: {err}"
        );
        let s: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
        let f = &s["fusion"];
        let steps = |k: &str| f[k].as_u64().unwrap();
        if name == "no_tf" {
            assert_eq!((steps("steps_vo"), steps("steps_icp")), (7, 0), "{f}");
        } else {
            assert_eq!((steps("steps_log"), steps("fallbacks")), (7, 0), "{f}");
        }
        assert!(steps("fused_px") > 0, "{name}: {f}");
        let o = read_output(&py, &out);
        let colours = &o["topics"]["/depthfill/points"]["distinct_rgb"];
        let per_cloud = colours
            .as_array()
            .unwrap_or_else(|| panic!("{name}: the clouds have no rgb field"));
        assert_eq!(per_cloud.len(), 8, "{name}: {colours}");
        assert!(
            per_cloud.iter().all(|n| n.as_u64().unwrap() > 10),
            "{name}: distinct colours per cloud {colours}"
        );
    }
}
