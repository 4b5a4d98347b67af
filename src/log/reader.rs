//! Streaming MCAP reading: the summary (when the file has one) for channel discovery and
//! message counts, then messages in log-time order (file order for a log without a chunk
//! index) with memory bounded by the chunks that overlap in time.
//!
//! A log with a chunk index is read chunk by chunk, so a damaged chunk (CRC mismatch,
//! unknown compression, corrupt records) costs only its own messages. A log without one
//! (cut off mid-write) is read linearly up to the damage.

use std::borrow::Cow;
use std::collections::{BTreeMap, BinaryHeap, VecDeque};
use std::io::{Read, Seek};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};

use crate::error::{Error, Result};
use crate::storage::{ByteSource, Cursor, Location};

/// A channel as listed in the log's summary.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub schema_name: String,
    pub message_encoding: String,
    pub message_count: Option<u64>,
    /// State a late reader still needs (calibration, `/tf_static`, transient-local QoS):
    /// a time range of the log also gets the last such messages before it.
    pub latched: bool,
}

/// Whether a channel carries state rather than a stream: calibration, static transforms,
/// or a ROS 2 publisher with transient-local durability (rosbag2 records the QoS).
pub fn is_latched(channel: &mcap::Channel) -> bool {
    let schema = channel.schema.as_ref().map_or("", |s| s.name.as_str());
    let qos = channel
        .metadata
        .get("offered_qos_profiles")
        .map_or("", String::as_str);
    schema == super::ros2::CAMERA_INFO_NAME
        || schema == super::foxglove::CAMERA_CALIBRATION_NAME
        || channel.topic.ends_with("tf_static")
        || qos.contains("durability: 1\n")
        || qos.contains("durability: transient_local")
}

/// A half-open range of log time, ns.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TimeRange {
    pub start: u64,
    pub end: u64,
}

impl TimeRange {
    pub fn contains(&self, t: u64) -> bool {
        t >= self.start && t < self.end
    }
}

/// Which messages of a log to read: those with log time in `time`, after the last messages
/// of each `latched` channel before it.
#[derive(Clone, Debug)]
pub struct ReadRange {
    pub time: TimeRange,
    pub latched: Vec<u16>,
}

pub struct LogReader {
    /// The path or URI, for messages.
    path: PathBuf,
    source: Arc<dyn ByteSource>,
    summary: Option<Arc<mcap::Summary>>,
}

/// Why a message could not be read.
#[derive(Debug)]
pub struct ReadFault {
    pub err: mcap::McapError,
    /// Byte offset of the damaged chunk, when reading goes on after it.
    pub skipped_chunk: Option<u64>,
}

impl ReadFault {
    /// The storage failure behind this fault (not damage in the log), if it is one.
    pub fn storage(&self) -> Option<&crate::storage::SourceFailure> {
        match &self.err {
            mcap::McapError::Io(e) => crate::storage::source_failure(e),
            _ => None,
        }
    }
}

