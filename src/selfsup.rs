//! Self-supervised data from a user's own logs (the paper's Cityscapes protocol): the
//! measured disparity of each frame, with its obstacles cut out, is both input and target;
//! holes are made over measured pixels. It serves fine-tuning (`train --from-log`) and the
//! measurement of what fine-tuning bought (`eval --log`) on frames held out from it.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::disparity::Disparity;
use crate::error::{Error, Result};
use crate::eval::Case;
use crate::log::assemble::{Assembler, AssemblerConfig, Event};
use crate::log::reader::LogReader;
use crate::stereo::{Matcher, StereoConfig};

/// Which frames of a log a job takes, by their index in the log.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Frames {
    All,
    /// Every frame but each `k`-th (indices 0, k, 2k, …): the training side of a hold-out.
    Training {
        every: u64,
    },
    /// Only each `k`-th frame: the held-out side.
    HeldOut {
        every: u64,
    },
}

impl Frames {
    pub fn takes(&self, index: u64) -> bool {
        match *self {
            Frames::All => true,
            Frames::Training { every } => every == 0 || !index.is_multiple_of(every),
            Frames::HeldOut { every } => every > 0 && index.is_multiple_of(every),
        }
    }
}

/// A frame's measured disparity with its obstacle pixels (if the log has masks) invalid.
pub struct Measured {
    pub index: u64,
    pub disparity: Disparity,
}

/// A frame needs at least this share of measured pixels to be used.
pub const MIN_MEASURED: f64 = 0.05;

/// The measured frames of `path` that `frames` takes, at most `limit` of them spread over the
/// log (a seeded reservoir, so memory does not grow with the log). Image-only logs are
/// matched with the default matcher settings. Frames the assembler skips are reported and
/// passed over; a log with no usable frame is an error naming it.
pub fn measured_frames(
    path: &Path,
    frames: Frames,
    limit: usize,
    seed: u64,
) -> Result<Vec<Measured>> {
    let reader = LogReader::open(path)?;
    let channels = reader.channels();
    let log_err = |e: Error| Error::Log {
        path: path.to_path_buf(),
        err: Box::new(e),
    };
    let mut asm =
        Assembler::new(AssemblerConfig::default(), channels.as_deref()).map_err(log_err)?;
    let mut matcher = Matcher::new();
    let stereo = StereoConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5e1f);
    let (mut kept, mut seen, mut frames_read, mut too_sparse) = (Vec::new(), 0usize, 0u64, 0u64);
    let mut take = |ev: Event, kept: &mut Vec<Measured>| -> Result<()> {
        let mut f = match ev {
            Event::Frame(f) => f,
            Event::Skipped { error, .. } => {
                tracing::warn!("{}: {error}", path.display());
                return Ok(());
            }
        };
        frames_read += 1;
        if !frames.takes(f.index) {
            return Ok(());
        }
        if let Some((left, right)) = f.images.take().and_then(|im| Some((im.left, im.right?))) {
            match matcher.run(&left, &right, &stereo) {
                Ok(m) => f.disparity = m.disparity,
                Err(e) => {
                    tracing::warn!("{}: {}: {e}", path.display(), f.describe());
                    return Ok(());
                }
            }
        }
        let mut d = match &f.mask {
            Some(m) => f.disparity.without(m),
            None => f.disparity,
        };
        d.sanitize();
        let n = d.width * d.height;
        if n == 0 || (d.valid_count() as f64) < MIN_MEASURED * n as f64 {
            too_sparse += 1;
            return Ok(());
        }
        let item = Measured {
            index: f.index,
            disparity: d,
        };
        seen += 1;
        if kept.len() < limit {
            kept.push(item);
        } else {
            let j = rng.random_range(0..seen);
            if j < limit {
                kept[j] = item;
            }
        }
        Ok(())
    };
    for msg in reader.messages()? {
        match msg {
            Ok(m) => asm.push(&m),
            Err(fault) if fault.skipped_chunk.is_some() => {
                tracing::warn!("{}: {fault}", path.display());
                continue;
            }
            Err(fault) => {
                tracing::warn!(
                    "{}: {fault}; keeping the frames read so far",
                    path.display()
                );
                break;
            }
        }
        while let Some(ev) = asm.pop() {
            take(ev, &mut kept)?;
        }
    }
    asm.finish();
    while let Some(ev) = asm.pop() {
        take(ev, &mut kept)?;
    }
    if kept.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no frame to learn from: {frames_read} frames read, {too_sparse} with under \
             {:.0} % measured pixels outside obstacles{}",
            path.display(),
            MIN_MEASURED * 100.0,
            match frames {
                Frames::All => String::new(),
                Frames::Training { every } => format!(", every {every}th frame held out"),
                Frames::HeldOut { every } => format!(", only every {every}th frame taken"),
            }
        )));
    }
    kept.sort_by_key(|m| m.index);
    Ok(kept)
}

