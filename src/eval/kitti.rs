//! The real-driving protocol: KITTI frames, input from a stereo matcher, car-sized boxes of
//! static background as holes, LiDAR truth in them.
//!
//! KITTI's truth is accumulated LiDAR scans, sparse (about a fifth of the pixels), except on
//! the cars it annotates, which are fitted CAD models and therefore dense. Dense patches are
//! how the cars are found; boxes must keep off them (and off a margin around them), so every
//! hole hides background whose truth is the scanned surface.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::Case;
use crate::disparity::{neighbours4, Disparity, Mask};

/// Box sizes (px) and count of the protocol.
pub const BOX_W: (usize, usize) = (120, 220);
pub const BOX_H: (usize, usize) = (50, 90);
pub const BOXES: usize = 4;
/// A box needs at least this share of LiDAR truth inside.
pub const MIN_TRUTH: f64 = 0.25;
/// Margin around car blobs, px.
pub const CAR_MARGIN: usize = 12;

/// Pixels whose 5×5 window is at least 95 % valid truth, in 4-connected regions of 400 px or
/// more (the CAD-model cars), dilated by `margin` px (a square).
pub fn car_blobs(truth: &Disparity, margin: usize) -> Mask {
    let (w, h) = (truth.width, truth.height);
    // Integral image of validity.
    let mut sum = vec![0u32; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0;
        for x in 0..w {
            row += (truth.data[y * w + x] > 0.0) as u32;
            sum[(y + 1) * (w + 1) + x + 1] = sum[y * (w + 1) + x + 1] + row;
        }
    }
    let window = |x: usize, y: usize, r: usize| {
        let (x0, y0, x1, y1) = (
            x.saturating_sub(r),
            y.saturating_sub(r),
            (x + r + 1).min(w),
            (y + r + 1).min(h),
        );
        let s = sum[y1 * (w + 1) + x1] + sum[y0 * (w + 1) + x0]
            - sum[y0 * (w + 1) + x1]
            - sum[y1 * (w + 1) + x0];
        (s, ((x1 - x0) * (y1 - y0)) as u32)
    };
    let dense: Vec<bool> = (0..w * h)
        .map(|i| {
            let (s, n) = window(i % w, i / w, 2);
            s * 100 >= n * 95
        })
        .collect();
    let mut blob = vec![false; w * h];
    let mut seen = vec![false; w * h];
    let mut stack = Vec::new();
    let mut region = Vec::new();
    for start in 0..w * h {
        if !dense[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        region.clear();
        while let Some(p) = stack.pop() {
            region.push(p);
            for q in neighbours4(p, w, h) {
                if dense[q] && !seen[q] {
                    seen[q] = true;
                    stack.push(q);
                }
            }
        }
        if region.len() >= 400 {
            for &p in &region {
                blob[p] = true;
            }
        }
    }
    // Dilate: a pixel is in the margin when a blob pixel lies in its (2·margin + 1)² window.
    let mut bsum = vec![0u32; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0;
        for x in 0..w {
            row += blob[y * w + x] as u32;
            bsum[(y + 1) * (w + 1) + x + 1] = bsum[y * (w + 1) + x + 1] + row;
        }
    }
    let mut out = Mask::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let (x0, y0) = (x.saturating_sub(margin), y.saturating_sub(margin));
            let (x1, y1) = ((x + margin + 1).min(w), (y + margin + 1).min(h));
            let s = bsum[y1 * (w + 1) + x1] + bsum[y0 * (w + 1) + x0]
                - bsum[y0 * (w + 1) + x1]
                - bsum[y1 * (w + 1) + x0];
            if s > 0 {
                out.set(x, y, 255);
            }
        }
    }
    out
}

/// For each seed, [`BOXES`] boxes of static background at seeded positions: each
/// [`BOX_W`]×[`BOX_H`] in size, at least [`MIN_TRUTH`] of it with truth, off the car blobs
/// and off the other boxes. `input` is the matcher's disparity; the case's input is it with
/// the boxes removed. Seeds that cannot place all boxes in 5000 tries give fewer.
pub fn box_cases(input: &Disparity, truth: &Disparity, cars: &Mask, seeds: &[u64]) -> Vec<Case> {
    let (w, h) = (truth.width, truth.height);
    let mut out = Vec::new();
    for &seed in seeds {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut hole = Mask::new(w, h);
        let mut placed = 0;
        let mut tries = 0;
        while placed < BOXES && tries < 5000 && w > BOX_W.1 && h > BOX_H.1 {
            tries += 1;
            let bw = rng.random_range(BOX_W.0..=BOX_W.1);
            let bh = rng.random_range(BOX_H.0..=BOX_H.1);
            let (x0, y0) = (rng.random_range(0..=w - bw), rng.random_range(0..=h - bh));
            let px = || (y0..y0 + bh).flat_map(move |y| (x0..x0 + bw).map(move |x| y * w + x));
            if px().any(|i| cars.data[i] != 0 || hole.data[i] != 0) {
                continue;
            }
            let with_truth = px().filter(|&i| truth.data[i] > 0.0).count();
            if (with_truth as f64) < MIN_TRUTH * (bw * bh) as f64 {
                continue;
            }
            for i in px() {
                hole.data[i] = 255;
            }
            placed += 1;
        }
        if placed > 0 {
            out.push(Case {
                input: input.without(&hole),
                hole,
                truth: truth.clone(),
            });
        }
    }
    out
}

/// The matcher's own error in the holes, on the pixels it measured: the floor a fill is
/// measured against (a fill cannot know better than the measurement it replaces, except by
/// luck). Returns `(case with that input as the "fill", truth restricted to measured pixels)`.
pub fn floor_case(input: &Disparity, c: &Case) -> (Disparity, Disparity) {
    let mut truth = c.truth.clone();
    for (t, &v) in truth.data.iter_mut().zip(&input.data) {
        if v <= 0.0 {
            *t = 0.0;
        }
    }
    (input.clone(), truth)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::disparity::Grid;

    /// Sparse truth (every third row) with one dense 40×30 patch.
    fn frame() -> Disparity {
        let (w, h) = (600, 200);
        let mut t = Grid::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let dense = (300..340).contains(&x) && (100..130).contains(&y);
                if dense || (y % 3 == 0 && y > 60) {
                    t.set(x, y, 20.0 + y as f32 * 0.1);
                }
            }
        }
        t
    }

    #[test]
    fn the_dense_patch_is_the_car_and_boxes_keep_off_it_with_enough_truth() {
        let t = frame();
        let cars = car_blobs(&t, CAR_MARGIN);
        assert!(cars.get(320, 115) != 0, "the patch");
        assert!(cars.get(300 - 10, 100 - 10) != 0, "its margin");
        assert!(cars.get(200, 150) == 0, "sparse scan lines are no car");
        let cases = box_cases(&t, &t, &cars, &[1, 2, 3]);
        assert_eq!(cases.len(), 3);
        for c in &cases {
            let holes: Vec<usize> = (0..c.hole.data.len())
                .filter(|&i| c.hole.data[i] != 0)
                .collect();
            assert!(holes.iter().all(|&i| cars.data[i] == 0));
            assert!(
                holes.iter().all(|&i| c.input.data[i] == 0.0),
                "holes are removed"
            );
            let truth = holes.iter().filter(|&&i| t.data[i] > 0.0).count();
            assert!(truth as f64 >= MIN_TRUTH * holes.len() as f64);
            assert!(holes.len() >= BOXES * BOX_W.0 * BOX_H.0);
        }
        assert_ne!(
            cases[0].hole, cases[1].hole,
            "seeds place boxes differently"
        );
    }
}
