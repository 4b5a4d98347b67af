//! PNG figures of an evaluation: side-by-side panels (input | each method | ground truth, with
//! error maps beneath, like the paper's Fig. 8) and histograms of generated vs true values
//! (like its Fig. 7).

use std::path::Path;

use image::{Rgb, RgbImage};

use super::metrics::{DEPTH_BINS, DEPTH_RANGE};
use crate::disparity::{Disparity, Mask};
use crate::error::{Error, Result};

/// Turbo-like colour ramp for t in [0, 1].
fn ramp(t: f32) -> Rgb<u8> {
    let t = t.clamp(0.0, 1.0);
    let r = (34.61
        + t * (1172.33 + t * (-10793.56 + t * (33300.12 + t * (-38394.49 + t * 14825.05)))))
        .clamp(0.0, 255.0);
    let g = (23.31 + t * (557.33 + t * (1225.33 + t * (-3574.96 + t * (1073.77 + t * 707.56)))))
        .clamp(0.0, 255.0);
    let b = (27.2 + t * (3211.1 + t * (-15327.97 + t * (27814.0 + t * (-22569.18 + t * 6838.66)))))
        .clamp(0.0, 255.0);
    Rgb([r as u8, g as u8, b as u8])
}

fn paint(img: &mut RgbImage, x0: u32, d: &Disparity, lo: f32, hi: f32, hole: Option<&Mask>) {
    for y in 0..d.height {
        for x in 0..d.width {
            let v = d.get(x, y);
            let c = if hole.is_some_and(|m| m.get(x, y) != 0) || v <= 0.0 {
                Rgb([0, 0, 0])
            } else {
                ramp((v - lo) / (hi - lo).max(1e-6))
            };
            img.put_pixel(x0 + x as u32, y as u32, c);
        }
    }
}

/// Top row: input (hole black), each method's result, ground truth; bottom row: absolute error
/// inside the hole (0 → `max_err` px), black elsewhere.
pub fn panel(
    path: &Path,
    input: &Disparity,
    hole: &Mask,
    results: &[Disparity],
    truth: &Disparity,
    max_err: f32,
) -> Result<()> {
    let (w, h) = (input.width as u32, input.height as u32);
    let cols = results.len() as u32 + 2;
    let (lo, hi) = truth.valid_range().unwrap_or((0.0, 1.0));
    let mut img = RgbImage::new(w * cols, h * 2);
    paint(&mut img, 0, input, lo, hi, Some(hole));
    for (k, r) in results.iter().enumerate() {
        paint(&mut img, w * (k as u32 + 1), r, lo, hi, None);
        let mut err = Disparity::new(r.width, r.height);
        for i in 0..err.data.len() {
            if hole.data[i] != 0 && truth.data[i] > 0.0 {
                err.data[i] = (r.data[i] - truth.data[i]).abs().max(1e-6);
            }
        }
        let mut sub = RgbImage::new(w, h);
        paint(&mut sub, 0, &err, 0.0, max_err, None);
        image::imageops::replace(&mut img, &sub, (w * (k as u32 + 1)) as i64, h as i64);
    }
    paint(&mut img, w * (cols - 1), truth, lo, hi, None);
    img.save(path)
        .map_err(|e| Error::format(path, e.to_string()))
}

/// Disparity histograms inside the holes: truth as grey bars, generated as an orange outline.
pub fn histogram(path: &Path, generated: &[f64], truth: &[f64]) -> Result<()> {
    let (bw, hgt) = (4u32, 200u32);
    let mut img = RgbImage::from_pixel(bw * DEPTH_BINS as u32, hgt, Rgb([255, 255, 255]));
    let norm = |h: &[f64]| -> Vec<f64> {
        let s: f64 = h.iter().sum::<f64>().max(1e-12);
        h.iter().map(|v| v / s).collect()
    };
    let (g, t) = (norm(generated), norm(truth));
    let top = g.iter().chain(&t).cloned().fold(1e-12, f64::max);
    for b in 0..DEPTH_BINS {
        let th = (t[b] / top * (hgt - 1) as f64) as u32;
        for y in 0..th {
            for x in 0..bw {
                img.put_pixel(b as u32 * bw + x, hgt - 1 - y, Rgb([160, 160, 160]));
            }
        }
        let gh = (g[b] / top * (hgt - 1) as f64) as u32;
        for x in 0..bw {
            img.put_pixel(
                b as u32 * bw + x,
                hgt - 1 - gh.min(hgt - 1),
                Rgb([255, 120, 0]),
            );
        }
    }
    let _ = DEPTH_RANGE;
    img.save(path)
        .map_err(|e| Error::format(path, e.to_string()))
}
