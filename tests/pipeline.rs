//! End-to-end behaviour of `depthfill run` on logs written by independent tools.

mod common;

use common::*;

/// Writes a log with the Python producer, runs the pipeline, reads the output back with the
/// Python consumer, and verifies the recording.
fn round_trip(kind: &str) {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    let made = json(&run_ok(
        std::process::Command::new(&py)
            .arg(root().join("tests/python/make_logs.py"))
            .args([kind, input.to_str().unwrap(), "--frames", "4"]),
    ));
    let out = dir.path().join("out.mcap");
    let rrd = dir.path().join("out.rrd");
    let ply = dir.path().join("ply");
    let summary = dir.path().join("summary.json");
    run_ok(
        bin()
            .args([
                "run",
                input.to_str().unwrap(),
                "--inpainter",
                "classical:harmonic",
                "--mesh",
                "grid",
                "--out",
            ])
            .arg(&out)
            .arg("--rrd")
            .arg(&rrd)
            .arg("--ply-dir")
            .arg(&ply)
            .arg("--summary-json")
            .arg(&summary),
    );

    let read = read_output(&py, &out);
    let pc = &read["topics"]["/depthfill/points"];
    assert_eq!(pc["schema"], "sensor_msgs/msg/PointCloud2");
    assert_eq!(
        pc["stamps"], made["stamps"],
        "one cloud per input frame, on the input stamps"
    );
    assert_eq!(
        pc["fields"],
        serde_json::json!([
            ["x", 0, 7],
            ["y", 4, 7],
            ["z", 8, 7],
            ["filled", 12, 2],
            ["source", 13, 2]
        ])
    );
    // Every pixel of the scene is valid once the obstacle is filled; the box covered 1/12.
    let pixels = made["pixels"].as_u64().unwrap();
    for (n, f) in pc["points"]
        .as_array()
        .unwrap()
        .iter()
        .zip(pc["filled"].as_array().unwrap())
    {
        assert_eq!(n.as_u64().unwrap(), pixels);
        assert_eq!(f.as_u64().unwrap(), pixels / 12);
    }
    // Each point says where it came from; `filled` marks the points that are not measured.
    for ((src, n), f) in pc["sources"]
        .as_array()
        .unwrap()
        .iter()
        .zip(pc["points"].as_array().unwrap())
        .zip(pc["filled"].as_array().unwrap())
    {
        let c: Vec<u64> = src
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(c.iter().sum::<u64>(), n.as_u64().unwrap());
        assert_eq!(c[1] + c[2], f.as_u64().unwrap());
    }
    let prov = &read["topics"]["/depthfill/provenance"];
    assert_eq!(
        prov["stamps"], made["stamps"],
        "a provenance image per frame"
    );
    assert_eq!(read["topics"]["/depthfill/disparity"]["encoding"], "32FC1");
    assert_eq!(
        read["topics"]["/depthfill/camera_info"]["stamps"],
        made["stamps"]
    );
    assert_eq!(read["chunk_compression"], serde_json::json!(["zstd"]));

    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(s["frames_written"], 4);
    assert_eq!(s["frames_filled"], 4);
    assert_eq!(s["skipped"], serde_json::json!({}));

    let ply_files = std::fs::read_dir(&ply).unwrap().count();
    assert_eq!(ply_files, 8, "a cloud and a mesh per frame");

    let verify = std::process::Command::new(rerun_cli(&py))
        .args(["rrd", "verify"])
        .arg(&rrd)
        .output()
        .expect("rerun CLI runs");
    assert!(
        verify.status.success(),
        "rerun rrd verify: {}",
        String::from_utf8_lossy(&verify.stderr)
    );

    // The recording carries its layout: the 3-D scene and one 2-D view per picture, so the
    // viewer does not stack every image under the pinhole into one view.
    let print = std::process::Command::new(rerun_cli(&py))
        .args(["rrd", "print"])
        .arg(&rrd)
        .output()
        .expect("rerun CLI runs");
    let text = String::from_utf8_lossy(&print.stdout);
    let views = text
        .lines()
        .filter(|l| l.contains(" - /view/") && l.contains("ViewBlueprint:space_origin"))
        .count();
    assert_eq!(views, 5, "one 3-D and four 2-D views in the blueprint");
    assert!(text.contains("BlueprintActivationCommand"));
    assert!(
        text.contains("EyeControls3D:position") && text.contains("EyeControls3D:look_target"),
        "the 3-D view opens at a set eye"
    );
    assert!(
        text.lines()
            .any(|l| l.contains("/world/points/generated") && l.contains("Points3D:positions")),
        "the generated points are an entity of their own"
    );
    assert!(
        text.lines()
            .any(|l| l.contains("/world/camera/provenance") && l.contains("Image")),
        "the provenance picture is logged"
    );
}

#[test]
fn a_ros2_log_from_the_python_writer_round_trips() {
    round_trip("ros2");
}

#[test]
fn a_foxglove_protobuf_log_round_trips() {
    round_trip("foxglove");
}

