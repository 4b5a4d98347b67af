//! Small building blocks shared by the generator and the critics.

use std::sync::OnceLock;

use candle_core::{CpuStorage, InplaceOp1, Layout, Result, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

/// A "same"-padded convolution (padding = dilation·(k − 1)/2), computed as im2col and one
/// matrix product. candle's CPU conv2d backward goes through a direct transposed convolution
/// that dominated training time; this form's backward is matrix products and col2im. Weights
/// have candle-nn's layout and names (`weight` [out, in, k, k], `bias`).
pub struct Conv {
    weight: Tensor,
    bias: Tensor,
    k: usize,
    stride: usize,
    dilation: usize,
    /// Inference only: the weights as a [k·k·in, out] matrix for channels-last products.
    last_weight: OnceLock<Tensor>,
}

pub use super::im2col::unfold;
use super::im2col::{patch_rows_nhwc, Geometry};

/// Memory order of the feature maps in one forward pass. Training runs channel planes
/// ([B, C, H, W]), whose ops all have backward passes. Inference runs channels last
/// ([B, H, W, C]): each pixel's patch is then contiguous, and the matrix kernel multiplies
/// pixels × patch by patch × channels 2–2.5× faster than channels × patch by patch × pixels
/// for the generator's 8- and 16-channel layers (18.6 against 7.5 GFLOP/s on one core at
/// 128×128), while channels-last im2col copies whole runs as planes do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Order {
    Planes,
    Last,
}

