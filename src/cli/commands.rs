//! The commands: each turns its arguments into library calls and reports the result.

use super::*;
use depthfill::pose::PoseSource;

fn load_calib(p: &Option<PathBuf>) -> Result<Option<StereoCamera>> {
    p.as_ref()
        .map(|p| {
            StereoCamera::load(p).with_context(|| format!("loading calibration {}", p.display()))
        })
        .transpose()
}

/// Stops reading at the first SIGINT/SIGTERM (the frames in flight are finished and the
/// outputs closed); a second signal ends the process at once.
pub(super) fn stop_on_signal() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let _ = ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!("interrupted: finishing the frames in flight and closing outputs");
    });
    stop
}

pub(super) fn cmd_run(a: Box<RunArgs>) -> Result<ExitCode> {
    let store = a.store.options();
    let log = a.log.clone().context("no input log given")?;
    let input = depthfill::storage::Location::parse(&log, &store)?;
    let range = time_range(&a, &input)?;
    let opts = run_options(&a, input, range, stop_on_signal())?;
    execute(opts, a.allow_unmasked)
}

/// `--start` / `--end` as a log-time range (seconds are counted from the log's first
/// message).
fn time_range(
    a: &RunArgs,
    input: &depthfill::storage::Location,
) -> Result<Option<pipeline::TimeRange>> {
    if a.start.is_none() && a.end.is_none() {
        return Ok(None);
    }
    let needs_start = [a.start, a.end]
        .iter()
        .any(|t| matches!(t, Some(LogTime::FromStart(_))));
    let origin = if needs_start {
        let reader = depthfill::log::LogReader::open_at(input)?;
        reader
            .start_time()?
            .with_context(|| format!("{input}: the log has no messages to count seconds from"))?
    } else {
        0
    };
    let at = |t: Option<LogTime>, default: u64| match t {
        None => default,
        Some(LogTime::Ns(ns)) => ns,
        Some(LogTime::FromStart(s)) => origin.saturating_add((s * 1e9).round() as u64),
    };
    let r = pipeline::TimeRange {
        start: at(a.start, 0),
        end: at(a.end, u64::MAX),
    };
    if r.start >= r.end {
        bail!(
            "--start ({} ns) must be before --end ({} ns)",
            r.start,
            r.end
        );
    }
    Ok(Some(r))
}

/// The pipeline's options from `run`'s arguments.
pub(super) fn run_options(
    a: &RunArgs,
    input: depthfill::storage::Location,
    range: Option<pipeline::TimeRange>,
    stop: Arc<AtomicBool>,
) -> Result<RunOptions> {
    let rerun = if a.no_rerun {
        None
    } else if a.spawn {
        Some(RerunTarget::Spawn)
    } else if let Some(url) = &a.connect {
        Some(RerunTarget::Connect(url.clone()))
    } else {
        Some(RerunTarget::File(a.rrd.clone()))
    };
    Ok(RunOptions {
        input,
        range,
        assembler: AssemblerConfig {
            topics: TopicFlags {
                disparity: a.disparity_topic.clone(),
                mask: a.mask_topic.clone(),
                camera_info: a.camera_info_topic.clone(),
                left: a.left_topic.clone(),
                right: a.right_topic.clone(),
                image: a.image_topic.clone(),
            },
            stereo: a.stereo,
            assume_rectified: a.assume_rectified,
            stamp_tolerance_ns: a.stamp_tolerance,
            pair_window_ns: a.pair_window,
            calib: load_calib(&a.common.calib)?,
            png_scale: PngScale::from(a.common.png_scale),
            mask_labels: a.common.mask_labels.clone(),
            mask_grow: a.common.mask_grow as usize,
            read_poses: a.pose_source != PoseSource::None && a.pose_source != PoseSource::Icp,
        },
        inpainter: a.common.inpainter.build()?,
        matcher: a.matcher.config_for_any_width(),
        fill_invalid: a.common.fill_invalid,
        fusion: depthfill::fusion::FusionConfig {
            window: a.fusion_window as usize,
            pose_source: a.pose_source,
            lone_view: !a.fusion_require_agreement,
            check_log_poses: !a.trust_log_poses,
            ..Default::default()
        },
        mesh: a.mesh.into(),
        mesh_config: MeshConfig {
            max_depth: a.common.max_depth,
            ..MeshConfig::default()
        },
        rerun,
        out_mcap: a.out.clone(),
        out_prefix: a.out_prefix.clone(),
        compression: a.compression.into(),
        ply_dir: a.ply_dir.clone(),
        summary_json: a.summary_json.clone(),
        no_clobber: a.no_clobber,
        progress: (!a.no_progress).then(frame_progress),
        max_frames: a.max_frames,
        stop,
    })
}

