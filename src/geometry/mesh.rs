//! Triangle meshes from disparity.
//!
//! `grid`: two triangles per pixel quad of the organised cloud. `adaptive`: a plane is an affine
//! function of (u, v) in disparity, so planar parts need few vertices; vertices are inserted
//! greedily where the piecewise-affine interpolation deviates, Delaunay-triangulated in the
//! image plane with spade, and lifted to 3-D. Both drop triangles across depth
//! discontinuities: an edge spanning L pixels is a discontinuity when its relative depth
//! change exceeds `depth_jump`·L, i.e. the jump exceeds depth_jump·fx pixel footprints (Z/fx)
//! per pixel of image distance.

use rayon::prelude::*;
use spade::{DelaunayTriangulation, Point2, Triangulation};

use crate::calib::StereoCamera;
use crate::disparity::{Disparity, Mask};

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum MeshMode {
    None,
    Grid,
    Adaptive,
}

#[derive(Clone, Copy, Debug)]
pub struct MeshConfig {
    /// Largest relative depth change per pixel of image distance along a triangle edge.
    pub depth_jump: f32,
    /// Adaptive mode: largest relative depth deviation from the per-pixel surface.
    pub tolerance: f32,
    /// Adaptive mode: disparity noise (px) the mesh need not follow; deviations below it never
    /// add vertices. 0 for exact data.
    pub noise_px: f32,
    /// Adaptive mode: the noise floor also rises to this many times the frame's own estimated
    /// residual noise (`disparity_noise`), so matcher noise does not drive refinement.
    pub noise_sigmas: f32,
    /// Adaptive mode: spacing of the initial vertex lattice, pixels.
    pub lattice: usize,
    /// Adaptive mode: invalid islands up to this many pixels (stereo speckles) are bridged
    /// by the surface around them instead of being cut out, which would cost a vertex on
    /// every pixel of their outline.
    pub bridge_px: usize,
    pub max_depth: f32,
}

impl Default for MeshConfig {
    fn default() -> Self {
        MeshConfig {
            depth_jump: 0.05,
            tolerance: 0.005,
            noise_px: 0.25,
            noise_sigmas: 5.0,
            lattice: 32,
            bridge_px: 16,
            max_depth: 80.0,
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    /// 1 where the vertex's disparity was filled by inpainting.
    pub filled: Vec<u8>,
    pub triangles: Vec<[u32; 3]>,
}

/// Adaptive mesh quality against the per-pixel (grid) surface, over the pixels it covers.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct MeshStats {
    pub triangles: usize,
    pub vertices: usize,
    /// Relative depth deviation |Z_mesh − Z_pixel| / Z_pixel.
    pub max_deviation: f32,
    pub mean_deviation: f32,
    /// The disparity deviation (px) below which refinement ignored a pixel in this frame.
    pub noise_px: f32,
}

struct Surface<'a> {
    d: &'a Disparity,
    /// Invalid pixels of small islands, which triangles may span.
    bridged: Vec<bool>,
    fb: f32,
    doffs: f32,
    /// fb / max_depth: the smallest d + doffs whose depth is within range.
    min_den: f32,
}

impl<'a> Surface<'a> {
    fn new(d: &'a Disparity, cam: &StereoCamera, max_depth: f32) -> Self {
        let fb = (cam.fx * cam.baseline) as f32;
        Surface {
            d,
            bridged: Vec::new(),
            fb,
            doffs: cam.doffs as f32,
            min_den: fb / max_depth,
        }
    }

    #[inline]
    fn depth(&self, i: usize) -> Option<f32> {
        let disp = self.d.data[i];
        self.valid(disp).then(|| self.fb / (disp + self.doffs))
    }

    /// A measurement: positive disparity and a depth within `max_depth`, tested as
    /// d + doffs ≥ fb / max_depth so that scans need no division per pixel.
    #[inline]
    fn valid(&self, disp: f32) -> bool {
        let den = disp + self.doffs;
        disp > 0.0 && den > 0.0 && den >= self.min_den
    }
}

#[inline]
fn jump(za: f32, zb: f32, len: f32, tau: f32) -> bool {
    (za - zb).abs() > tau * len * za.min(zb)
}

