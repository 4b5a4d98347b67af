//! Logs that carry camera images, not disparity: written by the Python ROS 2 packages
//! (`tests/python/make_stereo_logs.py`), matched by `run`, read back by the Python reader.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;

/// Writes a case's log (and the exact disparity) into `dir`.
fn stereo_log(py: &Path, dir: &Path, case: &str, extra: &[&str]) -> (PathBuf, PathBuf) {
    let log = dir.join(format!("{case}.mcap"));
    let truth = dir.join(format!("{case}.f32"));
    run_ok(
        Command::new(py)
            .arg(root().join("tests/python/make_stereo_logs.py"))
            .arg(case)
            .arg(&log)
            .arg("--truth")
            .arg(&truth)
            .args(extra),
    );
    (log, truth)
}

struct Run {
    code: Option<i32>,
    err: String,
}

fn run(log: &Path, out: &Path, args: &[&str]) -> Run {
    let o = bin()
        .arg("run")
        .arg(log)
        .arg("--out")
        .arg(out)
        .args([
            "--no-rerun",
            "--no-progress",
            "--inpainter",
            "classical:harmonic",
        ])
        .args(args)
        .output()
        .expect("depthfill runs");
    Run {
        code: o.status.code(),
        err: String::from_utf8_lossy(&o.stderr).into_owned(),
    }
}

fn read_with_truth(py: &Path, out: &Path, truth: &Path) -> serde_json::Value {
    json(&run_ok(
        Command::new(py)
            .arg(root().join("tests/python/read_output.py"))
            .arg(out)
            .arg(truth),
    ))
}

#[test]
fn an_image_only_log_is_matched_into_disparity_close_to_the_truth_raw_png_jpeg_and_foxglove() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    for case in ["raw", "png", "jpeg", "foxglove"] {
        let (log, truth) = stereo_log(&py, dir.path(), case, &[]);
        let out = dir.path().join(format!("{case}_out.mcap"));
        let r = run(&log, &out, &[]);
        assert_eq!(r.code, Some(0), "{case}: {}", r.err);
        let t = &read_with_truth(&py, &out, &truth)["topics"];
        let d = &t["/depthfill/disparity"];
        assert_eq!(d["stamps"].as_array().unwrap().len(), 4, "{case}: {d}");
        for (density, mae) in d["density"]
            .as_array()
            .unwrap()
            .iter()
            .zip(d["mae"].as_array().unwrap())
        {
            let (density, mae) = (density.as_f64().unwrap(), mae.as_f64().unwrap());
            // JPEG at quality 95 blurs the texture a little.
            let limit = if case == "jpeg" { 0.3 } else { 0.1 };
            assert!(density > 0.9, "{case}: density {density}");
            assert!(mae < limit, "{case}: MAE {mae} px");
        }
        // The matcher's confidence rides along, and points carry the camera's colour.
        let c = &t["/depthfill/confidence"];
        assert_eq!(c["stamps"], d["stamps"], "{case}");
        assert!(c["max_value"][0].as_f64().unwrap() <= 1.0);
        let p = &t["/depthfill/points"];
        assert_eq!(p["fields"][5], serde_json::json!(["rgb", 16, 7]), "{case}");
        assert!(p["distinct_rgb"][0].as_u64().unwrap() > 10, "{case}: {p}");
    }
}

#[test]
fn the_recording_of_a_matched_log_shows_the_camera_image_and_points_in_its_colours() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (log, _) = stereo_log(&py, dir.path(), "png", &[]);
    let rrd = dir.path().join("out.rrd");
    let o = bin()
        .arg("run")
        .arg(&log)
        .arg("--rrd")
        .arg(&rrd)
        .args(["--no-progress", "--inpainter", "classical:harmonic"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let print = Command::new(rerun_cli(&py))
        .args(["rrd", "print"])
        .arg(&rrd)
        .output()
        .expect("rerun CLI runs");
    let text = String::from_utf8_lossy(&print.stdout);
    let has = |entity: &str, column: &str| {
        text.lines()
            .any(|l| l.contains(&format!(" - {entity} ")) && l.contains(column))
    };
    assert!(has("/world/camera/image", "Image:buffer"), "{text}");
    assert!(has("/world/points/measured", "Points3D:colors"));
    // The layout sent with the first matched frame has a fifth view, the image's (the
    // recording's layout numbers its views 1 to 4 and the image's view 7).
    assert!(
        text.contains("/view/d3f70000-0000-4000-8000-000000000007 "),
        "the layout has the image's view"
    );
}

#[test]
fn broken_pairs_are_skipped_naming_topic_stamp_and_reason_and_the_rest_is_matched() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (log, _) = stereo_log(&py, dir.path(), "bad", &["--frames", "7"]);
    let out = dir.path().join("out.mcap");
    let r = run(&log, &out, &[]);
    assert_eq!(r.code, Some(2), "partial success: {}", r.err);
    for needle in [
        // frame 1: sizes differ
        "stamp 1700000000100000000 ns: left image is 160×96, the right one on \
         /cam/right/image_rect/compressed is 152×96",
        // frame 2: the right image is 40 ms late
        "stamp 1700000000200000000 ns: no image on /cam/right/image_rect/compressed within ±5 ms",
        // frame 3: unsupported encoding
        "topic /cam/left/image_rect, stamp 1700000000300000000 ns: unsupported image encoding \
         \"yuv422\"",
        // frames 4 and 5: corrupt payloads
        "topic /cam/right/image_rect/compressed, stamp 1700000000400000000 ns: corrupt Png payload",
        "topic /cam/right/image_rect/compressed, stamp 1700000000500000000 ns: corrupt Jpeg payload",
        "2 written",
    ] {
        assert!(r.err.contains(needle), "missing {needle:?} in:\n{}", r.err);
    }
    let t = &read_output(&py, &out)["topics"];
    assert_eq!(
        t["/depthfill/disparity"]["stamps"],
        serde_json::json!([1_700_000_000_000_000_000u64, 1_700_000_000_600_000_000u64])
    );
}

