//! `depthfill bench`: per-stage and whole-pipeline figures in one JSON document.
//!
//! Every figure that has a floor or a baseline is measured beside it in the same run (a
//! memcpy for reprojection, the pipeline without its inpainting stage, one core against
//! two), so the ratios hold on a shared, noisy machine. Whole-pipeline runs are child
//! processes of the `depthfill` binary, so each has its own peak RSS and CPU affinity.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::{json, Map, Value};

use crate::disparity::{Disparity, Mask};
use crate::error::{Error, Result};
use crate::geometry::{self, MeshConfig};
use crate::inpaint::classical::{Harmonic, Telea};
use crate::inpaint::gan::GanInpainter;
use crate::inpaint::Inpainter;
use crate::log::{Assembler, AssemblerConfig, LogReader};
use crate::pipeline::RunSummary;
use crate::synth::{self, Sequence, Split, SynthConfig};
use crate::StereoCamera;

/// Median seconds per call of `f`, repeated until `budget` is spent (at least 3 times, after
/// one warm-up call).
pub fn median_seconds(budget: Duration, mut f: impl FnMut()) -> f64 {
    f();
    let mut samples = Vec::new();
    let start = Instant::now();
    while start.elapsed() < budget || samples.len() < 3 {
        let t = Instant::now();
        f();
        samples.push(t.elapsed().as_secs_f64());
    }
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2]
}

pub struct BenchConfig {
    /// The `depthfill` binary whose `run` command the pipeline figures time.
    pub exe: PathBuf,
    /// Scratch folder for the synth logs and run outputs.
    pub work_dir: PathBuf,
    pub model: PathBuf,
    /// Frames of the whole-pipeline log (1242×375, KITTI-sized).
    pub frames: usize,
    /// Frame counts of the short and the long log for the memory comparison.
    pub rss_frames: (usize, usize),
    /// Frame counts of the short and the long log of tiny (16×8) frames, where per-frame
    /// overheads (the recording's chunk index) dominate memory.
    pub rss_small_frames: (usize, usize),
    /// Time spent repeating each micro-benchmark.
    pub budget: Duration,
    /// Python with OpenCV, for the StereoSGBM reference timing; None leaves it out.
    pub python: Option<PathBuf>,
    /// The reference script (eval/stereo_reference.py).
    pub stereo_reference: PathBuf,
    /// Run only the stereo section.
    pub only_stereo: bool,
    /// Run only the inpainting-stage section.
    pub only_inpaint: bool,
}

