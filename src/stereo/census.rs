//! Census transform and the matching-cost volume.
//!
//! Each pixel becomes a bit string: one bit per neighbour in a 9×7 window, set where the
//! neighbour is darker than the centre. The cost of matching left pixel x with right pixel
//! x − d is the Hamming distance of their strings (0..=62). Census depends only on the order
//! of grey levels, so gain and offset differences between the cameras cost nothing.

use rayon::prelude::*;

use super::multiversion;

use crate::disparity::Grid;

/// Half the window's width and height (9×7: 62 neighbours, fits a `u64`).
const HALF_W: isize = 4;
const HALF_H: isize = 3;

/// Largest cost: every neighbour bit differs.
pub const MAX_COST: u8 = ((2 * HALF_W + 1) * (2 * HALF_H + 1) - 1) as u8;

/// Census strings of a grey image, the window clamped at the borders. Computed a row at a
/// time, one neighbour offset across the whole row at once, so the comparisons vectorise.
pub fn census(img: &Grid<u16>) -> Vec<u64> {
    let (w, h) = (img.width, img.height as isize);
    let mut out = vec![0u64; img.data.len()];
    out.par_chunks_mut(w)
        .enumerate()
        .for_each(|(y, bits)| census_row(img, y as isize, h, bits));
    out
}

#[inline(always)]
fn census_row_body(img: &Grid<u16>, y: isize, h: isize, bits: &mut [u64]) {
    let w = img.width;
    let pad = HALF_W as usize;
    let mut padded = vec![0u16; w + 2 * pad];
    let centre = &img.data[y as usize * w..(y as usize + 1) * w];
    for dy in -HALF_H..=HALF_H {
        let yy = (y + dy).clamp(0, h - 1) as usize;
        let row = &img.data[yy * w..(yy + 1) * w];
        padded[pad..pad + w].copy_from_slice(row);
        padded[..pad].fill(row[0]);
        padded[pad + w..].fill(row[w - 1]);
        for dx in -HALF_W..=HALF_W {
            if dy == 0 && dx == 0 {
                continue;
            }
            let shifted = &padded[(pad as isize + dx) as usize..][..w];
            for ((b, &v), &c) in bits.iter_mut().zip(shifted).zip(centre) {
                *b = (*b << 1) | (v < c) as u64;
            }
        }
    }
}

#[inline(always)]
fn cost_row_body(out: &mut [u8], l: &[u64], r: &[u64], disparities: usize) {
    for (x, px) in out.chunks_exact_mut(disparities).enumerate() {
        let cl = l[x];
        let n = disparities.min(x + 1);
        // right[x − d] for d = 0..n, read backwards from x.
        let rr = &r[x + 1 - n..=x];
        for (c, &v) in px[..n].iter_mut().zip(rr.iter().rev()) {
            *c = (cl ^ v).count_ones() as u8;
        }
        px[n..].fill(MAX_COST);
    }
}

multiversion!(census_row, census_row_avx2, census_row_body,
    (img: &Grid<u16>, y: isize, h: isize, bits: &mut [u64]));
multiversion!(cost_row, cost_row_avx2, cost_row_body,
    (out: &mut [u8], l: &[u64], r: &[u64], disparities: usize));

/// Costs `[y][x][d]` for d in 0..`disparities`: the Hamming distance between left (x) and
/// right (x − d). Where x − d falls outside the right image the cost is [`MAX_COST`].
/// `costs` is overwritten.
pub fn cost_volume(left: &[u64], right: &[u64], width: usize, disparities: usize, costs: &mut [u8]) {
    costs
        .par_chunks_mut(width * disparities)
        .zip(left.par_chunks(width).zip(right.par_chunks(width)))
        .for_each(|(out, (l, r))| cost_row(out, l, r, disparities));
}
