//! Classical hole filling, the baselines every learned method must beat.

use rayon::prelude::*;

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
/// invalid pixels. Solved with SSOR-preconditioned conjugate gradients, started from the
/// same problem solved at half the resolution (recursively, down to small holes, which start
/// from the row-wise fill): CG removes the smooth part of the error slowest, and the coarse
/// solution has it already.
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
        let mut start = RowBackground.inpaint(d, hole)?;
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
        if n >= COARSE_MIN_UNKNOWNS && w >= 16 && h >= 16 {
            coarse_start(self, d, hole, &pixels, &mut start)?;
        }
        // Separate hole regions are separate systems: solved side by side. From here on
        // `index` numbers each pixel within its own region.
        let parts = components(&pixels, &index, hole, w, h);
        for part in &parts {
            for (k, &p) in part.iter().enumerate() {
                index[p] = k as u32;
            }
        }
        let solved: Vec<Vec<f64>> = parts
            .par_iter()
            .map(|part| self.solve(d, hole, part, &index, &start))
            .collect();
        for (part, x) in parts.iter().zip(&solved) {
            for (&px, v) in part.iter().zip(x) {
                out.data[px] = v.max(0.0) as f32;
            }
        }
        Ok(out)
    }
}

/// Relaxation factor of the SSOR preconditioner: near the best for car-sized holes, where it
/// takes CG a small fraction of the iterations Jacobi's needed (RESULTS.md).
const SSOR_OMEGA: f64 = 1.8;

impl Harmonic {
    /// Conjugate gradients, preconditioned by symmetric successive over-relaxation, on one
    /// 4-connected set of unknown `pixels` (sorted; the Laplace equation with the measured
    /// neighbours as boundary values), from `start`. `local[p]` is p's position in `pixels`.
    fn solve(
        &self,
        d: &Disparity,
        hole: &Mask,
        pixels: &[usize],
        local: &[u32],
        start: &Disparity,
    ) -> Vec<f64> {
        let (w, h) = (d.width, d.height);
        let n = pixels.len();
        // Matrix-free system: diag[i]·x_i − Σ x_nb = b_i. The neighbours before a pixel (in
        // row order) are the lower triangle, those after it the upper one. A missing neighbour
        // points at slot `n`, which every vector read through them keeps at 0, so the loops
        // have no branch.
        let zero_slot = n as u32;
        let mut diag = vec![0f64; n];
        let mut lower = vec![[zero_slot; 2]; n];
        let mut upper = vec![[zero_slot; 2]; n];
        let mut b = vec![0f64; n];
        for (k, &p) in pixels.iter().enumerate() {
            let (mut nl, mut nu) = (0, 0);
            for q in neighbours4(p, w, h) {
                if hole.data[q] != 0 {
                    let j = local[q];
                    if j != NONE {
                        diag[k] += 1.0;
                        if (j as usize) < k {
                            lower[k][nl] = j;
                            nl += 1;
                        } else {
                            upper[k][nu] = j;
                            nu += 1;
                        }
                    }
                } else if d.data[q] > 0.0 {
                    diag[k] += 1.0;
                    b[k] += d.data[q] as f64;
                }
            }
        }
        let apply = |x: &[f64], y: &mut [f64]| {
            for (k, yk) in y.iter_mut().enumerate() {
                let ([a, b], [c, e]) = (lower[k], upper[k]);
                let s = (x[a as usize] + x[b as usize]) + (x[c as usize] + x[e as usize]);
                *yk = diag[k] * x[k] - s;
            }
        };
        // z = M⁻¹ r with M = (D/ω − L)(D/ω)⁻¹(D/ω − U), L and U the couplings to the
        // neighbours before and after: a forward sweep, then a backward one (M's constant
        // factor is left out; it does not change CG's iterates).
        let relax: Vec<f64> = diag.iter().map(|v| SSOR_OMEGA / v).collect();
        let mut sweep = vec![0f64; n + 1];
        let mut precondition = |r: &[f64], z: &mut [f64]| {
            for k in 0..n {
                let [a, b] = lower[k];
                sweep[k] = relax[k] * (r[k] + sweep[a as usize] + sweep[b as usize]);
            }
            for k in (0..n).rev() {
                let [a, b] = upper[k];
                z[k] = sweep[k] + relax[k] * (z[a as usize] + z[b as usize]);
            }
        };
        let mut x: Vec<f64> = pixels.iter().map(|&p| start.data[p] as f64).collect();
        x.push(0.0);
        let mut r = vec![0f64; n];
        apply(&x, &mut r);
        for (rk, bk) in r.iter_mut().zip(&b) {
            *rk = bk - *rk;
        }
        let b_norm = dot(&b, &b).sqrt().max(1e-12);
        let mut z = vec![0f64; n + 1];
        precondition(&r, &mut z);
        let mut p = z.clone();
        let mut rz = dot(&r, &z[..n]);
        let mut ap = vec![0f64; n];
        for _ in 0..self.max_iterations {
            if dot(&r, &r).sqrt() <= self.tolerance * b_norm {
                break;
            }
            apply(&p, &mut ap);
            let pap = dot(&p[..n], &ap);
            if pap <= 0.0 {
                break;
            }
            let alpha = rz / pap;
            for ((xk, rk), (pk, apk)) in x.iter_mut().zip(r.iter_mut()).zip(p.iter().zip(&ap)) {
                *xk += alpha * pk;
                *rk -= alpha * apk;
            }
            precondition(&r, &mut z);
            let rz_new = dot(&r, &z[..n]);
            let beta = rz_new / rz;
            rz = rz_new;
            for (pk, zk) in p.iter_mut().zip(&z[..n]) {
                *pk = zk + beta * *pk;
            }
        }
        x.truncate(n);
        x
    }
}

