//! Procedural urban street: ground (cambered road, curbs, sidewalks), façades with recesses and
//! balconies, poles, signs, trees, parked and moving cars, pedestrians and cyclists.
//!
//! World frame: x right, y up, z forward along the street; the road centre line is x = 0.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub type V3 = [f32; 3];

/// Cityscapes label ids of the obstacle classes.
pub const PERSON: u16 = 24;
pub const RIDER: u16 = 25;
pub const CAR: u16 = 26;
pub const BICYCLE: u16 = 33;

#[derive(Clone, Debug)]
pub enum Shape {
    /// Axis-aligned box.
    Box {
        min: V3,
        max: V3,
    },
    /// A building block whose street-facing x face (`face_x`) has rectangular cavities
    /// (doors, windows): each `[z0, z1, y0, y1, depth]`.
    Facade {
        min: V3,
        max: V3,
        face_x: f32,
        recesses: Vec<[f32; 5]>,
    },
    /// Vertical cylinder.
    Cylinder {
        x: f32,
        z: f32,
        r: f32,
        y0: f32,
        y1: f32,
    },
    Ellipsoid {
        c: V3,
        r: V3,
    },
}

#[derive(Clone, Debug)]
pub struct Object {
    pub parts: Vec<Shape>,
    /// 0 for static scenery, else a Cityscapes label id.
    pub class: u16,
    /// Instance number within the scene (0 for static scenery).
    pub instance: u16,
    /// Metres per second (moving cars, walking pedestrians).
    pub velocity: V3,
}

impl Object {
    pub fn is_obstacle(&self) -> bool {
        self.class != 0
    }
}

/// Road and sidewalk profile.
#[derive(Clone, Copy, Debug)]
pub struct Ground {
    /// Half the carriageway width (curb line at x = ±half).
    pub half: f32,
    /// Road surface y = −camber·x² (crowned road).
    pub camber: f32,
    pub curb_height: f32,
    /// Sidewalk from the curb to the façades at x = ±building_x.
    pub building_x: f32,
}

impl Ground {
    pub fn road_y(&self, x: f32) -> f32 {
        -self.camber * x * x
    }
    pub fn sidewalk_y(&self) -> f32 {
        self.road_y(self.half) + self.curb_height
    }
}

#[derive(Clone, Debug)]
pub struct Scene {
    pub ground: Ground,
    pub objects: Vec<Object>,
    /// Width between the outer lane's line and the curb (under `PARKING_STRIP_MIN`, 0–0.3 m,
    /// where nobody parks).
    pub parking_strip: f32,
    pub lane_width: f32,
    pub camera_height: f32,
    pub camera_pitch: f32,
    /// Camera x (centre of the right lane).
    pub camera_x: f32,
}

impl Shape {
    /// World-space bounds.
    pub fn bounds(&self) -> (V3, V3) {
        match self {
            Shape::Box { min, max } | Shape::Facade { min, max, .. } => (*min, *max),
            Shape::Cylinder { x, z, r, y0, y1 } => ([x - r, *y0, z - r], [x + r, *y1, z + r]),
            Shape::Ellipsoid { c, r } => (
                [c[0] - r[0], c[1] - r[1], c[2] - r[2]],
                [c[0] + r[0], c[1] + r[1], c[2] + r[2]],
            ),
        }
    }
}

fn boxed(min: V3, max: V3) -> Shape {
    Shape::Box { min, max }
}

/// A car along the street: body, cabin, wheels; `x` is its centre line, `z` its rear.
fn car(rng: &mut ChaCha8Rng, x: f32, z: f32, ground_y: f32) -> Vec<Shape> {
    let len = rng.random_range(3.8..4.9f32);
    let wid = rng.random_range(1.65..1.9f32);
    let clearance = rng.random_range(0.18..0.3f32);
    let body_top = ground_y + rng.random_range(0.85..1.05f32);
    let cabin_top = body_top + rng.random_range(0.4..0.6f32);
    let cabin_len = len * rng.random_range(0.45..0.6f32);
    let cabin_z = z + len * rng.random_range(0.2..0.3f32);
    let mut parts = vec![
        boxed(
            [x - wid / 2.0, ground_y + clearance, z],
            [x + wid / 2.0, body_top, z + len],
        ),
        boxed(
            [x - wid * 0.44, body_top, cabin_z],
            [x + wid * 0.44, cabin_top, cabin_z + cabin_len],
        ),
    ];
    // Wheels as short vertical cylinders at the four corners, filling the clearance.
    for (dx, dz) in [(-1.0f32, 0.18f32), (1.0, 0.18), (-1.0, 0.82), (1.0, 0.82)] {
        parts.push(Shape::Cylinder {
            x: x + dx * (wid / 2.0 - 0.15),
            z: z + dz * len,
            r: 0.3,
            y0: ground_y,
            y1: ground_y + clearance + 0.1,
        });
    }
    parts
}

