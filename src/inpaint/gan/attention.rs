//! Contextual attention (Yu et al., CVPR 2018, DeepFill v1), per image:
//! 1. raw 4×4 background patches (stride 2) of the full-resolution features, for pasting;
//! 2. features and mask ×2 down-sampled; 3×3 background patches (stride 1), each L2-normalised,
//!    used as convolution kernels: every foreground location gets a cosine-like score against
//!    every background patch;
//! 3. background patches that touch the hole are masked out;
//! 4. attention-score fusion with k = 3 (identity kernel = shifted add of the score matrix),
//!    left-right then top-down, so neighbouring locations prefer neighbouring patches;
//! 5. softmax over patches with scale 10;
//! 6. the result pasted back with the raw patches by transposed convolution.
//!
//! With surface attention, `matching` carries extra channels (the normals of the coarse
//! result) that take part in the scores but not in the pasted content.

use candle_core::{DType, Result, Tensor, D};

use super::im2col::{fold, unfold};
use super::layers::{down2, down2_max};

pub const SOFTMAX_SCALE: f64 = 10.0;

/// Identity-kernel (k = 3) fusion of a score matrix [P, L]: s'(i, j) = Σ_{t=-1..1} s(i+t, j+t).
fn fuse(s: &Tensor) -> Result<Tensor> {
    let (p, l) = s.dims2()?;
    let sp = s.pad_with_zeros(0, 1, 1)?.pad_with_zeros(1, 1, 1)?;
    let a = sp.narrow(0, 0, p)?.narrow(1, 0, l)?;
    let b = sp.narrow(0, 1, p)?.narrow(1, 1, l)?;
    let c = sp.narrow(0, 2, p)?.narrow(1, 2, l)?;
    (a + b)? + c
}

/// Swaps row-major and column-major order of both axes of a [h·w, h·w] matrix.
fn transpose_order(s: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    s.reshape((h, w, h, w))?
        .permute((1, 0, 3, 2))?
        .contiguous()?
        .reshape((h * w, h * w))
}

/// Attention of every down-sampled foreground location over the background patches:
/// returns ([P, L] attention, h2, w2). `matching`: [1, C, H, W]; `mask`: [1, 1, H, W] (1 = hole).
pub fn attention_matrix(matching: &Tensor, mask: &Tensor) -> Result<(Tensor, usize, usize)> {
    let f = down2(matching)?;
    let m = down2_max(mask)?;
    let (_, _, h2, w2) = f.dims4()?;
    // Columns of the unfolded features are both the foreground windows and the background
    // patches: scores = normalised patches (rows) · windows (columns).
    let u = unfold(&f, 3, 1, 1, 1)?.squeeze(0)?; // [C·9, L]
    let norm = u.sqr()?.sum_keepdim(0)?.sqrt()?.clamp(1e-4, f64::MAX)?; // [1, L]
    let patches = u.broadcast_div(&norm)?.t()?; // [L, C·9]
                                                // [P (fg), L (bg)]
    let scores = patches.matmul(&u)?.t()?;
    // A background patch is usable when its 3×3 window holds no hole pixel.
    let touched = unfold(&m, 3, 1, 1, 1)?.squeeze(0)?.sum_keepdim(0)?; // [1, L]
    let valid = touched.le(1e-6)?.to_dtype(DType::F32)?;
    let s = scores.broadcast_mul(&valid)?;
    let s = fuse(&s)?;
    let s = transpose_order(&fuse(&transpose_order(&s, h2, w2)?)?, h2, w2)?;
    let s = s.broadcast_mul(&valid)?;
    let a = candle_nn::ops::softmax(&(s * SOFTMAX_SCALE)?, D::Minus1)?;
    Ok((a.broadcast_mul(&valid)?, h2, w2))
}

/// Transposed convolution with 4×4 kernels, stride 2, padding 1 (col2im): `cols` [C·16, P]
/// holds for each location of the h2×w2 grid a pasted 4×4 patch; output [C, 2·h2, 2·w2].
fn fold4(cols: &Tensor, c: usize, h2: usize, w2: usize) -> Result<Tensor> {
    fold(&cols.unsqueeze(0)?, c, 2 * h2, 2 * w2, 4, 2, 1, 1)?.squeeze(0)
}

