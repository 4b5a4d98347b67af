//! `depthfill` command line: parses arguments, calls the library, reports results.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};

use depthfill::disparity::{self, PngScale};
use depthfill::geometry::{self, MeshConfig, MeshMode};
use depthfill::inpaint;
use depthfill::log::{AssemblerConfig, TopicFlags};
use depthfill::pipeline::{self, RunOptions, RunSummary};
use depthfill::sinks::rerun::RerunTarget;
use depthfill::StereoCamera;

/// The shipped model, relative to the working directory (the repository root).
const DEFAULT_INPAINTER: &str = "gan:models/depthfill-urban-v1.safetensors";

/// Exit status when some frames were skipped or the log ended early (the rest was processed).
const EXIT_PARTIAL: u8 = 2;
/// Exit status when not a single frame could be processed.
const EXIT_NOTHING: u8 = 3;

#[derive(Parser)]
#[command(
    name = "depthfill",
    version,
    about = "Reconstruct what dynamic obstacles hide in stereo disparity",
    long_about = "Reads driving logs (MCAP: ROS 2 or Foxglove), removes masked obstacles from the \
disparity by inpainting the hidden background, reprojects to 3-D points, meshes them, and \
writes Rerun recordings, MCAP logs and PLY files.\n\n\
Logging: RUST_LOG=depthfill=debug for detail (default: info).\n\
Exit status: 0 all frames processed; 2 some frames skipped, frames without their mask \
(unless --allow-unmasked) or the log ended early; 3 nothing could be processed; 1 a fatal \
error (bad options, unreadable input, an output that is the input or another output, a \
failing output)."
)]
struct Cli {
    /// Worker threads for the parallel parts (default: one per core).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Process a whole log: inpaint every masked frame, reproject, mesh, write outputs.
    #[command(after_help = "Examples:\n  \
depthfill run drive.mcap --out filled.mcap --rrd drive.rrd\n  \
depthfill run drive.mcap --disparity-topic /stereo/disparity --mask-topic /seg/mask \\\n      \
--camera-info-topic /stereo/left/camera_info --camera-info-topic /stereo/right/camera_info\n  \
depthfill run kitti.mcap --calib calib/kitti_calib_cam_to_cam.txt --mesh grid --ply-dir ply/\n  \
depthfill run drive.mcap --spawn --inpainter classical:row\n  \
depthfill run drive.mcap --pair-window 3s --allow-unmasked --no-clobber --out filled.mcap")]
    Run(RunArgs),
    /// Inpaint one disparity image (PFM or PNG) with a mask image.
    #[command(after_help = "Examples:\n  \
depthfill inpaint --disparity disp0.pfm --mask mask.png --out filled.pfm\n  \
depthfill inpaint --disparity disp.png --png-scale cityscapes --mask labels.png --mask-labels 26,27 \\\n      \
--out filled.png --calib camera.json --ply filled.ply")]
    Inpaint(InpaintArgs),
    /// Render procedural urban stereo sequences with exact ground truth behind the obstacles.
    #[command(after_help = "Examples:\n  \
depthfill synth --out street.mcap --frames 100\n  \
depthfill synth --dataset data/synth --split train --seed 0 --frames 200 --width 512 --height 256\n\n\
Splits never share scenes: the scene seed is --seed plus 0 (train), 1000000 (val) or 2000000 (test).")]
    Synth(SynthArgs),
    /// Synthesise a short street log and run the whole pipeline on it (the first thing to try).
    #[command(after_help = "Example:\n  depthfill demo --dir demo && rerun demo/demo.rrd")]
    Demo(DemoArgs),
    /// Train the disparity GAN (checkpoints, resume, loss log, Rerun samples).
    #[command(after_help = "Examples:\n  \
depthfill train --out runs/full --variant full --width 16 --steps 20000\n  \
depthfill train --out runs/full --resume --steps 40000\n  \
depthfill train --out runs/mb --data path/to/pfm_folder --variant ca\n\n\
Data: synth scenes of the train split rendered on the fly (default), or --data DIR: a synth \
dataset split folder (disparity/, ground_truth/, mask/), Cityscapes 16-bit disparity PNGs or \
Middlebury PFMs (random rectangle and stroke holes, original values as ground truth).")]
    Train(TrainArgs),
    /// Compare inpainters on the same holes with the paper's metrics (JSON + Markdown).
    #[command(after_help = "Examples:\n  \
depthfill eval --out eval/\n  \
depthfill eval --methods gan:models/depthfill-urban-v1.safetensors,classical:harmonic --middlebury path/to/middlebury/Motorcycle\n\n\
Datasets: the synth test split (obstacle masks, exact hidden background) and, with --middlebury, \
seeded random 64×64 and 128×128 holes over valid ground truth.")]
    Eval(EvalArgs),
    /// Benchmark every stage and the whole pipeline (frames/s, ms per stage, peak memory).
    #[command(after_help = "Examples:\n  \
depthfill bench --json eval/bench_pipeline.json\n  \
depthfill bench --frames 100 --model runs/full/generator_step0004000.safetensors\n\n\
Pipeline figures come from child `depthfill run` processes on a synth 1242×375 log with the \
Rerun and MCAP outputs on: with all cores, pinned to one core, with --inpainter none and with \
--mesh none.")]
    Bench(BenchArgs),
}