#[test]
fn a_log_without_the_right_camera_info_or_with_unrectified_images_is_refused_clearly() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (log, _) = stereo_log(&py, dir.path(), "no-right-info", &[]);
    let r = run(&log, &dir.path().join("a.mcap"), &[]);
    assert_eq!(r.code, Some(3), "nothing written: {}", r.err);
    assert!(r.err.contains("no right CameraInfo"), "{}", r.err);
    assert!(r
        .err
        .contains("topic /cam/left/image_rect, stamp 1700000000000000000 ns"));

    let (log, _) = stereo_log(&py, dir.path(), "unrectified", &[]);
    let r = run(&log, &dir.path().join("b.mcap"), &[]);
    assert_eq!(r.code, Some(3), "{}", r.err);
    assert!(
        r.err
            .contains("the images are not rectified (/cam/left/camera_info has distortion D"),
        "{}",
        r.err
    );
    let r = run(&log, &dir.path().join("c.mcap"), &["--assume-rectified"]);
    assert_eq!(r.code, Some(0), "{}", r.err);
}

#[test]
fn the_stereo_command_matches_one_pair_of_png_files() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (_, truth) = stereo_log(
        &py,
        dir.path(),
        "raw",
        &["--pngs", dir.path().to_str().unwrap()],
    );
    let out = dir.path().join("disp.pfm");
    run_ok(
        bin()
            .arg("stereo")
            .arg("--left")
            .arg(dir.path().join("left.png"))
            .arg("--right")
            .arg(dir.path().join("right.png"))
            .arg("--out")
            .arg(&out)
            .arg("--confidence")
            .arg(dir.path().join("conf.png")),
    );
    let d = depthfill::disparity::read_pfm(&out).unwrap();
    let bytes = std::fs::read(truth).unwrap();
    let t: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let t = depthfill::Grid::from_vec(d.width, d.height, t).unwrap();
    let f = depthfill::eval::stereo::figures(&d, &t);
    assert!(f.density > 0.9 && f.mae_px < 0.1, "{f:?}");
    assert!(dir.path().join("conf.png").is_file());
}

#[test]
fn the_kitti_protocol_fills_boxes_of_static_background_from_both_matchers_inputs() {
    let (Some(py), Some(k)) = (python(), kitti()) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    run_ok(
        bin()
            .arg("eval")
            .arg("--kitti")
            .arg(&k)
            .args(["--synth-scenes", "0", "--methods", "classical:harmonic"])
            .arg("--python")
            .arg(&py)
            .arg("--reference")
            .arg(root().join("eval/stereo_reference.py"))
            .arg("--out")
            .arg(dir.path()),
    );
    let text = std::fs::read_to_string(dir.path().join("results.json")).unwrap();
    let r: serde_json::Value = serde_json::from_str(&text).unwrap();
    let sets = r.as_object().unwrap();
    assert_eq!(
        sets.len(),
        4,
        "boxes and object removal, each from SGBM's and our input"
    );
    for (name, removal) in sets
        .iter()
        .filter(|(n, _)| n.ends_with("its cars removed)"))
    {
        let f = &removal["classical:harmonic"];
        assert!(f["filled_pixels"].as_u64().unwrap() > 1000, "{name}: {f}");
        assert!(f["in_front"].as_f64().unwrap() < 0.5, "{name}: {f}");
        assert!(f["filled_on_car"].as_u64().unwrap() > 0, "{name}: {f}");
        assert!(f["in_front_with_margin"].as_f64().is_some(), "{name}: {f}");
        assert!(
            f["road_deviation_px"].as_f64().is_some(),
            "{name}: the road is fitted"
        );
    }
    for (name, reports) in sets
        .iter()
        .filter(|(n, _)| !n.ends_with("its cars removed)"))
    {
        assert!(name.starts_with("kitti2015-000005 ("), "{name}");
        let (fill, floor) = (&reports[0], &reports[1]);
        assert_eq!(fill["method"], "classical:harmonic");
        assert_eq!(floor["method"], "floor: the matcher's own measurement");
        // 3 seeds × 4 boxes of at least 120×50 px, a quarter of them with truth at least.
        assert!(
            fill["pixels"].as_u64().unwrap() > 3 * 4 * 1500,
            "{name}: {fill}"
        );
        assert!(
            floor["mae_px"].as_f64().unwrap() < fill["mae_px"].as_f64().unwrap(),
            "the measurement beats a fill of it: {name}"
        );
    }
}
