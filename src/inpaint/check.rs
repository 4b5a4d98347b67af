//! The ring self-check: per hole region, hide a ring of measured pixels around it, predict
//! the ring with two inpainters, and fill the region with the one that predicted its ring
//! better. A fill that cannot reproduce what was measured next to the hole is unlikely to be
//! right inside it, so the choice needs no ground truth and works on a user's own data.

use std::sync::{Arc, Mutex};

use super::{check_inputs, Inpainter};
use crate::disparity::{Disparity, Mask};
use crate::error::Result;

/// How often each inpainter won, over the regions seen so far.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CheckCounts {
    pub primary: u64,
    pub fallback: u64,
    /// Regions without a measured ring pixel: the primary's fill is kept.
    pub no_ring: u64,
}

pub struct RingCheck {
    pub primary: Arc<dyn Inpainter>,
    pub fallback: Arc<dyn Inpainter>,
    /// Ring width, px (Chebyshev distance from the region).
    pub ring: usize,
    counts: Mutex<CheckCounts>,
}

impl RingCheck {
    pub fn new(primary: Arc<dyn Inpainter>, fallback: Arc<dyn Inpainter>, ring: usize) -> Self {
        RingCheck {
            primary,
            fallback,
            ring,
            counts: Mutex::new(CheckCounts::default()),
        }
    }

    pub fn counts(&self) -> CheckCounts {
        *self.counts.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn counts_mut(&self) -> std::sync::MutexGuard<'_, CheckCounts> {
        self.counts.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// 4-connected regions of the hole: a label per pixel (0 = not in the hole) and the count.
fn regions(hole: &Mask) -> (Vec<u32>, u32) {
    let mut label = Vec::new();
    let n = crate::disparity::label_regions(hole, &mut label);
    (label, n)
}

/// The ring of each region: measured pixels outside the hole within `r` px (Chebyshev) of
/// it, each given to the region that reaches it first (a grassfire from every region at once).
fn rings(d: &Disparity, hole: &Mask, label: &[u32], r: usize) -> Vec<u32> {
    let (w, h) = (d.width, d.height);
    let mut owner = label.to_vec();
    let mut front: Vec<usize> = (0..w * h).filter(|&i| label[i] != 0).collect();
    for _ in 0..r {
        let mut next = Vec::new();
        for &p in &front {
            let (x, y) = ((p % w) as isize, (p / w) as isize);
            for (dx, dy) in [
                (-1, -1),
                (0, -1),
                (1, -1),
                (-1, 0),
                (1, 0),
                (-1, 1),
                (0, 1),
                (1, 1),
            ] {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                    continue;
                }
                let q = ny as usize * w + nx as usize;
                if owner[q] == 0 {
                    owner[q] = owner[p];
                    next.push(q);
                }
            }
        }
        front = next;
    }
    (0..w * h)
        .map(|i| {
            if hole.data[i] == 0 && d.data[i] > 0.0 {
                owner[i]
            } else {
                0
            }
        })
        .collect()
}

impl Inpainter for RingCheck {
    fn name(&self) -> String {
        format!("check:{}", self.primary.name())
    }

