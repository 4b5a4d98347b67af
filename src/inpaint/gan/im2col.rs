//! im2col (`Unfold`) and col2im (`Fold`) as candle custom ops, each the other's adjoint, so
//! their backward passes are each other and second-order gradients (the gradient penalty)
//! work. Written as plain loops: one allocation per call, cache-friendly, parallel over
//! (batch, channel). Convolutions become one matrix product on top (see `layers::Conv`).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Geometry {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub k: usize,
    pub stride: usize,
    pub dilation: usize,
    pub pad: usize,
}

impl Geometry {
    pub fn out_hw(&self) -> (usize, usize) {
        let span = self.dilation * (self.k - 1) + 1;
        (
            (self.h + 2 * self.pad - span) / self.stride + 1,
            (self.w + 2 * self.pad - span) / self.stride + 1,
        )
    }
    /// Visits every output row (tap-major: row = t·Ho + oy) of one channel block, with its run of
    /// in-bounds taps as (first output column, first image index, length), or `None` when no
    /// tap of the row lies inside the image.
    #[inline]
    fn for_each_row(&self, mut f: impl FnMut(usize, Option<(usize, usize, usize)>)) {
        let (ho, wo) = self.out_hw();
        let (s, pad) = (self.stride, self.pad);
        for t in 0..self.k * self.k {
            let (ky, kx) = (t / self.k, t % self.k);
            let shift = kx * self.dilation;
            let lo = pad.saturating_sub(shift).div_ceil(s);
            let hi = ((self.w + pad).saturating_sub(shift)).div_ceil(s).min(wo);
            for oy in 0..ho {
                let iy = (oy * s + ky * self.dilation) as isize - pad as isize;
                let run = (lo < hi && iy >= 0 && iy < self.h as isize)
                    .then(|| (lo, iy as usize * self.w + lo * s + shift - pad, hi - lo));
                f(t * ho + oy, run);
            }
        }
    }

    /// Visits every run of in-bounds taps along an output row as (first column index within
    /// a channel block, first image index within a channel plane, run length); consecutive
    /// taps of a run are 1 column and `stride` image pixels apart. Runs rather than single
    /// taps let stride-1 layers copy whole rows.
    #[inline]
    fn for_each_run(&self, mut f: impl FnMut(usize, usize, usize)) {
        let wo = self.out_hw().1;
        self.for_each_row(|row, run| {
            if let Some((lo, pix, n)) = run {
                f(row * wo + lo, pix, n);
            }
        });
    }
}

fn contiguous<'a, T: WithDType>(s: &'a [T], l: &Layout) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s[a..b]),
        None => candle_core::bail!("im2col: input must be contiguous"),
    }
}

/// [B, C, H, W] → [B, C·k·k, Ho·Wo].
pub struct Unfold(pub Geometry);
/// [B, C·k·k, Ho·Wo] → [B, C, H, W], summing overlapping taps.
pub struct Fold(pub Geometry);

fn unfold_impl<T: WithDType + Send + Sync>(g: &Geometry, x: &[T], b: usize) -> Vec<T> {
    let (ho, wo) = g.out_hw();
    let block = g.k * g.k * ho * wo;
    let plane = g.h * g.w;
    let len = b * g.c * block;
    // Every element is written exactly once below (each output row is zeros, an in-bounds run,
    // zeros), so the buffer need not be zeroed first: that memset was a tenth of inference.
    let mut out: Vec<T> = Vec::with_capacity(len);
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(block)
        .zip(x.par_chunks(plane))
        .for_each(|(o, xi)| {
            g.for_each_row(|row, run| {
                let o = &mut o[row * wo..(row + 1) * wo];
                let Some((lo, pix, n)) = run else {
                    o.fill(std::mem::MaybeUninit::new(T::zero()));
                    return;
                };
                o[..lo].fill(std::mem::MaybeUninit::new(T::zero()));
                o[lo + n..].fill(std::mem::MaybeUninit::new(T::zero()));
                let o = &mut o[lo..lo + n];
                if g.stride == 1 {
                    for (v, &src) in o.iter_mut().zip(&xi[pix..pix + n]) {
                        v.write(src);
                    }
                } else {
                    for (j, v) in o.iter_mut().enumerate() {
                        v.write(xi[pix + j * g.stride]);
                    }
                }
            })
        });
    // SAFETY: the loop above initialised all `len` elements: `for_each_row` visits every one
    // of the k·k·Ho rows of each (batch, channel) block, and each row is written in full.
    unsafe { out.set_len(len) };
    out
}

