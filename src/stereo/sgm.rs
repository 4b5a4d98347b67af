//! Semi-global aggregation (Hirschmüller 2008) along four or eight paths, and the disparity
//! choice.
//!
//! Along each path r the cost L_r(p, d) = C(p, d) + min(L_r(p−r, d), L_r(p−r, d±1) + P1,
//! min_k L_r(p−r, k) + P2) − min_k L_r(p−r, k). The paths (left to right, right to left,
//! top down, bottom up, and optionally the four diagonals) are summed into S, and each pixel
//! takes the d of least S.
//!
//! Costs are `u8` and path costs `u16`, the per-disparity loops run over contiguous slices
//! with no branches, so the compiler vectorises them (16 disparities an AVX2 instruction;
//! the hot functions are compiled for AVX2 as well and chosen at run time).

use rayon::prelude::*;

use super::multiversion;

/// Boundary pads of the path cost vectors: every path cost is far below, and adding P1
/// to it cannot overflow.
const PAD: u16 = 0x3fff;

/// One step along a path. `prev` and `cur` hold D + 2 values, the outer two being [`PAD`];
/// `prev_min` is the least of `prev`. Adds the new path costs to `acc` and returns their least.
/// With `ADD` false the path costs overwrite `acc` (the first path of a frame).
#[inline(always)]
fn step<const ADD: bool>(
    cost: &[u8],
    prev: &[u16],
    prev_min: u16,
    cur: &mut [u16],
    acc: &mut [u16],
    p: (u16, u16),
) -> u16 {
    let d = cost.len();
    let (prev, cur, acc) = (&prev[..d + 2], &mut cur[1..d + 1], &mut acc[..d]);
    let cap = prev_min + p.1;
    let mut new_min = PAD;
    for i in 0..d {
        let m = prev[i + 1]
            .min(prev[i] + p.0)
            .min(prev[i + 2] + p.0)
            .min(cap);
        let l = cost[i] as u16 + m - prev_min;
        cur[i] = l;
        acc[i] = if ADD { acc[i] + l } else { l };
        new_min = new_min.min(l);
    }
    new_min
}

/// A path's first pixel: no predecessor, so its path cost is the matching cost.
fn start(prev: &mut [u16]) -> u16 {
    let n = prev.len();
    prev[1..n - 1].fill(0);
    prev[0] = PAD;
    prev[n - 1] = PAD;
    0
}

/// Both horizontal paths of one row, added to `acc` (W·D).
#[inline(always)]
fn horizontal_row_body(cost: &[u8], acc: &mut [u16], d: usize, p: (u16, u16)) {
    let mut a = vec![0u16; d + 2];
    let mut b = vec![0u16; d + 2];
    b[0] = PAD;
    b[d + 1] = PAD;
    let w = cost.len() / d;
    let mut min = start(&mut a);
    for x in 0..w {
        let r = x * d..(x + 1) * d;
        min = step::<false>(&cost[r.clone()], &a, min, &mut b, &mut acc[r], p);
        std::mem::swap(&mut a, &mut b);
    }
    let mut min = start(&mut a);
    for x in (0..w).rev() {
        let r = x * d..(x + 1) * d;
        min = step::<true>(&cost[r.clone()], &a, min, &mut b, &mut acc[r], p);
        std::mem::swap(&mut a, &mut b);
    }
}

/// Both vertical paths over one stripe of columns: `acc_rows[y]` is the stripe's part of
/// row y of S, starting at column `x0`.
#[inline(always)]
fn vertical_stripe_body(
    cost: &[u8],
    width: usize,
    x0: usize,
    acc_rows: &mut [&mut [u16]],
    d: usize,
    p: (u16, u16),
) {
    let n = acc_rows.first().map_or(0, |r| r.len() / d);
    let stride = d + 2;
    let mut prev = vec![0u16; n * stride];
    let mut cur = vec![0u16; n * stride];
    let mut mins = vec![0u16; n];
    let h = acc_rows.len();
    for order in [false, true] {
        for (x, m) in mins.iter_mut().enumerate() {
            *m = start(&mut prev[x * stride..(x + 1) * stride]);
            cur[x * stride] = PAD;
            cur[x * stride + d + 1] = PAD;
        }
        for i in 0..h {
            let y = if order { h - 1 - i } else { i };
            let row = &cost[(y * width + x0) * d..(y * width + x0 + n) * d];
            let acc = &mut *acc_rows[y];
            for (x, m) in mins.iter_mut().enumerate() {
                let s = x * stride..(x + 1) * stride;
                let r = x * d..(x + 1) * d;
                *m = step::<true>(
                    &row[r.clone()],
                    &prev[s.clone()],
                    *m,
                    &mut cur[s],
                    &mut acc[r],
                    p,
                );
            }
            std::mem::swap(&mut prev, &mut cur);
        }
    }
}