/// Stereo matching of a 1242×375 rendered synth pair (128 disparities): our matcher (four and
/// eight paths) in this process, its peak memory in a child `depthfill stereo`, and OpenCV
/// StereoSGBM (3-way, the settings of eval/stereo_reference.py) timed on the same pair by the
/// reference script, so the ratio comes from one run.
pub fn stereo(cfg: &BenchConfig) -> Result<Value> {
    use crate::stereo::{Matcher, StereoConfig};
    let (w, h) = (1242, 375);
    let seq = Sequence::new(SynthConfig {
        width: w,
        height: h,
        frames: 40,
        seed: Split::Test.seed_offset(),
        images: true,
        ..SynthConfig::default()
    })?;
    let f = seq.frame(20);
    let (l, r) = f.images.as_ref().expect("images were asked for");
    let dir = cfg.work_dir.join("stereo_pair");
    crate::eval::stereo::write_kitti_layout(&dir, l, r, &f.visible)?;
    let mut out = Map::new();
    let mut matcher = Matcher::new();
    for paths in [4, 8] {
        let c = StereoConfig {
            paths,
            ..StereoConfig::for_width(w)
        };
        let s = median_seconds(cfg.budget, || {
            std::hint::black_box(matcher.run(l, r, &c).expect("valid pair"));
        });
        let m = matcher.run(l, r, &c)?;
        let fig = crate::eval::stereo::figures(&m.disparity, &f.visible);
        out.insert(
            format!("ours_{paths}_paths"),
            json!({ "ms": s * 1e3, "d1": fig.d1, "density": fig.density, "mae_px": fig.mae_px }),
        );
    }
    // Peak memory of a process that matches one pair (and reads and writes the files).
    let summary = cfg.work_dir.join("stereo_summary.json");
    let status = Command::new(&cfg.exe)
        .arg("stereo")
        .arg("--left")
        .arg(dir.join("left.png"))
        .arg("--right")
        .arg(dir.join("right.png"))
        .arg("--out")
        .arg(cfg.work_dir.join("stereo_out.pfm"))
        .arg("--summary-json")
        .arg(&summary)
        .status()
        .map_err(|e| Error::io(&cfg.exe, e))?;
    if status.success() {
        let text = std::fs::read_to_string(&summary).map_err(|e| Error::io(&summary, e))?;
        let v: Value =
            serde_json::from_str(&text).map_err(|e| Error::format(&summary, e.to_string()))?;
        out.insert("peak_rss_mib".into(), v["peak_rss_mib"].clone());
    }
    let time = ["--time", "10"].map(std::ffi::OsStr::new);
    let sgbm = cfg.python.as_ref().and_then(|py| {
        let v = crate::eval::stereo::opencv_reference(py, &cfg.stereo_reference, &dir, &time);
        Some(v.ok()?["sgbm"].clone())
    });
    match sgbm {
        Some(s) => {
            let ms = s["seconds_median"].as_f64().unwrap_or(f64::NAN) * 1e3;
            let ours = out["ours_4_paths"]["ms"].as_f64().unwrap_or(f64::NAN);
            out.insert(
                "opencv_sgbm_3way".into(),
                json!({ "ms": ms, "d1": s["d1"], "density": s["density"], "mae_px": s["mae_px"] }),
            );
            out.insert("ours_4_paths_over_sgbm".into(), (ours / ms).into());
        }
        None => {
            out.insert(
                "opencv_sgbm_3way".into(),
                "not measured: no Python with OpenCV (pass --python)".into(),
            );
        }
    }
    Ok(Value::Object(out))
}

/// Three holes the size of cars 10–15 m ahead, side by side at road level.
pub fn three_car_holes(width: usize, height: usize) -> Mask {
    let (hw, hh) = (
        (width as f32 * 0.13) as usize,
        (width as f32 * 0.075) as usize,
    );
    let mut m = Mask::new(width, height);
    for cx in [0.2f32, 0.5, 0.8] {
        let x0 = (cx * width as f32) as usize - hw / 2;
        let y0 = ((0.62 * height as f32) as usize).saturating_sub(hh / 2);
        for y in y0..(y0 + hh).min(height) {
            for x in x0..(x0 + hw).min(width) {
                m.set(x, y, 255);
            }
        }
    }
    m
}

/// The whole inpainting stage on one 1242×375 frame with three car-sized holes, as the
/// pipeline calls it: harmonic fill, the model alone (its prior included) and the model behind
/// the ring self-check, each timed in this process so their ratios come from one run.
pub fn inpaint_stage(cfg: &BenchConfig) -> Result<Value> {
    let (w, h) = (1242, 375);
    let (d, _) = synth_frame(w, h)?;
    let holes = three_car_holes(w, h);
    let model = cfg.model.display().to_string();
    let mut fig = Map::new();
    fig.insert("model".into(), model.clone().into());
    fig.insert("hole_pixels".into(), holes.count().into());
    let mut harmonic_ms = f64::NAN;
    for spec in [
        "classical:harmonic".to_string(),
        format!("gan:{model}"),
        format!("check:gan:{model}"),
    ] {
        let m = crate::inpaint::from_spec(&spec)?;
        let s = median_seconds(cfg.budget, || {
            std::hint::black_box(crate::pipeline::fill(&*m, &d, &holes).expect("valid inputs"));
        });
        let ms = s * 1e3;
        if harmonic_ms.is_nan() {
            harmonic_ms = ms;
        }
        let key = spec.replace(&model, "model");
        fig.insert(key, json!({ "ms": ms, "over_harmonic": ms / harmonic_ms }));
    }
    Ok(Value::Object(fig))
}

/// Frame 0 of a synth test street.
fn synth(width: usize, height: usize) -> Result<crate::synth::SynthFrame> {
    Ok(Sequence::new(SynthConfig {
        width,
        height,
        frames: 1,
        seed: Split::Test.seed_offset(),
        ..SynthConfig::default()
    })?
    .frame(0))
}

