//! The streaming pipeline: reader → inpaint → geometry → sinks, each stage on its own thread,
//! joined by bounded channels so memory stays flat and a slow stage applies back-pressure.
//! Per-frame failures travel down the channels as `Skipped` items and are counted.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::{bounded, Receiver, Sender};

use crate::disparity::Mask;
use crate::error::{Error, Result};
use crate::frame::{FilledFrame, Frame};
use crate::geometry::{self, MeshConfig, MeshMode};
use crate::inpaint::Inpainter;
use crate::log::assemble::Event;
use crate::log::{Assembler, AssemblerConfig, LogReader};
use crate::sinks::{self, Processed, Sink};

pub struct RunOptions {
    pub input: PathBuf,
    pub assembler: AssemblerConfig,
    pub inpainter: Arc<dyn Inpainter>,
    /// Also fill invalid (no-measurement) pixels, not only the masked obstacles.
    pub fill_invalid: bool,
    pub mesh: MeshMode,
    pub mesh_config: MeshConfig,
    pub rerun: Option<sinks::rerun::RerunTarget>,
    pub out_mcap: Option<PathBuf>,
    pub out_prefix: String,
    pub compression: crate::log::ChunkCompression,
    pub ply_dir: Option<PathBuf>,
    pub progress: bool,
    pub max_frames: Option<u64>,
    /// Set (by a signal handler) to stop reading; frames in flight are still finished.
    pub stop: Arc<AtomicBool>,
}

/// What a run did, for the final report and for tests.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct RunSummary {
    pub frames_read: u64,
    /// Frames whose mask had pixels and that went through the inpainter.
    pub frames_filled: u64,
    /// Frames without a matching mask (passed through unfilled).
    pub frames_unmasked: u64,
    pub frames_written: u64,
    /// Skipped frames/messages by reason.
    pub skipped: BTreeMap<String, u64>,
    /// The first messages of skipped items, with topic and stamp.
    pub errors: Vec<String>,
    pub points: u64,
    pub filled_points: u64,
    pub triangles: u64,
    pub filled_pixels: u64,
    /// Adaptive meshes: worst and mean (over frames) relative depth deviation from the
    /// per-pixel (grid) surface.
    pub mesh_max_deviation: f32,
    pub mesh_mean_deviation: f32,
    /// Seconds of work per stage (not counting waits on other stages), and wall time.
    pub seconds: BTreeMap<String, f64>,
    /// Why reading stopped early (truncated or damaged log), if it did.
    pub log_error: Option<String>,
    pub interrupted: bool,
    /// Peak resident memory of the process at the end of the run (MiB, Linux only).
    pub peak_rss_mib: Option<f64>,
}

impl RunSummary {
    pub fn skipped_total(&self) -> u64 {
        self.skipped.values().sum()
    }
    fn skip(&mut self, reason: &str, error: &Error) {
        *self.skipped.entry(reason.to_string()).or_default() += 1;
        if self.errors.len() < 20 {
            self.errors.push(error.to_string());
        }
    }
}

