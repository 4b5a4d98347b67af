//! `depthfill train`: WGAN-GP training of the generator against global and local critics,
//! with the spatially discounted L1, the vectorial loss and checkpoints that resume exactly.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::adam::Adam;
use super::critic::Critic;
use super::data::{crop_prior, resize_mask, resize_valid, Normaliser};
use super::model::{Config, Generator};
use super::normals::{normals, NORMAL_GAIN};
use super::save_weights;
use crate::disparity::{self, Disparity, Mask, PngScale};
use crate::error::{Error, Result};
use crate::inpaint::Inpainter;
use crate::synth::{Sequence, Split, SynthConfig, SynthInput};

/// Where training examples come from.
#[derive(Clone, Debug)]
pub enum Source {
    /// Rendered on the fly from `scenes` synth scenes of the given split.
    Synth {
        scenes: usize,
        width: usize,
        height: usize,
        split: Split,
        /// Where the input disparity comes from (drawn artefacts or our matcher), taken in
        /// turn scene by scene.
        inputs: Vec<SynthInput>,
    },
    /// A folder: a synth dataset split (`disparity/`, `ground_truth/`, `mask/`), a folder of
    /// Cityscapes 16-bit disparity PNGs, or Middlebury PFMs (random holes on real data).
    Folder(PathBuf),
    /// A user's own logs, self-supervised (see [`crate::selfsup`]): random holes over the
    /// measured pixels outside obstacles, the measurement as the target. With `holdout` k > 0,
    /// every k-th frame is kept out of training and is the validation set.
    Logs { paths: Vec<PathBuf>, holdout: u64 },
}

/// Most frames taken from one log: memory is bounded whatever the log's length.
pub const FRAMES_PER_LOG: usize = 120;

#[derive(Clone, Debug)]
pub struct TrainConfig {
    pub model: Config,
    pub source: Source,
    pub out_dir: PathBuf,
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    pub checkpoint_every: usize,
    pub l1_weight: f64,
    pub gan_weight: f64,
    pub vl_weight: f64,
    pub gp_weight: f64,
    pub discount_gamma: f32,
    pub resume: bool,
    /// Mirror half of the training examples left to right. A mirrored disparity map is the
    /// disparity of the mirrored scene, so this is free data. (Tried on urban-v1 from step
    /// 8800: it did not change the fills' horizontal slope, which is not a left-right
    /// preference, and the val surface measures got worse; see models/README.md.)
    pub hflip: bool,
    /// Rerun recording of validation reconstructions at each checkpoint.
    pub rrd: Option<PathBuf>,
    /// Start the generator from these weights (fine-tuning); `model` must be their
    /// configuration. The critics start afresh.
    pub init: Option<PathBuf>,
}

impl TrainConfig {
    pub fn new(model: Config, source: Source, out_dir: PathBuf) -> Self {
        TrainConfig {
            model,
            source,
            out_dir,
            steps: 10_000,
            batch: 4,
            lr: 1e-4,
            seed: 0,
            checkpoint_every: 250,
            l1_weight: 1.2,
            gan_weight: 0.001,
            vl_weight: 1.0,
            gp_weight: 10.0,
            discount_gamma: 0.9,
            resume: false,
            hflip: false,
            rrd: None,
            init: None,
        }
    }
}

/// One image with the disparity to inpaint from, the values to learn, and obstacles whose
/// hidden background `target` holds (synth).
pub struct Sample {
    pub input: Disparity,
    pub target: Disparity,
    pub obstacle: Option<Mask>,
}

pub fn load_samples(source: &Source, limit: usize) -> Result<Vec<Sample>> {
    load_samples_of(source, limit, crate::selfsup::Frames::All)
}

/// As [`load_samples`]; `frames` chooses the frames of a [`Source::Logs`].
fn load_samples_of(
    source: &Source,
    limit: usize,
    frames: crate::selfsup::Frames,
) -> Result<Vec<Sample>> {
    match source {
        Source::Logs { paths, .. } => {
            Ok(
                crate::selfsup::measured_frames_of(paths, frames, FRAMES_PER_LOG.min(limit), 0)?
                    .into_iter()
                    .map(|m| Sample {
                        input: m.disparity.clone(),
                        target: m.disparity,
                        obstacle: None,
                    })
                    .collect(),
            )
        }
        Source::Synth {
            scenes,
            width,
            height,
            split,
            inputs,
        } => {
            let mut out = Vec::new();
            for k in 0..*scenes {
                let input = inputs
                    .get(k % inputs.len().max(1))
                    .copied()
                    .unwrap_or_default();
                let seq = Sequence::new(SynthConfig {
                    width: *width,
                    height: *height,
                    frames: 40,
                    seed: split.seed_offset() + k as u64,
                    input,
                    ..SynthConfig::default()
                })?;
                for i in [0, 13, 26, 39] {
                    let f = seq.frame(i);
                    out.push(Sample {
                        input: f.disparity,
                        target: f.ground_truth,
                        obstacle: Some(f.mask),
                    });
                }
            }
            Ok(out)
        }
        Source::Folder(dir) => {
            let mut out = Vec::new();
            let synth_like = dir.join("disparity").is_dir() && dir.join("ground_truth").is_dir();
            let list = |d: &Path, ext: &str| -> Result<Vec<PathBuf>> {
                let mut v: Vec<PathBuf> = std::fs::read_dir(d)
                    .map_err(|e| Error::io(d, e))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case(ext)))
                    .collect();
                v.sort();
                Ok(v)
            };
            if synth_like {
                for p in list(&dir.join("disparity"), "png")?.into_iter().take(limit) {
                    let name = p.file_name().expect("file");
                    let input = disparity::read_png_disparity(&p, PngScale::Cityscapes)?;
                    let target = disparity::read_png_disparity(
                        &dir.join("ground_truth").join(name),
                        PngScale::Cityscapes,
                    )?;
                    let obstacle = disparity::read_mask(&dir.join("mask").join(name), &[]).ok();
                    out.push(Sample {
                        input,
                        target,
                        obstacle,
                    });
                }
            } else {
                for p in list(dir, "pfm")?
                    .into_iter()
                    .chain(list(dir, "png")?)
                    .take(limit)
                {
                    let d = disparity::read_disparity(&p, PngScale::Cityscapes)?;
                    out.push(Sample {
                        input: d.clone(),
                        target: d,
                        obstacle: None,
                    });
                }
            }
            if out.is_empty() {
                return Err(Error::Invalid(format!(
                    "{}: no training images found",
                    dir.display()
                )));
            }
            Ok(out)
        }
    }
}