/// Runs the pipeline, reports, and maps the summary to the exit status.
fn execute(opts: RunOptions, allow_unmasked: bool) -> Result<ExitCode> {
    let input = opts.input.clone();
    let summary = pipeline::run(opts).with_context(|| format!("processing {input}"))?;
    Ok(outcome(&summary, allow_unmasked).into())
}

/// Reports a finished run and gives its exit status.
pub(super) fn outcome(summary: &RunSummary, allow_unmasked: bool) -> Exit {
    report(summary);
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
    if unpaired > 0 && allow_unmasked {
        tracing::info!("{unpaired} frames without a mask written unfilled (--allow-unmasked)");
    }
    if summary.frames_written == 0 {
        Exit::Nothing
    } else if summary.skipped_total() > 0
        || summary.log_error.is_some()
        || (unpaired > 0 && !allow_unmasked)
    {
        Exit::Partial
    } else {
        Exit::Success
    }
}

fn report(s: &RunSummary) {
    let secs = &s.seconds;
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
            "  no mask within --stamp-tolerance / --pair-window for the frames stamped {} ns{} \
             (exit 2 unless --allow-unmasked)",
            stamps.join(", "),
            if s.unpaired_mask() > stamps.len() as u64 {
                ", ..."
            } else {
                ""
            }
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
        "seconds: read {:.2}, inpaint {:.2}, geometry {:.2}, outputs {:.2}, settle {:.2}, wall {:.2}",
        secs.read, secs.inpaint, secs.geometry, secs.sinks, secs.settle, secs.wall
    );
}

/// A progress bar on stderr when it is a terminal, sized by the log's frame count once known.
fn frame_progress() -> pipeline::Progress {
    use std::io::IsTerminal;
    let bar = if std::io::stderr().is_terminal() {
        indicatif::ProgressBar::new_spinner().with_style(
            indicatif::ProgressStyle::with_template("{spinner} {pos} frames  {per_sec}")
                .expect("valid template"),
        )
    } else {
        indicatif::ProgressBar::hidden()
    };
    /// Clears the bar when the run drops its callback, however the run ended.
    struct Clear(indicatif::ProgressBar);
    impl Drop for Clear {
        fn drop(&mut self) {
            self.0.finish_and_clear();
        }
    }
    let bar = Clear(bar);
    let mut sized = false;
    Box::new(move |done, total| {
        let bar = &bar.0;
        if let (false, Some(n)) = (sized, total) {
            sized = true;
            bar.set_length(n);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} frames  {per_sec}  ETA {eta}",
                )
                .expect("valid template"),
            );
        }
        bar.set_position(done);
    })
}

impl MatcherArgs {
    pub(crate) fn config(&self, width: usize) -> depthfill::stereo::StereoConfig {
        self.config_for_any_width().resolved(width)
    }

    /// Settings whose disparity count, unless given, follows each frame's width.
    pub(crate) fn config_for_any_width(&self) -> depthfill::stereo::StereoConfig {
        depthfill::stereo::StereoConfig {
            disparities: self.disparities.map_or(0, |d| d.div_ceil(16).max(1) * 16),
            paths: self.paths,
            cost_radius: self.cost_radius as usize,
            p1: self.p1,
            p2: self.p2,
            uniqueness: self.uniqueness,
            lr_max_diff: self.lr_max_diff,
            speckle_size: self.speckle_size,
            ..Default::default()
        }
    }
}

/// The Python for the OpenCV reference: `--python`, else `$DEPTHFILL_PYTHON`.
fn python_or_default(flag: &Option<PathBuf>) -> Option<PathBuf> {
    flag.clone()
        .or_else(|| std::env::var_os("DEPTHFILL_PYTHON").map(PathBuf::from))
}

