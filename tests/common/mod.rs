//! Helpers for the end-to-end tests: the built binary, the independent Python tools
//! (`mcap`, `mcap-ros2-support`, `mcap-protobuf-support`, `plyfile`, `rerun-sdk`) and the shared
//! real data.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_depthfill"))
}

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The Python interpreter with the test packages: `$DEPTHFILL_PYTHON`, else `python3`.
/// Returns None (the caller skips, saying why) when the packages are missing outside CI; in
/// CI (`CI` set) a missing package is a failure, since `.ci/run` installs them.
pub fn python() -> Option<PathBuf> {
    let py = std::env::var_os("DEPTHFILL_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("python3"));
    let ok = Command::new(&py)
        .args([
            "-c",
            "import mcap, mcap_ros2, mcap_protobuf, foxglove_schemas_protobuf, plyfile, numpy, cv2",
        ])
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    if ok {
        return Some(py);
    }
    if std::env::var_os("CI").is_some() {
        panic!(
            "{}: the Python test packages are missing (set DEPTHFILL_PYTHON; .ci/run installs them)",
            py.display()
        );
    }
    eprintln!(
        "SKIPPED: {} lacks mcap / mcap-ros2-support / mcap-protobuf-support / plyfile / numpy / \
         opencv-python-headless; set DEPTHFILL_PYTHON",
        py.display()
    );
    None
}

/// `rerun` CLI of the rerun-sdk wheel next to the Python interpreter.
pub fn rerun_cli(py: &Path) -> PathBuf {
    let dir = py.parent().unwrap_or(Path::new(""));
    let cand = dir.join("rerun");
    if cand.exists() {
        cand
    } else {
        PathBuf::from("rerun")
    }
}

pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().expect("command runs");
    assert!(
        out.status.success(),
        "{:?} failed ({}):\nstdout: {}\nstderr: {}",
        cmd,
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// What the independent Python reader (`tests/python/read_output.py`) decodes of an output
/// MCAP: per topic, stamps, point counts, filled flags, depths, and the camera's P.
pub fn read_output(py: &Path, mcap: &Path) -> serde_json::Value {
    json(&run_ok(
        Command::new(py)
            .arg(root().join("tests/python/read_output.py"))
            .arg(mcap),
    ))
}

pub fn json(out: &Output) -> serde_json::Value {
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

/// A folder of `../shared/data` holding `file`, or None (with a message) where it is absent.
fn shared(folder: &str, file: &str) -> Option<PathBuf> {
    let p = root().join("../shared/data").join(folder);
    if p.join(file).exists() {
        Some(p)
    } else {
        eprintln!("SKIPPED: {} is absent", p.display());
        None
    }
}

/// The real Middlebury scene, or None (with a message) where ../shared is absent.
pub fn middlebury() -> Option<PathBuf> {
    shared("middlebury2014-motorcycle-quarter", "disp0.pfm")
}

/// The real KITTI frame, or None (with a message) where ../shared is absent.
pub fn kitti() -> Option<PathBuf> {
    shared("kitti2015-000005", "gt_disp.png")
}
