//! A stable-Rust mutation fuzzer for the untrusted-input paths (cargo-fuzz needs nightly).
//!
//! Targets:
//! - `message`: one log message (the first byte picks ROS 2 DisparityImage / Image /
//!   CameraInfo in CDR, or Foxglove RawImage / CameraCalibration in protobuf) through
//!   decoding and frame assembly;
//! - `log`: raw bytes as an MCAP file through the reader and frame assembly.
//!
//! Inputs start from a seed corpus (`fuzz/corpus/TARGET/`, valid messages and logs) and are
//! mutated by bit flips, byte overwrites with boundary values, truncation, insertion,
//! deletion, duplication and splicing. A panic is a finding; `examples/fuzz.rs` runs long
//! campaigns and saves findings, the test suite replays the corpus and a short campaign.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::log::{ros2, Assembler, AssemblerConfig, LogReader};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Target {
    Message,
    Log,
}

impl Target {
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "message" => Some(Target::Message),
            "log" => Some(Target::Log),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Target::Message => "message",
            Target::Log => "log",
        }
    }
}

/// (schema name, message encoding) by the first input byte.
const KINDS: [(&str, &str); 5] = [
    (ros2::DISPARITY_NAME, "cdr"),
    (ros2::IMAGE_NAME, "cdr"),
    (ros2::CAMERA_INFO_NAME, "cdr"),
    (crate::log::foxglove::RAW_IMAGE_NAME, "protobuf"),
    (crate::log::foxglove::CAMERA_CALIBRATION_NAME, "protobuf"),
];

/// A channel as a log would declare it, schema text left out (the decoders do not read it).
pub(crate) fn channel(
    id: u16,
    topic: &str,
    schema: &str,
    encoding: &str,
) -> Arc<mcap::Channel<'static>> {
    Arc::new(mcap::Channel {
        id,
        topic: topic.into(),
        schema: Some(Arc::new(mcap::Schema {
            id,
            name: schema.into(),
            encoding: if encoding == "cdr" {
                "ros2msg"
            } else {
                "protobuf"
            }
            .into(),
            data: Cow::Borrowed(b""),
        })),
        message_encoding: encoding.into(),
        metadata: BTreeMap::new(),
    })
}

/// Decodes one message of the kind `data[0]` selects (bit 7: on the mask topic) and
/// assembles what it can; returns the frames assembled.
pub fn message(data: &[u8]) -> usize {
    let Some((&kind, body)) = data.split_first() else {
        return 0;
    };
    let (schema, encoding) = KINDS[kind as usize % KINDS.len()];
    let cfg = AssemblerConfig {
        topics: crate::log::TopicFlags {
            disparity: Some("/disparity".into()),
            mask: Some("/mask".into()),
            ..Default::default()
        },
        ..AssemblerConfig::default()
    };
    let mut asm = Assembler::new(cfg, None).expect("no summary to check");
    let topic = if kind & 0x80 != 0 {
        "/mask"
    } else {
        "/disparity"
    };
    let ch = channel(1, topic, schema, encoding);
    let msg = mcap::Message {
        channel: ch,
        sequence: 1,
        log_time: 1,
        publish_time: 1,
        data: Cow::Borrowed(body),
    };
    asm.push(&msg);
    asm.finish();
    asm.discard_ready()
}

/// Reads `data` as an MCAP file (written to `scratch`) and assembles its frames; returns
/// the frames assembled.
pub fn log(data: &[u8], scratch: &Path) -> usize {
    if std::fs::write(scratch, data).is_err() {
        return 0;
    }
    let Ok(reader) = LogReader::open(scratch) else {
        return 0;
    };
    let channels = reader.channels();
    let Ok(mut asm) = Assembler::new(AssemblerConfig::default(), channels.as_deref()) else {
        return 0;
    };
    let Ok(messages) = reader.messages() else {
        return 0;
    };
    let mut frames = 0;
    for m in messages.take(10_000) {
        match m {
            Ok(m) => asm.push(&m),
            Err(f) if f.skipped_chunk.is_some() => continue,
            Err(_) => break,
        }
        frames += asm.discard_ready();
    }
    asm.finish();
    frames + asm.discard_ready()
}

