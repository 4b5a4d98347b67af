//! Fleet processing as a batch engine sees it: `plan` cuts logs into units from their
//! summaries, `run --manifest` runs one unit idempotently, unit outputs join into what one run
//! writes, object storage (a real S3-compatible server on loopback) is read and written with
//! retries and without partial objects, and Ray runs a fleet through a killed worker.

mod common;

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::*;

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A synth log with varied motion and its exact /tf (30 frames at 10 Hz unless told).
fn synth_log(path: &Path, frames: usize, seed: u64) {
    run_ok(bin().args([
        "synth",
        "--out",
        path.to_str().unwrap(),
        "--frames",
        &frames.to_string(),
        "--width",
        "320",
        "--height",
        "160",
        "--motion",
        "varied",
        "--seed",
        &seed.to_string(),
    ]));
}

fn units(manifest: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(manifest)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn plan(logs: &[&Path], outputs: &Path, manifest: &Path, window_s: &str, run_args: &[&str]) {
    let mut cmd = bin();
    cmd.arg("plan");
    cmd.args(logs);
    cmd.args(["--outputs", outputs.to_str().unwrap(), "--window", window_s]);
    cmd.args(["--out", manifest.to_str().unwrap(), "--"]);
    cmd.args(run_args);
    run_ok(&mut cmd);
}

fn run_unit(manifest: &str, index: usize) -> Output {
    bin()
        .args(["run", "--manifest", manifest, "--index", &index.to_string()])
        .output()
        .unwrap()
}

/// The test's settings for every run: classical filling keeps the units quick; fusion (on by
/// default) is what needs the frames around each unit.
const RUN_ARGS: &[&str] = &["--inpainter", "classical:harmonic", "--mesh", "none"];

fn whole_run(log: &Path, out: &Path) {
    let mut cmd = bin();
    cmd.args([
        "run",
        log.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-rerun",
    ]);
    cmd.args(RUN_ARGS);
    run_ok(&mut cmd);
}

fn compare(py: &Path, whole: &Path, parts: &[PathBuf]) -> serde_json::Value {
    json(&run_ok(
        Command::new(py)
            .arg(root().join("tests/python/compare_mcap.py"))
            .arg(whole)
            .args(parts),
    ))
}

/// Chunk start times of a log, from its summary (read with the mcap crate).
fn chunk_starts(log: &Path) -> Vec<u64> {
    let bytes = std::fs::read(log).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let mut s: Vec<u64> = summary
        .chunk_indexes
        .iter()
        .map(|c| c.message_start_time)
        .collect();
    s.sort_unstable();
    s
}

#[test]
fn a_plan_cuts_at_chunk_boundaries_from_the_summary_alone_and_is_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("drive.mcap");
    synth_log(&log, 30, 3);
    let (m1, m2) = (dir.path().join("u1.jsonl"), dir.path().join("u2.jsonl"));
    let out = dir.path().join("out");
    plan(&[&log], &out, &m1, "0.5", RUN_ARGS);
    plan(&[&log], &out, &m2, "0.5", RUN_ARGS);
    assert_eq!(
        std::fs::read(&m1).unwrap(),
        std::fs::read(&m2).unwrap(),
        "deterministic"
    );
    let us = units(&m1);
    assert!(us.len() >= 4, "{} units", us.len());
    let starts = chunk_starts(&log);
    for (i, u) in us.iter().enumerate() {
        assert_eq!(u["index"], i);
        let (s, e) = (
            u["start_ns"].as_u64().unwrap(),
            u["end_ns"].as_u64().unwrap(),
        );
        assert!(s < e);
        assert!(starts.contains(&s), "unit {i} starts at a chunk boundary");
        if i + 1 < us.len() {
            assert_eq!(
                e,
                us[i + 1]["start_ns"].as_u64().unwrap(),
                "units tile the log"
            );
        }
        let dir_uri = u["outputs"]["dir"].as_str().unwrap();
        assert!(dir_uri.ends_with(&format!("/drive/{s}-{e}")), "{dir_uri}");
        assert!(Path::new(u["input"].as_str().unwrap()).is_absolute());
        assert_eq!(u["args"], serde_json::json!(RUN_ARGS));
        assert_eq!(
            u["input_meta"]["size"],
            std::fs::metadata(&log).unwrap().len()
        );
        assert_eq!(u["settings_hash"].as_str().unwrap().len(), 64);
    }
    // With every chunk's bytes zeroed (the summary intact) the plan is the same: only the
    // summary and its chunk index were read.
    let mut bytes = std::fs::read(&log).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    for c in &summary.chunk_indexes {
        let (a, b) = (
            c.chunk_start_offset as usize,
            (c.chunk_start_offset + c.chunk_length) as usize,
        );
        bytes[a..b].fill(0);
    }
    std::fs::write(&log, &bytes).unwrap();
    let m3 = dir.path().join("u3.jsonl");
    plan(&[&log], &out, &m3, "0.5", RUN_ARGS);
    let ranges = |us: &[serde_json::Value]| -> Vec<(u64, u64)> {
        us.iter()
            .map(|u| {
                (
                    u["start_ns"].as_u64().unwrap(),
                    u["end_ns"].as_u64().unwrap(),
                )
            })
            .collect()
    };
    assert_eq!(ranges(&units(&m3)), ranges(&us));
}