pub(super) fn cmd_eval_stereo(a: EvalStereoArgs) -> Result<ExitCode> {
    use depthfill::eval::stereo as es;
    use depthfill::stereo::Matcher;
    use depthfill::synth::{Sequence, SynthConfig, SynthInput};
    let py = python_or_default(&a.python).unwrap_or_else(|| PathBuf::from("python3"));
    let scratch = tempfile::tempdir().context("scratch folder")?;
    // (name, kind, folder the reference reads, our figures, our seconds)
    let mut rows = Vec::new();
    let mut matcher = Matcher::new();
    let mut judge = |name: String,
                     kind: &str,
                     dir: PathBuf,
                     l: &depthfill::stereo::Grey,
                     r: &depthfill::stereo::Grey,
                     truth: &depthfill::Disparity|
     -> Result<()> {
        let cfg = a.matcher.config(l.width);
        matcher.run(l, r, &cfg)?;
        let t = std::time::Instant::now();
        let m = matcher.run(l, r, &cfg)?;
        let secs = t.elapsed().as_secs_f64();
        let ours = es::figures(&m.disparity, truth);
        let time = ["--time", "5"].map(std::ffi::OsStr::new);
        let reference =
            es::opencv_reference(&py, &a.reference, &dir, &time).map(|v| v["sgbm"].clone());
        eprintln!(
            "{name}: D1 {:.3}, density {:.3}, MAE {:.2} px, {:.0} ms{}",
            ours.d1,
            ours.density,
            ours.mae_px,
            secs * 1e3,
            match &reference {
                Ok(v) => format!(
                    " | SGBM D1 {:.3}, density {:.3}",
                    v["d1"].as_f64().unwrap_or(f64::NAN),
                    v["density"].as_f64().unwrap_or(f64::NAN)
                ),
                Err(e) => format!(" | no SGBM reference: {e}"),
            }
        );
        rows.push(serde_json::json!({
            "dataset": name, "kind": kind, "ours": ours, "ours_seconds": secs,
            "disparities": cfg.disparities,
            "sgbm": reference.as_ref().ok(), "sgbm_missing": reference.err(),
        }));
        Ok(())
    };
    for dir in &a.real {
        let p = es::load_real(dir).with_context(|| format!("reading {}", dir.display()))?;
        judge(
            p.name.clone(),
            "real",
            dir.clone(),
            &p.left,
            &p.right,
            &p.truth,
        )?;
    }
    for k in 0..a.synth_scenes {
        let seq = Sequence::new(SynthConfig {
            width: a.width,
            height: a.height,
            frames: 40,
            seed: Split::from(a.split).seed_offset() + k as u64,
            input: SynthInput::Matcher,
            ..SynthConfig::default()
        })?;
        let f = seq.frame(20);
        let (l, r) = f.images.as_ref().expect("matcher input renders images");
        let dir = scratch.path().join(format!("synth_{k}"));
        es::write_kitti_layout(&dir, l, r, &f.visible)?;
        let name = format!("synth {} scene {k}", Split::from(a.split).name());
        judge(name, "synth", dir, l, r, &f.visible)?;
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let doc = serde_json::json!({ "rows": rows });
    let json_path = a.out.join("results.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&doc)? + "\n")
        .with_context(|| format!("writing {}", json_path.display()))?;
    let mut md = String::from(
        "| dataset | ours D1 | ours density | ours MAE px | ours ms | SGBM D1 | SGBM density | \
         SGBM MAE px | SGBM ms |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in &rows {
        let f = |v: &serde_json::Value, k: &str, p: usize| {
            v.get(k)
                .and_then(|x| x.as_f64())
                .map_or("–".into(), |x| format!("{x:.p$}"))
        };
        let (o, s) = (&r["ours"], &r["sgbm"]);
        let ms = |v: Option<f64>| v.map_or("–".into(), |x| format!("{:.0}", x * 1e3));
        md += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r["dataset"].as_str().unwrap_or(""),
            f(o, "d1", 3),
            f(o, "density", 3),
            f(o, "mae_px", 2),
            ms(r["ours_seconds"].as_f64()),
            f(s, "d1", 3),
            f(s, "density", 3),
            f(s, "mae_px", 2),
            ms(s.get("seconds_median").and_then(|x| x.as_f64())),
        );
    }
    let md_path = a.out.join("results.md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    print!("{md}");
    Ok(Exit::Success.into())
}

pub(super) fn cmd_stereo(a: StereoArgs) -> Result<ExitCode> {
    use depthfill::output;
    use depthfill::stereo;
    output::check_paths(
        &[("--left", &a.left), ("--right", &a.right)],
        &[
            ("--out", Some(&a.out)),
            ("--confidence", a.confidence.as_deref()),
        ],
    )?;
    let cam = load_calib(&a.calib)?;
    let left = stereo::grey::read(&a.left)?;
    let right = stereo::grey::read(&a.right)?;
    let cfg = a.matcher.config(left.width);
    let t = std::time::Instant::now();
    let m = stereo::match_pair(&left, &right, &cfg)
        .with_context(|| format!("matching {} with {}", a.left.display(), a.right.display()))?;
    let secs = t.elapsed().as_secs_f64();
    let staged = output::StagedFile::new(&a.out, false)?;
    disparity::write_disparity(staged.path(), &m.disparity, PngScale::from(a.png_scale))?;
    let conf = match &a.confidence {
        Some(p) => {
            let s = output::StagedFile::new(p, false)?;
            let bytes = m
                .confidence
                .data
                .iter()
                .map(|c| (c * 255.0).round() as u8)
                .collect();
            disparity::write_mask_png(
                s.path(),
                &depthfill::Grid::from_vec(left.width, left.height, bytes)?,
            )?;
            Some(s)
        }
        None => None,
    };
    staged.commit()?;
    if let Some(s) = conf {
        s.commit()?;
    }
    let valid = m.disparity.valid_count();
    let range =
        m.disparity
            .valid_range()
            .map_or("no valid pixel".to_string(), |(lo, hi)| match cam {
                Some(c) => format!(
                    "disparity {lo:.1}–{hi:.1} px, depth {:.1}–{:.1} m",
                    c.depth(hi).unwrap_or(f32::NAN),
                    c.depth(lo).unwrap_or(f32::NAN)
                ),
                None => format!("disparity {lo:.1}–{hi:.1} px"),
            });
    if let Some(p) = &a.summary_json {
        let s = serde_json::json!({
            "width": left.width, "height": left.height, "disparities": cfg.disparities,
            "valid": valid as f64 / m.disparity.data.len() as f64, "seconds": secs,
            "peak_rss_mib": depthfill::peak_rss_mib(),
        });
        std::fs::write(p, serde_json::to_string_pretty(&s)? + "\n")
            .with_context(|| format!("writing {}", p.display()))?;
    }
    eprintln!(
        "{}: {}×{}, {} disparities, {:.1} % valid, {range}, {:.3} s → {}",
        a.left.display(),
        left.width,
        left.height,
        cfg.disparities,
        100.0 * valid as f64 / m.disparity.data.len() as f64,
        secs,
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

pub(super) fn cmd_inpaint(a: InpaintArgs) -> Result<ExitCode> {
    use depthfill::output;
    output::check_paths(
        &[("--disparity", &a.disparity), ("--mask", &a.mask)],
        &[("--out", Some(&a.out)), ("--ply", a.ply.as_deref())],
    )?;
    let d = disparity::read_disparity(&a.disparity, PngScale::from(a.common.png_scale))?;
    let mask = disparity::dilate(
        &disparity::read_mask(&a.mask, &a.common.mask_labels)?,
        a.common.mask_grow as usize,
    );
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
    let inpainter = a.common.inpainter.build()?;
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
    disparity::write_disparity(staged.path(), &filled, PngScale::from(a.common.png_scale))?;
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
        depthfill::sinks::ply::write_cloud(staged.path(), &cloud, None)?;
        staged.commit()?;
        eprintln!(
            "{}: {} points ({} filled)",
            ply.display(),
            cloud.len(),
            cloud.filled_count()
        );
    }
    Ok(Exit::Success.into())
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

pub(super) fn cmd_synth(a: SynthArgs) -> Result<ExitCode> {
    use depthfill::synth::{self, Sequence, SynthConfig};
    let cfg = SynthConfig {
        width: a.width,
        height: a.height,
        frames: a.frames,
        seed: Split::from(a.split).seed_offset() + a.seed,
        fps: a.fps,
        speed: a.speed,
        input: a.input.into(),
        images: a.images,
        look: a.look.into(),
        motion: a.motion,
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
        synth::write_dataset(d, a.split.into(), &seq, |i| bar.set_position(i as u64))?;
        bar.finish_and_clear();
        eprintln!(
            "{}/{}: {} frames",
            d.display(),
            Split::from(a.split).name(),
            a.frames
        );
    }
    eprintln!("{:.1} s", t.elapsed().as_secs_f64());
    Ok(Exit::Success.into())
}

pub(super) fn cmd_demo(a: DemoArgs) -> Result<ExitCode> {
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
    // The defaults of `depthfill run`, with the demo's outputs.
    let opts = RunOptions {
        input: depthfill::storage::Location::Local(input),
        range: None,
        assembler: AssemblerConfig::default(),
        inpainter: a.inpainter.build()?,
        matcher: Default::default(),
        fill_invalid: false,
        fusion: Default::default(),
        mesh: MeshMode::Adaptive,
        mesh_config: MeshConfig::default(),
        rerun: Some(RerunTarget::File(a.dir.join("demo.rrd"))),
        out_mcap: Some(a.dir.join("demo_filled.mcap")),
        out_prefix: "/depthfill".into(),
        compression: depthfill::log::ChunkCompression::Zstd,
        ply_dir: None,
        summary_json: None,
        no_clobber: false,
        progress: Some(frame_progress()),
        max_frames: None,
        stop: stop_on_signal(),
    };
    execute(opts, false)
}

pub(super) fn cmd_train(a: TrainArgs) -> Result<ExitCode> {
    use depthfill::inpaint::gan::train::{self, Source, TrainConfig};
    use depthfill::inpaint::gan::Config;
    let model = Config::variant(&a.variant, a.width, a.size)
        .with_context(|| {
            format!(
                "unknown variant {:?}: expected ca, ca-vl, sa-vl or full",
                a.variant
            )
        })?
        .with_prior(a.prior);
    if !a.size.is_multiple_of(16) || a.width < 2 {
        bail!("--size must be a multiple of 16 and --width at least 2");
    }
    let init = a
        .init
        .as_ref()
        .map(|p| depthfill::inpaint::resolve_model(&p.to_string_lossy()));
    let mut model = match &init {
        Some(p) => depthfill::inpaint::gan::model_config(p)?.0,
        None => model,
    };
    model.robust_norm |= a.robust_norm;
    let source = match &a.data {
        Some(d) => Source::Folder(d.clone()),
        None if !a.from_log.is_empty() => Source::Logs {
            paths: a.from_log.clone(),
            holdout: a.holdout,
        },
        None => Source::Synth {
            scenes: a.synth_scenes,
            width: a.synth_width,
            height: a.synth_width / 2,
            split: depthfill::synth::Split::Train,
            inputs: a.synth_input.iter().map(|&i| i.into()).collect(),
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
    cfg.init = init;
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
    Ok(Exit::Success.into())
}

pub(super) fn cmd_eval(a: EvalArgs) -> Result<ExitCode> {
    use depthfill::eval::{self, metrics};
    let methods = a
        .methods
        .iter()
        .map(|m| m.build())
        .collect::<depthfill::Result<Vec<_>>>()?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut datasets: Vec<(String, Vec<eval::Case>)> = Vec::new();
    // `--synth-scenes 0` evaluates the real data only.
    if a.synth_scenes > 0 {
        datasets.push((
            format!(
                "synth {} split ({} scenes × {} frames, {}×{}, obstacle masks{})",
                Split::from(a.split).name(),
                a.synth_scenes,
                a.synth_frames,
                a.width,
                a.height,
                match a.synth_input {
                    SynthInputArg::Noise => "",
                    SynthInputArg::Matcher => ", input: our matcher on the rendered pair",
                }
            ),
            eval::synth_cases(
                a.split.into(),
                a.synth_scenes,
                a.synth_frames,
                a.width,
                a.height,
                a.synth_input.into(),
            )?,
        ));
    }
    if let Some(mb) = &a.middlebury {
        let gt = disparity::read_pfm(&mb.join("disp0.pfm"))?;
        for side in [64usize, 128] {
            datasets.push((
                // Named by the scene's folder, so reports do not depend on where it lies.
                format!(
                    "{} ({} random {side}×{side} holes, seed {})",
                    mb.file_name().unwrap_or(mb.as_os_str()).to_string_lossy(),
                    a.holes,
                    a.seed
                ),
                eval::random_hole_cases(&gt, side, a.holes, a.seed + side as u64),
            ));
        }
    }
    for log in &a.log {
        use depthfill::selfsup::{self, Frames};
        if a.holdout == 0 {
            bail!("--holdout must be at least 1 with --log");
        }
        let frames =
            selfsup::measured_frames(log, Frames::HeldOut { every: a.holdout }, 40, a.seed)?;
        let w = frames[0].disparity.width;
        // KITTI-car-sized boxes (160×70 at 1242 px wide), scaled with the frame.
        let (bw, bh) = ((160 * w / 1242).max(8), (70 * w / 1242).max(4));
        datasets.push((
            format!(
                "{} (every {}th frame, {} frames; 3 boxes of {bw}×{bh} px over measured pixels \
                 per frame, seed {}; truth: the measurement)",
                log.file_name().unwrap_or(log.as_os_str()).to_string_lossy(),
                a.holdout,
                frames.len(),
                a.seed
            ),
            selfsup::box_cases(&frames, (bw, bh), 3, a.seed),
        ));
    }
    // Real driving: each KITTI frame with a matcher's input, the floor being that matcher's
    // own error on the hole pixels it measured.
    let mut floors: Vec<Option<depthfill::Disparity>> = vec![None; datasets.len()];
    // Object removal on each KITTI frame: (name, the cars masked out of a matcher's input).
    let mut removals = Vec::new();
    let scratch = tempfile::tempdir().context("scratch folder")?;
    let py = python_or_default(&a.python).unwrap_or_else(|| PathBuf::from("python3"));
    for dir in &a.kitti {
        use depthfill::eval::{kitti, stereo as es};
        let p = es::load_real(dir).with_context(|| format!("reading {}", dir.display()))?;
        let sgbm_path = scratch.path().join(format!("{}_sgbm.pfm", p.name));
        let args = [std::ffi::OsStr::new("--sgbm-out"), sgbm_path.as_os_str()];
        if let Err(e) = es::opencv_reference(&py, &a.reference, dir, &args) {
            bail!(
                "the SGBM input for {} failed (--python needs OpenCV): {e}",
                dir.display()
            );
        }
        let sgbm = disparity::read_pfm(&sgbm_path)?;
        let ours = depthfill::stereo::match_pair(
            &p.left,
            &p.right,
            &depthfill::stereo::StereoConfig::for_width(p.left.width),
        )?
        .disparity;
        let cars = kitti::car_blobs(&p.truth, kitti::CAR_MARGIN);
        let seeds: Vec<u64> = (0..3).map(|k| a.seed + k).collect();
        for (matcher, input) in [("OpenCV StereoSGBM", sgbm), ("our matcher", ours)] {
            let cases = kitti::box_cases(&input, &p.truth, &cars, &seeds);
            datasets.push((
                format!(
                    "{} ({matcher} input, {} car-sized boxes of static background × seeds {}–{}, \
                     LiDAR truth)",
                    p.name,
                    kitti::BOXES,
                    seeds[0],
                    seeds[seeds.len() - 1]
                ),
                cases,
            ));
            if let Some(o) = kitti::object_removal(&input, &p.truth) {
                removals.push((format!("{} ({matcher} input, its cars removed)", p.name), o));
            }
            floors.push(Some(input));
        }
    }
    let figures = a.figures.clone().unwrap_or_else(|| a.out.clone());
    std::fs::create_dir_all(&figures).with_context(|| format!("creating {}", figures.display()))?;
    let mut md = metrics::markdown_preamble();
    let mut json = serde_json::Map::new();
    for (k, (name, cases)) in datasets.iter().enumerate() {
        eprintln!("{name}: {} cases", cases.len());
        let tag = format!("dataset{k}");
        let mut reports = eval::evaluate(&methods, cases, Some((&figures, &tag, 3)))?;
        if let Some(Some(input)) = floors.get(k) {
            let mut acc = metrics::Accumulator::default();
            for c in cases {
                let (fill, truth) = depthfill::eval::kitti::floor_case(input, c);
                acc.add(&fill, &truth, &c.hole);
            }
            reports.push(acc.finish("floor: the matcher's own measurement".into()));
        }
        md += &metrics::markdown(name, &reports);
        let names: Vec<String> = methods.iter().map(|m| m.name()).collect();
        md += &metrics::figures_caption(&tag, &names);
        json.insert(name.clone(), serde_json::to_value(&reports)?);
    }
    for (name, o) in &removals {
        md += &format!(
            "\n### {name}\n\nThe CAD-model cars (dense truth patches) dilated by {} px are \
             the hole. In front of the car: the share of the fill over the car's silhouette \
             that is more than 1 px above the car's own disparity (an impossible background: the \
             car hid it). The same over the whole hole compares each margin pixel with the \
             nearest car column's largest disparity; the road below a car is nearer than the car, \
             so there a correct fill counts too (see the truth's row). Road deviation: mean \
             |fill − the v-disparity line fitted to the road truth around the cars| over the \
             hole's lower quarter{}.\n\n\
             | method | filled px | in front of the car | the same, margin included | road \
             deviation px |\n|---|---|---|---|---|\n",
            depthfill::eval::kitti::CAR_MARGIN,
            if o.road.is_none() {
                " (no road fit: too little truth around)"
            } else {
                ""
            }
        );
        let mut rows = serde_json::Map::new();
        let mut row = |label: &str, key: String, f: depthfill::eval::kitti::RemovalFigures| {
            md += &format!(
                "| {label} | {} | {} | {:.4} | {} |\n",
                f.filled_pixels,
                if f.filled_on_car > 0 {
                    format!("{:.4}", f.in_front)
                } else {
                    "–".into()
                },
                f.in_front_with_margin,
                f.road_deviation_px
                    .map_or("–".into(), |v| format!("{v:.2}"))
            );
            rows.insert(key, serde_json::to_value(f)?);
            anyhow::Ok(())
        };
        for m in &methods {
            let filled = m.inpaint(&o.case.input, &o.case.hole)?;
            m.take_report();
            row(&m.name(), m.name(), o.figures(&filled))?;
        }
        // The measured background of the margin around the car: where the road nearer than
        // the car is, a correct fill is "in front" too.
        row(
            "LiDAR truth in the margin (not a fill)",
            "truth_in_margin".into(),
            o.figures(&o.case.truth.without(&o.cars)),
        )?;
        json.insert(name.clone(), serde_json::Value::Object(rows));
    }
    if a.fusion_scenes > 0 {
        use depthfill::eval::fusion as ef;
        let cfg = ef::FusionEvalConfig {
            split: a.split.into(),
            scenes: a.fusion_scenes,
            frames: a.fusion_frames,
            width: a.fusion_width,
            height: a.fusion_height,
            input: a.fusion_input.into(),
            fusion: depthfill::fusion::FusionConfig {
                window: a.fusion_window,
                pose_source: a.pose_source,
                lone_view: !a.fusion_require_agreement,
                check_log_poses: !a.trust_log_poses,
                ..Default::default()
            },
        };
        let inpainter = methods.first().context("--methods names no inpainter")?;
        let e = ef::evaluate(&cfg, inpainter.as_ref())?;
        md += &ef::markdown(&e);
        json.insert("fusion".into(), serde_json::to_value(&e)?);
    }
    std::fs::write(
        a.out.join("results.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    std::fs::write(a.out.join("results.md"), &md)?;
    print!("{md}");
    Ok(Exit::Success.into())
}

pub(super) fn cmd_bench(a: BenchArgs) -> Result<ExitCode> {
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
        python: python_or_default(&a.python),
        stereo_reference: a.stereo_reference.clone(),
        only_stereo: a.only_stereo,
        only_inpaint: a.only_inpaint,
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
    Ok(Exit::Success.into())
}