/// The obstacle-free background of a synth street and its camera.
fn synth_frame(width: usize, height: usize) -> Result<(Disparity, StereoCamera)> {
    let f = synth(width, height)?;
    Ok((f.ground_truth, f.camera))
}

/// A noisy measured frame (stereo-matcher noise and speckles, obstacles replaced by what they
/// hide, as perfect inpainting would leave it) and its exact background.
fn noisy_frame(width: usize, height: usize) -> Result<(Disparity, Disparity, StereoCamera)> {
    let f = synth(width, height)?;
    let mut d = f.disparity;
    for ((v, m), t) in d
        .data
        .iter_mut()
        .zip(&f.mask.data)
        .zip(&f.ground_truth.data)
    {
        if *m != 0 {
            *v = *t;
        }
    }
    Ok((d, f.ground_truth, f.camera))
}

fn synth_log(path: &Path, width: usize, height: usize, frames: usize) -> Result<()> {
    let seq = Sequence::new(SynthConfig {
        width,
        height,
        frames,
        seed: Split::Test.seed_offset(),
        ..SynthConfig::default()
    })?;
    synth::write_mcap(path, &seq, |_| {})
}

/// Reads and assembles every frame of `log`: (frames, seconds).
fn read_decode(log: &Path) -> Result<(usize, f64)> {
    let t = Instant::now();
    let reader = LogReader::open(log)?;
    let channels = reader.channels();
    let mut asm = Assembler::new(AssemblerConfig::default(), channels.as_deref())?;
    let mut frames = 0;
    for msg in reader.messages()? {
        let msg = msg.map_err(|fault| Error::Mcap {
            path: log.to_path_buf(),
            err: fault.err,
        })?;
        asm.push(&msg);
        frames += asm.discard_ready();
    }
    asm.finish();
    frames += asm.discard_ready();
    Ok((frames, t.elapsed().as_secs_f64()))
}

/// A finished child run: its summary and the CPU seconds (user + system) it used.
struct Run {
    s: RunSummary,
    cpu_s: f64,
}

/// CPU seconds used so far by this process's reaped children.
#[cfg(unix)]
fn children_cpu_s() -> f64 {
    // SAFETY: getrusage only writes the struct it is given.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut u) } != 0 {
        return f64::NAN;
    }
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

#[cfg(not(unix))]
fn children_cpu_s() -> f64 {
    f64::NAN
}

/// Which outputs a benchmarked run writes.
#[derive(Clone, Copy)]
struct Outputs {
    mcap: bool,
    rerun: bool,
}

impl Outputs {
    const ALL: Outputs = Outputs {
        mcap: true,
        rerun: true,
    };
    const MCAP: Outputs = Outputs {
        mcap: true,
        rerun: false,
    };
    const NONE: Outputs = Outputs {
        mcap: false,
        rerun: false,
    };
}

/// One `depthfill run` as a child process, on `cores` CPUs, writing `outputs`; returns its
/// summary and CPU time.
fn pipeline_run(
    cfg: &BenchConfig,
    log: &Path,
    inpainter: &str,
    cores: usize,
    outputs: Outputs,
    extra: &[&str],
    tag: &str,
) -> Result<Run> {
    let out = cfg.work_dir.join(format!("{tag}.mcap"));
    let rrd = cfg.work_dir.join(format!("{tag}.rrd"));
    let summary = cfg.work_dir.join(format!("{tag}.json"));
    let mut cmd = Command::new(&cfg.exe);
    cmd.arg("--threads")
        .arg(cores.to_string())
        .arg("run")
        .arg(log);
    cmd.args(["--inpainter", inpainter, "--no-progress"]);
    cmd.arg("--summary-json").arg(&summary);
    if outputs.mcap {
        cmd.arg("--out").arg(&out);
    }
    cmd.args(extra);
    if outputs.rerun {
        cmd.arg("--rrd").arg(&rrd);
    } else {
        cmd.arg("--no-rerun");
    }
    restrict_to_cores(&mut cmd, cores);
    let cpu0 = children_cpu_s();
    let run = cmd
        .output()
        .map_err(|e| Error::Invalid(format!("cannot start {}: {e}", cfg.exe.display())))?;
    if !run.status.success() {
        let err = String::from_utf8_lossy(&run.stderr);
        let tail: Vec<&str> = err.lines().rev().take(5).collect();
        return Err(Error::Invalid(format!(
            "bench run {tag} ({inpainter}) failed with {}: {}",
            run.status,
            tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
        )));
    }
    let text = std::fs::read_to_string(&summary).map_err(|e| Error::io(&summary, e))?;
    let _ = std::fs::remove_file(&rrd);
    let _ = std::fs::remove_file(&out);
    let s = serde_json::from_str(&text)
        .map_err(|e| Error::Invalid(format!("{}: {e}", summary.display())))?;
    Ok(Run {
        s,
        cpu_s: children_cpu_s() - cpu0,
    })
}