#[test]
fn a_log_without_a_summary_is_one_whole_log_unit_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("cut.mcap");
    synth_log(&log, 10, 4);
    // Cut off mid-write: no summary, no footer.
    let bytes = std::fs::read(&log).unwrap();
    std::fs::write(&log, &bytes[..bytes.len() * 7 / 10]).unwrap();
    let m = dir.path().join("units.jsonl");
    let out = bin()
        .args(["plan", log.to_str().unwrap(), "--outputs"])
        .arg(dir.path().join("out"))
        .arg("--out")
        .arg(&m)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("one whole-log unit"),
        "{}",
        stderr(&out)
    );
    let us = units(&m);
    assert_eq!(us.len(), 1);
    assert_eq!(
        (us[0]["start_ns"].as_u64(), us[0]["end_ns"].as_u64()),
        (Some(0), Some(u64::MAX))
    );
    let r = run_unit(m.to_str().unwrap(), 0);
    assert!(r.status.success(), "{}", stderr(&r));
    let summary: serde_json::Value = serde_json::from_slice(
        &std::fs::read(us[0]["outputs"]["summary"].as_str().unwrap()).unwrap(),
    )
    .unwrap();
    assert_eq!(summary["status"], "ok");
    assert!(summary["run"]["frames_written"].as_u64().unwrap() >= 5);
}

#[test]
fn units_joined_are_message_identical_to_one_run_over_the_log() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("drive.mcap");
    synth_log(&log, 36, 5);
    let m = dir.path().join("units.jsonl");
    plan(&[&log], &dir.path().join("out"), &m, "1", RUN_ARGS);
    let us = units(&m);
    assert!(us.len() >= 3, "{} units", us.len());
    let mut parts = Vec::new();
    for (i, u) in us.iter().enumerate() {
        let r = run_unit(m.to_str().unwrap(), i);
        assert!(r.status.success(), "unit {i}: {}", stderr(&r));
        parts.push(PathBuf::from(u["outputs"]["mcap"].as_str().unwrap()));
        let s: serde_json::Value = serde_json::from_slice(
            &std::fs::read(u["outputs"]["summary"].as_str().unwrap()).unwrap(),
        )
        .unwrap();
        assert_eq!(s["status"], "ok");
        // Poses came from the log's /tf in every unit (its static mount found before the
        // unit's range).
        let f = &s["run"]["fusion"];
        assert_eq!(f["steps_icp"], 0, "unit {i}: {f}");
        assert!(f["fused_px"].as_u64().unwrap() > 0, "unit {i} fused");
    }
    let whole = dir.path().join("whole.mcap");
    whole_run(&log, &whole);
    let c = compare(&py, &whole, &parts);
    assert_eq!(c["equal"], true, "{c}");
    assert_eq!(c["whole"].as_u64().unwrap(), 36 * 5, "{c}");
}

