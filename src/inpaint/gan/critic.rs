//! WGAN critics: 5×5 stride-2 convolutions with leaky ReLU, then a linear score. The global
//! critic sees the whole completed image, the local one the box around the hole; with
//! surface discrimination both see disparity and its normals.

use candle_core::{Result, Tensor};
use candle_nn::{Linear, Module, VarBuilder};

use super::layers::Conv;
use super::normals::{normals, NORMAL_GAIN};

pub struct Critic {
    convs: Vec<Conv>,
    linear: Linear,
    surface: bool,
}

impl Critic {
    /// `size`: input side (a multiple of 16); `surface`: add the normals as input channels.
    pub fn new(vb: VarBuilder, width: usize, size: usize, surface: bool) -> Result<Self> {
        let cin = if surface { 4 } else { 1 };
        let chans = [cin, width, 2 * width, 4 * width, 4 * width];
        let convs = (0..4)
            .map(|i| Conv::new(vb.pp(format!("conv{i}")), chans[i], chans[i + 1], 5, 2, 1))
            .collect::<Result<Vec<_>>>()?;
        let side = size / 16;
        let linear = candle_nn::linear(4 * width * side * side, 1, vb.pp("linear"))?;
        Ok(Critic {
            convs,
            linear,
            surface,
        })
    }

    /// Scores [B] for images [B, 1, size, size].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = if self.surface {
            Tensor::cat(&[x, &normals(x, NORMAL_GAIN)?], 1)?
        } else {
            x.clone()
        };
        for c in &self.convs {
            y = candle_nn::ops::leaky_relu(&c.forward(&y)?, 0.2)?;
        }
        self.linear.forward(&y.flatten_from(1)?)?.squeeze(1)
    }
}
