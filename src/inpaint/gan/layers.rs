//! Small building blocks shared by the generator and the critics.

use candle_core::{CpuStorage, InplaceOp1, Layout, Result, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

/// A "same"-padded convolution (padding = dilation·(k − 1)/2), computed as im2col and one
/// matrix product. candle's CPU conv2d backward goes through a direct transposed convolution
/// that dominated training time; this form's backward is matrix products and col2im. Weights have candle-nn's layout and names (`weight` [out, in, k, k],
/// `bias`).
pub struct Conv {
    weight: Tensor,
    bias: Tensor,
    k: usize,
    stride: usize,
    dilation: usize,
}

pub use super::im2col::unfold;

impl Conv {
    pub fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        dilation: usize,
    ) -> Result<Self> {
        // candle-nn's initialisation (Kaiming-uniform-like bounds).
        let bound = 1.0 / ((cin * k * k) as f64).sqrt();
        let weight = vb.get_with_hints(
            (cout, cin, k, k),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let bias = vb.get_with_hints(
            cout,
            "bias",
            candle_nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        Ok(Conv {
            weight,
            bias,
            k,
            stride,
            dilation,
        })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv(x, false)
    }
    /// Convolution followed by ELU, the generator's activation.
    pub fn elu(&self, x: &Tensor) -> Result<Tensor> {
        self.conv(x, true)
    }

    /// Two convolutions of the same input and geometry as one product (stacked weights): the
    /// input is unfolded once, and the taller weight matrix fills the matrix kernel's rows.
    /// Returns (ELU(a ∗ x), ELU(b ∗ x)).
    pub fn elu_pair(a: &Conv, b: &Conv, x: &Tensor) -> Result<(Tensor, Tensor)> {
        if (a.k, a.stride, a.dilation) != (b.k, b.stride, b.dilation)
            || a.weight.dims()[1..] != b.weight.dims()[1..]
        {
            candle_core::bail!("elu_pair: the two convolutions differ in geometry");
        }
        let both = Conv {
            weight: Tensor::cat(&[&a.weight, &b.weight], 0)?,
            bias: Tensor::cat(&[&a.bias, &b.bias], 0)?,
            k: a.k,
            stride: a.stride,
            dilation: a.dilation,
        };
        let y = both.conv(x, true)?;
        let ca = a.weight.dims()[0];
        let cb = b.weight.dims()[0];
        // Contiguous already for a batch of one (no copy); batches of several are copied.
        Ok((
            y.narrow(1, 0, ca)?.contiguous()?,
            y.narrow(1, ca, cb)?.contiguous()?,
        ))
    }

    fn conv(&self, x: &Tensor, elu: bool) -> Result<Tensor> {
        let (b, _, h, w) = x.dims4()?;
        let (cout, cin, k, _) = self.weight.dims4()?;
        let pad = self.dilation * (k - 1) / 2;
        let cols = unfold(x, self.k, self.stride, self.dilation, pad)?;
        let (ho, wo) = (
            (h + 2 * pad - self.dilation * (k - 1) - 1) / self.stride + 1,
            (w + 2 * pad - self.dilation * (k - 1) - 1) / self.stride + 1,
        );
        let wm = self.weight.reshape((1, cout, cin * k * k))?;
        let y = wm.broadcast_matmul(&cols)?.reshape((b, cout, ho, wo))?;
        if y.track_op() || y.dtype() != candle_core::DType::F32 || !y.device().is_cpu() {
            // Training (or another backend): ops the autograd graph can differentiate.
            let y = y.broadcast_add(&self.bias.reshape((1, cout, 1, 1))?)?;
            return if elu { y.elu(1.0) } else { Ok(y) };
        }
        // Inference: bias and activation in one pass over the product, in place, instead of
        // two more tensors.
        y.inplace_op1(&BiasElu {
            bias: self.bias.to_vec1()?,
            plane: ho * wo,
            elu,
        })?;
        Ok(y)
    }
}

/// `y[b, c, ·] += bias[c]`, then ELU (α = 1) when `elu`; the same arithmetic as candle's
/// `broadcast_add` + `elu`.
struct BiasElu {
    bias: Vec<f32>,
    plane: usize,
    elu: bool,
}

impl InplaceOp1 for BiasElu {
    fn name(&self) -> &'static str {
        "bias-elu"
    }
    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> Result<()> {
        let (CpuStorage::F32(v), Some((a, e))) = (s, l.contiguous_offsets()) else {
            candle_core::bail!("bias-elu: needs a contiguous f32 tensor");
        };
        let cout = self.bias.len();
        v[a..e]
            .par_chunks_mut(self.plane)
            .enumerate()
            .for_each(|(i, plane)| {
                let bias = self.bias[i % cout];
                for y in plane {
                    let t = *y + bias;
                    *y = if self.elu && t < 0.0 {
                        t.exp() - 1.0
                    } else {
                        t
                    };
                }
            });
        Ok(())
    }
}

/// Nearest-neighbour ×2 up-sampling (has a backward pass in candle, unlike bilinear).
pub fn up2(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    x.upsample_nearest2d(h * 2, w * 2)
}

/// ×2 down-sampling by taking the top-left pixel of each 2×2 block (reshape-based, so it is
/// differentiable; candle's down-sampling interpolate has no backward).
pub fn down2(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h / 2, 2, w / 2, 2))?
        .narrow(3, 0, 1)?
        .narrow(5, 0, 1)?
        .reshape((b, c, h / 2, w / 2))
}

