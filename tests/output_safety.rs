//! Outputs never touch the input or each other, a failed run leaves earlier files as they
//! were, no run hangs, and bad paths or options are refused before any work, with exit 1 and
//! a message naming the path.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use common::*;

/// A small synth street log (64×32, `frames` frames).
fn street(dir: &Path, frames: usize) -> PathBuf {
    let p = dir.join("street.mcap");
    run_ok(bin().args(["synth", "--out"]).arg(&p).args([
        "--frames",
        &frames.to_string(),
        "--width",
        "64",
        "--height",
        "32",
        "--split",
        "test",
    ]));
    p
}

fn run_cmd(input: &Path) -> Command {
    let mut c = bin();
    c.arg("run")
        .arg(input)
        .args(["--inpainter", "classical:row", "--no-progress"]);
    c
}

fn outcome(out: &Output) -> (Option<i32>, String) {
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Runs with a deadline: a run that hangs fails the test instead of the test hanging.
fn run_within(cmd: &mut Command, limit: Duration) -> (Option<i32>, String) {
    let mut child = cmd
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t = Instant::now();
    loop {
        if let Some(_status) = child.try_wait().unwrap() {
            return outcome(&child.wait_with_output().unwrap());
        }
        if t.elapsed() > limit {
            child.kill().unwrap();
            let (_, err) = outcome(&child.wait_with_output().unwrap());
            panic!("the run did not end within {limit:?}:\n{err}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn an_output_that_is_the_input_directly_or_through_a_link_is_refused_and_the_input_is_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let input = street(dir.path(), 3);
    let before = std::fs::read(&input).unwrap();
    let link = dir.path().join("link.mcap");
    std::os::unix::fs::symlink(&input, &link).unwrap();
    let hard = dir.path().join("hard.mcap");
    std::fs::hard_link(&input, &hard).unwrap();
    for (flag, path) in [
        ("--out", &input),
        ("--out", &link),
        ("--out", &hard),
        ("--rrd", &input),
        ("--summary-json", &link),
    ] {
        let (code, err) = outcome(&run_cmd(&input).arg(flag).arg(path).output().unwrap());
        assert_eq!(code, Some(1), "{flag} {}: {err}", path.display());
        assert!(
            err.contains(&format!("{flag} {}", path.display()))
                && err.contains("is the same file as the input"),
            "{err}"
        );
        assert_eq!(
            std::fs::read(&input).unwrap(),
            before,
            "{flag} {}",
            path.display()
        );
    }
    // Two outputs on one file: refused before either is written.
    let x = dir.path().join("x");
    let (code, err) = outcome(
        &run_cmd(&input)
            .arg("--rrd")
            .arg(&x)
            .arg("--out")
            .arg(&x)
            .output()
            .unwrap(),
    );
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("--out") && err.contains("--rrd"), "{err}");
    assert!(!x.exists());
}

#[test]
fn a_successful_run_replaces_earlier_outputs_and_no_clobber_refuses_instead() {
    let dir = tempfile::tempdir().unwrap();
    let input = street(dir.path(), 2);
    let out = dir.path().join("out.mcap");
    std::fs::write(&out, b"an earlier output").unwrap();
    let (code, err) = outcome(
        &run_cmd(&input)
            .args(["--no-rerun", "--no-clobber", "--out"])
            .arg(&out)
            .output()
            .unwrap(),
    );
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("out.mcap: exists (--no-clobber)"), "{err}");
    assert_eq!(std::fs::read(&out).unwrap(), b"an earlier output");

    let (code, err) = outcome(
        &run_cmd(&input)
            .args(["--no-rerun", "--out"])
            .arg(&out)
            .output()
            .unwrap(),
    );
    assert_eq!(code, Some(0), "{err}");
    let reader = depthfill::log::LogReader::open(&out).unwrap();
    assert!(reader.channels().is_some());
    // Only the final names remain: no temporary files beside them.
    assert_eq!(files_in(dir.path()), ["out.mcap", "street.mcap"]);
    let mode =
        std::os::unix::fs::PermissionsExt::mode(&std::fs::metadata(&out).unwrap().permissions());
    assert_ne!(
        mode & 0o044,
        0,
        "outputs are readable like any created file: {mode:o}"
    );
}

#[test]
fn an_unwritable_output_fails_before_any_work_and_leaves_the_other_outputs_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let input = street(dir.path(), 2);
    let out = dir.path().join("out.mcap");
    let rrd = dir.path().join("out.rrd");
    std::fs::write(&out, b"earlier log").unwrap();
    std::fs::write(&rrd, b"earlier recording").unwrap();
    for (flag, bad) in [
        ("--summary-json", "/nonexistent-dir/summary.json"),
        ("--ply-dir", "/proc/version/ply"),
    ] {
        let (code, err) = outcome(
            &run_cmd(&input)
                .arg("--out")
                .arg(&out)
                .arg("--rrd")
                .arg(&rrd)
                .args([flag, bad])
                .output()
                .unwrap(),
        );
        assert_eq!(code, Some(1), "{flag}: {err}");
        assert!(err.contains(bad), "{flag}: {err}");
        assert!(!err.contains("frames:"), "refused before processing: {err}");
        assert_eq!(std::fs::read(&out).unwrap(), b"earlier log");
        assert_eq!(std::fs::read(&rrd).unwrap(), b"earlier recording");
    }
    assert_eq!(files_in(dir.path()), ["out.mcap", "out.rrd", "street.mcap"]);
}

/// A 256 KiB tmpfs, or None (the test says it skips) where this process cannot mount one.
struct SmallDisk(tempfile::TempDir);

impl SmallDisk {
    fn mount() -> Option<Self> {
        let d = tempfile::tempdir().unwrap();
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", "size=256k", "tmpfs"])
            .arg(d.path())
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if ok {
            Some(SmallDisk(d))
        } else {
            eprintln!(
                "SKIPPED: cannot mount a small tmpfs here (needs root); disk-full cases not run"
            );
            None
        }
    }
    fn path(&self) -> &Path {
        self.0.path()
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(self.0.path()).status();
    }
}

#[test]
fn a_full_disk_stops_the_run_at_once_names_the_file_and_keeps_the_other_outputs_as_partial() {
    let Some(disk) = SmallDisk::mount() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let input = street(dir.path(), 20);
    for full in ["--rrd", "--out"] {
        let on_disk = disk
            .path()
            .join(if full == "--rrd" { "r.rrd" } else { "o.mcap" });
        std::fs::write(&on_disk, b"earlier").unwrap();
        let other_flag = if full == "--rrd" { "--out" } else { "--rrd" };
        let other = dir
            .path()
            .join(if full == "--rrd" { "o.mcap" } else { "r.rrd" });
        std::fs::write(&other, b"earlier").unwrap();
        let (code, err) = run_within(
            run_cmd(&input)
                .arg(full)
                .arg(&on_disk)
                .arg(other_flag)
                .arg(&other),
            Duration::from_secs(60),
        );
        assert_eq!(code, Some(1), "{full}: {err}");
        assert!(
            err.contains("No space left on device") && err.contains(&on_disk.display().to_string()),
            "{full}: {err}"
        );
        // Earlier files are as they were; the run's other output is a valid `.partial`.
        assert_eq!(std::fs::read(&on_disk).unwrap(), b"earlier");
        assert_eq!(std::fs::read(&other).unwrap(), b"earlier");
        let partial = depthfill::output::partial_name(&other);
        assert!(err.contains(&partial.display().to_string()), "{err}");
        if other_flag == "--out" {
            assert!(depthfill::log::LogReader::open(&partial)
                .unwrap()
                .channels()
                .is_some());
        } else if let Some(py) = python() {
            let v = Command::new(rerun_cli(&py))
                .args(["rrd", "verify"])
                .arg(&partial)
                .output()
                .unwrap();
            assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stderr));
        }
        std::fs::remove_file(&partial).unwrap();
        assert_eq!(
            files_in(disk.path()),
            [on_disk.file_name().unwrap().to_string_lossy()]
        );
        std::fs::remove_file(&on_disk).unwrap();
    }
}

