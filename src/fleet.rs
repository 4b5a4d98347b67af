//! Fleet processing: a plan cuts logs into work units (one JSON line each) at chunk
//! boundaries from their summaries alone; a batch engine runs one unit per task
//! (`depthfill run --manifest units.jsonl --index N`); unit summaries merge into a fleet
//! report. Units are named by their input and time range, so a retried unit redoes the same
//! work and lands on the same names.

use std::collections::BTreeMap;

use sha2::{Digest, Sha256};

use crate::log::LogReader;
use crate::pipeline::{RunSummary, TimeRange};
use crate::storage::{Location, Meta};

/// Why a fleet command refused to go on; each has its own exit status in the CLI.
#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    /// A manifest (or a line of it) that is not a unit.
    #[error("{manifest}, line {line}: not a work unit ({msg})")]
    BadManifest {
        manifest: String,
        line: usize,
        msg: String,
    },
    /// An index beyond the manifest, or none given.
    #[error("{manifest}: {msg}")]
    BadIndex { manifest: String, msg: String },
    /// The input is not what the plan saw.
    #[error("{input}: changed since planning ({what}); plan again")]
    InputChanged { input: String, what: String },
}

/// Where a unit's outputs go.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct UnitOutputs {
    /// `PREFIX/<input stem>/<start_ns>-<end_ns>`.
    pub dir: String,
    pub mcap: String,
    pub summary: String,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub rrd: Option<String>,
}

/// One work unit: a time range of one log, with everything needed to run it anywhere.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Unit {
    pub index: usize,
    pub input: String,
    /// Size and ETag (objects) or mtime (files) when planned; a unit refuses an input that
    /// differs.
    pub input_meta: Meta,
    /// Log time, ns, half-open.
    pub start_ns: u64,
    pub end_ns: u64,
    pub outputs: UnitOutputs,
    /// The depthfill version that planned it.
    pub version: String,
    /// `depthfill run` options that affect the outputs (the inpainter, fusion, topics...).
    pub args: Vec<String>,
    /// SHA-256 of the model file the inpainter option names, when it names one.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub model_sha256: Option<String>,
    /// SHA-256 over version, args and model hash: outputs made with other settings are
    /// not taken as this unit's.
    pub settings_hash: String,
}

impl Unit {
    pub fn range(&self) -> TimeRange {
        TimeRange {
            start: self.start_ns,
            end: self.end_ns,
        }
    }
}

/// The settings hash of a unit.
pub fn settings_hash(version: &str, args: &[String], model_sha256: Option<&str>) -> String {
    let canonical = serde_json::json!({
        "version": version,
        "args": args,
        "model_sha256": model_sha256,
    });
    hex(&Sha256::digest(canonical.to_string().as_bytes()))
}

pub fn sha256_hex(data: &[u8]) -> String {
    hex(&Sha256::digest(data))
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Time ranges of one log's units: cut at the first chunk boundary at least `window_ns` after
/// the unit's start, from the summary's chunk index alone. None when the log has no chunk
/// index (it is then one whole-log unit).
pub fn cut(reader: &LogReader, window_ns: u64) -> Option<Vec<TimeRange>> {
    let summary = reader.summary()?;
    let mut starts: Vec<(u64, u64)> = summary
        .chunk_indexes
        .iter()
        .filter(|c| !(c.message_start_time == 0 && c.message_end_time == 0))
        .map(|c| (c.message_start_time, c.message_end_time))
        .collect();
    if starts.is_empty() {
        return None;
    }
    starts.sort_unstable();
    let first = starts[0].0;
    let last = starts.iter().map(|s| s.1).max().unwrap_or(first);
    let mut ranges = Vec::new();
    let mut unit_start = first;
    for &(s, _) in &starts[1..] {
        if s > unit_start && s - unit_start >= window_ns {
            ranges.push(TimeRange {
                start: unit_start,
                end: s,
            });
            unit_start = s;
        }
    }
    ranges.push(TimeRange {
        start: unit_start,
        end: last.saturating_add(1),
    });
    Some(ranges)
}

/// The unit's folder name under the output prefix.
pub fn unit_dir(prefix: &str, input_stem: &str, r: TimeRange) -> String {
    format!(
        "{}/{}/{}-{}",
        prefix.trim_end_matches('/'),
        input_stem,
        r.start,
        r.end
    )
}

/// The whole-log range of a log without a chunk index.
pub const WHOLE_LOG: TimeRange = TimeRange {
    start: 0,
    end: u64::MAX,
};

/// Reads a manifest: one unit per non-empty line.
pub fn read_manifest(at: &Location) -> crate::Result<Vec<Result<Unit, FleetError>>> {
    let bytes = at.read_all()?;
    let text = String::from_utf8_lossy(&bytes);
    Ok(text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str::<Unit>(l).map_err(|e| FleetError::BadManifest {
                manifest: at.to_string(),
                line: i + 1,
                msg: e.to_string(),
            })
        })
        .collect())
}

