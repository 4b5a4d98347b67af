//! Crops for the network: resizing with invalid pixels, normalisation to [−1, 1], holes.
//! Shared by training and inference so both see the same kind of input.

use crate::disparity::{Disparity, Mask};
use crate::inpaint::classical::Harmonic;
use crate::inpaint::Inpainter;

/// Bilinear source taps for output index `i` of `n` over a source of length `len`:
/// (lower index, upper index, weight of the upper one), pixel centres aligned.
#[inline]
fn taps(i: usize, n: usize, len: usize) -> (usize, usize, f32) {
    let f = ((i as f32 + 0.5) * len as f32 / n as f32 - 0.5).clamp(0.0, (len - 1) as f32);
    let a = f.floor() as usize;
    (a, (a + 1).min(len - 1), f.fract())
}

/// Resizes a `w0`×`h0` window at (`x0`, `y0`) of `d` to `n`×`m` with bilinear weights over
/// valid pixels only (an output pixel with no valid source stays 0 = invalid).
pub fn resize_valid(
    d: &Disparity,
    x0: usize,
    y0: usize,
    w0: usize,
    h0: usize,
    n: usize,
    m: usize,
) -> Vec<f32> {
    let mut out = vec![0f32; n * m];
    for j in 0..m {
        let (ya, yb, ty) = taps(j, m, h0);
        for i in 0..n {
            let (xa, xb, tx) = taps(i, n, w0);
            let mut acc = 0f32;
            let mut wsum = 0f32;
            for (x, y, wt) in [
                (xa, ya, (1.0 - tx) * (1.0 - ty)),
                (xb, ya, tx * (1.0 - ty)),
                (xa, yb, (1.0 - tx) * ty),
                (xb, yb, tx * ty),
            ] {
                let v = d.get(x0 + x, y0 + y);
                if v > 0.0 && wt > 0.0 {
                    acc += v * wt;
                    wsum += wt;
                }
            }
            if wsum > 1e-6 {
                out[j * n + i] = acc / wsum;
            }
        }
    }
    out
}

/// Resizes a mask window: an output pixel is set when any source pixel in its footprint is.
pub fn resize_mask(
    mask: &Mask,
    x0: usize,
    y0: usize,
    w0: usize,
    h0: usize,
    n: usize,
    m: usize,
) -> Vec<f32> {
    let mut out = vec![0f32; n * m];
    for j in 0..m {
        let ya = j * h0 / m;
        let yb = ((j + 1) * h0).div_ceil(m).min(h0).max(ya + 1);
        for i in 0..n {
            let xa = i * w0 / n;
            let xb = ((i + 1) * w0).div_ceil(n).min(w0).max(xa + 1);
            let hit = (ya..yb).any(|y| (xa..xb).any(|x| mask.get(x0 + x, y0 + y) != 0));
            out[j * n + i] = hit as u8 as f32;
        }
    }
    out
}

/// A crop needs this share of valid known pixels, in training and at inference alike: the
/// network has never seen sparser context, and its corrections there are unreliable (regions
/// below it are left to harmonic fill).
pub fn min_context(n: usize) -> usize {
    n * n / 4
}

/// Affine map of a crop's disparity to [−1, 1], from its valid known pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Normaliser {
    pub mid: f32,
    pub half: f32,
}

impl Normaliser {
    /// From the values of valid (> 0) pixels outside the hole, `trim` of them left out at
    /// either end (0: the extremes); None when fewer than `min_valid` such pixels exist. The
    /// range gets a margin for hidden values beyond it.
    pub fn fit(values: &[f32], hole: &[f32], min_valid: usize, trim: f32) -> Option<Self> {
        let mut known: Vec<f32> = values
            .iter()
            .zip(hole)
            .filter(|(v, h)| **v > 0.0 && **h == 0.0)
            .map(|(v, _)| *v)
            .collect();
        let n = known.len();
        if n < min_valid || n == 0 {
            return None;
        }
        // The k-th smallest and k-th largest (with k = 0 the extremes).
        let k = ((n as f32 * trim) as usize).min((n - 1) / 2);
        let lo = *known.select_nth_unstable_by(k, f32::total_cmp).1;
        let hi = *known.select_nth_unstable_by(n - 1 - k, f32::total_cmp).1;
        Some(Normaliser {
            mid: 0.5 * (lo + hi),
            half: (0.5 * (hi - lo) * 1.25).max(1.0),
        })
    }
    #[inline]
    pub fn forward(&self, d: f32) -> f32 {
        ((d - self.mid) / self.half).clamp(-1.0, 1.0)
    }
    #[inline]
    pub fn inverse(&self, x: f32) -> f32 {
        x * self.half + self.mid
    }
}

