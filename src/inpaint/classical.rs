//! Classical hole filling, the baselines every learned method must beat.

use super::{check_inputs, Inpainter};
use crate::disparity::{neighbours4, Disparity, Mask};
use crate::error::Result;

/// Row-wise background fill, the stereo community's standard hole filler: each run of hole
/// pixels in a row takes the smaller (farther) of the nearest known disparities left and right.
#[derive(Clone, Copy, Debug, Default)]
pub struct RowBackground;

impl Inpainter for RowBackground {
    fn name(&self) -> String {
        "classical:row".into()
    }
    fn inpaint(&self, d: &Disparity, hole: &Mask) -> Result<Disparity> {
        check_inputs(d, hole)?;
        let mut out = d.clone();
        let w = d.width;
        for y in 0..d.height {
            let row = &d.data[y * w..(y + 1) * w];
            let hrow = &hole.data[y * w..(y + 1) * w];
            let orow = &mut out.data[y * w..(y + 1) * w];
            let known = |x: usize| hrow[x] == 0 && row[x] > 0.0;
            let mut x = 0;
            while x < w {
                if hrow[x] == 0 {
                    x += 1;
                    continue;
                }
                let start = x;
                while x < w && hrow[x] != 0 {
                    x += 1;
                }
                let left = (0..start).rev().find(|&i| known(i)).map(|i| row[i]);
                let right = (x..w).find(|&i| known(i)).map(|i| row[i]);
                let v = match (left, right) {
                    (Some(a), Some(b)) => a.min(b),
                    (Some(a), None) | (None, Some(a)) => a,
                    (None, None) => 0.0,
                };
                orow[start..x].fill(v);
            }
        }
        Ok(out)
    }
}

/// Harmonic (Laplace) fill: the hole takes the smoothest surface that meets the known
/// boundary, Δd = 0 inside with Dirichlet data from known neighbours and no flux across
/// invalid pixels. Solved with Jacobi-preconditioned conjugate gradients, started from the
/// row-wise fill.
#[derive(Clone, Copy, Debug)]
pub struct Harmonic {
    /// Relative residual at which CG stops.
    pub tolerance: f64,
    pub max_iterations: usize,
}

impl Default for Harmonic {
    fn default() -> Self {
        Harmonic {
            tolerance: 1e-6,
            max_iterations: 20_000,
        }
    }
}

const NONE: u32 = u32::MAX;

impl Inpainter for Harmonic {
    fn name(&self) -> String {
        "classical:harmonic".into()
    }

    fn inpaint(&self, d: &Disparity, hole: &Mask) -> Result<Disparity> {
        check_inputs(d, hole)?;
        let (w, h) = (d.width, d.height);
        let start = RowBackground.inpaint(d, hole)?;
        let mut out = d.clone();
        // Unknowns reachable from some known pixel; the rest has no data to interpolate.
        let supported = supported_unknowns(d, hole);
        let mut index = vec![NONE; w * h];
        let mut pixels = Vec::new();
        for (i, s) in supported.iter().enumerate() {
            if *s {
                index[i] = pixels.len() as u32;
                pixels.push(i);
            }
        }
        for (i, v) in out.data.iter_mut().enumerate() {
            if hole.data[i] != 0 {
                *v = 0.0;
            }
        }
        let n = pixels.len();
        if n == 0 {
            return Ok(out);
        }
        // Matrix-free system: diag[i]·x_i − Σ x_nb = b_i.
        let mut diag = vec![0f64; n];
        let mut nbrs = vec![[NONE; 4]; n];
        let mut b = vec![0f64; n];
        for (k, &p) in pixels.iter().enumerate() {
            for (j, q) in neighbours4(p, w, h).enumerate() {
                if hole.data[q] != 0 {
                    if index[q] != NONE {
                        diag[k] += 1.0;
                        nbrs[k][j] = index[q];
                    }
                } else if d.data[q] > 0.0 {
                    diag[k] += 1.0;
                    b[k] += d.data[q] as f64;
                }
            }
        }
        let apply = |x: &[f64], y: &mut [f64]| {
            for k in 0..n {
                let mut s = diag[k] * x[k];
                for &j in &nbrs[k] {
                    if j != NONE {
                        s -= x[j as usize];
                    }
                }
                y[k] = s;
            }
        };
        let mut x: Vec<f64> = pixels.iter().map(|&p| start.data[p] as f64).collect();
        let mut r = vec![0f64; n];
        apply(&x, &mut r);
        for k in 0..n {
            r[k] = b[k] - r[k];
        }
        let b_norm = b.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
        let mut z: Vec<f64> = (0..n).map(|k| r[k] / diag[k]).collect();
        let mut p = z.clone();
        let mut rz: f64 = r.iter().zip(&z).map(|(a, b)| a * b).sum();
        let mut ap = vec![0f64; n];
        for _ in 0..self.max_iterations {
            let r_norm = r.iter().map(|v| v * v).sum::<f64>().sqrt();
            if r_norm <= self.tolerance * b_norm {
                break;
            }
            apply(&p, &mut ap);
            let pap: f64 = p.iter().zip(&ap).map(|(a, b)| a * b).sum();
            if pap <= 0.0 {
                break;
            }
            let alpha = rz / pap;
            for k in 0..n {
                x[k] += alpha * p[k];
                r[k] -= alpha * ap[k];
                z[k] = r[k] / diag[k];
            }
            let rz_new: f64 = r.iter().zip(&z).map(|(a, b)| a * b).sum();
            let beta = rz_new / rz;
            rz = rz_new;
            for k in 0..n {
                p[k] = z[k] + beta * p[k];
            }
        }
        for (k, &px) in pixels.iter().enumerate() {
            out.data[px] = x[k].max(0.0) as f32;
        }
        Ok(out)
    }
}