impl Order {
    /// Channels last when nothing needs gradients and the fused CPU kernels apply.
    pub fn for_inference(x: &Tensor, weights: &Conv) -> Order {
        if x.track_op()
            || weights.weight.track_op()
            || x.dtype() != candle_core::DType::F32
            || !x.device().is_cpu()
        {
            Order::Planes
        } else {
            Order::Last
        }
    }
    fn channel_axis(self) -> usize {
        match self {
            Order::Planes => 1,
            Order::Last => 3,
        }
    }
    /// Concatenation along the channel axis.
    pub fn cat(self, xs: &[&Tensor]) -> Result<Tensor> {
        Tensor::cat(xs, self.channel_axis())
    }
    /// A [B, C, H, W] tensor in this order.
    pub fn from_planes(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Order::Planes => Ok(x.clone()),
            Order::Last => x.permute((0, 2, 3, 1))?.contiguous(),
        }
    }
    /// A tensor of this order as [B, C, H, W], for the ops that exist only in that form.
    pub fn to_planes(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Order::Planes => Ok(x.clone()),
            Order::Last => x.permute((0, 3, 1, 2))?.contiguous(),
        }
    }
    /// Nearest-neighbour ×2 up-sampling.
    pub fn up2(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Order::Planes => up2(x),
            Order::Last => {
                let (b, h, w, c) = x.dims4()?;
                x.reshape((b, h, 1, w, 1, c))?
                    .broadcast_as((b, h, 2, w, 2, c))?
                    .contiguous()?
                    .reshape((b, 2 * h, 2 * w, c))
            }
        }
    }
}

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
            last_weight: OnceLock::new(),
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
    pub fn elu_pair(a: &Conv, b: &Conv, x: &Tensor, order: Order) -> Result<(Tensor, Tensor)> {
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
            last_weight: OnceLock::new(),
        };
        let y = both.apply(x, true, order)?;
        let ca = a.weight.dims()[0];
        let cb = b.weight.dims()[0];
        // Planes: contiguous already for a batch of one (no copy).
        let axis = order.channel_axis();
        Ok((
            y.narrow(axis, 0, ca)?.contiguous()?,
            y.narrow(axis, ca, cb)?.contiguous()?,
        ))
    }

    /// This convolution (then ELU when `elu`) of `x` in memory order `order`.
    pub fn apply(&self, x: &Tensor, elu: bool, order: Order) -> Result<Tensor> {
        match order {
            Order::Planes => self.conv(x, elu),
            Order::Last => self.conv_last(x, elu),
        }
    }

    /// Inference in channels-last order: [B, H, W, in] → [B, Ho, Wo, out].
    fn conv_last(&self, x: &Tensor, elu: bool) -> Result<Tensor> {
        let (_, h, w, cin) = x.dims4()?;
        let (cout, _, k, _) = self.weight.dims4()?;
        let wt = match self.last_weight.get() {
            Some(wt) => wt.clone(),
            None => {
                // [out, in, ky, kx] → [(ky, kx, in), out], the patch order of patch_rows_nhwc.
                let wt = self
                    .weight
                    .permute((2, 3, 1, 0))?
                    .contiguous()?
                    .reshape((k * k * cin, cout))?;
                let _ = self.last_weight.set(wt.clone());
                wt
            }
        };
        let geometry = Geometry {
            c: cin,
            h,
            w,
            k,
            stride: self.stride,
            dilation: self.dilation,
            pad: self.dilation * (k - 1) / 2,
        };
        x.contiguous()?.apply_op2(
            &wt,
            ConvLast {
                geometry,
                bias: self.bias.to_vec1()?,
                elu,
            },
        )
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

/// Patch-matrix floats per band of [`ConvLast`]: a band's patches stay in the core's L2 cache
/// between im2col and the product instead of going through memory (a 128×128 5×5 layer's
/// whole matrix is 9.8 MB).
const BAND_FLOATS: usize = 48 * 1024;

thread_local! {
    /// Each worker's patch buffer, reused across bands and layers.
    static PATCHES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Channels-last convolution for inference, fused: for each band of output rows, im2col of
/// the band, its product with the [k·k·in, out] weights (single-threaded gemm; bands run in
/// parallel), then bias and ELU. Input [B, H, W, in] → [B, Ho, Wo, out].
struct ConvLast {
    geometry: Geometry,
    bias: Vec<f32>,
    elu: bool,
}

impl candle_core::CustomOp2 for ConvLast {
    fn name(&self) -> &'static str {
        "conv-last"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, candle_core::Shape)> {
        let g = &self.geometry;
        let (CpuStorage::F32(x), Some((x0, x1)), CpuStorage::F32(wt), Some((w0, w1))) =
            (s1, l1.contiguous_offsets(), s2, l2.contiguous_offsets())
        else {
            candle_core::bail!("conv-last: needs contiguous f32 tensors");
        };
        let (b, h, w, c) = l1.shape().dims4()?;
        let (kk, cout) = l2.shape().dims2()?;
        if (h, w, c) != (g.h, g.w, g.c) || kk != g.k * g.k * c || cout != self.bias.len() {
            candle_core::bail!(
                "conv-last: input {:?}, weights {:?}, {} biases, {g:?}",
                l1.shape(),
                l2.shape(),
                self.bias.len()
            );
        }
        let (x, wt) = (&x[x0..x1], &wt[w0..w1]);
        let (ho, wo) = g.out_hw();
        let band = (BAND_FLOATS / (kk * wo)).clamp(1, ho);
        let mut out = vec![0f32; b * ho * wo * cout];
        for (xb, ob) in x
            .chunks_exact(h * w * c)
            .zip(out.chunks_exact_mut(ho * wo * cout))
        {
            ob.par_chunks_mut(band * wo * cout)
                .enumerate()
                .for_each(|(i, o)| {
                    let oys = i * band..((i + 1) * band).min(ho);
                    let m = oys.len() * wo;
                    PATCHES.with_borrow_mut(|patches| {
                        patches.clear();
                        patches.reserve(m * kk);
                        patch_rows_nhwc(g, xb, oys, &mut patches.spare_capacity_mut()[..m * kk]);
                        // SAFETY: patch_rows_nhwc wrote all m·kk elements.
                        unsafe { patches.set_len(m * kk) };
                        // SAFETY: `patches` is m×kk, `wt` kk×cout and `o` m×cout, all
                        // row-major and in bounds.
                        unsafe {
                            gemm::gemm(
                                m,
                                cout,
                                kk,
                                o.as_mut_ptr(),
                                1,
                                cout as isize,
                                false,
                                patches.as_ptr(),
                                1,
                                kk as isize,
                                wt.as_ptr(),
                                1,
                                cout as isize,
                                0.0,
                                1.0,
                                false,
                                false,
                                false,
                                gemm::Parallelism::None,
                            );
                        }
                    });
                    for px in o.chunks_exact_mut(cout) {
                        for (y, bias) in px.iter_mut().zip(&self.bias) {
                            *y += bias;
                        }
                    }
                    if self.elu {
                        elu_in_place(o);
                    }
                });
        }
        Ok((
            CpuStorage::F32(out),
            candle_core::Shape::from((b, ho, wo, cout)),
        ))
    }
}

/// `y[b, c, ·] += bias[c]`, then ELU (α = 1) when `elu`; the same arithmetic as candle's
/// `broadcast_add` + `elu`.
struct BiasElu {
    bias: Vec<f32>,
    plane: usize,
    elu: bool,
}

/// e^x for x ≤ 0, branch-free so that loops over it vectorise (libm's expf was a tenth of
/// inference): x = n·ln 2 + r with |r| ≤ ln 2 / 2, e^r by its degree-6 Taylor polynomial
/// (relative error below 3e-7 on [−87, 0]), 2^n from the exponent bits.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Adding 1.5·2^23 rounds to the nearest integer and leaves it in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    // Plain selects and integer bit arithmetic: `f32::max` (NaN-aware) and the saturating
    // `as i32` kept the loop scalar.
    let x = if x > -87.0 { x } else { -87.0 };
    let k = x * std::f32::consts::LOG2_E + ROUND;
    let n = k - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (1.0 / 2.0
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let n_int = k.to_bits().wrapping_sub(ROUND.to_bits());
    p * f32::from_bits(n_int.wrapping_add(127) << 23)
}

/// ELU (α = 1) in place.
fn elu_in_place(v: &mut [f32]) {
    for y in v {
        let t = *y;
        let neg = if t < 0.0 { t } else { 0.0 };
        let e = exp_nonpositive(neg) - 1.0;
        *y = if t < 0.0 { e } else { t };
    }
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
                for y in plane.iter_mut() {
                    *y += bias;
                }
                if self.elu {
                    elu_in_place(plane);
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

/// The weights of `vm` as plain tensors, as inference loads them (no autograd tracking).
#[cfg(test)]
pub(crate) fn frozen(vm: &candle_nn::VarMap, dev: &candle_core::Device) -> VarBuilder<'static> {
    let map = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_detached_tensor()))
        .collect();
    VarBuilder::from_tensors(map, candle_core::DType::F32, dev)
}