#[derive(Args)]
struct EvalArgs {
    /// Comma-separated inpainters.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "gan:models/depthfill-urban-v1.safetensors,classical:harmonic,classical:telea,classical:row"
    )]
    methods: Vec<String>,
    /// Output folder for results.json and results.md.
    #[arg(long, default_value = "eval")]
    out: PathBuf,
    /// Synth split to evaluate on: `test` for reported figures, `val` for choosing among
    /// checkpoints without looking at the test scenes.
    #[arg(long, value_enum, default_value = "test")]
    split: depthfill::synth::Split,
    /// Synth scenes (test: seeds 2000000.., val: 1000000..) and frames per scene.
    #[arg(long, default_value_t = 8)]
    synth_scenes: usize,
    #[arg(long, default_value_t = 2)]
    synth_frames: usize,
    #[arg(long, default_value_t = 512)]
    width: usize,
    #[arg(long, default_value_t = 256)]
    height: usize,
    /// A Middlebury scene folder (disp0.pfm) for random-hole evaluation on real data.
    #[arg(long)]
    middlebury: Option<PathBuf>,
    /// Holes per size on the Middlebury scene.
    #[arg(long, default_value_t = 10)]
    holes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args)]
struct TrainArgs {
    /// Output folder: latest/ checkpoint, generator_stepN.safetensors snapshots, losses.csv.
    #[arg(long)]
    out: PathBuf,
    /// Paper variant: ca, ca-vl, sa-vl, full.
    #[arg(long, default_value = "full")]
    variant: String,
    /// Base width c (reference 32; slimmer trains faster on a CPU).
    #[arg(long, default_value_t = 16)]
    width: usize,
    /// Network input size (crops are resized to it), a multiple of 16.
    #[arg(long, default_value_t = 128)]
    size: usize,
    #[arg(long, default_value_t = 20000)]
    steps: usize,
    #[arg(long, default_value_t = 4)]
    batch: usize,
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 250)]
    checkpoint_every: usize,
    /// Continue from OUT/latest.
    #[arg(long)]
    resume: bool,
    /// Mirror half of the training crops left to right (data augmentation; off by default).
    #[arg(long)]
    hflip: bool,
    /// Training data folder (default: synth scenes rendered on the fly).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Synth scenes in the pool (4 frames each).
    #[arg(long, default_value_t = 150)]
    synth_scenes: usize,
    /// Synth render width (height is half).
    #[arg(long, default_value_t = 512)]
    synth_width: usize,
    /// Rerun recording of validation samples at each checkpoint.
    #[arg(long)]
    rrd: Option<PathBuf>,
}

#[derive(Args)]
struct SynthArgs {
    /// Write a ROS 2 MCAP log here.
    #[arg(long, required_unless_present = "dataset")]
    out: Option<PathBuf>,
    /// Write a Cityscapes-style dataset folder here (DIR/<split>/...).
    #[arg(long)]
    dataset: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "train")]
    split: depthfill::synth::Split,
    #[arg(long, default_value_t = 30)]
    frames: usize,
    #[arg(long, default_value_t = 1024)]
    width: usize,
    #[arg(long, default_value_t = 512)]
    height: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Frame rate, Hz.
    #[arg(long, default_value_t = 10.0)]
    fps: f32,
    /// Camera speed, m/s.
    #[arg(long, default_value_t = 8.0)]
    speed: f32,
}

