//! The disparity GAN (DESIGN §5): DeepFill v1 / contextual attention with the paper's
//! surface-normal additions, its training, and inference behind the [`Inpainter`] trait.

pub mod adam;
pub mod attention;
pub mod critic;
pub mod data;
pub mod im2col;
pub mod layers;
pub mod model;
pub mod normals;
pub mod train;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

pub use model::{Config, Generator};

use super::{check_inputs, Inpainter};
use crate::disparity::{dilate, neighbours4, Disparity, Mask};
use crate::error::{Error, Result};

/// Metadata key of the model configuration in a weights file.
pub const META_CONFIG: &str = "depthfill.config";
pub const META_STEP: &str = "depthfill.step";

/// Where the network runs: the first CUDA GPU when built with the `cuda` feature and one is
/// present, else the CPU (the default build, whose inference kernels are CPU-specific).
pub fn device() -> Device {
    #[cfg(feature = "cuda")]
    {
        match Device::cuda_if_available(0) {
            Ok(d) => return d,
            Err(e) => tracing::warn!("no CUDA device ({e}); running on the CPU"),
        }
    }
    Device::Cpu
}

/// Writes tensors as safetensors with the model configuration in the metadata.
pub fn save_weights(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    cfg: &Config,
    step: usize,
) -> Result<()> {
    let mut meta = HashMap::new();
    meta.insert(
        META_CONFIG.to_string(),
        serde_json::to_string(cfg).expect("config serialises"),
    );
    meta.insert(META_STEP.to_string(), step.to_string());
    let mut items: Vec<(&String, &Tensor)> = tensors.iter().collect();
    items.sort_by(|a, b| a.0.cmp(b.0));
    let tmp = path.with_extension("tmp");
    safetensors::serialize_to_file(items, Some(meta), &tmp)
        .map_err(|e| Error::Model(format!("{}: {e}", path.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Reads a weights file's configuration and training step from its metadata.
pub fn read_config(path: &Path, bytes: &[u8]) -> Result<(Config, usize)> {
    let bad = |m: String| Error::Model(format!("{}: {m}", path.display()));
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    let info = meta.metadata().as_ref().ok_or_else(|| {
        bad("no depthfill metadata (was it written by `depthfill train`?)".into())
    })?;
    let cfg = info
        .get(META_CONFIG)
        .ok_or_else(|| bad(format!("metadata lacks {META_CONFIG}")))?;
    let cfg: Config =
        serde_json::from_str(cfg).map_err(|e| bad(format!("bad {META_CONFIG}: {e}")))?;
    if cfg.width < 2 || cfg.size < 16 || !cfg.size.is_multiple_of(16) {
        return Err(bad(format!("implausible configuration {cfg:?}")));
    }
    let step = info
        .get(META_STEP)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    Ok((cfg, step))
}

/// The shipped model's path relative to the repository (and the default `--inpainter`).
pub const SHIPPED_MODEL: &str = "models/depthfill-urban-v2.safetensors";

/// The shipped model, compiled in so that an installed binary needs no source tree.
static SHIPPED_WEIGHTS: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/models/depthfill-urban-v2.safetensors"
));

/// A weights file's bytes. A file that is not there but is named as the shipped model
/// (`…/models/depthfill-urban-v2.safetensors`) is the copy compiled into the binary; a file
/// that is there always wins, so a retrained model in its place is used.
pub fn read_weights(path: &Path) -> Result<Vec<u8>> {
    match std::fs::read(path) {
        Ok(bytes) => Ok(bytes),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && path.ends_with(SHIPPED_MODEL) => {
            tracing::info!(
                "{} not found: using the shipped model built into this binary",
                path.display()
            );
            Ok(SHIPPED_WEIGHTS.to_vec())
        }
        Err(e) => Err(Error::io(path, e)),
    }
}

/// The configuration and training step of a weights file (the shipped model's name reads
/// the compiled-in copy).
pub fn model_config(path: &Path) -> Result<(Config, usize)> {
    read_config(path, &read_weights(path)?)
}

/// Sets every variable of a generator's `vm` (built with `cfg`) from the weights at `path`:
/// the start of fine-tuning. A file of another configuration (the crops' normalisation
/// aside, which fine-tuning may change), or with a tensor missing or of another shape, is an
/// error naming the file.
pub fn init_from(vm: &candle_nn::VarMap, path: &Path, cfg: &Config) -> Result<()> {
    let bytes = read_weights(path)?;
    let (file_cfg, _) = read_config(path, &bytes)?;
    let bad = |m: String| Error::Model(format!("{}: {m}", path.display()));
    let file_cfg = Config {
        robust_norm: cfg.robust_norm,
        ..file_cfg
    };
    if file_cfg != *cfg {
        return Err(bad(format!(
            "its configuration {file_cfg:?} is not the model's {cfg:?}"
        )));
    }
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| bad(e.to_string()))?;
    for (name, var) in vm.data().lock().expect("var map lock").iter() {
        let t = tensors
            .get(name)
            .ok_or_else(|| bad(format!("no tensor {name}")))?;
        if t.dims() != var.dims() {
            return Err(bad(format!(
                "{name} is {:?}, the model needs {:?}",
                t.dims(),
                var.dims()
            )));
        }
        var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
    }
    Ok(())
}

/// Loads a generator; corrupt files and tensors of the wrong shape are clear errors.
pub fn load_generator(path: &Path, device: &Device) -> Result<(Generator, usize)> {
    let bytes = read_weights(path)?;
    let (cfg, step) = read_config(path, &bytes)?;
    let vb = VarBuilder::from_buffered_safetensors(bytes, DType::F32, device)
        .map_err(|e| Error::Model(format!("{}: {e}", path.display())))?;
    let g = Generator::new(cfg, vb).map_err(|e| {
        Error::Model(format!(
            "{}: weights do not fit the {} model of width {}: {e}",
            path.display(),
            cfg.variant_name(),
            cfg.width
        ))
    })?;
    Ok((g, step))
}

/// GAN inpainting of whole frames: each connected hole region (dilated a few pixels) is cut
/// out with context, normalised, resized to the network size, inpainted in batches, and
/// pasted back into the hole only.
pub struct GanInpainter {
    path: PathBuf,
    generator: Generator,
    device: Device,
    /// Pixels of dilation around each region.
    pub dilate: usize,
    /// Crop side = `context` × the region's larger side.
    pub context: f32,
    /// Most regions per forward pass.
    pub batch: usize,
    /// Non-residual models: blend each region's fill into the measurement (Poisson blending,
    /// see [`seam_correction`]), so the fill keeps its shape and meets the measured pixels.
    pub seam_blend: bool,
    /// Regions whose crop would be smaller than this (px) go to harmonic fill: training
    /// draws crops of half to twice the network size, so the network never saw a smaller
    /// one, and each would cost a whole forward pass (fusion leaves many such specks).
    pub min_crop: usize,
}

impl GanInpainter {
    pub fn load(path: &Path) -> Result<Self> {
        let device = device();
        let (generator, _) = load_generator(path, &device)?;
        let min_crop = generator.config().size / 2;
        Ok(GanInpainter {
            path: path.to_path_buf(),
            generator,
            device,
            dilate: 3,
            context: 2.0,
            // One region per forward pass, regions side by side on the pool: larger batches
            // only grow the im2col matrices past the caches (a 40-frame 1242×375 run used 7 %
            // more CPU with batches of up to 8).
            batch: 1,
            seam_blend: true,
            min_crop,
        })
    }

    pub fn config(&self) -> &Config {
        self.generator.config()
    }

    /// Runs the network on prepared crops: `x`, `mask` are B×N×N, returns the refined output.
    /// `prior` (B×N×N, normalised harmonic fill) is for, and only for, a residual model.
    pub fn run_batch(
        &self,
        x: &[f32],
        mask: &[f32],
        prior: Option<&[f32]>,
        b: usize,
    ) -> Result<Vec<f32>> {
        let n = self.config().size;
        let xt = Tensor::from_slice(x, (b, 1, n, n), &self.device)?;
        let mt = Tensor::from_slice(mask, (b, 1, n, n), &self.device)?;
        let pt = prior
            .map(|p| Tensor::from_slice(p, (b, 1, n, n), &self.device))
            .transpose()?;
        let (_, fine) = self.generator.forward(&xt, &mt, pt.as_ref())?;
        Ok(fine.flatten_all()?.to_vec1()?)
    }
}

/// The full-resolution prior of a residual model and the solver of the seam correction:
/// harmonic fill solved to a relative residual of 1e-4 instead of 1e-6, which halves its time
/// and moves the fill by about 0.02 px on average.
pub fn prior_solver() -> super::classical::Harmonic {
    super::classical::Harmonic {
        tolerance: 1e-4,
        ..Default::default()
    }
}

/// Width (px) over which a residual model's correction fades to zero at the hole's edge.
pub const EDGE_FADE_PX: u8 = 6;

/// Per pixel: the 4-connected distance from outside the hole, capped at `cap` (0 outside).
pub fn edge_distance(hole: &Mask, cap: u8) -> Vec<u8> {
    let (w, h) = (hole.width, hole.height);
    let mut dist: Vec<u8> = hole
        .data
        .iter()
        .map(|&m| if m == 0 { 0 } else { cap })
        .collect();
    let mut front: Vec<usize> = (0..w * h)
        .filter(|&i| {
            hole.data[i] != 0 && crate::disparity::neighbours4(i, w, h).any(|q| hole.data[q] == 0)
        })
        .collect();
    for &i in &front {
        dist[i] = 1;
    }
    for k in 2..cap {
        let mut next = Vec::new();
        for &p in &front {
            for q in crate::disparity::neighbours4(p, w, h) {
                if dist[q] > k {
                    dist[q] = k;
                    next.push(q);
                }
            }
        }
        front = next;
    }
    dist
}

/// How far (px) in front of a region's typical edge mismatch an edge pixel of a hole over a
/// measured obstacle may lie and still be blended to: about the matcher's noise.
const OCCLUDER_MARGIN_PX: f32 = 1.0;

/// Poisson blending of a fill into the measurement around it (Pérez et al., "Poisson image
/// editing", 2003): the fill's mismatch with the measured edge pixels, `mismatch` (non-zero
/// only at measured pixels next to `hole`), spread harmonically over the hole. Adding it keeps
/// the fill's own gradients inside and makes it meet the measurement at the edge; a smooth
/// offset of the whole fill (a normalisation that missed) goes with it. Returns the correction
/// per pixel (0 where no edge value reaches).
pub fn seam_correction(mismatch: &Disparity, hole: &Mask) -> Result<Vec<f32>> {
    let (w, h) = (hole.width, hole.height);
    let mut out = vec![0f32; w * h];
    // Each hole region is its own system: solved in a crop of its box and one pixel around
    // (its edge), regions side by side, instead of passes over the whole frame.
    let parts: Vec<(Vec<usize>, Vec<f32>)> = components(hole)
        .into_par_iter()
        .map(|(pixels, bb)| {
            let (x0, y0) = (bb[0].saturating_sub(1), bb[1].saturating_sub(1));
            let (x1, y1) = ((bb[2] + 1).min(w), (bb[3] + 1).min(h));
            let (cw, ch) = (x1 - x0, y1 - y0);
            let mut m = Disparity::new(cw, ch);
            let mut k = Mask::new(cw, ch);
            for y in 0..ch {
                for x in 0..cw {
                    let i = (y0 + y) * w + x0 + x;
                    m.data[y * cw + x] = mismatch.data[i];
                    k.data[y * cw + x] = hole.data[i];
                }
            }
            let c = solve_seam(&m, &k)?;
            Ok(pixels
                .iter()
                .map(|&p| c[(p / w - y0) * cw + p % w - x0])
                .collect::<Vec<f32>>())
            .map(|v| (pixels, v))
        })
        .collect::<Result<_>>()?;
    for (pixels, values) in parts {
        for (p, v) in pixels.into_iter().zip(values) {
            out[p] = v;
        }
    }
    Ok(out)
}

/// Makes a fill meet every measured pixel on the hole's edge: each fill pixel next to measured
/// pixels takes their value continued by the fill's own step inward (the mean over them),
/// where the blending above met only the pixels it trusted. A matcher's fattened outline of
/// an obstacle is met too, on this one ring; continuing it further into the hole cost more
/// error than it bought on the synth val split (models/README.md, "How it is applied").
pub fn continue_edge(out: &mut Disparity, d: &Disparity, hole: &Mask) {
    let (w, h) = (d.width, d.height);
    let inside = |p: isize| p >= 0 && (p as usize) < w * h && hole.data[p as usize] != 0;
    let values: Vec<(usize, f32)> = (0..w * h)
        .into_par_iter()
        .filter(|&p| hole.data[p] != 0)
        .filter_map(|p| {
            let (mut sum, mut k) = (0f32, 0u32);
            for q in neighbours4(p, w, h).filter(|&q| hole.data[q] == 0 && d.data[q] > 0.0) {
                // The pixel one step further inward, on the line from q through p (a row step
                // must stay on p's row).
                let inward = 2 * p as isize - q as isize;
                let same_line = q % w == p % w || inward.div_euclid(w as isize) == (p / w) as isize;
                let step = if same_line && inside(inward) {
                    out.data[p] - out.data[inward as usize]
                } else {
                    0.0
                };
                sum += d.data[q] - step;
                k += 1;
            }
            (k > 0).then(|| (p, (sum / k as f32).max(0.0)))
        })
        .collect();
    for (p, v) in values {
        out.data[p] = v;
    }
}

/// [`seam_correction`] of one crop.
fn solve_seam(mismatch: &Disparity, hole: &Mask) -> Result<Vec<f32>> {
    let edge: Vec<f32> = (0..mismatch.data.len())
        .filter(|&i| hole.data[i] == 0 && mismatch.data[i] != 0.0)
        .map(|i| mismatch.data[i])
        .collect();
    let Some(lo) = edge.iter().copied().reduce(f32::min) else {
        return Ok(vec![0.0; mismatch.data.len()]);
    };
    // The solver takes values > 0 as data: shift the mismatch up by `offset`.
    let offset = 1.0 - lo.min(0.0);
    let mut shifted = Disparity::new(mismatch.width, mismatch.height);
    for (i, v) in mismatch.data.iter().enumerate() {
        if hole.data[i] == 0 && *v != 0.0 {
            shifted.data[i] = v + offset;
        }
    }
    // A smooth field of small values: the prior's looser tolerance is plenty.
    let solved = prior_solver().inpaint(&shifted, hole)?;
    Ok(solved
        .data
        .iter()
        .zip(&hole.data)
        .map(|(v, m)| if *m != 0 && *v > 0.0 { v - offset } else { 0.0 })
        .collect())
}

/// 8-connected components of `m`: (pixel indices, bbox x0, y0, x1, y1 exclusive).
pub fn components(m: &Mask) -> Vec<(Vec<usize>, [usize; 4])> {
    let (w, h) = (m.width, m.height);
    let mut seen = vec![false; w * h];
    let mut out = Vec::new();
    for start in 0..w * h {
        if m.data[start] == 0 || seen[start] {
            continue;
        }
        let mut stack = vec![start];
        seen[start] = true;
        let mut px = Vec::new();
        let mut bb = [usize::MAX, usize::MAX, 0, 0];
        while let Some(p) = stack.pop() {
            px.push(p);
            let (x, y) = (p % w, p / w);
            bb = [
                bb[0].min(x),
                bb[1].min(y),
                bb[2].max(x + 1),
                bb[3].max(y + 1),
            ];
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let q = ny as usize * w + nx as usize;
                    if m.data[q] != 0 && !seen[q] {
                        seen[q] = true;
                        stack.push(q);
                    }
                }
            }
        }
        out.push((px, bb));
    }
    out
}

