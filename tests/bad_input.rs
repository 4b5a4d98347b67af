//! Bad logs never crash the run: each case ends with a clear message naming what is wrong, a
//! documented exit status, and valid outputs for whatever could be processed.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::*;
use depthfill::log::ros2::{self, Header, Time};

struct Msg {
    topic: &'static str,
    schema: &'static str,
    data: Vec<u8>,
    stamp: u64,
}

fn write_log(path: &Path, msgs: &[Msg]) {
    let mut w = depthfill::log::Ros2Writer::create(path, "test").unwrap();
    let mut channels = BTreeMap::new();
    for m in msgs {
        let id = *channels
            .entry(m.topic)
            .or_insert_with(|| w.channel(m.schema, m.topic).unwrap());
        w.write(id, m.stamp, &m.data).unwrap();
    }
    w.finish().unwrap();
}

const W: u32 = 32;
const H: u32 = 24;

fn header(stamp: u64) -> Header {
    Header {
        stamp: Time::from_nanos(stamp),
        frame_id: "cam".into(),
    }
}

fn disparity(stamp: u64, encoding: &str, values: &[f32], step: u32) -> Msg {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let image = ros2::Image {
        header: header(stamp),
        height: H,
        width: W,
        encoding: encoding.into(),
        is_bigendian: 0,
        step,
        data: &data,
    };
    let m = ros2::DisparityImage {
        header: header(stamp),
        image,
        f: 400.0,
        t: 0.3,
        valid_window: ros2::RegionOfInterest::default(),
        min_disparity: 0.0,
        max_disparity: 64.0,
        delta_d: 0.1,
    };
    Msg {
        topic: "/disparity",
        schema: ros2::DISPARITY_NAME,
        data: ros2::encode(&m),
        stamp,
    }
}

fn mask(stamp: u64, w: u32, h: u32) -> Msg {
    let data: Vec<u8> = (0..w * h)
        .map(|i| {
            if (i % w) > w / 3 && (i % w) < w / 2 {
                255
            } else {
                0
            }
        })
        .collect();
    let image = ros2::Image {
        header: header(stamp),
        height: h,
        width: w,
        encoding: "mono8".into(),
        is_bigendian: 0,
        step: w,
        data: &data,
    };
    Msg {
        topic: "/obstacle_mask",
        schema: ros2::IMAGE_NAME,
        data: ros2::encode(&image),
        stamp,
    }
}

fn good(stamp: u64) -> Vec<Msg> {
    let values: Vec<f32> = (0..W * H).map(|i| 10.0 + (i % W) as f32 * 0.1).collect();
    vec![disparity(stamp, "32FC1", &values, W * 4), mask(stamp, W, H)]
}

