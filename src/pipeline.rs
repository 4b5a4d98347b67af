//! The streaming pipeline: reader → inpaint → geometry → sinks, each stage on its own thread,
//! joined by bounded channels so memory stays flat and a slow stage applies back-pressure.
//! Per-frame failures travel down the channels as `Skipped` items and are counted.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::{bounded, Receiver, Sender};

use crate::disparity::{Disparity, Mask};
use crate::error::{Error, Result};
use crate::frame::{FilledFrame, Frame};
use crate::geometry::{self, MeshConfig, MeshMode};
use crate::inpaint::Inpainter;
use crate::log::assemble::Event;
use crate::log::{Assembler, AssemblerConfig, LogReader};
use crate::output;
use crate::sinks::{self, Processed, Sink};
use crate::stats::{SkipReason, StageSeconds, UnfilledReason};

/// A progress callback: items done so far, and the total when the log's summary tells it.
pub type Progress = Box<dyn FnMut(u64, Option<u64>) + Send>;

pub struct RunOptions {
    /// The log: a local path or an object-store URI.
    pub input: crate::storage::Location,
    /// Only the frames whose message log time falls in this range are written (a fleet
    /// unit); the frames around it that fusion needs are read as context.
    pub range: Option<TimeRange>,
    pub assembler: AssemblerConfig,
    pub inpainter: Arc<dyn Inpainter>,
    /// Settings of the stereo matcher, for logs whose frames are image pairs.
    pub matcher: crate::stereo::StereoConfig,
    /// Also fill invalid (no-measurement) pixels, not only the masked obstacles.
    pub fill_invalid: bool,
    /// Temporal fusion before inpainting (`window` 0: off); its `fill_invalid` follows the
    /// run's.
    pub fusion: crate::fusion::FusionConfig,
    pub mesh: MeshMode,
    pub mesh_config: MeshConfig,
    pub rerun: Option<sinks::rerun::RerunTarget>,
    pub out_mcap: Option<PathBuf>,
    pub out_prefix: String,
    pub compression: crate::log::ChunkCompression,
    pub ply_dir: Option<PathBuf>,
    /// The run summary as JSON, written with the other outputs.
    pub summary_json: Option<PathBuf>,
    /// Refuse outputs that exist instead of replacing them.
    pub no_clobber: bool,
    /// Hears (items done, frames the log says it holds) after every frame or skip.
    pub progress: Option<Progress>,
    pub max_frames: Option<u64>,
    /// Set (by a signal handler) to stop reading; frames in flight are still finished.
    pub stop: Arc<AtomicBool>,
}

pub use crate::log::reader::TimeRange;

/// What a ranged run reads: its own frames, the frames fusion needs around them
/// (`context`, inclusive), and the messages to read for both (masks may come up to the
/// pairing window before or after their frame).
#[derive(Clone, Debug)]
struct Window {
    own: TimeRange,
    context: (u64, u64),
    read: crate::log::reader::ReadRange,
}

/// The window of a ranged run; `k` frames each side are context (fusion's window).
fn window(
    reader: &LogReader,
    assembler: &Assembler,
    channels: Option<&[crate::log::reader::ChannelInfo]>,
    own: TimeRange,
    k: usize,
    pair_window_ns: u64,
) -> Result<Window> {
    let frame_channel = channels.and_then(|chs| {
        let t = assembler.disparity_topic()?;
        chs.iter().find(|c| c.topic == t).map(|c| c.id)
    });
    let context = match frame_channel {
        Some(ch) if k > 0 && own.start < own.end => {
            reader.neighbour_times(ch, own.start, own.end, k)?
        }
        None if k > 0 => {
            tracing::warn!(
                "{}: no chunk index, so the {k} frames around the range that fusion uses are                  not found; frames at its edges are fused from one side only",
                reader.path().display()
            );
            (own.start, own.end)
        }
        _ => (own.start, own.end),
    };
    let latched = channels
        .map(|chs| chs.iter().filter(|c| c.latched).map(|c| c.id).collect())
        .unwrap_or_default();
    Ok(Window {
        own,
        context,
        read: crate::log::reader::ReadRange {
            time: TimeRange {
                start: context.0.saturating_sub(pair_window_ns),
                end: context.1.saturating_add(1).saturating_add(pair_window_ns),
            },
            latched,
        },
    })
}