#[derive(Args)]
struct BenchArgs {
    /// Write the figures here as JSON (they are printed either way).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Frames of the 1242×375 synth log the whole pipeline runs on.
    #[arg(long, default_value_t = 40)]
    frames: usize,
    /// Model for the GAN figures and pipeline runs.
    #[arg(long, default_value = "models/depthfill-urban-v1.safetensors")]
    model: PathBuf,
    /// Scratch folder for logs and outputs (default: a temporary folder).
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Seconds to repeat each micro-benchmark.
    #[arg(long, default_value_t = 2.0)]
    budget: f64,
    /// Frames of the short and the long log compared for peak memory.
    #[arg(long, num_args = 2, value_names = ["SHORT", "LONG"], default_values_t = [20, 400])]
    rss_frames: Vec<usize>,
    /// Frames of the short and the long log of 16×8 frames compared for peak memory with the
    /// Rerun recording on (per-frame overheads dominate there).
    #[arg(long, num_args = 2, value_names = ["SHORT", "LONG"], default_values_t = [2000, 20000])]
    rss_small_frames: Vec<usize>,
}

#[derive(Args)]
struct DemoArgs {
    /// Folder for demo.mcap (input), demo_filled.mcap (output) and demo.rrd.
    #[arg(long, default_value = "demo")]
    dir: PathBuf,
    #[arg(long, default_value_t = 30)]
    frames: usize,
    /// Frame size (the rig is scaled from Cityscapes' 2048×1024); 640×320 keeps demo.rrd near 100 MB.
    #[arg(long, default_value_t = 640)]
    width: usize,
    #[arg(long, default_value_t = 320)]
    height: usize,
    /// Inpainting method.
    #[arg(long, default_value = DEFAULT_INPAINTER)]
    inpainter: String,
}

#[derive(Args)]
struct CommonArgs {
    /// Inpainting method: gan:MODEL.safetensors, classical:harmonic, classical:telea,
    /// classical:row, or none (obstacles removed, not filled).
    #[arg(long, default_value = DEFAULT_INPAINTER)]
    inpainter: String,
    /// Also fill pixels without a measurement, not only the masked obstacles.
    #[arg(long)]
    fill_invalid: bool,
    /// Scale of 16-bit disparity (PNG files, 16UC1 images).
    #[arg(long, value_enum, default_value = "kitti")]
    png_scale: PngScale,
    /// Label ids that form the mask in 16-bit instance/label images (default: any non-zero).
    #[arg(long, value_delimiter = ',')]
    mask_labels: Vec<u16>,
    /// Calibration file (Cityscapes JSON, KITTI calib_cam_to_cam.txt, Middlebury calib.txt,
    /// ROS camera_info YAML); overrides calibration in the log.
    #[arg(long)]
    calib: Option<PathBuf>,
    /// Points farther than this (metres) are dropped; finite and > 0.
    #[arg(long, default_value_t = 80.0, value_parser = parse_max_depth)]
    max_depth: f32,
}

#[derive(Args)]
struct RunArgs {
    /// Input MCAP log.
    log: PathBuf,
    #[command(flatten)]
    common: CommonArgs,
    /// Disparity topic (default: detected by schema name).
    #[arg(long)]
    disparity_topic: Option<String>,
    /// Mask topic (default: an image topic named *mask*, else *instance*/*label*/*seg*).
    #[arg(long)]
    mask_topic: Option<String>,
    /// Camera info topics (left and/or right); repeat for both.
    #[arg(long)]
    camera_info_topic: Vec<String>,
    /// Largest header-stamp difference for a mask to pair with a disparity, inclusive (e.g.
    /// 5ms, 0.01s).
    #[arg(long, default_value = "5ms", value_parser = parse_duration_ns)]
    stamp_tolerance: u64,
    /// How long (log time) a frame waits for its mask, and a mask for its frame (e.g. 2s,
    /// 500ms); masks recorded later than this after their frame are not paired.
    #[arg(long, default_value = "2s", value_parser = parse_duration_ns)]
    pair_window: u64,
    /// Exit 0 even when frames of a log with a mask topic got no mask (segmentation at a
    /// lower rate than disparity); they are written unfilled and counted either way.
    #[arg(long)]
    allow_unmasked: bool,
    /// Meshing: none, grid (two triangles per pixel quad) or adaptive (spade, few vertices).
    #[arg(long, value_enum, default_value = "adaptive")]
    mesh: MeshMode,
    /// Rerun recording file.
    #[arg(long, default_value = "depthfill.rrd", conflicts_with_all = ["spawn", "connect"])]
    rrd: PathBuf,
    /// Stream to a newly spawned Rerun viewer instead of a file.
    #[arg(long)]
    spawn: bool,
    /// Stream to a running Rerun viewer (e.g. rerun+http://127.0.0.1:9876/proxy).
    #[arg(long)]
    connect: Option<String>,
    /// Write no Rerun output.
    #[arg(long)]
    no_rerun: bool,
    /// Output MCAP with densified PointCloud2, inpainted DisparityImage and CameraInfo.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Topic prefix in the output MCAP (normalised to a ROS 2 name: `/x/` → `/x`).
    #[arg(long, default_value = "/depthfill", value_parser = parse_topic_prefix)]
    out_prefix: String,
    /// Chunk compression of the output MCAP (lz4: faster, larger files).
    #[arg(long, value_enum, default_value = "zstd")]
    compression: depthfill::log::ChunkCompression,
    /// Folder for one PLY point cloud (and mesh) per frame.
    #[arg(long)]
    ply_dir: Option<PathBuf>,
    /// Stop after this many frames (at least 1).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    max_frames: Option<u64>,
    /// Write the run summary as JSON.
    #[arg(long)]
    summary_json: Option<PathBuf>,
    /// Refuse to replace existing outputs (by default a successful run replaces them).
    #[arg(long)]
    no_clobber: bool,
    /// No progress bar.
    #[arg(long)]
    no_progress: bool,
}