/// One network-sized training example.
pub struct Example {
    pub x: Vec<f32>,
    pub mask: Vec<f32>,
    pub target: Vec<f32>,
    /// Hole pixels with a valid target, weighted by the spatial discount.
    pub hole_w: Vec<f32>,
    pub hole: Vec<f32>,
    pub known: Vec<f32>,
    /// Harmonic fill of the crop's unknowns, normalised (empty unless the model uses it).
    pub prior: Vec<f32>,
    pub local: (usize, usize),
    pub norm: Normaliser,
}

impl Example {
    /// The same example mirrored left to right (`n`×`n` planes).
    pub fn mirrored(mut self, n: usize) -> Self {
        for plane in [
            &mut self.x,
            &mut self.mask,
            &mut self.target,
            &mut self.hole_w,
            &mut self.hole,
            &mut self.known,
            &mut self.prior,
        ] {
            for row in plane.chunks_exact_mut(n) {
                row.reverse();
            }
        }
        // The local critic's box is n/2 wide.
        self.local.0 = n - n / 2 - self.local.0;
        self
    }
}

fn stroke_hole(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    let mut m = vec![0f32; n * n];
    for _ in 0..rng.random_range(1..4) {
        let (mut x, mut y) = (rng.random_range(0..n) as f32, rng.random_range(0..n) as f32);
        let width = rng.random_range(n as f32 / 20.0..n as f32 / 8.0);
        for _ in 0..rng.random_range(3..8) {
            let a: f32 = rng.random_range(0.0..std::f32::consts::TAU);
            let len = rng.random_range(n as f32 / 10.0..n as f32 / 3.0);
            let (nx, ny) = (
                (x + a.cos() * len).clamp(0.0, n as f32 - 1.0),
                (y + a.sin() * len).clamp(0.0, n as f32 - 1.0),
            );
            let steps = len as usize + 1;
            for s in 0..=steps {
                let t = s as f32 / steps as f32;
                let (cx, cy) = (x + (nx - x) * t, y + (ny - y) * t);
                let r = width / 2.0;
                for yy in (cy - r).max(0.0) as usize..((cy + r) as usize + 1).min(n) {
                    for xx in (cx - r).max(0.0) as usize..((cx + r) as usize + 1).min(n) {
                        if (xx as f32 - cx).powi(2) + (yy as f32 - cy).powi(2) <= r * r {
                            m[yy * n + xx] = 1.0;
                        }
                    }
                }
            }
            (x, y) = (nx, ny);
        }
    }
    m
}

/// γ^distance (4-connected) from the nearest non-hole pixel, for hole pixels.
fn discount(hole: &[f32], n: usize, gamma: f32) -> Vec<f32> {
    let mut dist = vec![u32::MAX; n * n];
    let mut queue = std::collections::VecDeque::new();
    for (i, h) in hole.iter().enumerate() {
        if *h == 0.0 {
            dist[i] = 0;
            queue.push_back(i);
        }
    }
    while let Some(p) = queue.pop_front() {
        for q in disparity::neighbours4(p, n, n) {
            if dist[q] == u32::MAX {
                dist[q] = dist[p] + 1;
                queue.push_back(q);
            }
        }
    }
    hole.iter()
        .zip(&dist)
        .map(|(h, d)| {
            if *h > 0.0 {
                gamma.powi((*d).min(1000) as i32)
            } else {
                0.0
            }
        })
        .collect()
}