#[test]
fn inputs_that_are_not_regular_files_or_are_empty_are_refused_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("pipe.mcap");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let empty = dir.path().join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    for (input, says) in [
        (fifo.as_path(), "not a regular file (a FIFO)"),
        (dir.path(), "not a regular file (a folder)"),
        (Path::new("/dev/null"), "not a regular file (a device)"),
        (empty.as_path(), "the file is empty"),
    ] {
        let (code, err) = run_within(run_cmd(input).arg("--no-rerun"), Duration::from_secs(20));
        assert_eq!(code, Some(1), "{}: {err}", input.display());
        assert!(err.contains(says), "{}: {err}", input.display());
    }
}

#[test]
fn options_without_meaning_are_refused_when_parsed() {
    let dir = tempfile::tempdir().unwrap();
    let input = street(dir.path(), 1);
    for (args, says) in [
        (&["--max-depth", "NaN"][..], "finite depth > 0"),
        (&["--max-depth", "0"], "finite depth > 0"),
        (&["--max-depth=-3"], "finite depth > 0"),
        (&["--max-frames", "0"], "--max-frames"),
        (&["--out-prefix", "/a b"], "not a ROS 2 name token"),
        (&["--stamp-tolerance=-1ms"], "non-negative"),
    ] {
        let (code, err) = outcome(
            &run_cmd(&input)
                .arg("--no-rerun")
                .args(args)
                .output()
                .unwrap(),
        );
        assert_eq!(code, Some(1), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(
            !err.contains("frames:"),
            "{args:?}: refused before processing: {err}"
        );
    }
}

#[test]
fn the_output_prefix_is_normalised_to_a_ros2_name() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = street(dir.path(), 1);
    let out = dir.path().join("out.mcap");
    run_ok(
        run_cmd(&input)
            .args(["--no-rerun", "--out-prefix", "x//y/", "--out"])
            .arg(&out),
    );
    let read = read_output(&py, &out);
    let mut topics: Vec<&String> = read["topics"].as_object().unwrap().keys().collect();
    topics.sort();
    assert_eq!(
        topics,
        [
            "/tf",
            "/x/y/camera_info",
            "/x/y/disparity",
            "/x/y/points",
            "/x/y/provenance"
        ]
    );
}