enum Item<T> {
    Ok(T),
    Skipped { reason: &'static str, error: Error },
}

/// Channel depth between stages: enough to overlap stages, small enough to bound memory.
const DEPTH: usize = 2;

struct ReaderReport {
    seconds: f64,
    log_error: Option<String>,
    interrupted: bool,
}

pub fn run(opts: RunOptions) -> Result<RunSummary> {
    let wall = Instant::now();
    let reader = LogReader::open(&opts.input)?;
    let channels = reader.channels();
    let assembler = Assembler::new(opts.assembler.clone(), channels.as_deref())
        .map_err(|e| Error::Invalid(format!("{}: {e}", opts.input.display())))?;
    let expected = channels.as_ref().and_then(|chs| {
        let t = assembler.disparity_topic()?;
        chs.iter().find(|c| c.topic == t)?.message_count
    });
    // Sinks are created before any work so an unwritable output fails at once.
    let mut outputs: Vec<(&'static str, Box<dyn Sink>)> = Vec::new();
    if let Some(t) = &opts.rerun {
        outputs.push((
            "rerun",
            Box::new(sinks::rerun::RerunSink::new(t, opts.mesh_config.max_depth)?),
        ));
    }
    if let Some(p) = &opts.out_mcap {
        outputs.push((
            "mcap",
            Box::new(sinks::mcap::McapSink::create(
                p,
                &opts.out_prefix,
                opts.compression,
            )?),
        ));
    }
    if let Some(d) = &opts.ply_dir {
        outputs.push(("ply", Box::new(sinks::ply::PlySink::new(d)?)));
    }

    let (tx_frames, rx_frames) = bounded::<Item<Frame>>(DEPTH);
    let (tx_filled, rx_filled) = bounded::<Item<FilledFrame>>(DEPTH);
    let (tx_geo, rx_geo) = bounded::<Item<Processed>>(DEPTH);

    let stop = opts.stop.clone();
    let max_frames = opts.max_frames;
    let path = opts.input.clone();
    let reader_thread = std::thread::Builder::new()
        .name("read".into())
        .spawn(move || read_stage(reader, assembler, tx_frames, stop, max_frames, path))
        .map_err(|e| Error::Invalid(format!("cannot start reader thread: {e}")))?;
    let inpainter = opts.inpainter.clone();
    let fill_invalid = opts.fill_invalid;
    let inpaint_thread = std::thread::Builder::new()
        .name("inpaint".into())
        .spawn(move || inpaint_stage(rx_frames, tx_filled, inpainter, fill_invalid))
        .map_err(|e| Error::Invalid(format!("cannot start inpaint thread: {e}")))?;
    let (mesh_mode, mesh_cfg) = (opts.mesh, opts.mesh_config);
    // Geometry's parallel loops get their own pool of half the workers: in the shared pool
    // they queued behind GAN regions, and the stages already overlap one another. On 2 cores
    // (one geometry worker) a 40-frame 1242×375 run took 9.0 instead of 9.3 s with the GAN,
    // and 3.6 instead of 4.3 s with `--inpainter none`.
    let geo_pool = rayon::ThreadPoolBuilder::new()
        .num_threads((rayon::current_num_threads() / 2).max(1))
        .thread_name(|i| format!("geometry-{i}"))
        .build()
        .map_err(|e| Error::Invalid(format!("cannot start geometry workers: {e}")))?;
    let geo_thread = std::thread::Builder::new()
        .name("geometry".into())
        .spawn(move || geo_pool.install(|| geometry_stage(rx_filled, tx_geo, mesh_mode, mesh_cfg)))
        .map_err(|e| Error::Invalid(format!("cannot start geometry thread: {e}")))?;

    let bar = progress_bar(opts.progress, expected);
    let mut summary = RunSummary::default();
    let mut sink_seconds = 0.0;
    let mut sink_error = None;
    for item in rx_geo.iter() {
        match item {
            Item::Skipped { reason, error } => {
                tracing::warn!("skipped ({reason}): {error}");
                summary.skip(reason, &error);
            }
            Item::Ok(p) => {
                summary.frames_read += 1;
                let t = Instant::now();
                for (name, s) in outputs.iter_mut() {
                    if let Err(e) = s.write(&p) {
                        sink_error
                            .get_or_insert_with(|| Error::Invalid(format!("{name} output: {e}")));
                    }
                }
                sink_seconds += t.elapsed().as_secs_f64();
                if sink_error.is_some() {
                    // Output is broken: stop reading, drain, and report.
                    opts.stop.store(true, Ordering::SeqCst);
                    continue;
                }
                summary.frames_written += 1;
                summary.points += p.cloud.len() as u64;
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
        bar.inc(1);
    }
    bar.finish_and_clear();
    let reader_report = reader_thread
        .join()
        .map_err(|_| Error::Invalid("reader thread panicked".into()))?;
    let (inpaint_s, filled, unmasked) = inpaint_thread
        .join()
        .map_err(|_| Error::Invalid("inpaint thread panicked".into()))?;
    let geo_s = geo_thread
        .join()
        .map_err(|_| Error::Invalid("geometry thread panicked".into()))?;
    for (name, s) in outputs.iter_mut() {
        let t = Instant::now();
        if let Err(e) = s.finish() {
            sink_error.get_or_insert_with(|| Error::Invalid(format!("{name} output: {e}")));
        }
        sink_seconds += t.elapsed().as_secs_f64();
    }
    if let Some(e) = sink_error {
        return Err(e);
    }
    summary.frames_filled = filled;
    summary.frames_unmasked = unmasked;
    summary.log_error = reader_report.log_error;
    summary.interrupted = reader_report.interrupted;
    summary.seconds.insert("read".into(), reader_report.seconds);
    summary.seconds.insert("inpaint".into(), inpaint_s);
    summary.seconds.insert("geometry".into(), geo_s);
    summary.seconds.insert("sinks".into(), sink_seconds);
    summary
        .seconds
        .insert("wall".into(), wall.elapsed().as_secs_f64());
    summary.peak_rss_mib = crate::peak_rss_mib();
    Ok(summary)
}

fn progress_bar(enabled: bool, total: Option<u64>) -> indicatif::ProgressBar {
    if !enabled || !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    match total {
        Some(n) => indicatif::ProgressBar::new(n).with_style(
            indicatif::ProgressStyle::with_template(
                "{bar:40} {pos}/{len} frames  {per_sec}  ETA {eta}",
            )
            .expect("valid template"),
        ),
        None => indicatif::ProgressBar::new_spinner().with_style(
            indicatif::ProgressStyle::with_template("{spinner} {pos} frames  {per_sec}")
                .expect("valid template"),
        ),
    }
}

fn read_stage(
    reader: LogReader,
    mut assembler: Assembler,
    tx: Sender<Item<Frame>>,
    stop: Arc<AtomicBool>,
    max_frames: Option<u64>,
    path: PathBuf,
) -> ReaderReport {
    let mut report = ReaderReport {
        seconds: 0.0,
        log_error: None,
        interrupted: false,
    };
    let mut sent = 0u64;
    let mut t = Instant::now();
    let mut forward =
        |assembler: &mut Assembler, report: &mut ReaderReport, t: &mut Instant| -> bool {
            while let Some(ev) = assembler.pop() {
                report.seconds += t.elapsed().as_secs_f64();
                let item = match ev {
                    Event::Frame(f) => {
                        sent += 1;
                        Item::Ok(f)
                    }
                    Event::Skipped { reason, error } => Item::Skipped { reason, error },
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
    let messages = match reader.messages() {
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
                let error = Error::Invalid(format!("{}: {fault}", path.display()));
                if tx
                    .send(Item::Skipped {
                        reason: "damaged chunk",
                        error,
                    })
                    .is_err()
                {
                    go_on = false;
                    break;
                }
                continue;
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
pub fn hole_mask(frame: &Frame, fill_invalid: bool) -> Option<Mask> {
    let d = &frame.disparity;
    match (&frame.mask, fill_invalid) {
        (Some(m), false) => Some(m.clone()),
        (m, true) => {
            let mut hole = m.clone().unwrap_or_else(|| Mask::new(d.width, d.height));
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

fn inpaint_stage(
    rx: Receiver<Item<Frame>>,
    tx: Sender<Item<FilledFrame>>,
    inpainter: Arc<dyn Inpainter>,
    fill_invalid: bool,
) -> (f64, u64, u64) {
    let (mut seconds, mut filled_frames, mut unmasked) = (0.0, 0u64, 0u64);
    for item in rx.iter() {
        let out = match item {
            Item::Skipped { reason, error } => Item::Skipped { reason, error },
            Item::Ok(frame) => {
                let t = Instant::now();
                if frame.mask.is_none() {
                    unmasked += 1;
                }
                let hole = hole_mask(&frame, fill_invalid).filter(|h| h.count() > 0);
                let r = match &hole {
                    None => Ok(FilledFrame {
                        filled: frame.disparity.clone(),
                        filled_px: Mask::new(frame.disparity.width, frame.disparity.height),
                        frame,
                    }),
                    Some(h) => inpainter.inpaint(&frame.disparity, h).map(|filled| {
                        let mut filled_px = h.clone();
                        for (m, v) in filled_px.data.iter_mut().zip(&filled.data) {
                            if *v <= 0.0 {
                                *m = 0;
                            }
                        }
                        FilledFrame {
                            frame,
                            filled,
                            filled_px,
                        }
                    }),
                };
                seconds += t.elapsed().as_secs_f64();
                match r {
                    Ok(f) => {
                        if hole.is_some() {
                            filled_frames += 1;
                        }
                        Item::Ok(f)
                    }
                    Err(e) => Item::Skipped {
                        reason: "inpainting failed",
                        error: e,
                    },
                }
            }
        };
        if tx.send(out).is_err() {
            break;
        }
    }
    (seconds, filled_frames, unmasked)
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
                let cloud = geometry::reproject(
                    &filled.filled,
                    &cam,
                    Some(&filled.filled_px),
                    cfg.max_depth,
                );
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
                seconds += t.elapsed().as_secs_f64();
                Item::Ok(Processed {
                    filled,
                    cloud,
                    mesh,
                    mesh_stats,
                })
            }
        };
        if tx.send(out).is_err() {
            break;
        }
    }
    seconds
}
