//! Analytic ray casting of a [`Scene`] through the left camera, twice in one pass: with the
//! obstacles (the input) and without them (the ground truth behind them).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::scene::{Ground, Scene, Shape, V3};
use super::texture::{self, Style, Surface};
use crate::calib::StereoCamera;
use crate::stereo::Grey;

/// Camera pose: position in the world, downward pitch, heading (yaw, positive to the right,
/// +x) and roll (radians). Applied to an optical-frame vector in the order roll, pitch, yaw;
/// with yaw and roll zero the arithmetic is that of a pitched camera alone, bit for bit.
#[derive(Clone, Copy, Debug, Default)]
pub struct Pose {
    pub origin: V3,
    pub pitch: f32,
    pub yaw: f32,
    pub roll: f32,
}

impl Pose {
    /// Optical-frame vector (x right, y down, z forward) → world vector.
    #[inline]
    pub fn rotate(&self, v: V3) -> V3 {
        let (sr, cr) = self.roll.sin_cos();
        let (x, y) = (v[0] * cr - v[1] * sr, v[0] * sr + v[1] * cr);
        let (s, c) = self.pitch.sin_cos();
        let (wy, wz) = (-y * c - v[2] * s, -y * s + v[2] * c);
        let (sy, cy) = self.yaw.sin_cos();
        [x * cy + wz * sy, wy, -x * sy + wz * cy]
    }
    /// World direction of the camera-frame ray (a, b, 1); the ray parameter is then the depth Z.
    #[inline]
    fn dir(&self, a: f32, b: f32) -> V3 {
        self.rotate([a, b, 1.0])
    }
    /// World point → camera optical frame (x right, y down, z forward).
    fn to_camera(self, p: V3) -> V3 {
        let r = [
            p[0] - self.origin[0],
            p[1] - self.origin[1],
            p[2] - self.origin[2],
        ];
        let (sy, cy) = self.yaw.sin_cos();
        let (x, z0) = (r[0] * cy - r[2] * sy, r[0] * sy + r[2] * cy);
        let (s, c) = self.pitch.sin_cos();
        let y = r[1] * c + z0 * s;
        let z = -r[1] * s + z0 * c;
        let (sr, cr) = self.roll.sin_cos();
        let (ox, oy) = (x, -y);
        [ox * cr + oy * sr, -ox * sr + oy * cr, z]
    }
    /// The camera (optical frame) → ROS `map` frame (x forward = world z, y left = −world
    /// x, z up = world y) rigid motion. The synth world (x right, y up, z forward) is
    /// left-handed, so only this composition is a rotation.
    pub fn to_map(self) -> nalgebra::Isometry3<f64> {
        let map = |v: V3| nalgebra::Vector3::new(v[2] as f64, -v[0] as f64, v[1] as f64);
        let m = nalgebra::Matrix3::from_columns(&[
            map(self.rotate([1.0, 0.0, 0.0])),
            map(self.rotate([0.0, 1.0, 0.0])),
            map(self.rotate([0.0, 0.0, 1.0])),
        ]);
        let rot = nalgebra::Rotation3::from_matrix_unchecked(m);
        nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::from(map(self.origin)),
            nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
        )
    }
}

/// Depth buffers and the object hit per pixel.
pub struct Raster {
    pub width: usize,
    pub height: usize,
    /// Depth of the nearest surface including obstacles (∞ = sky).
    pub depth: Vec<f32>,
    /// Depth of the nearest static surface (the ground truth).
    pub depth_static: Vec<f32>,
    /// Index + 1 of the obstacle object hit first, 0 for static scenery or sky.
    pub obstacle: Vec<u32>,
}

const EPS: f32 = 1e-4;

