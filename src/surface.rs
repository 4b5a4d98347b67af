//! Surface normals of a disparity map (the paper's Eq. 1), on plain slices.
//!
//! dx = (P[x+1] − P[x−1]) / 2, dy = (P[y+1] − P[y−1]) / 2 (borders replicate),
//! n = (−dx, −dy, 1) / |(−dx, −dy, 1)|. The GAN's fixed-convolution version computes the same
//! formula on tensors and is tested against this one.

/// Unit normals, row-major, one per pixel.
pub fn normals(d: &[f32], width: usize, height: usize) -> Vec<[f32; 3]> {
    assert_eq!(d.len(), width * height, "normals: data does not match size");
    let mut out = vec![[0f32; 3]; d.len()];
    for y in 0..height {
        let ym = y.saturating_sub(1);
        let yp = (y + 1).min(height - 1);
        for x in 0..width {
            let xm = x.saturating_sub(1);
            let xp = (x + 1).min(width - 1);
            let dx = (d[y * width + xp] - d[y * width + xm]) * 0.5;
            let dy = (d[yp * width + x] - d[ym * width + x]) * 0.5;
            let inv = 1.0 / (dx * dx + dy * dy + 1.0).sqrt();
            out[y * width + x] = [-dx * inv, -dy * inv, inv];
        }
    }
    out
}

/// RGB visualisation: each component mapped from [−1, 1] to [0, 255]; `valid` false → black.
pub fn normals_rgb(n: &[[f32; 3]], valid: impl Fn(usize) -> bool) -> Vec<u8> {
    let mut out = vec![0u8; n.len() * 3];
    for (i, (px, v)) in out.chunks_exact_mut(3).zip(n).enumerate() {
        if valid(i) {
            // Rounding as floor(x + 0.5): the value is non-negative here, and `as` saturates
            // (NaN gives 0), so this is round-and-clamp without a libm call per channel.
            for (o, c) in px.iter_mut().zip(v) {
                *o = ((c * 0.5 + 0.5) * 255.0 + 0.5) as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_normals_picture_maps_each_component_to_a_rounded_byte_and_invalid_to_black() {
        let n = [
            [-1.0, 0.0, 1.0],
            [0.2, -0.6, 0.77],
            [1.5, f32::NAN, -2.0],
            [0.0; 3],
        ];
        let rgb = normals_rgb(&n, |i| i != 3);
        let want = |c: f32| ((c * 0.5 + 0.5) * 255.0).round().clamp(0.0, 255.0) as u8;
        assert_eq!(&rgb[..3], &[0, 128, 255]);
        assert_eq!(&rgb[3..6], &[want(0.2), want(-0.6), want(0.77)]);
        assert_eq!(
            &rgb[6..9],
            &[255, 0, 0],
            "out of range clamps, NaN is black"
        );
        assert_eq!(&rgb[9..], &[0, 0, 0], "invalid pixels are black");
    }

    #[test]
    fn a_plane_has_one_normal_everywhere() {
        let (w, h) = (16, 12);
        let d: Vec<f32> = (0..w * h)
            .map(|i| 3.0 + 0.5 * (i % w) as f32 - 0.25 * (i / w) as f32)
            .collect();
        let n = normals(&d, w, h);
        let len = (0.25f32 + 0.0625 + 1.0).sqrt();
        let want = [-0.5 / len, 0.25 / len, 1.0 / len];
        // Interior and border alike (replicated borders halve the difference: check interior).
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let v = n[y * w + x];
                for k in 0..3 {
                    assert!((v[k] - want[k]).abs() < 1e-6, "{v:?} vs {want:?}");
                }
            }
        }
    }

    #[test]
    fn a_sphere_cap_has_radial_normals() {
        // Height field z = sqrt(R² − r²): its normal (−dz/dx, −dz/dy, 1)/|.| is (x, y, z)/R.
        let (w, h, r) = (41usize, 41usize, 60.0f32);
        let c = 20.0f32;
        let d: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32 - c, (i / w) as f32 - c);
                (r * r - x * x - y * y).sqrt()
            })
            .collect();
        let n = normals(&d, w, h);
        for (x, y) in [(25usize, 20usize), (30, 28), (12, 15)] {
            let (px, py) = (x as f32 - c, y as f32 - c);
            let z = (r * r - px * px - py * py).sqrt();
            let want = [px / r, py / r, z / r];
            let got = n[y * w + x];
            for k in 0..3 {
                assert!(
                    (got[k] - want[k]).abs() < 2e-3,
                    "at ({x},{y}) {got:?} vs {want:?}"
                );
            }
        }
    }
}