/// Channels-last im2col for inference, the patch rows of output rows `oys` of one image `xb`
/// ([H, W, C]) into `o` ((oys.len() · Wo) × k·k·C): row `oy·Wo + ox` holds that output pixel's
/// patch in (ky, kx, channel) order. In this order a patch row is one contiguous run of the
/// input (k·C values at dilation 1, else C per tap), and the product with the weights has the
/// pixels as its long, contiguous side.
pub fn patch_rows_nhwc(
    g: &Geometry,
    xb: &[f32],
    oys: std::ops::Range<usize>,
    o: &mut [std::mem::MaybeUninit<f32>],
) {
    let wo = g.out_hw().1;
    let (c, k, s, d) = (g.c, g.k, g.stride, g.dilation);
    let pad = g.pad as isize;
    let patch = k * k * c;
    let line = g.w * c;
    let zero = std::mem::MaybeUninit::new(0.0);
    for (oy, o) in oys.zip(o.chunks_exact_mut(wo * patch)) {
        for (ox, o) in o.chunks_exact_mut(patch).enumerate() {
            let x0 = (ox * s) as isize - pad;
            let whole = d == 1 && x0 >= 0 && x0 as usize + k <= g.w;
            for (ky, o) in o.chunks_exact_mut(k * c).enumerate() {
                let iy = (oy * s + ky * d) as isize - pad;
                if iy < 0 || iy >= g.h as isize {
                    o.fill(zero);
                    continue;
                }
                let row = &xb[iy as usize * line..][..line];
                if whole {
                    o.write_copy_of_slice(&row[x0 as usize * c..][..k * c]);
                    continue;
                }
                for (kx, o) in o.chunks_exact_mut(c).enumerate() {
                    let ix = x0 + (kx * d) as isize;
                    if ix >= 0 && (ix as usize) < g.w {
                        o.write_copy_of_slice(&row[ix as usize * c..][..c]);
                    } else {
                        o.fill(zero);
                    }
                }
            }
        }
    }
}

fn fold_impl<T: WithDType + Send + Sync>(g: &Geometry, cols: &[T], b: usize) -> Vec<T> {
    let (ho, wo) = g.out_hw();
    let block = g.k * g.k * ho * wo;
    let plane = g.h * g.w;
    let mut out = vec![T::zero(); b * g.c * plane];
    out.par_chunks_mut(plane)
        .zip(cols.par_chunks(block))
        .for_each(|(o, ci)| {
            g.for_each_run(|col, pix, n| {
                let c = &ci[col..col + n];
                if g.stride == 1 {
                    for (v, c) in o[pix..pix + n].iter_mut().zip(c) {
                        *v += *c;
                    }
                } else {
                    for (j, c) in c.iter().enumerate() {
                        o[pix + j * g.stride] += *c;
                    }
                }
            })
        });
    out
}

impl CustomOp1 for Unfold {
    fn name(&self) -> &'static str {
        "unfold"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = &self.0;
        let (b, c, h, w) = l.shape().dims4()?;
        if (c, h, w) != (g.c, g.h, g.w) {
            candle_core::bail!("unfold: input {:?} does not match {g:?}", l.shape());
        }
        let (ho, wo) = g.out_hw();
        let shape = Shape::from((b, c * g.k * g.k, ho * wo));
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(unfold_impl(g, contiguous(v, l)?, b)),
            CpuStorage::F64(v) => CpuStorage::F64(unfold_impl(g, contiguous(v, l)?, b)),
            _ => candle_core::bail!("unfold: only f32 and f64"),
        };
        Ok((out, shape))
    }
    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Fold(self.0))?))
    }
}