fn lift(cam: &StereoCamera, u: usize, v: usize, z: f32) -> [f32; 3] {
    [
        ((u as f64 - cam.cx) / cam.fx) as f32 * z,
        ((v as f64 - cam.cy) / cam.fy) as f32 * z,
        z,
    ]
}

/// Two triangles per pixel quad; quads with an invalid corner lose the triangles that use
/// it, and triangles across a discontinuity are dropped.
pub fn grid_mesh(
    d: &Disparity,
    cam: &StereoCamera,
    filled: Option<&Mask>,
    cfg: &MeshConfig,
) -> Mesh {
    let (w, h) = (d.width, d.height);
    let s = Surface::new(d, cam, cfg.max_depth);
    let mut index = vec![u32::MAX; w * h];
    let mut depth = vec![0f32; w * h];
    let mut mesh = Mesh::default();
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            if let Some(z) = s.depth(i) {
                index[i] = mesh.vertices.len() as u32;
                depth[i] = z;
                mesh.vertices.push(lift(cam, u, v, z));
                mesh.filled
                    .push(filled.map_or(0, |m| (m.data[i] != 0) as u8));
            }
        }
    }
    let tau = cfg.depth_jump;
    let ok = |a: usize, b: usize, c: usize| {
        index[a] != u32::MAX
            && index[b] != u32::MAX
            && index[c] != u32::MAX
            && !jump(depth[a], depth[b], 1.0, tau)
            && !jump(depth[b], depth[c], 1.0, tau)
            && !jump(depth[a], depth[c], std::f32::consts::SQRT_2, tau)
    };
    for v in 0..h.saturating_sub(1) {
        for u in 0..w.saturating_sub(1) {
            let (a, b, c, e) = (
                v * w + u,
                v * w + u + 1,
                (v + 1) * w + u,
                (v + 1) * w + u + 1,
            );
            // Split along a–e; winding counter-clockwise as seen from the camera (y down).
            if ok(a, c, e) {
                mesh.triangles.push([index[a], index[c], index[e]]);
            }
            if ok(a, e, b) {
                mesh.triangles.push([index[a], index[e], index[b]]);
            }
        }
    }
    mesh
}

