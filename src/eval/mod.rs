//! Evaluation (DESIGN §7): the paper's metrics on hole pixels with ground truth, over methods
//! and datasets, into JSON and a Markdown table.

pub mod figures;
pub mod fusion;
pub mod kitti;
pub mod metrics;
pub mod stereo;

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::disparity::{Disparity, Mask};
use crate::error::Result;
use crate::inpaint::Inpainter;
use crate::synth::{Sequence, Split, SynthConfig, SynthInput};
use metrics::{Accumulator, Report};

/// One evaluation case: what the inpainter sees, where to fill, and the truth there.
pub struct Case {
    pub input: Disparity,
    pub hole: Mask,
    pub truth: Disparity,
}

/// Rectangular holes in a `w`×`h` frame: `draw` proposes a box (x0, y0, width, height), which is
/// kept when it overlaps no box kept before and `keep` accepts its pixel indices; at most
/// `tries` proposals, and none after `count` boxes. Returns the mask and how many it holds.
pub fn place_boxes(
    (w, h): (usize, usize),
    count: usize,
    tries: usize,
    mut draw: impl FnMut() -> (usize, usize, usize, usize),
    keep: impl Fn(&[usize]) -> bool,
) -> (Mask, usize) {
    let mut hole = Mask::new(w, h);
    let mut placed = 0;
    let mut px = Vec::new();
    for _ in 0..tries {
        if placed == count {
            break;
        }
        let (x0, y0, bw, bh) = draw();
        px.clear();
        px.extend((y0..y0 + bh).flat_map(|y| (x0..x0 + bw).map(move |x| y * w + x)));
        if px.iter().any(|&i| hole.data[i] != 0) || !keep(&px) {
            continue;
        }
        for &i in &px {
            hole.data[i] = 255;
        }
        placed += 1;
    }
    (hole, placed)
}

/// Synth scenes of one split: obstacle masks with the exact background behind them.
pub fn synth_cases(
    split: Split,
    scenes: usize,
    frames_per_scene: usize,
    width: usize,
    height: usize,
    input: SynthInput,
) -> Result<Vec<Case>> {
    let mut out = Vec::new();
    for k in 0..scenes {
        let seq = Sequence::new(SynthConfig {
            width,
            height,
            frames: 40,
            seed: split.seed_offset() + k as u64,
            input,
            ..SynthConfig::default()
        })?;
        for j in 0..frames_per_scene {
            let f = seq.frame(j * 40 / frames_per_scene.max(1));
            out.push(Case {
                input: f.disparity,
                hole: f.mask,
                truth: f.ground_truth,
            });
        }
    }
    Ok(out)
}

/// Seeded random `side`×`side` holes placed where the ground truth is at least 90 % valid (the
/// paper's protocol on real data: the original values are the truth).
pub fn random_hole_cases(gt: &Disparity, side: usize, count: usize, seed: u64) -> Vec<Case> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    let mut tries = 0;
    while out.len() < count && tries < count * 200 && gt.width > side && gt.height > side {
        tries += 1;
        let (x0, y0) = (
            rng.random_range(0..gt.width - side),
            rng.random_range(0..gt.height - side),
        );
        let valid = (y0..y0 + side)
            .flat_map(|y| (x0..x0 + side).map(move |x| (x, y)))
            .filter(|&(x, y)| gt.get(x, y) > 0.0)
            .count();
        if valid * 10 < side * side * 9 {
            continue;
        }
        let mut hole = Mask::new(gt.width, gt.height);
        let mut input = gt.clone();
        for y in y0..y0 + side {
            for x in x0..x0 + side {
                hole.set(x, y, 255);
                input.set(x, y, 0.0);
            }
        }
        out.push(Case {
            input,
            hole,
            truth: gt.clone(),
        });
    }
    out
}

/// Runs every method on every case; returns one report per method. With `figures`, writes
/// panels of the first `panels` cases and a disparity histogram per method into that folder,
/// file names prefixed with `tag`.
pub fn evaluate(
    methods: &[Arc<dyn Inpainter>],
    cases: &[Case],
    figures: Option<(&std::path::Path, &str, usize)>,
) -> Result<Vec<Report>> {
    let mut reports = Vec::new();
    let mut panel_results: Vec<Vec<Disparity>> = vec![Vec::new(); cases.len()];
    for (mi, m) in methods.iter().enumerate() {
        let mut acc = Accumulator::default();
        let t = std::time::Instant::now();
        for (ci, c) in cases.iter().enumerate() {
            let filled = m.inpaint(&c.input, &c.hole)?;
            acc.add(&filled, &c.truth, &c.hole);
            if figures.is_some_and(|f| ci < f.2) {
                panel_results[ci].push(filled);
            }
        }
        let mut r = acc.finish(m.name());
        r.note = m.take_report();
        r.seconds_per_case = t.elapsed().as_secs_f64() / cases.len().max(1) as f64;
        if let Some((dir, tag, _)) = figures {
            let (g, tr) = acc.depth_histograms();
            figures::histogram(
                &dir.join(format!("{tag}_hist_{mi}_{}.png", slug(&r.method))),
                g,
                tr,
            )?;
        }
        reports.push(r);
    }
    if let Some((dir, tag, n)) = figures {
        for (ci, c) in cases.iter().enumerate().take(n) {
            figures::panel(
                &dir.join(format!("{tag}_panel_{ci}.png")),
                &c.input,
                &c.hole,
                &panel_results[ci],
                &c.truth,
                4.0,
            )?;
        }
    }
    Ok(reports)
}

fn slug(s: &str) -> String {
    s.chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect()
}