impl CustomOp1 for Fold {
    fn name(&self) -> &'static str {
        "fold"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = &self.0;
        let (b, ck, p) = l.shape().dims3()?;
        let (ho, wo) = g.out_hw();
        if ck != g.c * g.k * g.k || p != ho * wo {
            candle_core::bail!("fold: input {:?} does not match {g:?}", l.shape());
        }
        let shape = Shape::from((b, g.c, g.h, g.w));
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(fold_impl(g, contiguous(v, l)?, b)),
            CpuStorage::F64(v) => CpuStorage::F64(fold_impl(g, contiguous(v, l)?, b)),
            _ => candle_core::bail!("fold: only f32 and f64"),
        };
        Ok((out, shape))
    }
    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Unfold(self.0))?))
    }
}

/// im2col: [B, C, H, W] → [B, C·k·k, Ho·Wo], per channel tap-major. On the CPU a custom op;
/// on other devices (the `cuda` feature) a convolution with one-hot kernels, which the backend
/// and its autograd provide.
pub fn unfold(x: &Tensor, k: usize, stride: usize, dilation: usize, pad: usize) -> Result<Tensor> {
    if !x.device().is_cpu() {
        return unfold_by_convolution(x, k, stride, dilation, pad);
    }
    let (_, c, h, w) = x.dims4()?;
    x.contiguous()?.apply_op1(Unfold(Geometry {
        c,
        h,
        w,
        k,
        stride,
        dilation,
        pad,
    }))
}

/// col2im back to a `c`×`h`×`w` image (a transposed convolution's scatter).
#[allow(
    clippy::too_many_arguments,
    reason = "the convolution's geometry, as in unfold"
)]
pub fn fold(
    cols: &Tensor,
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    dilation: usize,
    pad: usize,
) -> Result<Tensor> {
    let g = Geometry {
        c,
        h,
        w,
        k,
        stride,
        dilation,
        pad,
    };
    if !cols.device().is_cpu() {
        return fold_by_convolution(cols, &g);
    }
    cols.contiguous()?.apply_op1(Fold(g))
}

/// k·k one-hot kernels [k·k, 1, k, k]: kernel t picks tap t.
fn one_hot_kernels(k: usize, like: &Tensor) -> Result<Tensor> {
    let mut v = vec![0f32; k * k * k * k];
    for t in 0..k * k {
        v[t * k * k + t] = 1.0;
    }
    Tensor::from_vec(v, (k * k, 1, k, k), like.device())?.to_dtype(like.dtype())
}

/// [`unfold`] from backend convolutions.
fn unfold_by_convolution(
    x: &Tensor,
    k: usize,
    stride: usize,
    dilation: usize,
    pad: usize,
) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let y = x.contiguous()?.reshape((b * c, 1, h, w))?.conv2d(
        &one_hot_kernels(k, x)?,
        pad,
        stride,
        dilation,
        1,
    )?;
    let (_, _, ho, wo) = y.dims4()?;
    y.reshape((b, c * k * k, ho * wo))
}