/// Values that sit on the boundaries decoders get wrong.
const INTERESTING: [u8; 8] = [0x00, 0x01, 0x7f, 0x80, 0xff, 0xfe, 0x10, 0x40];

pub struct Mutator {
    rng: ChaCha8Rng,
}

impl Mutator {
    pub fn new(seed: u64) -> Self {
        Mutator {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// A mutant of one corpus entry (1–4 stacked mutations, sometimes spliced with another).
    pub fn mutate(&mut self, corpus: &[Vec<u8>]) -> Vec<u8> {
        let mut x = corpus[self.rng.random_range(0..corpus.len())].clone();
        for _ in 0..self.rng.random_range(1..=4) {
            let n = x.len();
            match self.rng.random_range(0..8) {
                0 if n > 0 => {
                    let i = self.rng.random_range(0..n);
                    x[i] ^= 1 << self.rng.random_range(0..8);
                }
                1 if n > 0 => {
                    let i = self.rng.random_range(0..n);
                    x[i] = INTERESTING[self.rng.random_range(0..INTERESTING.len())];
                }
                2 if n >= 4 => {
                    // A little-endian length or count field set to a boundary value.
                    let i = self.rng.random_range(0..n - 3);
                    let v: u32 = [0, 1, 0x7fff_ffff, 0xffff_ffff, 0x1000_0000, 20_000]
                        [self.rng.random_range(0..6)];
                    x[i..i + 4].copy_from_slice(&v.to_le_bytes());
                }
                3 if n > 0 => {
                    let cut = self.rng.random_range(0..n);
                    x.truncate(cut);
                }
                4 => {
                    let i = self.rng.random_range(0..=n);
                    let len = self.rng.random_range(1..=16);
                    let bytes: Vec<u8> = (0..len).map(|_| self.rng.random()).collect();
                    x.splice(i..i, bytes);
                }
                5 if n > 1 => {
                    let a = self.rng.random_range(0..n);
                    let b = (a + self.rng.random_range(1..=64)).min(n);
                    x.drain(a..b);
                }
                6 if n > 1 => {
                    let a = self.rng.random_range(0..n);
                    let b = (a + self.rng.random_range(1..=64)).min(n);
                    let dup = x[a..b].to_vec();
                    let at = self.rng.random_range(0..=n);
                    x.splice(at..at, dup);
                }
                7 => {
                    let other = &corpus[self.rng.random_range(0..corpus.len())];
                    if !other.is_empty() && n > 0 {
                        let cut = self.rng.random_range(0..n);
                        let from = self.rng.random_range(0..other.len());
                        x.truncate(cut);
                        x.extend_from_slice(&other[from..]);
                    }
                }
                _ => {}
            }
        }
        x
    }
}

/// The panic message of a caught panic.
fn panic_text(p: Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "panic".into())
}

/// A panicking input and its panic message.
pub struct Finding {
    pub input: Vec<u8>,
    pub panic: String,
}

/// Runs `target` on every corpus entry, then on `iterations` mutants; returns the panics.
pub fn campaign(
    target: Target,
    corpus: &[Vec<u8>],
    iterations: u64,
    seed: u64,
    scratch: &Path,
    mut progress: impl FnMut(u64),
) -> Vec<Finding> {
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let mut findings = Vec::new();
    let mut run = |input: Vec<u8>| {
        let r = std::panic::catch_unwind(|| match target {
            Target::Message => message(&input),
            Target::Log => log(&input, scratch),
        });
        if let Err(p) = r {
            findings.push(Finding {
                input,
                panic: panic_text(p),
            });
        }
    };
    for c in corpus {
        run(c.clone());
    }
    let mut m = Mutator::new(seed);
    for i in 0..iterations {
        run(m.mutate(corpus));
        if i % 1000 == 0 {
            progress(i);
        }
    }
    std::panic::set_hook(hook);
    findings
}

/// Reads every file of a corpus folder (sorted by name, so campaigns replay identically).
pub fn read_corpus(dir: &Path) -> std::io::Result<Vec<Vec<u8>>> {
    let mut paths: Vec<_> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    paths.sort();
    paths.iter().map(std::fs::read).collect()
}

/// Seed inputs: valid messages of every kind, and a small valid log.
pub fn seeds(target: Target) -> Vec<(String, Vec<u8>)> {
    let header = ros2::Header {
        stamp: ros2::Time::from_nanos(1_000),
        frame_id: "cam".into(),
    };
    let (w, h) = (6u32, 4u32);
    let disp: Vec<u8> = (0..w * h)
        .flat_map(|i| (10.0f32 + i as f32 * 0.5).to_le_bytes())
        .collect();
    let mask: Vec<u8> = (0..w * h)
        .map(|i| if i % 5 == 0 { 255 } else { 0 })
        .collect();
    let image = |enc: &str, step: u32, data: &'static [u8]| ros2::Image {
        header: header.clone(),
        height: h,
        width: w,
        encoding: enc.into(),
        is_bigendian: 0,
        step,
        data,
    };
    let disp: &'static [u8] = Box::leak(disp.into_boxed_slice());
    let mask: &'static [u8] = Box::leak(mask.into_boxed_slice());
    let dimg = ros2::DisparityImage::new(image("32FC1", w * 4, disp), 400.0, 0.3, 64.0);
    let cam =
        crate::StereoCamera::from_f_t(400.0, 0.3, w as usize, h as usize).expect("valid camera");
    let info = ros2::camera_info_for(&cam, w as usize, h as usize, header.clone(), true);
    use prost::Message as _;
    let raw = crate::log::foxglove::RawImage {
        timestamp: Some(crate::log::foxglove::Timestamp {
            seconds: 0,
            nanos: 1000,
        }),
        frame_id: "cam".into(),
        width: w,
        height: h,
        encoding: "32FC1".into(),
        step: w * 4,
        data: disp.to_vec(),
    };
    let cal = crate::log::foxglove::CameraCalibration {
        timestamp: None,
        frame_id: "cam".into(),
        width: w,
        height: h,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: vec![400.0, 0.0, 3.0, 0.0, 400.0, 2.0, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![
            400.0, 0.0, 3.0, -120.0, 0.0, 400.0, 2.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
    };
    let tagged = |kind: u8, body: Vec<u8>| [vec![kind], body].concat();
    match target {
        Target::Message => vec![
            ("disparity_cdr".into(), tagged(0, ros2::encode(&dimg))),
            (
                "mask_cdr".into(),
                tagged(0x81, ros2::encode(&image("mono8", w, mask))),
            ),
            (
                "disparity_image_cdr".into(),
                tagged(1, ros2::encode(&image("32FC1", w * 4, disp))),
            ),
            ("camera_info_cdr".into(), tagged(2, ros2::encode(&info))),
            ("raw_image_protobuf".into(), tagged(3, raw.encode_to_vec())),
            (
                "camera_calibration_protobuf".into(),
                tagged(4, cal.encode_to_vec()),
            ),
        ],
        Target::Log => {
            let dir = tempfile::tempdir().expect("temporary folder");
            let p = dir.path().join("seed.mcap");
            let mut wr = crate::log::Ros2Writer::create(&p, "depthfill-fuzz").expect("writer");
            let dc = wr
                .channel(ros2::DISPARITY_NAME, "/disparity")
                .expect("channel");
            let mc = wr.channel(ros2::IMAGE_NAME, "/mask").expect("channel");
            let ic = wr
                .channel(ros2::CAMERA_INFO_NAME, "/right/camera_info")
                .expect("channel");
            for k in 0..2u64 {
                wr.write(ic, 1_000 + k, &ros2::encode(&info))
                    .expect("write");
                wr.write(dc, 1_000 + k, &ros2::encode(&dimg))
                    .expect("write");
                wr.write(mc, 1_000 + k, &ros2::encode(&image("mono8", w, mask)))
                    .expect("write");
            }
            wr.finish().expect("finish");
            vec![(
                "two_frames.mcap".into(),
                std::fs::read(&p).expect("read back"),
            )]
        }
    }
}