/// Ray/AABB slab test: (t_near, t_far, axis of t_near).
#[inline]
fn slab(o: V3, d: V3, min: V3, max: V3) -> Option<(f32, f32, usize)> {
    let (mut t0, mut t1, mut axis) = (f32::NEG_INFINITY, f32::INFINITY, 0);
    for k in 0..3 {
        if d[k].abs() < 1e-12 {
            if o[k] < min[k] || o[k] > max[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[k];
        let (mut a, mut b) = ((min[k] - o[k]) * inv, (max[k] - o[k]) * inv);
        if a > b {
            std::mem::swap(&mut a, &mut b);
        }
        if a > t0 {
            t0 = a;
            axis = k;
        }
        t1 = t1.min(b);
        if t0 > t1 {
            return None;
        }
    }
    (t1 > EPS).then_some((t0, t1, axis))
}

#[inline]
fn at(o: V3, d: V3, t: f32) -> V3 {
    [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]]
}

fn hit_shape(s: &Shape, o: V3, d: V3) -> Option<f32> {
    match s {
        Shape::Box { min, max } => {
            slab(o, d, *min, *max).and_then(|(t0, _, _)| (t0 > EPS).then_some(t0))
        }
        Shape::Facade {
            min,
            max,
            face_x,
            recesses,
        } => {
            let (t0, _, axis) = slab(o, d, *min, *max)?;
            if t0 <= EPS {
                return None;
            }
            let p = at(o, d, t0);
            if axis == 0 && (p[0] - face_x).abs() < 1e-3 {
                for r in recesses {
                    if p[2] >= r[0] && p[2] <= r[1] && p[1] >= r[2] && p[1] <= r[3] {
                        // Inside the cavity: the ray ends where it leaves the cavity box.
                        let (x0, x1) = if (*face_x - min[0]).abs() < 1e-3 {
                            (*face_x - 0.01, face_x + r[4])
                        } else {
                            (face_x - r[4], *face_x + 0.01)
                        };
                        return slab(o, d, [x0, r[2], r[0]], [x1, r[3], r[1]]).map(|(_, t1, _)| t1);
                    }
                }
            }
            Some(t0)
        }
        Shape::Cylinder { x, z, r, y0, y1 } => {
            let (ox, oz) = (o[0] - x, o[2] - z);
            let a = d[0] * d[0] + d[2] * d[2];
            if a < 1e-12 {
                return None;
            }
            let b = ox * d[0] + oz * d[2];
            let c = ox * ox + oz * oz - r * r;
            let disc = b * b - a * c;
            if disc < 0.0 {
                return None;
            }
            let sq = disc.sqrt();
            for t in [(-b - sq) / a, (-b + sq) / a] {
                if t > EPS {
                    let y = o[1] + t * d[1];
                    if y >= *y0 && y <= *y1 {
                        return Some(t);
                    }
                }
            }
            None
        }
        Shape::Ellipsoid { c, r } => {
            let oc = [
                (o[0] - c[0]) / r[0],
                (o[1] - c[1]) / r[1],
                (o[2] - c[2]) / r[2],
            ];
            let dd = [d[0] / r[0], d[1] / r[1], d[2] / r[2]];
            let a = dd[0] * dd[0] + dd[1] * dd[1] + dd[2] * dd[2];
            let b = oc[0] * dd[0] + oc[1] * dd[1] + oc[2] * dd[2];
            let cc = oc[0] * oc[0] + oc[1] * oc[1] + oc[2] * oc[2] - 1.0;
            let disc = b * b - a * cc;
            if disc < 0.0 {
                return None;
            }
            let sq = disc.sqrt();
            [(-b - sq) / a, (-b + sq) / a]
                .into_iter()
                .find(|t| *t > EPS)
        }
    }
}

/// Cambered road, curb faces and sidewalks (to 80 m either side).
fn hit_ground(g: &Ground, o: V3, d: V3) -> Option<f32> {
    let mut best = f32::INFINITY;
    // Road: o.y + t·d.y = −c·(o.x + t·d.x)²
    let (c, ox, oy) = (g.camber, o[0], o[1]);
    let qa = c * d[0] * d[0];
    let qb = d[1] + 2.0 * c * ox * d[0];
    let qc = oy + c * ox * ox;
    let roots: [f32; 2] = if qa.abs() < 1e-9 {
        if qb.abs() < 1e-12 {
            [f32::NAN; 2]
        } else {
            [-qc / qb, f32::NAN]
        }
    } else {
        let disc = qb * qb - 4.0 * qa * qc;
        if disc < 0.0 {
            [f32::NAN; 2]
        } else {
            let s = disc.sqrt();
            [(-qb - s) / (2.0 * qa), (-qb + s) / (2.0 * qa)]
        }
    };
    for t in roots {
        if t > EPS && t < best && (o[0] + t * d[0]).abs() <= g.half {
            best = t;
        }
    }
    let sw = g.sidewalk_y();
    if d[1].abs() > 1e-9 {
        let t = (sw - oy) / d[1];
        let x = (o[0] + t * d[0]).abs();
        if t > EPS && t < best && x > g.half && x < 80.0 {
            best = t;
        }
    }
    if d[0].abs() > 1e-9 {
        let curb_low = g.road_y(g.half);
        for xs in [-g.half, g.half] {
            let t = (xs - ox) / d[0];
            let y = oy + t * d[1];
            if t > EPS && t < best && y >= curb_low && y <= sw {
                best = t;
            }
        }
    }
    best.is_finite().then_some(best)
}

/// An object in view, with its screen rows/columns (conservative) and time offset.
struct Vis<'a> {
    idx: usize,
    parts: &'a [Shape],
    obstacle: bool,
    offset: V3,
    u0: usize,
    u1: usize,
    v0: usize,
    v1: usize,
    /// Nearest depth of its bounding box (m).
    z_near: f32,
}

