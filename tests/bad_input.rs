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
    disparity_sized(stamp, W, H, encoding, values, step)
}

fn disparity_sized(stamp: u64, w: u32, h: u32, encoding: &str, values: &[f32], step: u32) -> Msg {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let image = ros2::Image {
        header: header(stamp),
        height: h,
        width: w,
        encoding: encoding.into(),
        is_bigendian: 0,
        step,
        data: &data,
    };
    let m = ros2::DisparityImage::new(image, 400.0, 0.3, 64.0);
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
    mask_with(stamp, w, h, data)
}

fn mask_with(stamp: u64, w: u32, h: u32, data: Vec<u8>) -> Msg {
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
        "\"rgb8\" is not a disparity encoding",
        "step 64 is smaller than width 32",
        "data length 400 does not match",
        "mask is 16×24, disparity is 32×24",
        "topic /disparity, stamp 2000 ns",
        "3 written",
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
            err.contains("log ended early") || err.contains("0 written"),
            "cut at {frac}: {err}"
        );
        // Whatever was processed is in a valid output; a run that processed nothing keeps
        // its file as `.partial` and puts nothing in place.
        let written = if code == Some(3) {
            assert!(!out.exists(), "cut at {frac}: {err}");
            depthfill::output::partial_name(&out)
        } else {
            out
        };
        assert!(depthfill::log::LogReader::open(&written)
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

/// Interrupts a run with `signal` mid-log and checks the output MCAP is complete.
#[cfg(unix)]
fn interrupt_with(signal: &str) {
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
        .args([signal, &pid])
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
    // The independent reader decodes every message of it.
    if let Some(py) = python() {
        let read = read_output(&py, &out);
        let points = read["topics"]["/depthfill/points"]["points"]
            .as_array()
            .unwrap()
            .len() as u64;
        assert_eq!(points, clouds, "{signal}");
    }
}

#[cfg(unix)]
#[test]
fn an_interrupted_run_still_finalizes_its_output_log() {
    interrupt_with("-INT");
}

#[cfg(unix)]
#[test]
fn a_terminated_run_still_finalizes_its_output_log() {
    interrupt_with("-TERM");
}

/// Byte offsets where `needle` occurs in `hay`.
fn find_all(hay: &[u8], needle: &[u8]) -> Vec<usize> {
    hay.windows(needle.len())
        .enumerate()
        .filter(|(_, w)| *w == needle)
        .map(|(i, _)| i)
        .collect()
}

/// A ROS 2 log from the Python writer with one small chunk per frame or so.
fn chunked_log(py: &Path, path: &Path, compression: &str) -> usize {
    let made = json(&run_ok(
        std::process::Command::new(py)
            .arg(root().join("tests/python/make_logs.py"))
            .args(["ros2", path.to_str().unwrap(), "--frames", "8"])
            .args(["--chunk-size", "4096", "--compression", compression]),
    ));
    made["stamps"].as_array().unwrap().len()
}

/// Frames written, from the run report's "frames: R read, W written (...)" line.
fn processed(err: &str) -> u64 {
    let line = err.lines().find(|l| l.starts_with("frames: ")).unwrap();
    let (_, rest) = line.split_once(" read, ").unwrap();
    rest.split(' ').next().unwrap().parse().unwrap()
}

#[test]
fn a_chunk_with_a_crc_mismatch_is_skipped_and_the_chunks_after_it_are_read() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("crc.mcap");
    let frames = chunked_log(&py, &input, "none");
    let mut bytes = std::fs::read(&input).unwrap();
    // Uncompressed chunks hold the images verbatim: flip one disparity byte of frame 4.
    let at = find_all(&bytes, b"32FC1")[4] + 64;
    bytes[at] ^= 0x55;
    std::fs::write(&input, &bytes).unwrap();
    let out = dir.path().join("out.mcap");
    let (code, err) = run(&input, &["--out", out.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("crc.mcap")
            && err.contains("chunk at byte")
            && err.contains("Chunk CRC failed"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    // Only the damaged chunk's frame is lost; frames after it are processed.
    assert_eq!(processed(&err), frames as u64 - 1, "{err}");
    assert!(depthfill::log::LogReader::open(&out)
        .unwrap()
        .channels()
        .is_some());
}

#[test]
fn a_chunk_with_an_unknown_compression_is_skipped_with_its_name() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("lzx.mcap");
    let frames = chunked_log(&py, &input, "lz4");
    let mut bytes = std::fs::read(&input).unwrap();
    // Chunk records name their compression as a length-prefixed string (so do the chunk
    // indexes in the summary, after them); damage the third chunk.
    let chunks = find_all(&bytes, b"\x03\x00\x00\x00lz4");
    assert!(chunks.len() >= 2 * frames, "{} chunks", chunks.len());
    let at = chunks[2] + 6;
    bytes[at] = b'x';
    std::fs::write(&input, &bytes).unwrap();
    let (code, err) = run(&input, &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("lzx.mcap") && err.contains("Unsupported compression format `lzx`"),
        "{err}"
    );
    assert!(processed(&err) >= frames as u64 - 2, "{err}");
}

#[test]
fn degenerate_sizes_and_masks_are_processed_or_refused_before_allocating() {
    let dir = tempfile::tempdir().unwrap();
    let plane: Vec<f32> = (0..W * H).map(|i| 10.0 + (i % W) as f32 * 0.1).collect();
    let mut msgs = vec![
        // 1×1 frame: processed (nothing to mesh).
        disparity_sized(1_000, 1, 1, "32FC1", &[12.0], 4),
        mask_with(1_000, 1, 1, vec![0]),
    ];
    // A 20000×20000 header with a few bytes of data: refused by its size, not by allocating.
    msgs.push(disparity_sized(
        2_000, 20_000, 20_000, "32FC1", &[1.0; 4], 80_000,
    ));
    msgs.push(mask_with(2_000, 1, 1, vec![0]));
    // Empty mask: passed through unchanged.
    msgs.push(disparity(3_000, "32FC1", &plane, W * 4));
    msgs.push(mask_with(3_000, W, H, vec![0; (W * H) as usize]));
    // Mask over the whole image: nothing to fill from; the frame is still written.
    msgs.push(disparity(4_000, "32FC1", &plane, W * 4));
    msgs.push(mask_with(4_000, W, H, vec![255; (W * H) as usize]));
    let input = dir.path().join("degenerate.mcap");
    write_log(&input, &msgs);
    let out = dir.path().join("out.mcap");
    let (code, err) = run(&input, &["--out", out.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        err.contains("20000×20000 exceeds the limit") && err.contains("stamp 2000 ns"),
        "{err}"
    );
    assert_eq!(processed(&err), 3, "{err}");
}

#[test]
fn a_topic_flag_naming_a_topic_of_another_type_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("ok.mcap");
    write_log(&input, &good(1_000));
    // /disparity holds stereo_msgs/DisparityImage, not a mask image.
    let (code, err) = run(&input, &["--mask-topic", "/disparity"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains(
            "--mask-topic /disparity carries stereo_msgs/msg/DisparityImage, not a mask image"
        ),
        "{err}"
    );
}