/// Hole pixels 4-connected (through hole pixels) to at least one known pixel.
fn supported_unknowns(d: &Disparity, hole: &Mask) -> Vec<bool> {
    let (w, h) = (d.width, d.height);
    let mut seen = vec![false; w * h];
    let mut stack = Vec::new();
    let is_known = |q: usize| hole.data[q] == 0 && d.data[q] > 0.0;
    for p in 0..w * h {
        if hole.data[p] == 0 {
            continue;
        }
        let touches = neighbours4(p, w, h).any(is_known);
        if touches && !seen[p] {
            seen[p] = true;
            stack.push(p);
        }
    }
    while let Some(p) = stack.pop() {
        for q in neighbours4(p, w, h) {
            if hole.data[q] != 0 && !seen[q] {
                seen[q] = true;
                stack.push(q);
            }
        }
    }
    seen
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane(w: usize, h: usize) -> Disparity {
        let mut d = Disparity::new(w, h);
        for y in 0..h {
            for x in 0..w {
                d.set(x, y, 10.0 + 0.3 * x as f32 + 0.2 * y as f32);
            }
        }
        d
    }

    fn rect_hole(w: usize, h: usize, x0: usize, y0: usize, x1: usize, y1: usize) -> Mask {
        let mut m = Mask::new(w, h);
        for y in y0..y1 {
            for x in x0..x1 {
                m.set(x, y, 255);
            }
        }
        m
    }

    #[test]
    fn harmonic_reproduces_a_linear_ramp_exactly() {
        let d = plane(64, 48);
        let hole = rect_hole(64, 48, 10, 8, 50, 40);
        let mut input = d.clone();
        for (v, m) in input.data.iter_mut().zip(&hole.data) {
            if *m != 0 {
                *v = 0.0;
            }
        }
        let out = Harmonic::default().inpaint(&input, &hole).unwrap();
        let worst = out
            .data
            .iter()
            .zip(&d.data)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(worst < 1e-3, "max error {worst}");
    }

    #[test]
    fn harmonic_leaves_unsupported_holes_invalid() {
        let d = Disparity::new(8, 8); // no valid pixel anywhere
        let hole = rect_hole(8, 8, 2, 2, 6, 6);
        let out = Harmonic::default().inpaint(&d, &hole).unwrap();
        assert!(out.data.iter().all(|v| *v == 0.0));
    }

    #[test]
    fn row_fill_takes_the_background_side() {
        // Foreground 40 px on the left, background 10 px on the right of the hole.
        let mut d = Disparity::filled(10, 1, 40.0);
        for x in 6..10 {
            d.set(x, 0, 10.0);
        }
        let hole = rect_hole(10, 1, 3, 0, 6, 1);
        let out = RowBackground.inpaint(&d, &hole).unwrap();
        assert_eq!(&out.data[3..6], &[10.0, 10.0, 10.0]);
        assert_eq!(out.data[2], 40.0);
    }

    #[test]
    fn constant_is_kept_by_both() {
        let d = Disparity::filled(20, 20, 7.5);
        let hole = rect_hole(20, 20, 5, 5, 15, 15);
        for inp in [&Harmonic::default() as &dyn Inpainter, &RowBackground] {
            let out = inp.inpaint(&d, &hole).unwrap();
            assert!(
                out.data.iter().all(|v| (v - 7.5).abs() < 1e-4),
                "{}",
                inp.name()
            );
        }
    }
}