/// One hole region's crop, ready for the network.
struct Region {
    /// The region's pixels (the grown hole's component) in the frame.
    pixels: Vec<usize>,
    x0: usize,
    y0: usize,
    cw: usize,
    ch: usize,
    norm: data::Normaliser,
    /// Network input, mask and (residual models) prior, each N×N.
    x: Vec<f32>,
    mask: Vec<f32>,
    prior: Vec<f32>,
}

impl Region {
    /// The measured pixels on the hole's edge within this region, each with its value minus
    /// the network's fill `net` there: what Poisson blending spreads over the hole.
    ///
    /// A hole over a measured obstacle (the pipeline's case) has the obstacle's outline,
    /// fattened by the matcher, on its edge: those pixels are in front of the background the
    /// fill estimates, so edge pixels more than [`OCCLUDER_MARGIN_PX`] in front of the
    /// region's median mismatch are left out. A hole with nothing measured inside has no
    /// occluder to guard against.
    fn edge_mismatch(
        &self,
        net: &[f32],
        n: usize,
        d: &Disparity,
        hole: &Mask,
    ) -> Vec<(usize, f32)> {
        let (w, h) = (d.width, d.height);
        let mut edge: Vec<(usize, f32)> = self
            .pixels
            .iter()
            .filter(|&&q| {
                hole.data[q] == 0
                    && d.data[q] > 0.0
                    && neighbours4(q, w, h).any(|p| hole.data[p] != 0)
            })
            .map(|&q| {
                let (qx, qy) = (q % w - self.x0, q / w - self.y0);
                let f = self
                    .norm
                    .inverse(data::sample_dense(net, n, n, self.cw, self.ch, qx, qy));
                (q, d.data[q] - f)
            })
            .collect();
        let occluded = self
            .pixels
            .iter()
            .any(|&p| hole.data[p] != 0 && d.data[p] > 0.0);
        if occluded {
            let mut m: Vec<f32> = edge.iter().map(|e| e.1).collect();
            m.sort_by(f32::total_cmp);
            if let Some(t) = m.get(m.len() / 2) {
                let limit = t + OCCLUDER_MARGIN_PX;
                edge.retain(|e| e.1 <= limit);
            }
        }
        edge
    }
}

