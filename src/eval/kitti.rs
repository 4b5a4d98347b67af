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
use crate::disparity::{dilate, neighbours4, Disparity, Mask};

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
    dilate(&dense_blobs(truth), margin)
}

/// The cars themselves: [`car_blobs`] without the margin.
pub fn dense_blobs(truth: &Disparity) -> Mask {
    let (w, h) = (truth.width, truth.height);
    let valid: Vec<bool> = truth.data.iter().map(|&v| v > 0.0).collect();
    let dense: Vec<bool> = {
        let sum = integral(&valid, w, h);
        (0..w * h)
            .map(|i| {
                let (s, n) = window_sum(&sum, w, h, i % w, i / w, 2);
                s * 100 >= n * 95
            })
            .collect()
    };
    let mut out = Mask::new(w, h);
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
                out.data[p] = 255;
            }
        }
    }
    out
}

fn integral(v: &[bool], w: usize, h: usize) -> Vec<u32> {
    let mut sum = vec![0u32; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0;
        for x in 0..w {
            row += v[y * w + x] as u32;
            sum[(y + 1) * (w + 1) + x + 1] = sum[y * (w + 1) + x + 1] + row;
        }
    }
    sum
}

/// (count of set pixels, pixels) in the window of radius `r` around (x, y), clipped.
fn window_sum(sum: &[u32], w: usize, h: usize, x: usize, y: usize, r: usize) -> (u32, u32) {
    let (x0, y0) = (x.saturating_sub(r), y.saturating_sub(r));
    let (x1, y1) = ((x + r + 1).min(w), (y + r + 1).min(h));
    let s = sum[y1 * (w + 1) + x1] + sum[y0 * (w + 1) + x0]
        - sum[y0 * (w + 1) + x1]
        - sum[y1 * (w + 1) + x0];
    (s, ((x1 - x0) * (y1 - y0)) as u32)
}

/// Object removal on a real frame: the cars (with their margin) are the hole.
pub struct ObjectRemoval {
    pub case: Case,
    /// The cars without margin, with their CAD-model disparity.
    pub cars: Mask,
    /// The road's v-disparity line d = a·v + b, fitted to the truth below and beside the cars.
    pub road: Option<(f64, f64)>,
}

/// How a fill of [`ObjectRemoval`] behaves.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct RemovalFigures {
    /// Share of the fill over the car's own silhouette that lies more than 1 px in front of
    /// the car's CAD-model disparity there: impossible backgrounds, since the car hid them.
    pub in_front: f64,
    /// The same over the whole hole, margin included, where each margin pixel is compared
    /// with the nearest car column's largest disparity. The road below a car is nearer than
    /// the car and counts as "in front" there, so a perfect fill scores above 0 (the truth
    /// row of the report shows how much).
    pub in_front_with_margin: f64,
    /// Filled pixels over the car's silhouette (the denominator of `in_front`).
    pub filled_on_car: usize,
    /// Mean |fill − road line| over the hole's lower quarter (where the road continues).
    pub road_deviation_px: Option<f64>,
    pub filled_pixels: usize,
}

pub fn object_removal(input: &Disparity, truth: &Disparity) -> Option<ObjectRemoval> {
    let cars = dense_blobs(truth);
    if cars.count() == 0 {
        return None;
    }
    let hole = dilate(&cars, CAR_MARGIN);
    let (w, h) = (truth.width, truth.height);
    // Road around the cars: truth pixels in the cars' columns (± 60 px), from the cars' middle
    // row down, outside the hole.
    let (mut xs, mut ys) = ((usize::MAX, 0), (usize::MAX, 0));
    for i in 0..w * h {
        if cars.data[i] != 0 {
            let (x, y) = (i % w, i / w);
            xs = (xs.0.min(x), xs.1.max(x));
            ys = (ys.0.min(y), ys.1.max(y));
        }
    }
    let (x0, x1) = (xs.0.saturating_sub(60), (xs.1 + 60).min(w - 1));
    let y_mid = (ys.0 + ys.1) / 2;
    let (mut n, mut sv, mut sd, mut svv, mut svd) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for y in y_mid..h {
        for x in x0..=x1 {
            let i = y * w + x;
            let d = truth.data[i] as f64;
            if hole.data[i] == 0 && d > 0.0 {
                let v = y as f64;
                n += 1.0;
                sv += v;
                sd += d;
                svv += v * v;
                svd += v * d;
            }
        }
    }
    let den = n * svv - sv * sv;
    let road = (n >= 50.0 && den.abs() > 1e-9).then(|| {
        let a = (n * svd - sv * sd) / den;
        (a, (sd - a * sv) / n)
    });
    Some(ObjectRemoval {
        case: Case {
            input: input.without(&hole),
            hole,
            truth: truth.clone(),
        },
        cars,
        road,
    })
}

