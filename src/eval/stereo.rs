//! Stereo matcher evaluation: D1, density and MAE against ground truth, on real frames
//! (KITTI or Middlebury layout) and on rendered synth pairs.

use std::path::Path;

use serde::Serialize;

use crate::disparity::{self, Disparity, PngScale};
use crate::error::{Error, Result};
use crate::stereo::{self, Grey};

/// A matcher's figures over the pixels with truth.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq)]
pub struct StereoFigures {
    /// Share of truth pixels that are wrong: |d − truth| > 3 px and > 5 % of truth, or
    /// unmeasured (KITTI's D1, with invalid pixels counted as wrong).
    pub d1: f64,
    /// Share of truth pixels the matcher measured.
    pub density: f64,
    /// Mean |d − truth| over the pixels with truth that the matcher measured.
    pub mae_px: f64,
    pub truth_pixels: usize,
}

pub fn figures(d: &Disparity, truth: &Disparity) -> StereoFigures {
    let (mut n, mut bad, mut meas, mut err) = (0usize, 0usize, 0usize, 0f64);
    for (&v, &t) in d.data.iter().zip(&truth.data) {
        if t <= 0.0 {
            continue;
        }
        n += 1;
        if v <= 0.0 {
            bad += 1;
            continue;
        }
        meas += 1;
        let e = (v - t).abs();
        err += e as f64;
        if e > 3.0 && e > 0.05 * t {
            bad += 1;
        }
    }
    let share = |k: usize| if n == 0 { 0.0 } else { k as f64 / n as f64 };
    StereoFigures {
        d1: share(bad),
        density: share(meas),
        mae_px: if meas == 0 { 0.0 } else { err / meas as f64 },
        truth_pixels: n,
    }
}

/// A real rectified pair with truth: KITTI layout (`left.png`, `right.png`, `gt_disp.png` at
/// disparity × 256) or Middlebury (`im0.png`, `im1.png`, `disp0.pfm`).
pub struct RealPair {
    pub name: String,
    pub left: Grey,
    pub right: Grey,
    pub truth: Disparity,
}

pub fn load_real(dir: &Path) -> Result<RealPair> {
    let name = dir.file_name().map_or_else(
        || dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    let (l, r, truth) = if dir.join("gt_disp.png").exists() {
        (
            dir.join("left.png"),
            dir.join("right.png"),
            disparity::read_png_disparity(&dir.join("gt_disp.png"), PngScale::Kitti)?,
        )
    } else if dir.join("disp0.pfm").exists() {
        (
            dir.join("im0.png"),
            dir.join("im1.png"),
            disparity::read_pfm(&dir.join("disp0.pfm"))?,
        )
    } else {
        return Err(Error::Invalid(format!(
            "{}: neither a KITTI frame (left.png, right.png, gt_disp.png) nor a Middlebury scene \
             (im0.png, im1.png, disp0.pfm)",
            dir.display()
        )));
    };
    let left = stereo::grey::read(&l)?;
    let right = stereo::grey::read(&r)?;
    if !left.same_size(&truth) {
        return Err(Error::SizeMismatch {
            what: "ground truth",
            got: (truth.width, truth.height),
            other: "left image",
            expected: (left.width, left.height),
        });
    }
    Ok(RealPair {
        name,
        left,
        right,
        truth,
    })
}

/// Runs the OpenCV reference script (`eval/stereo_reference.py`) on a KITTI- or
/// Middlebury-layout folder with `python`; returns its JSON (`{"sgbm": figures, ...}`), or the
/// reason it could not (no such script, no Python, no OpenCV: the last line of its error).
pub fn opencv_reference(
    python: &Path,
    script: &Path,
    dir: &Path,
    args: &[&std::ffi::OsStr],
) -> std::result::Result<serde_json::Value, String> {
    if !script.is_file() {
        return Err(format!("{} not found", script.display()));
    }
    let out = std::process::Command::new(python)
        .arg(script)
        .arg(dir)
        .args(args)
        .output()
        .map_err(|e| format!("{}: {e}", python.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        return Err(err.lines().last().unwrap_or("failed").to_string());
    }
    serde_json::from_slice(&out.stdout).map_err(|e| format!("reference output: {e}"))
}

/// Writes a pair and its truth in the KITTI layout (so any tool that reads KITTI frames,
/// the OpenCV reference script included, reads it).
pub fn write_kitti_layout(dir: &Path, left: &Grey, right: &Grey, truth: &Disparity) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    stereo::grey::write_png8(&dir.join("left.png"), left)?;
    stereo::grey::write_png8(&dir.join("right.png"), right)?;
    disparity::write_png_disparity(&dir.join("gt_disp.png"), truth, PngScale::Kitti)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::disparity::Grid;

    #[test]
    fn d1_counts_large_errors_and_holes_over_truth_pixels_only() {
        let truth = Grid::from_vec(5, 1, vec![10.0, 10.0, 10.0, 100.0, 0.0]).unwrap();
        // exact, 3.5 px off (wrong: > 3 px and > 5 %), unmeasured, 4 px off at 100 (only 4 %:
        // right), and a pixel without truth that does not count.
        let d = Grid::from_vec(5, 1, vec![10.0, 13.5, 0.0, 104.0, 7.0]).unwrap();
        let f = figures(&d, &truth);
        assert_eq!(f.truth_pixels, 4);
        assert!((f.d1 - 0.5).abs() < 1e-12);
        assert!((f.density - 0.75).abs() < 1e-12);
        assert!((f.mae_px - 7.5 / 3.0).abs() < 1e-9);
    }
}
