//! Ego-motion from the left camera images, where the frames have them (logs whose disparity
//! the matcher made): corners of the previous image with a measured disparity are tracked
//! into the current one (pyramidal Lucas–Kanade, checked by tracking back), and the motion
//! is the rigid transform that reprojects their 3-D points onto where they were tracked to
//! (robust Gauss–Newton). A matcher's small disparity errors repeat at the same pixels from
//! frame to frame and hold ICP near no motion on roads and façades (RESULTS.md); the image
//! motion of the tracked corners does not depend on them, and the disparity only sets the
//! points' depth.

use nalgebra::{Matrix6, Translation3, UnitQuaternion, Vector2, Vector3, Vector6};
use rayon::prelude::*;

use crate::calib::StereoCamera;
use crate::disparity::{Disparity, Mask};
use crate::pose::Iso;
use crate::stereo::Grey;

#[derive(Clone, Debug)]
pub struct VoConfig {
    /// One corner at most per cell of this many pixels, so corners spread over the image
    /// (20: the best of 16–32 on the synth val split, RESULTS.md).
    pub cell: usize,
    /// Pyramid levels (each half the size of the one before).
    pub levels: usize,
    /// Half side of the tracking window, px. The tracker fits one translation to the window,
    /// and as the camera moves forward a window's content grows about the focus of expansion,
    /// which pulls the fit short of the corner's own motion the more the wider the window:
    /// on the synth val split (matcher-made input) the error per step was 1.13 %, 0.95 % and
    /// 0.88 % with 15×15, 11×11 and 9×9 windows, and at 7×7 one step failed (63 %).
    pub radius: usize,
    /// A track must come back to within this of its start, px.
    pub back_px: f32,
    /// Reprojection error of an inlier, px.
    pub inlier_px: f64,
    /// Fewest inliers a motion is given from.
    pub min_inliers: usize,
    /// Points farther than this are not used, m: a tenth of a pixel of disparity is metres
    /// of depth there, and the step's length is taken from the points' depth.
    pub max_depth: f32,
}

impl Default for VoConfig {
    fn default() -> Self {
        VoConfig {
            cell: 20,
            levels: 4,
            radius: 4,
            back_px: 0.5,
            inlier_px: 1.5,
            min_inliers: 40,
            max_depth: 60.0,
        }
    }
}

/// An image at one level: grey levels in [0, 1], row-major.
struct Plane {
    w: usize,
    h: usize,
    v: Vec<f32>,
}

impl Plane {
    fn of(g: &Grey) -> Plane {
        Plane {
            w: g.width,
            h: g.height,
            v: g.data.iter().map(|&x| x as f32 / 65535.0).collect(),
        }
    }

    fn half(&self) -> Plane {
        let (w, h) = (self.w / 2, self.h / 2);
        let mut v = vec![0.0; w * h];
        for y in 0..h {
            for x in 0..w {
                let i = 2 * y * self.w + 2 * x;
                v[y * w + x] = 0.25
                    * (self.v[i] + self.v[i + 1] + self.v[i + self.w] + self.v[i + self.w + 1]);
            }
        }
        Plane { w, h, v }
    }
}

/// An image's pyramid, finest level first: made once a frame, since each frame's is used by
/// the step into it and the step out of it.
pub struct Pyramid(Vec<Plane>);

impl Pyramid {
    pub fn new(g: &Grey, levels: usize) -> Pyramid {
        let mut p = vec![Plane::of(g)];
        while p.len() < levels && p.last().is_some_and(|l| l.w >= 64 && l.h >= 64) {
            let next = p.last().expect("one level at least").half();
            p.push(next);
        }
        Pyramid(p)
    }
}

