//! Procedural surface appearance for rendered camera images: materials with world-space
//! textures (so both cameras see the same surface pattern), sun and ambient light, and a
//! style per scene (contrast, noise) so a training set spans several looks.
//!
//! The matcher needs what real images offer and withhold: fine texture on asphalt, paving and
//! brick; almost none on car paint, painted walls and sky; saturated highlights.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::scene::V3;

/// What a ray hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Surface {
    Sky,
    Road,
    Sidewalk,
    Curb,
    /// Scenery or obstacle `index` of the scene's objects, with its class (0 = static).
    Object {
        index: usize,
        class: u16,
        part: usize,
    },
}

/// The look of one scene.
#[derive(Clone, Copy, Debug)]
pub struct Style {
    pub seed: u32,
    /// Sun direction (world, unit, pointing towards the sun).
    pub sun: V3,
    /// Share of light that is ambient (0..1).
    pub ambient: f32,
    /// Texture contrast multiplier.
    pub contrast: f32,
    /// Exposure gain: 1 maps albedo 1 under full sun to white.
    pub exposure: f32,
    /// Sensor noise, grey levels (of 255), per camera.
    pub noise: f32,
    /// Right camera's gain relative to the left.
    pub right_gain: f32,
}

/// Which looks a sequence's style is drawn from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Look {
    /// The training looks: daylight of random sun, contrast, exposure and noise.
    #[default]
    Day,
    /// Outside every training look: low sun, dark exposure, low contrast and heavy sensor
    /// noise, so the matcher's output has more holes and streaks than in training (for
    /// testing fine-tuning on a domain the model has not seen).
    Dusk,
}

impl Style {
    pub fn of(look: Look, rng: &mut ChaCha8Rng) -> Self {
        let day = Self::random(rng);
        match look {
            Look::Day => day,
            Look::Dusk => Style {
                sun: [0.55, 0.15, 0.82],
                ambient: 0.2,
                contrast: 0.5,
                exposure: 0.7,
                noise: rng.random_range(3.5..4.5),
                ..day
            },
        }
    }

    pub fn random(rng: &mut ChaCha8Rng) -> Self {
        let elev: f32 = rng.random_range(0.3..1.2);
        let az: f32 = rng.random_range(-2.5..2.5);
        Style {
            seed: rng.random(),
            sun: [az.sin() * elev.cos(), elev.sin(), az.cos() * elev.cos()],
            ambient: rng.random_range(0.25..0.6),
            contrast: rng.random_range(0.6..1.4),
            exposure: rng.random_range(0.9..1.5),
            noise: rng.random_range(0.5..3.0),
            right_gain: rng.random_range(0.93..1.07),
        }
    }
}

#[inline]
fn hash(x: i32, y: i32, z: i32, seed: u32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ (z as u32).wrapping_mul(0xcb1a_b31f)
        ^ seed.wrapping_mul(0x9e37_79b9);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^= h >> 15;
    (h >> 8) as f32 / (1u32 << 24) as f32
}

/// Trilinear value noise in [0, 1) with unit cell size.
fn value_noise(p: V3, seed: u32) -> f32 {
    let f = [p[0].floor(), p[1].floor(), p[2].floor()];
    let (xi, yi, zi) = (f[0] as i32, f[1] as i32, f[2] as i32);
    let t = [p[0] - f[0], p[1] - f[1], p[2] - f[2]];
    let s = t.map(|v| v * v * (3.0 - 2.0 * v));
    let mut acc = 0.0;
    for (dz, wz) in [(0, 1.0 - s[2]), (1, s[2])] {
        for (dy, wy) in [(0, 1.0 - s[1]), (1, s[1])] {
            for (dx, wx) in [(0, 1.0 - s[0]), (1, s[0])] {
                acc += wx * wy * wz * hash(xi + dx, yi + dy, zi + dz, seed);
            }
        }
    }
    acc
}

/// Octaves of value noise from `wavelength` metres down to the pixel footprint (finer octaves
/// would alias); in about [−0.5, 0.5].
fn fractal(p: V3, wavelength: f32, footprint: f32, seed: u32) -> f32 {
    let (mut sum, mut amp, mut wl, mut k) = (0.0, 0.5, wavelength, 0u32);
    while wl > 1.5 * footprint && k < 6 {
        let q = p.map(|v| v / wl);
        sum += amp * (value_noise(q, seed.wrapping_add(k)) - 0.5);
        amp *= 0.6;
        wl *= 0.45;
        k += 1;
    }
    sum
}

