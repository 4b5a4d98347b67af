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
    #[error("{}: MCAP: {err}", path.display())]
    Mcap { path: PathBuf, err: mcap::McapError },
    #[error("calibration: {0}")]
    Calib(String),
    #[error("model: {0}")]
    Model(String),
    #[error("rerun: {0}")]
    Rerun(String),
    #[error("{0}")]
    Invalid(String),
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