/// What a run did, for the final report and for tests.
///
/// Every frame read is accounted for: `frames_written = frames_filled + Σ frames_unfilled`,
/// and frames that could not be written are in `skipped` with their reason.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct RunSummary {
    /// Frames that reached the outputs or were skipped on the way.
    pub frames_read: u64,
    /// Frames whose mask had pixels and that went through the inpainter.
    pub frames_filled: u64,
    /// Frames written without inpainting, by reason (`unpaired_mask`: the log has a mask
    /// topic but no mask came within the stamp tolerance; `no_mask_topic`; `empty_mask`).
    pub frames_unfilled: BTreeMap<String, u64>,
    /// Frames written without a mask (`unpaired_mask` + `no_mask_topic`).
    pub frames_unmasked: u64,
    /// Stamps (ns) of the first frames counted as `unpaired_mask`.
    pub unpaired_mask_stamps: Vec<u64>,
    pub frames_written: u64,
    /// Skipped frames/messages by reason.
    pub skipped: BTreeMap<String, u64>,
    /// The first messages of skipped items, with topic and stamp.
    pub errors: Vec<String>,
    /// Frames that shared a header stamp with an earlier frame.
    pub duplicate_stamps: u64,
    pub points: u64,
    pub filled_points: u64,
    pub triangles: u64,
    /// Hole pixels that received a value (fused or generated).
    pub filled_pixels: u64,
    /// Output points by provenance.
    #[serde(default)]
    pub sources: SourceCounts,
    /// What temporal fusion did, when it was on.
    #[serde(default)]
    pub fusion: Option<crate::fusion::FusionReport>,
    /// Adaptive meshes: worst and mean (over frames) relative depth deviation from the
    /// per-pixel (grid) surface.
    pub mesh_max_deviation: f32,
    pub mesh_mean_deviation: f32,
    pub seconds: StageSeconds,
    /// Why reading stopped early (truncated or damaged log), if it did.
    pub log_error: Option<String>,
    pub interrupted: bool,
    /// Outputs in place at the end of the run.
    pub outputs: Vec<PathBuf>,
    /// Outputs of a run that processed nothing, kept as `NAME.partial` beside their targets.
    pub partial_outputs: Vec<PathBuf>,
    /// Peak resident memory of the process at the end of the run (MiB, Linux only).
    pub peak_rss_mib: Option<f64>,
}

/// Output points by where their value came from (the `source` field).
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct SourceCounts {
    pub measured: u64,
    /// Filled from what other frames measured.
    pub fused: u64,
    /// Generated by the inpainter.
    pub generated: u64,
}

impl RunSummary {
    pub fn skipped_total(&self) -> u64 {
        self.skipped.values().sum()
    }
    pub fn unfilled_total(&self) -> u64 {
        self.frames_unfilled.values().sum()
    }
    pub fn unpaired_mask(&self) -> u64 {
        self.frames_unfilled
            .get(UnfilledReason::UnpairedMask.as_str())
            .copied()
            .unwrap_or(0)
    }
    fn skip(&mut self, reason: SkipReason, error: &Error) {
        *self.skipped.entry(reason.to_string()).or_default() += 1;
        if self.errors.len() < 20 {
            self.errors.push(error.to_string());
        }
    }
}

enum Item<T> {
    Ok(T),
    Skipped { reason: SkipReason, error: Error },
}

/// Channel depth between stages: enough to overlap stages, small enough to bound memory.
const DEPTH: usize = 2;

struct ReaderReport {
    seconds: f64,
    log_error: Option<String>,
    interrupted: bool,
    /// The input's storage failed (after its retries): the run fails.
    storage_error: Option<Error>,
}

/// Where a sink's file goes: staged beside its target until the run ends.
enum Staged {
    File(output::StagedFile),
    Dir(output::StagedDir),
    /// A live viewer: nothing on disk.
    None,
}

impl Staged {
    /// Where the sink writes during the run: the temporary file, or the staging folder.
    fn path(&self) -> &std::path::Path {
        match self {
            Staged::File(f) => f.path(),
            Staged::Dir(d) => d.staging(),
            Staged::None => std::path::Path::new(""),
        }
    }
}

struct Output {
    name: &'static str,
    target: PathBuf,
    staged: Staged,
    /// None once closed (dropping a sink closes its file).
    sink: Option<Box<dyn Sink>>,
    failed: bool,
}

impl Output {
    /// An output whose sink `make` creates (at the staged path); its error names the target.
    fn open<S: Sink + 'static>(
        name: &'static str,
        target: PathBuf,
        staged: Staged,
        make: impl FnOnce(&Staged) -> Result<S>,
    ) -> Result<Self> {
        let sink = make(&staged).map_err(|e| Error::Output {
            name,
            path: target.clone(),
            err: Box::new(e),
        })?;
        Ok(Output {
            name,
            target,
            staged,
            sink: Some(Box::new(sink)),
            failed: false,
        })
    }

    fn fail(&mut self, err: Error) -> Error {
        self.failed = true;
        Error::Output {
            name: self.name,
            path: self.target.clone(),
            err: Box::new(err),
        }
    }
}