impl GanInpainter {
    /// Cuts out the crop of one grown-hole component; None when it is smaller than
    /// `min_crop` or has too little valid context for the network.
    fn region(
        &self,
        known: &Disparity,
        grown: &Mask,
        pixels: Vec<usize>,
        bb: [usize; 4],
    ) -> Option<Region> {
        let (w, h) = (known.width, known.height);
        let n = self.config().size;
        let side = ((bb[2] - bb[0]).max(bb[3] - bb[1]) as f32 * self.context) as usize;
        if side < self.min_crop {
            return None;
        }
        let side = side.max(48);
        let (cw, ch) = (side.min(w), side.min(h));
        let cx = (bb[0] + bb[2]) / 2;
        let cy = (bb[1] + bb[3]) / 2;
        let x0 = cx.saturating_sub(cw / 2).min(w - cw);
        let y0 = cy.saturating_sub(ch / 2).min(h - ch);
        let x = data::resize_valid(known, x0, y0, cw, ch, n, n);
        let mut m = data::resize_mask(grown, x0, y0, cw, ch, n, n);
        for (mv, xv) in m.iter_mut().zip(&x) {
            if *xv <= 0.0 {
                *mv = 1.0;
            }
        }
        let known_px = m.iter().filter(|v| **v == 0.0).count();
        tracing::debug!(
            x0,
            y0,
            cw,
            ch,
            known_share = known_px as f32 / (n * n) as f32,
            "GAN region"
        );
        let norm = data::Normaliser::fit(&x, &m, data::min_context(n), self.config().norm_trim())?;
        let prior = if self.config().prior {
            data::crop_prior(&x, &m, n, n, &norm)
        } else {
            Vec::new()
        };
        let x = x
            .iter()
            .zip(&m)
            .map(|(v, mv)| if *mv > 0.0 { 0.0 } else { norm.forward(*v) })
            .collect();
        Some(Region {
            pixels,
            x0,
            y0,
            cw,
            ch,
            norm,
            x,
            mask: m,
            prior,
        })
    }

