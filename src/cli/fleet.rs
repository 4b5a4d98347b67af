//! `plan`, `run --manifest` and `report`: fleet work units on a batch engine.

use std::time::Instant;

use depthfill::fleet::{self, FleetError, Unit, UnitOutputs, UnitSummary, WrittenOutput};
use depthfill::log::LogReader;
use depthfill::storage::{Location, StorageError};

use super::commands::{outcome, run_options, stop_on_signal};
use super::*;

#[derive(Args)]
pub(crate) struct PlanArgs {
    /// Logs: paths, URIs, or folders / prefixes ending in `/` (every .mcap under them).
    #[arg(required = true)]
    logs: Vec<String>,
    /// Where unit outputs go: PREFIX/<log stem>/<start_ns>-<end_ns>/ (path or URI).
    #[arg(long)]
    outputs: String,
    /// Log seconds per unit; units end at the first chunk boundary after this.
    #[arg(long, default_value_t = 60.0)]
    window: f64,
    /// Also write a Rerun recording per unit (depthfill.rrd).
    #[arg(long)]
    rrd: bool,
    /// The manifest (path or URI; one JSON line per unit).
    #[arg(long, required_unless_present = "dry_run")]
    out: Option<String>,
    /// Print the units instead of writing the manifest.
    #[arg(long)]
    dry_run: bool,
    /// Log summaries read at once (they mostly wait on the store).
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u16).range(1..=256))]
    readers: u16,
    #[command(flatten)]
    store: StoreArgs,
    /// `depthfill run` options for every unit (after `--`).
    #[arg(last = true)]
    run_args: Vec<String>,
}

#[derive(Args)]
pub(crate) struct ReportArgs {
    /// Unit summaries (summary.json; paths or URIs).
    summaries: Vec<String>,
    /// The plan: every unit's summary is read from its output location, and units without
    /// one are reported missing.
    #[arg(long)]
    manifest: Option<String>,
    /// Write the fleet report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the Markdown table here (it is printed either way).
    #[arg(long)]
    markdown: Option<PathBuf>,
    /// Summaries read at once.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u16).range(1..=256))]
    readers: u16,
    #[command(flatten)]
    store: StoreArgs,
}

/// Threads that read summaries at once (`--readers`), at most one an item.
fn readers(n: u16, items: usize) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads((n as usize).min(items).max(1))
        .build()
        .context("starting the summary readers")
}

/// A progress bar over logs on stderr when it is a terminal.
fn log_bar(n: usize) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    if n < 2 || !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    indicatif::ProgressBar::new(n as u64).with_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} log summaries read  {eta}")
            .expect("valid template"),
    )
}

/// `run` options a plan may not carry: the unit's outputs are the plan's.
const NOT_IN_PLANS: &[&str] = &[
    "--out",
    "--rrd",
    "--spawn",
    "--connect",
    "--no-rerun",
    "--ply-dir",
    "--summary-json",
    "--max-frames",
    "--no-clobber",
    "--no-progress",
    "--start",
    "--end",
    "--manifest",
    "--index",
    "--force",
];

/// Parses `run` options as `depthfill run INPUT ARGS...` would.
fn parse_run_args(input: &str, args: &[String]) -> Result<Box<RunArgs>> {
    let argv = ["depthfill", "run", input]
        .into_iter()
        .map(String::from)
        .chain(args.iter().cloned());
    let cli = Cli::try_parse_from(argv).map_err(|e| anyhow::anyhow!("{}", e.render()))?;
    match cli.command {
        Command::Run(a) => Ok(a),
        _ => unreachable!("parsed as run"),
    }
}

fn model_sha256(a: &RunArgs) -> Result<Option<String>> {
    let Some(p) = a.common.inpainter.model_path() else {
        return Ok(None);
    };
    let bytes = depthfill::inpaint::gan::read_weights(&p)
        .with_context(|| format!("reading the model {}", p.display()))?;
    Ok(Some(fleet::sha256_hex(&bytes)))
}