#[derive(Args)]
struct InpaintArgs {
    /// Disparity image: .pfm, or .png (16-bit with --png-scale, or 8-bit integer pixels).
    #[arg(long)]
    disparity: PathBuf,
    /// Mask image (8-bit: non-zero = fill; 16-bit labels with --mask-labels).
    #[arg(long)]
    mask: PathBuf,
    /// Output disparity: .pfm or .png (16-bit, --png-scale).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    common: CommonArgs,
    /// Also write the filled point cloud as binary PLY (needs --calib).
    #[arg(long, requires = "calib")]
    ply: Option<PathBuf>,
}

/// "5ms", "0.01s", "2000us", "100ns", or a bare number of seconds.
fn parse_duration_ns(s: &str) -> Result<u64, String> {
    let s = s.trim();
    let (num, scale) = if let Some(v) = s.strip_suffix("ns") {
        (v, 1.0)
    } else if let Some(v) = s.strip_suffix("us") {
        (v, 1e3)
    } else if let Some(v) = s.strip_suffix("ms") {
        (v, 1e6)
    } else if let Some(v) = s.strip_suffix('s') {
        (v, 1e9)
    } else {
        (s, 1e9)
    };
    let v: f64 = num
        .trim()
        .parse()
        .map_err(|_| format!("not a duration: {s:?} (e.g. 5ms)"))?;
    if !(v >= 0.0 && v.is_finite()) {
        return Err(format!("duration must be non-negative: {s:?}"));
    }
    Ok((v * scale).round() as u64)
}

fn parse_max_depth(s: &str) -> Result<f32, String> {
    let v: f32 = s
        .trim()
        .parse()
        .map_err(|_| format!("not a number: {s:?}"))?;
    if !(v.is_finite() && v > 0.0) {
        return Err(format!("must be a finite depth > 0 m, got {s:?}"));
    }
    Ok(v)
}

/// A ROS 2 topic prefix: absolute, no empty or trailing components, tokens of letters,
/// digits and underscores that do not start with a digit.
fn parse_topic_prefix(s: &str) -> Result<String, String> {
    let parts: Vec<&str> = s.split('/').filter(|p| !p.is_empty()).collect();
    for p in &parts {
        let ok = p.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
            && !p.starts_with(|c: char| c.is_ascii_digit());
        if !ok {
            return Err(format!(
                "{p:?} in {s:?} is not a ROS 2 name token (letters, digits, '_', not starting with a digit)"
            ));
        }
    }
    Ok(format!("/{}", parts.join("/")))
}

