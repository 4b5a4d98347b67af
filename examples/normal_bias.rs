//! Where a method's surface-normal histogram departs from the truth's, on the synth val split:
//! the histogram correlation of the x and y components separately (the eval's "surface corr"
//! concatenates them), the concatenated correlation again with 65 bins (so that 0 is a bin's
//! centre rather than an edge between two bins), and the mean horizontal disparity slope the
//! method puts where the true surface is flat left to right. Each GAN also runs on the mirrored
//! frames (result mirrored back), to tell a left-right preference of the network from a slope
//! that the scenes' content causes.
//!
//! `cargo run --release --example normal_bias [MODEL.safetensors ...]`
use std::path::Path;

use depthfill::eval::metrics::{bin_of, distances, NORMAL_BINS};
use depthfill::eval::synth_cases;
use depthfill::inpaint::classical::{RowBackground, Telea};
use depthfill::inpaint::gan::GanInpainter;
use depthfill::inpaint::Inpainter;
use depthfill::synth::{Split, SynthInput};
use depthfill::{Disparity, Mask};

/// A method run on the mirrored frame, its result mirrored back: a method without a
/// left-right preference gives the same slopes either way.
struct Mirrored(Box<dyn Inpainter>);

fn mirror<T: Clone>(mut g: depthfill::disparity::Grid<T>) -> depthfill::disparity::Grid<T> {
    for row in g.data.chunks_exact_mut(g.width.max(1)) {
        row.reverse();
    }
    g
}

impl Inpainter for Mirrored {
    fn name(&self) -> String {
        format!("mirrored {}", self.0.name())
    }
    fn inpaint(&self, d: &Disparity, hole: &Mask) -> depthfill::Result<Disparity> {
        Ok(mirror(
            self.0.inpaint(&mirror(d.clone()), &mirror(hole.clone()))?,
        ))
    }
}

fn main() -> anyhow::Result<()> {
    let cases = synth_cases(Split::Val, 8, 2, 512, 256, SynthInput::Noise)?;
    let mut models: Vec<String> = std::env::args().skip(1).collect();
    if models.is_empty() {
        models.push(depthfill::inpaint::gan::SHIPPED_MODEL.into());
    }
    let mut methods: Vec<Box<dyn Inpainter>> = Vec::new();
    for m in &models {
        methods.push(Box::new(GanInpainter::load(Path::new(m))?));
        methods.push(Box::new(Mirrored(Box::new(GanInpainter::load(
            Path::new(m),
        )?))));
    }
    methods.push(Box::new(Telea::default()));
    methods.push(Box::new(RowBackground));
    let normal_bin = |v: f32, bins: usize| bin_of(v as f64, -1.0, 1.0, bins);
    let bin = |v: f32| normal_bin(v, NORMAL_BINS);
    const CENTRED: usize = NORMAL_BINS + 1;
    println!(
        "| method | corr x | corr y | corr (x, y concatenated) | the same, 0 at a bin centre | \
         mean ∂d/∂u where the truth's is 0 | share > 0 |"
    );
    println!("|---|---|---|---|---|---|---|");
    for m in &methods {
        let (mut hg, mut ht) = (vec![0f64; 2 * NORMAL_BINS], vec![0f64; 2 * NORMAL_BINS]);
        let (mut cg, mut ct) = (vec![0f64; 2 * CENTRED], vec![0f64; 2 * CENTRED]);
        let (mut slope, mut flat, mut positive) = (0f64, 0usize, 0usize);
        for c in &cases {
            let f = m.inpaint(&c.input, &c.hole)?;
            let (w, h) = (c.truth.width, c.truth.height);
            let ng = depthfill::surface::normals(&f.data, w, h);
            let nt = depthfill::surface::normals(&c.truth.data, w, h);
            for i in 0..w * h {
                if c.hole.data[i] == 0 || c.truth.data[i] <= 0.0 {
                    continue;
                }
                for k in 0..2 {
                    hg[k * NORMAL_BINS + bin(ng[i][k])] += 1.0;
                    ht[k * NORMAL_BINS + bin(nt[i][k])] += 1.0;
                    cg[k * CENTRED + normal_bin(ng[i][k], CENTRED)] += 1.0;
                    ct[k * CENTRED + normal_bin(nt[i][k], CENTRED)] += 1.0;
                }
                let (x, y) = (i % w, i / w);
                if x == 0 || x + 1 == w || c.truth.get(x + 1, y) != c.truth.get(x - 1, y) {
                    continue;
                }
                let s = 0.5 * (f.get(x + 1, y) - f.get(x - 1, y)) as f64;
                slope += s;
                flat += 1;
                positive += (s > 0.0) as usize;
            }
        }
        let b = 2.0 / NORMAL_BINS as f64;
        let (x, y) = hg.split_at(NORMAL_BINS);
        let (tx, ty) = ht.split_at(NORMAL_BINS);
        println!(
            "| {} | {:.3} | {:.3} | {:.3} | {:.3} | {:+.4} px/px | {:.1} % |",
            m.name(),
            distances(x, tx, b).correlation,
            distances(y, ty, b).correlation,
            distances(&hg, &ht, b).correlation,
            distances(&cg, &ct, 2.0 / CENTRED as f64).correlation,
            slope / flat.max(1) as f64,
            100.0 * positive as f64 / flat.max(1) as f64
        );
    }
    Ok(())
}