/// Draws an example: a crop (random scale) with an obstacle hole (true hidden ground truth),
/// a rectangle or free-form strokes (original values as ground truth).
/// A residual `model` gets the harmonic fill of its crop with the example (see [`crop_prior`]);
/// the crop is normalised as `model` normalises at inference.
pub fn make_example(
    samples: &[Sample],
    rng: &mut ChaCha8Rng,
    n: usize,
    gamma: f32,
    model: &Config,
) -> Result<Example> {
    let prior = model.prior;
    for _ in 0..MAX_DRAWS {
        let s = &samples[rng.random_range(0..samples.len())];
        let (w, h) = (s.input.width, s.input.height);
        if w < 16 || h < 16 {
            continue;
        }
        let max_side = w.min(h).min(2 * n).max(16);
        let kind = rng.random_range(0..4);
        let obstacle = s.obstacle.as_ref().filter(|m| kind < 2 && m.count() > 50);
        let side = rng.random_range((n / 2).min(max_side)..=max_side);
        let (x0, y0, hole_px) = if let Some(m) = obstacle {
            // Centre the crop near a random obstacle pixel.
            let idx: Vec<usize> = (0..m.data.len())
                .step_by(7)
                .filter(|&i| m.data[i] != 0)
                .collect();
            if idx.is_empty() {
                continue;
            }
            let p = idx[rng.random_range(0..idx.len())];
            let (px, py) = (p % w, p / w);
            let jx = rng.random_range(0..side / 2) as i64 - (side / 4) as i64;
            let jy = rng.random_range(0..side / 2) as i64 - (side / 4) as i64;
            let x0 = (px as i64 - side as i64 / 2 + jx).clamp(0, (w - side) as i64) as usize;
            let y0 = (py as i64 - side as i64 / 2 + jy).clamp(0, (h - side) as i64) as usize;
            (x0, y0, resize_mask(m, x0, y0, side, side, n, n))
        } else {
            let x0 = rng.random_range(0..=w - side);
            let y0 = rng.random_range(0..=h - side);
            let hole = if kind % 2 == 0 {
                let (hw, hh) = (
                    rng.random_range(n / 8..n / 2),
                    rng.random_range(n / 8..n / 2),
                );
                let (hx, hy) = (rng.random_range(0..n - hw), rng.random_range(0..n - hh));
                let mut m = vec![0f32; n * n];
                for y in hy..hy + hh {
                    m[y * n + hx..y * n + hx + hw].fill(1.0);
                }
                m
            } else {
                stroke_hole(rng, n)
            };
            (x0, y0, hole)
        };
        let frac = hole_px.iter().sum::<f32>() / (n * n) as f32;
        if !(0.02..=0.6).contains(&frac) {
            continue;
        }
        let x = resize_valid(&s.input, x0, y0, side, side, n, n);
        let behind = if obstacle.is_some() {
            resize_valid(&s.target, x0, y0, side, side, n, n)
        } else {
            x.clone()
        };
        let mask: Vec<f32> = hole_px
            .iter()
            .zip(&x)
            .map(|(hm, v)| if *hm > 0.0 || *v <= 0.0 { 1.0 } else { 0.0 })
            .collect();
        let Some(norm) = Normaliser::fit(&x, &mask, super::data::min_context(n), model.norm_trim())
        else {
            continue;
        };
        let target_raw: Vec<f32> = hole_px
            .iter()
            .zip(x.iter().zip(&behind))
            .map(|(hm, (a, b))| if *hm > 0.0 { *b } else { *a })
            .collect();
        let hole: Vec<f32> = hole_px
            .iter()
            .zip(&target_raw)
            .map(|(hm, t)| if *hm > 0.0 && *t > 0.0 { 1.0 } else { 0.0 })
            .collect();
        if hole.iter().sum::<f32>() < (n * n / 100) as f32 {
            continue;
        }
        let known: Vec<f32> = mask
            .iter()
            .zip(&target_raw)
            .map(|(m, t)| if *m == 0.0 && *t > 0.0 { 1.0 } else { 0.0 })
            .collect();
        let target: Vec<f32> = target_raw
            .iter()
            .map(|t| if *t > 0.0 { norm.forward(*t) } else { -1.0 })
            .collect();
        let xn: Vec<f32> = x
            .iter()
            .zip(&mask)
            .map(|(v, m)| if *m > 0.0 { 0.0 } else { norm.forward(*v) })
            .collect();
        let disc = discount(&hole_px, n, gamma);
        let hole_w: Vec<f32> = hole.iter().zip(&disc).map(|(a, b)| a * b).collect();
        // Local critic box (n/2) centred on the hole.
        let (mut sx, mut sy, mut cnt) = (0usize, 0usize, 0usize);
        for (i, v) in hole.iter().enumerate() {
            if *v > 0.0 {
                sx += i % n;
                sy += i / n;
                cnt += 1;
            }
        }
        let l = n / 2;
        let lx = (sx / cnt).saturating_sub(l / 2).min(n - l);
        let ly = (sy / cnt).saturating_sub(l / 2).min(n - l);
        let prior = if prior {
            crop_prior(&x, &mask, n, n, &norm)
        } else {
            Vec::new()
        };
        return Ok(Example {
            x: xn,
            mask,
            target,
            hole_w,
            hole,
            known,
            prior,
            local: (lx, ly),
            norm,
        });
    }
    Err(Error::Invalid(format!(
        "no training crop in {MAX_DRAWS} draws from {} images: a crop needs a quarter of its \
         pixels measured and a hole with measured values behind it",
        samples.len()
    )))
}

/// Draws of a crop before the data is declared unusable (instead of looping for ever).
const MAX_DRAWS: usize = 20_000;

pub struct BatchTensors {
    pub prior: Option<Tensor>,
    pub x: Tensor,
    pub mask: Tensor,
    pub target: Tensor,
    pub hole_w: Tensor,
    pub hole: Tensor,
    pub known: Tensor,
    pub local: Vec<(usize, usize)>,
}

pub fn batch_tensors(ex: &[Example], n: usize, dev: &Device) -> Result<BatchTensors> {
    let b = ex.len();
    let stack = |f: &dyn Fn(&Example) -> &Vec<f32>| -> Result<Tensor> {
        let v: Vec<f32> = ex.iter().flat_map(|e| f(e).iter().copied()).collect();
        Ok(Tensor::from_vec(v, (b, 1, n, n), dev)?)
    };
    let with_prior = ex.iter().all(|e| !e.prior.is_empty());
    Ok(BatchTensors {
        prior: with_prior.then(|| stack(&|e| &e.prior)).transpose()?,
        x: stack(&|e| &e.x)?,
        mask: stack(&|e| &e.mask)?,
        target: stack(&|e| &e.target)?,
        hole_w: stack(&|e| &e.hole_w)?,
        hole: stack(&|e| &e.hole)?,
        known: stack(&|e| &e.known)?,
        local: ex.iter().map(|e| e.local).collect(),
    })
}

fn local_crops(x: &Tensor, boxes: &[(usize, usize)], l: usize) -> candle_core::Result<Tensor> {
    let parts = boxes
        .iter()
        .enumerate()
        .map(|(i, &(lx, ly))| x.narrow(0, i, 1)?.narrow(2, ly, l)?.narrow(3, lx, l))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Tensor::cat(&parts, 0)
}

/// Masked mean: Σ(v·w) / Σw.
fn masked_mean(v: &Tensor, w: &Tensor) -> candle_core::Result<Tensor> {
    let den = (w.sum_all()? + 1e-6)?;
    v.mul(w)?.sum_all()?.div(&den)
}

