//! Streaming MCAP reading: the summary (when the file has one) for channel discovery and
//! message counts, then messages in log-time order (file order for a log without a chunk
//! index) with memory bounded by the chunks that overlap in time.
//!
//! A log with a chunk index is read chunk by chunk, so a damaged chunk (CRC mismatch,
//! unknown compression, corrupt records) costs only its own messages. A log without one
//! (cut off mid-write) is read linearly up to the damage.

use std::borrow::Cow;
use std::collections::{BinaryHeap, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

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
    summary: Option<Arc<mcap::Summary>>,
}

/// Why a message could not be read.
#[derive(Debug)]
pub struct ReadFault {
    pub err: mcap::McapError,
    /// Byte offset of the damaged chunk, when reading goes on after it.
    pub skipped_chunk: Option<u64>,
}

impl std::fmt::Display for ReadFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.skipped_chunk {
            Some(at) => write!(f, "chunk at byte {at} skipped: {}", self.err),
            None => write!(f, "{}", self.err),
        }
    }
}

/// Messages; a fault with `skipped_chunk` is followed by later messages, any other fault
/// ends the stream.
pub type MessageStream =
    Box<dyn Iterator<Item = std::result::Result<mcap::Message<'static>, ReadFault>>>;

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
            summary: summary.map(Arc::new),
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

    /// Messages in log-time order, chunk by chunk, when the summary indexes the chunks; else
    /// in file order, a linear read that ends at the first damage.
    pub fn messages(&self) -> Result<MessageStream> {
        let file = File::open(&self.path).map_err(|e| Error::io(&self.path, e))?;
        if let Some(summary) = self
            .summary
            .as_ref()
            .filter(|s| !s.chunk_indexes.is_empty())
        {
            let mut chunks = summary.chunk_indexes.clone();
            chunks.sort_by_key(|c| (c.message_start_time, c.chunk_start_offset));
            return Ok(Box::new(ChunkedMessages {
                file,
                summary: summary.clone(),
                chunks: chunks.into(),
                ready: BinaryHeap::new(),
                loaded: 0,
            }));
        }
        let opts = mcap::sans_io::LinearReaderOptions::default()
            .with_record_length_limit(RECORD_LIMIT)
            .with_validate_chunk_crcs(true);
        let linear = mcap::io::MessageReader::new_with_options(
            BufReader::with_capacity(1 << 20, file),
            opts,
        );
        Ok(Box::new(linear.map(|r| {
            r.map_err(|err| ReadFault {
                err,
                skipped_chunk: None,
            })
        })))
    }
}

/// Reads indexed chunks in log-time order, merging chunks whose time ranges overlap, so
/// messages come out in log-time order whatever their order in the file; only overlapping
/// chunks are held at once. Channels come from the summary.
struct ChunkedMessages {
    file: File,
    summary: Arc<mcap::Summary>,
    /// Chunks not read yet, by their first message's log time.
    chunks: VecDeque<mcap::records::ChunkIndex>,
    ready: BinaryHeap<Queued>,
    /// Messages taken in so far: ties in log time keep file order.
    loaded: u64,
}

struct Queued {
    log_time: u64,
    order: u64,
    msg: mcap::Message<'static>,
}

impl PartialEq for Queued {
    fn eq(&self, o: &Self) -> bool {
        (self.log_time, self.order) == (o.log_time, o.order)
    }
}
impl Eq for Queued {}
impl PartialOrd for Queued {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Queued {
    /// Reversed: the max-heap pops the earliest message first.
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        (o.log_time, o.order).cmp(&(self.log_time, self.order))
    }
}