#[cfg(target_os = "linux")]
fn restrict_to_cores(cmd: &mut Command, cores: usize) {
    use std::os::unix::process::CommandExt;
    let available = std::thread::available_parallelism().map_or(1, |n| n.get());
    if cores >= available {
        return;
    }
    // SAFETY: only an async-signal-safe system call between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for c in 0..cores {
                libc::CPU_SET(c, &mut set);
            }
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn restrict_to_cores(_cmd: &mut Command, _cores: usize) {}

fn pipeline_figures(r: &Run) -> Value {
    let s = &r.s;
    let sec = &s.seconds;
    let frames = s.frames_written.max(1) as f64;
    json!({
        "frames": s.frames_written,
        "frames_per_s": s.frames_written as f64 / sec.wall,
        "ms_per_frame": {
            "read": 1e3 * sec.read / frames,
            "fusion": 1e3 * sec.fusion / frames,
            "inpaint": 1e3 * sec.inpaint / frames,
            "geometry": 1e3 * sec.geometry / frames,
            "sinks": 1e3 * sec.sinks / frames,
        },
        "wall_s": sec.wall,
        "cpu_ms_per_frame": 1e3 * r.cpu_s / frames,
        "peak_rss_mib": s.peak_rss_mib,
    })
}

/// Runs every benchmark; `progress` hears each figure's name as it starts.
/// Peak RSS (MiB) of row-fill runs over a short and a long log with the same outputs.
fn peak_rss_pair(
    cfg: &BenchConfig,
    (short, long): (&Path, &Path),
    cores: usize,
    outputs: Outputs,
    tag: &str,
) -> Result<(f64, f64)> {
    let mut rss = [0.0; 2];
    for (r, (log, which)) in rss.iter_mut().zip([(short, "short"), (long, "long")]) {
        let run = pipeline_run(
            cfg,
            log,
            "classical:row",
            cores,
            outputs,
            &[],
            &format!("{tag}_{which}"),
        )?;
        *r = run.s.peak_rss_mib.unwrap_or(0.0);
    }
    Ok((rss[0], rss[1]))
}