#[test]
fn the_middlebury_scene_is_inpainted_within_its_range_and_its_ply_reads_back() {
    let Some(mb) = middlebury() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = depthfill::disparity::read_pfm(&mb.join("disp0.pfm")).unwrap();
    let (lo, hi) = d.valid_range().unwrap();
    let mut mask = depthfill::Mask::new(d.width, d.height);
    for y in 150..300 {
        for x in 250..450 {
            mask.set(x, y, 255);
        }
    }
    let mask_png = dir.path().join("mask.png");
    depthfill::disparity::write_mask_png(&mask_png, &mask).unwrap();
    let out = dir.path().join("filled.pfm");
    let ply = dir.path().join("filled.ply");
    run_ok(
        bin()
            .args([
                "inpaint",
                "--inpainter",
                "classical:harmonic",
                "--disparity",
            ])
            .arg(mb.join("disp0.pfm"))
            .arg("--mask")
            .arg(&mask_png)
            .arg("--out")
            .arg(&out)
            .arg("--calib")
            .arg(mb.join("calib.txt"))
            .arg("--ply")
            .arg(&ply),
    );
    let filled = depthfill::disparity::read_pfm(&out).unwrap();
    for (i, m) in mask.data.iter().enumerate() {
        if *m != 0 {
            let v = filled.data[i];
            assert!(
                v.is_finite() && v >= lo && v <= hi,
                "pixel {i}: {v} outside [{lo}, {hi}]"
            );
        }
    }
    let Some(py) = python() else { return };
    let r = json(&run_ok(
        std::process::Command::new(&py)
            .arg(root().join("tests/python/read_ply.py"))
            .arg(&ply),
    ));
    let cam = depthfill::StereoCamera::load(&mb.join("calib.txt")).unwrap();
    let expected = depthfill::geometry::reproject(&filled, &cam, None, 80.0).len();
    assert_eq!(r["vertices"].as_u64().unwrap() as usize, expected);
    assert_eq!(r["filled"].as_u64().unwrap() as usize, mask.count());
    assert_eq!(r["format"], "<");
}

#[test]
fn a_log_without_calibration_skips_frames_and_says_why() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    // Foxglove RawImage disparity has no f/t; hiding the calibration topics leaves none.
    run_ok(
        std::process::Command::new(&py)
            .arg(root().join("tests/python/make_logs.py"))
            .args(["foxglove", input.to_str().unwrap()]),
    );
    let out = bin()
        .args([
            "run",
            input.to_str().unwrap(),
            "--inpainter",
            "classical:row",
            "--no-rerun",
            "--camera-info-topic",
            "/cam/left/calibration",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "nothing processed: {err}");
    assert!(
        err.contains("no calibration") && err.contains("/cam/disparity"),
        "{err}"
    );
}

#[test]
fn the_demo_writes_a_recording_and_an_output_log_with_the_shipped_model() {
    let model = root().join("models/depthfill-urban-v2.safetensors");
    assert!(
        model.exists(),
        "the shipped model {} is missing",
        model.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let out = run_ok(
        bin()
            .current_dir(root())
            .args([
                "demo", "--frames", "2", "--width", "256", "--height", "128", "--dir",
            ])
            .arg(dir.path()),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("2 written (2 inpainted"), "{err}");
    for f in ["demo.mcap", "demo_filled.mcap", "demo.rrd"] {
        assert!(
            std::fs::metadata(dir.path().join(f)).unwrap().len() > 1000,
            "{f} is empty"
        );
    }
    let Some(py) = python() else { return };
    let read = read_output(&py, &dir.path().join("demo_filled.mcap"));
    assert_eq!(
        read["topics"]["/depthfill/points"]["points"]
            .as_array()
            .unwrap()
            .len(),
        2
    );
    let verify = std::process::Command::new(rerun_cli(&py))
        .args(["rrd", "verify"])
        .arg(dir.path().join("demo.rrd"))
        .output()
        .unwrap();
    assert!(
        verify.status.success(),
        "{}",
        String::from_utf8_lossy(&verify.stderr)
    );
}

#[test]
fn bench_writes_every_stage_and_pipeline_figure_as_json() {
    let dir = tempfile::tempdir().unwrap();
    let json_path = dir.path().join("bench.json");
    run_ok(
        bin()
            .args([
                "bench",
                "--frames",
                "2",
                "--rss-frames",
                "2",
                "4",
                "--rss-small-frames",
                "5",
                "10",
                "--budget",
                "0.01",
            ])
            .arg("--work-dir")
            .arg(dir.path().join("work"))
            .arg("--json")
            .arg(&json_path),
    );
    let b: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json_path).unwrap()).unwrap();
    let num = |path: &[&str]| {
        let mut v = &b;
        for k in path {
            v = &v[*k];
        }
        v.as_f64()
            .unwrap_or_else(|| panic!("{path:?} missing in {b:#}"))
    };
    assert!(num(&["read_decode", "frames_per_s"]) > 0.0);
    assert!(num(&["reproject_2048x1024", "over_memcpy_floor"]) > 0.0);
    assert!(num(&["gan", "frame_1242x375_3holes_ms"]) > 0.0);
    assert!(num(&["mesh_1242x375", "adaptive_triangles"]) > 0.0);
    for run in ["gan_1_core", "no_inpaint"] {
        assert_eq!(num(&["pipeline_1242x375", run, "frames"]), 2.0, "{run}");
    }
    assert!(num(&["pipeline_1242x375", "speedup_all_cores_over_1"]) > 0.0);
    assert!(num(&["memory_320x160", "rerun_and_mcap", "long_over_short"]) > 0.0);
    assert!(num(&["memory_16x8_rerun_and_mcap", "long_over_short"]) > 0.0);
}