pub(super) fn cmd_plan(a: PlanArgs) -> Result<ExitCode> {
    let store = a.store.options();
    for arg in &a.run_args {
        let name = arg.split('=').next().unwrap_or(arg);
        if NOT_IN_PLANS.contains(&name) {
            bail!("{name} cannot be a unit setting: a unit's outputs are the plan's (--outputs, --rrd)");
        }
    }
    if !(a.window.is_finite() && a.window > 0.0) {
        bail!("--window must be a positive number of seconds");
    }
    let run_args = parse_run_args("plan.mcap", &a.run_args).context("options after --")?;
    let model = model_sha256(&run_args)?;
    let version = env!("CARGO_PKG_VERSION").to_string();
    let hash = fleet::settings_hash(&version, &a.run_args, model.as_deref());
    let prefix = Location::parse(&a.outputs, &store)?.absolute()?.to_string();
    let prefix = prefix.trim_end_matches('/').to_string();
    // Every log with the name its outputs are filed under.
    let mut logs: Vec<(Location, depthfill::storage::Meta, String)> = Vec::new();
    for given in &a.logs {
        if Location::is_prefix(given) {
            let base = Location::parse(given, &store)?.absolute()?;
            let listed = base.list_logs()?;
            if listed.is_empty() {
                tracing::warn!("{given}: no .mcap logs under it");
            }
            let root = base.to_string();
            for (loc, meta) in listed {
                let rel = loc.to_string();
                let rel = rel
                    .strip_prefix(root.trim_end_matches('/'))
                    .unwrap_or(&rel)
                    .trim_start_matches('/')
                    .to_string();
                let name = rel.strip_suffix(".mcap").unwrap_or(&rel).to_string();
                logs.push((loc, meta, name));
            }
        } else {
            let loc = Location::parse(given, &store)?.absolute()?;
            let meta = loc
                .head()?
                .ok_or_else(|| StorageError::NotFound { uri: given.clone() })?;
            let name = fleet::stem(&loc);
            logs.push((loc, meta, name));
        }
    }
    let mut names = std::collections::BTreeMap::new();
    for (loc, _, name) in &logs {
        if let Some(other) = names.insert(name.clone(), loc.to_string()) {
            bail!("{other} and {loc} would share the output folder {prefix}/{name}/: plan them separately, with different --outputs");
        }
    }
    let window_ns = (a.window * 1e9).round() as u64;
    // Summaries are small reads that mostly wait on the store: many logs are read at once
    // (the order of the manifest stays the order of the inputs).
    let bar = log_bar(logs.len());
    let pool = readers(a.readers, logs.len())?;
    let cuts: Vec<Result<Vec<pipeline::TimeRange>>> = pool.install(|| {
        use rayon::prelude::*;
        logs.par_iter()
            .map(|(loc, meta, _)| {
                let t = Instant::now();
                let reader = LogReader::open_at_size(loc, meta.size)?;
                let ranges = fleet::cut(&reader, window_ns).unwrap_or_else(|| {
                    tracing::warn!(
                        "{loc}: no summary or chunk index; planned as one whole-log unit"
                    );
                    vec![fleet::WHOLE_LOG]
                });
                tracing::debug!(
                    "{loc}: {} units in {:.3} s",
                    ranges.len(),
                    t.elapsed().as_secs_f64()
                );
                bar.inc(1);
                Ok(ranges)
            })
            .collect()
    });
    bar.finish_and_clear();
    let mut lines = String::new();
    let mut n = 0usize;
    for ((loc, meta, name), ranges) in logs.iter().zip(cuts) {
        for r in ranges? {
            let dir = fleet::unit_dir(&prefix, name, r);
            let unit = Unit {
                index: n,
                input: loc.to_string(),
                input_meta: meta.clone(),
                start_ns: r.start,
                end_ns: r.end,
                outputs: UnitOutputs {
                    mcap: format!("{dir}/filled.mcap"),
                    summary: format!("{dir}/summary.json"),
                    rrd: a.rrd.then(|| format!("{dir}/depthfill.rrd")),
                    dir,
                },
                version: version.clone(),
                args: a.run_args.clone(),
                model_sha256: model.clone(),
                settings_hash: hash.clone(),
            };
            lines.push_str(&serde_json::to_string(&unit)?);
            lines.push('\n');
            n += 1;
        }
    }
    if a.dry_run {
        print!("{lines}");
    } else if let Some(out) = &a.out {
        Location::parse(out, &store)?.write_all(lines.as_bytes())?;
        eprintln!("planned {n} units from {} logs: {out}", logs.len());
    }
    Ok(Exit::Success.into())
}

