//! Ego-motion between two disparity frames: robust point-to-plane ICP with projective data
//! association (each point is looked up at the pixel it projects to), coarse to fine, on
//! measured pixels outside the obstacles. Sums are taken per row and added in row order, so
//! the result does not depend on the thread count.

use nalgebra::{Matrix6, UnitQuaternion, Vector3, Vector6};
use rayon::prelude::*;

use crate::calib::StereoCamera;
use crate::disparity::{Disparity, Mask};
use crate::pose::Iso;

/// A frame's measured surface: a point and a normal per pixel (z = 0: none).
pub struct Surface {
    pub width: usize,
    pub height: usize,
    pub points: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub camera: StereoCamera,
}

#[derive(Clone, Debug)]
pub struct IcpConfig {
    /// Points farther than this are left out (their disparity carries little depth).
    pub max_depth: f32,
    /// Disparity noise assumed for the weights, px.
    pub sigma_px: f32,
    /// Pixel strides of the coarse-to-fine levels, with iterations each (a level ends early
    /// once a step moves less than 10 µm / 10 µrad). The last level takes every pixel, which
    /// the synth val split showed to pay. Past a few iterations a level's steps are the
    /// association's millimetre jitter, not convergence: the synth val split's error moved little
    /// from 8, 12 and 8 iterations at the three finest levels to 3, 3 and 2, at 0.3x the time
    /// (RESULTS.md).
    pub levels: Vec<(usize, usize)>,
}

impl IcpConfig {
    /// The cheaper fit that checks a log's pose, started at that pose.
    pub fn check(&self) -> IcpConfig {
        IcpConfig {
            levels: vec![(8, 4), (4, 4)],
            ..self.clone()
        }
    }
}

impl Default for IcpConfig {
    fn default() -> Self {
        IcpConfig {
            max_depth: 40.0,
            sigma_px: 0.25,
            levels: vec![(16, 4), (8, 4), (4, 3), (2, 3), (1, 2)],
        }
    }
}

#[derive(Clone, Debug)]
pub struct IcpResult {
    /// Source camera → target camera.
    pub transform: Iso,
    /// Points matched at the last iteration.
    pub inliers: usize,
    /// Their RMS point-to-plane distance, m.
    pub rms: f64,
    /// Their mean weighted, robust squared residual (what the fit minimises).
    pub cost: f64,
}

/// The surface of `d` outside `exclude` (obstacles, dilated by the caller).
pub fn surface(
    d: &Disparity,
    exclude: Option<&Mask>,
    cam: &StereoCamera,
    max_depth: f32,
) -> Surface {
    surface_in(d, exclude, cam, max_depth, None)
}

