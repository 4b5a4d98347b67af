//! Stereo matching: semi-global matching of a rectified grey image pair to a left disparity
//! image, with a confidence image.
//!
//! Census costs ([`census`]), four-path aggregation and the winner-take-all choice with
//! sub-pixel refinement ([`sgm`]), then the left-right check, the uniqueness test and the
//! speckle filter ([`filter`]). Pixels without a trustworthy match are 0 (invalid), as in
//! every disparity image depthfill reads.

pub mod census;
pub mod filter;
pub mod grey;
pub mod sgm;

use crate::disparity::{Disparity, Grid};
use crate::error::{Error, Result};

pub use grey::Grey;

/// Instantiates a function body for AVX2 (with POPCNT) and for the baseline target, and
/// picks one at run time: the hot loops are written so that the compiler vectorises them.
macro_rules! multiversion {
    ($name:ident, $avx2:ident, $body:ident, ($($arg:ident: $ty:ty),*)) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,popcnt")]
        fn $avx2($($arg: $ty),*) {
            $body($($arg),*)
        }
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("popcnt")
            {
                // SAFETY: the CPU has just been found to support both features.
                return unsafe { $avx2($($arg),*) };
            }
            $body($($arg),*)
        }
    };
}
pub(crate) use multiversion;

/// Matcher settings; [`StereoConfig::for_width`] gives the defaults for an image width.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoConfig {
    /// Disparities searched: 0..`disparities` (a multiple of 16).
    pub disparities: usize,
    /// Aggregation paths: 4 (horizontal and vertical) or 8 (and the diagonals).
    pub paths: usize,
    /// Matching costs are summed over a (2·r + 1)² window first (0: single pixels).
    pub cost_radius: usize,
    /// Penalty for a 1 px disparity change between neighbours (census cost units, 0..62).
    pub p1: u16,
    /// Penalty for larger changes.
    pub p2: u16,
    /// A winner must beat every other disparity (except its neighbours) by this many percent.
    pub uniqueness: u32,
    /// Largest left-right disagreement (px) a match may have.
    pub lr_max_diff: u16,
    /// Connected regions (disparity steps ≤ `speckle_range` px) smaller than this many pixels
    /// are removed; 0 turns the filter off.
    pub speckle_size: usize,
    pub speckle_range: f32,
}

impl StereoConfig {
    /// Defaults: 128 disparities at 1242 px wide (KITTI), scaled with the width and rounded
    /// up to a multiple of 16.
    pub fn for_width(width: usize) -> Self {
        let d = (128.0 * width as f64 / 1242.0).ceil() as usize;
        StereoConfig {
            disparities: d.div_ceil(16).max(1) * 16,
            paths: 4,
            cost_radius: 2,
            p1: 10,
            p2: 120,
            uniqueness: 10,
            lr_max_diff: 1,
            speckle_size: 100,
            speckle_range: 2.0,
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.disparities == 0 || self.disparities > 1024 {
            return Err(Error::Invalid(format!(
                "stereo: {} disparities; expected 1 to 1024",
                self.disparities
            )));
        }
        if self.paths != 4 && self.paths != 8 {
            return Err(Error::Invalid(format!(
                "stereo: {} aggregation paths; expected 4 or 8",
                self.paths
            )));
        }
        if self.cost_radius > 3 {
            return Err(Error::Invalid(format!(
                "stereo: cost window radius {}; expected 0 to 3",
                self.cost_radius
            )));
        }
        if self.p1 == 0 || self.p2 < self.p1 || self.p2 > 1000 {
            return Err(Error::Invalid(format!(
                "stereo: penalties P1 = {}, P2 = {}; expected 0 < P1 ≤ P2 ≤ 1000",
                self.p1, self.p2
            )));
        }
        if self.uniqueness >= 100 {
            return Err(Error::Invalid(format!(
                "stereo: uniqueness {} %; expected below 100",
                self.uniqueness
            )));
        }
        Ok(())
    }
}

/// A matched pair.
pub struct StereoOutput {
    /// Left disparity in pixels, 0 = no trustworthy match.
    pub disparity: Disparity,
    /// Per pixel in [0, 1]: the relative margin of the winning aggregated cost over the best
    /// other disparity (not its neighbours); 0 where invalid.
    pub confidence: Grid<f32>,
}

/// A matcher that keeps its cost volumes between pairs, so a log's frames do not pay for
/// allocating (and faulting in) some 180 MB each.
#[derive(Default)]
pub struct Matcher {
    cost: Vec<u8>,
    acc: Vec<u16>,
}

impl Matcher {
    pub fn new() -> Self {
        Self::default()
    }

    /// Matches a rectified pair (left reference).
    pub fn run(&mut self, left: &Grey, right: &Grey, cfg: &StereoConfig) -> Result<StereoOutput> {
        cfg.validate()?;
        if !left.same_size(right) {
            return Err(Error::SizeMismatch {
                what: "right image",
                got: (right.width, right.height),
                other: "left image",
                expected: (left.width, left.height),
            });
        }
        let (w, h, d) = (left.width, left.height, cfg.disparities);
        let (cl, cr) = rayon::join(|| census::census(left), || census::census(right));
        self.cost.resize(w * h * d, 0);
        self.acc.resize(w * h * d, 0);
        census::cost_volume(&cl, &cr, w, d, cfg.cost_radius, &mut self.cost);
        // The penalties are in single-pixel census units; window sums are on a larger scale.
        let n = ((2 * cfg.cost_radius + 1) * (2 * cfg.cost_radius + 1)) as u32;
        let div = census::box_divisor(cfg.cost_radius) as u32;
        let scale = |p: u16| (p as u32 * n).div_ceil(div).min(4000) as u16;
        let (p1, p2) = (scale(cfg.p1), scale(cfg.p2));
        sgm::aggregate(&self.cost, w, d, p1, p2, cfg.paths == 8, &mut self.acc);
        let rows = sgm::choose(&self.acc, w, d, cfg.uniqueness);
        Ok(finish(rows, w, h, cfg))
    }
}

/// Matches a rectified pair (left reference) with a matcher of its own.
pub fn match_pair(left: &Grey, right: &Grey, cfg: &StereoConfig) -> Result<StereoOutput> {
    Matcher::new().run(left, right, cfg)
}

/// The left-right check and the speckle filter over the rows' choices.
fn finish(rows: Vec<sgm::RowChoice>, w: usize, h: usize, cfg: &StereoConfig) -> StereoOutput {
    let mut disparity = Grid::new(w, h);
    let mut confidence = Grid::new(w, h);
    for (y, r) in rows.iter().enumerate() {
        for x in 0..w {
            let v = r.sub[x];
            if !v.is_finite() || v <= 0.0 {
                continue;
            }
            // Left-right check: the right pixel this one lands on must choose about the same d.
            let xr = x - r.best[x] as usize;
            let dr = r.right_disparity(xr);
            if dr == u16::MAX || dr.abs_diff(r.best[x]) > cfg.lr_max_diff {
                continue;
            }
            disparity.data[y * w + x] = v;
            confidence.data[y * w + x] = r.margin[x];
        }
    }
    if cfg.speckle_size > 0 {
        filter::remove_speckles(&mut disparity, cfg.speckle_size, cfg.speckle_range);
        for (c, &v) in confidence.data.iter_mut().zip(&disparity.data) {
            if v <= 0.0 {
                *c = 0.0;
            }
        }
    }
    StereoOutput {
        disparity,
        confidence,
    }
}