fn person(rng: &mut ChaCha8Rng, x: f32, z: f32, ground_y: f32) -> Vec<Shape> {
    let s = rng.random_range(0.85..1.1f32);
    let leg = 0.85 * s;
    vec![
        Shape::Cylinder {
            x: x - 0.1 * s,
            z,
            r: 0.07 * s,
            y0: ground_y,
            y1: ground_y + leg,
        },
        Shape::Cylinder {
            x: x + 0.1 * s,
            z,
            r: 0.07 * s,
            y0: ground_y,
            y1: ground_y + leg,
        },
        Shape::Ellipsoid {
            c: [x, ground_y + leg + 0.3 * s, z],
            r: [0.22 * s, 0.34 * s, 0.14 * s],
        },
        Shape::Ellipsoid {
            c: [x, ground_y + leg + 0.75 * s, z],
            r: [0.1 * s, 0.12 * s, 0.1 * s],
        },
    ]
}

/// Narrowest strip cars park in: a car is 1.65–1.9 m wide and stands 0.15 m from the curb.
const PARKING_STRIP_MIN: f32 = 1.9;

/// Builds the scene of one seed, covering `length` metres of street ahead of the start.
pub fn generate(seed: u64, length: f32) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x005e_ed0f_d3b7);
    let lane_width = rng.random_range(3.0..3.75f32);
    let lanes_per_side = if rng.random_bool(0.3) { 2 } else { 1 };
    // A parking strip as wide as a parked car, or none: a car parked in a narrower one would
    // stand in the lane.
    let r = rng.random_range(0.0..2.2f32);
    let parking_strip = if r < 0.6 {
        0.5 * r
    } else {
        PARKING_STRIP_MIN + 0.375 * (r - 0.6)
    };
    let half = lane_width * lanes_per_side as f32 + parking_strip;
    let ground = Ground {
        half,
        camber: rng.random_range(0.0..0.08f32) / (half * half),
        curb_height: rng.random_range(0.10..0.20f32),
        building_x: half + rng.random_range(2.0..5.0f32),
    };
    let camera_height = rng.random_range(1.2..1.5f32);
    let camera_pitch = rng.random_range(0.0..0.04f32);
    let camera_x = lane_width * 0.5;
    let mut objects = Vec::new();
    let add_static = |parts: Vec<Shape>, objects: &mut Vec<Object>| {
        objects.push(Object {
            parts,
            class: 0,
            instance: 0,
            velocity: [0.0; 3],
        });
    };
    let sw = ground.sidewalk_y();
    let z_end = length + 20.0;
    // Façades on both sides.
    for side in [-1.0f32, 1.0] {
        let mut z = -30.0f32;
        while z < z_end {
            let blen = rng.random_range(8.0..30.0f32);
            let height = rng.random_range(7.0..26.0f32);
            let setback = ground.building_x
                + if rng.random_bool(0.3) {
                    rng.random_range(0.0..3.0)
                } else {
                    0.0
                };
            let depth = 12.0;
            let (x0, x1, face_x) = if side < 0.0 {
                (-setback - depth, -setback, -setback)
            } else {
                (setback, setback + depth, setback)
            };
            let mut recesses = Vec::new();
            // A door or two at street level, windows on each floor.
            let doors = rng.random_range(1..3);
            for _ in 0..doors {
                let dz = z + rng.random_range(0.5..(blen - 2.0).max(0.6));
                recesses.push([
                    dz,
                    dz + rng.random_range(1.0..1.8),
                    sw,
                    sw + rng.random_range(2.1..2.6),
                    rng.random_range(0.25..0.6),
                ]);
            }
            let floor_h = rng.random_range(2.8..3.4f32);
            let win_w = rng.random_range(0.9..1.6f32);
            let pitch = win_w + rng.random_range(0.8..2.0f32);
            let win_depth = rng.random_range(0.12..0.3f32);
            let mut fy = sw + floor_h;
            while fy + floor_h < sw + height {
                let mut wz = z + 0.8;
                while wz + win_w < z + blen - 0.5 {
                    recesses.push([wz, wz + win_w, fy + 0.8, fy + 2.3, win_depth]);
                    wz += pitch;
                }
                if rng.random_bool(0.25) {
                    // Balcony slab protruding over the sidewalk.
                    let bz = z + rng.random_range(0.0..(blen - 3.0).max(0.1));
                    let (bx0, bx1) = if side < 0.0 {
                        (face_x, face_x + 1.2)
                    } else {
                        (face_x - 1.2, face_x)
                    };
                    add_static(
                        vec![boxed([bx0, fy - 0.1, bz], [bx1, fy + 1.0, bz + 3.0])],
                        &mut objects,
                    );
                }
                fy += floor_h;
            }
            objects.push(Object {
                parts: vec![Shape::Facade {
                    min: [x0, sw - 0.5, z],
                    max: [x1, sw + height, z + blen],
                    face_x,
                    recesses,
                }],
                class: 0,
                instance: 0,
                velocity: [0.0; 3],
            });
            z += blen
                + if rng.random_bool(0.3) {
                    rng.random_range(2.0..8.0)
                } else {
                    0.0
                };
        }
    }
    // Poles, sign posts and trees along both curbs.
    for side in [-1.0f32, 1.0] {
        let mut z = rng.random_range(0.0..10.0f32);
        while z < z_end {
            let x = side * (half + rng.random_range(0.4..0.9f32));
            match rng.random_range(0..3) {
                0 => add_static(
                    vec![Shape::Cylinder {
                        x,
                        z,
                        r: rng.random_range(0.07..0.13),
                        y0: sw,
                        y1: sw + rng.random_range(4.0..8.0),
                    }],
                    &mut objects,
                ),
                1 => {
                    let top = sw + rng.random_range(2.2..3.0f32);
                    add_static(
                        vec![
                            Shape::Cylinder {
                                x,
                                z,
                                r: 0.05,
                                y0: sw,
                                y1: top,
                            },
                            boxed(
                                [x - 0.35, top - 0.1, z - 0.03],
                                [x + 0.35, top + 0.6, z + 0.03],
                            ),
                        ],
                        &mut objects,
                    );
                }
                _ => {
                    let trunk = rng.random_range(1.8..3.0f32);
                    let cr = rng.random_range(1.2..2.6f32);
                    add_static(
                        vec![
                            Shape::Cylinder {
                                x,
                                z,
                                r: rng.random_range(0.12..0.3),
                                y0: sw,
                                y1: sw + trunk + cr * 0.5,
                            },
                            Shape::Ellipsoid {
                                c: [x, sw + trunk + cr, z],
                                r: [cr, cr * rng.random_range(0.8..1.2), cr],
                            },
                        ],
                        &mut objects,
                    );
                }
            }
            z += rng.random_range(8.0..25.0f32);
        }
    }
    // Obstacles.
    let mut instance = 0u16;
    let mut next = || {
        instance += 1;
        instance
    };
    for side in [-1.0f32, 1.0] {
        let mut z = rng.random_range(-5.0..5.0f32);
        while z < z_end {
            if rng.random_bool(0.6) {
                let x = side * (half - 1.1);
                let parts = car(&mut rng, x, z, ground.road_y(x));
                if parking_strip >= PARKING_STRIP_MIN {
                    objects.push(Object {
                        parts,
                        class: CAR,
                        instance: next(),
                        velocity: [0.0; 3],
                    });
                }
            }
            z += rng.random_range(5.5..12.0f32);
        }
    }
    // Moving cars in the lanes: same direction in the camera's lane ahead, oncoming on the left.
    let movers = rng.random_range(1..=4);
    for _ in 0..movers {
        let oncoming = rng.random_bool(0.5);
        let x = if oncoming {
            -lane_width * 0.5
        } else {
            lane_width * (0.5 + (lanes_per_side - 1) as f32)
        };
        let z = rng.random_range(12.0..(length + 40.0));
        let v = rng.random_range(4.0..12.0f32) * if oncoming { -1.0 } else { 1.0 };
        let parts = car(&mut rng, x - 0.0, z, ground.road_y(x));
        objects.push(Object {
            parts,
            class: CAR,
            instance: next(),
            velocity: [0.0, 0.0, v],
        });
    }
    // Pedestrians on the sidewalks and cyclists near the curb.
    let peds = (length / 12.0) as usize + rng.random_range(1..4);
    for _ in 0..peds {
        let side = if rng.random_bool(0.5) { -1.0 } else { 1.0f32 };
        let x = side * rng.random_range(half + 0.6..ground.building_x - 0.4);
        let z = rng.random_range(3.0..(length + 30.0));
        let v = [0.0, 0.0, rng.random_range(-1.5..1.5f32)];
        let parts = person(&mut rng, x, z, sw);
        objects.push(Object {
            parts,
            class: PERSON,
            instance: next(),
            velocity: v,
        });
    }
    let cyclists = rng.random_range(0..3);
    for _ in 0..cyclists {
        let x = half
            - rng.random_range(0.5..1.0f32)
            - if rng.random_bool(0.5) {
                2.0 * half - 1.5
            } else {
                0.0
            };
        let z = rng.random_range(8.0..(length + 30.0));
        let gy = ground.road_y(x);
        let mut rider = person(&mut rng, x, z, gy + 0.55);
        rider.truncate(4);
        let bike = vec![boxed(
            [x - 0.05, gy, z - 0.85],
            [x + 0.05, gy + 1.0, z + 0.85],
        )];
        let v = [0.0, 0.0, rng.random_range(3.0..6.0f32)];
        objects.push(Object {
            parts: bike,
            class: BICYCLE,
            instance: next(),
            velocity: v,
        });
        objects.push(Object {
            parts: rider,
            class: RIDER,
            instance: next(),
            velocity: v,
        });
    }
    Scene {
        ground,
        objects,
        parking_strip,
        lane_width,
        camera_height,
        camera_pitch,
        camera_x,
    }
}