/// Σ a·b in four partial sums, which the compiler can keep in vector registers (one running
/// sum would chain every addition on the one before).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut s = [0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for j in 0..4 {
            s[j] += x[j] * y[j];
        }
    }
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}

/// The unknown `pixels` (indexed by `index`) in 4-connected sets.
fn components(pixels: &[usize], index: &[u32], hole: &Mask, w: usize, h: usize) -> Vec<Vec<usize>> {
    let mut seen = vec![false; pixels.len()];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for (k0, &p0) in pixels.iter().enumerate() {
        if seen[k0] {
            continue;
        }
        seen[k0] = true;
        stack.push(p0);
        let mut part = Vec::new();
        while let Some(p) = stack.pop() {
            part.push(p);
            for q in neighbours4(p, w, h) {
                if hole.data[q] != 0 && index[q] != NONE && !seen[index[q] as usize] {
                    seen[index[q] as usize] = true;
                    stack.push(q);
                }
            }
        }
        part.sort_unstable();
        out.push(part);
    }
    out
}

/// Holes smaller than this start from the row-wise fill instead of a coarser solution.
const COARSE_MIN_UNKNOWNS: usize = 1024;

/// Overwrites `start` at the unknown `pixels` with the problem solved at half resolution and
/// interpolated back: a 2×2 block is unknown when it holds a hole pixel, else it takes the
/// mean of its measured pixels.
fn coarse_start(
    solver: &Harmonic,
    d: &Disparity,
    hole: &Mask,
    pixels: &[usize],
    start: &mut Disparity,
) -> Result<()> {
    let (w, h) = (d.width, d.height);
    let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
    let mut cd = Disparity::new(cw, ch);
    let mut chole = Mask::new(cw, ch);
    for cy in 0..ch {
        for cx in 0..cw {
            let (mut sum, mut k, mut in_hole) = (0.0f32, 0, false);
            for y in 2 * cy..(2 * cy + 2).min(h) {
                for x in 2 * cx..(2 * cx + 2).min(w) {
                    let i = y * w + x;
                    if hole.data[i] != 0 {
                        in_hole = true;
                    } else if d.data[i] > 0.0 {
                        sum += d.data[i];
                        k += 1;
                    }
                }
            }
            if in_hole {
                chole.set(cx, cy, 255);
            } else if k > 0 {
                cd.set(cx, cy, sum / k as f32);
            }
        }
    }
    // The coarse solve only seeds the fine one, which reaches the full tolerance anyway.
    let coarse = Harmonic {
        tolerance: solver.tolerance.max(1e-4),
        ..*solver
    }
    .inpaint(&cd, &chole)?;
    for &p in pixels {
        let (x, y) = (p % w, p / w);
        // Bilinear over the coarse pixels that have a value.
        let fx = ((x as f32 + 0.5) / 2.0 - 0.5).clamp(0.0, (cw - 1) as f32);
        let fy = ((y as f32 + 0.5) / 2.0 - 0.5).clamp(0.0, (ch - 1) as f32);
        let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(cw - 1), (y0 + 1).min(ch - 1));
        let (tx, ty) = (fx - x0 as f32, fy - y0 as f32);
        let (mut acc, mut wsum) = (0.0f32, 0.0f32);
        for (cx, cy, wt) in [
            (x0, y0, (1.0 - tx) * (1.0 - ty)),
            (x1, y0, tx * (1.0 - ty)),
            (x0, y1, (1.0 - tx) * ty),
            (x1, y1, tx * ty),
        ] {
            let v = coarse.get(cx, cy);
            if v > 0.0 && wt > 0.0 {
                acc += wt * v;
                wsum += wt;
            }
        }
        if wsum > 0.0 {
            start.data[p] = acc / wsum;
        }
    }
    Ok(())
}