#[test]
fn a_time_range_gets_the_calibration_published_before_it() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("once.mcap");
    // CameraInfo with the first frame only; small chunks, so the range starts chunks later.
    run_ok(
        Command::new(&py)
            .arg(root().join("tests/python/make_logs.py"))
            .args([
                "ros2",
                log.to_str().unwrap(),
                "--frames",
                "20",
                "--chunk-size",
                "20000",
            ])
            .arg("--camera-info-once"),
    );
    let out = dir.path().join("range.mcap");
    let r = bin()
        .args([
            "run",
            log.to_str().unwrap(),
            "--start",
            "1.0s",
            "--end",
            "1.5s",
        ])
        .arg("--out")
        .arg(&out)
        .args(["--no-rerun", "--inpainter", "classical:harmonic"])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", stderr(&r));
    let read = read_output(&py, &out);
    let stamps: Vec<u64> = read["topics"]["/depthfill/points"]["stamps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let start = 1_700_000_000u64 * 1_000_000_000;
    let expected: Vec<u64> = (10..15).map(|i| start + i * 100_000_000).collect();
    assert_eq!(
        stamps, expected,
        "frames 10..15: half-open, seconds from the log start"
    );
    // In ns, the same range.
    let out2 = dir.path().join("range_ns.mcap");
    let r = bin()
        .args(["run", log.to_str().unwrap()])
        .args(["--start", &(start + 1_000_000_000).to_string()])
        .args(["--end", &(start + 1_500_000_000).to_string()])
        .arg("--out")
        .arg(&out2)
        .args(["--no-rerun", "--inpainter", "classical:harmonic"])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", stderr(&r));
    assert_eq!(
        read_output(&py, &out2)["topics"]["/depthfill/points"]["stamps"],
        read["topics"]["/depthfill/points"]["stamps"]
    );
}

#[test]
fn a_complete_unit_is_skipped_and_force_or_a_missing_output_redoes_it() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("drive.mcap");
    synth_log(&log, 12, 6);
    let m = dir.path().join("units.jsonl");
    plan(&[&log], &dir.path().join("out"), &m, "100", RUN_ARGS);
    let u = &units(&m)[0];
    let mcap_out = PathBuf::from(u["outputs"]["mcap"].as_str().unwrap());
    let ms = m.to_str().unwrap();
    assert!(run_unit(ms, 0).status.success());
    let first = std::fs::metadata(&mcap_out).unwrap().modified().unwrap();
    let again = run_unit(ms, 0);
    assert!(again.status.success());
    assert!(
        stderr(&again).contains("complete already"),
        "{}",
        stderr(&again)
    );
    assert_eq!(
        std::fs::metadata(&mcap_out).unwrap().modified().unwrap(),
        first
    );
    std::thread::sleep(Duration::from_millis(20));
    let forced = bin()
        .args(["run", "--manifest", ms, "--index", "0", "--force"])
        .output()
        .unwrap();
    assert!(forced.status.success(), "{}", stderr(&forced));
    assert!(std::fs::metadata(&mcap_out).unwrap().modified().unwrap() > first);
    std::fs::remove_file(&mcap_out).unwrap();
    let redo = run_unit(ms, 0);
    assert!(redo.status.success());
    assert!(!stderr(&redo).contains("complete already"));
    assert!(mcap_out.exists(), "an output gone: the unit is done again");
    // Nothing of the staging is left beside the outputs.
    let stem_dir = mcap_out.parent().unwrap().parent().unwrap();
    let names: Vec<String> = std::fs::read_dir(stem_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
}