/// The unit index: `--index`, else the batch engine's variable.
fn unit_index(a: &RunArgs, manifest: &str) -> Result<usize> {
    if let Some(i) = a.index {
        return Ok(i);
    }
    for var in [
        "JOB_COMPLETION_INDEX",
        "SLURM_ARRAY_TASK_ID",
        "AWS_BATCH_JOB_ARRAY_INDEX",
    ] {
        if let Ok(v) = std::env::var(var) {
            return v.trim().parse().map_err(|_| {
                FleetError::BadIndex {
                    manifest: manifest.into(),
                    msg: format!("{var}={v:?} is not a unit index"),
                }
                .into()
            });
        }
    }
    Err(FleetError::BadIndex {
        manifest: manifest.into(),
        msg: "no unit index: give --index N, or run under an engine that sets \
              JOB_COMPLETION_INDEX, SLURM_ARRAY_TASK_ID or AWS_BATCH_JOB_ARRAY_INDEX"
            .into(),
    }
    .into())
}

pub(super) fn cmd_run_unit(a: Box<RunArgs>) -> Result<ExitCode> {
    let store = a.store.options();
    let manifest = a.manifest.clone().expect("dispatched on --manifest");
    let index = unit_index(&a, &manifest)?;
    let unit = fleet::unit_at(&Location::parse(&manifest, &store)?, index)?;
    let summary_at = Location::parse(&unit.outputs.summary, &store)?;
    let started = Instant::now();
    run_unit(&a, &unit, &summary_at, started).inspect_err(|e| {
        // Whatever stopped the unit is recorded where its summary goes, for the fleet
        // report (best effort: the store may be what failed).
        let s = UnitSummary {
            unit: unit.clone(),
            status: "failed".into(),
            exit: Exit::of_error(e) as u8,
            error: Some(format!("{e:#}")),
            outputs: Vec::new(),
            run: None,
            unit_seconds: started.elapsed().as_secs_f64(),
            upload_seconds: 0.0,
        };
        if let Err(w) = serde_json::to_vec_pretty(&s)
            .map_err(anyhow::Error::from)
            .and_then(|json| Ok(summary_at.write_all(&json)?))
        {
            tracing::warn!("the failed unit's summary could not be written: {w:#}");
        }
    })
}

/// Runs one unit; its summary goes to `summary_at` when it completes.
fn run_unit(a: &RunArgs, unit: &Unit, summary_at: &Location, started: Instant) -> Result<ExitCode> {
    let store = a.store.options();
    let index = unit.index;
    let input = Location::parse(&unit.input, &store)?;
    let meta = input.head()?.ok_or_else(|| StorageError::NotFound {
        uri: unit.input.clone(),
    })?;
    fleet::check_input(unit, &meta)?;
    let run_args = parse_run_args(&unit.input, &unit.args)
        .with_context(|| format!("unit {index}: its run options"))?;
    if model_sha256(&run_args)? != unit.model_sha256 {
        return Err(FleetError::InputChanged {
            input: run_args
                .common
                .inpainter
                .model_path()
                .map_or("the model".into(), |p| p.display().to_string()),
            what: "the model's weights differ from the planned ones".into(),
        }
        .into());
    }
    if !a.force {
        if let Ok(bytes) = summary_at.read_all() {
            if let Ok(done) = serde_json::from_slice::<UnitSummary>(&bytes) {
                if done.completes(unit, &store) {
                    eprintln!(
                        "unit {index} ({} {}-{}) is complete already; --force redoes it",
                        unit.input, unit.start_ns, unit.end_ns
                    );
                    return Ok(Exit::Success.into());
                }
            }
        }
    }
    tracing::info!(
        "unit {index}: {} log time {}..{} ns",
        unit.input,
        unit.start_ns,
        unit.end_ns
    );
    // Outputs are made in a staging folder: beside their targets for local outputs (the
    // final step is a rename), in the temporary folder for object storage (an upload).
    let staging = match summary_at.local() {
        Some(p) => {
            let dir = p.parent().unwrap_or(std::path::Path::new("."));
            let parent = dir.parent().unwrap_or(std::path::Path::new("."));
            std::fs::create_dir_all(parent)
                .with_context(|| format!("creating {}", parent.display()))?;
            tempfile::Builder::new()
                .prefix(".depthfill-unit-")
                .tempdir_in(parent)
                .with_context(|| format!("a staging folder in {}", parent.display()))?
        }
        None => tempfile::Builder::new()
            .prefix("depthfill-unit-")
            .tempdir()
            .context("a staging folder in the temporary directory")?,
    };
    let mcap_local = staging.path().join("filled.mcap");
    let rrd_local = staging.path().join("depthfill.rrd");
    let mut args = run_args;
    args.out = Some(mcap_local.clone());
    if unit.outputs.rrd.is_some() {
        args.rrd = rrd_local.clone();
    } else {
        args.no_rerun = true;
    }
    let opts = run_options(&args, input, Some(unit.range()), stop_on_signal())?;
    let run =
        pipeline::run(opts).with_context(|| format!("unit {index}: processing {}", unit.input))?;
    if run.interrupted {
        // Stopped by a signal (an engine preempting the task): nothing is put in place, so
        // the retry redoes the unit whole.
        bail!("unit {index}: interrupted by a signal; no output was put in place");
    }
    let exit = outcome(&run, args.allow_unmasked);
    // Outputs first, the summary last: a summary with status ok means the unit is whole.
    let upload = Instant::now();
    let mut placed: Vec<(Location, WrittenOutput)> = Vec::new();
    let mut targets = vec![(mcap_local, unit.outputs.mcap.clone())];
    if let Some(r) = &unit.outputs.rrd {
        targets.push((rrd_local, r.clone()));
    }
    for (local, uri) in targets {
        if !local.exists() {
            // A run that wrote no frame keeps nothing (its files are `.partial`).
            continue;
        }
        let size = std::fs::metadata(&local)?.len();
        let at = Location::parse(&uri, &store)?;
        if let Err(e) = at.put_file(&local) {
            for (done, _) in &placed {
                let _ = done.delete();
            }
            return Err(anyhow::Error::from(e).context(format!("unit {index}: output")));
        }
        placed.push((at, WrittenOutput { uri, size }));
    }
    let upload_seconds = upload.elapsed().as_secs_f64();
    let summary = UnitSummary {
        unit: unit.clone(),
        status: "ok".into(),
        exit: exit as u8,
        error: None,
        outputs: placed.into_iter().map(|(_, w)| w).collect(),
        run: Some(run),
        unit_seconds: started.elapsed().as_secs_f64(),
        upload_seconds,
    };
    summary_at
        .write_all(&serde_json::to_vec_pretty(&summary)?)
        .with_context(|| format!("unit {index}: its summary"))?;
    // A complete unit succeeds whatever frames it skipped (the summary and the fleet report
    // count them): a retry would only find it complete.
    eprintln!(
        "unit {index} done (run status {}): {}",
        exit as u8, unit.outputs.dir
    );
    Ok(Exit::Success.into())
}