/// The objects the camera at `pose` sees at `time`.
fn visible<'a>(
    scene: &'a Scene,
    cam: &StereoCamera,
    pose: Pose,
    time: f32,
    width: usize,
    height: usize,
) -> Vec<Vis<'a>> {
    let mut vis = Vec::new();
    for (idx, obj) in scene.objects.iter().enumerate() {
        let offset = [
            obj.velocity[0] * time,
            obj.velocity[1] * time,
            obj.velocity[2] * time,
        ];
        let (mut lo, mut hi) = ([f32::MAX; 3], [f32::MIN; 3]);
        for p in &obj.parts {
            let (a, b) = p.bounds();
            for k in 0..3 {
                lo[k] = lo[k].min(a[k] + offset[k]);
                hi[k] = hi[k].max(b[k] + offset[k]);
            }
        }
        let mut zs = (f32::MAX, f32::MIN);
        let (mut umin, mut umax, mut vmin, mut vmax) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
        for cx in [lo[0], hi[0]] {
            for cy in [lo[1], hi[1]] {
                for cz in [lo[2], hi[2]] {
                    let c = pose.to_camera([cx, cy, cz]);
                    zs = (zs.0.min(c[2]), zs.1.max(c[2]));
                    if c[2] > 0.05 {
                        let u = cam.fx as f32 * c[0] / c[2] + cam.cx as f32;
                        let v = cam.fy as f32 * c[1] / c[2] + cam.cy as f32;
                        umin = umin.min(u);
                        umax = umax.max(u);
                        vmin = vmin.min(v);
                        vmax = vmax.max(v);
                    }
                }
            }
        }
        if zs.1 <= 0.05 || zs.0 > 300.0 {
            continue;
        }
        let (u0, u1, v0, v1) = if zs.0 <= 0.05 {
            (0, width, 0, height)
        } else {
            let clip = |x: f32, n: usize| (x.max(0.0) as usize).min(n);
            (
                clip(umin - 1.0, width),
                clip(umax + 2.0, width),
                clip(vmin - 1.0, height),
                clip(vmax + 2.0, height),
            )
        };
        if u0 >= u1 || v0 >= v1 {
            continue;
        }
        vis.push(Vis {
            idx,
            parts: &obj.parts,
            obstacle: obj.is_obstacle(),
            offset,
            u0,
            u1,
            v0,
            v1,
            z_near: zs.0.max(0.05),
        });
    }
    vis
}

/// Renders depth with and without obstacles at time `time` (seconds; moving objects advance).
pub fn render(
    scene: &Scene,
    cam: &StereoCamera,
    pose: Pose,
    time: f32,
    width: usize,
    height: usize,
) -> Raster {
    let vis = visible(scene, cam, pose, time, width, height);
    let mut depth = vec![f32::INFINITY; width * height];
    let mut depth_static = vec![f32::INFINITY; width * height];
    let mut obstacle = vec![0u32; width * height];
    let ax = cam.column_slopes(width);
    depth
        .par_chunks_mut(width)
        .zip(depth_static.par_chunks_mut(width))
        .zip(obstacle.par_chunks_mut(width))
        .enumerate()
        .for_each(|(v, ((drow, srow), orow))| {
            let b = ((v as f64 - cam.cy) / cam.fy) as f32;
            for u in 0..width {
                if let Some(t) = hit_ground(&scene.ground, pose.origin, pose.dir(ax[u], b)) {
                    drow[u] = t;
                    srow[u] = t;
                }
            }
            for o in vis.iter().filter(|o| v >= o.v0 && v < o.v1) {
                let origin = [
                    pose.origin[0] - o.offset[0],
                    pose.origin[1] - o.offset[1],
                    pose.origin[2] - o.offset[2],
                ];
                for u in o.u0..o.u1 {
                    let d = pose.dir(ax[u], b);
                    let mut best = f32::INFINITY;
                    for p in o.parts {
                        if let Some(t) = hit_shape(p, origin, d) {
                            best = best.min(t);
                        }
                    }
                    if best < drow[u] {
                        drow[u] = best;
                        orow[u] = if o.obstacle { o.idx as u32 + 1 } else { 0 };
                    }
                    if !o.obstacle && best < srow[u] {
                        srow[u] = best;
                    }
                }
            }
        });
    Raster {
        width,
        height,
        depth,
        depth_static,
        obstacle,
    }
}

