//! Streaming MCAP reading: the summary (when the file has one) for channel discovery and
//! message counts, then messages in file order with memory bounded by the largest chunk.

use std::fs::File;
use std::io::{BufReader, Read, Seek};
use std::path::{Path, PathBuf};

use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};

use crate::error::{Error, Result};

/// A channel as listed in the log's summary.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub schema_name: String,
    pub message_encoding: String,
    pub message_count: Option<u64>,
}

pub struct LogReader {
    path: PathBuf,
    summary: Option<mcap::Summary>,
}

/// Most bytes one record may claim; a corrupt length beyond this is an error, not an allocation.
const RECORD_LIMIT: usize = 1 << 30;

impl LogReader {
    /// Opens a log and reads its summary section if it has a readable one (a log cut off
    /// mid-write has none; it is still read message by message).
    pub fn open(path: &Path) -> Result<Self> {
        let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
        let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let summary = match read_summary(&mut file, len) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(
                    "{}: summary section unreadable ({e}); reading messages in order",
                    path.display()
                );
                None
            }
        };
        Ok(LogReader {
            path: path.to_path_buf(),
            summary,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Channels from the summary, or None when the log has no summary.
    pub fn channels(&self) -> Option<Vec<ChannelInfo>> {
        let s = self.summary.as_ref()?;
        let counts = s.stats.as_ref().map(|st| &st.channel_message_counts);
        let mut out: Vec<ChannelInfo> = s
            .channels
            .values()
            .map(|c| ChannelInfo {
                id: c.id,
                topic: c.topic.clone(),
                schema_name: c
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
                message_encoding: c.message_encoding.clone(),
                message_count: counts.and_then(|m| m.get(&c.id).copied()),
            })
            .collect();
        out.sort_by_key(|c| c.id);
        Some(out)
    }

    /// Messages in file order. Errors (a truncated file, a bad chunk) end the stream after
    /// the last message that could be read.
    pub fn messages(&self) -> Result<mcap::io::MessageReader<BufReader<File>>> {
        let file = File::open(&self.path).map_err(|e| Error::io(&self.path, e))?;
        let opts = mcap::sans_io::LinearReaderOptions::default()
            .with_record_length_limit(RECORD_LIMIT)
            .with_validate_chunk_crcs(true);
        Ok(mcap::io::MessageReader::new_with_options(
            BufReader::with_capacity(1 << 20, file),
            opts,
        ))
    }
}

fn read_summary<R: Read + Seek>(src: &mut R, len: u64) -> mcap::McapResult<Option<mcap::Summary>> {
    let mut reader = SummaryReader::new_with_options(
        SummaryReaderOptions::default()
            .with_file_size(len)
            .with_record_length_limit(RECORD_LIMIT),
    );
    while let Some(event) = reader.next_event() {
        match event? {
            SummaryReadEvent::ReadRequest(n) => {
                let read = src.read(reader.insert(n))?;
                reader.notify_read(read);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = src.seek(to)?;
                reader.notify_seeked(pos);
            }
        }
    }
    Ok(reader.finish())
}
