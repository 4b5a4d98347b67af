//! The DeepFill v1 coarse-to-fine generator for disparity (DESIGN §5), built from a
//! `VarBuilder` in the style of candle-transformers.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::attention::contextual_attention;
use super::layers::{up2, Conv};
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
        })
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
        if self.sa {
            6
        } else {
            3
        }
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

    fn inputs(&self, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let ones = mask.ones_like()?;
        if self.cfg.sa {
            Tensor::cat(&[x, &ones, mask, &normals(x, NORMAL_GAIN)?], 1)
        } else {
            Tensor::cat(&[x, &ones, mask], 1)
        }
    }

    /// `x`: normalised disparity [B, 1, H, W] in [−1, 1] (hole values ignored); `mask`:
    /// [B, 1, H, W], 1 = unknown. Returns (coarse, refined), both [B, 1, H, W] in [−1, 1].
    pub fn forward(&self, x: &Tensor, mask: &Tensor) -> Result<(Tensor, Tensor)> {
        let known = (1.0 - mask)?;
        let xm = x.mul(&known)?;
        // Coarse network.
        let cv = &self.coarse.convs;
        let mut y = self.inputs(&xm, mask)?;
        for conv in &cv[..12] {
            y = conv.elu(&y)?;
        }
        y = cv[12].elu(&up2(&y)?)?;
        y = cv[13].elu(&y)?;
        y = cv[14].elu(&up2(&y)?)?;
        y = cv[15].elu(&y)?;
        let coarse = cv[16].forward(&y)?.clamp(-1f32, 1f32)?;

        // Refinement on the coarse result pasted into the hole.
        let xr = (coarse.mul(mask)? + &xm)?;
        let inp = self.inputs(&xr, mask)?;
        // Both branches open with a 5×5 convolution of the same input.
        let enc = &self.refine.attn_enc;
        let (mut hb, mut a) = Conv::elu_pair(&self.refine.hallu[0], &enc[0], &inp)?;
        for conv in &self.refine.hallu[1..] {
            hb = conv.elu(&hb)?;
        }
        for conv in &enc[1..enc.len() - 1] {
            a = conv.elu(&a)?;
        }
        a = enc[enc.len() - 1].forward(&a)?.relu()?;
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
        let mut a = contextual_attention(&a, &matching, &mask_f)?;
        for conv in &self.refine.attn_dec {
            a = conv.elu(&a)?;
        }
        let m = &self.refine.merge;
        let mut y = Tensor::cat(&[&hb, &a], 1)?;
        y = m[0].elu(&y)?;
        y = m[1].elu(&y)?;
        y = m[2].elu(&up2(&y)?)?;
        y = m[3].elu(&y)?;
        y = m[4].elu(&up2(&y)?)?;
        y = m[5].elu(&y)?;
        let fine = m[6].forward(&y)?.clamp(-1f32, 1f32)?;
        Ok((coarse, fine))
    }
}