pub(super) fn cmd_report(a: ReportArgs) -> Result<ExitCode> {
    let store = a.store.options();
    let mut uris: Vec<String> = a.summaries.clone();
    let mut units = None;
    if let Some(m) = &a.manifest {
        let parsed: Vec<Unit> = fleet::read_manifest(&Location::parse(m, &store)?)?
            .into_iter()
            .collect::<Result<_, _>>()?;
        uris.extend(parsed.iter().map(|u| u.outputs.summary.clone()));
        units = Some(parsed);
    }
    if uris.is_empty() {
        bail!("no summaries: give SUMMARY.json files or --manifest");
    }
    // Summaries are small reads that mostly wait on the store: many are read at once.
    let pool = readers(a.readers, uris.len())?;
    let fetched: Vec<Result<Vec<u8>>> = pool.install(|| {
        use rayon::prelude::*;
        uris.par_iter()
            .map(|uri| Ok(Location::parse(uri, &store)?.read_all()?))
            .collect()
    });
    let mut summaries = Vec::new();
    let mut unreadable = Vec::new();
    for (uri, got) in uris.iter().zip(fetched) {
        match got {
            Ok(bytes) => match serde_json::from_slice::<UnitSummary>(&bytes) {
                Ok(s) => summaries.push(s),
                Err(e) => unreadable.push(format!("{uri}: {e}")),
            },
            // Missing summaries of a manifest's units are reported as missing units.
            Err(e)
                if units.is_some()
                    && e.downcast_ref::<StorageError>()
                        .is_some_and(|e| matches!(e, StorageError::NotFound { .. })) => {}
            Err(e) => unreadable.push(format!("{e:#}")),
        }
    }
    let mut r = fleet::FleetReport::merge(&summaries, units.as_deref());
    r.unreadable = unreadable;
    let md = r.markdown();
    print!("{md}");
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&r)? + "\n")
            .with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = &a.markdown {
        std::fs::write(p, &md).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(
        if r.failed > 0 || r.missing > 0 || !r.unreadable.is_empty() {
            Exit::Partial.into()
        } else {
            Exit::Success.into()
        },
    )
}