/// A log error as the library reports it: a storage failure, or what is wrong in the log.
pub fn log_error(path: &Path, err: mcap::McapError) -> Error {
    if let mcap::McapError::Io(e) = &err {
        if let Some(f) = crate::storage::source_failure(e) {
            return Error::Storage(crate::storage::StorageError::Failed {
                uri: path.display().to_string(),
                msg: f.0.clone(),
            });
        }
    }
    Error::Mcap {
        path: path.to_path_buf(),
        err,
    }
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
        Self::open_at(&Location::Local(path.to_path_buf()))
    }

    /// Opens a log in a local file or an object store (range requests).
    pub fn open_at(at: &Location) -> Result<Self> {
        Self::from_source(at, at.open()?)
    }

    /// As [`Self::open_at`] for a log whose size is known: only the summary is requested.
    pub fn open_at_size(at: &Location, size: u64) -> Result<Self> {
        Self::from_source(at, at.open_sized(size)?)
    }

    fn from_source(at: &Location, source: Arc<dyn ByteSource>) -> Result<Self> {
        let path = PathBuf::from(at.to_string());
        let len = source.len();
        let mut cursor = Cursor::new(source.clone(), SUMMARY_BLOCK);
        let summary = match read_summary(&mut cursor, len) {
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
            path,
            source,
            summary: summary.map(Arc::new),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The summary section, when the log has a readable one.
    pub fn summary(&self) -> Option<&mcap::Summary> {
        self.summary.as_deref()
    }

    /// Log time of the first message: from the summary's statistics or chunk index, else
    /// from the first message read. None for a log without messages.
    pub fn start_time(&self) -> Result<Option<u64>> {
        if let Some(s) = &self.summary {
            if let Some(st) = s.stats.as_ref().filter(|st| st.message_count > 0) {
                return Ok(Some(st.message_start_time));
            }
            if let Some(t) = s.chunk_indexes.iter().map(|c| c.message_start_time).min() {
                return Ok(Some(t));
            }
        }
        Ok(self.messages()?.flatten().next().map(|m| m.log_time))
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
                latched: is_latched(c),
            })
            .collect();
        out.sort_by_key(|c| c.id);
        Some(out)
    }

    /// Messages in log-time order, chunk by chunk, when the summary indexes the chunks; else
    /// in file order, a linear read that ends at the first damage.
    pub fn messages(&self) -> Result<MessageStream> {
        self.messages_in(None)
    }

    /// As [`Self::messages`], limited to `range` when given: only the chunks that overlap it
    /// are read, and the latched channels' last messages before it come first (found through
    /// the chunk index). A log without a chunk index is read from its start, and filtered.
    pub fn messages_in(&self, range: Option<&ReadRange>) -> Result<MessageStream> {
        if let Some(summary) = self
            .summary
            .as_ref()
            .filter(|s| !s.chunk_indexes.is_empty())
        {
            let mut chunks = summary.chunk_indexes.clone();
            chunks.sort_by_key(|c| (c.message_start_time, c.chunk_start_offset));
            let mut stream = ChunkedMessages {
                source: self.source.clone(),
                summary: summary.clone(),
                chunks: VecDeque::new(),
                ready: BinaryHeap::new(),
                loaded: 0,
                range: range.cloned(),
                faults: VecDeque::new(),
            };
            if let Some(r) = range {
                stream.preload_latched(&chunks, r);
                chunks.retain(|c| {
                    c.message_end_time >= r.time.start && c.message_start_time < r.time.end
                });
            }
            stream.chunks = chunks.into();
            return Ok(Box::new(stream));
        }
        let opts = mcap::sans_io::LinearReaderOptions::default()
            .with_record_length_limit(RECORD_LIMIT)
            .with_validate_chunk_crcs(true);
        let linear = mcap::io::MessageReader::new_with_options(
            Cursor::new(self.source.clone(), LINEAR_BLOCK),
            opts,
        );
        let range = range.cloned();
        let mapped = linear.map(|r| {
            r.map_err(|err| ReadFault {
                err,
                skipped_chunk: None,
            })
        });
        Ok(match range {
            None => Box::new(mapped),
            // Latched channels pass whatever their time: the newest state before the range
            // is then known when it starts.
            Some(r) => Box::new(mapped.filter(move |m| match m {
                Ok(m) => {
                    r.time.contains(m.log_time)
                        || (m.log_time < r.time.start && r.latched.contains(&m.channel.id))
                }
                Err(_) => true,
            })),
        })
    }

    /// The log times of the `k` messages of `channel` just before `start` and just at or after
    /// `end`, through the per-chunk message indexes (small reads; a chunk without one is read
    /// itself). Returns (earliest time before `start`, latest time at or after `end`); each is
    /// `start` or `end` when there are none.
    pub fn neighbour_times(
        &self,
        channel: u16,
        start: u64,
        end: u64,
        k: usize,
    ) -> Result<(u64, u64)> {
        let Some(summary) = self
            .summary
            .as_ref()
            .filter(|s| !s.chunk_indexes.is_empty())
        else {
            return Ok((start, end));
        };
        if k == 0 {
            return Ok((start, end));
        }
        let mut chunks: Vec<&mcap::records::ChunkIndex> = summary.chunk_indexes.iter().collect();
        chunks.sort_by_key(|c| (c.message_start_time, c.chunk_start_offset));
        // Before: walk back from the last chunk that starts before `start`.
        let mut before: Vec<u64> = Vec::new();
        for c in chunks.iter().rev().filter(|c| c.message_start_time < start) {
            let times = self.channel_times(summary, c, channel)?;
            before.extend(times.into_iter().filter(|&t| t < start));
            // Chunks may overlap in time: one that ends before the k-th time found cannot
            // hold later ones.
            before.sort_unstable_by(|a, b| b.cmp(a));
            if before.len() >= k && c.message_end_time < before[k - 1] {
                break;
            }
        }
        let mut after: Vec<u64> = Vec::new();
        for c in chunks.iter().filter(|c| c.message_end_time >= end) {
            if after.len() >= k && c.message_start_time > after[k - 1] {
                break;
            }
            let times = self.channel_times(summary, c, channel)?;
            after.extend(times.into_iter().filter(|&t| t >= end));
            after.sort_unstable();
        }
        let lo = before
            .get(k - 1)
            .or(before.last())
            .copied()
            .unwrap_or(start)
            .min(start);
        let hi = after
            .get(k - 1)
            .or(after.last())
            .copied()
            .unwrap_or(end)
            .max(end);
        Ok((lo, hi))
    }

    /// Log times of `channel`'s messages in one chunk.
    fn channel_times(
        &self,
        summary: &mcap::Summary,
        c: &mcap::records::ChunkIndex,
        channel: u16,
    ) -> Result<Vec<u64>> {
        let mcap_err = |err| log_error(&self.path, err);
        if c.message_index_offsets.is_empty() {
            // No message index: the chunk itself.
            let msgs = read_chunk(self.source.as_ref(), summary, c).map_err(mcap_err)?;
            return Ok(msgs
                .iter()
                .filter(|m| m.channel.id == channel)
                .map(|m| m.log_time)
                .collect());
        }
        let Some(&at) = c.message_index_offsets.get(&channel) else {
            return Ok(Vec::new());
        };
        let mut head = [0u8; 9];
        self.source
            .read_at(at, &mut head)
            .map_err(|e| mcap_err(e.into()))?;
        let len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
        if head[0] != mcap::records::op::MESSAGE_INDEX || len > RECORD_LIMIT as u64 {
            return Err(mcap_err(mcap::McapError::BadIndex));
        }
        let mut body = vec![0u8; len as usize];
        self.source
            .read_at(at + 9, &mut body)
            .map_err(|e| mcap_err(e.into()))?;
        match mcap::parse_record(mcap::records::op::MESSAGE_INDEX, &body).map_err(mcap_err)? {
            mcap::records::Record::MessageIndex(ix) => {
                Ok(ix.records.iter().map(|e| e.log_time).collect())
            }
            _ => Err(mcap_err(mcap::McapError::BadIndex)),
        }
    }
}