/// Largest absolute element-wise difference of two tensors of one shape.
#[cfg(test)]
pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn the_vectorised_exponential_matches_libm_on_the_non_positive_axis() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let (ours, want) = (exp_nonpositive(x) as f64, (x as f64).exp());
            worst = worst.max((ours - want).abs() / want);
        }
        assert!(worst < 3e-7, "relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1e4) >= 0.0 && exp_nonpositive(-1e4) < 1e-37);
    }

    #[test]
    fn channels_last_convolution_has_no_seams_between_its_bands() {
        // Wide enough that each image splits into many bands of output rows, with a partial
        // last band, in a batch of two.
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let x = Tensor::randn(0f32, 1.0, (2, 4, 61, 203), &dev).unwrap();
        for (i, &(k, s, d)) in [(5usize, 1usize, 1usize), (3, 2, 1), (3, 1, 4)]
            .iter()
            .enumerate()
        {
            let conv = Conv::new(vb.pp(format!("b{i}")), 4, 16, k, s, d).unwrap();
            let (ho, wo) = (61_usize.div_ceil(s), 203_usize.div_ceil(s));
            assert!(
                BAND_FLOATS / (4 * k * k * wo) < ho,
                "one band would cover the image"
            );
            let want = x
                .conv2d(&conv.weight, d * (k - 1) / 2, s, d, 1)
                .unwrap()
                .broadcast_add(&conv.bias.reshape((1, 16, 1, 1)).unwrap())
                .unwrap()
                .elu(1.0)
                .unwrap();
            let frozen = Conv::new(frozen(&vm, &dev).pp(format!("b{i}")), 4, 16, k, s, d).unwrap();
            let last = Order::Last;
            let got = last
                .to_planes(
                    &frozen
                        .apply(&last.from_planes(&x).unwrap(), true, last)
                        .unwrap(),
                )
                .unwrap();
            let diff = max_abs_diff(&got, &want);
            assert!(diff < 1e-4, "k {k} s {s} d {d}: {diff}");
        }
    }

    #[test]
    fn im2col_convolution_equals_candles_conv2d_in_training_inference_and_channels_last() {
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
            let last = Order::Last;
            let xl = last.from_planes(&x).unwrap();
            let in_last = |elu| last.to_planes(&inference.apply(&xl, elu, last).unwrap());
            let mut cases = Vec::new();
            for (conv, path) in [(&trained, "autograd"), (&inference, "fused")] {
                cases.push((path, conv.forward(&x).unwrap(), &want, "linear"));
                cases.push((path, conv.elu(&x).unwrap(), &want_elu, "elu"));
            }
            cases.push(("channels last", in_last(false).unwrap(), &want, "linear"));
            cases.push(("channels last", in_last(true).unwrap(), &want_elu, "elu"));
            for (path, ours, want, act) in cases {
                assert_eq!(ours.dims(), want.dims());
                let diff = max_abs_diff(&ours, want);
                assert!(diff < 1e-4, "{path} {act} k {k} s {s} d {d}: {diff}");
            }
        }
    }
}
