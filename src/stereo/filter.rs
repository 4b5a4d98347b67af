//! Speckle filter: small connected regions of similar disparity are usually mismatches.

use crate::disparity::{neighbours4, Disparity};

/// Sets to 0 every 4-connected region of valid pixels (neighbours differing by at most
/// `range` px) that has fewer than `min_size` pixels.
pub fn remove_speckles(d: &mut Disparity, min_size: usize, range: f32) {
    let (w, h) = (d.width, d.height);
    // 0 = not visited; otherwise the region's label.
    let mut label = vec![0u32; w * h];
    let mut next = 1u32;
    let mut stack = Vec::new();
    let mut region = Vec::new();
    for start in 0..w * h {
        if label[start] != 0 || d.data[start] <= 0.0 {
            continue;
        }
        let id = next;
        next += 1;
        label[start] = id;
        stack.push(start);
        region.clear();
        while let Some(p) = stack.pop() {
            region.push(p);
            let v = d.data[p];
            for q in neighbours4(p, w, h) {
                if label[q] == 0 && d.data[q] > 0.0 && (d.data[q] - v).abs() <= range {
                    label[q] = id;
                    stack.push(q);
                }
            }
        }
        if region.len() < min_size {
            for &p in &region {
                d.data[p] = 0.0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::disparity::Grid;

    #[test]
    fn small_islands_go_and_large_regions_stay() {
        let mut d = Grid::filled(20, 20, 10.0f32);
        // A 2×2 island at another disparity inside the plane.
        for (x, y) in [(5, 5), (6, 5), (5, 6), (6, 6)] {
            d.set(x, y, 30.0);
        }
        remove_speckles(&mut d, 5, 1.0);
        assert_eq!(d.get(5, 5), 0.0, "the island is removed");
        assert_eq!(d.get(0, 0), 10.0, "the plane stays");
        assert_eq!(d.valid_count(), 396);
    }

    #[test]
    fn a_slanted_surface_is_one_region() {
        // Steps of 0.5 px between neighbours stay within range: one region of 100 pixels.
        let mut d = Grid::from_vec(
            10,
            10,
            (0..100).map(|i| 5.0 + (i % 10) as f32 * 0.5).collect(),
        )
        .unwrap();
        remove_speckles(&mut d, 50, 1.0);
        assert_eq!(d.valid_count(), 100);
    }
}