/// The WGAN-GP gradient penalty of `critic` at `interp` (a leaf), restricted to `region`.
/// Needs `CANDLE_GRAD_DO_NOT_DETACH=1` so the gradient stays differentiable.
pub fn gradient_penalty(
    critic: &Critic,
    interp: &Var,
    region: &Tensor,
) -> candle_core::Result<Tensor> {
    let score = critic.forward(interp.as_tensor())?.sum_all()?;
    let grads = score.backward()?;
    let g = grads
        .get(interp.as_tensor())
        .ok_or_else(|| candle_core::Error::Msg("no gradient at the interpolates".into()))?;
    let norm = (g.mul(region)?.sqr()?.sum((1, 2, 3))? + 1e-8)?.sqrt()?;
    (norm - 1.0)?.sqr()?.mean_all()
}

#[derive(Default, Clone, Copy, Debug, serde::Serialize)]
pub struct Losses {
    pub d: f32,
    pub gp: f32,
    pub g: f32,
    pub l1: f32,
    /// Mean absolute error of the refined output inside the hole (normalised units).
    pub l1_hole: f32,
    pub vl: f32,
    pub adv: f32,
}

pub struct Trainer {
    pub cfg: TrainConfig,
    pub gen: Generator,
    pub critic_g: Critic,
    pub critic_l: Critic,
    pub gvars: VarMap,
    pub dvars: VarMap,
    pub opt_g: Adam,
    pub opt_d: Adam,
    pub step: usize,
    pub device: Device,
}

