//! Every frame is accounted for: a frame is inpainted with the mask of its stamp whatever the
//! order of the log, or written unfilled with its reason and a non-zero exit; calibration
//! comes from the frame's own rig; what a message calls invalid never becomes a point.
//! Logs come from the independent Python writer (`tests/python/make_hostile_logs.py`).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;

fn hostile(py: &Path, dir: &Path, case: &str, extra: &[&str]) -> PathBuf {
    let p = dir.join(format!("{case}.mcap"));
    run_ok(
        Command::new(py)
            .current_dir(root().join("tests/python"))
            .arg("make_hostile_logs.py")
            .arg(case)
            .arg(&p)
            .args(extra),
    );
    p
}

struct Run {
    code: Option<i32>,
    err: String,
    summary: serde_json::Value,
}

fn run(input: &Path, extra: &[&str]) -> Run {
    let summary = input.with_extension("json");
    let mut cmd = bin();
    cmd.arg("run").arg(input);
    if !extra.contains(&"--inpainter") {
        cmd.args(["--inpainter", "classical:harmonic"]);
    }
    let out = cmd
        .args(["--no-rerun", "--no-progress"])
        .arg("--summary-json")
        .arg(&summary)
        .args(extra)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    let summary = std::fs::read(&summary)
        .map(|b| serde_json::from_slice(&b).unwrap())
        .unwrap_or(serde_json::Value::Null);
    Run {
        code: out.status.code(),
        err,
        summary,
    }
}

fn n(v: &serde_json::Value) -> u64 {
    v.as_u64().unwrap_or(0)
}

#[test]
fn frames_pair_with_their_masks_whatever_the_order_of_the_log() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    for (case, extra) in [
        ("reversed", &[][..]),
        ("masks-first", &["--frames", "30"][..]),
        ("late-masks", &["--late-ns", "1500000000"][..]),
    ] {
        let input = hostile(&py, dir.path(), case, extra);
        let r = run(&input, &[]);
        assert_eq!(r.code, Some(0), "{case}: {}", r.err);
        let s = &r.summary;
        assert_eq!(
            n(&s["frames_filled"]),
            n(&s["frames_written"]),
            "{case}: {s}"
        );
        assert!(n(&s["frames_written"]) >= 10, "{case}: {s}");
    }
}

#[test]
fn masks_later_than_the_pair_window_are_reported_and_a_wider_window_pairs_them() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = hostile(&py, dir.path(), "late-masks", &["--late-ns", "3000000000"]);
    let r = run(&input, &[]);
    assert_eq!(r.code, Some(2), "{}", r.err);
    assert_eq!(
        n(&r.summary["frames_unfilled"]["unpaired_mask"]),
        10,
        "{}",
        r.summary
    );
    assert!(
        r.err
            .contains("no mask within --stamp-tolerance / --pair-window"),
        "{}",
        r.err
    );
    let r = run(&input, &["--pair-window", "4s"]);
    assert_eq!(r.code, Some(0), "{}", r.err);
    assert_eq!(n(&r.summary["frames_filled"]), 10, "{}", r.summary);
}

#[test]
fn the_stamp_tolerance_is_inclusive_and_exact() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = hostile(
        &py,
        dir.path(),
        "stamp-offset",
        &["--offset-ns", "20000000"],
    );
    for (tol, filled) in [("5ms", 0), ("19999999ns", 0), ("20ms", 10), ("0.02s", 10)] {
        let r = run(&input, &["--stamp-tolerance", tol]);
        assert_eq!(n(&r.summary["frames_filled"]), filled, "{tol}: {}", r.err);
        assert_eq!(
            r.code,
            Some(if filled == 10 { 0 } else { 2 }),
            "{tol}: {}",
            r.err
        );
    }
}

#[test]
fn frames_whose_mask_never_comes_are_written_unfilled_counted_and_exit_2_unless_allowed() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = hostile(&py, dir.path(), "zero-stamps", &[]);
    let out = dir.path().join("out.mcap");
    let r = run(&input, &["--out", out.to_str().unwrap()]);
    assert_eq!(r.code, Some(2), "{}", r.err);
    let s = &r.summary;
    // read = filled + written unfilled (with a reason) + skipped (with a reason)
    assert_eq!(n(&s["frames_read"]), 10, "{s}");
    assert_eq!(n(&s["frames_written"]), 10, "{s}");
    assert_eq!(n(&s["frames_unfilled"]["unpaired_mask"]), 10, "{s}");
    assert_eq!(
        s["unpaired_mask_stamps"][0].as_u64(),
        Some(1_700_000_000_000_000_000),
        "{s}"
    );
    assert!(r.err.contains("1700000000000000000"), "{}", r.err);
    let r = run(&input, &["--allow-unmasked"]);
    assert_eq!(r.code, Some(0), "{}", r.err);
    assert_eq!(n(&r.summary["frames_unfilled"]["unpaired_mask"]), 10);
}