/// [`fold`] from backend transposed convolutions (the adjoint of [`unfold_by_convolution`]).
fn fold_by_convolution(cols: &Tensor, g: &Geometry) -> Result<Tensor> {
    let Geometry {
        c,
        h,
        w,
        k,
        stride,
        dilation,
        pad,
    } = *g;
    let (ho, wo) = g.out_hw();
    let b = cols.dims3()?.0;
    let y = cols
        .contiguous()?
        .reshape((b * c, k * k, ho, wo))?
        .conv_transpose2d(&one_hot_kernels(k, cols)?, pad, 0, stride, dilation)?;
    // Rows and columns past the last tap's reach receive nothing.
    let (_, _, yh, yw) = y.dims4()?;
    let y = y
        .narrow(2, 0, yh.min(h))?
        .narrow(3, 0, yw.min(w))?
        .pad_with_zeros(2, 0, h.saturating_sub(yh))?
        .pad_with_zeros(3, 0, w.saturating_sub(yw))?;
    y.reshape((b, c, h, w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn the_backend_convolution_forms_equal_the_cpu_ops() {
        // What a GPU build runs instead of the custom ops, checked here on the CPU.
        let dev = Device::Cpu;
        for (c, h, w, k, s, d, p) in [
            (3, 9, 7, 3, 1, 1, 1),
            (2, 12, 10, 4, 2, 1, 1),
            (2, 11, 13, 3, 2, 1, 1),
            (1, 16, 16, 3, 1, 4, 4),
            (2, 10, 8, 5, 1, 1, 2),
        ] {
            let x = Tensor::randn(0f32, 1.0, (2, c, h, w), &dev).unwrap();
            let a = unfold(&x, k, s, d, p).unwrap();
            let b = unfold_by_convolution(&x, k, s, d, p).unwrap();
            assert_eq!(a.dims(), b.dims());
            let diff = (a - &b).unwrap().abs().unwrap().max_all().unwrap();
            assert!(
                diff.to_scalar::<f32>().unwrap() < 1e-5,
                "unfold {c} {h} {w} {k} {s} {d} {p}"
            );
            let cols = Tensor::randn(0f32, 1.0, b.dims(), &dev).unwrap();
            let f1 = fold(&cols, c, h, w, k, s, d, p).unwrap();
            let g = Geometry {
                c,
                h,
                w,
                k,
                stride: s,
                dilation: d,
                pad: p,
            };
            let f2 = fold_by_convolution(&cols, &g).unwrap();
            assert_eq!(f1.dims(), f2.dims());
            let diff = (f1 - f2).unwrap().abs().unwrap().max_all().unwrap();
            assert!(
                diff.to_scalar::<f32>().unwrap() < 1e-4,
                "fold {c} {h} {w} {k} {s} {d} {p}"
            );
        }
    }

    #[test]
    fn fold_is_the_adjoint_of_unfold() {
        // <unfold(x), y> = <x, fold(y)> for random x, y.
        let dev = Device::Cpu;
        for (k, stride, dilation, pad) in [(3, 2, 1, 1), (3, 1, 1, 1), (3, 1, 4, 4), (5, 2, 1, 2)] {
            let g = Geometry {
                c: 3,
                h: 9,
                w: 11,
                k,
                stride,
                dilation,
                pad,
            };
            let x = Tensor::randn(0f64, 1.0, (2, 3, 9, 11), &dev).unwrap();
            let ux = x.apply_op1(Unfold(g)).unwrap();
            let y = Tensor::randn(0f64, 1.0, ux.shape(), &dev).unwrap();
            let lhs = (ux * &y)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap();
            let rhs = (x * y.apply_op1(Fold(g)).unwrap())
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap();
            assert!(
                (lhs - rhs).abs() < 1e-9 * lhs.abs().max(1.0),
                "{g:?}: {lhs} vs {rhs}"
            );
        }
    }

    #[test]
    fn second_order_gradients_flow_through_unfold() {
        // f(x) = Σ unfold(x)² ⇒ ∇f = 2·fold(unfold(x)); ‖∇f‖² is differentiable in x.
        assert!(
            crate::inpaint::gan::train::second_order_gradients(),
            "run through cargo (.cargo/config.toml sets the mode)"
        );
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (1, 2, 6, 6), &dev).unwrap()).unwrap();
        let f = unfold(x.as_tensor(), 3, 1, 1, 1)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap();
        let g = f.backward().unwrap().get(x.as_tensor()).unwrap().clone();
        let gg = g.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        assert!(gg.get(x.as_tensor()).is_some());
    }
}