/// Corners: per cell, the pixel with the largest smaller eigenvalue of the structure tensor
/// (7×7), where `usable` holds and the eigenvalue is a tenth of the image's 95th percentile
/// at least (so flat cells give none).
fn corners(p: &Plane, cell: usize, usable: impl Fn(usize) -> bool + Sync) -> Vec<(usize, usize)> {
    let (w, h) = (p.w, p.h);
    let r = 3;
    if w < 2 * r + 3 || h < 2 * r + 3 {
        return Vec::new();
    }
    // Gradient products, then their 7×7 sums by a row pass and a column pass.
    let mut prod = vec![[0.0f32; 3]; w * h];
    prod.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        if y == 0 || y + 1 >= h {
            return;
        }
        for (x, o) in row.iter_mut().enumerate().take(w - 1).skip(1) {
            let j = y * w + x;
            let gx = 0.5 * (p.v[j + 1] - p.v[j - 1]);
            let gy = 0.5 * (p.v[j + w] - p.v[j - w]);
            *o = [gx * gx, gx * gy, gy * gy];
        }
    });
    let mut rows = vec![[0.0f32; 3]; w * h];
    rows.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        let src = &prod[y * w..(y + 1) * w];
        let mut acc = [0.0f32; 3];
        for x in 0..w {
            for k in 0..3 {
                acc[k] += src[x][k];
                if x > 2 * r {
                    acc[k] -= src[x - 2 * r - 1][k];
                }
            }
            if x >= 2 * r {
                out[x - r] = acc;
            }
        }
    });
    let score: Vec<f32> = (0..w * h)
        .into_par_iter()
        .map(|i| {
            let (x, y) = (i % w, i / w);
            if x < r + 1 || y < r + 1 || x + r + 1 >= w || y + r + 1 >= h || !usable(i) {
                return 0.0;
            }
            let (mut a, mut b, mut c) = (0.0f32, 0.0f32, 0.0f32);
            for yy in y - r..=y + r {
                let q = rows[yy * w + x];
                a += q[0];
                b += q[1];
                c += q[2];
            }
            0.5 * (a + c) - (0.25 * (a - c) * (a - c) + b * b).sqrt()
        })
        .collect();
    let mut sorted: Vec<f32> = score.iter().copied().filter(|&s| s > 0.0).collect();
    if sorted.is_empty() {
        return Vec::new();
    }
    let k = sorted.len() * 95 / 100;
    let floor = 0.1 * *sorted.select_nth_unstable_by(k, f32::total_cmp).1;
    let mut out = Vec::new();
    for cy in (0..h).step_by(cell) {
        for cx in (0..w).step_by(cell) {
            let mut best = (floor, None);
            for y in cy..(cy + cell).min(h) {
                for x in cx..(cx + cell).min(w) {
                    let s = score[y * w + x];
                    if s > best.0 {
                        best = (s, Some((x, y)));
                    }
                }
            }
            if let Some(c) = best.1 {
                out.push(c);
            }
        }
    }
    out
}

/// The (2·half + 1)² bilinear samples of `p` centred on (cx, cy) into `out`, row-major; None
/// near the edge. The samples share one fractional offset, so their weights are computed once.
fn patch(p: &Plane, cx: f32, cy: f32, half: usize, out: &mut Vec<f32>) -> Option<()> {
    let (x0f, y0f) = (cx - half as f32, cy - half as f32);
    if x0f < 0.0 || y0f < 0.0 {
        return None;
    }
    let (x0, y0) = (x0f as usize, y0f as usize);
    let n = 2 * half + 1;
    if x0 + n >= p.w || y0 + n >= p.h {
        return None;
    }
    let (fx, fy) = (x0f - x0 as f32, y0f - y0 as f32);
    let (w00, w01, w10, w11) = (
        (1.0 - fx) * (1.0 - fy),
        fx * (1.0 - fy),
        (1.0 - fx) * fy,
        fx * fy,
    );
    out.clear();
    for j in 0..n {
        let row = (y0 + j) * p.w + x0;
        let (top, bot) = (&p.v[row..row + n + 1], &p.v[row + p.w..row + p.w + n + 1]);
        for i in 0..n {
            out.push(w00 * top[i] + w01 * top[i + 1] + w10 * bot[i] + w11 * bot[i + 1]);
        }
    }
    Some(())
}