/// One row of the two diagonal paths of a sweep (down or up): path 0 comes from the pixel
/// up-left (down-left when sweeping up), path 1 from up-right. `prev` and `prev_min` hold the
/// previous row's path costs as [x][path][D + 2] and [x][path] (None: this is the first row);
/// this chunk of the row starts at column `x0`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn diagonal_row_body(
    cost: &[u8],
    x0: usize,
    width: usize,
    prev: Option<(&[u16], &[u16])>,
    cur: &mut [u16],
    cur_min: &mut [u16],
    acc: &mut [u16],
    d: usize,
    p: (u16, u16),
) {
    let stride = d + 2;
    let mut zero = vec![0u16; stride];
    start(&mut zero);
    let n = acc.len() / d;
    for j in 0..n {
        let x = x0 + j;
        let c = &cost[j * d..(j + 1) * d];
        let a = &mut acc[j * d..(j + 1) * d];
        for (path, src) in [
            (0usize, x.checked_sub(1)),
            (1, (x + 1 < width).then_some(x + 1)),
        ] {
            let (pv, pm): (&[u16], u16) = match (prev, src) {
                (Some((pv, pm)), Some(sx)) => {
                    let k = sx * 2 + path;
                    (&pv[k * stride..(k + 1) * stride], pm[k])
                }
                _ => (&zero, 0),
            };
            let k = j * 2 + path;
            let out = &mut cur[k * stride..(k + 1) * stride];
            out[0] = PAD;
            out[d + 1] = PAD;
            cur_min[k] = step::<true>(c, pv, pm, out, a, p);
        }
    }
}

/// Adds the four diagonal paths to `acc`: a sweep down and a sweep up, each row split among
/// the threads (a row needs only the row before it).
fn diagonals(cost: &[u8], width: usize, height: usize, d: usize, p: (u16, u16), acc: &mut [u16]) {
    let stride = d + 2;
    let mut prev = vec![0u16; width * 2 * stride];
    let mut cur = vec![0u16; width * 2 * stride];
    let mut prev_min = vec![0u16; width * 2];
    let mut cur_min = vec![0u16; width * 2];
    let chunk = width.div_ceil(rayon::current_num_threads().max(1)).max(1);
    for up in [false, true] {
        for i in 0..height {
            let y = if up { height - 1 - i } else { i };
            let row = y * width * d..(y + 1) * width * d;
            let (crow, arow) = (&cost[row.clone()], &mut acc[row]);
            let prev_ref = (i > 0).then_some((&prev[..], &prev_min[..]));
            arow.par_chunks_mut(chunk * d)
                .zip(cur.par_chunks_mut(chunk * 2 * stride))
                .zip(cur_min.par_chunks_mut(chunk * 2))
                .enumerate()
                .for_each(|(k, ((a, c), m))| {
                    let x0 = k * chunk;
                    let cr = &crow[x0 * d..(x0 * d + a.len())];
                    diagonal_row(cr, x0, width, prev_ref, c, m, a, d, p);
                });
            std::mem::swap(&mut prev, &mut cur);
            std::mem::swap(&mut prev_min, &mut cur_min);
        }
    }
}

/// The disparity choice of one row: winner-take-all with a uniqueness test, parabola sub-pixel
/// refinement, and the right image's winners for the left-right check.
#[inline(always)]
fn choose_row_body(s: &[u16], d: usize, uniqueness: u32, out: &mut RowChoice) {
    let w = s.len() / d;
    out.right.fill(u32::MAX);
    for x in 0..w {
        let px = &s[x * d..(x + 1) * d];
        // Cost and disparity packed in one u32 (cost high), so the arg-min is a plain min that
        // vectorises, ties going to the smaller disparity.
        let key = px
            .iter()
            .enumerate()
            .map(|(k, &v)| (v as u32) << 16 | k as u32)
            .min()
            .unwrap_or(u32::MAX);
        let (best, bd) = ((key >> 16) as u16, (key & 0xffff) as usize);
        // Least cost away from the winner's neighbours.
        let below = px[..bd.saturating_sub(1)].iter().copied().min();
        let above = px.get(bd + 2..).and_then(|r| r.iter().copied().min());
        let second = below.unwrap_or(u16::MAX).min(above.unwrap_or(u16::MAX));
        // The right image's pixel xr = x − k is matched by left x at disparity k. The right
        // arrays are stored mirrored (index w − 1 − xr), so these k are one forward run.
        let n = d.min(x + 1);
        let base = w - 1 - x;
        let right = &mut out.right[base..base + n];
        for (k, (r, &v)) in right.iter_mut().zip(&px[..n]).enumerate() {
            *r = (*r).min((v as u32) << 16 | k as u32);
        }
        out.best[x] = bd as u16;
        out.margin[x] = if second == u16::MAX {
            0.0
        } else {
            (second - best) as f32 / second.max(1) as f32
        };
        let unique = second == u16::MAX
            || (second as u32) * (100 - uniqueness) >= (best as u32) * 100 && second > best;
        out.sub[x] = if !unique || bd == 0 || bd + 1 >= d.min(x + 1) {
            // Out of range at the edges of the search, or ambiguous.
            f32::NAN
        } else {
            let (a, b, c) = (px[bd - 1] as f32, best as f32, px[bd + 1] as f32);
            let den = a + c - 2.0 * b;
            let off = if den > 0.0 {
                (a - c) / (2.0 * den)
            } else {
                0.0
            };
            bd as f32 + off.clamp(-0.5, 0.5)
        };
    }
}