/// Re-initialises every variable from a seeded RNG (candle's CPU RNG cannot be seeded), with
/// candle-nn's distributions: weights Kaiming-normal (std = √2 / √fan_in), biases uniform in
/// ±1/√fan_in of the layer's weight.
pub fn seeded_init(vm: &VarMap, seed: u64) -> Result<()> {
    let vars = {
        let mut v = named(vm);
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let fan_in = |prefix: &str| -> Option<usize> {
        vars.iter()
            .find(|(k, _)| k == &format!("{prefix}.weight"))
            .map(|(_, w)| w.dims()[1..].iter().product())
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1417);
    let normal = rand_distr::StandardNormal;
    for (name, var) in &vars {
        let shape = var.as_tensor().shape().clone();
        let n = shape.elem_count();
        let data: Vec<f32> = if name.ends_with(".weight") {
            let fan: usize = var.dims()[1..].iter().product();
            let std = (2.0f32 / fan.max(1) as f32).sqrt();
            (0..n).map(|_| rng.sample::<f32, _>(normal) * std).collect()
        } else {
            let bound = fan_in(name.strip_suffix(".bias").unwrap_or(name))
                .map_or(0.0, |f| 1.0 / (f.max(1) as f32).sqrt());
            (0..n)
                .map(|_| {
                    if bound > 0.0 {
                        rng.random_range(-bound..bound)
                    } else {
                        0.0
                    }
                })
                .collect()
        };
        let t = Tensor::from_vec(data, shape, var.device())?.to_dtype(var.dtype())?;
        var.set(&t)?;
    }
    Ok(())
}

/// Sets a residual generator's output convolutions to zero: its first output is the prior.
pub(super) fn zero_outputs(vm: &VarMap) -> Result<()> {
    let vars = vm.data().lock().expect("var map lock");
    for name in Generator::output_weight_names() {
        let v = vars
            .get(name)
            .ok_or_else(|| Error::Model(format!("generator has no {name}")))?;
        v.set(&v.as_tensor().zeros_like()?)?;
    }
    Ok(())
}

fn named(vm: &VarMap) -> Vec<(String, Var)> {
    vm.data()
        .lock()
        .expect("var map lock")
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect()
}

/// Whether candle tracks second-order gradients: `CANDLE_GRAD_DO_NOT_DETACH=1`, which must be
/// set before any thread starts (`depthfill`'s main does; tests get it from
/// `.cargo/config.toml`).
pub fn second_order_gradients() -> bool {
    std::env::var("CANDLE_GRAD_DO_NOT_DETACH").is_ok_and(|v| v == "1")
}

impl Trainer {
    pub fn new(cfg: TrainConfig) -> Result<Self> {
        // Second-order gradients for the gradient penalty: without this mode candle drops
        // them silently, so training without it would be wrong, not merely slower.
        if !second_order_gradients() {
            return Err(Error::GradientMode);
        }
        let device = super::device();
        let gvars = VarMap::new();
        let dvars = VarMap::new();
        let gen = Generator::new(
            cfg.model,
            VarBuilder::from_varmap(&gvars, DType::F32, &device),
        )?;
        let dvb = VarBuilder::from_varmap(&dvars, DType::F32, &device);
        let n = cfg.model.size;
        let critic_g = Critic::new(dvb.pp("global"), cfg.model.width, n, cfg.model.sd)?;
        let critic_l = Critic::new(dvb.pp("local"), cfg.model.width, n / 2, cfg.model.sd)?;
        seeded_init(&gvars, cfg.seed)?;
        seeded_init(&dvars, cfg.seed.wrapping_add(1))?;
        if cfg.model.prior {
            zero_outputs(&gvars)?;
        }
        if let Some(init) = &cfg.init {
            super::init_from(&gvars, init, &cfg.model)?;
        }
        let opt_g = Adam::new(named(&gvars), cfg.lr, 0.5, 0.9)?;
        let opt_d = Adam::new(named(&dvars), cfg.lr, 0.5, 0.9)?;
        Ok(Trainer {
            cfg,
            gen,
            critic_g,
            critic_l,
            gvars,
            dvars,
            opt_g,
            opt_d,
            step: 0,
            device,
        })
    }

    /// One critic update and one generator update.
    pub fn train_step(&mut self, b: &BatchTensors) -> Result<Losses> {
        let n = self.cfg.model.size;
        let l = n / 2;
        let mut losses = Losses::default();
        let (coarse, fine) = self.gen.forward(&b.x, &b.mask, b.prior.as_ref())?;
        let keep = (1.0 - &b.hole)?;
        let real = b.target.clone();
        let fake = (fine.mul(&b.hole)? + real.mul(&keep)?)?;
        // Critic step on detached fakes.
        {
            let fake_d = fake.detach();
            let (rg, fg) = (
                self.critic_g.forward(&real)?,
                self.critic_g.forward(&fake_d)?,
            );
            let (rl, fl) = (
                self.critic_l.forward(&local_crops(&real, &b.local, l)?)?,
                self.critic_l.forward(&local_crops(&fake_d, &b.local, l)?)?,
            );
            let wd = ((fg.mean_all()? - rg.mean_all()?)? + (fl.mean_all()? - rl.mean_all()?)?)?;
            let bsz = b.local.len();
            // Interpolation weights from the run's seed, so training is reproducible.
            let mut rng = ChaCha8Rng::seed_from_u64(
                self.cfg
                    .seed
                    .wrapping_mul(31)
                    .wrapping_add(self.step as u64),
            );
            let eps: Vec<f32> = (0..bsz).map(|_| rng.random_range(0.0..1.0)).collect();
            let eps = Tensor::from_vec(eps, (bsz, 1, 1, 1), &self.device)?;
            let interp = (real.broadcast_mul(&eps)? + fake_d.broadcast_mul(&(1.0 - &eps)?)?)?;
            let ig = Var::from_tensor(&interp)?;
            let il = Var::from_tensor(&local_crops(&interp, &b.local, l)?)?;
            let gp = (gradient_penalty(&self.critic_g, &ig, &b.hole)?
                + gradient_penalty(&self.critic_l, &il, &local_crops(&b.hole, &b.local, l)?)?)?;
            let loss_d = (&wd + (&gp * self.cfg.gp_weight)?)?;
            self.opt_d.backward_step(&loss_d)?;
            losses.d = wd.to_scalar::<f32>()?;
            losses.gp = gp.to_scalar::<f32>()?;
        }
        // Generator step.
        losses.l1_hole = masked_mean(&(&fine - &b.target)?.abs()?, &b.hole)?.to_scalar::<f32>()?;
        let mut l1 = Tensor::zeros((), DType::F32, &self.device)?;
        let mut vl = Tensor::zeros((), DType::F32, &self.device)?;
        for out in [&coarse, &fine] {
            let diff = (out - &b.target)?.abs()?;
            l1 = ((l1 + masked_mean(&diff, &b.hole_w)?)? + masked_mean(&diff, &b.known)?)?;
            if self.cfg.model.vl {
                let dn = (normals(out, NORMAL_GAIN)? - normals(&b.target, NORMAL_GAIN)?)?
                    .abs()?
                    .sum_keepdim(1)?;
                vl = (vl + masked_mean(&dn, &b.hole)?)?;
            }
        }
        let adv = (self.critic_g.forward(&fake)?.mean_all()?
            + self
                .critic_l
                .forward(&local_crops(&fake, &b.local, l)?)?
                .mean_all()?)?
        .neg()?;
        let loss_g = (((&l1 * self.cfg.l1_weight)? + (&adv * self.cfg.gan_weight)?)?
            + (&vl * self.cfg.vl_weight)?)?;
        self.opt_g.backward_step(&loss_g)?;
        losses.g = loss_g.to_scalar::<f32>()?;
        losses.l1 = l1.to_scalar::<f32>()?;
        losses.vl = vl.to_scalar::<f32>()?;
        losses.adv = adv.to_scalar::<f32>()?;
        self.step += 1;
        Ok(losses)
    }

    fn tensors(vm: &VarMap) -> HashMap<String, Tensor> {
        named(vm)
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().clone()))
            .collect()
    }

    /// Writes `generator.safetensors` (the shippable model), the critics, both optimiser
    /// states and `state.json` into `dir`.
    pub fn save_checkpoint(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let m = &self.cfg.model;
        save_weights(
            &dir.join("generator.safetensors"),
            &Self::tensors(&self.gvars),
            m,
            self.step,
        )?;
        save_weights(
            &dir.join("critics.safetensors"),
            &Self::tensors(&self.dvars),
            m,
            self.step,
        )?;
        save_weights(
            &dir.join("adam_g.safetensors"),
            &self.opt_g.state(),
            m,
            self.step,
        )?;
        save_weights(
            &dir.join("adam_d.safetensors"),
            &self.opt_d.state(),
            m,
            self.step,
        )?;
        let state = serde_json::json!({
            "config": m, "step": self.step, "seed": self.cfg.seed, "lr": self.cfg.lr, "batch": self.cfg.batch,
            "adam": {"beta1": 0.5, "beta2": 0.9, "step_g": self.opt_g.step, "step_d": self.opt_d.step},
        });
        let p = dir.join("state.json");
        std::fs::write(&p, serde_json::to_string_pretty(&state).expect("json"))
            .map_err(|e| Error::io(&p, e))
    }

    pub fn load_checkpoint(&mut self, dir: &Path) -> Result<()> {
        let load = |vm: &mut VarMap, name: &str| -> Result<()> {
            let p = dir.join(name);
            vm.load(&p)
                .map_err(|e| Error::Model(format!("{}: {e}", p.display())))
        };
        load(&mut self.gvars, "generator.safetensors")?;
        load(&mut self.dvars, "critics.safetensors")?;
        let p = dir.join("state.json");
        let state: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))?)
                .map_err(|e| Error::format(&p, e.to_string()))?;
        let step = state["step"].as_u64().unwrap_or(0) as usize;
        for (opt, name) in [
            (&mut self.opt_g, "adam_g.safetensors"),
            (&mut self.opt_d, "adam_d.safetensors"),
        ] {
            let p = dir.join(name);
            let st = candle_core::safetensors::load(&p, &self.device)
                .map_err(|e| Error::Model(format!("{}: {e}", p.display())))?;
            opt.load_state(&st, step)?;
        }
        self.step = step;
        Ok(())
    }
}