fn main() -> ExitCode {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("depthfill=info,warn"));
    // Colour only for a person at a terminal (https://no-color.org).
    let colour = std::io::stderr().is_terminal()
        && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty());
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(colour)
        .with_target(false)
        .init();
    // Usage errors exit 1 like every other fatal error: exit 2 means "some frames skipped".
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() {
                ExitCode::FAILURE
            } else {
                ExitCode::SUCCESS
            };
        }
    };
    if let Some(n) = cli.threads {
        // Read by rayon's pool and candle's matrix products when they first run.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    depthfill::configure_threads();
    match dispatch(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn dispatch(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Run(a) => cmd_run(a),
        Command::Inpaint(a) => cmd_inpaint(a),
        Command::Synth(a) => cmd_synth(a),
        Command::Demo(a) => cmd_demo(a),
        Command::Train(a) => cmd_train(a),
        Command::Eval(a) => cmd_eval(a),
        Command::Bench(a) => cmd_bench(a),
    }
}

fn load_calib(p: &Option<PathBuf>) -> Result<Option<StereoCamera>> {
    p.as_ref()
        .map(|p| {
            StereoCamera::load(p).with_context(|| format!("loading calibration {}", p.display()))
        })
        .transpose()
}

fn cmd_run(a: RunArgs) -> Result<ExitCode> {
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        // First signal: stop reading and finish the outputs; a second one ends at once.
        let _ = ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                std::process::exit(130);
            }
            eprintln!("interrupted: finishing the frames in flight and closing outputs");
        });
    }
    let rerun = if a.no_rerun {
        None
    } else if a.spawn {
        Some(RerunTarget::Spawn)
    } else if let Some(url) = &a.connect {
        Some(RerunTarget::Connect(url.clone()))
    } else {
        Some(RerunTarget::File(a.rrd.clone()))
    };
    let opts = RunOptions {
        input: a.log.clone(),
        assembler: AssemblerConfig {
            topics: TopicFlags {
                disparity: a.disparity_topic,
                mask: a.mask_topic,
                camera_info: a.camera_info_topic,
            },
            stamp_tolerance_ns: a.stamp_tolerance,
            pair_window_ns: a.pair_window,
            calib: load_calib(&a.common.calib)?,
            png_scale: a.common.png_scale,
            mask_labels: a.common.mask_labels.clone(),
        },
        inpainter: inpaint::from_spec(&a.common.inpainter)?,
        fill_invalid: a.common.fill_invalid,
        mesh: a.mesh,
        mesh_config: MeshConfig {
            max_depth: a.common.max_depth,
            ..MeshConfig::default()
        },
        rerun: rerun.clone(),
        out_mcap: a.out.clone(),
        out_prefix: a.out_prefix,
        compression: a.compression,
        ply_dir: a.ply_dir.clone(),
        summary_json: a.summary_json.clone(),
        no_clobber: a.no_clobber,
        progress: !a.no_progress,
        max_frames: a.max_frames,
        stop,
    };
    let summary = pipeline::run(opts).with_context(|| format!("processing {}", a.log.display()))?;
    report(&summary);
    for p in &summary.outputs {
        eprintln!("written: {}", p.display());
    }
    for p in &summary.partial_outputs {
        eprintln!(
            "nothing processed: earlier outputs untouched, this run's files are in {}",
            p.display()
        );
    }
    let unpaired = summary.unpaired_mask();
    if unpaired > 0 && a.allow_unmasked {
        tracing::info!("{unpaired} frames without a mask written unfilled (--allow-unmasked)");
    }
    Ok(if summary.frames_written == 0 {
        ExitCode::from(EXIT_NOTHING)
    } else if summary.skipped_total() > 0
        || summary.log_error.is_some()
        || (unpaired > 0 && !a.allow_unmasked)
    {
        ExitCode::from(EXIT_PARTIAL)
    } else {
        ExitCode::SUCCESS
    })
}