/// Greedy-insertion adaptive mesh; returns the mesh and its deviation from the pixel surface.
pub fn adaptive_mesh(
    d: &Disparity,
    cam: &StereoCamera,
    filled: Option<&Mask>,
    cfg: &MeshConfig,
) -> (Mesh, MeshStats) {
    let (w, h) = (d.width, d.height);
    let mut s = Surface::new(d, cam, cfg.max_depth);
    // Depth per pixel once (0 = invalid): the seed test reads each pixel five times.
    let mut depth = vec![0f32; w * h];
    depth
        .par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(v, row)| {
            for (u, z) in row.iter_mut().enumerate() {
                *z = s.depth(v * w + u).unwrap_or(0.0);
            }
        });
    let valid: Vec<bool> = depth.iter().map(|&z| z > 0.0).collect();
    s.bridged = small_islands(&valid, w, h, cfg.bridge_px);
    let tau = cfg.depth_jump;
    // Seeds: a coarse lattice, the image border every lattice step, and every valid pixel on
    // the outline of a valid region or beside a discontinuity (where no plane continues).
    let step = cfg.lattice.max(2);
    let mut is_vertex = vec![false; w * h];
    is_vertex
        .par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(v, out)| {
            for (u, seed) in out.iter_mut().enumerate() {
                let i = v * w + u;
                let z = depth[i];
                if z <= 0.0 {
                    continue;
                }
                let lattice = (u % step == 0 || u == w - 1) && (v % step == 0 || v == h - 1);
                let mut edge = false;
                let mut near = |j: usize| {
                    let zj = depth[j];
                    edge |= if zj > 0.0 {
                        jump(z, zj, 1.0, tau)
                    } else {
                        !s.bridged[j]
                    };
                };
                neighbours4(i, w, h, &mut near);
                *seed = lattice || edge;
            }
        });
    let seeds: Vec<Point2<f64>> = (0..w * h)
        .filter(|&i| is_vertex[i])
        .map(|i| Point2::new((i % w) as f64, (i / w) as f64))
        .collect();
    let mut stats = MeshStats::default();
    if seeds.len() < 3 {
        return (Mesh::default(), stats);
    }
    let Ok(mut tri) = DelaunayTriangulation::<Point2<f64>>::bulk_load(seeds) else {
        return (Mesh::default(), stats);
    };
    let pix = |p: Point2<f64>| p.y as usize * w + p.x as usize;
    // Refinement rounds: each bad triangle gets its worst pixel as a new vertex. Delaunay
    // insertion only creates faces around the new vertex, so the next round scans just the
    // faces incident to this round's vertices; every other face was scanned and stays as it is.
    // Each face travels with one corner, the insertion's starting point for locating the
    // face's worst pixel (which lies inside it).
    type Face = ([usize; 3], spade::handles::FixedVertexHandle);
    let key = |face: spade::handles::FaceHandle<spade::handles::InnerTag, _, _, _, _>| -> Face {
        let mut t = face.positions().map(pix);
        t.sort_unstable();
        (t, face.vertices()[0].fix())
    };
    let noise_px = cfg.noise_px.max(cfg.noise_sigmas * disparity_noise(d));
    stats.noise_px = noise_px;
    // Every face of the final triangulation was scanned in the round that created it; its
    // coverage and deviation are kept here so the final pass need not scan again.
    let mut scanned: rustc_hash::FxHashMap<[usize; 3], Coverage> = Default::default();
    let mut pending: Vec<Face> = tri.inner_faces().map(key).collect();
    for _ in 0..64 {
        let results: Vec<(Face, Scan)> = pending
            .par_iter()
            .map(|&f| (f, scan_triangle(&s, w, f.0, cfg.tolerance, noise_px)))
            .collect();
        let mut inserts = Vec::new();
        scanned.reserve(results.len());
        for ((t, corner), scan) in results {
            if let Some(p) = scan.worst.filter(|&p| !is_vertex[p]) {
                inserts.push((p, corner));
            }
            scanned.insert(t, scan.coverage);
        }
        inserts.sort_unstable_by_key(|x| x.0);
        inserts.dedup_by_key(|x| x.0);
        if inserts.is_empty() {
            break;
        }
        let mut added = Vec::with_capacity(inserts.len());
        for (p, corner) in inserts {
            is_vertex[p] = true;
            let at = Point2::new((p % w) as f64, (p / w) as f64);
            if let Ok(v) = tri.insert_with_hint(at, corner) {
                added.push(v);
            }
        }
        let mut next = rustc_hash::FxHashMap::default();
        for v in added {
            for e in tri.vertex(v).out_edges() {
                if let Some(f) = e.face().as_inner() {
                    let (t, corner) = key(f);
                    next.insert(t, corner);
                }
            }
        }
        pending = next.into_iter().collect();
        pending.sort_unstable_by_key(|x| x.0);
    }
    // Keep triangles with every covered pixel valid and no edge across a discontinuity.
    let mut mesh = Mesh::default();
    let mut index = vec![u32::MAX; w * h];
    let (mut dev_sum, mut dev_n, mut dev_max) = (0f64, 0usize, 0f32);
    let faces: Vec<[usize; 3]> = tri.inner_faces().map(|f| f.positions().map(pix)).collect();
    let kept: Vec<Option<(Coverage, [f32; 3])>> = faces
        .par_iter()
        .map(|&t| {
            // Vertices are valid pixels, whose depths the seed pass computed.
            let z = t.map(|i| depth[i]);
            let len = |a: usize, b: usize| {
                let (ua, va, ub, vb) = (
                    (t[a] % w) as f32,
                    (t[a] / w) as f32,
                    (t[b] % w) as f32,
                    (t[b] / w) as f32,
                );
                ((ua - ub).powi(2) + (va - vb).powi(2)).sqrt()
            };
            if jump(z[0], z[1], len(0, 1), tau)
                || jump(z[1], z[2], len(1, 2), tau)
                || jump(z[0], z[2], len(0, 2), tau)
            {
                return None;
            }
            let mut sorted = t;
            sorted.sort_unstable();
            // Only faces left unscanned when the round limit stopped refinement miss here.
            let cov = match scanned.get(&sorted) {
                Some(c) => *c,
                None => scan_triangle(&s, w, t, f32::INFINITY, f32::INFINITY).coverage,
            };
            (cov.invalid == 0).then_some((cov, z))
        })
        .collect();
    for (&t, scan) in faces.iter().zip(kept) {
        let Some((cov, z)) = scan else {
            continue;
        };
        dev_sum += cov.dev_sum;
        dev_n += cov.covered;
        dev_max = dev_max.max(cov.dev_max);
        let mut ids = [0u32; 3];
        for k in 0..3 {
            if index[t[k]] == u32::MAX {
                index[t[k]] = mesh.vertices.len() as u32;
                mesh.vertices.push(lift(cam, t[k] % w, t[k] / w, z[k]));
                mesh.filled
                    .push(filled.map_or(0, |m| (m.data[t[k]] != 0) as u8));
            }
            ids[k] = index[t[k]];
        }
        // Orient like the grid mesh (counter-clockwise in the y-down image = clockwise in math axes).
        let (p0, p1, p2) = (t[0], t[1], t[2]);
        let cross = ((p1 % w) as i64 - (p0 % w) as i64) * ((p2 / w) as i64 - (p0 / w) as i64)
            - ((p1 / w) as i64 - (p0 / w) as i64) * ((p2 % w) as i64 - (p0 % w) as i64);
        if cross > 0 {
            ids.swap(1, 2);
        }
        mesh.triangles.push(ids);
    }
    stats.triangles = mesh.triangles.len();
    stats.vertices = mesh.vertices.len();
    stats.max_deviation = dev_max;
    stats.mean_deviation = if dev_n > 0 {
        (dev_sum / dev_n as f64) as f32
    } else {
        0.0
    };
    (mesh, stats)
}