/// Stereo-matcher artefacts on a clean disparity row: pixels the right camera cannot see
/// (left-occlusion bands and the left border) become invalid, then truncated Gaussian
/// sub-pixel noise, sparse speckle holes and 1/256 px quantisation.
pub fn stereo_effects(
    disp: &mut [f32],
    width: usize,
    sigma: f32,
    speckle: f64,
    rng: &mut ChaCha8Rng,
) {
    for row in disp.chunks_mut(width) {
        // Occluded in the right view: some pixel further right maps to the same or a smaller
        // right-image column (and so is closer).
        let mut min_right = f32::INFINITY;
        for u in (0..width).rev() {
            let d = row[u];
            if d <= 0.0 {
                continue;
            }
            let xr = u as f32 - d;
            if xr < 0.0 || xr >= min_right {
                row[u] = 0.0;
            } else {
                min_right = xr;
            }
        }
        let normal = rand_distr::Normal::new(0.0f32, 1.0).expect("valid normal");
        let mut u = 0;
        while u < width {
            if rng.random_bool(speckle) {
                let run = rng.random_range(1..5).min(width - u);
                row[u..u + run].fill(0.0);
                u += run;
                continue;
            }
            if row[u] > 0.0 {
                let n: f32 = rng.sample::<f32, _>(normal).clamp(-3.0, 3.0) * sigma;
                row[u] = ((row[u] + n).max(1.0 / 256.0) * 256.0).round() / 256.0;
            }
            u += 1;
        }
    }
}

/// Per-row RNG streams derived from (seed, frame), so rayon scheduling cannot change output.
pub fn frame_rng(seed: u64, frame: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(
        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ frame.wrapping_add(0x1234_5678),
    )
}

/// Outward unit normal of shape `s` at its surface point `p` (object frame).
fn shape_normal(s: &Shape, p: V3) -> V3 {
    let unit = |v: V3| {
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-9);
        v.map(|c| c / n)
    };
    match s {
        Shape::Box { min, max } | Shape::Facade { min, max, .. } => {
            // The face the point lies closest to.
            let mut best = (f32::INFINITY, [0.0; 3]);
            for k in 0..3 {
                for (plane, sign) in [(min[k], -1.0), (max[k], 1.0)] {
                    let dist = (p[k] - plane).abs();
                    if dist < best.0 {
                        let mut n = [0.0; 3];
                        n[k] = sign;
                        best = (dist, n);
                    }
                }
            }
            best.1
        }
        Shape::Cylinder { x, z, y1, .. } => {
            if (p[1] - y1).abs() < 1e-3 {
                [0.0, 1.0, 0.0]
            } else {
                unit([p[0] - x, 0.0, p[2] - z])
            }
        }
        Shape::Ellipsoid { c, r } => unit([
            (p[0] - c[0]) / (r[0] * r[0]),
            (p[1] - c[1]) / (r[1] * r[1]),
            (p[2] - c[2]) / (r[2] * r[2]),
        ]),
    }
}

/// Which part of the ground a point on it is, and its normal.
fn ground_surface(g: &Ground, p: V3) -> (Surface, V3) {
    let ax = p[0].abs();
    if ax <= g.half && (p[1] - g.road_y(p[0])).abs() < 1e-3 {
        let n = [2.0 * g.camber * p[0], 1.0, 0.0];
        let l = (n[0] * n[0] + 1.0).sqrt();
        (Surface::Road, [n[0] / l, 1.0 / l, 0.0])
    } else if (p[1] - g.sidewalk_y()).abs() < 1e-3 {
        (Surface::Sidewalk, [0.0, 1.0, 0.0])
    } else {
        (Surface::Curb, [-p[0].signum(), 0.0, 0.0])
    }
}