/// Unit `index` of a manifest.
pub fn unit_at(at: &Location, index: usize) -> crate::Result<Unit> {
    let units = read_manifest(at)?;
    let n = units.len();
    let unit = units
        .into_iter()
        .nth(index)
        .ok_or_else(|| FleetError::BadIndex {
            manifest: at.to_string(),
            msg: format!("index {index} is out of range: the manifest has {n} units (0..{n})"),
        });
    Ok(unit??)
}

impl From<FleetError> for crate::Error {
    fn from(e: FleetError) -> Self {
        crate::Error::Fleet(e)
    }
}

/// Checks the input against what the plan recorded.
pub fn check_input(unit: &Unit, now: &Meta) -> Result<(), FleetError> {
    let was = &unit.input_meta;
    let what = if now.size != was.size {
        Some(format!("size {} bytes, planned {}", now.size, was.size))
    } else if was.etag.is_some() && now.etag != was.etag {
        Some(format!(
            "ETag {}, planned {}",
            now.etag.as_deref().unwrap_or("none"),
            was.etag.as_deref().unwrap_or("none")
        ))
    } else if was.mtime_ns.is_some() && now.mtime_ns != was.mtime_ns {
        Some("modification time differs".to_string())
    } else {
        None
    };
    match what {
        Some(what) => Err(FleetError::InputChanged {
            input: unit.input.clone(),
            what,
        }),
        None => Ok(()),
    }
}

/// An output of a unit as written.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct WrittenOutput {
    pub uri: String,
    pub size: u64,
}

/// What a unit leaves beside its outputs: written last, so that its presence with status
/// `ok` means the unit is complete.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct UnitSummary {
    pub unit: Unit,
    /// `ok` or `failed`.
    pub status: String,
    /// The exit status `depthfill run` gives for the run (0 all frames, 2 some skipped, 3
    /// none).
    pub exit: u8,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub error: Option<String>,
    #[serde(default)]
    pub outputs: Vec<WrittenOutput>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub run: Option<RunSummary>,
    /// Seconds from the unit's start to its summary: reading, processing and uploads.
    pub unit_seconds: f64,
    /// Seconds spent uploading.
    pub upload_seconds: f64,
}

impl UnitSummary {
    /// Whether this summary shows `unit` done with the same settings and its outputs still
    /// in place at their recorded sizes.
    pub fn completes(&self, unit: &Unit, opts: &crate::storage::StoreOptions) -> bool {
        if self.status != "ok"
            || self.unit.settings_hash != unit.settings_hash
            || self.unit.input != unit.input
            || self.unit.range() != unit.range()
            || self.unit.input_meta != unit.input_meta
        {
            return false;
        }
        self.outputs.iter().all(|o| {
            Location::parse(&o.uri, opts)
                .and_then(|l| l.head())
                .is_ok_and(|m| m.is_some_and(|m| m.size == o.size))
        })
    }
}