fn report(s: &RunSummary) {
    let secs = |k: &str| s.seconds.get(k).copied().unwrap_or(0.0);
    eprintln!(
        "frames: {} read, {} written ({} inpainted, {} unfilled), {} skipped",
        s.frames_read,
        s.frames_written,
        s.frames_filled,
        s.unfilled_total(),
        s.skipped_total()
    );
    for (reason, n) in &s.frames_unfilled {
        eprintln!("  unfilled {n} × {reason}");
    }
    if !s.unpaired_mask_stamps.is_empty() {
        let stamps: Vec<String> = s
            .unpaired_mask_stamps
            .iter()
            .map(|t| t.to_string())
            .collect();
        eprintln!(
            "  no mask within --stamp-tolerance / --pair-window for the frames stamped {} ns{} (exit 2 unless --allow-unmasked)",
            stamps.join(", "),
            if s.unpaired_mask() > stamps.len() as u64 { ", ..." } else { "" }
        );
    }
    if s.duplicate_stamps > 0 {
        eprintln!(
            "  {} frames repeat an earlier frame's stamp",
            s.duplicate_stamps
        );
    }
    for (reason, n) in &s.skipped {
        eprintln!("  skipped {n} × {reason}");
    }
    if let Some(e) = &s.log_error {
        eprintln!("log ended early: {e}");
    }
    if s.interrupted {
        eprintln!("interrupted: outputs hold the frames processed before the signal");
    }
    eprintln!(
        "points: {} ({} filled), triangles: {}, filled pixels: {}",
        s.points, s.filled_points, s.triangles, s.filled_pixels
    );
    if s.mesh_max_deviation > 0.0 {
        eprintln!(
            "adaptive mesh vs pixel surface: depth deviation max {:.2} %, mean {:.3} %",
            100.0 * s.mesh_max_deviation,
            100.0 * s.mesh_mean_deviation
        );
    }
    eprintln!(
        "seconds: read {:.2}, inpaint {:.2}, geometry {:.2}, outputs {:.2}, wall {:.2}",
        secs("read"),
        secs("inpaint"),
        secs("geometry"),
        secs("sinks"),
        secs("wall")
    );
}

fn cmd_inpaint(a: InpaintArgs) -> Result<ExitCode> {
    use depthfill::output::{self, Role};
    let mut roles = vec![
        Role {
            role: "--disparity",
            path: &a.disparity,
        },
        Role {
            role: "--mask",
            path: &a.mask,
        },
        Role {
            role: "--out",
            path: &a.out,
        },
    ];
    if let Some(p) = &a.ply {
        roles.push(Role {
            role: "--ply",
            path: p,
        });
    }
    output::check_input(&a.disparity)?;
    output::check_input(&a.mask)?;
    output::check_distinct(&roles)?;
    let d = disparity::read_disparity(&a.disparity, a.common.png_scale)?;
    let mask = disparity::read_mask(&a.mask, &a.common.mask_labels)?;
    if !mask.same_size(&d) {
        bail!(
            "{}: mask is {}×{}, disparity {} is {}×{}",
            a.mask.display(),
            mask.width,
            mask.height,
            a.disparity.display(),
            d.width,
            d.height
        );
    }
    let cam = load_calib(&a.common.calib)?;
    let inpainter = inpaint::from_spec(&a.common.inpainter)?;
    let hole = pipeline::hole_mask(&d, Some(&mask), a.common.fill_invalid).expect("mask given");
    let t = std::time::Instant::now();
    let (filled, filled_px) = pipeline::fill(inpainter.as_ref(), &d, &hole)?;
    let secs = t.elapsed().as_secs_f64();
    let unfilled = hole
        .data
        .iter()
        .zip(&filled.data)
        .filter(|(h, v)| **h != 0 && **v <= 0.0)
        .count();
    let staged = output::StagedFile::new(&a.out, false)?;
    disparity::write_disparity(staged.path(), &filled, a.common.png_scale)?;
    staged.commit()?;
    eprintln!(
        "{}: filled {} of {} hole pixels in {:.3} s with {} → {}",
        a.disparity.display(),
        hole.count() - unfilled,
        hole.count(),
        secs,
        inpainter.name(),
        a.out.display()
    );
    if let (Some(ply), Some(cam)) = (&a.ply, cam) {
        let cloud = geometry::reproject(&filled, &cam, Some(&filled_px), a.common.max_depth);
        let staged = output::StagedFile::new(ply, false)?;
        depthfill::sinks::ply::write_cloud(staged.path(), &cloud)?;
        staged.commit()?;
        eprintln!(
            "{}: {} points ({} filled)",
            ply.display(),
            cloud.len(),
            cloud.filled_count()
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn frame_bar(n: usize, what: &str) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    if !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    indicatif::ProgressBar::new(n as u64).with_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what} {{bar:40}} {{pos}}/{{len}} frames  {{per_sec}}  ETA {{eta}}"
        ))
        .expect("valid template"),
    )
}