/// Renders the left and right camera images of the scene at `time` (8-bit grey levels held as
/// 16-bit, see [`crate::stereo::Grey`]): the right camera sits `baseline` to the right of the
/// left one with the same orientation and intrinsics (its principal point offset by `doffs`),
/// so the images form a rectified pair whose true disparity is [`StereoCamera::disparity`].
#[allow(clippy::too_many_arguments)]
pub fn render_images(
    scene: &Scene,
    cam: &StereoCamera,
    pose: Pose,
    time: f32,
    width: usize,
    height: usize,
    style: &Style,
    noise_seed: u64,
) -> (Grey, Grey) {
    let vis = visible(scene, cam, pose, time, width, height);
    let eye = |right: bool| -> Grey {
        // The right camera sits one baseline along the left camera's x axis.
        let shift = if right { cam.baseline as f32 } else { 0.0 };
        let x_axis = pose.rotate([1.0, 0.0, 0.0]);
        let origin = [
            pose.origin[0] + shift * x_axis[0],
            pose.origin[1] + shift * x_axis[1],
            pose.origin[2] + shift * x_axis[2],
        ];
        let cx = if right { cam.cx + cam.doffs } else { cam.cx };
        let ax: Vec<f32> = (0..width)
            .map(|u| ((u as f64 - cx) / cam.fx) as f32)
            .collect();
        let mut img = vec![0u16; width * height];
        img.par_chunks_mut(width).enumerate().for_each(|(v, row)| {
            let mut rng = frame_rng(noise_seed ^ (right as u64) << 40, v as u64);
            let normal = rand_distr::Normal::new(0.0f32, 1.0).expect("valid normal");
            let b = ((v as f64 - cam.cy) / cam.fy) as f32;
            for (u, px) in row.iter_mut().enumerate() {
                let d = pose.dir(ax[u], b);
                let mut best = f32::INFINITY;
                let mut hit: Option<(usize, usize)> = None;
                if let Some(t) = hit_ground(&scene.ground, origin, d) {
                    best = t;
                }
                for (k, o) in vis.iter().enumerate() {
                    // The right view sees each object shifted left by its disparity.
                    let reach = if right {
                        (cam.fx as f32 * cam.baseline as f32 / o.z_near) as usize + 2
                    } else {
                        0
                    };
                    if v < o.v0 || v >= o.v1 || u < o.u0.saturating_sub(reach) || u >= o.u1 {
                        continue;
                    }
                    let oo = [
                        origin[0] - o.offset[0],
                        origin[1] - o.offset[1],
                        origin[2] - o.offset[2],
                    ];
                    for (pi, p) in o.parts.iter().enumerate() {
                        if let Some(t) = hit_shape(p, oo, d) {
                            if t < best {
                                best = t;
                                hit = Some((k, pi));
                            }
                        }
                    }
                }
                let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                let footprint = best * len / cam.fx as f32;
                let value = if !best.is_finite() {
                    let a = texture::albedo(
                        Surface::Sky,
                        origin,
                        d.map(|c| c / len),
                        1.0,
                        scene.lane_width,
                        scene.ground.half,
                        style,
                    );
                    texture::shade(a, [0.0, 1.0, 0.0], true, style)
                } else {
                    let pw = at(origin, d, best);
                    let (surface, n, pt) = match hit {
                        None => {
                            let (s, n) = ground_surface(&scene.ground, pw);
                            (s, n, pw)
                        }
                        Some((k, pi)) => {
                            let o = &vis[k];
                            let po = [
                                pw[0] - o.offset[0],
                                pw[1] - o.offset[1],
                                pw[2] - o.offset[2],
                            ];
                            let class = scene.objects[o.idx].class;
                            let s = Surface::Object {
                                index: o.idx,
                                class,
                                part: pi,
                            };
                            (s, shape_normal(&o.parts[pi], po), po)
                        }
                    };
                    let a = texture::albedo(
                        surface,
                        pt,
                        n,
                        footprint,
                        scene.lane_width,
                        scene.ground.half,
                        style,
                    );
                    texture::shade(a, n, false, style)
                };
                let gain = if right { style.right_gain } else { 1.0 };
                let noisy = value * gain + style.noise * rng.sample::<f32, _>(normal);
                *px = (noisy.round().clamp(0.0, 255.0) as u16) * 257;
            }
        });
        Grey {
            width,
            height,
            data: img,
        }
    };
    let (l, r) = rayon::join(|| eye(false), || eye(true));
    (l, r)
}
