//! Hole metrics: errors in px and on the 0–255 scale, bad-pixel rates, the vectorial error of
//! surface normals, and distances between the histograms of generated and true values.
//!
//! Fixed conventions (written into every report): disparity histogram 128 bins over
//! [0, 128) px; normal histogram 65 bins over [−1, 1] for each of the x and y components
//! (concatenated, 130 bins), so that 0 is a bin centre and exactly flat truth does not sit on
//! an edge (the former 64-bin correlation is kept as a secondary figure); probabilities with
//! ε = 1e−10; logarithms base 2 (JS in [0, 1]).
//!
//! The seam is the mean |jump| across the hole's edge: between each filled hole pixel and its
//! measured 4-neighbours outside the hole, against the same jump in the truth.

use crate::disparity::{Disparity, Mask};
use crate::surface::normals;

pub const DEPTH_BINS: usize = 128;
pub const DEPTH_RANGE: (f64, f64) = (0.0, 128.0);
pub const NORMAL_BINS: usize = 65;
/// The former convention, for the secondary correlation.
pub const NORMAL_BINS_64: usize = 64;
pub const EPS: f64 = 1e-10;

#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Distances {
    pub js: f64,
    pub kl: f64,
    pub wasserstein: f64,
    pub intersection: f64,
    pub correlation: f64,
}

fn normalise(h: &[f64]) -> Vec<f64> {
    let s: f64 = h.iter().sum();
    h.iter()
        .map(|v| if s > 0.0 { v / s } else { 0.0 })
        .collect()
}

/// Distances between histograms `p` (generated) and `q` (truth) over bins of width `bin`.
pub fn distances(p: &[f64], q: &[f64], bin: f64) -> Distances {
    let (p, q) = (normalise(p), normalise(q));
    let kl = |a: &[f64], b: &[f64]| -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| {
                if *x > 0.0 {
                    x * ((x + EPS) / (y + EPS)).log2()
                } else {
                    0.0
                }
            })
            .sum()
    };
    let m: Vec<f64> = p.iter().zip(&q).map(|(a, b)| 0.5 * (a + b)).collect();
    let js = 0.5 * kl(&p, &m) + 0.5 * kl(&q, &m);
    let (mut cp, mut cq, mut w1) = (0.0, 0.0, 0.0);
    for (a, b) in p.iter().zip(&q) {
        cp += a;
        cq += b;
        w1 += (cp - cq).abs() * bin;
    }
    let intersection = p.iter().zip(&q).map(|(a, b)| a.min(*b)).sum();
    let n = p.len() as f64;
    let (mp, mq) = (p.iter().sum::<f64>() / n, q.iter().sum::<f64>() / n);
    let cov: f64 = p.iter().zip(&q).map(|(a, b)| (a - mp) * (b - mq)).sum();
    let vp: f64 = p.iter().map(|a| (a - mp).powi(2)).sum();
    let vq: f64 = q.iter().map(|b| (b - mq).powi(2)).sum();
    let correlation = if vp > 0.0 && vq > 0.0 {
        cov / (vp * vq).sqrt()
    } else if vp == vq {
        1.0
    } else {
        0.0
    };
    Distances {
        js: js.max(0.0),
        kl: kl(&p, &q).max(0.0),
        wasserstein: w1,
        intersection,
        correlation,
    }
}