    /// The network on `regions[i..i + b]` as one batch.
    fn run_regions(&self, regions: &[Region]) -> Result<Vec<f32>> {
        let cat = |f: &dyn Fn(&Region) -> &Vec<f32>| -> Vec<f32> {
            regions.iter().flat_map(|r| f(r).iter().copied()).collect()
        };
        let prior = self.config().prior.then(|| cat(&|r| &r.prior));
        self.run_batch(
            &cat(&|r| &r.x),
            &cat(&|r| &r.mask),
            prior.as_deref(),
            regions.len(),
        )
    }
}

impl Inpainter for GanInpainter {
    fn name(&self) -> String {
        format!("gan:{}", self.path.display())
    }

    fn inpaint(&self, d: &Disparity, hole: &Mask) -> Result<Disparity> {
        check_inputs(d, hole)?;
        let w = d.width;
        let n = self.config().size;
        let residual = self.config().prior;
        let grown = dilate(hole, self.dilate);
        let known = d.without(&grown);
        let mut out = d.without(hole);
        let prepared: Vec<(Option<Region>, Vec<usize>)> = components(&grown)
            .into_par_iter()
            .map(
                |(pixels, bb)| match self.region(&known, &grown, pixels.clone(), bb) {
                    Some(r) => (Some(r), Vec::new()),
                    None => (None, pixels),
                },
            )
            .collect();
        let mut regions = Vec::new();
        // Regions with too little valid context for the network: left to harmonic fill.
        let mut fallback = Mask::new(w, d.height);
        for (r, pixels) in prepared {
            match r {
                Some(r) => regions.push(r),
                None => {
                    for p in pixels {
                        if hole.data[p] != 0 {
                            fallback.data[p] = 255;
                        }
                    }
                }
            }
        }
        // Batches of regions run side by side: one forward barely gains from a second core
        // (its layers are small), separate batches do.
        let per = regions
            .len()
            .div_ceil(rayon::current_num_threads())
            .clamp(1, self.batch.max(1));
        // A residual model's correction is computed at the network's size and added to the
        // prior at full resolution, so a large hole keeps the prior's full-resolution detail;
        // the prior is solved while the network runs.
        let (outputs, full_prior) = rayon::join(
            || {
                regions
                    .par_chunks(per)
                    .map(|batch| self.run_regions(batch))
                    .collect::<Result<Vec<Vec<f32>>>>()
            },
            || {
                (residual && !regions.is_empty())
                    .then(|| prior_solver().inpaint(&out, hole))
                    .transpose()
            },
        );
        // The correction fades out over the last few pixels before the measured edge, so the
        // fill meets the measurement there as the prior does.
        let fade = residual.then(|| edge_distance(hole, EDGE_FADE_PX));
        let (outputs, full_prior) = (outputs?, full_prior?);
        let blend = self.seam_blend && !residual;
        // The network's mismatch with the measurement at the hole's edge, and the pixels it
        // filled.
        let mut mismatch = Disparity::new(w, d.height);
        let mut network_filled = Mask::new(w, d.height);
        for (batch, y) in regions.chunks(per).zip(&outputs) {
            for (k, r) in batch.iter().enumerate() {
                let net = &y[k * n * n..(k + 1) * n * n];
                if blend {
                    for (q, m) in r.edge_mismatch(net, n, d, hole) {
                        mismatch.data[q] = m;
                    }
                }
                // Only the hole's pixels of the crop are needed at full resolution.
                for &p in &r.pixels {
                    if hole.data[p] == 0 {
                        continue;
                    }
                    let (px, py) = (p % w - r.x0, p / w - r.y0);
                    let v = data::sample_dense(net, n, n, r.cw, r.ch, px, py);
                    out.data[p] = match &full_prior {
                        Some(fp) if fp.data[p] > 0.0 => {
                            let low = data::sample_dense(&r.prior, n, n, r.cw, r.ch, px, py);
                            let f = fade
                                .as_ref()
                                .map_or(1.0, |f| f[p] as f32 / EDGE_FADE_PX as f32);
                            fp.data[p] + (v - low) * r.norm.half * f
                        }
                        _ => r.norm.inverse(v),
                    }
                    .max(0.0);
                    network_filled.data[p] = 255;
                }
            }
        }
        if blend && network_filled.count() > 0 {
            let c = seam_correction(&mismatch, &network_filled)?;
            for (i, m) in network_filled.data.iter().enumerate() {
                if *m != 0 {
                    out.data[i] = (out.data[i] + c[i]).max(0.0);
                }
            }
            continue_edge(&mut out, d, &network_filled);
        }
        if fallback.count() > 0 {
            let filled = super::classical::Harmonic::default().inpaint(&out, &fallback)?;
            for (i, m) in fallback.data.iter().enumerate() {
                if *m != 0 {
                    out.data[i] = filled.data[i];
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    /// A randomly initialised model written like a trained one.
    fn untrained(dir: &Path) -> PathBuf {
        untrained_with(dir, Config::variant("full", 4, 32).unwrap(), false)
    }

    /// As [`untrained`], optionally with the output convolutions at zero (where training
    /// starts a residual model).
    fn untrained_with(dir: &Path, cfg: Config, zero_outputs: bool) -> PathBuf {
        let vm = VarMap::new();
        Generator::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
        // Seeded, so every run tests the same network.
        train::seeded_init(&vm, 7).unwrap();
        if zero_outputs {
            train::zero_outputs(&vm).unwrap();
        }
        let tensors: HashMap<String, Tensor> = vm
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        let p = dir.join("g.safetensors");
        save_weights(&p, &tensors, &cfg, 0).unwrap();
        p
    }

    #[test]
    fn odd_non_square_frames_inpaint_and_only_hole_pixels_change() {
        let dir = tempfile::tempdir().unwrap();
        let g = GanInpainter::load(&untrained(dir.path())).unwrap();
        for (w, h) in [(37usize, 23usize), (101, 7), (9, 64)] {
            let mut d = Disparity::new(w, h);
            for (i, v) in d.data.iter_mut().enumerate() {
                *v = 10.0 + (i % w) as f32 * 0.1;
            }
            let mut hole = Mask::new(w, h);
            for y in h / 3..(2 * h / 3).max(h / 3 + 1) {
                for x in w / 3..(2 * w / 3).max(w / 3 + 1) {
                    hole.set(x, y, 255);
                }
            }
            let out = g.inpaint(&d, &hole).unwrap();
            for i in 0..w * h {
                if hole.data[i] == 0 {
                    assert_eq!(
                        out.data[i], d.data[i],
                        "{w}×{h}: pixel {i} outside the hole changed"
                    );
                } else {
                    assert!(
                        out.data[i].is_finite() && out.data[i] > 0.0,
                        "{w}×{h}: hole pixel {i} = {}",
                        out.data[i]
                    );
                }
            }
        }
    }

    #[test]
    fn regions_smaller_than_any_training_crop_are_left_to_harmonic_fill() {
        let dir = tempfile::tempdir().unwrap();
        let g = GanInpainter::load(&untrained(dir.path())).unwrap();
        assert_eq!(g.min_crop, 16, "half the network size");
        let (w, h) = (64, 48);
        let mut d = Disparity::new(w, h);
        for y in 0..h {
            for x in 0..w {
                d.set(
                    x,
                    y,
                    10.0 + 0.1 * x as f32 + 0.05 * y as f32 + ((x * 7 + y * 3) % 5) as f32 * 0.2,
                );
            }
        }
        // A one-pixel speck (grown by 3 px, its crop would be 14 px) and a region the network
        // fills.
        let mut hole = Mask::new(w, h);
        hole.set(12, 20, 255);
        for y in 10..30 {
            for x in 36..56 {
                hole.set(x, y, 255);
            }
        }
        let out = g.inpaint(&d, &hole).unwrap();
        // Harmonic fill of a lone pixel is the mean of its four neighbours.
        let mean = (d.get(11, 20) + d.get(13, 20) + d.get(12, 19) + d.get(12, 21)) / 4.0;
        assert!(
            (out.get(12, 20) - mean).abs() < 1e-4,
            "{} {mean}",
            out.get(12, 20)
        );
        let harmonic = crate::inpaint::classical::Harmonic::default()
            .inpaint(&d, &hole)
            .unwrap();
        let differs =
            (10..30).any(|y| (36..56).any(|x| (out.get(x, y) - harmonic.get(x, y)).abs() > 1e-3));
        assert!(differs, "the larger region is the network's");
    }

    /// A slanted plane with a step (a kerb), for residual-model tests.
    fn plane_with_step(w: usize, h: usize) -> Disparity {
        let mut d = Disparity::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let step = if x > w / 2 { 6.0 } else { 0.0 };
                d.set(x, y, 20.0 + 0.2 * y as f32 + 0.05 * x as f32 + step);
            }
        }
        d
    }

    #[test]
    fn a_residual_model_with_no_correction_yet_fills_exactly_as_harmonic_fill() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = Config::variant("full", 4, 32).unwrap().with_prior(true);
        let g = GanInpainter::load(&untrained_with(dir.path(), cfg, true)).unwrap();
        let d = plane_with_step(150, 90);
        let mut hole = Mask::new(150, 90);
        for (x0, y0, bw, bh) in [(20, 20, 40, 25), (90, 50, 35, 30)] {
            for y in y0..y0 + bh {
                for x in x0..x0 + bw {
                    hole.set(x, y, 255);
                }
            }
        }
        let out = g.inpaint(&d, &hole).unwrap();
        // The prior is harmonic fill of the hole from the measured pixels around it.
        let harmonic = prior_solver().inpaint(&d.without(&hole), &hole).unwrap();
        for i in 0..d.data.len() {
            let want = if hole.data[i] != 0 {
                harmonic.data[i]
            } else {
                d.data[i]
            };
            assert!(
                (out.data[i] - want).abs() < 1e-3,
                "pixel {i}: {} vs {want}",
                out.data[i]
            );
        }
    }

    #[test]
    fn a_residual_model_with_a_correction_changes_the_fill_inside_the_hole_only() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = Config::variant("full", 4, 32).unwrap().with_prior(true);
        // Random output weights: some correction, whatever it is.
        let g = GanInpainter::load(&untrained_with(dir.path(), cfg, false)).unwrap();
        let d = plane_with_step(120, 80);
        let mut hole = Mask::new(120, 80);
        for y in 30..55 {
            for x in 40..80 {
                hole.set(x, y, 255);
            }
        }
        let out = g.inpaint(&d, &hole).unwrap();
        let harmonic = prior_solver().inpaint(&d.without(&hole), &hole).unwrap();
        let mut changed = 0;
        for i in 0..d.data.len() {
            if hole.data[i] == 0 {
                assert_eq!(out.data[i], d.data[i], "pixel {i} outside the hole");
            } else {
                assert!(out.data[i].is_finite() && out.data[i] >= 0.0);
                changed += ((out.data[i] - harmonic.data[i]).abs() > 1e-3) as usize;
            }
        }
        assert!(
            changed > 0,
            "the correction reaches the full-resolution fill"
        );
    }