#[test]
fn bad_manifests_indexes_credentials_and_changed_inputs_each_have_their_own_exit_status() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("drive.mcap");
    synth_log(&log, 6, 7);
    let m = dir.path().join("units.jsonl");
    plan(&[&log], &dir.path().join("out"), &m, "100", RUN_ARGS);
    let ms = m.to_str().unwrap();
    let code = |o: &Output| o.status.code().unwrap();

    // A line that does not parse: 4, naming the line.
    let bad = dir.path().join("bad.jsonl");
    let good = std::fs::read_to_string(&m).unwrap();
    std::fs::write(&bad, format!("{good}{{\"index\": 1, \"input\": 3}}\n")).unwrap();
    let o = run_unit(bad.to_str().unwrap(), 1);
    assert_eq!(code(&o), 4, "{}", stderr(&o));
    assert!(stderr(&o).contains("line 2"), "{}", stderr(&o));

    // An index out of range, or none at all: 5.
    let o = run_unit(ms, 7);
    assert_eq!(code(&o), 5, "{}", stderr(&o));
    assert!(stderr(&o).contains("out of range"), "{}", stderr(&o));
    let o = bin()
        .args(["run", "--manifest", ms])
        .env_remove("JOB_COMPLETION_INDEX")
        .env_remove("SLURM_ARRAY_TASK_ID")
        .env_remove("AWS_BATCH_JOB_ARRAY_INDEX")
        .output()
        .unwrap();
    assert_eq!(code(&o), 5, "{}", stderr(&o));
    // The engines' index variables are read.
    let o = bin()
        .args(["run", "--manifest", ms])
        .env("SLURM_ARRAY_TASK_ID", "0")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));

    // A URI scheme without credentials: 6, saying which variables to set.
    let mut cmd = bin();
    cmd.args([
        "plan",
        "s3://fleet/logs/",
        "--outputs",
        "s3://fleet/out/",
        "--dry-run",
    ]);
    for (k, _) in std::env::vars() {
        if k.starts_with("AWS_") {
            cmd.env_remove(k);
        }
    }
    let o = cmd.output().unwrap();
    assert_eq!(code(&o), 6, "{}", stderr(&o));
    assert!(
        stderr(&o).contains("no credentials") && stderr(&o).contains("AWS_ACCESS_KEY_ID"),
        "{}",
        stderr(&o)
    );

    // An input changed since planning: 7, and nothing written.
    std::fs::OpenOptions::new()
        .append(true)
        .open(&log)
        .unwrap()
        .write_all(b"more")
        .unwrap();
    // Unit 0 is complete (the run above), yet the input no longer matches the plan.
    let o = run_unit(ms, 0);
    assert_eq!(code(&o), 7, "{}", stderr(&o));
    assert!(
        stderr(&o).contains("changed since planning"),
        "{}",
        stderr(&o)
    );
}

/// An object store under test, with a bucket (container) named `fleet`.
trait Bucket {
    /// The URI scheme depthfill is given (`s3`, `az`); the bucket is `fleet`.
    fn scheme(&self) -> &'static str;
    /// The test's own client (Python), independent of depthfill: its stdout.
    fn tool(&self, args: &[&str]) -> String;
    /// depthfill with this store's credentials.
    fn depthfill(&self) -> Command;

    /// The URI depthfill is given for `key`.
    fn uri(&self, key: &str) -> String {
        format!("{}://fleet/{key}", self.scheme())
    }
    fn put(&self, key: &str, file: &Path) {
        self.tool(&["put", "fleet", key, file.to_str().unwrap()]);
    }
    fn get(&self, key: &str, file: &Path) {
        self.tool(&["get", "fleet", key, file.to_str().unwrap()]);
    }
}

/// Plans the logs under `logs/` into `units.jsonl` in the bucket, runs every unit there, and
/// fetches the manifest and each unit's MCAP: (units, local copies of their outputs).
fn plan_and_run_in(
    b: &dyn Bucket,
    dir: &Path,
    window: &str,
) -> (Vec<serde_json::Value>, Vec<PathBuf>) {
    let manifest_uri = b.uri("units.jsonl");
    let o = b
        .depthfill()
        .args([
            "plan",
            &b.uri("logs/"),
            "--outputs",
            &b.uri("out/"),
            "--window",
            window,
        ])
        .args(["--out", &manifest_uri, "--"])
        .args(RUN_ARGS)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let manifest = dir.join("units.jsonl");
    b.get("units.jsonl", &manifest);
    let us = units(&manifest);
    let mut parts = Vec::new();
    for (i, u) in us.iter().enumerate() {
        let o = b
            .depthfill()
            .args([
                "run",
                "--manifest",
                &manifest_uri,
                "--index",
                &i.to_string(),
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "unit {i}: {}", stderr(&o));
        let key = u["outputs"]["mcap"]
            .as_str()
            .unwrap()
            .strip_prefix(&b.uri(""))
            .unwrap()
            .to_string();
        let local = dir.join(format!("part{i}.mcap"));
        b.get(&key, &local);
        parts.push(local);
    }
    (us, parts)
}

/// The S3 server (moto) behind the fault-injecting proxy, for one test.
struct S3 {
    child: Child,
    endpoint: String,
    direct: String,
    py: PathBuf,
}

impl S3 {
    fn start() -> Option<S3> {
        let py = python()?;
        let ok = Command::new(&py)
            .args(["-c", "import moto, boto3"])
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            if std::env::var_os("CI").is_some() {
                panic!("moto and boto3 are missing (.ci/run installs them)");
            }
            eprintln!("SKIPPED: {} lacks moto[server] / boto3", py.display());
            return None;
        }
        let mut child = Command::new(&py)
            .arg(root().join("tests/python/s3.py"))
            .arg("serve")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let v: serde_json::Value = serde_json::from_str(&line).expect("the server's addresses");
        let s3 = S3 {
            child,
            endpoint: v["endpoint"].as_str().unwrap().into(),
            direct: v["direct"].as_str().unwrap().into(),
            py,
        };
        s3.tool(&["mkbucket", "fleet"]);
        Some(s3)
    }

    fn keys(&self, prefix: &str) -> Vec<String> {
        serde_json::from_str(&self.tool(&["list", "fleet", prefix])).unwrap()
    }
}