/// The fleet report: unit summaries merged.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct FleetReport {
    pub units: usize,
    pub ok: usize,
    pub failed: usize,
    /// Units of the manifest with no summary.
    pub missing: usize,
    pub frames_read: u64,
    pub frames_written: u64,
    pub frames_filled: u64,
    pub frames_unfilled: BTreeMap<String, u64>,
    pub skipped: BTreeMap<String, u64>,
    /// Seconds per stage, summed over units.
    pub seconds: BTreeMap<String, f64>,
    pub unit_seconds: f64,
    pub upload_seconds: f64,
    pub points: u64,
    pub failed_units: Vec<FailedUnit>,
    pub missing_units: Vec<MissingUnit>,
    /// Summaries that could not be read.
    pub unreadable: Vec<String>,
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct FailedUnit {
    pub index: usize,
    pub input: String,
    pub start_ns: u64,
    pub end_ns: u64,
    pub error: String,
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct MissingUnit {
    pub index: usize,
    pub input: String,
    pub start_ns: u64,
    pub end_ns: u64,
    pub summary: String,
}

impl FleetReport {
    /// Merges summaries; with `manifest`, its units without a summary among them are
    /// `missing`. A unit counted twice (two summaries of one unit) counts once, the last.
    pub fn merge(summaries: &[UnitSummary], manifest: Option<&[Unit]>) -> FleetReport {
        let mut by_key: BTreeMap<(String, u64, u64), &UnitSummary> = BTreeMap::new();
        for s in summaries {
            by_key.insert((s.unit.input.clone(), s.unit.start_ns, s.unit.end_ns), s);
        }
        let mut r = FleetReport::default();
        for s in by_key.values() {
            r.units += 1;
            r.unit_seconds += s.unit_seconds;
            r.upload_seconds += s.upload_seconds;
            if s.status != "ok" {
                r.failed += 1;
                r.failed_units.push(FailedUnit {
                    index: s.unit.index,
                    input: s.unit.input.clone(),
                    start_ns: s.unit.start_ns,
                    end_ns: s.unit.end_ns,
                    error: s.error.clone().unwrap_or_else(|| "(no message)".into()),
                });
                continue;
            }
            r.ok += 1;
            if let Some(run) = &s.run {
                r.frames_read += run.frames_read;
                r.frames_written += run.frames_written;
                r.frames_filled += run.frames_filled;
                r.points += run.points;
                for (k, v) in &run.frames_unfilled {
                    *r.frames_unfilled.entry(k.clone()).or_default() += v;
                }
                for (k, v) in &run.skipped {
                    *r.skipped.entry(k.clone()).or_default() += v;
                }
                for (k, v) in run.seconds.named() {
                    *r.seconds.entry(k.to_string()).or_default() += v;
                }
            }
        }
        if let Some(units) = manifest {
            for u in units {
                if !by_key.contains_key(&(u.input.clone(), u.start_ns, u.end_ns)) {
                    r.missing += 1;
                    r.units += 1;
                    r.missing_units.push(MissingUnit {
                        index: u.index,
                        input: u.input.clone(),
                        start_ns: u.start_ns,
                        end_ns: u.end_ns,
                        summary: u.outputs.summary.clone(),
                    });
                }
            }
        }
        r
    }

    /// The report as a Markdown page.
    pub fn markdown(&self) -> String {
        let mut s = String::from("# Fleet report\n\n| | |\n|---|---:|\n");
        let mut row = |k: &str, v: String| s.push_str(&format!("| {k} | {v} |\n"));
        row("units", self.units.to_string());
        row("ok", self.ok.to_string());
        row("failed", self.failed.to_string());
        row("missing", self.missing.to_string());
        row("frames read", self.frames_read.to_string());
        row("frames written", self.frames_written.to_string());
        row("frames inpainted", self.frames_filled.to_string());
        row("points", self.points.to_string());
        row("unit seconds", format!("{:.1}", self.unit_seconds));
        row("upload seconds", format!("{:.1}", self.upload_seconds));
        if !self.frames_unfilled.is_empty() || !self.skipped.is_empty() {
            s.push_str("\n| frames | reason | count |\n|---|---|---:|\n");
            for (k, v) in &self.frames_unfilled {
                s.push_str(&format!("| unfilled | {k} | {v} |\n"));
            }
            for (k, v) in &self.skipped {
                s.push_str(&format!("| skipped | {k} | {v} |\n"));
            }
        }
        if !self.seconds.is_empty() {
            s.push_str("\n| stage | seconds |\n|---|---:|\n");
            for (k, v) in &self.seconds {
                s.push_str(&format!("| {k} | {v:.2} |\n"));
            }
        }
        if !self.failed_units.is_empty() {
            s.push_str(
                "\n## Failed units\n\n| index | input | range (ns) | error |\n|---:|---|---|---|\n",
            );
            for u in &self.failed_units {
                s.push_str(&format!(
                    "| {} | {} | {}-{} | {} |\n",
                    u.index,
                    u.input,
                    u.start_ns,
                    u.end_ns,
                    u.error.replace('|', "\\|").replace('\n', " ")
                ));
            }
        }
        if !self.missing_units.is_empty() {
            s.push_str("\n## Missing units (no summary)\n\n| index | input | range (ns) |\n|---:|---|---|\n");
            for u in &self.missing_units {
                s.push_str(&format!(
                    "| {} | {} | {}-{} |\n",
                    u.index, u.input, u.start_ns, u.end_ns
                ));
            }
        }
        if !self.unreadable.is_empty() {
            s.push_str("\n## Unreadable summaries\n\n");
            for u in &self.unreadable {
                s.push_str(&format!("- {u}\n"));
            }
        }
        s
    }
}

/// The stem of a log's name (`drive.mcap` → `drive`), for its units' folder.
pub fn stem(at: &Location) -> String {
    let name = at.file_name();
    name.strip_suffix(".mcap").unwrap_or(&name).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(i: usize, input: &str, s: u64, e: u64) -> Unit {
        Unit {
            index: i,
            input: input.into(),
            input_meta: Meta {
                size: 10,
                etag: Some("\"e1\"".into()),
                mtime_ns: None,
            },
            start_ns: s,
            end_ns: e,
            outputs: UnitOutputs {
                dir: format!("out/{i}"),
                mcap: format!("out/{i}/filled.mcap"),
                summary: format!("out/{i}/summary.json"),
                rrd: None,
            },
            version: "0.1.0".into(),
            args: vec![],
            model_sha256: None,
            settings_hash: settings_hash("0.1.0", &[], None),
        }
    }

    #[test]
    fn the_settings_hash_changes_with_any_setting() {
        let a = settings_hash("0.1.0", &["--fusion-window".into(), "5".into()], None);
        assert_eq!(
            a,
            settings_hash("0.1.0", &["--fusion-window".into(), "5".into()], None)
        );
        assert_ne!(
            a,
            settings_hash("0.1.0", &["--fusion-window".into(), "6".into()], None)
        );
        assert_ne!(
            a,
            settings_hash("0.2.0", &["--fusion-window".into(), "5".into()], None)
        );
        assert_ne!(
            a,
            settings_hash("0.1.0", &["--fusion-window".into(), "5".into()], Some("ab"))
        );
    }

    #[test]
    fn an_input_that_changed_size_or_etag_is_refused() {
        let u = unit(0, "s3://b/a.mcap", 0, 5);
        assert!(check_input(&u, &u.input_meta).is_ok());
        let mut bigger = u.input_meta.clone();
        bigger.size += 1;
        assert!(matches!(
            check_input(&u, &bigger),
            Err(FleetError::InputChanged { .. })
        ));
        let mut other = u.input_meta.clone();
        other.etag = Some("\"e2\"".into());
        let e = check_input(&u, &other).unwrap_err();
        assert!(e.to_string().contains("ETag"), "{e}");
    }

    #[test]
    fn a_report_counts_failures_and_missing_units_once() {
        let units = vec![unit(0, "a", 0, 5), unit(1, "a", 5, 9), unit(2, "b", 0, 4)];
        let run = RunSummary {
            frames_read: 3,
            frames_written: 3,
            frames_filled: 2,
            skipped: BTreeMap::from([("damaged_chunk".to_string(), 1)]),
            ..Default::default()
        };
        let ok = UnitSummary {
            unit: units[0].clone(),
            status: "ok".into(),
            exit: 2,
            error: None,
            outputs: vec![],
            run: Some(run),
            unit_seconds: 1.0,
            upload_seconds: 0.5,
        };
        let failed = UnitSummary {
            unit: units[1].clone(),
            status: "failed".into(),
            exit: 1,
            error: Some("upload failed".into()),
            outputs: vec![],
            run: None,
            unit_seconds: 0.2,
            upload_seconds: 0.0,
        };
        let r = FleetReport::merge(&[ok.clone(), failed, ok], Some(&units));
        assert_eq!((r.units, r.ok, r.failed, r.missing), (3, 1, 1, 1));
        assert_eq!(r.frames_written, 3);
        assert_eq!(r.skipped["damaged_chunk"], 1);
        assert_eq!(r.missing_units[0].input, "b");
        assert!(r.markdown().contains("upload failed"));
    }
}