/// Mean relative depth error |Z_mesh − Z_true| / Z_true of `mesh` (built from `cam`'s image)
/// over the pixels its faces cover where `truth` is valid, and that pixel count: how close a
/// mesh of noisy disparity stays to the surface the noise hides.
pub fn depth_error(mesh: &Mesh, cam: &StereoCamera, truth: &Disparity) -> (f32, usize) {
    let (w, h) = (truth.width, truth.height);
    let (fb, doffs) = ((cam.fx * cam.baseline) as f32, cam.doffs as f32);
    // Vertices back to their pixels and disparities.
    let px: Vec<(f32, f32, f32)> = mesh
        .vertices
        .iter()
        .map(|p| {
            let u = (p[0] / p[2]) as f64 * cam.fx + cam.cx;
            let v = (p[1] / p[2]) as f64 * cam.fy + cam.cy;
            (u.round() as f32, v.round() as f32, fb / p[2] - doffs)
        })
        .collect();
    let (sum, n) = mesh
        .triangles
        .par_iter()
        .map(|t| {
            let q = t.map(|i| px[i as usize]);
            let det = (q[1].1 - q[2].1) * (q[0].0 - q[2].0) + (q[2].0 - q[1].0) * (q[0].1 - q[2].1);
            let (mut sum, mut n) = (0f64, 0usize);
            if det.abs() < 1e-9 {
                return (sum, n);
            }
            let lo = |k: fn(&(f32, f32, f32)) -> f32| q.iter().map(k).fold(f32::MAX, f32::min);
            let hi = |k: fn(&(f32, f32, f32)) -> f32| q.iter().map(k).fold(f32::MIN, f32::max);
            let (x0, x1) = (lo(|p| p.0).max(0.0), hi(|p| p.0).min(w as f32 - 1.0));
            let (y0, y1) = (lo(|p| p.1).max(0.0), hi(|p| p.1).min(h as f32 - 1.0));
            for y in y0 as usize..=y1 as usize {
                for x in x0 as usize..=x1 as usize {
                    let (fx, fy) = (x as f32, y as f32);
                    let l0 = ((q[1].1 - q[2].1) * (fx - q[2].0)
                        + (q[2].0 - q[1].0) * (fy - q[2].1))
                        / det;
                    let l1 = ((q[2].1 - q[0].1) * (fx - q[2].0)
                        + (q[0].0 - q[2].0) * (fy - q[2].1))
                        / det;
                    let l2 = 1.0 - l0 - l1;
                    // Half-open on one side so shared edges count once.
                    if l0 < 0.0 || l1 < 0.0 || l2 <= 0.0 {
                        continue;
                    }
                    let d_true = truth.data[y * w + x];
                    if d_true <= 0.0 {
                        continue;
                    }
                    let d_mesh = l0 * q[0].2 + l1 * q[1].2 + l2 * q[2].2;
                    sum += ((d_true - d_mesh) / (d_mesh + doffs)).abs() as f64;
                    n += 1;
                }
            }
            (sum, n)
        })
        .reduce(|| (0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
    ((sum / n.max(1) as f64) as f32, n)
}

/// Calls `f` with each 4-neighbour of pixel `i` inside the w×h image.
#[inline]
fn neighbours4(i: usize, w: usize, h: usize, mut f: impl FnMut(usize)) {
    let (x, y) = (i % w, i / w);
    if x > 0 {
        f(i - 1);
    }
    if x + 1 < w {
        f(i + 1);
    }
    if y > 0 {
        f(i - w);
    }
    if y + 1 < h {
        f(i + w);
    }
}

/// Invalid pixels in 4-connected invalid islands of at most `max` pixels that do not touch
/// the image border.
fn small_islands(valid: &[bool], w: usize, h: usize, max: usize) -> Vec<bool> {
    let mut out = vec![false; w * h];
    if max == 0 {
        return out;
    }
    let mut seen = vec![false; w * h];
    let mut stack = Vec::new();
    let mut island = Vec::new();
    for start in 0..w * h {
        if valid[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        island.clear();
        let mut border = false;
        while let Some(p) = stack.pop() {
            island.push(p);
            let (x, y) = (p % w, p / w);
            border |= x == 0 || y == 0 || x == w - 1 || y == h - 1;
            let mut visit = |q: usize| {
                if !valid[q] && !seen[q] {
                    seen[q] = true;
                    stack.push(q);
                }
            };
            neighbours4(p, w, h, &mut visit);
        }
        if island.len() <= max && !border {
            for &p in &island {
                out[p] = true;
            }
        }
    }
    out
}

/// What a triangle covers, independent of the refinement thresholds.
#[derive(Clone, Copy, Default)]
struct Coverage {
    /// Invalid pixels not bridged.
    invalid: usize,
    covered: usize,
    /// Relative depth deviation of the covered pixels from the face.
    dev_sum: f64,
    dev_max: f32,
}

#[derive(Default)]
struct Scan {
    /// Pixel with the largest deviation above the tolerance (or a valid pixel beside an
    /// invalid one, when the triangle mixes both).
    worst: Option<usize>,
    coverage: Coverage,
}

/// Residual disparity noise of a frame (px): the robust (MAD) spread of the horizontal second
/// difference d(u) − (d(u−1) + d(u+1))/2 over valid pixel triples. It vanishes on planes, whose
/// disparity is affine in (u, v), and discontinuities are too rare to move a median, so what it
/// measures is the matcher's noise — scaled as the residual of a pixel against the affine
/// interpolation of noisy corners (σ·√1.5 for i.i.d. noise σ). Every other row and triple is
/// sampled.
pub fn disparity_noise(d: &Disparity) -> f32 {
    let w = d.width;
    let mut e: Vec<f32> = d
        .data
        .chunks_exact(w.max(1))
        .step_by(2)
        .flat_map(|row| {
            row.windows(3)
                .step_by(2)
                .filter(|&t| t[0] > 0.0 && t[1] > 0.0 && t[2] > 0.0)
                .map(|t| (t[1] - 0.5 * (t[0] + t[2])).abs())
        })
        .filter(|v| v.is_finite())
        .collect();
    if e.is_empty() {
        return 0.0;
    }
    let mid = e.len() / 2;
    let (_, m, _) = e.select_nth_unstable_by(mid, f32::total_cmp);
    1.4826 * *m
}

/// Visits the pixels inside triangle `t` (pixel indices) and compares each pixel's disparity
/// with the affine interpolation from the corners. A pixel is bad when its relative depth
/// deviation exceeds `tolerance` and its disparity deviation exceeds `noise_px`.
///
/// With Z = fb / (d + doffs), the relative depth deviation of a pixel of disparity d from the
/// interpolated d̂ is |d − d̂| / (d̂ + doffs): one division per pixel, no depths needed.
fn scan_triangle(s: &Surface, w: usize, t: [usize; 3], tolerance: f32, noise_px: f32) -> Scan {
    let p = t.map(|i| ((i % w) as f32, (i / w) as f32, s.d.data[i]));
    let det = (p[1].1 - p[2].1) * (p[0].0 - p[2].0) + (p[2].0 - p[1].0) * (p[0].1 - p[2].1);
    let mut scan = Scan::default();
    if det.abs() < 1e-9 {
        return scan;
    }
    let (x0, x1) = (
        p.iter().map(|q| q.0).fold(f32::MAX, f32::min),
        p.iter().map(|q| q.0).fold(f32::MIN, f32::max),
    );
    let (y0, y1) = (
        p.iter().map(|q| q.1).fold(f32::MAX, f32::min),
        p.iter().map(|q| q.1).fold(f32::MIN, f32::max),
    );
    // Along a row each barycentric coordinate is affine in x: l_k = a_k·x + b_k(y). Its
    // sign bounds the row's span, so thin triangles do not cost their bounding box.
    let a = [
        (p[1].1 - p[2].1) / det,
        (p[2].1 - p[0].1) / det,
        -((p[1].1 - p[2].1) + (p[2].1 - p[0].1)) / det,
    ];
    let mut worst_dev = tolerance;
    let mut mixed_candidate = None;
    let cov = &mut scan.coverage;
    for y in y0 as usize..=y1 as usize {
        let fy = y as f32;
        let b0 = (p[2].0 - p[1].0) * (fy - p[2].1) / det - a[0] * p[2].0;
        let b1 = (p[0].0 - p[2].0) * (fy - p[2].1) / det - a[1] * p[2].0;
        let b = [b0, b1, 1.0 - b0 - b1];
        let (mut lo, mut hi) = (x0, x1);
        let mut empty = false;
        for k in 0..3 {
            if a[k] > 0.0 {
                lo = lo.max(-b[k] / a[k]);
            } else if a[k] < 0.0 {
                hi = hi.min(-b[k] / a[k]);
            } else {
                empty |= b[k] < -1e-3;
            }
        }
        if empty || hi < lo - 1.0 {
            continue;
        }
        // One pixel of slack each side: the exact test below decides.
        let xs = ((lo - 1.0).floor().max(x0)) as usize;
        let xe = ((hi + 1.0).ceil().min(x1)) as usize;
        let row = &s.d.data[y * w..(y + 1) * w];
        for (x, &d) in row.iter().enumerate().take(xe + 1).skip(xs) {
            let fx = x as f32;
            let l0 = a[0] * fx + b0;
            let l1 = a[1] * fx + b1;
            let l2 = 1.0 - l0 - l1;
            const E: f32 = -1e-4;
            if l0 < E || l1 < E || l2 < E {
                continue;
            }
            let i = y * w + x;
            if t.contains(&i) {
                continue;
            }
            if !s.valid(d) {
                cov.invalid += !s.bridged[i] as usize;
                continue;
            }
            let d_interp = l0 * p[0].2 + l1 * p[1].2 + l2 * p[2].2;
            let resid = (d - d_interp).abs();
            let dev = resid / (d_interp + s.doffs);
            cov.covered += 1;
            cov.dev_sum += dev as f64;
            cov.dev_max = cov.dev_max.max(dev);
            if dev > worst_dev && resid > noise_px {
                worst_dev = dev;
                scan.worst = Some(i);
            }
            if mixed_candidate.is_none() {
                mixed_candidate = Some(i);
            }
        }
    }
    if scan.worst.is_none() && cov.invalid > 0 {
        scan.worst = mixed_candidate;
    }
    scan
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> StereoCamera {
        StereoCamera {
            fx: 600.0,
            fy: 600.0,
            cx: 159.5,
            cy: 119.5,
            baseline: 0.25,
            doffs: 0.0,
        }
    }

    /// A slanted plane in disparity: d = a + b·u + c·v.
    fn plane(w: usize, h: usize) -> Disparity {
        let mut d = Disparity::new(w, h);
        for v in 0..h {
            for u in 0..w {
                d.set(u, v, 20.0 + 0.02 * u as f32 + 0.05 * v as f32);
            }
        }
        d
    }

    #[test]
    fn adaptive_bridges_speckles_but_not_large_holes() {
        let (w, h) = (120, 90);
        let clean = plane(w, h);
        let mut d = clean.clone();
        // Single-pixel speckles on a grid, and one 20×20 hole.
        for v in (5..h - 5).step_by(7) {
            for u in (5..w - 5).step_by(7) {
                d.set(u, v, 0.0);
            }
        }
        for v in 40..60 {
            for u in 60..80 {
                d.set(u, v, 0.0);
            }
        }
        let cfg = MeshConfig::default();
        let (speckled, _) = adaptive_mesh(&d, &cam(), None, &cfg);
        let (plain, _) = adaptive_mesh(&clean, &cam(), None, &cfg);
        assert!(
            speckled.triangles.len() < 3 * plain.triangles.len() + 200,
            "{} triangles with speckles vs {} without",
            speckled.triangles.len(),
            plain.triangles.len()
        );
        // No triangle covers the large hole's centre.
        let centre = [70.0f32, 50.0];
        let to_px = |p: [f32; 3]| {
            let c = cam();
            [
                (p[0] / p[2]) as f64 * c.fx + c.cx,
                (p[1] / p[2]) as f64 * c.fy + c.cy,
            ]
        };
        for t in &speckled.triangles {
            let q = t.map(|i| to_px(speckled.vertices[i as usize]));
            let side = |a: [f64; 2], b: [f64; 2]| {
                (b[0] - a[0]) * (centre[1] as f64 - a[1])
                    - (b[1] - a[1]) * (centre[0] as f64 - a[0])
            };
            let s = [side(q[0], q[1]), side(q[1], q[2]), side(q[2], q[0])];
            let inside = s.iter().all(|v| *v > 0.0) || s.iter().all(|v| *v < 0.0);
            assert!(!inside, "a triangle spans the 20×20 hole: {q:?}");
        }
    }

    #[test]
    fn grid_keeps_a_flat_plane_intact() {
        let (w, h) = (40, 30);
        let m = grid_mesh(&plane(w, h), &cam(), None, &MeshConfig::default());
        assert_eq!(m.vertices.len(), w * h);
        assert_eq!(m.triangles.len(), 2 * (w - 1) * (h - 1));
    }

    #[test]
    fn grid_drops_the_faces_across_a_step_edge() {
        let (w, h) = (40, 30);
        let mut d = plane(w, h);
        // Left half at 4 m, right half at 12 m: a step between columns 19 and 20.
        for v in 0..h {
            for u in 0..w {
                d.set(u, v, if u < 20 { 37.5 } else { 12.5 });
            }
        }
        let m = grid_mesh(&d, &cam(), None, &MeshConfig::default());
        assert_eq!(
            m.triangles.len(),
            2 * (w - 2) * (h - 1),
            "one column of quads lost"
        );
        for t in &m.triangles {
            let zs = t.map(|i| m.vertices[i as usize][2]);
            assert!(
                zs.iter().all(|z| (z - zs[0]).abs() < 1e-3),
                "a face spans the step: {zs:?}"
            );
        }
    }

    #[test]
    fn adaptive_needs_ten_times_fewer_triangles_on_piecewise_planar_scenes() {
        // Two slanted planes with a depth step, like a façade behind a car side.
        let (w, h) = (320, 240);
        let mut d = plane(w, h);
        for v in 60..180 {
            for u in 100..220 {
                d.set(u, v, 45.0 - 0.03 * u as f32 + 0.01 * v as f32);
            }
        }
        let c = MeshConfig {
            max_depth: 1000.0,
            noise_px: 0.0,
            ..MeshConfig::default()
        };
        let grid = grid_mesh(&d, &cam(), None, &c);
        let (adaptive, stats) = adaptive_mesh(&d, &cam(), None, &c);
        assert!(
            adaptive.triangles.len() * 10 <= grid.triangles.len(),
            "adaptive {} vs grid {}",
            adaptive.triangles.len(),
            grid.triangles.len()
        );
        assert!(stats.max_deviation <= 0.01, "{stats:?}");
        // No face of the adaptive mesh spans the step.
        for t in &adaptive.triangles {
            let zs = t.map(|i| adaptive.vertices[i as usize][2]);
            let (lo, hi) = (
                zs.iter().cloned().fold(f32::MAX, f32::min),
                zs.iter().cloned().fold(0f32, f32::max),
            );
            assert!(hi / lo < 1.5, "face spans the step: {zs:?}");
        }
    }

    /// Deterministic zero-mean noise, roughly uniform in [−a, a] (σ = a/√3).
    fn noisy(d: &Disparity, a: f32) -> Disparity {
        let mut out = d.clone();
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        for v in out.data.iter_mut() {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            *v += a * ((state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0);
        }
        out
    }

    #[test]
    fn the_noise_estimate_sees_matcher_noise_not_planes_or_steps() {
        let (w, h) = (200, 120);
        let mut d = plane(w, h);
        for v in 30..90 {
            for u in 50..120 {
                d.set(u, v, 45.0 - 0.03 * u as f32);
            }
        }
        assert!(disparity_noise(&d) < 1e-3, "{}", disparity_noise(&d));
        // Uniform noise of half-width a: σ = a/√3; the residual scale is σ·√1.5.
        let a = 0.3f32;
        let expect = a / 3f32.sqrt() * 1.5f32.sqrt();
        let got = disparity_noise(&noisy(&d, a));
        assert!((got / expect - 1.0).abs() < 0.25, "{got} vs {expect}");
    }

    #[test]
    fn matcher_noise_does_not_drive_adaptive_refinement() {
        let (w, h) = (320, 240);
        let cfg = MeshConfig {
            max_depth: 1000.0,
            ..MeshConfig::default()
        };
        let clean = plane(w, h);
        let (exact, _) = adaptive_mesh(&clean, &cam(), None, &cfg);
        // ±0.3 px is beyond the fixed 0.25 px floor, so only the frame's own estimate keeps
        // the mesh coarse.
        let (mesh, stats) = adaptive_mesh(&noisy(&clean, 0.3), &cam(), None, &cfg);
        assert!(stats.noise_px > 0.3, "{stats:?}");
        assert!(
            mesh.triangles.len() <= 2 * exact.triangles.len(),
            "{} triangles on the noisy plane vs {} on the exact one",
            mesh.triangles.len(),
            exact.triangles.len()
        );
        // With the estimate off, the same noise refines the plane into many more faces.
        let fixed = MeshConfig {
            noise_sigmas: 0.0,
            ..cfg
        };
        let (chased, _) = adaptive_mesh(&noisy(&clean, 0.3), &cam(), None, &fixed);
        assert!(
            chased.triangles.len() > 4 * mesh.triangles.len(),
            "{} vs {}",
            chased.triangles.len(),
            mesh.triangles.len()
        );
    }

    #[test]
    fn depth_error_is_zero_on_the_true_surface_and_grows_with_an_offset() {
        let (w, h) = (120, 90);
        let truth = plane(w, h);
        let cfg = MeshConfig {
            max_depth: 1000.0,
            ..MeshConfig::default()
        };
        let (exact, _) = adaptive_mesh(&truth, &cam(), None, &cfg);
        let (err, covered) = depth_error(&exact, &cam(), &truth);
        assert!(err < 1e-5, "{err}");
        assert!(covered > (w - 1) * (h - 1) * 9 / 10, "{covered}");
        // Disparity 1 % too high everywhere: depth about 1 % too short.
        let mut high = truth.clone();
        high.data.iter_mut().for_each(|v| *v *= 1.01);
        let (shifted, _) = adaptive_mesh(&high, &cam(), None, &cfg);
        let (err, _) = depth_error(&shifted, &cam(), &truth);
        assert!((err - 0.01 / 1.01).abs() < 1e-3, "{err}");
    }
}