fn cmd_synth(a: SynthArgs) -> Result<ExitCode> {
    use depthfill::synth::{self, Sequence, SynthConfig};
    let cfg = SynthConfig {
        width: a.width,
        height: a.height,
        frames: a.frames,
        seed: a.split.seed_offset() + a.seed,
        fps: a.fps,
        speed: a.speed,
        ..SynthConfig::default()
    };
    let seq = Sequence::new(cfg)?;
    let t = std::time::Instant::now();
    if let Some(p) = &a.out {
        let bar = frame_bar(a.frames, "synth");
        synth::write_mcap(p, &seq, |i| bar.set_position(i as u64))?;
        bar.finish_and_clear();
        eprintln!(
            "{}: {} frames {}×{} (scene seed {})",
            p.display(),
            a.frames,
            a.width,
            a.height,
            seq.cfg.seed
        );
    }
    if let Some(d) = &a.dataset {
        let bar = frame_bar(a.frames, "dataset");
        synth::write_dataset(d, a.split, &seq, |i| bar.set_position(i as u64))?;
        bar.finish_and_clear();
        eprintln!("{}/{}: {} frames", d.display(), a.split.name(), a.frames);
    }
    eprintln!("{:.1} s", t.elapsed().as_secs_f64());
    Ok(ExitCode::SUCCESS)
}

fn cmd_demo(a: DemoArgs) -> Result<ExitCode> {
    use depthfill::synth::{self, Sequence, Split, SynthConfig};
    std::fs::create_dir_all(&a.dir).with_context(|| format!("creating {}", a.dir.display()))?;
    let input = a.dir.join("demo.mcap");
    let seq = Sequence::new(SynthConfig {
        width: a.width,
        height: a.height,
        frames: a.frames,
        seed: Split::Test.seed_offset(),
        ..SynthConfig::default()
    })?;
    let bar = frame_bar(a.frames, "synth");
    synth::write_mcap(&input, &seq, |i| bar.set_position(i as u64))?;
    bar.finish_and_clear();
    eprintln!(
        "synthesised {} ({} frames {}×{})",
        input.display(),
        a.frames,
        a.width,
        a.height
    );
    cmd_run(RunArgs::parse_from_args(&input, &a))
}

impl RunArgs {
    fn parse_from_args(input: &std::path::Path, a: &DemoArgs) -> RunArgs {
        let mut args: Vec<std::ffi::OsString> = vec!["run".into(), input.into()];
        args.extend(["--inpainter".into(), a.inpainter.clone().into()]);
        args.extend(["--out".into(), a.dir.join("demo_filled.mcap").into()]);
        args.extend(["--rrd".into(), a.dir.join("demo.rrd").into()]);
        #[derive(Parser)]
        struct Wrapper {
            #[command(subcommand)]
            c: Command,
        }
        match Wrapper::parse_from(std::iter::once("depthfill".into()).chain(args)).c {
            Command::Run(r) => r,
            _ => unreachable!("parsed a run command"),
        }
    }
}

fn cmd_train(a: TrainArgs) -> Result<ExitCode> {
    use depthfill::inpaint::gan::train::{self, Source, TrainConfig};
    use depthfill::inpaint::gan::Config;
    let model = Config::variant(&a.variant, a.width, a.size).with_context(|| {
        format!(
            "unknown variant {:?}: expected ca, ca-vl, sa-vl or full",
            a.variant
        )
    })?;
    if !a.size.is_multiple_of(16) || a.width < 2 {
        bail!("--size must be a multiple of 16 and --width at least 2");
    }
    let source = match &a.data {
        Some(d) => Source::Folder(d.clone()),
        None => Source::Synth {
            scenes: a.synth_scenes,
            width: a.synth_width,
            height: a.synth_width / 2,
            split: depthfill::synth::Split::Train,
        },
    };
    let mut cfg = TrainConfig::new(model, source, a.out.clone());
    cfg.steps = a.steps;
    cfg.batch = a.batch;
    cfg.lr = a.lr;
    cfg.seed = a.seed;
    cfg.checkpoint_every = a.checkpoint_every.max(1);
    cfg.resume = a.resume;
    cfg.hflip = a.hflip;
    cfg.rrd = a.rrd.clone();
    let bar = frame_bar(a.steps, "train");
    let t = std::time::Instant::now();
    train::train(cfg, |step, l| {
        bar.set_position(step as u64);
        bar.set_message(format!("l1 {:.4} vl {:.4} d {:.4}", l.l1, l.vl, l.d));
        if step % 50 == 0 && bar.is_hidden() {
            tracing::info!(
                "step {step}: l1 {:.4} (hole {:.4}) vl {:.4} adv {:.4} d {:.4} gp {:.4}",
                l.l1,
                l.l1_hole,
                l.vl,
                l.adv,
                l.d,
                l.gp
            );
        }
    })?;
    bar.finish_and_clear();
    eprintln!(
        "trained to step {} in {:.0} s; model: {}",
        a.steps,
        t.elapsed().as_secs_f64(),
        a.out.join("latest/generator.safetensors").display()
    );
    Ok(ExitCode::SUCCESS)
}