/// The prior of a residual model: harmonic fill of a `w`×`h` crop's unknowns (`mask` > 0)
/// from its known pixels (`x` in px, 0 = invalid), normalised by `norm`. Unknowns that no
/// known pixel reaches get the middle of the range.
pub fn crop_prior(x: &[f32], mask: &[f32], w: usize, h: usize, norm: &Normaliser) -> Vec<f32> {
    let d = Disparity {
        width: w,
        height: h,
        data: x
            .iter()
            .zip(mask)
            .map(|(v, m)| if *m > 0.0 { 0.0 } else { *v })
            .collect(),
    };
    let hole = Mask {
        width: w,
        height: h,
        data: mask
            .iter()
            .map(|m| if *m > 0.0 { 255 } else { 0 })
            .collect(),
    };
    let filled = Harmonic::default()
        .inpaint(&d, &hole)
        .expect("crop and mask have one size");
    filled
        .data
        .iter()
        .map(|v| if *v > 0.0 { norm.forward(*v) } else { 0.0 })
        .collect()
}

/// Pixel (`x`, `y`) of the dense `n`×`m` grid `src` bilinearly resized to `w`×`h` (the
/// network's output read back at a crop's resolution, one pixel at a time).
#[inline]
pub fn sample_dense(
    src: &[f32],
    n: usize,
    m: usize,
    w: usize,
    h: usize,
    x: usize,
    y: usize,
) -> f32 {
    let (ya, yb, ty) = taps(y, h, m);
    let (xa, xb, tx) = taps(x, w, n);
    src[ya * n + xa] * (1.0 - tx) * (1.0 - ty)
        + src[ya * n + xb] * tx * (1.0 - ty)
        + src[yb * n + xa] * (1.0 - tx) * ty
        + src[yb * n + xb] * tx * ty
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_a_grid_at_another_resolution_keeps_a_linear_ramp() {
        let (n, m) = (16usize, 8usize);
        let src: Vec<f32> = (0..n * m)
            .map(|i| (i % n) as f32 * 2.0 + (i / n) as f32)
            .collect();
        let (w, h) = (40usize, 20usize);
        // Inside the outermost half-cells a resize of a ramp is the ramp at the sample centre.
        for y in 2..h - 2 {
            for x in 2..w - 2 {
                let sx = (x as f32 + 0.5) * n as f32 / w as f32 - 0.5;
                let sy = (y as f32 + 0.5) * m as f32 / h as f32 - 0.5;
                let v = sample_dense(&src, n, m, w, h, x, y);
                assert!((v - (sx * 2.0 + sy)).abs() < 1e-4, "({x}, {y}): {v}");
            }
        }
    }

    #[test]
    fn resizing_keeps_a_linear_ramp_and_ignores_invalid_pixels() {
        let mut d = Disparity::new(64, 32);
        for y in 0..32 {
            for x in 0..64 {
                d.set(x, y, 10.0 + x as f32 * 0.5);
            }
        }
        d.set(10, 10, 0.0);
        let r = resize_valid(&d, 0, 0, 64, 32, 32, 16);
        for i in 1..31 {
            let want = 10.0 + (2 * i) as f32 * 0.5 + 0.25;
            // The output pixel next to the invalid one averages its three valid neighbours.
            let tol = if i == 5 { 0.1 } else { 1e-3 };
            assert!(
                (r[5 * 32 + i] - want).abs() < tol,
                "{} vs {want}",
                r[5 * 32 + i]
            );
        }
        assert!(r.iter().all(|v| *v > 0.0));
    }

    #[test]
    fn normaliser_maps_the_context_into_the_unit_range() {
        let vals = [5.0, 10.0, 0.0, 15.0];
        let hole = [0.0, 0.0, 0.0, 1.0];
        let n = Normaliser::fit(&vals, &hole, 2, 0.0).unwrap();
        assert_eq!(n.mid, 7.5);
        assert!((n.forward(5.0) + 0.8).abs() < 1e-6);
        assert!((n.inverse(n.forward(9.0)) - 9.0).abs() < 1e-5);
    }

    #[test]
    fn a_trimmed_normaliser_keeps_a_few_wild_values_from_setting_the_range() {
        // A street from 10 to 30 px with 0.5 % of a matcher's wild matches at 90 px.
        let mut vals: Vec<f32> = (0..1000).map(|i| 10.0 + 20.0 * i as f32 / 999.0).collect();
        for v in vals.iter_mut().step_by(200) {
            *v = 90.0;
        }
        let hole = vec![0.0; vals.len()];
        let plain = Normaliser::fit(&vals, &hole, 2, 0.0).unwrap();
        let trimmed = Normaliser::fit(&vals, &hole, 2, 0.01).unwrap();
        assert!(plain.forward(90.0) > 0.79 && plain.forward(30.0) < -0.3);
        assert!((trimmed.forward(30.0) - 0.8).abs() < 0.02, "{trimmed:?}");
        assert!((trimmed.forward(10.0) + 0.8).abs() < 0.02, "{trimmed:?}");
        assert_eq!(trimmed.forward(90.0), 1.0, "clamped");
        // Too few values for anything to be left out: the extremes, as untrimmed.
        assert_eq!(
            Normaliser::fit(&vals[..50], &hole[..50], 2, 0.01),
            Normaliser::fit(&vals[..50], &hole[..50], 2, 0.0)
        );
    }
}