    #[test]
    fn edge_distance_counts_steps_from_the_measured_pixels() {
        let mut hole = Mask::new(12, 9);
        for y in 1..8 {
            for x in 1..11 {
                hole.set(x, y, 255);
            }
        }
        let d = edge_distance(&hole, 6);
        assert_eq!(d[0], 0, "outside");
        assert_eq!(d[9 + 12], 1, "on the edge");
        assert_eq!(d[4 * 12 + 4], 4, "three steps in from the edge");
        assert_eq!(d[4 * 12 + 6], 4);
        let big = edge_distance(&Mask::from_vec(1, 1, vec![255]).unwrap(), 6);
        assert_eq!(big, vec![6], "nothing measured: the cap");
    }

    #[test]
    fn the_seam_correction_spreads_the_edge_mismatch_over_the_hole() {
        let (w, h) = (30usize, 20usize);
        let mut hole = Mask::new(w, h);
        for y in 5..15 {
            for x in 8..22 {
                hole.set(x, y, 255);
            }
        }
        for offset in [2.5f32, -3.0] {
            let mut mismatch = Disparity::new(w, h);
            for i in 0..w * h {
                if hole.data[i] == 0
                    && crate::disparity::neighbours4(i, w, h).any(|q| hole.data[q] != 0)
                {
                    mismatch.data[i] = offset;
                }
            }
            let c = seam_correction(&mismatch, &hole).unwrap();
            for (i, (v, m)) in c.iter().zip(&hole.data).enumerate() {
                let want = if *m != 0 { offset } else { 0.0 };
                assert!((v - want).abs() < 1e-3, "{offset}: pixel {i}: {v}");
            }
        }
        // No measured edge: no correction.
        let c = seam_correction(&Disparity::new(w, h), &hole).unwrap();
        assert!(c.iter().all(|v| *v == 0.0));
    }