/// Resolves and stages every output before anything is opened: an output that is the input
/// or another output is refused, and an unwritable folder fails before any work.
fn stage_outputs(opts: &RunOptions) -> Result<(Vec<Output>, Option<output::StagedFile>)> {
    let rrd_file = match &opts.rerun {
        Some(sinks::rerun::RerunTarget::File(p)) => Some(p.as_path()),
        _ => None,
    };
    let input = opts.input.local().unwrap_or(std::path::Path::new(""));
    let inputs: &[(&str, &std::path::Path)] = if opts.input.is_remote() {
        &[]
    } else {
        &[("the input", input)]
    };
    output::check_paths(
        inputs,
        &[
            ("--rrd", rrd_file),
            ("--out", opts.out_mcap.as_deref()),
            ("--summary-json", opts.summary_json.as_deref()),
            ("--ply-dir", opts.ply_dir.as_deref()),
        ],
    )?;
    let nc = opts.no_clobber;
    let summary = opts
        .summary_json
        .as_ref()
        .map(|p| output::StagedFile::new(p, nc))
        .transpose()?;
    let mut outputs: Vec<Output> = Vec::new();
    if let Some(t) = &opts.rerun {
        let (staged, target) = match t {
            sinks::rerun::RerunTarget::File(p) => {
                (Staged::File(output::StagedFile::new(p, nc)?), p.clone())
            }
            _ => (Staged::None, PathBuf::from("(viewer)")),
        };
        outputs.push(Output::open("rerun", target, staged, |s| {
            let to = match s {
                Staged::File(f) => sinks::rerun::RerunTarget::File(f.path().to_path_buf()),
                _ => t.clone(),
            };
            sinks::rerun::RerunSink::new(&to, opts.mesh_config.max_depth)
        })?);
    }
    if let Some(p) = &opts.out_mcap {
        let staged = Staged::File(output::StagedFile::new(p, nc)?);
        outputs.push(Output::open("mcap", p.clone(), staged, |s| {
            sinks::mcap::McapSink::create(s.path(), &opts.out_prefix, opts.compression)
        })?);
    }
    if let Some(d) = &opts.ply_dir {
        let staged = Staged::Dir(output::StagedDir::new(d, nc)?);
        outputs.push(Output::open("ply", d.clone(), staged, |s| {
            Ok(sinks::ply::PlySink::new(s.path()))
        })?);
    }
    Ok((outputs, summary))
}

/// Puts finished outputs in place (`keep` false: as `.partial`, or removed when they could
/// not be closed validly). Returns the paths now in place.
fn settle(outputs: Vec<Output>, keep: bool) -> (Vec<PathBuf>, Vec<PathBuf>, Option<Error>) {
    let (mut placed, mut partial, mut first_err) = (Vec::new(), Vec::new(), None);
    for o in outputs {
        let r = match (o.staged, keep && !o.failed) {
            (Staged::None, _) => continue,
            (Staged::File(s), true) => s.commit().map(|p| placed.push(p)),
            (Staged::Dir(s), true) => s.commit().map(|_| placed.push(o.target.clone())),
            (Staged::File(s), false) if !o.failed => s.keep_partial().map(|p| partial.push(p)),
            (Staged::Dir(s), false) => s.keep_partial().map(|p| partial.push(p)),
            (Staged::File(s), false) => {
                tracing::warn!(
                    "{} output {}: could not be closed as a valid file; removed what it had written",
                    o.name,
                    o.target.display()
                );
                s.discard();
                Ok(())
            }
        };
        if let Err(e) = r {
            tracing::error!("{e}");
            first_err.get_or_insert(e);
        }
    }
    for p in &partial {
        tracing::warn!("kept what this run wrote as {}", p.display());
    }
    (placed, partial, first_err)
}