/// Tracks the point `x0` of `a` into `b`, starting from `guess` (both at full resolution):
/// translation-only Lucas–Kanade at each level, coarse to fine (inverse compositional: the
/// template's gradients and their 2×2 normal matrix once per level).
fn track(
    a: &[Plane],
    b: &[Plane],
    x0: Vector2<f32>,
    guess: Vector2<f32>,
    r: usize,
) -> Option<Vector2<f32>> {
    let n = 2 * r + 1;
    let (mut big, mut win) = (
        Vec::with_capacity((n + 2) * (n + 2)),
        Vec::with_capacity(n * n),
    );
    let mut grads = Vec::with_capacity(n * n);
    let mut d = (guess - x0) / (1 << (a.len() - 1)) as f32;
    for lvl in (0..a.len()).rev() {
        let s = 1.0 / (1 << lvl) as f32;
        let c = x0 * s;
        // The template with a one-pixel margin, for central differences.
        patch(&a[lvl], c.x, c.y, r + 1, &mut big)?;
        let m = n + 2;
        grads.clear();
        let (mut gxx, mut gxy, mut gyy) = (0.0f32, 0.0f32, 0.0f32);
        for j in 1..=n {
            for i in 1..=n {
                let k = j * m + i;
                let gx = 0.5 * (big[k + 1] - big[k - 1]);
                let gy = 0.5 * (big[k + m] - big[k - m]);
                gxx += gx * gx;
                gxy += gx * gy;
                gyy += gy * gy;
                grads.push((big[k], gx, gy));
            }
        }
        let det = gxx * gyy - gxy * gxy;
        if det <= 1e-12 {
            return None;
        }
        for _ in 0..10 {
            patch(&b[lvl], c.x + d.x, c.y + d.y, r, &mut win)?;
            let (mut bx, mut by) = (0.0f32, 0.0f32);
            for (&v, &(t, gx, gy)) in win.iter().zip(&grads) {
                let e = v - t;
                bx += gx * e;
                by += gy * e;
            }
            let step = Vector2::new(gyy * bx - gxy * by, gxx * by - gxy * bx) / det;
            d -= step;
            if step.norm_squared() < 1e-4 {
                break;
            }
        }
        if lvl > 0 {
            d *= 2.0;
        }
    }
    Some(x0 + d)
}

/// A point of the previous camera and where it was tracked to in the current image.
struct Track {
    p: Vector3<f64>,
    uv: Vector2<f64>,
}

