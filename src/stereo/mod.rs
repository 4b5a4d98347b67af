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
        #[allow(clippy::too_many_arguments, reason = "the body's own arguments")]
        fn $avx2($($arg: $ty),*) {
            $body($($arg),*)
        }
        #[allow(clippy::too_many_arguments, reason = "the body's own arguments")]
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
    /// Disparities searched: 0..`disparities` (a multiple of 16); 0 = the default for the
    /// image's width (see [`StereoConfig::resolved`]).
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

/// The defaults, with the disparity count following each image's width.
impl Default for StereoConfig {
    fn default() -> Self {
        StereoConfig {
            disparities: 0,
            ..Self::for_width(1242)
        }
    }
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

    /// These settings for an image `width` wide: a disparity count of 0 becomes the default.
    pub fn resolved(&self, width: usize) -> Self {
        let mut c = *self;
        if c.disparities == 0 {
            c.disparities = Self::for_width(width).disparities;
        }
        c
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
        let cfg = &cfg.resolved(left.width);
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Smooth random texture at several scales, sampled at a (real) column: what a surface
    /// shows both cameras.
    fn texture(x: f32, y: usize, seed: u32) -> f32 {
        let hash = |i: i64, j: usize, s: u32| {
            let mut h =
                (i as u32).wrapping_mul(0x9e37_79b9) ^ (j as u32).wrapping_mul(0x85eb_ca6b) ^ s;
            h ^= h >> 13;
            h = h.wrapping_mul(0xc2b2_ae35);
            h ^= h >> 16;
            (h & 0xffff) as f32 / 65535.0
        };
        let mut v = 0.0;
        for (k, scale) in [1.0f32, 3.0, 7.0].into_iter().enumerate() {
            let (u, row) = (x / scale, y / scale as usize);
            let (i, t) = (u.floor() as i64, u - u.floor());
            let s = seed.wrapping_add(k as u32 * 7919);
            v += 70.0 * ((1.0 - t) * hash(i, row, s) + t * hash(i + 1, row, s));
        }
        v
    }

    /// A rectified pair: a plane with disparity d(x, y) = a + b·x + c·y behind a box at
    /// `box_d` over columns w/3..2w/3 (rows h/4..3h/4), and the exact left disparity (0 where
    /// the right camera cannot see the point).
    fn pair(w: usize, h: usize, plane: (f32, f32, f32), box_d: f32) -> (Grey, Grey, Disparity) {
        let (x0, x1, y0, y1) = (w / 3, 2 * w / 3, h / 4, 3 * h / 4);
        let inside = |x: usize, y: usize| x >= x0 && x < x1 && y >= y0 && y < y1;
        let dp = |x: f32, y: usize| plane.0 + plane.1 * x + plane.2 * y as f32;
        let on_box = |xl: f32, y: usize| y >= y0 && y < y1 && xl >= x0 as f32 && xl < x1 as f32;
        let (mut l, mut r, mut t) = (Grey::new(w, h), Grey::new(w, h), Disparity::new(w, h));
        for y in 0..h {
            for x in 0..w {
                let seed = if inside(x, y) { 2 } else { 1 };
                l.set(x, y, (texture(x as f32, y, seed).min(255.0) as u16) * 257);
                let d = if inside(x, y) { box_d } else { dp(x as f32, y) };
                // Visible to the right camera: inside its image, and not behind the box.
                let visible = x as f32 >= d && (inside(x, y) || !on_box(x as f32 - d + box_d, y));
                t.set(x, y, if visible { d } else { 0.0 });
                // The right pixel xr sees the box where xr + box_d falls on it, else the plane
                // point whose left column xl solves xl − d(xl) = xr.
                let xr = x as f32;
                let v = if on_box(xr + box_d, y) {
                    texture(xr + box_d, y, 2)
                } else {
                    texture((xr + plane.0 + plane.2 * y as f32) / (1.0 - plane.1), y, 1)
                };
                r.set(x, y, (v.min(255.0) as u16) * 257);
            }
        }
        (l, r, t)
    }

    /// (MAE over the measured truth pixels, share of truth pixels measured).
    fn mae(d: &Disparity, t: &Disparity) -> (f64, f64) {
        let (mut n, mut meas, mut e) = (0, 0, 0.0);
        for (&v, &g) in d.data.iter().zip(&t.data) {
            if g > 0.0 {
                n += 1;
                if v > 0.0 {
                    meas += 1;
                    e += (v - g).abs() as f64;
                }
            }
        }
        (e / meas.max(1) as f64, meas as f64 / n as f64)
    }

    #[test]
    fn textured_planes_are_recovered_to_half_a_pixel() {
        let cfg = StereoConfig::for_width(320);
        for plane in [(20.0, 0.0, 0.0), (8.0, 0.0, 0.12), (10.0, 0.03, 0.05)] {
            let (l, r, t) = pair(320, 160, plane, 40.0);
            let m = match_pair(&l, &r, &cfg).unwrap();
            let (e, density) = mae(&m.disparity, &t);
            assert!(e <= 0.5, "plane {plane:?}: MAE {e:.3} px");
            assert!(density > 0.85, "plane {plane:?}: density {density:.3}");
        }
    }

    #[test]
    fn the_left_right_check_invalidates_the_occluded_band_beside_a_box() {
        let (l, r, t) = pair(320, 160, (12.0, 0.0, 0.0), 36.0);
        let cfg = StereoConfig::for_width(320);
        // The band is the 24 px left of the box (columns 82..106) on the box's rows; its
        // inner part has no trustworthy match (its edges may take the plane's or the box's
        // disparity by a pixel or two).
        let (x0, y0, y1) = (320 / 3, 40, 120);
        let band: Vec<(usize, usize)> = (y0 + 4..y1 - 4)
            .flat_map(|y| (x0 - 20..x0 - 4).map(move |x| (x, y)))
            .collect();
        assert!(
            band.iter().all(|&(x, y)| t.get(x, y) == 0.0),
            "occluded in the truth"
        );
        let kept = |d: &Disparity| band.iter().filter(|&&(x, y)| d.get(x, y) > 0.0).count();
        let m = match_pair(&l, &r, &cfg).unwrap();
        assert!(
            kept(&m.disparity) * 10 < band.len(),
            "{} of {} kept",
            kept(&m.disparity),
            band.len()
        );
        // Without the checks the band takes a disparity anyway.
        let loose = StereoConfig {
            lr_max_diff: u16::MAX,
            uniqueness: 0,
            speckle_size: 0,
            ..cfg
        };
        let m = match_pair(&l, &r, &loose).unwrap();
        assert!(
            kept(&m.disparity) * 2 > band.len(),
            "without the check {}",
            kept(&m.disparity)
        );
    }

    #[test]
    fn bad_settings_and_mismatched_sizes_are_errors() {
        let a = Grey::new(64, 32);
        let b = Grey::new(60, 32);
        let cfg = StereoConfig::for_width(64);
        let e = match_pair(&a, &b, &cfg).err().unwrap().to_string();
        assert!(
            e.contains("right image is 60×32, left image is 64×32"),
            "{e}"
        );
        for bad in [
            StereoConfig { p1: 0, ..cfg },
            StereoConfig { paths: 6, ..cfg },
            StereoConfig {
                uniqueness: 100,
                ..cfg
            },
            StereoConfig {
                cost_radius: 9,
                ..cfg
            },
        ] {
            assert!(match_pair(&a, &a, &bad).is_err(), "{bad:?}");
        }
    }
}