pub fn run(opts: RunOptions) -> Result<RunSummary> {
    let wall = Instant::now();
    let (mut outputs, summary_file) = stage_outputs(&opts)?;
    let reader = LogReader::open_at(&opts.input)?;
    let channels = reader.channels();
    let assembler =
        Assembler::new(opts.assembler.clone(), channels.as_deref()).map_err(|e| Error::Log {
            path: reader.path().to_path_buf(),
            err: Box::new(e),
        })?;
    let expected = channels.as_ref().and_then(|chs| {
        let t = assembler.disparity_topic()?;
        chs.iter().find(|c| c.topic == t)?.message_count
    });
    let fusion_k = if opts.fusion.enabled() {
        opts.fusion.window
    } else {
        0
    };
    let window = opts
        .range
        .map(|r| {
            window(
                &reader,
                &assembler,
                channels.as_deref(),
                r,
                fusion_k,
                opts.assembler.pair_window_ns,
            )
        })
        .transpose()?;
    // A range's frame count is not known up front.
    let expected = expected.filter(|_| window.is_none());

    let (tx_frames, rx_frames) = bounded::<Item<Frame>>(DEPTH);
    let (tx_matched, rx_matched) = bounded::<Item<Frame>>(DEPTH);
    let (tx_fused, rx_fused) = bounded::<Item<Frame>>(DEPTH);
    let (tx_filled, rx_filled) = bounded::<Item<FilledFrame>>(DEPTH);
    let (tx_geo, rx_geo) = bounded::<Item<Processed>>(DEPTH);

    let stop = opts.stop.clone();
    let max_frames = opts.max_frames;
    let path = reader.path().to_path_buf();
    let spawn_err = |stage: &'static str, e: std::io::Error| Error::Stage {
        stage,
        msg: format!("could not start: {e}"),
    };
    let reader_thread = std::thread::Builder::new()
        .name("read".into())
        .spawn(move || read_stage(reader, assembler, tx_frames, stop, max_frames, path, window))
        .map_err(|e| spawn_err("reader", e))?;
    let matcher = opts.matcher;
    let match_thread = std::thread::Builder::new()
        .name("match".into())
        .spawn(move || match_stage(rx_frames, tx_matched, matcher))
        .map_err(|e| spawn_err("match", e))?;
    let fusion_cfg = crate::fusion::FusionConfig {
        fill_invalid: opts.fill_invalid,
        ..opts.fusion.clone()
    };
    let fusion_thread = std::thread::Builder::new()
        .name("fusion".into())
        .spawn(move || fusion_stage(rx_matched, tx_fused, fusion_cfg))
        .map_err(|e| spawn_err("fusion", e))?;
    let inpainter = opts.inpainter.clone();
    let fill_invalid = opts.fill_invalid;
    let inpaint_thread = std::thread::Builder::new()
        .name("inpaint".into())
        .spawn(move || inpaint_stage(rx_fused, tx_filled, inpainter, fill_invalid))
        .map_err(|e| spawn_err("inpaint", e))?;
    let (mesh_mode, mesh_cfg) = (opts.mesh, opts.mesh_config);
    // Geometry's parallel loops get their own pool of half the workers: in the shared pool
    // they queued behind GAN regions, and the stages already overlap one another.
    let geo_pool = rayon::ThreadPoolBuilder::new()
        .num_threads((rayon::current_num_threads() / 2).max(1))
        .thread_name(|i| format!("geometry-{i}"))
        .build()
        .map_err(|e| Error::Stage {
            stage: "geometry",
            msg: format!("could not start its workers: {e}"),
        })?;
    let geo_thread = std::thread::Builder::new()
        .name("geometry".into())
        .spawn(move || geo_pool.install(|| geometry_stage(rx_filled, tx_geo, mesh_mode, mesh_cfg)))
        .map_err(|e| spawn_err("geometry", e))?;

    let mut progress = opts.progress;
    let mut summary = RunSummary::default();
    let mut sink_seconds = 0.0;
    let mut sink_error = None;
    let mut seen_stamps = StampSet::default();
    for item in rx_geo.iter() {
        summary.frames_read += 1;
        match item {
            Item::Skipped { reason, error } => {
                tracing::warn!("skipped ({reason}): {error}");
                summary.skip(reason, &error);
            }
            Item::Ok(p) => {
                let t = Instant::now();
                for o in outputs.iter_mut() {
                    let Some(sink) = o.sink.as_mut() else {
                        continue;
                    };
                    if let Err(e) = sink.write(&p) {
                        let e = o.fail(e);
                        tracing::error!("{e}");
                        sink_error.get_or_insert(e);
                        break;
                    }
                }
                sink_seconds += t.elapsed().as_secs_f64();
                if sink_error.is_some() {
                    // An output is broken: stop at once. Dropping the channel ends the
                    // stages upstream without waiting for the frames in flight.
                    opts.stop.store(true, Ordering::SeqCst);
                    break;
                }
                let f = &p.filled.frame;
                if seen_stamps.insert(f.stamp) {
                    summary.duplicate_stamps += 1;
                    tracing::warn!(
                        "{}: a frame with this stamp was already written (frame {}); outputs keep \
                         both, numbered by frame",
                        f.describe(),
                        f.index
                    );
                }
                summary.frames_written += 1;
                match &p.filled.unfilled {
                    None => summary.frames_filled += 1,
                    Some(reason) => {
                        *summary
                            .frames_unfilled
                            .entry(reason.to_string())
                            .or_default() += 1;
                        if *reason != UnfilledReason::EmptyMask {
                            summary.frames_unmasked += 1;
                        }
                        if *reason == UnfilledReason::UnpairedMask
                            && summary.unpaired_mask_stamps.len() < 10
                        {
                            summary.unpaired_mask_stamps.push(f.stamp);
                        }
                    }
                }
                summary.points += p.cloud.len() as u64;
                for &src in &p.cloud.source {
                    match src {
                        crate::frame::source::FUSED => summary.sources.fused += 1,
                        crate::frame::source::GENERATED => summary.sources.generated += 1,
                        _ => summary.sources.measured += 1,
                    }
                }
                summary.filled_points += p.cloud.filled_count() as u64;
                summary.filled_pixels += p.filled.filled_px.count() as u64;
                summary.triangles += p.mesh.as_ref().map_or(0, |m| m.triangles.len() as u64);
                if let Some(s) = &p.mesh_stats {
                    summary.mesh_max_deviation = summary.mesh_max_deviation.max(s.max_deviation);
                    let k = summary.frames_written as f32;
                    summary.mesh_mean_deviation +=
                        (s.mean_deviation - summary.mesh_mean_deviation) / k;
                }
            }
        }
        if let Some(p) = progress.as_mut() {
            p(summary.frames_read, expected);
        }
    }
    drop(rx_geo);
    let reader_report = reader_thread
        .join()
        .map_err(|_| thread_panicked("reader"))?;
    let match_s = match_thread.join().map_err(|_| thread_panicked("match"))?;
    let (fusion_s, fusion_report) = fusion_thread
        .join()
        .map_err(|_| thread_panicked("fusion"))?;
    let inpaint_s = inpaint_thread
        .join()
        .map_err(|_| thread_panicked("inpaint"))?;
    // What the inpainter has to say about the run (the self-check's choices, regions without
    // a measured ring).
    if let Some(report) = opts.inpainter.take_report() {
        tracing::info!("{}: {report}", opts.inpainter.name());
    }
    let geo_s = geo_thread.join().map_err(|_| thread_panicked("geometry"))?;
    for o in outputs.iter_mut() {
        let t = Instant::now();
        // Taken, so the sink is dropped (and its file closed) before the file moves.
        let Some(mut sink) = o.sink.take() else {
            continue;
        };
        if let Err(e) = sink.finish() {
            let e = o.fail(e);
            tracing::error!("{e}");
            sink_error.get_or_insert(e);
        }
        drop(sink);
        sink_seconds += t.elapsed().as_secs_f64();
    }
    let mut reader_report = reader_report;
    if let Some(e) = reader_report.storage_error.take() {
        // Nothing of a run whose input failed is kept: a retry redoes it whole.
        for o in outputs {
            // Dropping a staged folder removes it.
            if let Staged::File(s) = o.staged {
                s.discard();
            }
        }
        if let Some(s) = summary_file {
            s.discard();
        }
        return Err(e);
    }
    if let Some(e) = sink_error {
        let (_, partial, _) = settle(outputs, false);
        if let Some(s) = summary_file {
            s.discard();
        }
        return Err(if partial.is_empty() {
            e
        } else {
            Error::RunFailed {
                err: Box::new(e),
                partial,
            }
        });
    }
    summary.log_error = reader_report.log_error;
    summary.interrupted = reader_report.interrupted;
    summary.seconds.read = reader_report.seconds;
    summary.seconds.matching = match_s;
    summary.seconds.fusion = fusion_s;
    if let Some(r) = &fusion_report {
        tracing::info!(
            "fusion: {} of {} hole pixels from other frames; motion from the log for {} steps, \
             the camera images for {}, ICP for {}, none for {} ({} log poses set aside)",
            r.fused_px,
            r.hole_px,
            r.steps_log,
            r.steps_vo,
            r.steps_icp,
            r.steps_none,
            r.fallbacks
        );
    }
    summary.fusion = fusion_report;
    summary.seconds.inpaint = inpaint_s;
    summary.seconds.geometry = geo_s;
    summary.seconds.sinks = sink_seconds;
    // A run that wrote no frame would replace earlier outputs with empty ones: it keeps its
    // files as `.partial` instead.
    let t = Instant::now();
    let (placed, partial, err) = settle(outputs, summary.frames_written > 0);
    summary.seconds.settle = t.elapsed().as_secs_f64();
    summary.outputs = placed;
    summary.partial_outputs = partial;
    if let Some(e) = err {
        return Err(e);
    }
    summary.seconds.wall = wall.elapsed().as_secs_f64();
    summary.peak_rss_mib = crate::peak_rss_mib();
    if let Some(s) = summary_file {
        let json = serde_json::to_string_pretty(&summary)
            .map_err(|e| Error::Invalid(format!("summary: {e}")))?;
        std::fs::write(s.path(), json + "\n").map_err(|e| Error::io(s.target(), e))?;
        s.commit()?;
    }
    Ok(summary)
}