/// Contextual attention for a batch: `content` [B, C, H, W] is what gets pasted, `matching`
/// [B, C', H, W] what is compared (content, plus normals with surface attention),
/// `mask` [B, 1, H, W].
pub fn contextual_attention(content: &Tensor, matching: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = content.dims4()?;
    let mut outs = Vec::with_capacity(b);
    for i in 0..b {
        let x = content.narrow(0, i, 1)?;
        let (a, h2, w2) = attention_matrix(&matching.narrow(0, i, 1)?, &mask.narrow(0, i, 1)?)?;
        // Raw 4×4 patches at stride 2 of the full-resolution content: [C·16, L].
        let raw = unfold(&x, 4, 2, 1, 1)?.squeeze(0)?;
        let cols = raw.matmul(&a.t()?)?; // [C·16, P]
        outs.push((fold4(&cols, c, h2, w2)? / 4.0)?.unsqueeze(0)?);
    }
    let y = Tensor::cat(&outs, 0)?;
    debug_assert_eq!(y.dims4()?, (b, c, h, w));
    Ok(y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn the_strongest_match_of_a_copied_patch_is_its_source() {
        let dev = Device::Cpu;
        let (c, n) = (8usize, 32usize);
        let base = Tensor::randn(0f32, 1.0, (1, c, n, n), &dev).unwrap();
        let mut data: Vec<f32> = base.flatten_all().unwrap().to_vec1().unwrap();
        // Copy the block at (y, x) = (4..12, 4..12) into the hole at (20..28, 18..26).
        for ch in 0..c {
            for y in 0..8 {
                for x in 0..8 {
                    data[ch * n * n + (20 + y) * n + 18 + x] =
                        data[ch * n * n + (4 + y) * n + 4 + x];
                }
            }
        }
        let f = Tensor::from_vec(data, (1, c, n, n), &dev).unwrap();
        let mut m = vec![0f32; n * n];
        for y in 20..28 {
            for x in 18..26 {
                m[y * n + x] = 1.0;
            }
        }
        let mask = Tensor::from_vec(m, (1, 1, n, n), &dev).unwrap();
        let (a, h2, w2) = attention_matrix(&f, &mask).unwrap();
        let a: Vec<Vec<f32>> = a.to_vec2().unwrap();
        // Down-sampled foreground (12, 11) holds full-res (24, 22) = copy of (8, 8) → (4, 4).
        let fg = 12 * w2 + 11;
        let best = (0..h2 * w2)
            .max_by(|&i, &j| a[fg][i].total_cmp(&a[fg][j]))
            .unwrap();
        assert_eq!((best / w2, best % w2), (4, 4));
    }

    #[test]
    fn fold4_equals_candles_transposed_convolution() {
        let dev = Device::Cpu;
        let (c, h2, w2) = (3usize, 5usize, 6usize);
        let cols = Tensor::randn(0f32, 1.0, (c * 16, h2 * w2), &dev).unwrap();
        let ours = fold4(&cols, c, h2, w2).unwrap();
        // As a transposed convolution: input [1, P, h2, w2] one-hot per location, kernels = patches.
        let kernels = cols
            .reshape((c, 16, h2 * w2))
            .unwrap()
            .permute((2, 0, 1))
            .unwrap()
            .reshape((h2 * w2, c, 4, 4))
            .unwrap()
            .contiguous()
            .unwrap();
        let eye = Tensor::eye(h2 * w2, DType::F32, &dev)
            .unwrap()
            .reshape((1, h2 * w2, h2, w2))
            .unwrap();
        let want = eye
            .conv_transpose2d(&kernels, 1, 0, 2, 1)
            .unwrap()
            .squeeze(0)
            .unwrap();
        let diff = super::super::layers::max_abs_diff(&ours, &want);
        assert!(diff < 1e-4, "{diff}");
    }

    #[test]
    fn output_has_the_content_shape_and_hole_patches_get_no_attention() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 4, 16, 24), &dev).unwrap();
        let mut m = vec![0f32; 16 * 24];
        for y in 4..10 {
            for xx in 6..14 {
                m[y * 24 + xx] = 1.0;
            }
        }
        let mask = Tensor::from_vec(m, (1, 1, 16, 24), &dev)
            .unwrap()
            .repeat((2, 1, 1, 1))
            .unwrap();
        let y = contextual_attention(&x, &x, &mask).unwrap();
        assert_eq!(y.dims4().unwrap(), (2, 4, 16, 24));
        let (a, _, w2) =
            attention_matrix(&x.narrow(0, 0, 1).unwrap(), &mask.narrow(0, 0, 1).unwrap()).unwrap();
        let a: Vec<Vec<f32>> = a.to_vec2().unwrap();
        let hole_patch = 3 * w2 + 5; // down-sampled (3, 5) is inside the hole
        assert!(a.iter().all(|row| row[hole_patch] == 0.0));
        let total: f32 = a[0].iter().sum();
        assert!((total - 1.0).abs() < 1e-4);
    }
}