    fn inpaint(&self, d: &Disparity, hole: &Mask) -> Result<Disparity> {
        check_inputs(d, hole)?;
        let (label, n) = regions(hole);
        if n == 0 {
            return self.primary.inpaint(d, hole);
        }
        let ring = rings(d, hole, &label, self.ring);
        // Hide the rings and predict them with both.
        let mut test_hole = hole.clone();
        for (t, &o) in test_hole.data.iter_mut().zip(&ring) {
            if o != 0 {
                *t = 255;
            }
        }
        let test_input = d.without(&test_hole);
        let p = self.primary.inpaint(&test_input, &test_hole)?;
        let f = self.fallback.inpaint(&test_input, &test_hole)?;
        // Per region: summed |error| on its ring, and the ring's size.
        let mut err = vec![(0.0f64, 0.0f64, 0usize); n as usize + 1];
        for (i, &k) in ring.iter().enumerate() {
            let k = k as usize;
            if k == 0 {
                continue;
            }
            let t = d.data[i] as f64;
            // An unfilled prediction costs the whole value, as in the evaluation.
            let cost = |v: f32| if v > 0.0 { (v as f64 - t).abs() } else { t };
            err[k].0 += cost(p.data[i]);
            err[k].1 += cost(f.data[i]);
            err[k].2 += 1;
        }
        let use_fallback: Vec<bool> = err.iter().map(|e| e.2 > 0 && e.1 < e.0).collect();
        {
            let mut c = self.counts_mut();
            for e in &err[1..] {
                match (e.2, e.1 < e.0) {
                    (0, _) => c.no_ring += 1,
                    (_, true) => c.fallback += 1,
                    (_, false) => c.primary += 1,
                }
            }
        }
        let mut out = self.primary.inpaint(d, hole)?;
        if use_fallback.iter().any(|&b| b) {
            let fb = self.fallback.inpaint(d, hole)?;
            for i in 0..out.data.len() {
                if use_fallback[label[i] as usize] {
                    out.data[i] = fb.data[i];
                }
            }
        }
        Ok(out)
    }

    fn take_report(&self) -> Option<String> {
        let c = std::mem::take(&mut *self.counts_mut());
        let total = c.primary + c.fallback + c.no_ring;
        Some(format!(
            "self-check over {total} hole regions: {} kept in {}, {} chosen in {}, {} had no \
             measured ring (kept {})",
            self.primary.name(),
            c.primary,
            self.fallback.name(),
            c.fallback,
            c.no_ring,
            self.primary.name()
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::disparity::Grid;
    use crate::inpaint::classical::{Harmonic, RowBackground};

    fn square_hole(w: usize, h: usize, x0: usize, y0: usize, s: usize) -> Mask {
        let mut m = Mask::new(w, h);
        for y in y0..y0 + s {
            for x in x0..x0 + s {
                m.set(x, y, 255);
            }
        }
        m
    }

    #[test]
    fn on_a_slanted_plane_the_fill_that_predicts_the_ring_better_fills_the_region() {
        // d = 10 + 0.3·x: harmonic fill is exact on a plane, the row fill (the farther of the
        // row's two sides) is not.
        let (w, h) = (64, 48);
        let d = Grid::from_vec(
            w,
            h,
            (0..w * h).map(|i| 10.0 + 0.3 * (i % w) as f32).collect(),
        )
        .unwrap();
        let hole = square_hole(w, h, 20, 14, 16);
        let check = RingCheck::new(Arc::new(RowBackground), Arc::new(Harmonic::default()), 6);
        let out = check.inpaint(&d.without(&hole), &hole).unwrap();
        let harmonic = Harmonic::default()
            .inpaint(&d.without(&hole), &hole)
            .unwrap();
        assert_eq!(out, harmonic, "the region takes the harmonic fill");
        assert_eq!(
            check.counts(),
            CheckCounts {
                primary: 0,
                fallback: 1,
                no_ring: 0
            }
        );
    }

    #[test]
    fn a_region_without_measured_ring_keeps_the_primary_fill() {
        // Nothing measured within 3 px of the hole: no ring to judge by.
        let (w, h) = (40, 40);
        let mut d = Grid::filled(w, h, 20.0f32);
        for y in 10..30 {
            for x in 10..30 {
                d.set(x, y, 0.0);
            }
        }
        let hole = square_hole(w, h, 14, 14, 12);
        let check = RingCheck::new(Arc::new(Harmonic::default()), Arc::new(RowBackground), 3);
        let out = check.inpaint(&d, &hole).unwrap();
        let primary = Harmonic::default().inpaint(&d, &hole).unwrap();
        assert_eq!(out, primary);
        assert_eq!(check.counts().no_ring, 1);
        assert!(check
            .take_report()
            .unwrap()
            .contains("1 had no measured ring"));
        assert_eq!(
            check.counts(),
            CheckCounts::default(),
            "taking the report resets it"
        );
    }
}