fn thread_panicked(stage: &'static str) -> Error {
    Error::Stage {
        stage,
        msg: "panicked (a bug: please report it)".into(),
    }
}

/// Recent header stamps, to notice duplicates; bounded, since a log's stamps mostly grow.
#[derive(Default)]
struct StampSet {
    recent: std::collections::HashSet<u64>,
    order: std::collections::VecDeque<u64>,
}

impl StampSet {
    /// Records `stamp`; true when it was seen before.
    fn insert(&mut self, stamp: u64) -> bool {
        if !self.recent.insert(stamp) {
            return true;
        }
        self.order.push_back(stamp);
        if self.order.len() > 4096 {
            if let Some(old) = self.order.pop_front() {
                self.recent.remove(&old);
            }
        }
        false
    }
}

fn read_stage(
    reader: LogReader,
    mut assembler: Assembler,
    tx: Sender<Item<Frame>>,
    stop: Arc<AtomicBool>,
    max_frames: Option<u64>,
    path: PathBuf,
    window: Option<Window>,
) -> ReaderReport {
    let mut report = ReaderReport {
        seconds: 0.0,
        log_error: None,
        interrupted: false,
        storage_error: None,
    };
    let mut sent = 0u64;
    let mut carried: Vec<crate::pose::PoseSample> = Vec::new();
    let mut t = Instant::now();
    let mut forward = |assembler: &mut Assembler,
                       report: &mut ReaderReport,
                       t: &mut Instant|
     -> bool {
        while let Some(ev) = assembler.pop() {
            report.seconds += t.elapsed().as_secs_f64();
            let item = match (ev, &window) {
                (Event::Frame(f), None) => {
                    sent += 1;
                    Item::Ok(f)
                }
                (Event::Frame(mut f), Some(w)) => {
                    if w.own.contains(f.log_time) {
                        sent += 1;
                    } else if f.log_time >= w.context.0 && f.log_time <= w.context.1 {
                        f.context = true;
                    } else {
                        // Read only for pairing: its pose samples (static transforms
                        // among them) go on with the next frame.
                        carried.append(&mut f.poses);
                        continue;
                    }
                    if !carried.is_empty() {
                        carried.append(&mut f.poses);
                        f.poses = std::mem::take(&mut carried);
                    }
                    Item::Ok(f)
                }
                (Event::Skipped { log_time, .. }, Some(w)) if !w.own.contains(log_time) => continue,
                (Event::Skipped { reason, error, .. }, _) => Item::Skipped { reason, error },
            };
            if tx.send(item).is_err() {
                return false;
            }
            *t = Instant::now();
            if max_frames.is_some_and(|m| sent >= m) {
                return false;
            }
        }
        true
    };
    let messages = match reader.messages_in(window.as_ref().map(|w| &w.read)) {
        Ok(m) => m,
        Err(e) => {
            report.log_error = Some(e.to_string());
            return report;
        }
    };
    let mut go_on = true;
    for msg in messages {
        if stop.load(Ordering::SeqCst) {
            report.interrupted = true;
            break;
        }
        match msg {
            Ok(m) => assembler.push(&m),
            Err(fault) if fault.skipped_chunk.is_some() => {
                let error = Error::DamagedChunk {
                    path: path.clone(),
                    offset: fault.skipped_chunk.unwrap_or_default(),
                    err: fault.err,
                };
                if tx
                    .send(Item::Skipped {
                        reason: SkipReason::DamagedChunk,
                        error,
                    })
                    .is_err()
                {
                    go_on = false;
                    break;
                }
                continue;
            }
            Err(fault) if fault.storage().is_some() => {
                // Not damage in the log: the storage failed, so the run fails rather than
                // write outputs with a gap.
                let e = crate::log::reader::log_error(&path, fault.err);
                tracing::error!("{e}");
                report.storage_error = Some(e);
                break;
            }
            Err(fault) => {
                let e = Error::Mcap {
                    path: path.clone(),
                    err: fault.err,
                };
                tracing::warn!("{e}; keeping the frames read so far");
                report.log_error = Some(e.to_string());
                break;
            }
        }
        if !forward(&mut assembler, &mut report, &mut t) {
            go_on = false;
            break;
        }
    }
    if go_on {
        assembler.finish();
        forward(&mut assembler, &mut report, &mut t);
    }
    report.seconds += t.elapsed().as_secs_f64();
    report
}