fn run(input: &Path, extra: &[&str]) -> (Option<i32>, String) {
    let out = bin()
        .arg("run")
        .arg(input)
        .args([
            "--inpainter",
            "classical:harmonic",
            "--no-rerun",
            "--no-progress",
        ])
        .args(extra)
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn bad_frames_are_skipped_with_topic_stamp_and_reason_and_the_rest_is_processed() {
    let dir = tempfile::tempdir().unwrap();
    let values: Vec<f32> = (0..W * H).map(|_| 12.0).collect();
    let mut msgs = good(1_000);
    msgs.push(disparity(2_000, "rgb8", &values, W * 4)); // unsupported encoding
    msgs.push(mask(2_000, W, H));
    msgs.push(disparity(3_000, "32FC1", &values, W * 2)); // step too small
    msgs.push(mask(3_000, W, H));
    msgs.push(disparity(4_000, "32FC1", &values[..100], W * 4)); // data length mismatch
    msgs.push(mask(4_000, W, H));
    let nan: Vec<f32> = (0..W * H)
        .map(|i| {
            if i % 3 == 0 {
                f32::NAN
            } else if i % 3 == 1 {
                -5.0
            } else {
                f32::INFINITY
            }
        })
        .collect();
    msgs.extend(vec![
        disparity(5_000, "32FC1", &nan, W * 4),
        mask(5_000, W, H),
    ]); // all invalid: processed
    msgs.extend(vec![
        disparity(6_000, "32FC1", &values, W * 4),
        mask(6_000, W / 2, H),
    ]); // mask size ≠ disparity
    msgs.extend(good(7_000));
    let input = dir.path().join("bad.mcap");
    write_log(&input, &msgs);
    let out = dir.path().join("out.mcap");
    let (code, err) = run(&input, &["--out", out.to_str().unwrap()]);
    assert_eq!(code, Some(2), "partial success: {err}");
    for needle in [
        "unsupported image encoding \"rgb8\"",
        "step 64 is smaller than width 32",
        "data length 400 does not match",
        "mask is 16×24, disparity is 32×24",
        "topic /disparity, stamp 2000 ns",
        "3 processed",
    ] {
        assert!(err.contains(needle), "missing {needle:?} in:\n{err}");
    }
    // The output is a complete MCAP with the processed frames.
    let reader = depthfill::log::LogReader::open(&out).unwrap();
    let counts: u64 = reader
        .channels()
        .unwrap()
        .iter()
        .filter(|c| c.topic == "/depthfill/points")
        .filter_map(|c| c.message_count)
        .sum();
    assert_eq!(counts, 3);
}

#[test]
fn a_truncated_log_is_read_up_to_the_damage() {
    let dir = tempfile::tempdir().unwrap();
    let mut msgs = Vec::new();
    for i in 0..20 {
        msgs.extend(good(1_000 + i * 100));
    }
    let full = dir.path().join("full.mcap");
    write_log(&full, &msgs);
    let bytes = std::fs::read(&full).unwrap();
    for frac in [0.2f64, 0.5, 0.9, 0.999] {
        let cut = dir.path().join(format!("cut{frac}.mcap"));
        std::fs::write(&cut, &bytes[..(bytes.len() as f64 * frac) as usize]).unwrap();
        let out = dir.path().join(format!("out{frac}.mcap"));
        let (code, err) = run(&cut, &["--out", out.to_str().unwrap()]);
        assert!(
            code == Some(2) || code == Some(3),
            "cut at {frac}: exit {code:?}\n{err}"
        );
        assert!(!err.contains("panicked"), "{err}");
        assert!(
            err.contains("log ended early") || err.contains("0 processed"),
            "cut at {frac}: {err}"
        );
        // Whatever was processed is in a valid output.
        assert!(depthfill::log::LogReader::open(&out)
            .unwrap()
            .channels()
            .is_some());
    }
}

#[test]
fn unreadable_inputs_and_unwritable_outputs_fail_with_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"this is not an mcap file at all").unwrap();
    let (code, err) = run(&junk, &[]);
    assert!(code == Some(1) || code == Some(3), "{code:?} {err}");
    assert!(err.contains("junk.mcap"), "{err}");

    let input = dir.path().join("ok.mcap");
    write_log(&input, &good(1_000));
    let (code, err) = run(&input, &["--out", "/nonexistent-dir/out.mcap"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("/nonexistent-dir/out.mcap"), "{err}");
}

#[test]
fn zero_baseline_calibration_is_refused_with_the_file_name() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("ok.mcap");
    write_log(&input, &good(1_000));
    let calib = dir.path().join("zero.txt");
    std::fs::write(
        &calib,
        "cam0=[500 0 16; 0 500 12; 0 0 1]\ndoffs=0\nbaseline=0\n",
    )
    .unwrap();
    let (code, err) = run(&input, &["--calib", calib.to_str().unwrap()]);
    assert_eq!(code, Some(1));
    assert!(
        err.contains("zero.txt") && err.contains("baseline must be positive"),
        "{err}"
    );
}

#[test]
fn the_same_log_gives_a_byte_identical_output_log() {
    let dir = tempfile::tempdir().unwrap();
    let mut msgs = Vec::new();
    for i in 0..5 {
        msgs.extend(good(1_000 + i * 100));
    }
    let input = dir.path().join("in.mcap");
    write_log(&input, &msgs);
    let outs: Vec<Vec<u8>> = (0..2)
        .map(|k| {
            let out = dir.path().join(format!("out{k}.mcap"));
            let (code, err) = run(
                &input,
                &["--out", out.to_str().unwrap(), "--mesh", "adaptive"],
            );
            assert_eq!(code, Some(0), "{err}");
            std::fs::read(&out).unwrap()
        })
        .collect();
    assert_eq!(outs[0], outs[1]);
}

#[cfg(unix)]
#[test]
fn an_interrupted_run_still_finalizes_its_output_log() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("long.mcap");
    run_ok(
        bin()
            .args([
                "synth", "--frames", "300", "--width", "320", "--height", "160", "--out",
            ])
            .arg(&input),
    );
    let out = dir.path().join("out.mcap");
    let child = bin()
        .arg("run")
        .arg(&input)
        .args([
            "--inpainter",
            "classical:harmonic",
            "--mesh",
            "adaptive",
            "--no-rerun",
            "--no-progress",
            "--out",
        ])
        .arg(&out)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    // SIGINT, as Ctrl-C in a terminal.
    let pid = child.id().to_string();
    assert!(std::process::Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .unwrap()
        .success());
    let output = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(err.contains("interrupted"), "{err}");
    // A complete MCAP: summary present, with fewer clouds than the log had frames.
    let reader = depthfill::log::LogReader::open(&out).unwrap();
    let chans = reader.channels().expect("the output has a summary section");
    let clouds: u64 = chans
        .iter()
        .filter(|c| c.topic == "/depthfill/points")
        .filter_map(|c| c.message_count)
        .sum();
    assert!(clouds > 0 && clouds < 300, "{clouds} clouds");
}