impl ChunkedMessages {
    /// All messages of one chunk, or why it is unreadable (then none of them: a chunk that
    /// fails its CRC may have any of its bytes wrong).
    fn read_chunk(
        &mut self,
        index: &mcap::records::ChunkIndex,
    ) -> mcap::McapResult<Vec<mcap::Message<'static>>> {
        if index.chunk_length > RECORD_LIMIT as u64 {
            return Err(mcap::McapError::RecordTooLarge {
                opcode: mcap::records::op::CHUNK,
                len: index.chunk_length,
            });
        }
        let mut buf = vec![0u8; index.chunk_length as usize];
        self.file.seek(SeekFrom::Start(index.chunk_start_offset))?;
        self.file.read_exact(&mut buf)?;
        // The chunk header's claimed decompressed size is refused above the limit before any
        // decompression. The record is opcode, length (u64), then the chunk body.
        let claimed = match (buf.first(), buf.get(9..)) {
            (Some(&mcap::records::op::CHUNK), Some(body)) => {
                match mcap::parse_record(mcap::records::op::CHUNK, body)? {
                    mcap::records::Record::Chunk { header, .. } => header.uncompressed_size,
                    _ => return Err(mcap::McapError::UnexpectedEoc),
                }
            }
            (Some(_), _) => {
                return Err(mcap::McapError::BadChunkStartOffset(
                    index.chunk_start_offset,
                ))
            }
            (None, _) => return Err(mcap::McapError::UnexpectedEoc),
        };
        if claimed > RECORD_LIMIT as u64 {
            return Err(mcap::McapError::ChunkTooLarge(claimed));
        }
        // A linear reader over this one record, so record-length limits and the CRC check
        // apply inside the chunk too; channels come from the summary.
        let mut reader = mcap::sans_io::LinearReader::new_with_options(
            mcap::sans_io::LinearReaderOptions::default()
                .with_skip_start_magic(true)
                .with_skip_end_magic(true)
                .with_record_length_limit(RECORD_LIMIT)
                .with_validate_chunk_crcs(true),
        );
        let mut rest = &buf[..];
        let mut out = Vec::new();
        while let Some(event) = reader.next_event() {
            match event? {
                mcap::sans_io::LinearReadEvent::ReadRequest(n) => {
                    let n = n.min(rest.len());
                    reader.insert(n).copy_from_slice(&rest[..n]);
                    reader.notify_read(n);
                    rest = &rest[n..];
                }
                mcap::sans_io::LinearReadEvent::Record { opcode, data } => {
                    if opcode != mcap::records::op::MESSAGE {
                        continue;
                    }
                    let mcap::records::Record::Message { header, data } =
                        mcap::parse_record(opcode, data)?
                    else {
                        continue;
                    };
                    let Some(channel) = self.summary.channels.get(&header.channel_id) else {
                        return Err(mcap::McapError::UnknownChannel(
                            header.sequence,
                            header.channel_id,
                        ));
                    };
                    out.push(mcap::Message {
                        channel: channel.clone(),
                        sequence: header.sequence,
                        log_time: header.log_time,
                        publish_time: header.publish_time,
                        data: Cow::Owned(data.into_owned()),
                    });
                }
            }
        }
        Ok(out)
    }
}

impl Iterator for ChunkedMessages {
    type Item = std::result::Result<mcap::Message<'static>, ReadFault>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            // A chunk starting at or before the earliest waiting message may hold earlier ones.
            let load = match (self.ready.peek(), self.chunks.front()) {
                (_, None) => false,
                (None, Some(_)) => true,
                (Some(q), Some(c)) => c.message_start_time <= q.log_time,
            };
            if !load {
                return self.ready.pop().map(|q| Ok(q.msg));
            }
            let index = self.chunks.pop_front()?;
            match self.read_chunk(&index) {
                Ok(msgs) => {
                    for msg in msgs {
                        self.loaded += 1;
                        self.ready.push(Queued {
                            log_time: msg.log_time,
                            order: self.loaded,
                            msg,
                        });
                    }
                }
                Err(err) => {
                    return Some(Err(ReadFault {
                        err,
                        skipped_chunk: Some(index.chunk_start_offset),
                    }))
                }
            }
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    /// An indexed log: one message per chunk, payloads `[k; 64]`.
    fn log(path: &Path, n: u8, compression: Option<mcap::Compression>) {
        let mut w = mcap::WriteOptions::new()
            .compression(compression)
            .chunk_size(Some(16))
            .create(std::io::BufWriter::new(File::create(path).unwrap()))
            .unwrap();
        let ch = w.add_channel(0, "/t", "raw", &BTreeMap::new()).unwrap();
        for k in 0..n {
            let header = mcap::records::MessageHeader {
                channel_id: ch,
                sequence: k as u32,
                log_time: k as u64,
                publish_time: k as u64,
            };
            w.write_to_known_channel(&header, &[k + 1; 64]).unwrap();
        }
        w.finish().unwrap();
    }