pub fn run(cfg: &BenchConfig, mut progress: impl FnMut(&str)) -> Result<Value> {
    std::fs::create_dir_all(&cfg.work_dir).map_err(|e| Error::io(&cfg.work_dir, e))?;
    let mut out = Map::new();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    out.insert("cores".into(), cores.into());
    if !cfg.only_inpaint {
        progress("stereo matching");
        out.insert("stereo_1242x375_128".into(), stereo(cfg)?);
        if cfg.only_stereo {
            return Ok(Value::Object(out));
        }
    }
    progress("inpainting stage");
    out.insert("inpaint_stage_1242x375_3holes".into(), inpaint_stage(cfg)?);
    if cfg.only_inpaint {
        return Ok(Value::Object(out));
    }

    // Logs: KITTI-sized for throughput, small ones for memory against log length.
    progress("synthesising logs");
    let (w, h) = (1242, 375);
    let log = cfg.work_dir.join("bench_1242x375.mcap");
    synth_log(&log, w, h, cfg.frames)?;
    let (short, long) = cfg.rss_frames;
    let log_short = cfg.work_dir.join("bench_rss_short.mcap");
    let log_long = cfg.work_dir.join("bench_rss_long.mcap");
    synth_log(&log_short, 320, 160, short)?;
    synth_log(&log_long, 320, 160, long)?;
    let (small_short, small_long) = cfg.rss_small_frames;
    let log_small_short = cfg.work_dir.join("bench_rss_small_short.mcap");
    let log_small_long = cfg.work_dir.join("bench_rss_small_long.mcap");
    synth_log(&log_small_short, 16, 8, small_short)?;
    synth_log(&log_small_long, 16, 8, small_long)?;

    progress("MCAP read + decode");
    let bytes = std::fs::metadata(&log)
        .map_err(|e| Error::io(&log, e))?
        .len();
    let mut read = (0, f64::MAX);
    for _ in 0..3 {
        let r = read_decode(&log)?;
        if r.1 < read.1 {
            read = r;
        }
    }
    out.insert(
        "read_decode".into(),
        json!({
            "frames": read.0,
            "mb_per_s": bytes as f64 / 1e6 / read.1,
            "frames_per_s": read.0 as f64 / read.1,
        }),
    );

    progress("reprojection");
    let (big, cam) = synth_frame(2048, 1024)?;
    let n = big.data.len();
    let rs = median_seconds(cfg.budget, || {
        std::hint::black_box(geometry::reproject(&big, &cam, None, 1e9));
    });
    // The bytes reprojection must touch: disparity in, points (xyz f32), colour and flags out.
    let src = vec![1u8; n * 4 + n * (12 + 1 + 4)];
    let mut dst = vec![0u8; src.len()];
    let ms = median_seconds(cfg.budget, || {
        dst.copy_from_slice(std::hint::black_box(&src));
        std::hint::black_box(&dst);
    });
    out.insert(
        "reproject_2048x1024".into(),
        json!({ "mpixel_per_s": n as f64 / rs / 1e6, "ms": rs * 1e3, "memcpy_floor_ms": ms * 1e3,
                "over_memcpy_floor": rs / ms }),
    );

    progress("hole filling");
    let (d, cam) = synth_frame(w, h)?;
    let holes = three_car_holes(w, h);
    let mut fill = Map::new();
    fill.insert("hole_pixels".into(), holes.count().into());
    let harmonic = Harmonic::default();
    let telea = Telea::default();
    for (name, m) in [
        ("harmonic_ms", &harmonic as &dyn Inpainter),
        ("telea_ms", &telea),
    ] {
        let s = median_seconds(cfg.budget, || {
            std::hint::black_box(m.inpaint(&d, &holes).expect("valid inputs"));
        });
        fill.insert(name.into(), (s * 1e3).into());
    }
    out.insert("fill_1242x375_3holes".into(), Value::Object(fill));

    progress("meshing");
    let mcfg = MeshConfig::default();
    let gs = median_seconds(cfg.budget, || {
        std::hint::black_box(geometry::mesh::grid_mesh(&d, &cam, None, &mcfg));
    });
    let as_ = median_seconds(cfg.budget, || {
        std::hint::black_box(geometry::mesh::adaptive_mesh(&d, &cam, None, &mcfg));
    });
    let grid = geometry::mesh::grid_mesh(&d, &cam, None, &mcfg);
    let (adaptive, stats) = geometry::mesh::adaptive_mesh(&d, &cam, None, &mcfg);
    let px = (w * h) as f64;
    out.insert(
        "mesh_1242x375".into(),
        json!({
            "grid_mpixel_per_s": px / gs / 1e6, "grid_triangles": grid.triangles.len(),
            "adaptive_mpixel_per_s": px / as_ / 1e6, "adaptive_triangles": adaptive.triangles.len(),
            "adaptive_mean_depth_deviation": stats.mean_deviation,
        }),
    );
    // The same on noisy disparity, with and without the frame's noise estimate, scored
    // against the exact surface; the pixels' own error is the reference.
    let (noisy, truth, ncam) = noisy_frame(w, h)?;
    let pixel_error = {
        let (mut sum, mut n) = (0f64, 0usize);
        for (d, t) in noisy.data.iter().zip(&truth.data) {
            if *d > 0.0 && *t > 0.0 {
                sum += ((t - d) / (d + ncam.doffs as f32)).abs() as f64;
                n += 1;
            }
        }
        sum / n.max(1) as f64
    };
    let mut noisy_fig = Map::new();
    noisy_fig.insert("pixels_mean_depth_error".into(), pixel_error.into());
    for (name, sigmas) in [("fixed_floor", 0.0), ("noise_estimate", mcfg.noise_sigmas)] {
        let c = MeshConfig {
            noise_sigmas: sigmas,
            ..mcfg
        };
        let t = median_seconds(cfg.budget, || {
            std::hint::black_box(geometry::mesh::adaptive_mesh(&noisy, &ncam, None, &c));
        });
        let (m, st) = geometry::mesh::adaptive_mesh(&noisy, &ncam, None, &c);
        let (err, covered) = geometry::mesh::depth_error(&m, &ncam, &truth);
        noisy_fig.insert(
            name.into(),
            json!({ "ms": t * 1e3, "triangles": m.triangles.len(), "noise_px": st.noise_px,
                    "mean_depth_error": err, "covered_pixels": covered }),
        );
    }
    out.insert("mesh_1242x375_noisy".into(), Value::Object(noisy_fig));

    progress("GAN inference");
    let gan = GanInpainter::load(&cfg.model)?;
    let size = gan.config().size;
    let x = vec![0f32; size * size];
    let mut mk = vec![0f32; size * size];
    mk[size * size / 3..size * size / 2].fill(1.0);
    let prior = gan.config().prior.then(|| vec![0f32; size * size]);
    let region = median_seconds(cfg.budget, || {
        std::hint::black_box(
            gan.run_batch(&x, &mk, prior.as_deref(), 1)
                .expect("network runs"),
        );
    });
    let mut g = Map::new();
    g.insert("model".into(), cfg.model.display().to_string().into());
    g.insert(format!("region_{size}x{size}_ms"), (region * 1e3).into());
    for (fw, fh) in [(1242, 375), (2048, 1024)] {
        let (d, _) = synth_frame(fw, fh)?;
        let holes = three_car_holes(fw, fh);
        let s = median_seconds(cfg.budget, || {
            std::hint::black_box(gan.inpaint(&d, &holes).expect("valid inputs"));
        });
        g.insert(format!("frame_{fw}x{fh}_3holes_ms"), (s * 1e3).into());
    }
    out.insert("gan".into(), Value::Object(g));

    let model = format!("gan:{}", cfg.model.display());
    let mut p = Map::new();
    progress("pipeline: shipped model, Rerun + MCAP, all cores");
    let full = pipeline_run(cfg, &log, &model, cores, Outputs::ALL, &[], "full")?;
    progress("pipeline: shipped model, Rerun + MCAP, one core");
    let one = pipeline_run(cfg, &log, &model, 1, Outputs::ALL, &[], "one_core")?;
    progress("pipeline: shipped model, Rerun + MCAP, fusion off");
    let no_fusion = pipeline_run(
        cfg,
        &log,
        &model,
        cores,
        Outputs::ALL,
        &["--fusion-window", "0"],
        "no_fusion",
    )?;
    progress("pipeline: without the inpainting stage");
    let bare = pipeline_run(cfg, &log, "none", cores, Outputs::ALL, &[], "no_inpaint")?;
    progress("pipeline: shipped model, Rerun + MCAP, no meshing");
    let no_mesh = pipeline_run(
        cfg,
        &log,
        &model,
        cores,
        Outputs::ALL,
        &["--mesh", "none"],
        "no_mesh",
    )?;
    // Where the work outside inpainting goes: runs without it, adding one output stage at a
    // time, so each stage's CPU cost is the difference to the previous run.
    progress("pipeline: without inpainting, one output stage at a time");
    let steps: [(&str, Outputs, &[&str]); 4] = [
        ("read_reproject", Outputs::NONE, &["--mesh", "none"]),
        (
            "mcap_uncompressed",
            Outputs::MCAP,
            &["--mesh", "none", "--compression", "none"],
        ),
        ("mcap_zstd", Outputs::MCAP, &["--mesh", "none"]),
        ("rerun", Outputs::ALL, &["--mesh", "none"]),
    ];
    let mut breakdown = Vec::new();
    for (tag, outputs, extra) in steps {
        breakdown.push((
            tag,
            pipeline_run(cfg, &log, "none", cores, outputs, extra, tag)?,
        ));
    }
    let fps = |r: &Run| r.s.frames_written as f64 / r.s.seconds.wall.max(1e-9);
    let inpaint_s = full.s.seconds.inpaint;
    let others = full.s.seconds.read + full.s.seconds.geometry + full.s.seconds.sinks;
    // Stage seconds are wall time inside each stage's thread, so on a busy machine they also
    // count waits for a core. CPU time separates the work: everything else is the whole run
    // without inpainting, inpainting is what the GAN run costs beyond it.
    let per_frame = |r: &Run| r.cpu_s / r.s.frames_written.max(1) as f64;
    let cpu_other = per_frame(&bare);
    let cpu_inpaint = per_frame(&full) - cpu_other;
    p.insert(
        "log".into(),
        format!("synth {w}×{h}, {} frames", cfg.frames).into(),
    );
    p.insert(format!("gan_{cores}_cores"), pipeline_figures(&full));
    p.insert("gan_1_core".into(), pipeline_figures(&one));
    p.insert("gan_fusion_off".into(), pipeline_figures(&no_fusion));
    p.insert(
        "fusion_on_over_off_fps".into(),
        (fps(&full) / fps(&no_fusion)).into(),
    );
    p.insert("no_inpaint".into(), pipeline_figures(&bare));
    p.insert("gan_no_mesh".into(), pipeline_figures(&no_mesh));
    p.insert(
        "speedup_all_cores_over_1".into(),
        (fps(&full) / fps(&one)).into(),
    );
    p.insert(
        "other_stages_over_inpaint".into(),
        (others / inpaint_s.max(1e-9)).into(),
    );
    p.insert(
        "other_cpu_over_inpaint_cpu".into(),
        (cpu_other / cpu_inpaint.max(1e-9)).into(),
    );
    p.insert(
        "inpaint_cpu_ms_per_frame".into(),
        (1e3 * cpu_inpaint).into(),
    );
    // Cumulative: each entry adds one stage to the one before; the last adds adaptive meshing
    // and is the full `none` run.
    let mut cumulative: Vec<Value> = breakdown
        .iter()
        .map(|(tag, r)| json!({ "adds": tag, "cpu_ms_per_frame": 1e3 * per_frame(r) }))
        .collect();
    cumulative.push(json!({ "adds": "adaptive_mesh", "cpu_ms_per_frame": 1e3 * cpu_other }));
    p.insert("other_cpu_cumulative".into(), Value::Array(cumulative));
    out.insert("pipeline_1242x375".into(), Value::Object(p));

    progress("memory against log length");
    let mut mem = Map::new();
    for (outputs, name) in [
        (Outputs::MCAP, "mcap_only"),
        (Outputs::ALL, "rerun_and_mcap"),
    ] {
        let (ra, rb) = peak_rss_pair(cfg, (&log_short, &log_long), cores, outputs, "rss")?;
        mem.insert(
            name.into(),
            json!({ format!("peak_rss_mib_{short}_frames"): ra, format!("peak_rss_mib_{long}_frames"): rb,
                    "long_over_short": rb / ra.max(1e-9) }),
        );
    }
    out.insert("memory_320x160".into(), Value::Object(mem));

    // Many tiny frames with the Rerun file sink on: what memory keeps per frame.
    let (ra, rb) = peak_rss_pair(
        cfg,
        (&log_small_short, &log_small_long),
        cores,
        Outputs::ALL,
        "rss_small",
    )?;
    out.insert(
        "memory_16x8_rerun_and_mcap".into(),
        json!({ format!("peak_rss_mib_{small_short}_frames"): ra,
                format!("peak_rss_mib_{small_long}_frames"): rb,
                "long_over_short": rb / ra.max(1e-9),
                "bytes_per_frame": (rb - ra) * 1048576.0
                    / (small_long as f64 - small_short as f64).max(1.0) }),
    );
    Ok(Value::Object(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn car_holes_are_three_separate_rectangles_inside_the_frame() {
        let m = three_car_holes(1242, 375);
        let comps = crate::inpaint::gan::components(&m);
        assert_eq!(comps.len(), 3);
        for (px, bb) in &comps {
            assert_eq!(px.len(), (bb[2] - bb[0]) * (bb[3] - bb[1]));
            assert!(bb[2] <= 1242 && bb[3] <= 375);
        }
    }
}