/// Hole = obstacle mask, plus invalid pixels when `fill_invalid`.
pub fn hole_mask(d: &Disparity, mask: Option<&Mask>, fill_invalid: bool) -> Option<Mask> {
    match (mask, fill_invalid) {
        (Some(m), false) => Some(m.clone()),
        (m, true) => {
            let mut hole = m.cloned().unwrap_or_else(|| Mask::new(d.width, d.height));
            for (h, v) in hole.data.iter_mut().zip(&d.data) {
                if *v <= 0.0 {
                    *h = 255;
                }
            }
            Some(hole)
        }
        (None, false) => None,
    }
}

/// Why a frame goes out without inpainting, or None when it has a hole to fill.
fn unfilled_reason(frame: &Frame, hole: Option<&Mask>) -> Option<UnfilledReason> {
    match (hole, &frame.mask) {
        (Some(h), _) if h.count() > 0 => None,
        (_, Some(_)) => Some(UnfilledReason::EmptyMask),
        (_, None) if frame.mask_expected => Some(UnfilledReason::UnpairedMask),
        (_, None) => Some(UnfilledReason::NoMaskTopic),
    }
}

/// Inpaints `hole` of `d`; the result holds no non-finite or negative values whatever the
/// inpainter returns, and `filled_px` marks the hole pixels that received a value.
pub fn fill(inpainter: &dyn Inpainter, d: &Disparity, hole: &Mask) -> Result<(Disparity, Mask)> {
    let mut filled = inpainter.inpaint(d, hole)?;
    filled.sanitize();
    let mut filled_px = hole.clone();
    for (m, v) in filled_px.data.iter_mut().zip(&filled.data) {
        if *v <= 0.0 {
            *m = 0;
        }
    }
    Ok((filled, filled_px))
}

