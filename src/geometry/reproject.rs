//! Disparity → points in the left camera's optical frame (x right, y down, z forward):
//! Z = fx·B / (d + doffs), X = (u − cx)·Z / fx, Y = (v − cy)·Z / fy.

use crate::calib::StereoCamera;
use crate::disparity::{Disparity, Mask};

/// An unorganised cloud: points with their source pixel and whether they were filled.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Cloud {
    pub points: Vec<[f32; 3]>,
    /// 1 = the point's disparity did not come from this frame's measurement, 0 = measured.
    pub filled: Vec<u8>,
    /// Provenance per point (`frame::source`): measured, fused from other frames, generated.
    pub source: Vec<u8>,
    /// Row-major pixel index of each point.
    pub pixels: Vec<u32>,
}

impl Cloud {
    pub fn len(&self) -> usize {
        self.points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
    pub fn filled_count(&self) -> usize {
        self.filled.iter().filter(|f| **f != 0).count()
    }
    /// Marks the points of `fused` pixels as fused from other frames.
    pub fn mark_fused(&mut self, fused: &Mask) {
        for (s, &px) in self.source.iter_mut().zip(&self.pixels) {
            if fused.data[px as usize] != 0 {
                *s = crate::frame::source::FUSED;
            }
        }
    }
}

/// Reprojects every valid pixel with depth ≤ `max_depth` (metres).
#[allow(
    clippy::neg_cmp_op_on_partial_ord,
    reason = "the negation also rejects NaN"
)]
pub fn reproject(
    d: &Disparity,
    cam: &StereoCamera,
    filled: Option<&Mask>,
    max_depth: f32,
) -> Cloud {
    let (w, h) = (d.width, d.height);
    let fb = (cam.fx * cam.baseline) as f32;
    let doffs = cam.doffs as f32;
    let ax = cam.column_slopes(w);
    let mut cloud = Cloud::default();
    let n = d.valid_count();
    cloud.points.reserve(n);
    cloud.filled.reserve(n);
    cloud.source.reserve(n);
    cloud.pixels.reserve(n);
    for v in 0..h {
        let by = ((v as f64 - cam.cy) / cam.fy) as f32;
        let row = &d.data[v * w..(v + 1) * w];
        for (u, &disp) in row.iter().enumerate() {
            let den = disp + doffs;
            if disp <= 0.0 || den <= 0.0 {
                continue;
            }
            let z = fb / den;
            if !(z <= max_depth) {
                continue;
            }
            let i = v * w + u;
            cloud.points.push([ax[u] * z, by * z, z]);
            let fl = filled.map_or(0, |m| (m.data[i] != 0) as u8);
            cloud.filled.push(fl);
            cloud.source.push(fl * crate::frame::source::GENERATED);
            cloud.pixels.push(i as u32);
        }
    }
    cloud
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fronto_parallel_plane_lands_at_its_depth() {
        let cam = StereoCamera {
            fx: 500.0,
            fy: 500.0,
            cx: 31.5,
            cy: 23.5,
            baseline: 0.2,
            doffs: 0.0,
        };
        let z = 5.0;
        let d = Disparity::filled(64, 48, cam.disparity(z) as f32);
        let c = reproject(&d, &cam, None, 100.0);
        assert_eq!(c.len(), 64 * 48);
        for (p, &px) in c.points.iter().zip(&c.pixels) {
            let (u, v) = ((px % 64) as f64, (px / 64) as f64);
            assert!((p[2] as f64 - z).abs() < 1e-4);
            assert!((p[0] as f64 - (u - cam.cx) * z / cam.fx).abs() < 1e-5);
            assert!((p[1] as f64 - (v - cam.cy) * z / cam.fy).abs() < 1e-5);
        }
    }

    #[test]
    fn a_ground_plane_matches_the_closed_form_with_doffs() {
        // Points on Y = hgt (camera hgt metres above a flat road): Z = fy·hgt / (v − cy).
        let cam = StereoCamera {
            fx: 700.0,
            fy: 700.0,
            cx: 40.0,
            cy: 10.0,
            baseline: 0.3,
            doffs: 2.5,
        };
        let hgt = 1.5;
        let (w, h) = (80, 60);
        let mut d = Disparity::new(w, h);
        // Rows below v = 25 are so far that d + doffs < doffs: no valid disparity.
        for v in 25..h {
            let z = cam.fy * hgt / (v as f64 - cam.cy);
            for u in 0..w {
                d.set(u, v, cam.disparity(z) as f32);
            }
        }
        let c = reproject(&d, &cam, None, 1000.0);
        assert_eq!(c.len(), w * (h - 25));
        for p in &c.points {
            assert!((p[1] as f64 - hgt).abs() < 1e-4, "Y = {}", p[1]);
        }
    }

    #[test]
    fn invalid_and_far_points_are_dropped_and_filled_flags_kept() {
        let cam = StereoCamera {
            fx: 100.0,
            fy: 100.0,
            cx: 1.0,
            cy: 0.0,
            baseline: 1.0,
            doffs: 0.0,
        };
        let d = Disparity::from_vec(4, 1, vec![0.0, 1.0, 50.0, 100.0]).unwrap();
        let filled = Mask::from_vec(4, 1, vec![0, 0, 0, 255]).unwrap();
        let c = reproject(&d, &cam, Some(&filled), 10.0);
        // d = 1 → Z = 100 m > 10 m: dropped.
        assert_eq!(c.pixels, vec![2, 3]);
        assert_eq!(c.filled, vec![0, 1]);
    }
}
