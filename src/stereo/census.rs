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
multiversion!(add_row, add_row_avx2, add_row_body, (acc: &mut [u16], row: &[u8]));
multiversion!(sub_row, sub_row_avx2, sub_row_body, (acc: &mut [u16], row: &[u8]));
multiversion!(box_row, box_row_avx2, box_row_body,
    (colsum: &[u16], out: &mut [u8], d: usize, radius: usize, shift: u32));

/// Costs `[y][x][d]` for d in 0..`disparities`: the Hamming distance between left (x) and
/// right (x − d), summed over a (2·`radius` + 1)² window and divided by [`box_divisor`].
/// Where x − d falls outside the right image the Hamming distance is [`MAX_COST`].
/// `costs` is overwritten.
///
/// Rows are split into bands, one task each; a band slides its window down the rows, keeping
/// the window's raw cost rows in a ring and their column sums, so no raw volume is stored.
pub fn cost_volume(
    left: &[u64],
    right: &[u64],
    width: usize,
    disparities: usize,
    radius: usize,
    costs: &mut [u8],
) {
    let d = disparities;
    if radius == 0 {
        costs
            .par_chunks_mut(width * d)
            .zip(left.par_chunks(width).zip(right.par_chunks(width)))
            .for_each(|(out, (l, r))| cost_row(out, l, r, d));
        return;
    }
    let height = left.len() / width;
    let band = height
        .div_ceil(rayon::current_num_threads().max(1) * 4)
        .max(1);
    let shift = box_divisor(radius).trailing_zeros();
    costs
        .par_chunks_mut(band * width * d)
        .enumerate()
        .for_each(|(b, out)| {
            let y0 = b * band;
            let rows = out.len() / (width * d);
            let k = 2 * radius + 1;
            let raw_of = |y: isize, buf: &mut [u8]| {
                let y = y.clamp(0, height as isize - 1) as usize;
                cost_row(
                    buf,
                    &left[y * width..(y + 1) * width],
                    &right[y * width..(y + 1) * width],
                    d,
                );
            };
            let mut ring = vec![0u8; k * width * d];
            let mut colsum = vec![0u16; width * d];
            for (i, slot) in ring.chunks_exact_mut(width * d).enumerate() {
                raw_of(y0 as isize - radius as isize + i as isize, slot);
                add_row(&mut colsum, slot);
            }
            for (j, o) in out.chunks_exact_mut(width * d).enumerate() {
                box_row(&colsum, o, d, radius, shift);
                if j + 1 == rows {
                    break;
                }
                // Slide: the oldest row leaves, the row radius + 1 below enters.
                let slot = &mut ring[(j % k) * width * d..(j % k + 1) * width * d];
                sub_row(&mut colsum, slot);
                raw_of((y0 + j + radius + 1) as isize, slot);
                add_row(&mut colsum, slot);
            }
        });
}

/// The divisor that keeps a window's sum of Hamming distances within a byte: a power of two,
/// so the division is a shift that vectorises.
pub fn box_divisor(radius: usize) -> u16 {
    let n = (2 * radius + 1) * (2 * radius + 1);
    ((MAX_COST as usize * n).div_ceil(255).max(1) as u16).next_power_of_two()
}

/// The largest cost of a window of `radius`.
pub fn max_cost(radius: usize) -> u8 {
    let n = (2 * radius + 1) * (2 * radius + 1);
    (MAX_COST as usize * n / box_divisor(radius) as usize) as u8
}

#[inline(always)]
fn add_row_body(acc: &mut [u16], row: &[u8]) {
    for (a, &v) in acc.iter_mut().zip(row) {
        *a += v as u16;
    }
}

#[inline(always)]
fn sub_row_body(acc: &mut [u16], row: &[u8]) {
    for (a, &v) in acc.iter_mut().zip(row) {
        *a -= v as u16;
    }
}

/// Horizontal window sums of the column sums, divided into bytes.
#[inline(always)]
fn box_row_body(colsum: &[u16], out: &mut [u8], d: usize, radius: usize, shift: u32) {
    let w = colsum.len() / d;
    let mut sum = vec![0u16; d];
    let px = |x: isize| {
        let x = x.clamp(0, w as isize - 1) as usize;
        &colsum[x * d..(x + 1) * d]
    };
    for x in -(radius as isize)..=radius as isize {
        for (s, &v) in sum.iter_mut().zip(px(x)) {
            *s += v;
        }
    }
    for x in 0..w {
        for (o, &s) in out[x * d..(x + 1) * d].iter_mut().zip(&sum) {
            *o = (s >> shift) as u8;
        }
        let (leave, enter) = (
            px(x as isize - radius as isize),
            px((x + radius + 1) as isize),
        );
        for ((s, &a), &b) in sum.iter_mut().zip(enter).zip(leave) {
            *s = *s + a - b;
        }
    }
}
