//! Writing ROS 2 MCAP logs (zstd chunks, `ros2msg` schemas that standard tools decode).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use super::ros2;
use crate::error::{Error, Result};

/// Chunk compression of a written log. zstd is the ROS 2 default; lz4 compresses about
/// three times faster into larger files; every MCAP reader handles all three.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ChunkCompression {
    #[default]
    Zstd,
    Lz4,
    None,
}

pub struct Ros2Writer {
    path: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    schemas: HashMap<&'static str, u16>,
    sequence: u32,
}

impl Ros2Writer {
    pub fn create(path: &Path, library: &str) -> Result<Self> {
        Self::create_with(path, library, ChunkCompression::Zstd)
    }

    pub fn create_with(path: &Path, library: &str, compression: ChunkCompression) -> Result<Self> {
        let file = File::create(path).map_err(|e| Error::io(path, e))?;
        let writer = mcap::WriteOptions::new()
            .compression(match compression {
                ChunkCompression::Zstd => Some(mcap::Compression::Zstd),
                ChunkCompression::Lz4 => Some(mcap::Compression::Lz4),
                ChunkCompression::None => None,
            })
            // Level 1: point clouds of floats barely compress further at higher levels,
            // and the default level made compression the costliest output step.
            .compression_level(1)
            // In-line compression: zstd's worker pool first copies every chunk into its own
            // job buffers (9 % of a pipeline run's CPU in memmove) and competes with the
            // pipeline's stages for the same cores.
            .compression_threads(0)
            .profile("ros2")
            .library(library)
            .create(BufWriter::new(file))
            .map_err(|err| Error::Mcap {
                path: path.to_path_buf(),
                err,
            })?;
        Ok(Ros2Writer {
            path: path.to_path_buf(),
            writer: Some(writer),
            schemas: HashMap::new(),
            sequence: 0,
        })
    }

    fn merr(&self, err: mcap::McapError) -> Error {
        Error::Mcap {
            path: self.path.clone(),
            err,
        }
    }

    fn inner(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>> {
        self.writer
            .as_mut()
            .ok_or_else(|| Error::Invalid("MCAP output already finished".into()))
    }

    /// Adds a channel of one of the ROS 2 message types this crate writes.
    pub fn channel(&mut self, schema_name: &'static str, topic: &str) -> Result<u16> {
        let sid = match self.schemas.get(schema_name) {
            Some(id) => *id,
            None => {
                let text = ros2::schema_text(schema_name).ok_or_else(|| {
                    Error::Invalid(format!("no ros2msg schema for {schema_name}"))
                })?;
                let r = self
                    .inner()?
                    .add_schema(schema_name, "ros2msg", text.as_bytes());
                let id = r.map_err(|e| self.merr(e))?;
                self.schemas.insert(schema_name, id);
                id
            }
        };
        let r = self
            .inner()?
            .add_channel(sid, topic, "cdr", &BTreeMap::new());
        r.map_err(|e| self.merr(e))
    }

    pub fn write(&mut self, channel: u16, log_time: u64, data: &[u8]) -> Result<()> {
        self.sequence += 1;
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time,
            publish_time: log_time,
        };
        let r = self.inner()?.write_to_known_channel(&header, data);
        r.map_err(|e| self.merr(e))
    }

    /// Writes the summary and footer; the file is complete after this.
    pub fn finish(&mut self) -> Result<()> {
        if let Some(mut w) = self.writer.take() {
            w.finish().map_err(|e| self.merr(e))?;
        }
        Ok(())
    }
}
