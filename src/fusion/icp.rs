//! Ego-motion between two disparity frames: robust point-to-plane ICP with projective data
//! association (each point is looked up at the pixel it projects to), coarse to fine, on
//! measured pixels outside the obstacles and in the obstacle regions it finds static. Sums
//! are taken per row and added in row order, so the result does not depend on the thread
//! count.

use nalgebra::{Matrix3, Matrix6, UnitQuaternion, Vector3, Vector6};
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
    /// Per pixel, 0 outside the obstacles, else the obstacle region (a 4-connected piece of
    /// the excluded mask, numbered from 1) the point lies in. A fit uses a region's points
    /// only once it has found the region static (see [`IcpConfig::static_obstacles`]).
    pub regions: Vec<u32>,
    pub n_regions: usize,
    pub camera: StereoCamera,
}

#[derive(Clone, Debug)]
pub struct IcpConfig {
    /// Points farther than this are left out: at 150 m a 0.25 px disparity error is about
    /// 15 m of depth (KITTI's rig), so they would carry no weight. Far points are what pins
    /// the forward motion on a wide street; cut at 40 m instead, the synth val split's error
    /// per step was 0.86 % against 0.75 %, and its worst rotation 0.18° against 0.095°.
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
    /// Whether obstacle regions that move with the background (parked cars, standing
    /// people) join the fit once the coarse levels have settled. Down a street the forward
    /// motion is pinned only by surfaces facing the camera, and the backs of parked cars are
    /// most of those: with them the synth val split's error per step fell from 0.41 % to
    /// 0.30 % (RESULTS.md).
    pub static_obstacles: bool,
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
            max_depth: 150.0,
            sigma_px: 0.25,
            levels: vec![(16, 4), (8, 4), (4, 3), (2, 3), (1, 2)],
            static_obstacles: true,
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
    let (mut points, mut normals, mut regions) =
        spare.map_or_else(Default::default, |s| (s.points, s.normals, s.regions));
    for buf in [&mut points, &mut normals] {
        if buf.len() != w * h {
            buf.clear();
            buf.resize(w * h, [0.0; 3]);
        }
    }
    let n_regions = match exclude {
        Some(m) => crate::disparity::label_regions(m, &mut regions) as usize,
        None => {
            regions.clear();
            regions.resize(w * h, 0);
            0
        }
    };
    points.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        let by = ((v as f64 - cam.cy) / cam.fy) as f32;
        for (u, p) in row.iter_mut().enumerate() {
            let i = v * w + u;
            let disp = d.data[i];
            *p = [0.0; 3];
            if disp <= 0.0 {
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
        regions,
        n_regions,
        camera: *cam,
    }
}

/// Which regions of `s` a fit may use: the background only.
fn background_only(s: &Surface) -> Vec<bool> {
    let mut r = vec![false; s.n_regions + 1];
    r[0] = true;
    r
}

/// Obstacle regions of `src` that moved with the background between it and `dst`, given
/// `t` (src camera → dst camera), a fit to the background that may still be a few
/// centimetres off. Each region that lands on measured points of `dst` (at least 40 of its
/// points, every other pixel, 70 % of them within the association gate) gets the translation
/// that best explains its point-to-plane residuals, with that estimate's covariance from the
/// depth noise. A static region's translation is `t`'s own error, the same for every static
/// region; something that moves adds its own displacement. So the regions are judged
/// together: the largest group whose translations agree with its mean (within 3 σ and 1 cm)
/// is static when three of its regions pin some direction to 3 cm, or when its translation
/// is consistent with none; and its translation must stay under 5 cm plus a tenth of the
/// step either way, so that traffic moving together is never taken for scenery. Cars parked
/// along the street are the usual group; a lone walker can join only if it hardly moves.
pub fn static_regions(src: &Surface, dst: &Surface, t: &Iso, cfg: &IcpConfig) -> Vec<bool> {
    let mut out = background_only(src);
    if src.n_regions == 0 {
        return out;
    }
    let cam = dst.camera;
    let fb = cam.fx * cam.baseline;
    let (w, h) = (dst.width, dst.height);
    let rot = t.rotation.to_rotation_matrix();
    let (r, tr) = (rot.matrix(), t.translation.vector);
    // Per region: points landing on a measured point, of them within the gate, Σ w·n·nᵀ,
    // Σ w·n·res.
    let mut acc = vec![
        (
            0usize,
            0usize,
            Matrix3::<f64>::zeros(),
            Vector3::<f64>::zeros()
        );
        src.n_regions + 1
    ];
    for v in (0..src.height).step_by(2) {
        for u in (0..src.width).step_by(2) {
            let i = v * src.width + u;
            let k = src.regions[i] as usize;
            let p = src.points[i];
            if k == 0 || p[2] == 0.0 {
                continue;
            }
            let Some((q, j)) = land(p, r, &tr, &cam, w, h) else {
                continue;
            };
            let (m, n) = (dst.points[j], dst.normals[j]);
            if m[2] == 0.0 || n == [0.0; 3] {
                continue;
            }
            let a = &mut acc[k];
            a.0 += 1;
            let m = Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64);
            let n = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
            let diff = q - m;
            if !paired(&diff, 0.3, q.z) {
                continue;
            }
            let sigma = depth_sigma(q.z, fb, cfg);
            let wgt = 1.0 / (sigma * sigma);
            a.1 += 1;
            a.2 += wgt * n * n.transpose();
            a.3 += wgt * n.dot(&diff) * n;
        }
    }
    // Each judged region's translation, its information (inverse covariance) and covariance.
    // The prior of 1 m either way keeps directions the region does not constrain from
    // mattering.
    type Judged = (usize, Vector3<f64>, Matrix3<f64>, Matrix3<f64>);
    let cov = |info: &Matrix3<f64>| info.try_inverse().unwrap_or_else(Matrix3::identity);
    let prior = Matrix3::identity();
    let judged: Vec<Judged> = acc
        .iter()
        .enumerate()
        .skip(1)
        .filter(|(_, a)| a.0 >= 40 && a.1 * 10 >= a.0 * 7)
        .filter_map(|(k, a)| {
            let info = a.2 + prior;
            let d = info.cholesky()?.solve(&(-a.3));
            Some((k, d, info, cov(&info)))
        })
        .collect();
    let tau2 = Matrix3::identity() * (0.01f64 * 0.01);
    let agree = |(_, da, _, ca): &Judged, (_, db, _, cb): &Judged| -> bool {
        let e = da - db;
        (ca + cb + tau2)
            .try_inverse()
            .is_some_and(|m| (e.transpose() * m * e)[0] <= 9.0)
    };
    // A group's translation: the information-weighted mean of its members'.
    let mean = |group: &[&Judged]| -> Option<(Vector3<f64>, Matrix3<f64>)> {
        let info: Matrix3<f64> = group.iter().map(|x| x.2).sum();
        let weighted: Vector3<f64> = group.iter().map(|x| x.2 * x.1).sum();
        Some((info.cholesky()?.solve(&weighted), info))
    };
    let near = |d: &Vector3<f64>, c: &Matrix3<f64>, e: &Vector3<f64>| -> bool {
        let x = d - e;
        (c + tau2)
            .try_inverse()
            .is_some_and(|m| (x.transpose() * m * x)[0] <= 9.0)
    };
    // The regions agreeing with a seed, then only those agreeing with the group's mean: a
    // seed that constrains little agrees with regions that disagree with each other.
    let group_of = |seed: &Judged| -> Vec<&Judged> {
        let mut g: Vec<&Judged> = judged.iter().filter(|o| agree(seed, o)).collect();
        for _ in 0..2 {
            let Some((e, _)) = mean(&g) else {
                return Vec::new();
            };
            g.retain(|o| near(&o.1, &o.3, &e));
        }
        g
    };
    let passes = |group: &[&Judged]| -> bool {
        let Some((e, info)) = mean(group) else {
            return false;
        };
        let at_rest = near(&Vector3::zeros(), &cov(&info), &e);
        // Only regions that pin some direction to 3 cm count towards a group of three.
        let pinning = group
            .iter()
            .filter(|x| x.3.diagonal().min() <= 0.03 * 0.03)
            .count();
        (pinning >= 3 || at_rest) && e.norm() <= 0.05 + 0.1 * tr.norm()
    };
    let info_of = |g: &[&Judged]| -> f64 { g.iter().map(|x| x.2.trace()).sum() };
    // Every region seeds a group; the largest group that passes (the most information among
    // equals) is static.
    let best = judged
        .iter()
        .map(group_of)
        .filter(|g| !g.is_empty() && passes(g))
        .max_by(|a, b| {
            a.len()
                .cmp(&b.len())
                .then(info_of(a).total_cmp(&info_of(b)))
        });
    if let Some(group) = best {
        for x in group {
            out[x.0] = true;
        }
    }
    out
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
#[allow(clippy::too_many_arguments)]
fn accumulate(
    src: &Surface,
    dst: &Surface,
    t: &Iso,
    stride: usize,
    gate: f64,
    cfg: &IcpConfig,
    (use_src, use_dst): (&[bool], &[bool]),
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
                let i = v * src.width + u;
                let p = src.points[i];
                if p[2] == 0.0 || !use_src[src.regions[i] as usize] {
                    continue;
                }
                let Some((q, j)) = land(p, r, &tr, &cam, w, h) else {
                    continue;
                };
                let (m, n) = (dst.points[j], dst.normals[j]);
                if m[2] == 0.0 || n == [0.0; 3] || !use_dst[dst.regions[j] as usize] {
                    continue;
                }
                let m = Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64);
                let n = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
                let diff = q - m;
                if !paired(&diff, gate, q.z) {
                    continue;
                }
                let res = n.dot(&diff);
                let sigma = depth_sigma(q.z, fb, cfg);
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

/// Whether a point and the one it was associated with, `diff` apart at depth `z`, are a
/// pair: within `gate` metres or 5 % of the depth.
#[inline(always)]
fn paired(diff: &Vector3<f64>, gate: f64, z: f64) -> bool {
    let reach = f64::max(gate, 0.05 * z);
    diff.norm_squared() <= reach * reach
}

/// The depth noise of a point at `z` (`fb`: focal length × baseline), m: a disparity
/// measurement's noise grows with z².
#[inline(always)]
fn depth_sigma(z: f64, fb: f64, cfg: &IcpConfig) -> f64 {
    0.01 + z * z / fb * cfg.sigma_px as f64
}

/// Where a point `p` of one camera lands in the other (`r`, `tr`: one camera → the other):
/// the moved point and the pixel it projects to, or None off the image or behind it.
#[inline(always)]
fn land(
    p: [f32; 3],
    r: &Matrix3<f64>,
    tr: &Vector3<f64>,
    cam: &StereoCamera,
    w: usize,
    h: usize,
) -> Option<(Vector3<f64>, usize)> {
    let q = r * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + tr;
    if q.z <= 0.1 {
        return None;
    }
    let pu = nearest(cam.fx * q.x / q.z + cam.cx);
    let pv = nearest(cam.fy * q.y / q.z + cam.cy);
    if pu < 0 || pv < 0 || pu >= w as i64 || pv >= h as i64 {
        return None;
    }
    Some((q, pv as usize * w + pu as usize))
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
    let flags = (&background_only(src)[..], &background_only(dst)[..]);
    let tot = accumulate(src, dst, t, stride, 0.3, cfg, flags);
    (tot.2, tot.3 / tot.2.max(1) as f64)
}

/// Aligns `src` to `dst` starting from `init` (src camera → dst camera); None when too few
/// points match to pin down the motion.
pub fn align(src: &Surface, dst: &Surface, init: &Iso, cfg: &IcpConfig) -> Option<IcpResult> {
    let mut t = *init;
    let mut last = (0usize, 0.0f64, 0.0f64);
    let (mut use_src, mut use_dst) = (background_only(src), background_only(dst));
    // Static obstacles are judged once the levels coarser than stride 4 have settled.
    let judge_at = cfg
        .levels
        .iter()
        .position(|l| l.0 <= 4)
        .filter(|&k| k > 0 && cfg.static_obstacles);
    for (level, &(stride, iters)) in cfg.levels.iter().enumerate() {
        if judge_at == Some(level) {
            use_src = static_regions(src, dst, &t, cfg);
            use_dst = static_regions(dst, src, &t.inverse(), cfg);
        }
        for it in 0..iters {
            // Association gate, tightening as the estimate settles.
            let gate = if level == 0 && it < 3 { 1.0 } else { 0.3 };
            let tot = accumulate(src, dst, &t, stride, gate, cfg, (&use_src, &use_dst));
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
    // Obstacles are judged against a fit that may have settled metres off here, and a
    // group of them agreeing there can carry the fit further off: background only.
    let cfg = &IcpConfig {
        static_obstacles: false,
        ..cfg.clone()
    };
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

    /// KITTI's left camera, 1242×375.
    fn kitti_camera() -> StereoCamera {
        StereoCamera {
            fx: 721.5,
            fy: 721.5,
            cx: 609.6,
            cy: 172.9,
            baseline: 0.54,
            doffs: 0.0,
        }
    }

    #[test]
    fn normals_of_a_noisy_road_point_up_within_8_degrees() {
        // A KITTI-like camera 1.6 m over a flat road, the disparity with 0.25 px of noise (a
        // good matcher's): a few metres out that noise moves points further than their
        // spacing, and the normals ICP weighs its residuals with must still be the road's
        // (taken across 2 px they were 14° off on average, across 6 px 4.7°).
        let (w, h) = (1242, 375);
        let cam = kitti_camera();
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

    /// A wall 20 m out and four boxes' faces in front of it, seen by a camera at `cam_z` on the
    /// axis, each box's face at its own depth; with 0.1 px of disparity noise. The boxes are
    /// the obstacle mask.
    fn boxes_in_front_of_a_wall(faces: &[(f64, f64, f64)], cam_z: f64, seed: u64) -> Surface {
        let (w, h) = (1242, 375);
        let cam = kitti_camera();
        let fb = (cam.fx * cam.baseline) as f32;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0f32, 0.1).unwrap();
        let mut d = Disparity::new(w, h);
        let mut mask = Mask::new(w, h);
        for v in 0..h {
            for u in 0..w {
                let (rx, ry) = ((u as f64 - cam.cx) / cam.fx, (v as f64 - cam.cy) / cam.fy);
                let mut z = 20.0 - cam_z;
                for &(x0, x1, face_z) in faces {
                    let zf = face_z - cam_z;
                    let (x, y) = (rx * zf, ry * zf);
                    if zf < z && (x0..x1).contains(&x) && (-1.0..1.0).contains(&y) {
                        z = zf;
                        mask.data[v * w + u] = 255;
                    }
                }
                d.data[v * w + u] = fb / z as f32 + noise.sample(&mut rng);
            }
        }
        surface(&d, Some(&mask), &cam, 40.0)
    }

    #[test]
    fn obstacles_that_keep_still_join_the_fit_and_one_that_moves_does_not() {
        // Three parked boxes and one moving 0.3 m away from the camera between the frames,
        // the camera 1 m forward.
        let before = [
            (-4.0, -2.5, 8.0),
            (-1.0, 0.5, 9.0),
            (2.0, 3.5, 10.0),
            (4.5, 6.0, 12.0),
        ];
        let mut after = before;
        after[3].2 += 0.3;
        let a = boxes_in_front_of_a_wall(&before, 0.0, 1);
        let b = boxes_in_front_of_a_wall(&after, 1.0, 2);
        assert_eq!(a.n_regions, 4);
        // Regions are numbered by their first pixel in raster order: the nearer a box, the
        // higher its top edge in the image, so nearest (here also leftmost) first.
        let cfg = IcpConfig::default();
        let exact = Iso::translation(0.0, 0.0, -1.0);
        assert_eq!(
            static_regions(&a, &b, &exact, &cfg),
            [true, true, true, true, false]
        );
        // With the background fit still 4 cm short, the parked boxes all show the same
        // error and are still the static group.
        let short = Iso::translation(0.0, 0.0, -0.96);
        assert_eq!(
            static_regions(&a, &b, &short, &cfg),
            [true, true, true, true, false]
        );
        // Two boxes, one parked, one moving: they disagree, and only the one that stands still
        // under the fit is static.
        let (two_a, two_b) = (
            boxes_in_front_of_a_wall(&before[2..], 0.0, 3),
            boxes_in_front_of_a_wall(&after[2..], 1.0, 4),
        );
        assert_eq!(
            static_regions(&two_a, &two_b, &exact, &cfg),
            [true, true, false]
        );
        // A lone box moving at 3 m/s is never static, whatever the fit.
        let (one_a, one_b) = (
            boxes_in_front_of_a_wall(&before[3..], 0.0, 5),
            boxes_in_front_of_a_wall(&after[3..], 1.0, 6),
        );
        assert_eq!(static_regions(&one_a, &one_b, &exact, &cfg), [true, false]);
    }
}