/// Validation: mean absolute error (px) inside the holes of fixed examples, for the generator
/// and for harmonic fill of the same crops.
pub fn validate(
    gen: &Generator,
    examples: &[Example],
    n: usize,
    dev: &Device,
) -> Result<(f64, f64)> {
    let harmonic = crate::inpaint::classical::Harmonic::default();
    let (mut g_err, mut h_err, mut cnt) = (0f64, 0f64, 0f64);
    for chunk in examples.chunks(8) {
        let bt = batch_tensors(chunk, n, dev)?;
        let (_, fine) = gen.forward(&bt.x, &bt.mask, bt.prior.as_ref())?;
        let fine: Vec<f32> = fine.flatten_all()?.to_vec1()?;
        for (k, e) in chunk.iter().enumerate() {
            let d = Disparity {
                width: n,
                height: n,
                data: e
                    .x
                    .iter()
                    .zip(&e.mask)
                    .map(|(v, m)| if *m > 0.0 { 0.0 } else { e.norm.inverse(*v) })
                    .collect(),
            };
            let hole = Mask {
                width: n,
                height: n,
                data: e
                    .mask
                    .iter()
                    .map(|m| if *m > 0.0 { 255 } else { 0 })
                    .collect(),
            };
            let hfill = harmonic.inpaint(&d, &hole)?;
            for i in 0..n * n {
                if e.hole[i] > 0.0 {
                    let t = e.norm.inverse(e.target[i]) as f64;
                    g_err += (e.norm.inverse(fine[k * n * n + i]) as f64 - t).abs();
                    h_err += (hfill.data[i] as f64 - t).abs();
                    cnt += 1.0;
                }
            }
        }
    }
    Ok((g_err / cnt.max(1.0), h_err / cnt.max(1.0)))
}

/// Runs training; `progress` gets (step, losses) after each step.
pub fn train(cfg: TrainConfig, mut progress: impl FnMut(usize, &Losses)) -> Result<()> {
    let n = cfg.model.size;
    std::fs::create_dir_all(&cfg.out_dir).map_err(|e| Error::io(&cfg.out_dir, e))?;
    let train_frames = match &cfg.source {
        Source::Logs { holdout, .. } => crate::selfsup::Frames::Training { every: *holdout },
        _ => crate::selfsup::Frames::All,
    };
    let samples = load_samples_of(&cfg.source, 100_000, train_frames)?;
    let val_source = match &cfg.source {
        Source::Synth {
            scenes,
            width,
            height,
            inputs,
            ..
        } => Source::Synth {
            scenes: (*scenes / 10).clamp(2, 8),
            width: *width,
            height: *height,
            split: Split::Val,
            inputs: inputs.clone(),
        },
        other => other.clone(),
    };
    let val_frames = match &cfg.source {
        Source::Logs { holdout, .. } if *holdout > 0 => {
            crate::selfsup::Frames::HeldOut { every: *holdout }
        }
        _ => crate::selfsup::Frames::All,
    };
    let val_samples = load_samples_of(&val_source, 64, val_frames)?;
    let mut vrng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x7A11);
    let val: Vec<Example> = (0..32)
        .map(|_| make_example(&val_samples, &mut vrng, n, cfg.discount_gamma, &cfg.model))
        .collect::<Result<_>>()?;
    let mut trainer = Trainer::new(cfg.clone())?;
    let latest = cfg.out_dir.join("latest");
    if cfg.resume && latest.join("state.json").exists() {
        trainer.load_checkpoint(&latest)?;
        tracing::info!("resumed from {} at step {}", latest.display(), trainer.step);
    }
    let rec = match &cfg.rrd {
        Some(p) => Some(
            rerun::RecordingStreamBuilder::new("depthfill-train")
                .save(p)
                .map_err(|e| Error::Rerun(e.to_string()))?,
        ),
        None => None,
    };
    let log_path = cfg.out_dir.join("losses.csv");
    let new_log = !log_path.exists() || !cfg.resume;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(!new_log)
        .write(true)
        .truncate(new_log)
        .open(&log_path)
        .map_err(|e| Error::io(&log_path, e))?;
    if new_log {
        writeln!(
            log,
            "step,seconds,d,gp,g,l1,l1_hole,vl,adv,val_mae_px,val_harmonic_mae_px"
        )
        .map_err(|e| Error::io(&log_path, e))?;
    }
    let t0 = Instant::now();
    while trainer.step < cfg.steps {
        let mut rng = ChaCha8Rng::seed_from_u64(
            cfg.seed
                .wrapping_mul(1_000_003)
                .wrapping_add(trainer.step as u64),
        );
        let ex: Vec<Example> = (0..cfg.batch)
            .map(|_| {
                let e = make_example(&samples, &mut rng, n, cfg.discount_gamma, &cfg.model)?;
                Ok(if cfg.hflip && rng.random_bool(0.5) {
                    e.mirrored(n)
                } else {
                    e
                })
            })
            .collect::<Result<_>>()?;
        let bt = batch_tensors(&ex, n, &trainer.device)?;
        let losses = trainer.train_step(&bt)?;
        progress(trainer.step, &losses);
        let at_checkpoint = trainer.step % cfg.checkpoint_every == 0 || trainer.step == cfg.steps;
        let (vg, vh) = if at_checkpoint {
            validate(&trainer.gen, &val, n, &trainer.device)?
        } else {
            (f64::NAN, f64::NAN)
        };
        writeln!(
            log,
            "{},{:.1},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{},{}",
            trainer.step,
            t0.elapsed().as_secs_f64(),
            losses.d,
            losses.gp,
            losses.g,
            losses.l1,
            losses.l1_hole,
            losses.vl,
            losses.adv,
            if vg.is_nan() {
                String::new()
            } else {
                format!("{vg:.4}")
            },
            if vh.is_nan() {
                String::new()
            } else {
                format!("{vh:.4}")
            }
        )
        .map_err(|e| Error::io(&log_path, e))?;
        if at_checkpoint {
            trainer.save_checkpoint(&latest)?;
            let snap = cfg
                .out_dir
                .join(format!("generator_step{:07}.safetensors", trainer.step));
            std::fs::copy(latest.join("generator.safetensors"), &snap)
                .map_err(|e| Error::io(&snap, e))?;
            tracing::info!(
                "step {}: validation hole MAE {vg:.3} px (harmonic {vh:.3} px)",
                trainer.step
            );
            if let Some(rec) = &rec {
                log_samples(rec, &trainer, &val[..4], n)?;
            }
        }
    }
    Ok(())
}