#[test]
fn messages_carry_no_colour_codes_when_stderr_is_not_a_terminal() {
    let dir = tempfile::tempdir().unwrap();
    let input = street(dir.path(), 1);
    let (_, err) = outcome(&run_cmd(&input).arg("--no-rerun").output().unwrap());
    assert!(err.contains("INFO"), "{err}");
    assert!(!err.contains('\u{1b}'), "{err:?}");
}

#[test]
fn ply_files_are_numbered_by_frame_so_duplicate_stamps_keep_every_frame() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("dup.mcap");
    run_ok(
        Command::new(&py)
            .arg(root().join("tests/python/make_hostile_logs.py"))
            .args([
                "duplicate-stamps",
                input.to_str().unwrap(),
                "--frames",
                "10",
            ]),
    );
    let ply = dir.path().join("ply");
    let (code, err) = outcome(
        &run_cmd(&input)
            .args(["--no-rerun", "--mesh", "none", "--ply-dir"])
            .arg(&ply)
            .output()
            .unwrap(),
    );
    assert_eq!(code, Some(0), "{err}");
    let clouds: Vec<String> = files_in(&ply)
        .into_iter()
        .filter(|f| f.starts_with("cloud_"))
        .collect();
    assert_eq!(clouds.len(), 10, "{clouds:?}");
    assert!(
        err.contains("5 frames repeat an earlier frame's stamp"),
        "{err}"
    );
    // The folder holds the clouds and nothing of the run's own (no lock, no staging folder).
    assert_eq!(files_in(&ply).len(), 10, "{:?}", files_in(&ply));
}

#[test]
fn a_ply_folder_in_use_by_another_run_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let input = street(dir.path(), 1);
    let ply = dir.path().join("ply");
    std::fs::create_dir(&ply).unwrap();
    // This test process stands for the other run holding the folder.
    std::fs::write(
        ply.join(depthfill::output::LOCK_NAME),
        std::process::id().to_string(),
    )
    .unwrap();
    let (code, err) = outcome(
        &run_cmd(&input)
            .arg("--no-rerun")
            .arg("--ply-dir")
            .arg(&ply)
            .output()
            .unwrap(),
    );
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("in use by another depthfill run")
            && err.contains(&format!("pid {}", std::process::id())),
        "{err}"
    );
    assert_eq!(files_in(&ply), [depthfill::output::LOCK_NAME]);
}