impl Bucket for S3 {
    fn scheme(&self) -> &'static str {
        "s3"
    }

    fn tool(&self, args: &[&str]) -> String {
        let o = run_ok(
            Command::new(&self.py)
                .arg(root().join("tests/python/s3.py"))
                .args(args)
                .env("S3_DIRECT", &self.direct)
                .env("S3_PROXY", &self.endpoint),
        );
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    /// depthfill with credentials for the server, through the proxy, with quick retries.
    fn depthfill(&self) -> Command {
        let mut c = bin();
        c.env("AWS_ACCESS_KEY_ID", "test")
            .env("AWS_SECRET_ACCESS_KEY", "test")
            .env("AWS_REGION", "us-east-1")
            .env("AWS_ENDPOINT_URL", &self.endpoint)
            .env("DEPTHFILL_STORE_RETRIES", "2")
            .env("DEPTHFILL_STORE_RETRY_TIMEOUT", "20s");
        c
    }
}

impl Drop for S3 {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn s3_logs_are_planned_run_and_reported_in_place() {
    let Some(s3) = S3::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    for (name, seed) in [("day1/a.mcap", 8), ("day1/b.mcap", 9)] {
        let p = dir.path().join(name.replace('/', "_"));
        synth_log(&p, 16, seed);
        s3.put(&format!("logs/{name}"), &p);
    }
    let (us, parts) = plan_and_run_in(&s3, dir.path(), "1");
    assert!(us.len() >= 4, "{} units", us.len());
    assert!(us[0]["input"]
        .as_str()
        .unwrap()
        .starts_with("s3://fleet/logs/day1/"));
    assert!(us[0]["input_meta"]["etag"].is_string(), "{}", us[0]);
    // Read back with the independent reader: every frame of both logs, once.
    let py = s3.py.clone();
    let frames: usize = parts
        .iter()
        .map(|p| {
            read_output(&py, p)["topics"]["/depthfill/points"]["stamps"]
                .as_array()
                .unwrap()
                .len()
        })
        .sum();
    assert_eq!(frames, 32, "all frames of both logs, once");
    // A log over plain HTTP(S) (the same object, made public, unsigned, from the server).
    s3.tool(&["public", "fleet", "logs/day1/a.mcap"]);
    let http = format!("{}/fleet/logs/day1/a.mcap", s3.direct);
    let local = dir.path().join("from_http.mcap");
    let o = bin()
        .args(["run", &http, "--no-rerun", "--out"])
        .arg(&local)
        .args(RUN_ARGS)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let read = read_output(&py, &local);
    assert_eq!(
        read["topics"]["/depthfill/points"]["stamps"]
            .as_array()
            .unwrap()
            .len(),
        16
    );
    let report = dir.path().join("fleet.json");
    let o = s3
        .depthfill()
        .args(["report", "--manifest", "s3://fleet/units.jsonl", "--json"])
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let n = us.len() as u64;
    assert_eq!(
        (
            r["ok"].as_u64(),
            r["missing"].as_u64(),
            r["failed"].as_u64()
        ),
        (Some(n), Some(0), Some(0))
    );
    assert_eq!(r["frames_written"], 32);
    assert!(String::from_utf8_lossy(&o.stdout).contains("| frames written | 32 |"));
}

#[test]
fn s3_failures_mid_read_and_mid_upload_are_retried_then_fail_without_partial_objects() {
    let Some(s3) = S3::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("a.mcap");
    synth_log(&log, 12, 10);
    s3.put("logs/a.mcap", &log);
    let o = s3
        .depthfill()
        .args([
            "plan",
            "s3://fleet/logs/a.mcap",
            "--outputs",
            "s3://fleet/out/",
            "--window",
            "100",
        ])
        .args(["--out", "s3://fleet/units.jsonl", "--"])
        .args(RUN_ARGS)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let run = || {
        s3.depthfill()
            .args([
                "run",
                "--manifest",
                "s3://fleet/units.jsonl",
                "--index",
                "0",
            ])
            .output()
            .unwrap()
    };
    let outputs = |s3: &S3| s3.keys("out/");
    for (fault, after, what) in [
        ("get_503_after", "2", "503"),
        ("get_cut_after", "2", "body"),
        ("upload_500", "0", "upload failed"),
    ] {
        s3.tool(&["fault", fault, after]);
        let o = run();
        let failed: serde_json::Value = serde_json::from_str(&s3.tool(&["fault", "none"])).unwrap();
        assert_eq!(o.status.code(), Some(6), "{fault}: {}", stderr(&o));
        assert!(stderr(&o).contains(what), "{fault}: {}", stderr(&o));
        // The first try and its two retries all met the fault.
        assert!(failed["failed"].as_u64().unwrap() >= 3, "{fault}: {failed}");
        let keys = outputs(&s3);
        assert!(
            !keys.iter().any(|k| k.ends_with("filled.mcap")),
            "{fault}: {keys:?}"
        );
    }
    // The failed unit's summary says why; the next try completes it.
    let o = run();
    assert!(o.status.success(), "{}", stderr(&o));
    let keys = outputs(&s3);
    assert!(keys.iter().any(|k| k.ends_with("filled.mcap")), "{keys:?}");
}

/// Processes whose command line has `needle`: (pid, parent pid).
fn processes_with(needle: &str) -> Vec<(u32, u32)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        if !String::from_utf8_lossy(&cmd)
            .replace('\0', " ")
            .contains(needle)
        {
            continue;
        }
        let ppid = stat_field(pid, 1).and_then(|p| p.parse().ok()).unwrap_or(0);
        out.push((pid, ppid));
    }
    out
}