fn cmd_eval(a: EvalArgs) -> Result<ExitCode> {
    use depthfill::eval::{self, metrics};
    let methods = a
        .methods
        .iter()
        .map(|m| inpaint::from_spec(m))
        .collect::<depthfill::Result<Vec<_>>>()?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut datasets: Vec<(String, Vec<eval::Case>)> = vec![(
        format!(
            "synth {} split ({} scenes × {} frames, {}×{}, obstacle masks)",
            a.split.name(),
            a.synth_scenes,
            a.synth_frames,
            a.width,
            a.height
        ),
        eval::synth_cases(a.split, a.synth_scenes, a.synth_frames, a.width, a.height)?,
    )];
    if let Some(mb) = &a.middlebury {
        let gt = disparity::read_pfm(&mb.join("disp0.pfm"))?;
        for side in [64usize, 128] {
            datasets.push((
                format!(
                    "{} ({} random {side}×{side} holes, seed {})",
                    mb.display(),
                    a.holes,
                    a.seed
                ),
                eval::random_hole_cases(&gt, side, a.holes, a.seed + side as u64),
            ));
        }
    }
    let mut md = format!(
        "## Evaluation\n\nHole pixels with ground truth only. Disparity histograms: {} bins over [{}, {}) px; normal histograms: {} bins over [−1, 1] for x and y; ε = {:e}; log base 2. VE = mean |n_gen − n_true| per component.\n\n",
        metrics::DEPTH_BINS, metrics::DEPTH_RANGE.0, metrics::DEPTH_RANGE.1, metrics::NORMAL_BINS, metrics::EPS
    );
    let mut json = serde_json::Map::new();
    for (k, (name, cases)) in datasets.iter().enumerate() {
        eprintln!("{name}: {} cases", cases.len());
        let tag = format!("dataset{k}");
        let reports = eval::evaluate(&methods, cases, Some((&a.out, &tag, 3)))?;
        md += &metrics::markdown(name, &reports);
        md += &format!(
            "\nFigures: `{tag}_panel_N.png` (top: input with the hole black | {} | ground truth; bottom: |error| in the hole, 0–4 px), `{tag}_hist_*.png` (grey: true, orange: generated disparity histogram, {} bins over [{}, {}) px).\n\n",
            methods.iter().map(|m| m.name()).collect::<Vec<_>>().join(" | "),
            metrics::DEPTH_BINS, metrics::DEPTH_RANGE.0, metrics::DEPTH_RANGE.1
        );
        json.insert(name.clone(), serde_json::to_value(&reports)?);
    }
    std::fs::write(
        a.out.join("results.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    std::fs::write(a.out.join("results.md"), &md)?;
    print!("{md}");
    Ok(ExitCode::SUCCESS)
}

fn cmd_bench(a: BenchArgs) -> Result<ExitCode> {
    let tmp;
    let work_dir = match &a.work_dir {
        Some(d) => d.clone(),
        None => {
            tmp = tempfile::tempdir().context("creating a scratch folder")?;
            tmp.path().to_path_buf()
        }
    };
    let model = inpaint::resolve_model(&a.model.to_string_lossy());
    let cfg = depthfill::bench::BenchConfig {
        exe: std::env::current_exe().context("locating the depthfill binary")?,
        work_dir,
        model,
        frames: a.frames,
        rss_frames: (a.rss_frames[0], a.rss_frames[1]),
        rss_small_frames: (a.rss_small_frames[0], a.rss_small_frames[1]),
        budget: std::time::Duration::from_secs_f64(a.budget),
    };
    let bar = indicatif::ProgressBar::new_spinner();
    bar.enable_steady_tick(std::time::Duration::from_millis(200));
    let figures = depthfill::bench::run(&cfg, |stage| bar.set_message(stage.to_string()))?;
    bar.finish_and_clear();
    let text = serde_json::to_string_pretty(&figures)?;
    println!("{text}");
    if let Some(p) = &a.json {
        std::fs::write(p, text + "\n").with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}