    #[test]
    fn indexed_messages_come_in_log_time_order_whatever_the_file_order() {
        let dir = tempfile::tempdir().unwrap();
        for chunk_size in [Some(16), None] {
            let p = dir.path().join("reversed.mcap");
            let mut w = mcap::WriteOptions::new()
                .chunk_size(chunk_size)
                .create(std::io::BufWriter::new(File::create(&p).unwrap()))
                .unwrap();
            let ch = w.add_channel(0, "/t", "raw", &BTreeMap::new()).unwrap();
            for k in (0..6u8).rev() {
                let header = mcap::records::MessageHeader {
                    channel_id: ch,
                    sequence: k as u32,
                    log_time: 1000 + k as u64,
                    publish_time: 0,
                };
                w.write_to_known_channel(&header, &[k; 8]).unwrap();
            }
            w.finish().unwrap();
            let times: Vec<u64> = LogReader::open(&p)
                .unwrap()
                .messages()
                .unwrap()
                .map(|m| m.unwrap().log_time)
                .collect();
            assert_eq!(times, (1000..1006).collect::<Vec<_>>(), "{chunk_size:?}");
        }
    }

    /// The first payload byte of every message read, and the one fault met.
    fn read_back(p: &Path) -> (Vec<u8>, ReadFault) {
        let mut payloads = Vec::new();
        let mut faults = Vec::new();
        for m in LogReader::open(p).unwrap().messages().unwrap() {
            match m {
                Ok(m) => payloads.push(m.data[0]),
                Err(f) => faults.push(f),
            }
        }
        assert_eq!(faults.len(), 1, "{faults:?}");
        (payloads, faults.remove(0))
    }

    #[test]
    fn a_record_claiming_a_huge_length_inside_a_chunk_costs_that_chunk_only() {
        // Found by the `log` fuzz target: the length was allocated before it was checked.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("huge.mcap");
        log(&p, 4, None);
        let mut bytes = std::fs::read(&p).unwrap();
        // Message record: opcode, length (u64), channel, sequence, two times, payload.
        let payload = bytes.windows(64).position(|w| w == [2u8; 64]).unwrap();
        let len_at = payload - 2 - 4 - 8 - 8 - 8;
        assert_eq!(bytes[len_at - 1], mcap::records::op::MESSAGE);
        bytes[len_at..len_at + 8].copy_from_slice(&(1u64 << 62).to_le_bytes());
        std::fs::write(&p, &bytes).unwrap();
        let (payloads, fault) = read_back(&p);
        assert_eq!(payloads, vec![1, 3, 4]);
        assert!(fault.skipped_chunk.is_some(), "{fault}");
    }

    #[test]
    fn a_chunk_claiming_a_huge_decompressed_size_costs_that_chunk_only() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("claim.mcap");
        log(&p, 3, Some(mcap::Compression::Zstd));
        let mut bytes = std::fs::read(&p).unwrap();
        // The first chunk holding a message (payload 1); its header holds start time, end
        // time, then the uncompressed size.
        let summary = LogReader::open(&p).unwrap().summary.unwrap();
        let at = summary
            .chunk_indexes
            .iter()
            .filter(|c| !c.message_index_offsets.is_empty())
            .map(|c| c.chunk_start_offset as usize)
            .min()
            .unwrap();
        assert_eq!(bytes[at], mcap::records::op::CHUNK);
        bytes[at + 25..at + 33].copy_from_slice(&(1u64 << 62).to_le_bytes());
        std::fs::write(&p, &bytes).unwrap();
        let (payloads, fault) = read_back(&p);
        assert_eq!(payloads, vec![2, 3]);
        assert_eq!(fault.skipped_chunk, Some(at as u64), "{fault}");
    }
}