impl ObjectRemoval {
    pub fn figures(&self, filled: &Disparity) -> RemovalFigures {
        let (w, h) = (filled.width, filled.height);
        let t = &self.case.truth;
        // The car's disparity near each hole pixel: its own CAD value inside the car, the
        // largest car value of the column (or the nearest car column) in the margin.
        let mut col_max = vec![0f32; w];
        for i in 0..w * h {
            if self.cars.data[i] != 0 {
                col_max[i % w] = col_max[i % w].max(t.data[i]);
            }
        }
        // Margin columns beside a car take its nearest column's value.
        let own = col_max.clone();
        for (x, c) in col_max.iter_mut().enumerate() {
            if *c == 0.0 {
                let near = (1..=CAR_MARGIN).find_map(|k| {
                    let l = x.checked_sub(k).map(|j| own[j]).filter(|v| *v > 0.0);
                    l.or_else(|| own.get(x + k).copied().filter(|v| *v > 0.0))
                });
                *c = near.unwrap_or(0.0);
            }
        }
        let (mut filled_px, mut front) = (0usize, 0usize);
        let (mut on_car, mut front_on_car) = (0usize, 0usize);
        let (mut dev, mut dn) = (0.0, 0usize);
        let rows: Vec<usize> = (0..h)
            .filter(|&y| (0..w).any(|x| self.case.hole.get(x, y) != 0))
            .collect();
        let lower = rows.first().zip(rows.last()).map(|(a, b)| b - (b - a) / 4);
        for i in 0..w * h {
            if self.case.hole.data[i] == 0 || filled.data[i] <= 0.0 {
                continue;
            }
            filled_px += 1;
            let silhouette = self.cars.data[i] != 0;
            let car = if silhouette {
                t.data[i]
            } else {
                col_max[i % w]
            };
            let ahead = car > 0.0 && filled.data[i] > car + 1.0;
            front += ahead as usize;
            if silhouette {
                on_car += 1;
                front_on_car += ahead as usize;
            }
            if let (Some((a, b)), Some(l)) = (self.road, lower) {
                let y = i / w;
                if y >= l {
                    dev += (filled.data[i] as f64 - (a * y as f64 + b)).abs();
                    dn += 1;
                }
            }
        }
        RemovalFigures {
            in_front: front_on_car as f64 / on_car.max(1) as f64,
            in_front_with_margin: front as f64 / filled_px.max(1) as f64,
            filled_on_car: on_car,
            road_deviation_px: (dn > 0).then(|| dev / dn as f64),
            filled_pixels: filled_px,
        }
    }
}

/// For each seed, [`BOXES`] boxes of static background at seeded positions: each
/// [`BOX_W`]×[`BOX_H`] in size, at least [`MIN_TRUTH`] of it with truth, off the car blobs
/// and off the other boxes. `input` is the matcher's disparity; the case's input is it with
/// the boxes removed. Seeds that cannot place all boxes in 5000 tries give fewer.
pub fn box_cases(input: &Disparity, truth: &Disparity, cars: &Mask, seeds: &[u64]) -> Vec<Case> {
    let (w, h) = (truth.width, truth.height);
    let mut out = Vec::new();
    for &seed in seeds {
        if w <= BOX_W.1 || h <= BOX_H.1 {
            break;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let draw = || {
            let bw = rng.random_range(BOX_W.0..=BOX_W.1);
            let bh = rng.random_range(BOX_H.0..=BOX_H.1);
            (
                rng.random_range(0..=w - bw),
                rng.random_range(0..=h - bh),
                bw,
                bh,
            )
        };
        let (hole, placed) = super::place_boxes((w, h), BOXES, 5000, draw, |px| {
            let with_truth = px.iter().filter(|&&i| truth.data[i] > 0.0).count();
            !px.iter().any(|&i| cars.data[i] != 0)
                && with_truth as f64 >= MIN_TRUTH * px.len() as f64
        });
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
    fn removing_the_car_measures_fills_in_front_of_it_and_the_road_under_it() {
        // The dense patch (the car, disparity 30) on sparse scan lines of a road whose
        // disparity grows by 0.1 px a row.
        let (w, h) = (600, 200);
        let mut t = Grid::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let car = (300..340).contains(&x) && (100..130).contains(&y);
                if car {
                    t.set(x, y, 30.0);
                } else if y % 3 == 0 && y > 60 {
                    t.set(x, y, 0.1 * y as f32);
                }
            }
        }
        let o = object_removal(&t, &t).expect("a car");
        let (a, b) = o.road.expect("road around the car");
        assert!((a - 0.1).abs() < 1e-6 && b.abs() < 1e-4, "{a} {b}");
        // A fill that continues the road is behind the car everywhere and on the road line.
        let mut road = t.clone();
        for i in 0..w * h {
            if o.case.hole.data[i] != 0 {
                road.data[i] = 0.1 * (i / w) as f32;
            }
        }
        let f = o.figures(&road);
        assert_eq!(f.in_front, 0.0);
        assert_eq!(f.in_front_with_margin, 0.0);
        assert_eq!(f.filled_on_car, o.cars.count(), "every car pixel is filled");
        assert!(f.road_deviation_px.unwrap() < 1e-4);
        // Nearer ground in the margin below the car (as the road in front of a car is) counts
        // only in the margin figure: nothing there was hidden by the car.
        let mut near_ground = road.clone();
        for y in 130..142 {
            for x in 300..340 {
                near_ground.set(x, y, 35.0);
            }
        }
        let f = o.figures(&near_ground);
        assert_eq!(f.in_front, 0.0);
        assert!(f.in_front_with_margin > 0.0);
        // A fill that paints the car back in (+5 px) is in front of it.
        let mut blob = t.clone();
        for i in 0..w * h {
            if o.case.hole.data[i] != 0 {
                blob.data[i] = 35.0;
            }
        }
        let f = o.figures(&blob);
        assert_eq!(f.in_front, 1.0);
        assert_eq!(f.in_front_with_margin, 1.0);
        assert!(f.road_deviation_px.unwrap() > 20.0);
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