/// Matches the image pair of each frame that has one into its disparity (and confidence);
/// frames that carry disparity pass through. One matcher keeps its buffers for the run.
fn match_stage(
    rx: Receiver<Item<Frame>>,
    tx: Sender<Item<Frame>>,
    cfg: crate::stereo::StereoConfig,
) -> f64 {
    let mut matcher = crate::stereo::Matcher::new();
    let mut seconds = 0.0;
    for item in rx.iter() {
        let out = match item {
            Item::Ok(mut frame) if frame.images.as_ref().is_some_and(|i| i.right.is_some()) => {
                let t = Instant::now();
                let im = frame.images.as_ref().expect("checked");
                let right = im.right.as_ref().expect("checked");
                let r = matcher.run(&im.left, right, &cfg);
                seconds += t.elapsed().as_secs_f64();
                match r {
                    Ok(m) => {
                        frame.disparity = m.disparity;
                        frame.confidence = Some(Box::new(m.confidence));
                        Item::Ok(frame)
                    }
                    Err(e) => Item::Skipped {
                        reason: SkipReason::MatchingFailed,
                        error: Error::message(&frame.topic, frame.stamp, e.to_string()),
                    },
                }
            }
            other => other,
        };
        if tx.send(out).is_err() {
            break;
        }
    }
    seconds
}

/// Fills one frame: fused pixels (from the fusion stage) are taken as they are and serve
/// the inpainter as context; the rest of the hole goes to the inpainter.
pub fn fill_frame(
    inpainter: &dyn Inpainter,
    frame: Frame,
    fill_invalid: bool,
) -> Result<FilledFrame> {
    let (w, h) = (frame.disparity.width, frame.disparity.height);
    let hole = hole_mask(&frame.disparity, frame.mask.as_ref(), fill_invalid);
    let unfilled = unfilled_reason(&frame, hole.as_ref());
    let Some(mut hole) = hole.filter(|_| unfilled.is_none()) else {
        return Ok(FilledFrame {
            filled: frame.disparity.clone(),
            filled_px: Mask::new(w, h),
            fused_px: Mask::new(w, h),
            frame,
            unfilled,
        });
    };
    let mut fused_px = Mask::new(w, h);
    let mut input = std::borrow::Cow::Borrowed(&frame.disparity);
    if let Some(f) = &frame.fused {
        let d = input.to_mut();
        for i in 0..w * h {
            if hole.data[i] != 0 && f.data[i] > 0.0 {
                d.data[i] = f.data[i];
                fused_px.data[i] = 255;
                hole.data[i] = 0;
            }
        }
    }
    let (filled, mut filled_px) = if hole.count() > 0 {
        fill(inpainter, &input, &hole)?
    } else {
        (input.into_owned(), Mask::new(w, h))
    };
    for (m, f) in filled_px.data.iter_mut().zip(&fused_px.data) {
        *m |= *f;
    }
    Ok(FilledFrame {
        frame,
        filled,
        filled_px,
        fused_px,
        unfilled: None,
    })
}