/// The motion `prev camera → cur camera` that reprojects the tracks best, from `t`: robust
/// (Huber) Gauss–Newton on the reprojection error, then again on the inliers alone.
fn solve(tracks: &[Track], cam: &StereoCamera, mut t: Iso, cfg: &VoConfig) -> Option<(Iso, usize)> {
    let residual = |t: &Iso, k: &Track| {
        let q = t * nalgebra::Point3::from(k.p);
        (q.z > 0.1).then(|| {
            let uv = Vector2::new(cam.fx * q.x / q.z + cam.cx, cam.fy * q.y / q.z + cam.cy);
            (uv - k.uv, q.coords)
        })
    };
    let mut inliers: Vec<bool> = vec![true; tracks.len()];
    for round in 0..3 {
        for _ in 0..10 {
            let mut hm = Matrix6::<f64>::zeros();
            let mut g = Vector6::<f64>::zeros();
            let mut n = 0;
            for (k, _) in tracks.iter().zip(&inliers).filter(|(_, &i)| i) {
                let Some((e, q)) = residual(&t, k) else {
                    continue;
                };
                let (iz, x, y) = (1.0 / q.z, q.x, q.y);
                // d(uv)/d(q), then d(q)/d(ω, v) for q' = q + ω × q + v.
                let ju = [cam.fx * iz, 0.0, -cam.fx * x * iz * iz];
                let jv = [0.0, cam.fy * iz, -cam.fy * y * iz * iz];
                let row = |j: [f64; 3]| {
                    let jw = Vector3::new(j[0], j[1], j[2]);
                    let w = q.cross(&jw);
                    Vector6::new(w.x, w.y, w.z, j[0], j[1], j[2])
                };
                let (ru, rv) = (row(ju), row(jv));
                let norm = e.norm();
                let wgt = if norm <= cfg.inlier_px {
                    1.0
                } else {
                    cfg.inlier_px / norm
                };
                hm += wgt * (ru * ru.transpose() + rv * rv.transpose());
                g += wgt * (ru * e.x + rv * e.y);
                n += 1;
            }
            if n < cfg.min_inliers {
                return None;
            }
            let delta = hm.cholesky()?.solve(&(-g));
            let rot = UnitQuaternion::from_scaled_axis(Vector3::new(delta[0], delta[1], delta[2]));
            t = Iso::from_parts(Translation3::new(delta[3], delta[4], delta[5]), rot) * t;
            if delta.norm() < 1e-7 {
                break;
            }
        }
        let limit = cfg.inlier_px * if round == 0 { 2.0 } else { 1.0 };
        inliers = tracks
            .iter()
            .map(|k| residual(&t, k).is_some_and(|(e, _)| e.norm() <= limit))
            .collect();
    }
    let count = inliers.iter().filter(|&&i| i).count();
    (count >= cfg.min_inliers).then_some((t, count))
}

/// The step `cur camera → prev camera` (the convention of [`super::icp`]) from the left
/// images' pyramids ([`Pyramid::new`] with `cfg.levels`), the previous frame's disparity and
/// its obstacles (`exclude`, left out), starting from `guess` (the same direction). None where
/// too few corners track.
pub fn step(
    prev: &Pyramid,
    prev_disp: &Disparity,
    exclude: Option<&Mask>,
    cur: &Pyramid,
    cam: &StereoCamera,
    guess: &Iso,
    cfg: &VoConfig,
) -> Option<(Iso, usize)> {
    let (a, b) = (&prev.0, &cur.0);
    let (w, h) = (a[0].w, a[0].h);
    if (b[0].w, b[0].h) != (w, h) || (prev_disp.width, prev_disp.height) != (w, h) {
        return None;
    }
    let depth = |i: usize| cam.depth(prev_disp.data[i]).filter(|&z| z <= cfg.max_depth);
    let usable = |i: usize| depth(i).is_some() && exclude.is_none_or(|m| m.data[i] == 0);
    let pts = corners(&a[0], cfg.cell, usable);
    let to_cur = guess.inverse();
    let tracks: Vec<Track> = pts
        .par_iter()
        .filter_map(|&(u, v)| {
            let z = depth(v * w + u)? as f64;
            let p = Vector3::new(
                (u as f64 - cam.cx) / cam.fx * z,
                (v as f64 - cam.cy) / cam.fy * z,
                z,
            );
            let q = to_cur * nalgebra::Point3::from(p);
            if q.z <= 0.1 {
                return None;
            }
            let x0 = Vector2::new(u as f32, v as f32);
            let guess = Vector2::new(
                (cam.fx * q.x / q.z + cam.cx) as f32,
                (cam.fy * q.y / q.z + cam.cy) as f32,
            );
            let x1 = track(a, b, x0, guess, cfg.radius)?;
            let back = track(b, a, x1, x0, cfg.radius)?;
            ((back - x0).norm() <= cfg.back_px).then(|| Track {
                p,
                uv: Vector2::new(x1.x as f64, x1.y as f64),
            })
        })
        .collect();
    let (t, n) = solve(&tracks, cam, to_cur, cfg)?;
    Some((t.inverse(), n))
}