#[test]
fn each_frame_takes_the_calibration_of_its_own_rig() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = hostile(&py, dir.path(), "two-rigs", &[]);
    let out = dir.path().join("out.mcap");
    let r = run(&input, &["--out", out.to_str().unwrap()]);
    assert_eq!(r.code, Some(0), "{}", r.err);
    let read = read_output(&py, &out);
    let t = &read["topics"];
    // Rig 1: fx 500, B 0.25; the scene's smallest disparity is 20 px, so the farthest
    // point is at fx·B/20 = 6.25 m (rig 2's fx 800, B 0.12 would put it at 4.8 m).
    assert_eq!(t["/depthfill/camera_info"]["p"][0].as_f64(), Some(500.0));
    let max_z = t["/depthfill/points"]["max_z"][0].as_f64().unwrap();
    assert!((max_z - 6.25).abs() < 0.01, "{max_z}");
}

#[test]
fn values_a_message_calls_invalid_never_become_points_and_outputs_stay_finite() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let read = |input: &Path, inpainter: &str| {
        let out = input.with_extension("out.mcap");
        let r = run(
            input,
            &["--inpainter", inpainter, "--out", out.to_str().unwrap()],
        );
        assert_eq!(r.code, Some(0), "{}", r.err);
        read_output(&py, &out)["topics"].clone()
    };
    // min_disparity 25: of the 64×48 scene (d = 20 + 0.05u + 0.1v, obstacle +15), only
    // pixels at or above 25 are measured; the filled obstacle adds its own points.
    let t = read(
        &hostile(&py, dir.path(), "min-disparity", &[]),
        "classical:harmonic",
    );
    let full = read(
        &hostile(&py, dir.path(), "reversed", &[]),
        "classical:harmonic",
    );
    let points = t["/depthfill/points"]["points"][0].as_u64().unwrap();
    let all = full["/depthfill/points"]["points"][0].as_u64().unwrap();
    let measured: u64 = (0..48u32)
        .flat_map(|v| (0..64u32).map(move |u| (u, v)))
        .filter(|&(u, v)| {
            let inside = (16..32).contains(&u) && (16..32).contains(&v);
            !inside && 20.0 + 0.05 * u as f64 + 0.1 * v as f64 >= 25.0
        })
        .count() as u64;
    assert!(points < all, "{points} of {all}");
    let filled = t["/depthfill/points"]["filled"][0].as_u64().unwrap();
    assert_eq!(
        points - filled,
        measured,
        "{points} points, {filled} filled"
    );
    let max_z = t["/depthfill/points"]["max_z"][0].as_f64().unwrap();
    assert!(max_z <= 125.0 / 25.0 + 1e-3, "{max_z}");

    // FLT_MAX and +inf beside the obstacle: invalid on input, and never non-finite on output,
    // with the shipped GAN as with a classical filler.
    let huge = hostile(&py, dir.path(), "huge-values", &[]);
    for inpainter in [
        format!(
            "gan:{}",
            root()
                .join("models/depthfill-urban-v2.safetensors")
                .display()
        ),
        "classical:harmonic".to_string(),
    ] {
        let t = read(&huge, &inpainter);
        let d = &t["/depthfill/disparity"];
        assert!(
            d["non_finite"].as_array().unwrap().iter().all(|v| v == 0),
            "{inpainter}: {d}"
        );
        let max = d["max_disparity_value"][0].as_f64().unwrap();
        assert!(max < 64.0, "{inpainter}: {max}");
    }
}

#[test]
fn a_png_compressed_mask_topic_is_read_like_a_raw_one() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = hostile(&py, dir.path(), "compressed-mask", &[]);
    let r = run(&input, &[]);
    assert_eq!(r.code, Some(0), "{}", r.err);
    assert!(r.err.contains("mask /seg/obstacle_mask"), "{}", r.err);
    assert_eq!(n(&r.summary["frames_filled"]), 10, "{}", r.summary);
}