/// [`surface`], written into the buffers of a surface no longer needed: a stream of frames
/// then reuses two buffers instead of having the system zero fresh pages for every frame.
pub fn surface_in(
    d: &Disparity,
    exclude: Option<&Mask>,
    cam: &StereoCamera,
    max_depth: f32,
    spare: Option<Surface>,
) -> Surface {
    let (w, h) = (d.width, d.height);
    let fb = (cam.fx * cam.baseline) as f32;
    let doffs = cam.doffs as f32;
    let ax = cam.column_slopes(w);
    // Every element is written below, so buffers of the right size are reused as they are
    // (zeroing 11 MB first would be a serial pass of its own).
    let (mut points, mut normals) = spare.map_or_else(Default::default, |s| (s.points, s.normals));
    for buf in [&mut points, &mut normals] {
        if buf.len() != w * h {
            buf.clear();
            buf.resize(w * h, [0.0; 3]);
        }
    }
    points.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        let by = ((v as f64 - cam.cy) / cam.fy) as f32;
        for (u, p) in row.iter_mut().enumerate() {
            let i = v * w + u;
            let disp = d.data[i];
            *p = [0.0; 3];
            if disp <= 0.0 || exclude.is_some_and(|m| m.data[i] != 0) {
                continue;
            }
            let z = fb / (disp + doffs);
            if z > 0.0 && z <= max_depth {
                *p = [ax[u] * z, by * z, z];
            }
        }
    });
    const S: usize = NORMAL_SPAN;
    normals.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        row.fill([0.0; 3]);
        if v < S || v + S >= h {
            return;
        }
        for u in S..w.saturating_sub(S) {
            let p = points[v * w + u];
            if p[2] == 0.0 {
                continue;
            }
            let (l, r) = (points[v * w + u - S], points[v * w + u + S]);
            let (t, b) = (points[(v - S) * w + u], points[(v + S) * w + u]);
            // Across a depth edge the neighbours belong to another surface.
            let near = |q: [f32; 3]| q[2] != 0.0 && (q[2] - p[2]).abs() <= 0.05 * p[2] + 0.05;
            if !(near(l) && near(r) && near(t) && near(b)) {
                continue;
            }
            let a = Vector3::new(r[0] - l[0], r[1] - l[1], r[2] - l[2]);
            let c = Vector3::new(b[0] - t[0], b[1] - t[1], b[2] - t[2]);
            let mut n = a.cross(&c);
            let len = n.norm();
            if len <= 1e-12 {
                continue;
            }
            n /= len;
            if n.dot(&Vector3::new(p[0], p[1], p[2])) > 0.0 {
                n = -n;
            }
            row[u] = [n.x, n.y, n.z];
        }
    });
    Surface {
        width: w,
        height: h,
        points,
        normals,
        camera: *cam,
    }
}

/// Pixels on each side of a point that its normal is taken across. A disparity's depth noise
/// grows with z², and a few pixels apart it is larger than the points' spacing, so normals
/// taken across 2 px were mostly noise a few metres out; across 5-7 px the synth val split's
/// ICP error per step was 0.39-0.51 % against 0.64 % (RESULTS.md). Wider, the depth-edge test
/// loses the thin structures (poles, recesses) that pin the forward motion.
const NORMAL_SPAN: usize = 6;

/// Fewest matched points a fit is made from.
const MIN_POINTS: usize = 150;

/// Normal equations of one row: H (upper triangle, 21), g (6), count, Σ w·r², Σ r².
type Sums = ([f64; 21], [f64; 6], usize, f64, f64);

fn zero() -> Sums {
    ([0.0; 21], [0.0; 6], 0, 0.0, 0.0)
}

/// The normal equations of `src` against `dst` at `t`, every `stride`-th pixel, pairs within
/// `gate` metres (or 5 % of the depth).
fn accumulate(
    src: &Surface,
    dst: &Surface,
    t: &Iso,
    stride: usize,
    gate: f64,
    cfg: &IcpConfig,
) -> Sums {
    let cam = dst.camera;
    let fb = cam.fx * cam.baseline;
    let (w, h) = (dst.width, dst.height);
    let rot = t.rotation.to_rotation_matrix();
    let (r, tr) = (rot.matrix(), t.translation.vector);
    let rows: Vec<Sums> = (0..src.height)
        .into_par_iter()
        .step_by(stride)
        .map(|v| {
            let mut s = zero();
            for u in (0..src.width).step_by(stride) {
                let p = src.points[v * src.width + u];
                if p[2] == 0.0 {
                    continue;
                }
                let p = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let q = r * p + tr;
                if q.z <= 0.1 {
                    continue;
                }
                let pu = nearest(cam.fx * q.x / q.z + cam.cx);
                let pv = nearest(cam.fy * q.y / q.z + cam.cy);
                if pu < 0 || pv < 0 || pu >= w as i64 || pv >= h as i64 {
                    continue;
                }
                let j = pv as usize * w + pu as usize;
                let (m, n) = (dst.points[j], dst.normals[j]);
                if m[2] == 0.0 || n == [0.0; 3] {
                    continue;
                }
                let m = Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64);
                let n = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
                let diff = q - m;
                if diff.norm() > f64::max(gate, 0.05 * q.z) {
                    continue;
                }
                let res = n.dot(&diff);
                // Depth noise of a disparity measurement grows with z².
                let sigma = 0.01 + q.z * q.z / fb * cfg.sigma_px as f64;
                let e = res / sigma;
                let huber = if e.abs() <= 1.5 { 1.0 } else { 1.5 / e.abs() };
                let wgt = huber / (sigma * sigma);
                let c = q.cross(&n);
                let jac = [c.x, c.y, c.z, n.x, n.y, n.z];
                let mut k = 0;
                for a in 0..6 {
                    for b in a..6 {
                        s.0[k] += wgt * jac[a] * jac[b];
                        k += 1;
                    }
                    s.1[a] += wgt * jac[a] * res;
                }
                s.2 += 1;
                s.3 += wgt * res * res;
                s.4 += res * res;
            }
            s
        })
        .collect();
    let mut tot = zero();
    for s in &rows {
        for k in 0..21 {
            tot.0[k] += s.0[k];
        }
        for k in 0..6 {
            tot.1[k] += s.1[k];
        }
        tot.2 += s.2;
        tot.3 += s.3;
        tot.4 += s.4;
    }
    tot
}