    #[test]
    fn poisson_blending_makes_a_fill_meet_the_measured_edge() {
        let dir = tempfile::tempdir().unwrap();
        // A random network: its raw fill is off the plane by whatever it is.
        let mut g = GanInpainter::load(&untrained(dir.path())).unwrap();
        let d = plane_with_step(120, 80);
        let mut hole = Mask::new(120, 80);
        for y in 30..55 {
            for x in 10..40 {
                hole.set(x, y, 255);
            }
        }
        let edge_jump = |out: &Disparity| {
            let (mut sum, mut n) = (0f64, 0usize);
            for p in 0..out.data.len() {
                if hole.data[p] == 0 {
                    continue;
                }
                for q in crate::disparity::neighbours4(p, 120, 80) {
                    if hole.data[q] == 0 {
                        sum += (out.data[p] - d.data[q]).abs() as f64;
                        n += 1;
                    }
                }
            }
            sum / n as f64
        };
        // Nothing measured inside the hole: every edge pixel is blended to.
        let input = d.without(&hole);
        g.seam_blend = false;
        let raw = edge_jump(&g.inpaint(&input, &hole).unwrap());
        g.seam_blend = true;
        let blended = edge_jump(&g.inpaint(&input, &hole).unwrap());
        // What is left is the random network's own step from one pixel to the next.
        assert!(
            raw > 2.0 && blended < raw / 4.0,
            "edge jump: blended {blended} px against raw {raw} px"
        );
    }