/// Per-row results of [`choose_row_body`].
pub struct RowChoice {
    /// Sub-pixel disparity, NaN where not unique or at the search's edge.
    pub sub: Vec<f32>,
    pub best: Vec<u16>,
    /// (second − best) / second, in [0, 1].
    pub margin: Vec<f32>,
    /// Least cost (high 16 bits) and its disparity (low 16 bits) of the right image's
    /// pixels, mirrored: index w − 1 − xr.
    right: Vec<u32>,
}

impl RowChoice {
    /// The disparity the right image's pixel `xr` chooses (`u16::MAX`: none).
    pub fn right_disparity(&self, xr: usize) -> u16 {
        match self.right[self.right.len() - 1 - xr] {
            u32::MAX => u16::MAX,
            k => (k & 0xffff) as u16,
        }
    }

    pub fn new(width: usize) -> Self {
        RowChoice {
            sub: vec![0.0; width],
            best: vec![0; width],
            margin: vec![0.0; width],
            right: vec![0; width],
        }
    }
}

multiversion!(horizontal_row, horizontal_row_avx2, horizontal_row_body,
    (cost: &[u8], acc: &mut [u16], d: usize, p: (u16, u16)));
multiversion!(vertical_stripe, vertical_stripe_avx2, vertical_stripe_body,
    (cost: &[u8], width: usize, x0: usize, acc_rows: &mut [&mut [u16]], d: usize, p: (u16, u16)));
multiversion!(diagonal_row, diagonal_row_avx2, diagonal_row_body,
    (cost: &[u8], x0: usize, width: usize, prev: Option<(&[u16], &[u16])>, cur: &mut [u16],
     cur_min: &mut [u16], acc: &mut [u16], d: usize, p: (u16, u16)));
multiversion!(choose_row, choose_row_avx2, choose_row_body,
    (s: &[u16], d: usize, uniqueness: u32, out: &mut RowChoice));

/// Sums the path costs of the volume `cost` ([y][x][d], `d` disparities) into `acc` (same
/// layout; overwritten): four paths, or eight with the diagonals.
pub fn aggregate(
    cost: &[u8],
    width: usize,
    d: usize,
    p1: u16,
    p2: u16,
    eight: bool,
    acc: &mut [u16],
) {
    let p = (p1, p2.max(p1));
    acc.par_chunks_mut(width * d)
        .zip(cost.par_chunks(width * d))
        .for_each(|(a, c)| horizontal_row(c, a, d, p));
    // Columns in stripes, one task each; a stripe runs down and then up all rows.
    let stripes = rayon::current_num_threads().max(1) * 2;
    let stripe_w = width.div_ceil(stripes).max(1);
    let mut per_stripe: Vec<Vec<&mut [u16]>> =
        (0..width.div_ceil(stripe_w)).map(|_| Vec::new()).collect();
    for row in acc.chunks_mut(width * d) {
        for (k, part) in row.chunks_mut(stripe_w * d).enumerate() {
            per_stripe[k].push(part);
        }
    }
    per_stripe
        .par_iter_mut()
        .enumerate()
        .for_each(|(k, rows)| vertical_stripe(cost, width, k * stripe_w, rows, d, p));
    if eight {
        diagonals(cost, width, acc.len() / (width * d), d, p, acc);
    }
}

/// Chooses every row's disparities from S (see [`RowChoice`]).
pub fn choose(s: &[u16], width: usize, d: usize, uniqueness: u32) -> Vec<RowChoice> {
    s.par_chunks(width * d)
        .map(|row| {
            let mut c = RowChoice::new(width);
            choose_row(row, d, uniqueness.min(99), &mut c);
            c
        })
        .collect()
}
