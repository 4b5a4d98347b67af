//! Typed library errors. Each variant carries the context a user needs to find the problem
//! (file, topic, frame stamp); the binary adds its own context with `anyhow`.

use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    // The source is part of the message (not `#[source]`), so `{:#}` chains do not repeat it.
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },
    /// A file whose content is not what its format requires.
    #[error("{}: {msg}", path.display())]
    Format { path: PathBuf, msg: String },
    /// A message in a log that cannot be decoded or used.
    #[error("topic {topic}, stamp {stamp_ns} ns: {msg}")]
    Message {
        topic: String,
        stamp_ns: u64,
        msg: String,
    },
    #[error("{}: MCAP: {}", path.display(), with_cause(err))]
    Mcap { path: PathBuf, err: mcap::McapError },
    #[error("calibration: {0}")]
    Calib(String),
    #[error("model: {0}")]
    Model(String),
    #[error("rerun: {0}")]
    Rerun(String),
    /// An input that is a folder, FIFO, device or socket.
    #[error("{}: not a regular file ({kind})", path.display())]
    NotRegularFile { path: PathBuf, kind: &'static str },
    #[error("{}: the file is empty", .0.display())]
    EmptyFile(PathBuf),
    /// Two paths of a run (input or outputs) that are the same file.
    #[error("{second} {} is the same file as {first} ({})", path.display(), resolved.display())]
    PathConflict {
        first: String,
        second: String,
        path: PathBuf,
        resolved: PathBuf,
    },
    /// `--no-clobber` and the output exists.
    #[error("{}: exists (--no-clobber)", .0.display())]
    OutputExists(PathBuf),
    #[error("{}: in use by another depthfill run (pid {pid}; lock file {})", dir.display(), lock.display())]
    FolderInUse {
        dir: PathBuf,
        pid: u32,
        lock: PathBuf,
    },
    /// An output that failed during the run; the run stops.
    #[error("{name} output {}: {err}", path.display())]
    Output {
        name: &'static str,
        path: PathBuf,
        err: Box<Error>,
    },
    /// A topic flag naming a topic the log does not have.
    #[error("topic {topic} is not in the log; it has: {available}")]
    TopicNotInLog { topic: String, available: String },
    /// Several topics fit a role and no flag chose one.
    #[error("several {role} topics in the log: {}; choose one with {flag}", candidates.join(", "))]
    AmbiguousTopic {
        role: &'static str,
        candidates: Vec<String>,
        flag: &'static str,
    },
    /// A topic flag naming a topic of a type that cannot fill its role.
    #[error("{flag} {topic} carries {schema}, not {expected}")]
    TopicType {
        flag: &'static str,
        topic: String,
        schema: String,
        expected: &'static str,
    },
    #[error(
        "no disparity topic found (stereo_msgs/msg/DisparityImage, or an image topic named \
         *disp*); the log has: {available}"
    )]
    NoDisparityTopic { available: String },
    /// Two images that must agree in size do not.
    #[error("{what} is {}×{}, {other} is {}×{}", got.0, got.1, expected.0, expected.1)]
    SizeMismatch {
        what: &'static str,
        got: (usize, usize),
        other: &'static str,
        expected: (usize, usize),
    },
    /// An image size that is empty or beyond the pixel limit.
    #[error("{what}: image {}×{} {reason}", size.0, size.1)]
    ImageSize {
        what: String,
        size: (usize, usize),
        reason: String,
    },
    /// An error about one log as a whole (its topics, say).
    #[error("{}: {err}", path.display())]
    Log { path: PathBuf, err: Box<Error> },
    /// A chunk of a log that could not be read; reading goes on after it.
    #[error("{}: chunk at byte {offset} skipped: {}", path.display(), with_cause(err))]
    DamagedChunk {
        path: PathBuf,
        offset: u64,
        err: mcap::McapError,
    },
    /// A run that failed after writing: existing outputs are untouched, and what it wrote is
    /// kept in `partial`.
    #[error(
        "{err}; existing outputs are untouched, what this run wrote is in {}",
        list_paths(partial)
    )]
    RunFailed {
        err: Box<Error>,
        partial: Vec<PathBuf>,
    },
    /// A pipeline stage that could not start or ended abnormally.
    #[error("the {stage} stage {msg}")]
    Stage { stage: &'static str, msg: String },
    /// Training without candle's second-order gradient mode, which the gradient penalty needs.
    #[error(
        "training needs CANDLE_GRAD_DO_NOT_DETACH=1 in the environment before any thread \
         starts (the depthfill binary sets it); without it candle silently drops the \
         gradient penalty's parameter gradients"
    )]
    GradientMode,
    /// A file or object that could not be read or written (local, or object storage).
    #[error(transparent)]
    Storage(#[from] crate::storage::StorageError),
    #[error(transparent)]
    Fleet(crate::fleet::FleetError),
    #[error("{0}")]
    Invalid(String),
}

/// An error's message followed by its causes (the mcap crate's I/O errors keep "No space
/// left on device" in their source).
pub(crate) fn with_cause(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let c_text = c.to_string();
        if !s.contains(&c_text) {
            s = format!("{s}: {c_text}");
        }
        cause = c.source();
    }
    s
}

fn list_paths(ps: &[PathBuf]) -> String {
    ps.iter()
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            err: source,
        }
    }
    pub fn format(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::Format {
            path: path.into(),
            msg: msg.into(),
        }
    }
    pub fn message(topic: &str, stamp_ns: u64, msg: impl Into<String>) -> Self {
        Error::Message {
            topic: topic.to_string(),
            stamp_ns,
            msg: msg.into(),
        }
    }
}

impl From<candle_core::Error> for Error {
    fn from(e: candle_core::Error) -> Self {
        Error::Model(e.to_string())
    }
}