/// Hole pixels 4-connected (through hole pixels) to at least one known pixel.
fn supported_unknowns(d: &Disparity, hole: &Mask) -> Vec<bool> {
    let (w, h) = (d.width, d.height);
    let mut seen = vec![false; w * h];
    let mut stack = Vec::new();
    let is_known = |q: usize| hole.data[q] == 0 && d.data[q] > 0.0;
    for (p, s) in seen.iter_mut().enumerate() {
        if hole.data[p] == 0 {
            continue;
        }
        if !*s && neighbours4(p, w, h).any(is_known) {
            *s = true;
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

/// Telea's fast-marching inpainting (A. Telea, "An image inpainting technique based on the
/// fast marching method", J. Graphics Tools 9(1), 2004): the hole is filled from its boundary
/// inwards in order of arrival time T of the eikonal front |∇T| = 1; each pixel takes a
/// weighted average of the first-order extrapolations I(q) + ∇I(q)·(p − q) of the known
/// pixels q within `radius`, weighted by direction (along ∇T), distance and level-set
/// proximity. Invalid pixels outside the hole are neither sources nor filled. Each estimate is
/// clamped to the range of its source values (a stability safeguard for disparity, whose
/// gradients across object edges are large).
#[derive(Clone, Copy, Debug)]
pub struct Telea {
    pub radius: f32,
}

impl Default for Telea {
    fn default() -> Self {
        Telea { radius: 5.0 }
    }
}

const KNOWN: u8 = 0;
const BAND: u8 = 1;
const INSIDE: u8 = 2;

#[derive(PartialEq)]
struct Front(f32, usize);
impl Eq for Front {}
impl PartialOrd for Front {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Front {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        // Min-heap on arrival time, ties by pixel index for determinism.
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
    }
}

/// Solves the eikonal update from two neighbours (Telea's `solve`).
fn solve(t: &[f32], flag: &[u8], a: Option<usize>, b: Option<usize>) -> f32 {
    let known = |i: Option<usize>| i.filter(|&i| flag[i] != INSIDE).map(|i| t[i]);
    match (known(a), known(b)) {
        (Some(t1), Some(t2)) => {
            let r = 2.0 - (t1 - t2) * (t1 - t2);
            if r > 0.0 {
                let s = (t1 + t2 + r.sqrt()) * 0.5;
                if s >= t1 && s >= t2 {
                    return s;
                }
            }
            t1.min(t2) + 1.0
        }
        (Some(t1), None) | (None, Some(t1)) => t1 + 1.0,
        (None, None) => f32::INFINITY,
    }
}

impl Inpainter for Telea {
    fn name(&self) -> String {
        "classical:telea".into()
    }

    fn inpaint(&self, d: &Disparity, hole: &Mask) -> Result<Disparity> {
        check_inputs(d, hole)?;
        let (w, h) = (d.width, d.height);
        let mut out = d.clone();
        // Pixels with a value the front can draw on.
        let mut has_value: Vec<bool> = (0..w * h)
            .map(|i| hole.data[i] == 0 && d.data[i] > 0.0)
            .collect();
        let mut flag: Vec<u8> = hole
            .data
            .iter()
            .map(|m| if *m != 0 { INSIDE } else { KNOWN })
            .collect();
        let mut t = vec![0f32; w * h];
        let mut heap = std::collections::BinaryHeap::new();
        for p in 0..w * h {
            if flag[p] == INSIDE {
                out.data[p] = 0.0;
                t[p] = f32::INFINITY;
            }
        }
        // The initial band: known pixels with a value next to the hole.
        for p in 0..w * h {
            if flag[p] == KNOWN && has_value[p] && neighbours4(p, w, h).any(|q| flag[q] == INSIDE) {
                flag[p] = BAND;
                heap.push(Front(0.0, p));
            }
        }
        let r = self.radius.max(1.0);
        let ri = r.ceil() as i64;
        while let Some(Front(_, p)) = heap.pop() {
            if flag[p] == KNOWN {
                continue;
            }
            flag[p] = KNOWN;
            for q in neighbours4(p, w, h) {
                if flag[q] != INSIDE {
                    continue;
                }
                let (x, y) = ((q % w) as i64, (q / w) as i64);
                let at = |dx: i64, dy: i64| -> Option<usize> {
                    let (nx, ny) = (x + dx, y + dy);
                    (nx >= 0 && ny >= 0 && nx < w as i64 && ny < h as i64)
                        .then(|| ny as usize * w + nx as usize)
                };
                let tq = solve(&t, &flag, at(0, -1), at(-1, 0))
                    .min(solve(&t, &flag, at(0, 1), at(-1, 0)))
                    .min(solve(&t, &flag, at(0, -1), at(1, 0)))
                    .min(solve(&t, &flag, at(0, 1), at(1, 0)));
                t[q] = tq;
                // ∇T at q by central/one-sided differences over non-inside neighbours.
                let grad_t = |a: Option<usize>, b: Option<usize>| -> f32 {
                    let ok =
                        |i: Option<usize>| i.filter(|&i| flag[i] != INSIDE && t[i].is_finite());
                    match (ok(a), ok(b)) {
                        (Some(a), Some(b)) => (t[b] - t[a]) * 0.5,
                        (Some(a), None) => tq - t[a],
                        (None, Some(b)) => t[b] - tq,
                        _ => 0.0,
                    }
                };
                let (gx, gy) = (grad_t(at(-1, 0), at(1, 0)), grad_t(at(0, -1), at(0, 1)));
                let (mut num, mut den) = (0f64, 0f64);
                let (mut lo, mut hi) = (f32::MAX, f32::MIN);
                for dy in -ri..=ri {
                    for dx in -ri..=ri {
                        let Some(k) = at(dx, dy) else { continue };
                        if !has_value[k] || flag[k] == INSIDE {
                            continue;
                        }
                        let dist2 = (dx * dx + dy * dy) as f32;
                        if dist2 > r * r || dist2 == 0.0 {
                            continue;
                        }
                        // Vector from the source k to the target q.
                        let (vx, vy) = (-dx as f32, -dy as f32);
                        let dir = ((vx * gx + vy * gy) / dist2.sqrt()).abs().max(1e-6);
                        let dst = 1.0 / dist2;
                        let lev = 1.0 / (1.0 + (t[k] - tq).abs());
                        let wgt = (dir * dst * lev) as f64;
                        // First-order extrapolation with the source's gradient where known.
                        let (kx, ky) = ((k % w) as i64, (k / w) as i64);
                        let val = |ax: i64, ay: i64| -> Option<f32> {
                            let (nx, ny) = (kx + ax, ky + ay);
                            if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                                return None;
                            }
                            let i = ny as usize * w + nx as usize;
                            has_value[i].then(|| out.data[i])
                        };
                        let c = out.data[k];
                        let diff = |m: Option<f32>, pl: Option<f32>| match (m, pl) {
                            (Some(a), Some(b)) => (b - a) * 0.5,
                            (None, Some(b)) => b - c,
                            (Some(a), None) => c - a,
                            (None, None) => 0.0,
                        };
                        let (ix, iy) = (diff(val(-1, 0), val(1, 0)), diff(val(0, -1), val(0, 1)));
                        let v = c + ix * vx + iy * vy;
                        lo = lo.min(c);
                        hi = hi.max(c);
                        num += wgt * v as f64;
                        den += wgt;
                    }
                }
                if den > 0.0 {
                    // Safeguard: the extrapolation stays within its sources' range, so a
                    // gradient taken across a depth edge cannot run away as the front advances.
                    out.data[q] = ((num / den) as f32).clamp(lo, hi).max(0.0);
                    has_value[q] = out.data[q] > 0.0;
                }
                flag[q] = BAND;
                heap.push(Front(tq, q));
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::disparity::Grid;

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

    /// `d` with the hole's pixels removed, as an inpainter receives it.
    fn punch(d: &Disparity, hole: &Mask) -> Disparity {
        d.without(hole)
    }

    fn max_abs_diff(a: &Disparity, b: &Disparity) -> f32 {
        a.data
            .iter()
            .zip(&b.data)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    }

    #[test]
    fn harmonic_reproduces_a_plane_exactly_through_a_hole_large_enough_for_the_coarse_start() {
        // 60×40 = 2400 unknowns: above COARSE_MIN_UNKNOWNS, so the solve starts from the
        // half-resolution solution; the result is the plane all the same.
        let (w, h) = (120, 80);
        let plane = |x: usize, y: usize| 20.0 + 0.11 * x as f32 - 0.07 * y as f32;
        let d = Grid::from_vec(w, h, (0..w * h).map(|i| plane(i % w, i / w)).collect()).unwrap();
        let mut hole = Mask::new(w, h);
        for y in 20..60 {
            for x in 30..90 {
                hole.set(x, y, 255);
            }
        }
        assert!(hole.count() >= COARSE_MIN_UNKNOWNS);
        let out = Harmonic::default()
            .inpaint(&d.without(&hole), &hole)
            .unwrap();
        for y in 20..60 {
            for x in 30..90 {
                assert!((out.get(x, y) - plane(x, y)).abs() < 1e-3, "({x},{y})");
            }
        }
    }

    #[test]
    fn harmonic_fill_is_the_mean_of_its_neighbours_in_every_region_with_invalid_pixels_as_walls() {
        // Two hole regions, one L-shaped and large enough for the coarse start, one small,
        // on a curved field with a column of invalid pixels running past both.
        let (w, h) = (96, 64);
        let field = |x: usize, y: usize| 30.0 + 6.0 * (x as f32 / 9.0).sin() + 0.2 * y as f32;
        let mut d =
            Grid::from_vec(w, h, (0..w * h).map(|i| field(i % w, i / w)).collect()).unwrap();
        let mut hole = Mask::new(w, h);
        for y in 6..58 {
            for x in 8..40 {
                if x < 20 || y > 40 {
                    hole.set(x, y, 255);
                }
            }
        }
        for y in 10..22 {
            for x in 60..75 {
                hole.set(x, y, 255);
            }
        }
        for y in 0..h {
            if hole.get(30, y) == 0 {
                d.set(30, y, 0.0);
            }
            if hole.get(66, y) == 0 {
                d.set(66, y, 0.0);
            }
        }
        let out = Harmonic {
            tolerance: 1e-10,
            ..Default::default()
        }
        .inpaint(&d.without(&hole), &hole)
        .unwrap();
        for y in 0..h {
            for x in 0..w {
                let p = y * w + x;
                if hole.data[p] == 0 {
                    continue;
                }
                let known: Vec<f32> = neighbours4(p, w, h)
                    .filter(|&q| hole.data[q] != 0 || d.data[q] > 0.0)
                    .map(|q| out.data[q])
                    .collect();
                let mean = known.iter().sum::<f32>() / known.len() as f32;
                assert!(
                    (out.data[p] - mean).abs() < 1e-3,
                    "({x},{y}): {} against {mean}",
                    out.data[p]
                );
            }
        }
    }

    #[test]
    fn harmonic_reproduces_a_linear_ramp_exactly() {
        let d = plane(64, 48);
        let hole = rect_hole(64, 48, 10, 8, 50, 40);
        let input = punch(&d, &hole);
        let out = Harmonic::default().inpaint(&input, &hole).unwrap();
        let worst = max_abs_diff(&out, &d);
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
    fn telea_continues_a_linear_ramp_closely() {
        let d = plane(64, 48);
        let hole = rect_hole(64, 48, 20, 14, 44, 34);
        let input = punch(&d, &hole);
        let out = Telea::default().inpaint(&input, &hole).unwrap();
        let worst = max_abs_diff(&out, &d);
        // First-order extrapolation reproduces a plane up to the weighting's small bias.
        assert!(worst < 0.05 * 10.0, "max error {worst}");
        assert!(out.data.iter().all(|v| *v > 0.0));
    }

    #[test]
    fn telea_keeps_a_step_sharp_where_each_side_continues_itself() {
        // Left half 10 px, right half 30 px; a thin vertical hole on each side of the step.
        let mut d = Disparity::new(40, 20);
        for y in 0..20 {
            for x in 0..40 {
                d.set(x, y, if x < 20 { 10.0 } else { 30.0 });
            }
        }
        let mut hole = rect_hole(40, 20, 8, 5, 12, 15);
        for y in 5..15 {
            for x in 28..32 {
                hole.set(x, y, 255);
            }
        }
        let out = Telea::default().inpaint(&d, &hole).unwrap();
        for y in 5..15 {
            assert!((out.get(10, y) - 10.0).abs() < 1e-3 && (out.get(30, y) - 30.0).abs() < 1e-3);
        }
    }

    #[test]
    fn constant_is_kept_by_all() {
        let d = Disparity::filled(20, 20, 7.5);
        let hole = rect_hole(20, 20, 5, 5, 15, 15);
        for inp in [
            &Harmonic::default() as &dyn Inpainter,
            &RowBackground,
            &Telea::default(),
        ] {
            let out = inp.inpaint(&d, &hole).unwrap();
            assert!(
                out.data.iter().all(|v| (v - 7.5).abs() < 1e-4),
                "{}",
                inp.name()
            );
        }
    }
}
