//! Fine-tuning on a user's own logs (`train --from-log --init`) and its evaluation on frames
//! held out from it (`eval --log --holdout`).

mod common;

use std::path::Path;

use common::*;
use depthfill::inpaint::gan::model_config;
use depthfill::log::ros2::{self, Header, Time};

/// A tiny residual model (width 4, 32 px), one training step from its seed.
fn tiny_model(dir: &Path) -> std::path::PathBuf {
    let out = dir.join("init");
    run_ok(bin().args(["train", "--out"]).arg(&out).args([
        "--prior",
        "--width",
        "4",
        "--size",
        "32",
        "--steps",
        "1",
        "--synth-scenes",
        "1",
        "--synth-width",
        "128",
    ]));
    out.join("latest/generator.safetensors")
}

fn synth_log(dir: &Path, name: &str, extra: &[&str]) -> std::path::PathBuf {
    let log = dir.join(name);
    run_ok(
        bin()
            .args(["synth", "--out"])
            .arg(&log)
            .args(["--frames", "10", "--width", "256", "--height", "128"])
            .args(extra),
    );
    log
}

#[test]
fn fine_tuning_starts_from_the_given_model_and_validates_on_held_out_frames() {
    let dir = tempfile::tempdir().unwrap();
    let init = tiny_model(dir.path());
    let log = synth_log(dir.path(), "drive.mcap", &[]);
    let out = dir.path().join("tuned");
    run_ok(
        bin()
            .args(["train", "--out"])
            .arg(&out)
            .arg("--init")
            .arg(&init)
            .args([
                "--steps",
                "2",
                "--checkpoint-every",
                "2",
                "--holdout",
                "5",
                // --width and --size are the init model's, whatever is asked.
                "--width",
                "16",
                "--from-log",
            ])
            .arg(&log),
    );
    let tuned = out.join("latest/generator.safetensors");
    let (cfg, step) = model_config(&tuned).unwrap();
    assert_eq!(
        cfg,
        model_config(&init).unwrap().0,
        "the init model's configuration"
    );
    assert_eq!(step, 2);
    assert_ne!(
        std::fs::read(&tuned).unwrap(),
        std::fs::read(&init).unwrap(),
        "training moved the weights"
    );
    let csv = std::fs::read_to_string(out.join("losses.csv")).unwrap();
    let last = csv.lines().last().unwrap();
    let val: f64 = last.split(',').nth(9).unwrap().parse().unwrap();
    assert!(
        val.is_finite() && val > 0.0,
        "validation MAE on held-out frames: {last}"
    );

    // The held-out frames evaluate both models, the measurement as truth.
    let eval_dir = dir.path().join("eval");
    run_ok(
        bin()
            .args(["eval", "--synth-scenes", "0", "--holdout", "5", "--out"])
            .arg(&eval_dir)
            .arg("--log")
            .arg(&log)
            .arg("--methods")
            .arg(format!(
                "gan:{},gan:{},classical:harmonic",
                init.display(),
                tuned.display()
            )),
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(eval_dir.join("results.json")).unwrap())
            .unwrap();
    let text = r.to_string();
    assert!(
        text.contains("drive.mcap (every 5th frame, 2 frames"),
        "{text}"
    );
}

/// A disparity log whose every pixel is invalid.
fn empty_log(path: &Path) {
    let mut w = depthfill::log::Ros2Writer::create(path, "test").unwrap();
    let ch = w.channel(ros2::DISPARITY_NAME, "/disparity").unwrap();
    let data = vec![0u8; 64 * 32 * 4];
    for k in 0..4u64 {
        let stamp = 1_000_000_000 + k * 100_000_000;
        let header = Header {
            stamp: Time::from_nanos(stamp),
            frame_id: "cam".into(),
        };
        let image = ros2::Image {
            header,
            height: 32,
            width: 64,
            encoding: "32FC1".into(),
            is_bigendian: 0,
            step: 64 * 4,
            data: &data,
        };
        let m = ros2::DisparityImage::new(image, 400.0, 0.3, 64.0);
        w.write(ch, stamp, &ros2::encode(&m)).unwrap();
    }
    w.finish().unwrap();
}

/// One training step on `log` with `args`, which must fail: its standard error.
fn train_fails(dir: &Path, args: &[&str], log: &Path) -> String {
    let out = bin()
        .args(["train", "--out"])
        .arg(dir.join("t"))
        .args(args)
        .args(["--steps", "1", "--from-log"])
        .arg(log)
        .output()
        .unwrap();
    assert!(
        !out.status.success(),
        "training on {} succeeded",
        log.display()
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn a_log_without_measured_pixels_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("blank.mcap");
    empty_log(&log);
    let err = train_fails(dir.path(), &["--width", "4", "--size", "32"], &log);
    assert!(
        err.contains("blank.mcap")
            && err.contains("no frame to learn from")
            && err.contains("4 frames read"),
        "{err}"
    );
}

#[test]
fn an_init_file_that_is_not_a_model_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"not weights").unwrap();
    let log = synth_log(dir.path(), "drive.mcap", &[]);
    let err = train_fails(dir.path(), &["--init", junk.to_str().unwrap()], &log);
    assert!(
        err.contains("junk.safetensors") && err.contains("not a safetensors file"),
        "{err}"
    );
}