/// The measured frames of several logs, each named in its errors.
pub fn measured_frames_of(
    paths: &[PathBuf],
    frames: Frames,
    limit_per_log: usize,
    seed: u64,
) -> Result<Vec<Measured>> {
    let mut out = Vec::new();
    for p in paths {
        out.extend(measured_frames(p, frames, limit_per_log, seed)?);
    }
    Ok(out)
}

/// Evaluation cases on measured frames: `per_frame` rectangular holes, `w`×`h` px at seeded
/// positions, each at least 60 % measured; the truth is the measurement in the hole.
pub fn box_cases(
    frames: &[Measured],
    (bw, bh): (usize, usize),
    per_frame: usize,
    seed: u64,
) -> Vec<Case> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    for f in frames {
        let d = &f.disparity;
        if d.width <= bw || d.height <= bh {
            continue;
        }
        let draw = || {
            let x0 = rng.random_range(0..d.width - bw);
            (x0, rng.random_range(0..d.height - bh), bw, bh)
        };
        let (hole, placed) = crate::eval::place_boxes(
            (d.width, d.height),
            per_frame,
            per_frame * 100,
            draw,
            |px| px.iter().filter(|&&i| d.data[i] > 0.0).count() * 10 >= px.len() * 6,
        );
        if placed > 0 {
            out.push(Case {
                input: d.without(&hole),
                hole,
                truth: d.clone(),
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn held_out_and_training_frames_split_the_log() {
        let (t, h) = (Frames::Training { every: 5 }, Frames::HeldOut { every: 5 });
        for i in 0..50 {
            assert_ne!(t.takes(i), h.takes(i), "frame {i} on exactly one side");
        }
        assert_eq!((0..50).filter(|&i| h.takes(i)).count(), 10);
        assert!((0..50).all(|i| Frames::All.takes(i)));
        assert!((0..50).all(|i| Frames::Training { every: 0 }.takes(i)));
    }

    #[test]
    fn box_cases_hide_measured_pixels_and_keep_them_as_truth() {
        let mut d = Disparity::new(200, 100);
        for (i, v) in d.data.iter_mut().enumerate() {
            *v = if (i / 200) < 10 {
                0.0
            } else {
                30.0 + (i / 200) as f32 * 0.1
            };
        }
        let cases = box_cases(
            &[Measured {
                index: 0,
                disparity: d.clone(),
            }],
            (40, 20),
            3,
            7,
        );
        assert_eq!(cases.len(), 1);
        let c = &cases[0];
        assert_eq!(c.hole.count(), 3 * 40 * 20, "three disjoint boxes");
        for i in 0..d.data.len() {
            if c.hole.data[i] != 0 {
                assert_eq!(c.input.data[i], 0.0);
            } else {
                assert_eq!(c.input.data[i], d.data[i]);
            }
            assert_eq!(c.truth.data[i], d.data[i]);
        }
    }
}