/// `x` rounded to the nearest integer (halves up). `f64::round` is a call into libm on the
/// baseline x86-64 target (no SSE4.1), and the warp and ICP loops round every point.
#[inline(always)]
pub fn nearest(x: f64) -> i64 {
    let t = x + 0.5;
    let i = t as i64;
    i - (t < i as f64) as i64
}

/// How well `t` (src camera → dst camera) fits: the points matched at the finest level of
/// `cfg` and their mean weighted, robust squared residual.
pub fn fit_at(src: &Surface, dst: &Surface, t: &Iso, cfg: &IcpConfig) -> (usize, f64) {
    let stride = cfg.levels.last().map_or(4, |l| l.0);
    let tot = accumulate(src, dst, t, stride, 0.3, cfg);
    (tot.2, tot.3 / tot.2.max(1) as f64)
}

/// Aligns `src` to `dst` starting from `init` (src camera → dst camera); None when too few
/// points match to pin down the motion.
pub fn align(src: &Surface, dst: &Surface, init: &Iso, cfg: &IcpConfig) -> Option<IcpResult> {
    let mut t = *init;
    let mut last = (0usize, 0.0f64, 0.0f64);
    for (level, &(stride, iters)) in cfg.levels.iter().enumerate() {
        for it in 0..iters {
            // Association gate, tightening as the estimate settles.
            let gate = if level == 0 && it < 3 { 1.0 } else { 0.3 };
            let tot = accumulate(src, dst, &t, stride, gate, cfg);
            if tot.2 < MIN_POINTS {
                // Too sparse at this stride: the finer levels have more points; the finest
                // must have enough.
                if level + 1 < cfg.levels.len() {
                    break;
                }
                return None;
            }
            let mut hm = Matrix6::zeros();
            let mut k = 0;
            for a in 0..6 {
                for b in a..6 {
                    hm[(a, b)] = tot.0[k];
                    hm[(b, a)] = tot.0[k];
                    k += 1;
                }
            }
            let g = Vector6::from_column_slice(&tot.1);
            let delta = hm.cholesky()?.solve(&(-g));
            let step = Iso::from_parts(
                Vector3::new(delta[3], delta[4], delta[5]).into(),
                UnitQuaternion::from_scaled_axis(Vector3::new(delta[0], delta[1], delta[2])),
            );
            t = step * t;
            last = (tot.2, (tot.4 / tot.2 as f64).sqrt(), tot.3 / tot.2 as f64);
            if delta.norm() < 1e-5 {
                break;
            }
        }
    }
    Some(IcpResult {
        transform: t,
        inliers: last.0,
        rms: last.1,
        cost: last.2,
    })
}

/// Forward motions (m along the optical axis) tried when no earlier motion is known.
const STARTS: [f64; 7] = [0.0, 0.5, 1.0, 1.5, 2.0, 3.0, -1.0];

