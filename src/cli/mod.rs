//! The command line's arguments (clap) and the table of exit statuses; the commands are in
//! [`commands`].

mod commands;
mod fleet;

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};

use depthfill::disparity::{self, PngScale};
use depthfill::geometry::{self, MeshConfig, MeshMode};
use depthfill::inpaint::{self, InpainterSpec};
use depthfill::log::{AssemblerConfig, TopicFlags};
use depthfill::pipeline::{self, RunOptions, RunSummary};
use depthfill::sinks::rerun::RerunTarget;
use depthfill::StereoCamera;

/// The shipped model, relative to the working directory (the repository root).
const DEFAULT_INPAINTER: &str = "gan:models/depthfill-urban-v2.safetensors";

/// clap's view of a library enum: the same variants, converted where the command uses them,
/// so the library carries no command-line derives.
macro_rules! cli_enum {
    ($name:ident => $lib:ident { $($(#[$doc:meta])* $v:ident),+ $(,)? }) => {
        #[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
        pub(crate) enum $name {
            $($(#[$doc])* $v),+
        }
        impl From<$name> for $lib {
            fn from(v: $name) -> Self {
                match v {
                    $($name::$v => $lib::$v),+
                }
            }
        }
    };
}

use depthfill::geometry::MeshMode as LibMeshMode;
use depthfill::log::ChunkCompression;
use depthfill::synth::texture::Look;
use depthfill::synth::{Split, SynthInput};

cli_enum!(MeshArg => LibMeshMode {
    /// No mesh.
    None,
    /// Two triangles per pixel quad.
    Grid,
    /// spade triangulation with few vertices.
    Adaptive,
});
cli_enum!(CompressionArg => ChunkCompression { Zstd, Lz4, None });
cli_enum!(SplitArg => Split { Train, Val, Test });
cli_enum!(SynthInputArg => SynthInput {
    /// Exact disparity with drawn artefacts (occlusion bands, noise, speckles).
    Noise,
    /// Semi-global matching of the rendered image pair.
    Matcher,
});
cli_enum!(LookArg => Look {
    /// The training looks.
    Day,
    /// Dark, low contrast, heavy sensor noise.
    Dusk,
});
cli_enum!(PngScaleArg => PngScale {
    /// d = (p − 1) / 256 for p > 0, p = 0 invalid.
    Cityscapes,
    /// d = p / 256, p = 0 invalid.
    Kitti,
});

/// Every exit status of every command: the one table (README, `--help`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub(crate) enum Exit {
    /// Everything was processed.
    Success = 0,
    /// A fatal error: bad options, an unreadable or non-regular input, an output that is the
    /// input or another output, a failing output.
    Fatal = 1,
    /// Some frames skipped, frames without their mask (unless `--allow-unmasked`), or the log
    /// ended early; the rest was processed.
    Partial = 2,
    /// Not a single frame could be processed.
    Nothing = 3,
    /// A manifest, or the line of it a unit needs, that does not parse.
    BadManifest = 4,
    /// A unit index beyond the manifest, or none given.
    BadIndex = 5,
    /// Object storage: no credentials for the scheme, an unreachable store, a read or upload
    /// that failed after its retries.
    Storage = 6,
    /// The unit's input (or model) changed since planning.
    InputChanged = 7,
}

impl Exit {
    /// The status of a failed command: the fleet and storage errors have their own.
    pub(crate) fn of_error(e: &anyhow::Error) -> Exit {
        use depthfill::fleet::FleetError;
        for cause in e.chain() {
            let fleet = cause
                .downcast_ref::<FleetError>()
                .or(match cause.downcast_ref() {
                    Some(depthfill::Error::Fleet(f)) => Some(f),
                    _ => None,
                });
            match fleet {
                Some(FleetError::BadManifest { .. }) => return Exit::BadManifest,
                Some(FleetError::BadIndex { .. }) => return Exit::BadIndex,
                Some(FleetError::InputChanged { .. }) => return Exit::InputChanged,
                None => {}
            }
            if cause
                .downcast_ref::<depthfill::storage::StorageError>()
                .is_some()
                || matches!(cause.downcast_ref(), Some(depthfill::Error::Storage(_)))
            {
                return Exit::Storage;
            }
        }
        Exit::Fatal
    }
}

impl From<Exit> for ExitCode {
    fn from(e: Exit) -> ExitCode {
        ExitCode::from(e as u8)
    }
}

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
failing output); fleet units: 4 a manifest line that does not parse, 5 a unit index out of \
range, 6 object storage (no credentials, unreachable, a read or upload failed after retries), \
7 the input changed since planning."
)]
pub(crate) struct Cli {
    /// Worker threads for the parallel parts (default: one per core).
    #[arg(long, global = true)]
    pub(crate) threads: Option<usize>,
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
depthfill run cameras.mcap --left-topic /stereo/left/image_rect --right-topic /stereo/right/image_rect\n  \
depthfill run drive.mcap --pair-window 3s --allow-unmasked --no-clobber --out filled.mcap\n  \
depthfill run drive.mcap --fusion-window 5 --pose-source icp --out filled.mcap\n  \
depthfill run drive.mcap --image-topic /stereo/left/image_rect --out filled.mcap\n  \
depthfill run drive.mcap --trust-log-poses --out filled.mcap\n  \
depthfill run drive.mcap --mask-topic /seg/instances --mask-labels 24,26 --mask-grow 3\n  \
depthfill run s3://fleet/logs/drive.mcap --start 30s --end 90s --out part.mcap --no-rerun\n  \
depthfill run --manifest units.jsonl --index 3    # one unit of `depthfill plan`")]
    Run(Box<RunArgs>),
    /// Cut logs into work units for a batch engine (one JSON line each), from their
    /// summaries alone.
    #[command(after_help = "Examples:\n  \
depthfill plan drive1.mcap drive2.mcap --outputs out/ --out units.jsonl\n  \
depthfill plan s3://fleet/logs/2026-12-01/ --outputs s3://fleet/depthfill/ --window 60 \\\n      \
--out s3://fleet/depthfill/units.jsonl -- --fusion-window 5 --inpainter classical:harmonic\n  \
depthfill plan logs/ --outputs out/ --dry-run\n\n\
Options after `--` are `depthfill run` options that every unit uses (output locations are \
the plan's). Then each task runs one unit: depthfill run --manifest units.jsonl --index N \
(N from JOB_COMPLETION_INDEX, SLURM_ARRAY_TASK_ID or AWS_BATCH_JOB_ARRAY_INDEX when not \
given). See examples/fleet/ for Ray, Kubernetes, Slurm and AWS Batch.")]
    Plan(fleet::PlanArgs),
    /// Merge unit summaries into a fleet report (JSON and a Markdown table).
    #[command(after_help = "Examples:\n  \
depthfill report --manifest units.jsonl --json fleet.json --markdown fleet.md\n  \
depthfill report out/drive1/*/summary.json")]
    Report(fleet::ReportArgs),
    /// Inpaint one disparity image (PFM or PNG) with a mask image.
    #[command(after_help = "Examples:\n  \
depthfill inpaint --disparity disp0.pfm --mask mask.png --out filled.pfm\n  \
depthfill inpaint --disparity disp.png --png-scale cityscapes --mask labels.png \\\n      \
--mask-labels 26,27 --out filled.png --calib camera.json --ply filled.ply")]
    Inpaint(InpaintArgs),
    /// Match one rectified stereo pair (semi-global matching) to a left disparity image.
    #[command(after_help = "Examples:\n  \
depthfill stereo --left left.png --right right.png --calib calib_cam_to_cam.txt --out disp.pfm\n  \
depthfill stereo --left im0.png --right im1.png --disparities 64 --out disp.png \\\n      \
--confidence conf.png\n\n\
Output: .pfm (float, Middlebury layout) or .png (16-bit, --png-scale); 0 = no trustworthy match. \
The confidence image is 8-bit (255 = the winning cost beats every other disparity by 100 %).")]
    Stereo(StereoArgs),
    /// Judge the stereo matcher: D1, density and MAE on real frames and synth pairs, beside
    /// OpenCV StereoSGBM (through eval/stereo_reference.py, when Python has OpenCV).
    #[command(
        name = "eval-stereo",
        after_help = "Examples:\n  \
depthfill eval-stereo --real data/kitti2015-000005 --real data/middlebury-motorcycle\n  \
depthfill eval-stereo --synth-scenes 5 --out eval/stereo --python .venv/bin/python\n\n\
A real folder holds a KITTI frame (left.png, right.png, gt_disp.png) or a Middlebury scene \
(im0.png, im1.png, disp0.pfm). Synth pairs are judged against the exact disparity of what the \
camera sees."
    )]
    EvalStereo(EvalStereoArgs),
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
depthfill train --out runs/mb --data path/to/pfm_folder --variant ca\n  \
depthfill train --out runs/mine --init models/depthfill-urban-v2.safetensors \\\n      \
--from-log drive1.mcap drive2.mcap --holdout 5 --steps 400 --lr 5e-5\n\n\
Data: synth scenes of the train split rendered on the fly (default); --data DIR: a synth \
dataset split folder (disparity/, ground_truth/, mask/), Cityscapes 16-bit disparity PNGs or \
Middlebury PFMs (random rectangle and stroke holes, original values as ground truth); or \
--from-log: your own logs, self-supervised (holes over measured pixels outside obstacles).")]
    Train(TrainArgs),
    /// Compare inpainters on the same holes with the paper's metrics (JSON + Markdown).
    #[command(after_help = "Examples:\n  \
depthfill eval --out eval/\n  \
depthfill eval --methods gan:models/depthfill-urban-v2.safetensors,classical:harmonic \\\n      \
--middlebury path/to/middlebury/Motorcycle\n  \
depthfill eval --synth-scenes 0 --log drive1.mcap --holdout 5 \\\n      \
--methods gan:runs/mine/latest/generator.safetensors,gan:models/depthfill-urban-v2.safetensors\n\n\
Datasets: the synth test split (obstacle masks, exact hidden background); with --middlebury, \
seeded random 64×64 and 128×128 holes over valid ground truth; with --kitti, car-sized boxes \
of static background with LiDAR truth; with --log, boxes over the measured pixels of a log's \
held-out frames, the measurement as truth.")]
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
        default_value = concat!(
            "gan:models/depthfill-urban-v2.safetensors,",
            "classical:harmonic,classical:telea,classical:row"
        )
    )]
    methods: Vec<InpainterSpec>,
    /// Output folder for results.json and results.md.
    #[arg(long, default_value = "eval")]
    out: PathBuf,
    /// Folder for the full-size panels and histograms (default: the --out folder).
    #[arg(long)]
    figures: Option<PathBuf>,
    /// Synth split to evaluate on: `test` for reported figures, `val` for choosing among
    /// checkpoints without looking at the test scenes.
    #[arg(long, value_enum, default_value = "test")]
    split: SplitArg,
    /// Synth scenes (test: seeds 2000000.., val: 1000000..) and frames per scene; 0 for
    /// real data only.
    #[arg(long, default_value_t = 8)]
    synth_scenes: usize,
    #[arg(long, default_value_t = 2)]
    synth_frames: usize,
    /// Input disparity of the synth cases: `noise` (drawn artefacts) or `matcher` (our
    /// matcher on the rendered image pair).
    #[arg(long, value_enum, default_value = "noise")]
    synth_input: SynthInputArg,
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
    /// KITTI frames (left.png, right.png, gt_disp.png, calib.txt): input from OpenCV
    /// StereoSGBM and from our matcher, 4 car-sized boxes of static background per seed
    /// (3 seeds), LiDAR truth; repeatable.
    #[arg(long)]
    kitti: Vec<PathBuf>,
    /// Python with OpenCV for the SGBM input of --kitti (default: $DEPTHFILL_PYTHON, else
    /// python3).
    #[arg(long)]
    python: Option<PathBuf>,
    /// The OpenCV reference script.
    #[arg(long, default_value = "eval/stereo_reference.py")]
    reference: PathBuf,
    /// Logs to evaluate on, self-supervised: boxes over the measured pixels (outside
    /// obstacles) of every --holdout-th frame, the measurement as truth (repeatable).
    #[arg(long)]
    log: Vec<PathBuf>,
    /// With --log: which frames (every K-th), as held out by `train --holdout K`.
    #[arg(long, default_value_t = 5)]
    holdout: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Temporal fusion on synth sequences with varied camera motion (split as --split):
    /// share and error of the pixels filled from other frames, hole MAE of fusion then the
    /// first --methods inpainter against that inpainter alone, ICP's pose error against the
    /// exact poses. 0 sequences: not run.
    #[arg(long, default_value_t = 0)]
    fusion_scenes: usize,
    #[arg(long, default_value_t = 30)]
    fusion_frames: usize,
    #[arg(long, default_value_t = 1242)]
    fusion_width: usize,
    #[arg(long, default_value_t = 375)]
    fusion_height: usize,
    #[arg(long, default_value_t = 10)]
    fusion_window: usize,
    /// Input disparity of the fusion sequences (as --synth-input); `matcher` fattens the
    /// obstacles' outlines as a real matcher does.
    #[arg(long, value_enum, default_value = "noise")]
    fusion_input: SynthInputArg,
    /// As `run --fusion-require-agreement`.
    #[arg(long)]
    fusion_require_agreement: bool,
    /// As `run --trust-log-poses`.
    #[arg(long)]
    trust_log_poses: bool,
    /// Ego-motion of the fusion runs (as `run --pose-source`).
    #[arg(long, value_enum, default_value = "auto")]
    pose_source: depthfill::pose::PoseSource,
}

#[derive(Args)]
struct TrainArgs {
    /// Output folder: latest/ checkpoint, generator_stepN.safetensors snapshots, losses.csv.
    #[arg(long)]
    out: PathBuf,
    /// Paper variant: ca (contextual attention only), ca-vl (+ vectorial loss), sa-vl
    /// (+ surface attention), full (+ surface discrimination).
    #[arg(long, default_value = "full", value_parser = ["ca", "ca-vl", "sa-vl", "full"])]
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
    #[arg(long, conflicts_with = "from_log")]
    data: Option<PathBuf>,
    /// Fine-tune on your own logs, self-supervised: holes over measured pixels outside the
    /// obstacles, the measurement as target (repeatable; image-only logs are matched).
    #[arg(long, num_args = 1..)]
    from_log: Vec<PathBuf>,
    /// With --from-log: keep every K-th frame out of training, as the validation set (and
    /// for `depthfill eval --log LOG --holdout K`).
    #[arg(long, default_value_t = 0)]
    holdout: u64,
    /// Start from this model (its configuration replaces --variant, --width, --size and
    /// --prior); the shipped model's path works in an installed binary too.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Synth scenes in the pool (4 frames each).
    #[arg(long, default_value_t = 150)]
    synth_scenes: usize,
    /// Synth render width (height is half).
    #[arg(long, default_value_t = 512)]
    synth_width: usize,
    /// Input disparity of the synth training pool: `noise` (drawn artefacts) or `matcher`
    /// (our matcher on rendered, textured image pairs); a list such as `noise,matcher`
    /// takes them in turn, scene by scene.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "noise")]
    synth_input: Vec<SynthInputArg>,
    /// Residual model: the network corrects the harmonic fill of each crop (an extra input
    /// channel) instead of painting the hole from nothing.
    #[arg(long)]
    prior: bool,
    /// Normalise each crop by the 1st–99th percentiles of its context instead of its
    /// extremes, so that a matcher's few wild values do not squeeze the scene; with --init it
    /// switches this on over the initial model's configuration.
    #[arg(long)]
    robust_norm: bool,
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
    split: SplitArg,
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
    /// Input disparity: `noise` (exact disparity with drawn artefacts) or `matcher` (our
    /// semi-global matcher on the rendered, textured image pair).
    #[arg(long, value_enum, default_value = "noise")]
    input: SynthInputArg,
    /// Also render the left and right camera images (always with --input matcher): image
    /// topics in the log, left/ and right/ in the dataset.
    #[arg(long)]
    images: bool,
    /// Look of the rendered images: `day` (the training looks) or `dusk` (dark, low
    /// contrast, heavy sensor noise: a domain no shipped model was trained on).
    #[arg(long, value_enum, default_value = "day")]
    look: LookArg,
    /// Camera motion: `straight` (level, constant speed: the datasets' motion) or `varied`
    /// (weaving heading, pitch and roll, changing speed). The exact pose goes on `/tf`.
    #[arg(long, value_enum, default_value = "straight")]
    motion: depthfill::synth::Motion,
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
    #[arg(long, default_value = "models/depthfill-urban-v2.safetensors")]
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
    /// Python with OpenCV for the StereoSGBM reference timing (default: $DEPTHFILL_PYTHON;
    /// without one the reference is left out).
    #[arg(long)]
    python: Option<PathBuf>,
    /// The reference script.
    #[arg(long, default_value = "eval/stereo_reference.py")]
    stereo_reference: PathBuf,
    /// Only the stereo matching figures.
    #[arg(long, conflicts_with = "only_inpaint")]
    only_stereo: bool,
    /// Only the inpainting-stage figures (harmonic fill, the model, the model behind the
    /// ring self-check, on one 1242×375 frame with three holes).
    #[arg(long)]
    only_inpaint: bool,
}

#[derive(Args)]
struct DemoArgs {
    /// Folder for demo.mcap (input), demo_filled.mcap (output) and demo.rrd.
    #[arg(long, default_value = "demo")]
    dir: PathBuf,
    #[arg(long, default_value_t = 30)]
    frames: usize,
    /// Frame size (the rig is scaled from Cityscapes' 2048×1024); 640×320 keeps demo.rrd near 60 MB.
    #[arg(long, default_value_t = 640)]
    width: usize,
    #[arg(long, default_value_t = 320)]
    height: usize,
    /// Inpainting method.
    #[arg(long, default_value = DEFAULT_INPAINTER)]
    inpainter: InpainterSpec,
}

#[derive(Args)]
struct CommonArgs {
    /// Inpainting method: gan:MODEL.safetensors, classical:harmonic, classical:telea,
    /// classical:row, none (obstacles removed, not filled), or check:METHOD (per hole region,
    /// METHOD or harmonic fill, whichever predicts the region's ring of measured pixels better).
    #[arg(long, default_value = DEFAULT_INPAINTER)]
    inpainter: InpainterSpec,
    /// Also fill pixels without a measurement, not only the masked obstacles.
    #[arg(long)]
    fill_invalid: bool,
    /// Scale of 16-bit disparity (PNG files, 16UC1 images).
    #[arg(long, value_enum, default_value = "kitti")]
    png_scale: PngScaleArg,
    /// Label ids that form the mask in 16-bit instance/label images (default: any non-zero).
    #[arg(long, value_delimiter = ',')]
    mask_labels: Vec<u16>,
    /// Grow each obstacle mask by this many pixels before it is filled. A mask that falls
    /// short of its obstacle's outline leaves the obstacle's rim on the hole's edge, and every
    /// fill meets the edge, so it takes on the obstacle: on synth streets masks 2 px short
    /// raised the GAN's hole MAE 6-fold. Grow by what the masks fall short, plus what the
    /// matcher fattens outlines by.
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u16).range(0..=64))]
    mask_grow: u16,
    /// Calibration file (Cityscapes JSON, KITTI calib_cam_to_cam.txt, Middlebury calib.txt,
    /// ROS camera_info YAML); overrides calibration in the log.
    #[arg(long)]
    calib: Option<PathBuf>,
    /// Points farther than this (metres) are dropped; finite and > 0.
    #[arg(long, default_value_t = 80.0, value_parser = parse_max_depth)]
    max_depth: f32,
}

#[derive(Args)]
pub(crate) struct RunArgs {
    /// Input MCAP log: a path, or an s3://, gs://, az://, http(s):// or file:// URI.
    #[arg(required_unless_present = "manifest")]
    log: Option<String>,
    /// Only the frames from this log time on: ns, or seconds from the log's start with an
    /// `s` suffix (`12.5s`). Fusion still reads the frames just before it.
    #[arg(long, value_parser = parse_log_time, conflicts_with = "manifest")]
    start: Option<LogTime>,
    /// Only the frames before this log time (half-open; as --start).
    #[arg(long, value_parser = parse_log_time, conflicts_with = "manifest")]
    end: Option<LogTime>,
    /// Run one work unit of a manifest written by `depthfill plan` (path or URI); its
    /// settings and output locations are the plan's.
    #[arg(long, conflicts_with_all = ["out", "ply_dir", "summary_json", "spawn", "connect", "max_frames"])]
    manifest: Option<String>,
    /// The unit's line in the manifest, from 0 (default: $JOB_COMPLETION_INDEX,
    /// $SLURM_ARRAY_TASK_ID or $AWS_BATCH_JOB_ARRAY_INDEX).
    #[arg(long, requires = "manifest")]
    index: Option<usize>,
    /// Redo a unit whose outputs are already complete.
    #[arg(long, requires = "manifest")]
    force: bool,
    #[command(flatten)]
    store: StoreArgs,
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
    /// Match the left and right camera images into disparity, even when the log has a
    /// disparity topic (a log without one is matched anyway).
    #[arg(long)]
    stereo: bool,
    /// Left camera image topic (default: an image topic named *left*, *rect* preferred, and of
    /// image_rect and image_rect_color the colour one).
    #[arg(long)]
    left_topic: Option<String>,
    /// Right camera image topic (default: an image topic named *right*, *rect* preferred, and
    /// of image_rect and image_rect_color the colour one).
    #[arg(long)]
    right_topic: Option<String>,
    /// The left camera's rectified images in a log whose disparity is given: the ego-motion
    /// of the fusion stage is then taken from them, and points get their colours (default:
    /// the one image topic named *left* and *rect*, if there is one; of image_rect and
    /// image_rect_color, the colour one).
    #[arg(long)]
    image_topic: Option<String>,
    /// Take the camera images as rectified even though their CameraInfo has a distortion
    /// D ≠ 0 or a rotation R ≠ I (image_rect topics often keep the raw camera's CameraInfo).
    #[arg(long)]
    assume_rectified: bool,
    #[command(flatten)]
    matcher: MatcherArgs,
    /// Largest header-stamp difference for a mask to pair with a disparity, inclusive (e.g.
    /// 5ms, 0.01s).
    #[arg(long, default_value = "5ms", value_parser = parse_duration_ns)]
    stamp_tolerance: u64,
    /// How long (log time) a frame waits for its mask, and a mask for its frame (e.g. 2s,
    /// 500ms); masks recorded later than this after their frame are not paired.
    #[arg(long, default_value = "2s", value_parser = parse_duration_ns)]
    pair_window: u64,
    /// Temporal fusion: hole pixels are first filled from what the K frames before and after
    /// measured, where they agree; only the rest is inpainted. Outputs are delayed by K
    /// frames; 0 turns fusion off.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u16).range(0..=60))]
    fusion_window: u16,
    /// Fuse only pixels that two neighbours saw alike. By default a pixel that one neighbour
    /// alone saw takes that view (where several saw it, two must agree).
    #[arg(long)]
    fusion_require_agreement: bool,
    /// Where the ego-motion for fusion comes from: `auto` (the log's /tf, else odometry,
    /// else a PoseStamped topic, else estimated), `tf`, `odom`, `icp` (estimated from the
    /// frames: the left camera images' corners where the log has camera images, else ICP on
    /// the disparity), or `none` (no fusion). Log poses are checked against the estimate and
    /// set aside, with a warning, when they disagree.
    #[arg(long, value_enum, default_value = "auto")]
    pose_source: depthfill::pose::PoseSource,
    /// Use the log's poses as they are, without the check (the estimate still gives the
    /// steps the log has no pose for). For logs with good localisation and disparity from a
    /// matcher but no camera images: on such disparity ICP settles short of the step, and the
    /// check can set exact poses aside.
    #[arg(long)]
    trust_log_poses: bool,
    /// Exit 0 even when frames of a log with a mask topic got no mask (segmentation at a
    /// lower rate than disparity); they are written unfilled and counted either way.
    #[arg(long)]
    allow_unmasked: bool,
    /// Meshing: none, grid (two triangles per pixel quad) or adaptive (spade, few vertices).
    #[arg(long, value_enum, default_value = "adaptive")]
    mesh: MeshArg,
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
    compression: CompressionArg,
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

/// Retries of object-storage requests.
#[derive(Args, Clone, Copy)]
pub(crate) struct StoreArgs {
    /// Retries of a failed object-storage request (server errors, dropped connections).
    #[arg(long, default_value_t = 5, env = "DEPTHFILL_STORE_RETRIES")]
    pub(crate) store_retries: usize,
    /// Give up retrying a request after this long (e.g. 300s, 30s).
    #[arg(long, default_value = "120s", value_parser = parse_duration_ns, env = "DEPTHFILL_STORE_RETRY_TIMEOUT")]
    pub(crate) store_retry_timeout: u64,
}

impl StoreArgs {
    pub(crate) fn options(&self) -> depthfill::storage::StoreOptions {
        depthfill::storage::StoreOptions {
            retries: self.store_retries,
            retry_timeout: std::time::Duration::from_nanos(self.store_retry_timeout),
        }
    }
}

/// A log time given on the command line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum LogTime {
    Ns(u64),
    /// Seconds after the log's first message.
    FromStart(f64),
}

/// `1700000000123456789` (ns) or `12.5s` (seconds from the log's start).
fn parse_log_time(s: &str) -> Result<LogTime, String> {
    let s = s.trim();
    if let Some(v) = s.strip_suffix('s') {
        let v: f64 = v
            .parse()
            .map_err(|_| format!("{s:?}: expected ns, or seconds from the log start with `s`"))?;
        if !(v.is_finite() && v >= 0.0) {
            return Err(format!("{s:?}: must be a non-negative number of seconds"));
        }
        return Ok(LogTime::FromStart(v));
    }
    s.parse::<u64>()
        .map(LogTime::Ns)
        .map_err(|_| format!("{s:?}: expected ns, or seconds from the log start with `s`"))
}

#[derive(Args)]
pub(crate) struct MatcherArgs {
    /// Disparities searched, 0..N (rounded up to a multiple of 16; default: 128 at 1242 px
    /// wide, scaled with the width).
    #[arg(long)]
    pub(crate) disparities: Option<usize>,
    /// Aggregation paths: 4 (horizontal, vertical) or 8 (and diagonals).
    #[arg(long, default_value_t = 4, value_parser = parse_paths)]
    pub(crate) paths: usize,
    /// Census costs are summed over a (2·R + 1)² window before aggregation (0: none).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u8).range(0..=3))]
    pub(crate) cost_radius: u8,
    /// Penalty for 1 px disparity steps between neighbours (census cost units, 0–62).
    #[arg(long, default_value_t = 10)]
    pub(crate) p1: u16,
    /// Penalty for larger steps.
    #[arg(long, default_value_t = 120)]
    pub(crate) p2: u16,
    /// Uniqueness margin in percent: a winner must beat every other disparity by this much.
    #[arg(long, default_value_t = 10)]
    pub(crate) uniqueness: u32,
    /// Largest left-right disagreement (px) a match may have.
    #[arg(long, default_value_t = 1)]
    pub(crate) lr_max_diff: u16,
    /// Regions of similar disparity smaller than this many pixels are removed (0: off).
    #[arg(long, default_value_t = 100)]
    pub(crate) speckle_size: usize,
}

#[derive(Args)]
struct EvalStereoArgs {
    /// Real rectified frames with truth (KITTI or Middlebury layout); repeatable.
    #[arg(long)]
    real: Vec<PathBuf>,
    /// Synth scenes (one frame each, from the middle of the sequence).
    #[arg(long, default_value_t = 3)]
    synth_scenes: usize,
    /// Synth split: `test` for reported figures, `val` for choosing settings.
    #[arg(long, value_enum, default_value = "test")]
    split: SplitArg,
    #[arg(long, default_value_t = 1242)]
    width: usize,
    #[arg(long, default_value_t = 375)]
    height: usize,
    /// Python with OpenCV for the StereoSGBM reference (default: $DEPTHFILL_PYTHON, else
    /// python3); without it the reference columns are left out.
    #[arg(long)]
    python: Option<PathBuf>,
    /// The reference script.
    #[arg(long, default_value = "eval/stereo_reference.py")]
    reference: PathBuf,
    /// Output folder for results.json and results.md.
    #[arg(long, default_value = "eval/stereo")]
    out: PathBuf,
    #[command(flatten)]
    matcher: MatcherArgs,
}

#[derive(Args)]
struct StereoArgs {
    /// Left (reference) image, rectified: PNG or JPEG, grey or colour, 8 or 16 bit.
    #[arg(long)]
    left: PathBuf,
    /// Right image, rectified, the same size.
    #[arg(long)]
    right: PathBuf,
    /// Calibration (as for `run`): refused when it says the images are not rectified; with it
    /// the summary gives the depth range.
    #[arg(long)]
    calib: Option<PathBuf>,
    /// Output disparity: .pfm or .png (16-bit, --png-scale).
    #[arg(long)]
    out: PathBuf,
    /// Also write the confidence image (8-bit PNG).
    #[arg(long)]
    confidence: Option<PathBuf>,
    /// Write a JSON summary (size, disparities, valid share, seconds, peak memory).
    #[arg(long)]
    summary_json: Option<PathBuf>,
    /// Scale of a 16-bit PNG output.
    #[arg(long, value_enum, default_value = "kitti")]
    png_scale: PngScaleArg,
    #[command(flatten)]
    matcher: MatcherArgs,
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

fn parse_paths(s: &str) -> Result<usize, String> {
    match s.trim() {
        "4" => Ok(4),
        "8" => Ok(8),
        _ => Err(format!("{s:?}: expected 4 or 8")),
    }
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

/// Runs the parsed command.
pub(crate) fn dispatch(cli: Cli) -> Result<ExitCode> {
    use commands::*;
    match cli.command {
        Command::Run(a) if a.manifest.is_some() => fleet::cmd_run_unit(a),
        Command::Run(a) => cmd_run(a),
        Command::Plan(a) => fleet::cmd_plan(a),
        Command::Report(a) => fleet::cmd_report(a),
        Command::Inpaint(a) => cmd_inpaint(a),
        Command::Stereo(a) => cmd_stereo(a),
        Command::EvalStereo(a) => cmd_eval_stereo(a),
        Command::Synth(a) => cmd_synth(a),
        Command::Demo(a) => cmd_demo(a),
        Command::Train(a) => cmd_train(a),
        Command::Eval(a) => cmd_eval(a),
        Command::Bench(a) => cmd_bench(a),
    }
}
