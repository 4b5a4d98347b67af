//! Surface normals (Eq. 1) as a fixed convolution, differentiable inside the network.
//! Same formula as [`crate::surface::normals`]: central differences with replicated borders,
//! n = (−dx, −dy, 1) / |(−dx, −dy, 1)|.

use candle_core::{Result, Tensor};

/// Normalised disparity spans [−1, 1]; its slopes are multiplied by this gain before the
/// normals are taken, so a crop's normals resemble those of disparity in pixels.
pub const NORMAL_GAIN: f64 = 32.0;

/// Normals of `x` ([B, 1, H, W]) scaled by `gain`: [B, 3, H, W]. The fixed kernels
/// (−½, 0, ½) along x and y are applied as shifted differences, the cheapest exact form.
pub fn normals(x: &Tensor, gain: f64) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let px = x.pad_with_same(3, 1, 1)?;
    let py = x.pad_with_same(2, 1, 1)?;
    let dx = ((px.narrow(3, 2, w)? - px.narrow(3, 0, w)?)? * (0.5 * gain))?;
    let dy = ((py.narrow(2, 2, h)? - py.narrow(2, 0, h)?)? * (0.5 * gain))?;
    let inv = ((dx.sqr()? + dy.sqr()?)? + 1.0)?.sqrt()?.recip()?;
    Tensor::cat(&[dx.neg()?.mul(&inv)?, dy.neg()?.mul(&inv)?, inv], 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn matches_the_slice_implementation() {
        let (w, h) = (13usize, 9usize);
        let d: Vec<f32> = (0..w * h)
            .map(|i| ((i % w) as f32 * 0.7).sin() * 3.0 + (i / w) as f32 * 0.4)
            .collect();
        let want = crate::surface::normals(&d, w, h);
        let t = Tensor::from_slice(&d, (1, 1, h, w), &Device::Cpu).unwrap();
        let got = normals(&t, 1.0).unwrap().squeeze(0).unwrap();
        let got: Vec<Vec<Vec<f32>>> = got.to_vec3().unwrap();
        for i in 0..w * h {
            for k in 0..3 {
                assert!(
                    (got[k][i / w][i % w] - want[i][k]).abs() < 1e-5,
                    "pixel {i} comp {k}"
                );
            }
        }
    }
}