/// [`align`] without an initial guess: down a street, forward translation is weakly
/// constrained (road and façades are parallel to it), and from rest ICP can settle short of
/// the true step. It starts from several forward motions and keeps the fit that matches
/// nearly as many points as the best (within 5 %) and has the lowest cost. The band is narrow
/// because a fit that overshoots onto repeated structure (façade bays, poles) loses the near
/// road from view and with it its hardest points, so its mean cost drops while it matches
/// fewer points (14 % fewer, in one val scene).
pub fn align_from_rest(src: &Surface, dst: &Surface, cfg: &IcpConfig) -> Option<IcpResult> {
    let fits: Vec<IcpResult> = STARTS
        .iter()
        .filter_map(|&z| align(src, dst, &Iso::translation(0.0, 0.0, z), cfg))
        .collect();
    let most = fits.iter().map(|f| f.inliers).max()?;
    fits.into_iter()
        .filter(|f| f.inliers * 20 >= most * 19)
        .min_by(|a, b| a.cost.total_cmp(&b.cost))
}

/// [`align`] both ways, `src` to `dst` and `dst` to `src`, and the mean of the two motions
/// (translations averaged, rotations halfway). Projective association looks up each point at
/// the pixel it lands on, so each direction has its own bias where surfaces run along the
/// motion, and the mean of the two cancels much of it (RESULTS.md has the val figures). The
/// result has the forward fit's inliers and cost.
pub fn align_symmetric(
    src: &Surface,
    dst: &Surface,
    init: &Iso,
    cfg: &IcpConfig,
) -> Option<IcpResult> {
    let (fwd, back) = rayon::join(
        || align(src, dst, init, cfg),
        || align(dst, src, &init.inverse(), cfg),
    );
    let fwd = fwd?;
    let Some(back) = back else {
        return Some(fwd);
    };
    let b = back.transform.inverse();
    let t = (fwd.transform.translation.vector + b.translation.vector) * 0.5;
    let r = fwd.transform.rotation.slerp(&b.rotation, 0.5);
    Some(IcpResult {
        transform: Iso::from_parts(t.into(), r),
        ..fwd
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn normals_of_a_noisy_road_point_up_within_8_degrees() {
        // A KITTI-like camera 1.6 m over a flat road, the disparity with 0.25 px of noise (a
        // good matcher's): a few metres out that noise moves points further than their
        // spacing, and the normals ICP weighs its residuals with must still be the road's
        // (taken across 2 px they were 14° off on average, across 6 px 4.7°).
        let (w, h) = (1242, 375);
        let cam = StereoCamera {
            fx: 721.5,
            fy: 721.5,
            cx: 609.6,
            cy: 172.9,
            baseline: 0.54,
            doffs: 0.0,
        };
        let fb = (cam.fx * cam.baseline) as f32;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let noise = Normal::new(0.0f32, 0.25).unwrap();
        let mut d = Disparity::new(w, h);
        for v in 0..h {
            let below = (v as f64 - cam.cy) / cam.fy;
            if below <= 0.0 {
                continue;
            }
            for u in 0..w {
                let z = (1.6 / below) as f32;
                d.data[v * w + u] = fb / z + noise.sample(&mut rng);
            }
        }
        let s = surface(&d, None, &cam, 40.0);
        let (mut sum, mut n) = (0.0f64, 0usize);
        for (p, q) in s.points.iter().zip(&s.normals) {
            if (5.0..=15.0).contains(&p[2]) && *q != [0.0; 3] {
                // The road's normal, towards the camera, is −y.
                sum += (-q[1] as f64).clamp(-1.0, 1.0).acos().to_degrees();
                n += 1;
            }
        }
        let mean = sum / n as f64;
        assert!(
            n > 20_000,
            "{n} road points with a normal between 5 and 15 m"
        );
        assert!(mean < 8.0, "mean angle to the road's normal {mean:.1}°");
    }
}