/// The bin of `v` among `bins` equal bins over [`lo`, `hi`); values outside go to the end bins.
pub fn bin_of(v: f64, lo: f64, hi: f64, bins: usize) -> usize {
    (((v - lo) / (hi - lo) * bins as f64).floor().max(0.0) as usize).min(bins - 1)
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Report {
    pub method: String,
    pub pixels: u64,
    pub mse_px2: f64,
    pub mse_255: f64,
    pub rmse_px: f64,
    pub mae_px: f64,
    pub bad1: f64,
    pub bad2: f64,
    /// Mean absolute difference of the normal vectors, averaged over the three components.
    pub ve: f64,
    pub depth: Distances,
    pub surface: Distances,
    /// Pixels the method left without an estimate (counted as errors of the full truth value).
    pub unfilled: u64,
    /// Surface correlation with 64 normal bins (an edge at 0): the former convention.
    pub surface_corr_64: f64,
    /// Mean |fill − measured neighbour| across the hole's edge, px, and the truth's.
    pub seam_px: f64,
    pub seam_truth_px: f64,
    pub seconds_per_case: f64,
    /// What the method reported about its calls (the self-check's choices).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// Sums over cases, then [`Accumulator::finish`].
#[derive(Default)]
pub struct Accumulator {
    n: u64,
    se: f64,
    se255: f64,
    ae: f64,
    bad1: u64,
    bad2: u64,
    ve: f64,
    unfilled: u64,
    hist_gen: Vec<f64>,
    hist_true: Vec<f64>,
    nhist_gen: Vec<f64>,
    nhist_true: Vec<f64>,
    nhist64_gen: Vec<f64>,
    nhist64_true: Vec<f64>,
    seam: f64,
    seam_truth: f64,
    seam_pairs: u64,
}

impl Accumulator {
    /// Adds the hole pixels of one case that have ground truth.
    pub fn add(&mut self, filled: &Disparity, truth: &Disparity, hole: &Mask) {
        if self.hist_gen.is_empty() {
            self.hist_gen = vec![0.0; DEPTH_BINS];
            self.hist_true = vec![0.0; DEPTH_BINS];
            self.nhist_gen = vec![0.0; 2 * NORMAL_BINS];
            self.nhist_true = vec![0.0; 2 * NORMAL_BINS];
            self.nhist64_gen = vec![0.0; 2 * NORMAL_BINS_64];
            self.nhist64_true = vec![0.0; 2 * NORMAL_BINS_64];
        }
        let (w, h) = (truth.width, truth.height);
        let max_true = truth
            .valid_range()
            .map(|r| r.1 as f64)
            .unwrap_or(1.0)
            .max(1e-6);
        let ng = normals(&filled.data, w, h);
        let nt = normals(&truth.data, w, h);
        for i in 0..w * h {
            let t = truth.data[i] as f64;
            if hole.data[i] == 0 || t <= 0.0 {
                continue;
            }
            let g = filled.data[i] as f64;
            if g <= 0.0 {
                self.unfilled += 1;
            }
            let e = g - t;
            self.n += 1;
            self.se += e * e;
            self.se255 += (e / max_true * 255.0).powi(2);
            self.ae += e.abs();
            self.bad1 += (e.abs() > 1.0) as u64;
            self.bad2 += (e.abs() > 2.0) as u64;
            self.ve += (0..3)
                .map(|k| (ng[i][k] - nt[i][k]).abs() as f64)
                .sum::<f64>()
                / 3.0;
            self.hist_gen[bin_of(g, DEPTH_RANGE.0, DEPTH_RANGE.1, DEPTH_BINS)] += 1.0;
            self.hist_true[bin_of(t, DEPTH_RANGE.0, DEPTH_RANGE.1, DEPTH_BINS)] += 1.0;
            for k in 0..2 {
                let (a, b) = (ng[i][k] as f64, nt[i][k] as f64);
                self.nhist_gen[k * NORMAL_BINS + bin_of(a, -1.0, 1.0, NORMAL_BINS)] += 1.0;
                self.nhist_true[k * NORMAL_BINS + bin_of(b, -1.0, 1.0, NORMAL_BINS)] += 1.0;
                self.nhist64_gen[k * NORMAL_BINS_64 + bin_of(a, -1.0, 1.0, NORMAL_BINS_64)] += 1.0;
                self.nhist64_true[k * NORMAL_BINS_64 + bin_of(b, -1.0, 1.0, NORMAL_BINS_64)] += 1.0;
            }
            if g > 0.0 {
                for q in crate::disparity::neighbours4(i, w, h) {
                    let (fq, tq) = (filled.data[q] as f64, truth.data[q] as f64);
                    if hole.data[q] == 0 && fq > 0.0 && tq > 0.0 {
                        self.seam += (g - fq).abs();
                        self.seam_truth += (t - tq).abs();
                        self.seam_pairs += 1;
                    }
                }
            }
        }
    }

    /// (generated, true) disparity histograms so far.
    pub fn depth_histograms(&self) -> (&[f64], &[f64]) {
        (&self.hist_gen, &self.hist_true)
    }

    pub fn finish(&self, method: String) -> Report {
        let n = self.n.max(1) as f64;
        let depth_bin = (DEPTH_RANGE.1 - DEPTH_RANGE.0) / DEPTH_BINS as f64;
        Report {
            method,
            pixels: self.n,
            mse_px2: self.se / n,
            mse_255: self.se255 / n,
            rmse_px: (self.se / n).sqrt(),
            mae_px: self.ae / n,
            bad1: self.bad1 as f64 / n,
            bad2: self.bad2 as f64 / n,
            ve: self.ve / n,
            depth: distances(&self.hist_gen, &self.hist_true, depth_bin),
            surface: distances(&self.nhist_gen, &self.nhist_true, 2.0 / NORMAL_BINS as f64),
            unfilled: self.unfilled,
            surface_corr_64: distances(
                &self.nhist64_gen,
                &self.nhist64_true,
                2.0 / NORMAL_BINS_64 as f64,
            )
            .correlation,
            seam_px: self.seam / self.seam_pairs.max(1) as f64,
            seam_truth_px: self.seam_truth / self.seam_pairs.max(1) as f64,
            seconds_per_case: 0.0,
            note: None,
        }
    }
}

/// Markdown table of reports for one dataset.
/// The report's heading and the conventions its numbers depend on.
pub fn markdown_preamble() -> String {
    format!(
        "## Evaluation\n\nHole pixels with ground truth only. Disparity histograms: {} bins over \
         [{}, {}) px; normal histograms: {} bins over [−1, 1] for x and y; ε = {:e}; log base 2. \
         VE = mean |n_gen − n_true| per component.\n\n",
        DEPTH_BINS, DEPTH_RANGE.0, DEPTH_RANGE.1, NORMAL_BINS, EPS
    )
}

/// What the figures of one dataset (`tag`) show, with the methods in their column order.
pub fn figures_caption(tag: &str, methods: &[String]) -> String {
    format!(
        "\nFigures: `{tag}_panel_N.png` (top: input with the hole black | {} | ground truth; \
         bottom: |error| in the hole, 0–4 px), `{tag}_hist_*.png` (grey: true, orange: generated \
         disparity histogram, {} bins over [{}, {}) px).\n\n",
        methods.join(" | "),
        DEPTH_BINS,
        DEPTH_RANGE.0,
        DEPTH_RANGE.1
    )
}

pub fn markdown(dataset: &str, reports: &[Report]) -> String {
    let mut s = format!(
        "### {dataset}\n\n| method | pixels | MSE px² | MSE (0–255) | MAE px | bad-2 | VE | \
         depth JS | depth W1 | depth HI | surface JS | surface KL | surface W1 | surface HI | \
         surface corr | corr (64 bins) | seam px (truth) | s/case |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    );
    for r in reports {
        s += &format!(
            "| {} | {} | {:.3} | {:.2} | {:.3} | {:.3} | {:.4} | {:.4} | {:.3} | {:.3} | {:.4} | \
             {:.4} | {:.4} | {:.3} | {:.3} | {:.3} | {:.3} ({:.3}) | {:.3} |\n",
            r.method,
            r.pixels,
            r.mse_px2,
            r.mse_255,
            r.mae_px,
            r.bad2,
            r.ve,
            r.depth.js,
            r.depth.wasserstein,
            r.depth.intersection,
            r.surface.js,
            r.surface.kl,
            r.surface.wasserstein,
            r.surface.intersection,
            r.surface.correlation,
            r.surface_corr_64,
            r.seam_px,
            r.seam_truth_px,
            r.seconds_per_case
        );
    }
    for r in reports {
        if let Some(n) = &r.note {
            s += &format!("\n{}: {n}.\n", r.method);
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_histograms_are_at_distance_zero() {
        let h = [1.0, 4.0, 2.0, 0.0, 3.0];
        let d = distances(&h, &h, 1.0);
        assert!(d.js.abs() < 1e-12 && d.kl.abs() < 1e-12 && d.wasserstein.abs() < 1e-12);
        assert!((d.intersection - 1.0).abs() < 1e-12 && (d.correlation - 1.0).abs() < 1e-12);
    }

    #[test]
    fn disjoint_histograms_are_maximally_apart() {
        let d = distances(&[1.0, 1.0, 0.0, 0.0], &[0.0, 0.0, 1.0, 1.0], 1.0);
        assert!(
            (d.js - 1.0).abs() < 1e-6,
            "JS base 2 of disjoint = 1, got {}",
            d.js
        );
        assert_eq!(d.intersection, 0.0);
        assert!(d.kl > 20.0);
    }

    #[test]
    fn wasserstein_of_a_shift_is_the_shift() {
        let p = [0.0, 1.0, 2.0, 1.0, 0.0, 0.0, 0.0];
        let q = [0.0, 0.0, 0.0, 1.0, 2.0, 1.0, 0.0];
        let d = distances(&p, &q, 0.5);
        assert!(
            (d.wasserstein - 2.0 * 0.5).abs() < 1e-12,
            "{}",
            d.wasserstein
        );
    }

    #[test]
    fn errors_count_only_hole_pixels_with_truth() {
        let truth = Disparity::from_vec(4, 1, vec![10.0, 20.0, 0.0, 40.0]).unwrap();
        let filled = Disparity::from_vec(4, 1, vec![99.0, 23.0, 5.0, 40.0]).unwrap();
        let hole = Mask::from_vec(4, 1, vec![0, 255, 255, 255]).unwrap();
        let mut acc = Accumulator::default();
        acc.add(&filled, &truth, &hole);
        let r = acc.finish("x".into());
        assert_eq!(r.pixels, 2);
        assert!((r.mse_px2 - 4.5).abs() < 1e-12);
        assert!((r.mae_px - 1.5).abs() < 1e-12);
        assert_eq!(r.bad2, 0.5);
        assert!((r.mse_255 - 4.5 * (255.0f64 / 40.0).powi(2)).abs() < 1e-9);
    }

    #[test]
    fn the_seam_is_the_jump_from_filled_pixels_to_their_measured_neighbours() {
        // Truth steps by 1 px per pixel; the fill jumps by 4 from the measured pixel at 0 and
        // by 3 at the far end, where the measured neighbour (index 3) is 40.
        let truth = Disparity::from_vec(4, 1, vec![10.0, 11.0, 12.0, 13.0]).unwrap();
        let filled = Disparity::from_vec(4, 1, vec![10.0, 14.0, 16.0, 13.0]).unwrap();
        let hole = Mask::from_vec(4, 1, vec![0, 255, 255, 0]).unwrap();
        let mut acc = Accumulator::default();
        acc.add(&filled, &truth, &hole);
        let r = acc.finish("x".into());
        assert!(
            (r.seam_px - (4.0 + 3.0) / 2.0).abs() < 1e-12,
            "{}",
            r.seam_px
        );
        assert!((r.seam_truth_px - 1.0).abs() < 1e-12);
    }
}