fn log_samples(rec: &rerun::RecordingStream, t: &Trainer, ex: &[Example], n: usize) -> Result<()> {
    let rr = |e: rerun::RecordingStreamError| Error::Rerun(e.to_string());
    let bt = batch_tensors(ex, n, &t.device)?;
    let (coarse, fine) = t.gen.forward(&bt.x, &bt.mask, bt.prior.as_ref())?;
    rec.set_time_sequence("step", t.step as i64);
    let to_img = |v: &[f32]| -> Vec<u8> {
        v.iter()
            .map(|x| ((x * 0.5 + 0.5) * 255.0).clamp(0.0, 255.0) as u8)
            .collect()
    };
    let coarse: Vec<f32> = coarse.flatten_all()?.to_vec1()?;
    let fine: Vec<f32> = fine.flatten_all()?.to_vec1()?;
    for (k, e) in ex.iter().enumerate() {
        let s = |v: &[f32]| rerun::Image::from_l8(to_img(v), [n as u32, n as u32]);
        rec.log(format!("samples/{k}/input"), &s(&e.x))
            .map_err(rr)?;
        rec.log(
            format!("samples/{k}/coarse"),
            &s(&coarse[k * n * n..(k + 1) * n * n]),
        )
        .map_err(rr)?;
        rec.log(
            format!("samples/{k}/refined"),
            &s(&fine[k * n * n..(k + 1) * n * n]),
        )
        .map_err(rr)?;
        rec.log(format!("samples/{k}/target"), &s(&e.target))
            .map_err(rr)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A plain (non-residual, min/max-normalised) model of input size `n`.
    fn plain(n: usize) -> Config {
        Config::variant("full", 4, n).expect("a variant")
    }

    fn tiny(sa: bool, sd: bool) -> TrainConfig {
        let model = Config {
            width: 4,
            sa,
            sd,
            vl: true,
            size: 32,
            prior: false,
            robust_norm: false,
        };
        TrainConfig::new(
            model,
            Source::Synth {
                scenes: 1,
                width: 128,
                height: 64,
                split: Split::Train,
                inputs: vec![SynthInput::Noise],
            },
            PathBuf::from("/tmp/unused"),
        )
    }

    #[test]
    fn a_synth_dataset_folder_is_training_data() {
        let dir = tempfile::tempdir().unwrap();
        let seq = Sequence::new(SynthConfig {
            width: 96,
            height: 48,
            frames: 2,
            ..SynthConfig::default()
        })
        .unwrap();
        crate::synth::write_dataset(dir.path(), Split::Train, &seq, |_| {}).unwrap();
        let samples = load_samples(&Source::Folder(dir.path().join("train")), 10).unwrap();
        assert_eq!(samples.len(), 2);
        let f = seq.frame(1);
        // Cityscapes 16-bit PNGs keep disparity to 1/256 px.
        let worst = samples[1]
            .target
            .data
            .iter()
            .zip(&f.ground_truth.data)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(worst <= 1.0 / 512.0 + 1e-6, "{worst}");
        assert_eq!(samples[1].obstacle.as_ref().unwrap(), &f.mask);
    }

    #[test]
    fn gradient_penalty_parameter_gradients_match_finite_differences() {
        assert!(
            second_order_gradients(),
            "run through cargo (.cargo/config.toml sets the mode)"
        );
        let dev = Device::Cpu;
        let vm = VarMap::new();
        // f64 so that central differences are accurate.
        let critic =
            Critic::new(VarBuilder::from_varmap(&vm, DType::F64, &dev), 2, 16, true).unwrap();
        // Seeded weights and input: a random draw can put an activation's kink within the
        // finite-difference step, where the two derivatives rightly differ.
        seeded_init(&vm, 3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let xs: Vec<f64> = (0..2 * 16 * 16)
            .map(|_| rng.sample::<f64, _>(rand_distr::StandardNormal))
            .collect();
        let x = Tensor::from_vec(xs, (2, 1, 16, 16), &dev).unwrap();
        let region = Tensor::ones((2, 1, 16, 16), DType::F64, &dev).unwrap();
        let gp_at = || gradient_penalty(&critic, &Var::from_tensor(&x).unwrap(), &region).unwrap();
        let grads = gp_at().backward().unwrap();
        let vars = named(&vm);
        let (name, var) = vars
            .iter()
            .find(|(k, _)| k.contains("conv0.weight"))
            .unwrap();
        let analytic: Vec<f64> = grads
            .get(var.as_tensor())
            .expect("penalty reaches the critic weights")
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let base: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let shape = var.as_tensor().shape().clone();
        let h = 1e-5f64;
        let mut checked = 0;
        for i in [0usize, 7, 19, 33] {
            let mut plus = base.clone();
            plus[i] += h;
            var.set(&Tensor::from_vec(plus, shape.clone(), &dev).unwrap())
                .unwrap();
            let fp = gp_at().to_scalar::<f64>().unwrap();
            let mut minus = base.clone();
            minus[i] -= h;
            var.set(&Tensor::from_vec(minus, shape.clone(), &dev).unwrap())
                .unwrap();
            let fm = gp_at().to_scalar::<f64>().unwrap();
            var.set(&Tensor::from_vec(base.clone(), shape.clone(), &dev).unwrap())
                .unwrap();
            let numeric = (fp - fm) / (2.0 * h);
            let a = analytic[i];
            assert!(
                (a - numeric).abs() <= 0.05 * numeric.abs().max(a.abs()) + 1e-4,
                "{name}[{i}]: analytic {a} vs numeric {numeric}"
            );
            checked += 1;
        }
        assert_eq!(checked, 4);
    }

    #[test]
    fn a_mirrored_example_is_the_same_example_seen_in_a_mirror() {
        let cfg = tiny(true, true);
        let samples = load_samples(&cfg.source, 10).unwrap();
        let n = 32;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let e = make_example(&samples, &mut rng, n, 0.9, &plain(n)).unwrap();
        let (x, hole, local) = (e.x.clone(), e.hole.clone(), e.local);
        let m = e.mirrored(n);
        for y in 0..n {
            for u in 0..n {
                assert_eq!(m.x[y * n + u], x[y * n + n - 1 - u]);
                assert_eq!(m.hole[y * n + u], hole[y * n + n - 1 - u]);
            }
        }
        // The local critic's box still covers the same hole pixels, mirrored.
        let l = n / 2;
        assert_eq!(m.local.1, local.1);
        let inside = |h: &[f32], lx: usize| {
            (local.1..local.1 + l)
                .flat_map(|y| (lx..lx + l).map(move |u| y * n + u))
                .map(|i| h[i])
                .sum::<f32>()
        };
        assert_eq!(inside(&m.hole, m.local.0), inside(&hole, local.0));
        assert!(m.local.0 + l <= n);
    }

    #[test]
    fn training_is_reproducible_from_its_seed() {
        let cfg = tiny(true, true);
        let samples = load_samples(&cfg.source, 10).unwrap();
        let run = || {
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let ex: Vec<Example> = (0..2)
                .map(|_| make_example(&samples, &mut rng, 32, 0.9, &plain(32)).unwrap())
                .collect();
            let mut t = Trainer::new(cfg.clone()).unwrap();
            let bt = batch_tensors(&ex, 32, &t.device).unwrap();
            (0..3)
                .map(|_| t.train_step(&bt).unwrap().g)
                .collect::<Vec<f32>>()
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn overfitting_one_batch_drops_the_l1_tenfold() {
        let mut cfg = tiny(true, true);
        cfg.model.width = 8;
        cfg.lr = 2e-3;
        cfg.batch = 2;
        let samples = load_samples(&cfg.source, 10).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let ex: Vec<Example> = (0..2)
            .map(|_| make_example(&samples, &mut rng, 32, 0.9, &plain(32)).unwrap())
            .collect();
        let mut t = Trainer::new(cfg).unwrap();
        let bt = batch_tensors(&ex, 32, &t.device).unwrap();
        let first = t.train_step(&bt).unwrap().l1_hole;
        let l1: Vec<f32> = (0..300)
            .map(|_| t.train_step(&bt).unwrap().l1_hole)
            .collect();
        // The adversarial term keeps single steps jumping by 2-5x at this learning rate, so
        // the last 100 steps are judged: they reach a tenth of the first L1 and stay low.
        let mut tail = l1[200..].to_vec();
        tail.sort_by(f32::total_cmp);
        let (best, median) = (tail[0], tail[50]);
        assert!(best * 10.0 <= first, "L1 {first} → best {best}");
        assert!(median * 4.0 <= first, "L1 {first} → median {median}");
    }

    #[test]
    fn checkpoints_resume_with_identical_outputs_and_corrupt_weights_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = tiny(false, false);
        let samples = load_samples(&cfg.source, 10).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let ex: Vec<Example> = (0..2)
            .map(|_| make_example(&samples, &mut rng, 32, 0.9, &plain(32)).unwrap())
            .collect();
        let mut t = Trainer::new(cfg.clone()).unwrap();
        let bt = batch_tensors(&ex, 32, &t.device).unwrap();
        t.train_step(&bt).unwrap();
        t.save_checkpoint(dir.path()).unwrap();
        let (g, step) =
            super::super::load_generator(&dir.path().join("generator.safetensors"), &Device::Cpu)
                .unwrap();
        assert_eq!(step, 1);
        // The trainer's own weights, frozen, run the same inference path as the loaded file.
        let live = Generator::new(
            cfg.model,
            super::super::layers::frozen(&t.gvars, &Device::Cpu),
        )
        .unwrap();
        let a = live
            .forward(&bt.x, &bt.mask, bt.prior.as_ref())
            .unwrap()
            .1
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let b = g
            .forward(&bt.x, &bt.mask, bt.prior.as_ref())
            .unwrap()
            .1
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(a, b);
        let mut t2 = Trainer::new(cfg.clone()).unwrap();
        t2.load_checkpoint(dir.path()).unwrap();
        assert_eq!(t2.step, 1);
        assert_eq!(t2.opt_g.step, 1);

        // Truncated file.
        let p = dir.path().join("generator.safetensors");
        let bytes = std::fs::read(&p).unwrap();
        let bad = dir.path().join("truncated.safetensors");
        std::fs::write(&bad, &bytes[..bytes.len() / 2]).unwrap();
        let e = super::super::load_generator(&bad, &Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("truncated.safetensors"), "{e}");
        // Right file, wrong shapes: metadata claims a wider model.
        let wide = Config {
            width: 8,
            ..cfg.model
        };
        let tensors = Trainer::tensors(&t.gvars);
        let wrong = dir.path().join("wrong.safetensors");
        save_weights(&wrong, &tensors, &wide, 1).unwrap();
        let e = super::super::load_generator(&wrong, &Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("do not fit") && e.contains("wrong.safetensors"),
            "{e}"
        );
    }
}