    #[test]
    fn blending_over_a_measured_obstacle_ignores_its_fattened_outline() {
        let dir = tempfile::tempdir().unwrap();
        let g = GanInpainter::load(&untrained(dir.path())).unwrap();
        let (w, h) = (120usize, 80usize);
        let mut hole = Mask::new(w, h);
        for y in 25..55 {
            for x in 40..80 {
                hole.set(x, y, 255);
            }
        }
        // Background at 20 px; the obstacle (the hole) at 40 px, and the matcher has spread
        // it over the two columns left of it.
        let mut d = Disparity::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let obstacle =
                    hole.get(x, y) != 0 || ((38..40).contains(&x) && (25..55).contains(&y));
                d.set(x, y, if obstacle { 40.0 } else { 20.0 });
            }
        }
        let left_mean = |out: &Disparity| {
            // Inside the edge ring, which meets every measured pixel (the next test).
            let v: Vec<f32> = (25..55)
                .flat_map(|y| (41..44).map(move |x| (x, y)))
                .map(|(x, y)| out.get(x, y))
                .collect();
            v.iter().sum::<f32>() / v.len() as f32
        };
        let guarded = left_mean(&g.inpaint(&d, &hole).unwrap());
        // The same edge with nothing measured inside the hole: no occluder known, every edge
        // pixel is blended to, the outline's 40 px included.
        let unguarded = left_mean(&g.inpaint(&d.without(&hole), &hole).unwrap());
        assert!(
            guarded < unguarded - 5.0,
            "left edge of the fill: {guarded} px with the obstacle measured, {unguarded} px without"
        );
    }

    #[test]
    fn the_edge_ring_continues_every_measured_neighbour_by_the_fills_own_step() {
        let (w, h) = (40usize, 30usize);
        // Measured: a ramp along x, a fattened outline (a column 9 px above the ramp) left of
        // the hole and a row 2 px above it over the hole. The fill is the ramp 3 px too high.
        let ramp = |x: usize| 10.0 + 0.5 * x as f32;
        let mut hole = Mask::new(w, h);
        let mut d = Disparity::new(w, h);
        let mut fill = Disparity::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let inside = (10..30).contains(&x) && (8..22).contains(&y);
                if inside {
                    hole.set(x, y, 255);
                }
                let outline = x == 9 && (8..22).contains(&y);
                let top = y == 7 && (10..30).contains(&x);
                d.set(
                    x,
                    y,
                    ramp(x)
                        + if outline {
                            9.0
                        } else if top {
                            2.0
                        } else {
                            0.0
                        },
                );
                fill.set(x, y, if inside { ramp(x) + 3.0 } else { d.get(x, y) });
            }
        }
        let mut out = fill.clone();
        continue_edge(&mut out, &d, &hole);
        for y in 9..21 {
            // Right edge: the measurement continued one step by the fill's slope, the ramp.
            assert!(
                (out.get(29, y) - ramp(29)).abs() < 1e-4,
                "{}",
                out.get(29, y)
            );
            // Left edge: the outline is met too, continued by the same slope.
            assert!((out.get(10, y) - (ramp(10) + 9.0)).abs() < 1e-4);
            // Inside the ring the fill is its own.
            for x in 11..29 {
                assert_eq!(out.get(x, y), fill.get(x, y));
            }
        }
        for x in 11..29 {
            assert!((out.get(x, 8) - (ramp(x) + 2.0)).abs() < 1e-4);
        }
        // A corner: the mean over its two measured neighbours.
        assert!(
            (out.get(29, 8) - (ramp(29) + 1.0)).abs() < 1e-4,
            "{}",
            out.get(29, 8)
        );
        for p in 0..w * h {
            if hole.data[p] == 0 {
                assert_eq!(out.data[p], d.data[p], "measured pixels stay");
            }
        }
    }

    #[test]
    fn a_residual_model_refuses_to_run_without_its_prior() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = Config::variant("full", 4, 32).unwrap().with_prior(true);
        let g = GanInpainter::load(&untrained_with(dir.path(), cfg, true)).unwrap();
        let x = vec![0f32; 32 * 32];
        let e = g.run_batch(&x, &x, None, 1).unwrap_err().to_string();
        assert!(e.contains("needs a prior"), "{e}");
    }

    #[test]
    fn weights_written_before_the_prior_option_load_as_plain_models() {
        let cfg: Config =
            serde_json::from_str(r#"{"width":8,"sa":true,"sd":true,"vl":true,"size":128}"#)
                .unwrap();
        assert!(!cfg.prior);
        assert!(!cfg.robust_norm);
    }

    #[test]
    fn fine_tuning_may_change_the_normalisation_of_a_model_but_not_its_shape() {
        let dir = tempfile::tempdir().unwrap();
        let plain = Config::variant("full", 4, 32).unwrap();
        let p = untrained_with(dir.path(), plain, false);
        let build = |cfg: Config| {
            let m = VarMap::new();
            Generator::new(cfg, VarBuilder::from_varmap(&m, DType::F32, &Device::Cpu)).unwrap();
            m
        };
        let robust = Config {
            robust_norm: true,
            ..plain
        };
        init_from(&build(robust), &p, &robust).unwrap();
        let wider = Config { width: 8, ..robust };
        let e = init_from(&build(wider), &p, &wider)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("g.safetensors") && e.contains("configuration"),
            "{e}"
        );
        // The normalisation is the model's own: written with it, loaded with it.
        let q = untrained_with(dir.path(), robust, false);
        assert!(GanInpainter::load(&q).unwrap().config().robust_norm);
    }

    #[test]
    fn the_shipped_model_loads_without_the_source_tree() {
        let here = Path::new(env!("CARGO_MANIFEST_DIR")).join(SHIPPED_MODEL);
        assert_eq!(
            std::fs::read(&here).unwrap(),
            SHIPPED_WEIGHTS,
            "the compiled-in copy is the file in models/"
        );
        let dir = tempfile::tempdir().unwrap();
        let elsewhere = dir.path().join(SHIPPED_MODEL);
        let (_, step) = load_generator(&elsewhere, &Device::Cpu).unwrap();
        assert_eq!(step, load_generator(&here, &Device::Cpu).unwrap().1);
        // Any other missing file is an error that names it.
        let other = dir.path().join("models/other.safetensors");
        let e = load_generator(&other, &Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("other.safetensors"), "{e}");
    }

    #[test]
    fn a_file_that_is_not_a_model_is_refused_with_its_name() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("junk.safetensors");
        std::fs::write(&p, b"definitely not safetensors").unwrap();
        let e = GanInpainter::load(&p).err().unwrap().to_string();
        assert!(
            e.contains("junk.safetensors") && e.contains("not a safetensors file"),
            "{e}"
        );
        let e = GanInpainter::load(&dir.path().join("missing.safetensors"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("missing.safetensors"), "{e}");
    }

    #[test]
    fn components_and_dilation() {
        let mut m = Mask::new(10, 6);
        m.set(1, 1, 255);
        m.set(2, 2, 255); // diagonal: same 8-connected component
        m.set(7, 4, 255);
        let c = components(&m);
        assert_eq!(c.len(), 2);
        assert_eq!(c[0].1, [1, 1, 3, 3]);
        let d = dilate(&m, 1);
        // Two overlapping 3×3 blocks (9 + 9 − 4) and one separate 3×3 block.
        assert_eq!(d.count(), 14 + 9);
        // Against the definition (any set pixel within r in both axes), borders included.
        let (w, h, r) = (37usize, 23usize, 3usize);
        let mut m = Mask::new(w, h);
        for i in 0..w * h {
            if (i * 7919) % 61 == 0 {
                m.data[i] = 255;
            }
        }
        m.set(0, 0, 255);
        m.set(w - 1, h - 1, 255);
        let d = dilate(&m, r);
        for y in 0..h {
            for x in 0..w {
                let near = (y.saturating_sub(r)..(y + r + 1).min(h)).any(|yy| {
                    (x.saturating_sub(r)..(x + r + 1).min(w)).any(|xx| m.data[yy * w + xx] != 0)
                });
                assert_eq!(d.data[y * w + x] != 0, near, "({x}, {y})");
            }
        }
    }
}