/// ×2 down-sampling by the maximum of each 2×2 block (for masks: any hole pixel counts).
pub fn down2_max(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h / 2, 2, w / 2, 2))?.max(5)?.max(3)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// The same weights as plain tensors, as inference loads them (no autograd tracking).
    fn frozen(vm: &candle_nn::VarMap, dev: &Device) -> VarBuilder<'static> {
        let map = vm
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_detached_tensor()))
            .collect();
        VarBuilder::from_tensors(map, DType::F32, dev)
    }

    #[test]
    fn im2col_convolution_equals_candles_conv2d_in_training_and_inference() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let x = Tensor::randn(0f32, 1.0, (2, 3, 16, 24), &dev).unwrap();
        let geometries = [
            (3usize, 1usize, 1usize),
            (3, 2, 1),
            (5, 2, 1),
            (3, 1, 4),
            (5, 1, 1),
        ];
        for (i, &(k, s, d)) in geometries.iter().enumerate() {
            Conv::new(vb.pp(format!("c{i}")), 3, 4, k, s, d).unwrap();
        }
        let fb = frozen(&vm, &dev);
        for (i, &(k, s, d)) in geometries.iter().enumerate() {
            let trained = Conv::new(vb.pp(format!("c{i}")), 3, 4, k, s, d).unwrap();
            let inference = Conv::new(fb.pp(format!("c{i}")), 3, 4, k, s, d).unwrap();
            let want = x
                .conv2d(&trained.weight, d * (k - 1) / 2, s, d, 1)
                .unwrap()
                .broadcast_add(&trained.bias.reshape((1, 4, 1, 1)).unwrap())
                .unwrap();
            let want_elu = want.elu(1.0).unwrap();
            for (conv, path) in [(&trained, "autograd"), (&inference, "fused")] {
                for (ours, want, act) in [
                    (conv.forward(&x).unwrap(), &want, "linear"),
                    (conv.elu(&x).unwrap(), &want_elu, "elu"),
                ] {
                    assert_eq!(ours.dims(), want.dims());
                    let diff = (ours - want)
                        .unwrap()
                        .abs()
                        .unwrap()
                        .max_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap();
                    assert!(diff < 1e-4, "{path} {act} k {k} s {s} d {d}: {diff}");
                }
            }
        }
    }
}