fn frac(v: f32) -> f32 {
    v - v.floor()
}

/// Albedo (0..1) of a surface point; `footprint` is a pixel's size on the surface (m).
pub fn albedo(
    s: Surface,
    p: V3,
    normal: V3,
    footprint: f32,
    lane_width: f32,
    curb_x: f32,
    st: &Style,
) -> f32 {
    let c = st.contrast;
    let n = |wl: f32, seed: u32| fractal(p, wl, footprint, st.seed ^ seed);
    match s {
        Surface::Sky => 0.95 - 0.1 * (1.0 - normal[1].clamp(0.0, 1.0)),
        Surface::Road => {
            let ax = p[0].abs();
            // Dashed centre line and solid edge lines.
            let centre = ax < 0.06 && frac(p[2] / 9.0) < 0.4;
            let edge = (ax - (curb_x - 0.35)).abs() < 0.07;
            let lane = (ax - lane_width).abs() < 0.06 && frac(p[2] / 6.0) < 0.5;
            if centre || edge || lane {
                0.8 + 0.1 * c * n(0.3, 1)
            } else {
                (0.22 + 0.25 * c * n(0.08, 2) + 0.1 * c * n(2.0, 3)).max(0.02)
            }
        }
        Surface::Sidewalk => {
            let joint = footprint < 0.05 && (frac(p[0] / 0.4) < 0.06 || frac(p[2] / 0.4) < 0.06);
            let tile = hash(
                (p[0] / 0.4).floor() as i32,
                0,
                (p[2] / 0.4).floor() as i32,
                st.seed,
            );
            let base = if joint {
                0.3
            } else {
                0.45 + 0.1 * c * (tile - 0.5)
            };
            base + 0.2 * c * n(0.05, 4)
        }
        Surface::Curb => 0.55 + 0.2 * c * n(0.06, 5),
        Surface::Object { index, class, part } => {
            let h = hash(index as i32, part as i32, 7, st.seed);
            match class {
                0 => {
                    // Scenery: façades (brick, plaster, or plain paint that gives a matcher
                    // nothing), poles, signs and trees.
                    let kind = (h * 6.0) as u32;
                    let base = 0.25 + 0.6 * hash(index as i32, 1, 3, st.seed);
                    match kind {
                        0 => {
                            let row = (p[1] / 0.075).floor();
                            let shift = if row as i32 % 2 == 0 { 0.0 } else { 0.11 };
                            let along = if normal[0].abs() > 0.5 { p[2] } else { p[0] };
                            let mortar =
                                frac(p[1] / 0.075) < 0.15 || frac((along + shift) / 0.22) < 0.07;
                            if footprint > 0.02 {
                                // Bricks below a pixel: their average, not an aliased pattern.
                                base * 0.92 + 0.1 * c * n(0.5, 6)
                            } else if mortar {
                                base * 0.6
                            } else {
                                base + 0.25 * c * n(0.05, 6)
                            }
                        }
                        1 | 3 => base + 0.15 * c * n(0.3, 7) + 0.08 * c * n(0.03, 12),
                        // Painted, almost uniform (and often saturated when bright).
                        2 => base + 0.02 * n(1.0, 8),
                        _ => (base * 0.6 + 0.45 * c * n(0.15, 9)).max(0.02),
                    }
                }
                // Cars: paint with reflections of the street, a dark glass band on top.
                26 => {
                    let glass = normal[1].abs() < 0.5 && part > 0;
                    let paint = if glass { 0.08 } else { 0.1 + 0.7 * h };
                    paint + 0.08 * c * n(0.6, 10) + 0.04 * c * n(0.04, 13)
                }
                // People, riders, bicycles: clothes with some texture.
                _ => 0.15 + 0.6 * h + 0.15 * c * n(0.1, 11),
            }
        }
    }
}

/// Radiance of a surface point as a grey level (0..255, unclipped) before sensor noise.
#[inline]
pub fn shade(albedo: f32, normal: V3, sky: bool, st: &Style) -> f32 {
    if sky {
        return 255.0 * (albedo * st.exposure).min(1.2);
    }
    let lambert = (normal[0] * st.sun[0] + normal[1] * st.sun[1] + normal[2] * st.sun[2]).max(0.0);
    let light = st.ambient + (1.0 - st.ambient) * lambert;
    255.0 * albedo * light * st.exposure
}
