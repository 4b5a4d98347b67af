//! The DeepFill v1 coarse-to-fine generator for disparity (DESIGN §5), built from a
//! `VarBuilder` in the style of candle-transformers.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::attention::contextual_attention;
use super::layers::{Conv, Order};
use super::normals::{normals, NORMAL_GAIN};

/// Model configuration, stored in the weights file's metadata.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Config {
    /// Base width c (reference 32).
    pub width: usize,
    /// Surface attention: normals of the coarse result join the attention matching, and
    /// the generator sees the normals of its input.
    pub sa: bool,
    /// Surface discrimination: the critics see disparity and its normals.
    pub sd: bool,
    /// Vectorial loss during training (no effect on the network).
    pub vl: bool,
    /// Network input size (square, a multiple of 8).
    pub size: usize,
    /// Residual over a classical prior: both stages see the harmonic fill of the crop as an
    /// extra input channel and output prior + correction, so an untrained correction is
    /// harmonic fill and the network only learns where that is wrong. Absent (false) in
    /// weights written before the option existed.
    #[serde(default)]
    pub prior: bool,
    /// Each crop's disparity range is taken between the 1st and 99th percentiles of its
    /// context instead of its extremes, so that a matcher's few wild values do not squeeze the
    /// scene into a sliver of the network's range. Absent (false) in weights written before
    /// the option existed.
    #[serde(default)]
    pub robust_norm: bool,
}

impl Config {
    /// The paper's variants: `ca`, `ca-vl`, `sa-vl`, `full`.
    pub fn variant(name: &str, width: usize, size: usize) -> Option<Self> {
        let (sa, sd, vl) = match name {
            "ca" => (false, false, false),
            "ca-vl" => (false, false, true),
            "sa-vl" => (true, false, true),
            "full" => (true, true, true),
            _ => return None,
        };
        Some(Config {
            width,
            sa,
            sd,
            vl,
            size,
            prior: false,
            robust_norm: false,
        })
    }
    pub fn with_prior(self, prior: bool) -> Self {
        Config { prior, ..self }
    }
    /// Share of each crop's context values left out at either end of its range.
    pub fn norm_trim(&self) -> f32 {
        if self.robust_norm {
            0.01
        } else {
            0.0
        }
    }
    pub fn variant_name(&self) -> &'static str {
        match (self.sa, self.sd, self.vl) {
            (false, false, false) => "ca",
            (false, false, true) => "ca-vl",
            (true, false, true) => "sa-vl",
            (true, true, true) => "full",
            _ => "custom",
        }
    }
    fn input_channels(&self) -> usize {
        (if self.sa { 6 } else { 3 }) + self.prior as usize
    }
}

struct Coarse {
    convs: Vec<Conv>,
}

struct Refine {
    hallu: Vec<Conv>,
    attn_enc: Vec<Conv>,
    attn_dec: Vec<Conv>,
    merge: Vec<Conv>,
}

pub struct Generator {
    cfg: Config,
    coarse: Coarse,
    refine: Refine,
}

/// (in, out, kernel, stride, dilation) rows, in multiples of c.
fn build(vb: VarBuilder, rows: &[(usize, usize, usize, usize, usize)]) -> Result<Vec<Conv>> {
    rows.iter()
        .enumerate()
        .map(|(i, &(cin, cout, k, s, d))| Conv::new(vb.pp(format!("conv{i}")), cin, cout, k, s, d))
        .collect()
}