/// Read-ahead of the summary section and of a linear read (one range request each).
const SUMMARY_BLOCK: usize = 1 << 20;
const LINEAR_BLOCK: usize = 4 << 20;

/// Reads indexed chunks in log-time order, merging chunks whose time ranges overlap, so
/// messages come out in log-time order whatever their order in the file; only overlapping
/// chunks are held at once. Channels come from the summary.
struct ChunkedMessages {
    source: Arc<dyn ByteSource>,
    summary: Arc<mcap::Summary>,
    /// Chunks not read yet, by their first message's log time.
    chunks: VecDeque<mcap::records::ChunkIndex>,
    ready: BinaryHeap<Queued>,
    /// Messages taken in so far: ties in log time keep file order.
    loaded: u64,
    range: Option<ReadRange>,
    /// Damaged chunks met while preloading latched messages, reported first.
    faults: VecDeque<ReadFault>,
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

/// All messages of one chunk, or why it is unreadable (then none of them: a chunk that fails
/// its CRC may have any of its bytes wrong).
fn read_chunk(
    source: &dyn ByteSource,
    summary: &mcap::Summary,
    index: &mcap::records::ChunkIndex,
) -> mcap::McapResult<Vec<mcap::Message<'static>>> {
    if index.chunk_length > RECORD_LIMIT as u64 {
        return Err(mcap::McapError::RecordTooLarge {
            opcode: mcap::records::op::CHUNK,
            len: index.chunk_length,
        });
    }
    let mut buf = vec![0u8; index.chunk_length as usize];
    source.read_at(index.chunk_start_offset, &mut buf)?;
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
    // A linear reader over this one record, so record-length limits and the CRC check apply
    // inside the chunk too; channels come from the summary.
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
                let Some(channel) = summary.channels.get(&header.channel_id) else {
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

/// Chunks read back for one latched channel before it is given up: state republished so
/// rarely is not looked for through the whole log.
const LATCHED_CHUNKS: usize = 64;

impl ChunkedMessages {
    fn push(&mut self, msg: mcap::Message<'static>) {
        self.loaded += 1;
        self.ready.push(Queued {
            log_time: msg.log_time,
            order: self.loaded,
            msg,
        });
    }

    /// Queues, for each latched channel, its messages before `r.time.start` in the newest chunk
    /// that holds any (read once, however many channels it serves).
    fn preload_latched(&mut self, chunks: &[mcap::records::ChunkIndex], r: &ReadRange) {
        let mut read: BTreeMap<u64, Vec<mcap::Message<'static>>> = BTreeMap::new();
        for &ch in &r.latched {
            let candidates = chunks
                .iter()
                .rev()
                .filter(|c| c.message_start_time < r.time.start)
                .filter(|c| {
                    c.message_index_offsets.is_empty() || c.message_index_offsets.contains_key(&ch)
                })
                .take(LATCHED_CHUNKS);
            for c in candidates {
                if let std::collections::btree_map::Entry::Vacant(slot) =
                    read.entry(c.chunk_start_offset)
                {
                    match read_chunk(self.source.as_ref(), &self.summary, c) {
                        Ok(m) => {
                            slot.insert(m);
                        }
                        Err(err) => {
                            let storage = matches!(&err, mcap::McapError::Io(e)
                                if crate::storage::source_failure(e).is_some());
                            self.faults.push_back(ReadFault {
                                err,
                                skipped_chunk: (!storage).then_some(c.chunk_start_offset),
                            });
                            slot.insert(Vec::new());
                            continue;
                        }
                    }
                }
                let found: Vec<mcap::Message<'static>> = read[&c.chunk_start_offset]
                    .iter()
                    .filter(|m| m.channel.id == ch && m.log_time < r.time.start)
                    .cloned()
                    .collect();
                if !found.is_empty() {
                    for m in found {
                        self.push(m);
                    }
                    break;
                }
            }
        }
    }
}

impl Iterator for ChunkedMessages {
    type Item = std::result::Result<mcap::Message<'static>, ReadFault>;

    fn next(&mut self) -> Option<Self::Item> {
        if let Some(f) = self.faults.pop_front() {
            if f.skipped_chunk.is_none() {
                // A storage failure: nothing after it.
                self.chunks.clear();
                self.ready.clear();
                self.faults.clear();
            }
            return Some(Err(f));
        }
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
            match read_chunk(self.source.as_ref(), &self.summary, &index) {
                Err(mcap::McapError::Io(e)) if crate::storage::source_failure(&e).is_some() => {
                    // The storage failed, not the log: the stream ends here.
                    self.chunks.clear();
                    return Some(Err(ReadFault {
                        err: mcap::McapError::Io(e),
                        skipped_chunk: None,
                    }));
                }
                Ok(msgs) => {
                    for msg in msgs {
                        if self
                            .range
                            .as_ref()
                            .is_none_or(|r| r.time.contains(msg.log_time))
                        {
                            self.push(msg);
                        }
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
    use std::fs::File;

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