/// Field `k` of `/proc/PID/stat` after the command name (0: state, 1: parent pid), None once
/// the process is gone.
fn stat_field(pid: u32, k: usize) -> Option<String> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // pid (comm) state ppid ...; comm may hold spaces and parentheses.
    let (_, rest) = stat.rsplit_once(')')?;
    rest.split_whitespace().nth(k).map(str::to_owned)
}

/// Whether a process has stopped (state `T`), waiting up to a second for a signal to land;
/// false if it has exited.
fn stopped(pid: u32) -> bool {
    for _ in 0..200 {
        match stat_field(pid, 0).as_deref() {
            Some("T") | Some("t") => return true,
            Some("Z") | Some("X") | None => return false,
            _ => std::thread::sleep(Duration::from_millis(5)),
        }
    }
    false
}

/// The `--index` of a `depthfill run --manifest` process.
fn unit_index(pid: u32) -> u64 {
    let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap();
    let args: Vec<String> = cmd
        .split(|&b| b == 0)
        .map(|a| String::from_utf8_lossy(a).into_owned())
        .collect();
    let i = args.iter().position(|a| a == "--index").expect("--index");
    args[i + 1].parse().unwrap()
}

#[test]
fn ray_runs_a_fleet_and_a_killed_worker_s_unit_is_retried_to_the_same_outputs() {
    let Some(py) = python() else { return };
    if !Command::new(&py)
        .args(["-c", "import ray"])
        .status()
        .is_ok_and(|s| s.success())
    {
        if std::env::var_os("CI").is_some() {
            panic!("ray is missing (.ci/run installs it)");
        }
        eprintln!("SKIPPED: {} lacks ray", py.display());
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let logs: Vec<PathBuf> = (0..2)
        .map(|i| dir.path().join(format!("log{i}.mcap")))
        .collect();
    for (i, l) in logs.iter().enumerate() {
        synth_log(l, 24, 20 + i as u64);
    }
    let m = dir.path().join("units.jsonl");
    let refs: Vec<&Path> = logs.iter().map(|p| p.as_path()).collect();
    plan(&refs, &dir.path().join("out"), &m, "1", RUN_ARGS);
    let us = units(&m);
    assert!(us.len() >= 4, "{} units", us.len());
    let report = dir.path().join("ray.json");
    let mut driver = Command::new(&py)
        .arg(root().join("examples/fleet/ray_driver.py"))
        .args([
            "--manifest",
            m.to_str().unwrap(),
            "--workers",
            "2",
            "--retries",
            "3",
        ])
        .args(["--depthfill", env!("CARGO_BIN_EXE_depthfill"), "--json"])
        .arg(&report)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Freeze the first unit seen (a unit lasts about 0.15 s, so a look-then-kill race would
    // often find it gone), then kill the Ray worker waiting on it: the unit is certainly
    // mid-run, and its depthfill child dies with the worker.
    let needle = format!("run --manifest {}", m.display());
    let t = Instant::now();
    let (killed, killed_unit) = loop {
        if let Some(status) = driver.try_wait().unwrap() {
            let out = driver.wait_with_output().unwrap();
            panic!(
                "the driver ended ({status}) before a unit was seen:\n{}\n{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        assert!(t.elapsed() < Duration::from_secs(180), "no unit started");
        if let Some(&(pid, worker)) = processes_with(&needle).iter().find(|(_, pp)| *pp > 1) {
            if unsafe { libc::kill(pid as i32, libc::SIGSTOP) } == 0 {
                if stopped(pid) {
                    let index = unit_index(pid);
                    unsafe { libc::kill(worker as i32, libc::SIGKILL) };
                    break (worker, index);
                }
                unsafe { libc::kill(pid as i32, libc::SIGCONT) };
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    let out = driver.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "driver failed:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["ok"].as_u64(), Some(us.len() as u64), "{r}");
    let results: Vec<serde_json::Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["worker_pid"].is_u64())
        .collect();
    assert_eq!(results.len(), us.len(), "{text}");
    // The killed worker's unit was retried on another worker.
    let retried: Vec<&serde_json::Value> = results
        .iter()
        .filter(|v| v["index"].as_u64() == Some(killed_unit))
        .collect();
    assert_eq!(retried.len(), 1, "unit {killed_unit}: {text}");
    assert_ne!(
        retried[0]["worker_pid"].as_u64(),
        Some(killed as u64),
        "unit {killed_unit} reported by the worker that was killed: {text}"
    );
    // The units of each log, joined, are what one run over the log writes.
    for (i, l) in logs.iter().enumerate() {
        let parts: Vec<PathBuf> = us
            .iter()
            .filter(|u| {
                u["input"]
                    .as_str()
                    .unwrap()
                    .ends_with(&format!("log{i}.mcap"))
            })
            .map(|u| PathBuf::from(u["outputs"]["mcap"].as_str().unwrap()))
            .collect();
        let whole = dir.path().join(format!("whole{i}.mcap"));
        whole_run(l, &whole);
        let c = compare(&py, &whole, &parts);
        assert_eq!(c["equal"], true, "log {i}: {c}");
    }
}

/// Azurite (the Azure blob emulator, from npm) on a free port, for one test.
struct Azurite {
    child: Child,
    url: String,
    py: PathBuf,
    _dir: tempfile::TempDir,
}

impl Azurite {
    fn start() -> Option<Azurite> {
        let py = python()?;
        let bin = std::env::var_os("DEPTHFILL_AZURITE")
            .map(PathBuf::from)
            .or_else(|| {
                let home = std::env::var_os("HOME")?;
                let p =
                    Path::new(&home).join(".cache/depthfill-node/node_modules/.bin/azurite-blob");
                p.exists().then_some(p)
            });
        let has_client = Command::new(&py)
            .args(["-c", "import azure.storage.blob"])
            .status()
            .is_ok_and(|s| s.success());
        let Some(bin) = bin.filter(|_| has_client) else {
            if std::env::var_os("CI").is_some() {
                panic!("Azurite or azure-storage-blob is missing (.ci/run installs them)");
            }
            eprintln!("SKIPPED: no Azurite (set DEPTHFILL_AZURITE) or no azure-storage-blob");
            return None;
        };
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let dir = tempfile::tempdir().unwrap();
        let child = Command::new(bin)
            .args([
                "--blobHost",
                "127.0.0.1",
                "--blobPort",
                &port.to_string(),
                "--silent",
            ])
            .args(["--skipApiVersionCheck", "--location"])
            .arg(dir.path())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let t = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                t.elapsed() < Duration::from_secs(30),
                "Azurite did not start"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        let az = Azurite {
            child,
            url: format!("http://127.0.0.1:{port}"),
            py,
            _dir: dir,
        };
        az.tool(&["mkcontainer", "fleet"]);
        Some(az)
    }
}

impl Bucket for Azurite {
    fn scheme(&self) -> &'static str {
        "az"
    }

    fn tool(&self, args: &[&str]) -> String {
        let o = run_ok(
            Command::new(&self.py)
                .arg(root().join("tests/python/azure_blob.py"))
                .args(args)
                .env("AZURITE_BLOB_STORAGE_URL", &self.url),
        );
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    fn depthfill(&self) -> Command {
        let mut c = bin();
        c.env("AZURE_STORAGE_USE_EMULATOR", "true")
            .env("AZURITE_BLOB_STORAGE_URL", &self.url)
            .env("DEPTHFILL_STORE_RETRIES", "2");
        c
    }
}

impl Drop for Azurite {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn azure_blobs_are_planned_run_and_reported_in_place() {
    let Some(az) = Azurite::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("a.mcap");
    synth_log(&log, 16, 11);
    az.put("logs/a.mcap", &log);
    let (us, parts) = plan_and_run_in(&az, dir.path(), "1");
    assert!(us.len() >= 2, "{} units", us.len());
    let whole = dir.path().join("whole.mcap");
    whole_run(&log, &whole);
    let c = compare(&az.py, &whole, &parts);
    assert_eq!(c["equal"], true, "{c}");
    let o = az
        .depthfill()
        .args(["report", "--manifest", "az://fleet/units.jsonl"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn the_fleet_report_names_failed_and_missing_units_and_units_keep_their_recordings() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    synth_log(&a, 8, 12);
    synth_log(&b, 8, 13);
    let m = dir.path().join("units.jsonl");
    let mut cmd = bin();
    cmd.args([
        "plan",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--rrd",
        "--window",
        "100",
    ])
    .arg("--outputs")
    .arg(dir.path().join("out"))
    .arg("--out")
    .arg(&m)
    .arg("--")
    .args(RUN_ARGS);
    run_ok(&mut cmd);
    let us = units(&m);
    assert_eq!(us.len(), 2);
    let ms = m.to_str().unwrap();
    let o = run_unit(ms, 0);
    assert!(o.status.success(), "{}", stderr(&o));
    let rrd = us[0]["outputs"]["rrd"].as_str().unwrap();
    run_ok(Command::new(rerun_cli(&py)).args(["rrd", "verify", rrd]));
    // b changes after planning: its unit fails, and says why where its summary goes.
    std::fs::write(&b, b"not the planned log").unwrap();
    assert_eq!(run_unit(ms, 1).status.code(), Some(7));
    let report = dir.path().join("fleet.json");
    let o = bin()
        .args(["report", "--manifest", ms, "--json"])
        .arg(&report)
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(2),
        "a report with a failed unit exits 2"
    );
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(
        (
            r["ok"].as_u64(),
            r["failed"].as_u64(),
            r["missing"].as_u64()
        ),
        (Some(1), Some(1), Some(0))
    );
    assert!(r["failed_units"][0]["error"]
        .as_str()
        .unwrap()
        .contains("changed since planning"));
    // A unit with no summary at all is missing.
    std::fs::remove_file(us[1]["outputs"]["summary"].as_str().unwrap()).unwrap();
    let o = bin().args(["report", "--manifest", ms]).output().unwrap();
    let md = String::from_utf8_lossy(&o.stdout);
    assert!(
        md.contains("| missing | 1 |") && md.contains("Missing units"),
        "{md}"
    );
}