/// A small synth street log of `frames` frames (96×48) in `dir`.
fn small_street(dir: &std::path::Path, frames: usize) -> std::path::PathBuf {
    let log = dir.join("street.mcap");
    run_ok(
        bin()
            .args([
                "synth",
                "--frames",
                &frames.to_string(),
                "--width",
                "96",
                "--height",
                "48",
            ])
            .arg("--out")
            .arg(&log),
    );
    log
}

/// `depthfill run LOG` with row fill, no progress bar, and the output log at `out`; the caller
/// adds the Rerun choice and any other flags.
fn row_fill_run(log: &std::path::Path, out: &std::path::Path) -> std::process::Command {
    let mut cmd = bin();
    cmd.arg("run")
        .arg(log)
        .args(["--inpainter", "classical:row", "--no-progress", "--out"])
        .arg(out);
    cmd
}

/// The Rerun file sink holds an index entry per chunk in memory until the recording closes, so
/// a long log must not cost a chunk per entity per frame: frames are merged into chunks, and
/// the camera, which does not change, is logged once.
#[test]
fn the_recording_merges_frames_into_chunks_and_logs_the_camera_once() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let frames = 24;
    let log = small_street(dir.path(), frames);
    let rrd = dir.path().join("out.rrd");
    run_ok(
        row_fill_run(&log, &dir.path().join("out.mcap"))
            .arg("--rrd")
            .arg(&rrd),
    );
    let stats = run_ok(
        std::process::Command::new(rerun_cli(&py))
            .args(["rrd", "stats"])
            .arg(&rrd),
    );
    let text = String::from_utf8_lossy(&stats.stdout);
    let field = |name: &str| -> usize {
        text.lines()
            .find_map(|l| l.trim().strip_prefix(name)?.trim().parse().ok())
            .unwrap_or_else(|| panic!("no {name:?} in `rerun rrd stats`:\n{text}"))
    };
    let entities = field("num_entity_paths =");
    let chunks = field("num_chunks =");
    assert!(
        chunks * 3 <= entities * frames,
        "{chunks} chunks for {frames} frames of {entities} entities:\n{text}"
    );
    assert_eq!(field("/world/camera:"), 1, "{text}");
}

#[test]
fn the_output_log_can_use_lz4_or_no_chunk_compression_and_stays_readable() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let log = small_street(dir.path(), 3);
    for (flag, expect) in [("lz4", "lz4"), ("none", "")] {
        let out = dir.path().join(format!("out_{flag}.mcap"));
        run_ok(row_fill_run(&log, &out).args(["--no-rerun", "--compression", flag]));
        let read = read_output(&py, &out);
        assert_eq!(
            read["chunk_compression"],
            serde_json::json!([expect]),
            "{flag}"
        );
        let clouds = read["topics"]["/depthfill/points"]["stamps"]
            .as_array()
            .unwrap();
        assert_eq!(clouds.len(), 3, "{flag}: one cloud per frame");
    }
}

/// `--mask-grow N` grows every obstacle mask by N px before anything is filled: the ring it
/// adds was measured and is now generated, and the rest of the frame is as it was.
#[test]
fn mask_grow_turns_a_ring_of_measured_pixels_around_each_obstacle_into_filled_ones() {
    let dir = tempfile::tempdir().unwrap();
    let log = small_street(dir.path(), 3);
    let sources = |grow: &str| -> (u64, u64) {
        let summary = dir.path().join(format!("grow{grow}.json"));
        run_ok(
            row_fill_run(&log, &dir.path().join(format!("grow{grow}.mcap")))
                .args(["--no-rerun", "--fusion-window", "0", "--mask-grow", grow])
                .arg("--summary-json")
                .arg(&summary),
        );
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
        let n = |k: &str| s["sources"][k].as_u64().unwrap();
        (n("measured"), n("generated"))
    };
    let (measured0, generated0) = sources("0");
    let (measured2, generated2) = sources("2");
    assert!(generated0 > 0, "the street has obstacles to fill");
    assert!(
        generated2 > generated0 && measured2 < measured0,
        "grown by 2 px: {measured2} measured, {generated2} generated; \
         as recorded: {measured0}, {generated0}"
    );
    // Every pixel that stops being measured is filled instead (plus unmeasured ones the ring
    // takes in).
    assert!(generated2 - generated0 >= measured0 - measured2);
    let refused = bin()
        .arg("run")
        .arg(&log)
        .args(["--mask-grow", "65", "--no-rerun"])
        .output()
        .unwrap();
    assert!(!refused.status.success(), "a grow beyond 64 px is refused");
}