impl Generator {
    pub fn new(cfg: Config, vb: VarBuilder) -> Result<Self> {
        let c = cfg.width;
        let h = c / 2;
        let inp = cfg.input_channels();
        let coarse = build(
            vb.pp("coarse"),
            &[
                (inp, c, 5, 1, 1),
                (c, 2 * c, 3, 2, 1),
                (2 * c, 2 * c, 3, 1, 1),
                (2 * c, 4 * c, 3, 2, 1),
                (4 * c, 4 * c, 3, 1, 1),
                (4 * c, 4 * c, 3, 1, 1),
                (4 * c, 4 * c, 3, 1, 2),
                (4 * c, 4 * c, 3, 1, 4),
                (4 * c, 4 * c, 3, 1, 8),
                (4 * c, 4 * c, 3, 1, 16),
                (4 * c, 4 * c, 3, 1, 1),
                (4 * c, 4 * c, 3, 1, 1),
                (4 * c, 2 * c, 3, 1, 1), // after up
                (2 * c, 2 * c, 3, 1, 1),
                (2 * c, c, 3, 1, 1), // after up
                (c, h, 3, 1, 1),
                (h, 1, 3, 1, 1),
            ],
        )?;
        let r = vb.pp("refine");
        let hallu = build(
            r.pp("hallu"),
            &[
                (inp, c, 5, 1, 1),
                (c, c, 3, 2, 1),
                (c, 2 * c, 3, 1, 1),
                (2 * c, 2 * c, 3, 2, 1),
                (2 * c, 4 * c, 3, 1, 1),
                (4 * c, 4 * c, 3, 1, 1),
                (4 * c, 4 * c, 3, 1, 2),
                (4 * c, 4 * c, 3, 1, 4),
                (4 * c, 4 * c, 3, 1, 8),
                (4 * c, 4 * c, 3, 1, 16),
            ],
        )?;
        let attn_enc = build(
            r.pp("attn_enc"),
            &[
                (inp, c, 5, 1, 1),
                (c, c, 3, 2, 1),
                (c, 2 * c, 3, 1, 1),
                (2 * c, 4 * c, 3, 2, 1),
                (4 * c, 4 * c, 3, 1, 1),
                (4 * c, 4 * c, 3, 1, 1),
            ],
        )?;
        let attn_dec = build(
            r.pp("attn_dec"),
            &[(4 * c, 4 * c, 3, 1, 1), (4 * c, 4 * c, 3, 1, 1)],
        )?;
        let merge = build(
            r.pp("merge"),
            &[
                (8 * c, 4 * c, 3, 1, 1),
                (4 * c, 4 * c, 3, 1, 1),
                (4 * c, 2 * c, 3, 1, 1), // after up
                (2 * c, 2 * c, 3, 1, 1),
                (2 * c, c, 3, 1, 1), // after up
                (c, h, 3, 1, 1),
                (h, 1, 3, 1, 1),
            ],
        )?;
        Ok(Generator {
            cfg,
            coarse: Coarse { convs: coarse },
            refine: Refine {
                hallu,
                attn_enc,
                attn_dec,
                merge,
            },
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    fn inputs(&self, x: &Tensor, mask: &Tensor, prior: Option<&Tensor>) -> Result<Tensor> {
        let ones = mask.ones_like()?;
        let mut planes = vec![x.clone(), ones, mask.clone()];
        if self.cfg.sa {
            planes.push(normals(x, NORMAL_GAIN)?);
        }
        planes.extend(prior.cloned());
        Tensor::cat(&planes, 1)
    }

    /// The two output convolutions, which a residual model starts at zero so that its first
    /// output is the prior.
    pub fn output_weight_names() -> [&'static str; 4] {
        [
            "coarse.conv16.weight",
            "coarse.conv16.bias",
            "refine.merge.conv6.weight",
            "refine.merge.conv6.bias",
        ]
    }

    /// `x`: normalised disparity [B, 1, H, W] in [−1, 1] (hole values ignored); `mask`:
    /// [B, 1, H, W], 1 = unknown; `prior`: the crop's harmonic fill, normalised like `x`
    /// (required by, and only by, a [`Config::prior`] model). Returns (coarse, refined),
    /// both [B, 1, H, W] in [−1, 1].
    ///
    /// The feature maps run channels last at inference and in channel planes when training
    /// (see [`Order`]); inputs, outputs and the attention's matching are planes either way.
    pub fn forward(
        &self,
        x: &Tensor,
        mask: &Tensor,
        prior: Option<&Tensor>,
    ) -> Result<(Tensor, Tensor)> {
        if self.cfg.prior != prior.is_some() {
            candle_core::bail!(
                "the model {} a prior and was {} one",
                if self.cfg.prior { "needs" } else { "takes no" },
                if prior.is_some() {
                    "given"
                } else {
                    "not given"
                }
            );
        }
        let cv = &self.coarse.convs;
        let o = Order::for_inference(x, &cv[0]);
        let known = (1.0 - mask)?;
        let xm = x.mul(&known)?;
        // Coarse network.
        let mut y = o.from_planes(&self.inputs(&xm, mask, prior)?)?;
        for conv in &cv[..12] {
            y = conv.apply(&y, true, o)?;
        }
        let coarse = upsampling_head(&cv[12..17], y, o, prior)?;

        // Refinement on the coarse result pasted into the hole.
        let xr = (coarse.mul(mask)? + &xm)?;
        let inp = o.from_planes(&self.inputs(&xr, mask, prior)?)?;
        // Both branches open with a 5×5 convolution of the same input.
        let enc = &self.refine.attn_enc;
        let (mut hb, mut a) = Conv::elu_pair(&self.refine.hallu[0], &enc[0], &inp, o)?;
        for conv in &self.refine.hallu[1..] {
            hb = conv.apply(&hb, true, o)?;
        }
        for conv in &enc[1..enc.len() - 1] {
            a = conv.apply(&a, true, o)?;
        }
        let a = o
            .to_planes(&enc[enc.len() - 1].apply(&a, false, o)?)?
            .relu()?;
        let (_, _, fh, fw) = a.dims4()?;
        let (_, _, h, _) = mask.dims4()?;
        let step = h / fh;
        // Mask and (surface attention) normals at the feature resolution.
        let mask_f = mask.max_pool2d(step)?;
        let matching = if self.cfg.sa {
            let n = normals(&xr, NORMAL_GAIN)?.avg_pool2d(step)?;
            Tensor::cat(&[&a, &n], 1)?
        } else {
            a.clone()
        };
        debug_assert_eq!(mask_f.dims4()?.2, fh);
        debug_assert_eq!(mask_f.dims4()?.3, fw);
        let mut a = o.from_planes(&contextual_attention(&a, &matching, &mask_f)?)?;
        for conv in &self.refine.attn_dec {
            a = conv.apply(&a, true, o)?;
        }
        let m = &self.refine.merge;
        let mut y = o.cat(&[&hb, &a])?;
        y = m[0].apply(&y, true, o)?;
        y = m[1].apply(&y, true, o)?;
        let fine = upsampling_head(&m[2..7], y, o, prior)?;
        Ok((coarse, fine))
    }
}

/// The tail both networks end with, from ¼ resolution: (×2, conv, conv) twice, then the
/// linear output convolution (added to the prior, if any), clamped to [−1, 1] and returned as
/// planes [B, 1, H, W].
fn upsampling_head(
    convs: &[Conv],
    mut y: Tensor,
    o: Order,
    prior: Option<&Tensor>,
) -> Result<Tensor> {
    let [up1, c1, up2, c2, out] = convs else {
        candle_core::bail!("upsampling head: {} convolutions, not 5", convs.len());
    };
    y = up1.apply(&o.up2(&y)?, true, o)?;
    y = c1.apply(&y, true, o)?;
    y = up2.apply(&o.up2(&y)?, true, o)?;
    y = c2.apply(&y, true, o)?;
    let y = o.to_planes(&out.apply(&y, false, o)?)?;
    match prior {
        Some(p) => (y + p)?.clamp(-1f32, 1f32),
        None => y.clamp(-1f32, 1f32),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn inference_in_channels_last_order_equals_the_training_forward() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let cfg = Config::variant("full", 4, 32).unwrap();
        let trained = Generator::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
        let frozen = Generator::new(cfg, super::super::layers::frozen(&vm, &dev)).unwrap();
        let x = Tensor::randn(0f32, 0.5, (2, 1, 32, 32), &dev).unwrap();
        let mut m = vec![0f32; 2 * 32 * 32];
        for y in 8..20 {
            for xx in 10..24 {
                m[y * 32 + xx] = 1.0;
                m[32 * 32 + (y + 4) * 32 + xx - 6] = 1.0;
            }
        }
        let mask = Tensor::from_vec(m, (2, 1, 32, 32), &dev).unwrap();
        assert_eq!(
            Order::for_inference(&x, &trained.coarse.convs[0]),
            Order::Planes
        );
        assert_eq!(
            Order::for_inference(&x, &frozen.coarse.convs[0]),
            Order::Last
        );
        let (c0, f0) = trained.forward(&x, &mask, None).unwrap();
        let (c1, f1) = frozen.forward(&x, &mask, None).unwrap();
        for (a, b, what) in [(&c0, &c1, "coarse"), (&f0, &f1, "refined")] {
            assert_eq!(a.dims(), b.dims());
            let diff = super::super::layers::max_abs_diff(a, b);
            assert!(diff < 1e-4, "{what}: {diff}");
        }
    }
}