/// Runs temporal fusion over the stream (a delay of its window); skipped items pass at once.
fn fusion_stage(
    rx: Receiver<Item<Frame>>,
    tx: Sender<Item<Frame>>,
    cfg: crate::fusion::FusionConfig,
) -> (f64, Option<crate::fusion::FusionReport>) {
    let enabled = cfg.enabled();
    let mut fusion = crate::fusion::Fusion::new(cfg);
    let mut seconds = 0.0;
    for item in rx.iter() {
        let ready = match item {
            Item::Ok(frame) => {
                let t = Instant::now();
                let r = fusion.push(frame);
                seconds += t.elapsed().as_secs_f64();
                r
            }
            skipped => {
                if tx.send(skipped).is_err() {
                    return (seconds, None);
                }
                continue;
            }
        };
        for f in ready.into_iter().filter(|f| !f.context) {
            if tx.send(Item::Ok(f)).is_err() {
                return (seconds, None);
            }
        }
    }
    let t = Instant::now();
    let rest = fusion.finish();
    seconds += t.elapsed().as_secs_f64();
    for f in rest.into_iter().filter(|f| !f.context) {
        if tx.send(Item::Ok(f)).is_err() {
            break;
        }
    }
    (seconds, enabled.then(|| fusion.report().clone()))
}

fn inpaint_stage(
    rx: Receiver<Item<Frame>>,
    tx: Sender<Item<FilledFrame>>,
    inpainter: Arc<dyn Inpainter>,
    fill_invalid: bool,
) -> f64 {
    let mut seconds = 0.0;
    for item in rx.iter() {
        let out = match item {
            Item::Skipped { reason, error } => Item::Skipped { reason, error },
            Item::Ok(frame) => {
                let t = Instant::now();
                let r = fill_frame(inpainter.as_ref(), frame, fill_invalid);
                seconds += t.elapsed().as_secs_f64();
                match r {
                    Ok(f) => Item::Ok(f),
                    Err(e) => Item::Skipped {
                        reason: SkipReason::InpaintingFailed,
                        error: e,
                    },
                }
            }
        };
        if tx.send(out).is_err() {
            break;
        }
    }
    seconds
}

fn geometry_stage(
    rx: Receiver<Item<FilledFrame>>,
    tx: Sender<Item<Processed>>,
    mode: MeshMode,
    cfg: MeshConfig,
) -> f64 {
    let mut seconds = 0.0;
    for item in rx.iter() {
        let out = match item {
            Item::Skipped { reason, error } => Item::Skipped { reason, error },
            Item::Ok(filled) => {
                let t = Instant::now();
                let cam = filled.frame.camera;
                let mut cloud = geometry::reproject(
                    &filled.filled,
                    &cam,
                    Some(&filled.filled_px),
                    cfg.max_depth,
                );
                cloud.mark_fused(&filled.fused_px);
                let (mesh, mesh_stats) = match mode {
                    MeshMode::None => (None, None),
                    MeshMode::Grid => {
                        let m = geometry::mesh::grid_mesh(
                            &filled.filled,
                            &cam,
                            Some(&filled.filled_px),
                            &cfg,
                        );
                        (Some(m), None)
                    }
                    MeshMode::Adaptive => {
                        let (m, s) = geometry::mesh::adaptive_mesh(
                            &filled.filled,
                            &cam,
                            Some(&filled.filled_px),
                            &cfg,
                        );
                        (Some(m), Some(s))
                    }
                };
                let colours = crate::sinks::point_colours(&filled, &cloud);
                let provenance = crate::sinks::provenance(&filled);
                seconds += t.elapsed().as_secs_f64();
                Item::Ok(Processed {
                    filled,
                    cloud,
                    mesh,
                    mesh_stats,
                    colours,
                    provenance,
                })
            }
        };
        if tx.send(out).is_err() {
            break;
        }
    }
    seconds
}
