//! `synth`: procedural urban stereo sequences with exact ground truth behind the obstacles
//! (DESIGN §6). Each frame is ray-cast twice in one pass — with and without the dynamic
//! obstacles — so the background hidden by every car and pedestrian is known.

pub mod render;
pub mod scene;
pub mod texture;

use std::path::Path;

use crate::calib::StereoCamera;
use crate::disparity::{self, Disparity, Grid, Mask, PngScale};
use crate::error::{Error, Result};
use crate::log::ros2::{self, Header, Time};
use crate::stereo::{self, Grey};
use rand::Rng;

/// Seeds of the dataset splits are offset so they never overlap: scene seed = offset + `--seed`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub fn seed_offset(self) -> u64 {
        match self {
            Split::Train => 0,
            Split::Val => 1_000_000,
            Split::Test => 2_000_000,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// Where a synth frame's input disparity comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum SynthInput {
    /// The exact disparity with matcher-like artefacts drawn at random: occlusion bands,
    /// Gaussian noise, speckle holes.
    #[default]
    Noise,
    /// Our semi-global matcher run on the rendered, textured image pair: a real matcher's
    /// streaks, edge fattening and invalid patches, with the truth still exact.
    Matcher,
}

/// How the synth camera moves along the street.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Motion {
    /// Straight down the lane at constant speed, level (the datasets' motion).
    #[default]
    Straight,
    /// The ego path weaves within its lane as through curves (heading within about ±3.4°), the
    /// camera pitches and rolls as over grade changes (about ±1°) and bobs, and the speed
    /// varies by ±25 %: non-trivial 6-DoF ego-motion, for pose estimation and fusion.
    Varied,
}

#[derive(Clone, Debug)]
pub struct SynthConfig {
    pub width: usize,
    pub height: usize,
    pub frames: usize,
    /// Scene seed (already offset by the split).
    pub seed: u64,
    pub fps: f32,
    /// Camera speed along the street, m/s.
    pub speed: f32,
    /// Disparity noise, px (Gaussian truncated at 3σ).
    pub noise_sigma: f32,
    /// Probability per pixel of starting a speckle hole.
    pub speckle: f64,
    /// Farthest valid depth, m (stereo range).
    pub max_range: f32,
    pub input: SynthInput,
    /// Render the camera images even when the input does not need them (for logs and
    /// datasets that carry them).
    pub images: bool,
    /// The rendered images' look.
    pub look: texture::Look,
    pub motion: Motion,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            width: 1024,
            height: 512,
            frames: 30,
            seed: 0,
            fps: 10.0,
            speed: 8.0,
            noise_sigma: 0.08,
            speckle: 0.002,
            max_range: 150.0,
            input: SynthInput::Noise,
            images: false,
            look: texture::Look::Day,
            motion: Motion::Straight,
        }
    }
}

/// One rendered frame.
pub struct SynthFrame {
    pub index: usize,
    pub stamp_ns: u64,
    /// Stereo-like disparity with the obstacles (the input).
    pub disparity: Disparity,
    /// Exact disparity of the scene without obstacles.
    pub ground_truth: Disparity,
    /// Exact disparity of what the camera sees, obstacles included (what a perfect matcher
    /// would measure).
    pub visible: Disparity,
    pub mask: Mask,
    /// Cityscapes-style instance ids: class·1000 + instance, 0 = background.
    pub instances: Grid<u16>,
    pub camera: StereoCamera,
    /// The rectified camera images (left, right), when rendered.
    pub images: Option<(Grey, Grey)>,
}

/// First stamp of every sequence (2024-01-01T00:00:00Z), so logs are reproducible.
pub const START_NS: u64 = 1_704_067_200_000_000_000;

pub struct Sequence {
    pub cfg: SynthConfig,
    pub scene: scene::Scene,
    pub camera: StereoCamera,
    /// The scene's look in rendered images.
    pub style: texture::Style,
}

impl Sequence {
    #[allow(
        clippy::neg_cmp_op_on_partial_ord,
        reason = "the negations also reject NaN"
    )]
    pub fn new(cfg: SynthConfig) -> Result<Self> {
        disparity::check_size(cfg.width, cfg.height, "synth")?;
        if !(cfg.fps > 0.0) || !(cfg.speed >= 0.0) {
            return Err(Error::Invalid(
                "synth: fps must be positive and speed non-negative".into(),
            ));
        }
        // Varied motion drives up to 25 % faster.
        let reach = if cfg.motion == Motion::Varied {
            1.3
        } else {
            1.0
        };
        let length = cfg.frames as f32 * cfg.speed * reach / cfg.fps + 60.0;
        let scene = scene::generate(cfg.seed, length);
        let camera = StereoCamera::cityscapes_like(cfg.width, cfg.height);
        let style = texture::Style::of(cfg.look, &mut render::frame_rng(cfg.seed, u64::MAX));
        let mut seq = Sequence {
            cfg,
            scene,
            camera,
            style,
        };
        seq.clear_ego_path();
        Ok(seq)
    }

    /// Removes every object the ego vehicle would drive into: a slower car or cyclist ahead
    /// in its lane, a parked car where the weaving path grazes it. The generator places
    /// objects without knowing the path, and a recorded log never holds a frame taken from
    /// inside another car. The vehicle is the camera's line ±`EGO_HALF` across and
    /// `EGO_BACK`..`EGO_FRONT` along it; the check runs over the sequence and one second
    /// beyond, so the last frames do not end at a bumper.
    pub fn clear_ego_path(&mut self) {
        const EGO_HALF: f32 = 1.0; // 0.9 m half-width and 0.1 m clearance
        const EGO_BACK: f32 = 3.0;
        const EGO_FRONT: f32 = 2.0;
        const EGO_ROOF: f32 = 2.2; // above the road: tree crowns and signs pass over
        let steps = self.cfg.frames + self.cfg.fps.ceil() as usize;
        let path: Vec<(f32, [f32; 3])> = (0..steps)
            .map(|i| (i as f32 / self.cfg.fps, self.pose(i).origin))
            .collect();
        let lift = self.scene.camera_height;
        self.scene.objects.retain(|obj| {
            !path.iter().any(|&(t, o)| {
                let road = o[1] - lift;
                let v = obj.velocity;
                obj.parts.iter().any(|p| {
                    let (lo, hi) = p.bounds();
                    lo[0] + v[0] * t < o[0] + EGO_HALF
                        && hi[0] + v[0] * t > o[0] - EGO_HALF
                        && lo[2] + v[2] * t < o[2] + EGO_FRONT
                        && hi[2] + v[2] * t > o[2] - EGO_BACK
                        && lo[1] + v[1] * t < road + EGO_ROOF
                })
            })
        });
    }

    pub fn pose(&self, i: usize) -> render::Pose {
        let t = i as f32 / self.cfg.fps;
        let s = &self.scene;
        let straight = render::Pose {
            origin: [
                s.camera_x,
                s.ground.road_y(s.camera_x) + s.camera_height,
                t * self.cfg.speed,
            ],
            pitch: s.camera_pitch,
            yaw: 0.0,
            roll: 0.0,
        };
        if self.cfg.motion == Motion::Straight {
            return straight;
        }
        // Phases from the scene seed, so a sequence's path is reproducible.
        let mut rng = render::frame_rng(self.cfg.seed, u64::MAX - 1);
        let ph: [f32; 5] = std::array::from_fn(|_| rng.random_range(0.0..std::f32::consts::TAU));
        use std::f32::consts::TAU;
        // Speed v(t) = v0·(1 + 0.25·sin(ωt + φ)); distance is its integral.
        let (w_v, v0) = (TAU / 7.0, self.cfg.speed);
        let dist = v0 * (t - 0.25 / w_v * ((w_v * t + ph[0]).cos() - ph[0].cos()));
        // Lane weave about the lane's centre, x = x0 + A·sin(k·s + φ), heading atan(dx/ds)
        // within ±3.4°. The amplitude keeps a 1.8 m wide vehicle 0.1 m inside a 3 m lane, clear
        // of the cars parked beside it; the wavelength gives curves of 110 m radius at the
        // tightest (A·k² = 0.009/m).
        let (a, k) = (0.4f32, TAU / 42.0);
        let x = s.camera_x + a * (k * dist + ph[1]).sin();
        let yaw = (a * k * (k * dist + ph[1]).cos()).atan();
        let g = TAU / 45.0;
        let pitch = s.camera_pitch + 0.02 * (g * dist + ph[2]).sin();
        let roll = 0.01 * (g * 0.7 * dist + ph[3]).sin();
        let bob = 0.05 * (g * dist + ph[4]).sin();
        render::Pose {
            origin: [x, s.ground.road_y(x) + s.camera_height + bob, dist],
            pitch,
            yaw,
            roll,
        }
    }

    pub fn frame(&self, i: usize) -> SynthFrame {
        let (w, h) = (self.cfg.width, self.cfg.height);
        let t = i as f32 / self.cfg.fps;
        let r = render::render(&self.scene, &self.camera, self.pose(i), t, w, h);
        let to_disp = |z: f32| -> f32 {
            if z.is_finite() && z <= self.cfg.max_range {
                self.camera.disparity(z as f64) as f32
            } else {
                0.0
            }
        };
        let gt: Vec<f32> = r.depth_static.iter().map(|&z| to_disp(z)).collect();
        let visible: Vec<f32> = r.depth.iter().map(|&z| to_disp(z)).collect();
        let images = (self.cfg.images || self.cfg.input == SynthInput::Matcher).then(|| {
            let seed = render::frame_rng(self.cfg.seed, i as u64).random();
            let (p, c) = (self.pose(i), &self.camera);
            render::render_images(&self.scene, c, p, t, w, h, &self.style, seed)
        });
        let input = match (&images, self.cfg.input) {
            (Some((l, r)), SynthInput::Matcher) => {
                let cfg = stereo::StereoConfig::for_width(w);
                stereo::match_pair(l, r, &cfg)
                    .expect("the rendered pair has one size and the settings are valid")
                    .disparity
                    .data
            }
            _ => {
                let mut input = visible.clone();
                let mut rng = render::frame_rng(self.cfg.seed, i as u64);
                render::stereo_effects(
                    &mut input,
                    w,
                    self.cfg.noise_sigma,
                    self.cfg.speckle,
                    &mut rng,
                );
                input
            }
        };
        let mask: Vec<u8> = r
            .obstacle
            .iter()
            .map(|&o| if o > 0 { 255 } else { 0 })
            .collect();
        let instances: Vec<u16> = r
            .obstacle
            .iter()
            .map(|&o| {
                if o == 0 {
                    0
                } else {
                    let ob = &self.scene.objects[o as usize - 1];
                    ob.class * 1000 + ob.instance % 1000
                }
            })
            .collect();
        SynthFrame {
            index: i,
            stamp_ns: START_NS + (i as f64 * 1e9 / self.cfg.fps as f64).round() as u64,
            disparity: Grid {
                width: w,
                height: h,
                data: input,
            },
            ground_truth: Grid {
                width: w,
                height: h,
                data: gt,
            },
            visible: Grid {
                width: w,
                height: h,
                data: visible,
            },
            mask: Grid {
                width: w,
                height: h,
                data: mask,
            },
            instances: Grid {
                width: w,
                height: h,
                data: instances,
            },
            camera: self.camera,
            images,
        }
    }
}

/// Topics of a synth log.
pub const TOPIC_DISPARITY: &str = "/stereo/disparity";
pub const TOPIC_MASK: &str = "/stereo/obstacle_mask";
pub const TOPIC_INSTANCES: &str = "/stereo/instances";
pub const TOPIC_GROUND_TRUTH: &str = "/stereo/ground_truth/disparity";
pub const TOPIC_LEFT_INFO: &str = "/stereo/left/camera_info";
pub const TOPIC_RIGHT_INFO: &str = "/stereo/right/camera_info";
pub const TOPIC_LEFT_IMAGE: &str = "/stereo/left/image_rect";
pub const TOPIC_RIGHT_IMAGE: &str = "/stereo/right/image_rect";
pub const TOPIC_TF: &str = "/tf";
pub const TOPIC_TF_STATIC: &str = "/tf_static";
/// Frames of the synth transform tree: `map` → `base_link` (moving) → the camera (fixed).
pub const FRAME_MAP: &str = "map";
pub const FRAME_BASE: &str = "base_link";
pub const FRAME_CAMERA: &str = "stereo_left_optical";

/// The camera mount: `base_link` (x forward, y left, z up, on the road below the camera) →
/// the optical frame, at the scene's camera height and pitch.
pub fn camera_mount(scene: &scene::Scene) -> nalgebra::Isometry3<f64> {
    let level = render::Pose {
        origin: [0.0, scene.camera_height, 0.0],
        pitch: scene.camera_pitch,
        ..render::Pose::default()
    };
    level.to_map()
}

impl Sequence {
    /// The exact camera (optical frame) → `map` pose of frame `i`.
    pub fn camera_in_map(&self, i: usize) -> nalgebra::Isometry3<f64> {
        self.pose(i).to_map()
    }
    /// The exact `base_link` → `map` pose of frame `i`: what `/tf` carries.
    pub fn base_in_map(&self, i: usize) -> nalgebra::Isometry3<f64> {
        self.camera_in_map(i) * camera_mount(&self.scene).inverse()
    }
}

fn tf_message(stamp_ns: u64, parent: &str, child: &str, t: &nalgebra::Isometry3<f64>) -> Vec<u8> {
    ros2::encode(&ros2::TfMessage {
        transforms: vec![ros2::TransformStamped {
            header: Header {
                stamp: Time::from_nanos(stamp_ns),
                frame_id: parent.into(),
            },
            child_frame_id: child.into(),
            transform: crate::pose::transform_of(t),
        }],
    })
}

/// Writes a ROS 2 MCAP log of the sequence (frames rendered in parallel batches).
pub fn write_mcap(path: &Path, seq: &Sequence, mut progress: impl FnMut(usize)) -> Result<()> {
    let mut w = crate::log::Ros2Writer::create(
        path,
        concat!("depthfill-synth ", env!("CARGO_PKG_VERSION")),
    )?;
    let ch_disp = w.channel(ros2::DISPARITY_NAME, TOPIC_DISPARITY)?;
    let ch_mask = w.channel(ros2::IMAGE_NAME, TOPIC_MASK)?;
    let ch_inst = w.channel(ros2::IMAGE_NAME, TOPIC_INSTANCES)?;
    let ch_gt = w.channel(ros2::IMAGE_NAME, TOPIC_GROUND_TRUTH)?;
    let ch_left = w.channel(ros2::CAMERA_INFO_NAME, TOPIC_LEFT_INFO)?;
    let ch_right = w.channel(ros2::CAMERA_INFO_NAME, TOPIC_RIGHT_INFO)?;
    let ch_tf = w.channel(ros2::TF_NAME, TOPIC_TF)?;
    let ch_tf_static = w.channel(ros2::TF_NAME, TOPIC_TF_STATIC)?;
    let mount = camera_mount(&seq.scene);
    w.write(
        ch_tf_static,
        START_NS,
        &tf_message(START_NS, FRAME_BASE, FRAME_CAMERA, &mount),
    )?;
    let ch_images = if seq.cfg.images || seq.cfg.input == SynthInput::Matcher {
        Some((
            w.channel(ros2::IMAGE_NAME, TOPIC_LEFT_IMAGE)?,
            w.channel(ros2::IMAGE_NAME, TOPIC_RIGHT_IMAGE)?,
        ))
    } else {
        None
    };
    for i in 0..seq.cfg.frames {
        let f = seq.frame(i);
        let header = Header {
            stamp: Time::from_nanos(f.stamp_ns),
            frame_id: FRAME_CAMERA.into(),
        };
        // The vehicle's exact pose, published before the frame as a driver's would be.
        let base = seq.base_in_map(i);
        w.write(
            ch_tf,
            f.stamp_ns,
            &tf_message(f.stamp_ns, FRAME_MAP, FRAME_BASE, &base),
        )?;
        let (wd, ht) = (f.disparity.width as u32, f.disparity.height as u32);
        let image = |enc: &str, step: u32, data: &'_ [u8]| -> Vec<u8> {
            ros2::encode(&ros2::Image {
                header: header.clone(),
                height: ht,
                width: wd,
                encoding: enc.into(),
                is_bigendian: 0,
                step,
                data,
            })
        };
        let disp_bytes = ros2::f32_le_bytes(&f.disparity.data);
        let disp_msg = ros2::encode(&ros2::disparity_message(
            header.clone(),
            &f.disparity,
            &disp_bytes,
            &f.camera,
        ));
        let inst_bytes: Vec<u8> = f
            .instances
            .data
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let gt_bytes = ros2::f32_le_bytes(&f.ground_truth.data);
        let msgs: [(u16, Vec<u8>); 6] = [
            (
                ch_left,
                ros2::encode(&ros2::camera_info_for(
                    &f.camera,
                    wd as usize,
                    ht as usize,
                    header.clone(),
                    false,
                )),
            ),
            (
                ch_right,
                ros2::encode(&ros2::camera_info_for(
                    &f.camera,
                    wd as usize,
                    ht as usize,
                    header.clone(),
                    true,
                )),
            ),
            (ch_disp, disp_msg),
            (ch_mask, image("mono8", wd, &f.mask.data)),
            (ch_inst, image("16UC1", wd * 2, &inst_bytes)),
            (ch_gt, image("32FC1", wd * 4, &gt_bytes)),
        ];
        for (ch, data) in msgs {
            w.write(ch, f.stamp_ns, &data)?;
        }
        if let (Some((cl, cr)), Some((l, r))) = (ch_images, &f.images) {
            for (ch, img) in [(cl, l), (cr, r)] {
                let bytes = stereo::grey::to_u8(img);
                w.write(ch, f.stamp_ns, &image("mono8", wd, &bytes))?;
            }
        }
        progress(i + 1);
    }
    w.finish()
}

/// Cityscapes camera JSON for the synth rig.
pub fn camera_json(cam: &StereoCamera) -> String {
    serde_json::to_string_pretty(&serde_json::json!({
        "extrinsic": {
            "baseline": cam.baseline,
            "pitch": 0.0, "roll": 0.0, "yaw": 0.0, "x": 0.0, "y": 0.0, "z": 0.0
        },
        "intrinsic": {"fx": cam.fx, "fy": cam.fy, "u0": cam.cx, "v0": cam.cy}
    }))
    .expect("JSON of numbers")
}

/// Writes a Cityscapes-style dataset folder: `DIR/<split>/{disparity,ground_truth}/*.png`
/// (16-bit, Cityscapes scale), `mask/*.png` (8-bit), `instances/*.png` (16-bit ids),
/// `camera/*.json`.
pub fn write_dataset(
    dir: &Path,
    split: Split,
    seq: &Sequence,
    mut progress: impl FnMut(usize),
) -> Result<()> {
    let root = dir.join(split.name());
    let mut subs = vec!["disparity", "ground_truth", "mask", "instances", "camera"];
    if seq.cfg.images || seq.cfg.input == SynthInput::Matcher {
        subs.extend(["left", "right"]);
    }
    for sub in subs {
        let p = root.join(sub);
        std::fs::create_dir_all(&p).map_err(|e| Error::io(&p, e))?;
    }
    for i in 0..seq.cfg.frames {
        let f = seq.frame(i);
        let name = format!("seed{:07}_{:06}", seq.cfg.seed, i);
        disparity::write_png_disparity(
            &root.join("disparity").join(format!("{name}.png")),
            &f.disparity,
            PngScale::Cityscapes,
        )?;
        disparity::write_png_disparity(
            &root.join("ground_truth").join(format!("{name}.png")),
            &f.ground_truth,
            PngScale::Cityscapes,
        )?;
        disparity::write_mask_png(&root.join("mask").join(format!("{name}.png")), &f.mask)?;
        let p = root.join("instances").join(format!("{name}.png"));
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(
            f.instances.width as u32,
            f.instances.height as u32,
            f.instances.data.clone(),
        )
        .expect("size matches")
        .save(&p)
        .map_err(|e| Error::format(&p, e.to_string()))?;
        let p = root.join("camera").join(format!("{name}.json"));
        std::fs::write(&p, camera_json(&f.camera)).map_err(|e| Error::io(&p, e))?;
        if let Some((l, r)) = &f.images {
            for (side, img) in [("left", l), ("right", r)] {
                let p = root.join(side).join(format!("{name}.png"));
                stereo::grey::write_png8(&p, img)?;
            }
        }
        progress(i + 1);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(seed: u64) -> SynthConfig {
        SynthConfig {
            width: 256,
            height: 128,
            frames: 3,
            seed,
            ..SynthConfig::default()
        }
    }

    #[test]
    fn a_flat_road_renders_the_affine_disparity_of_a_plane() {
        // Empty scene: no camber, only road. For a level camera at height h the road's
        // disparity is d = B·(v − cy)/h·(fx/fy): affine in v, constant in u.
        let mut seq = Sequence::new(small(1)).unwrap();
        seq.scene.objects.clear();
        seq.scene.ground.camber = 0.0;
        seq.scene.ground.half = 1000.0;
        seq.scene.camera_pitch = 0.0;
        let h = seq.scene.camera_height as f64;
        let r = render::render(&seq.scene, &seq.camera, seq.pose(0), 0.0, 256, 128);
        let cam = seq.camera;
        for v in (70..128).step_by(7) {
            for u in (0..256).step_by(31) {
                let z = r.depth[v * 256 + u] as f64;
                let d = cam.disparity(z);
                let want = cam.baseline * (v as f64 - cam.cy) / h * cam.fx / cam.fy;
                assert!((d - want).abs() < 1e-3, "({u},{v}): {d} vs {want}");
            }
        }
        // Above the horizon: sky.
        assert!(r.depth[10 * 256 + 100].is_infinite());
    }

    #[test]
    fn an_obstacle_at_known_distance_has_disparity_fb_over_z() {
        let mut seq = Sequence::new(SynthConfig {
            noise_sigma: 0.08,
            speckle: 0.0,
            ..small(2)
        })
        .unwrap();
        seq.scene.objects.clear();
        let z = 12.0f32;
        let o = seq.pose(0).origin;
        seq.scene.objects.push(scene::Object {
            parts: vec![scene::Shape::Box {
                min: [o[0] - 1.0, 0.0, z + o[2]],
                max: [o[0] + 1.0, 3.0, z + o[2] + 2.0],
            }],
            class: scene::CAR,
            instance: 1,
            velocity: [0.0; 3],
        });
        seq.scene.camera_pitch = 0.0;
        let f = seq.frame(0);
        let want = (seq.camera.fx * seq.camera.baseline / z as f64) as f32;
        let (cu, cv) = (128, 64 + 5);
        let got = f.disparity.get(cu, cv);
        assert!(f.mask.get(cu, cv) != 0);
        assert!(
            (got - want).abs() <= 3.0 * 0.08 + 1.0 / 256.0,
            "{got} vs {want}"
        );
    }

    #[test]
    fn ground_truth_has_no_obstacles_and_the_mask_marks_what_changed() {
        let seq = Sequence::new(SynthConfig {
            width: 512,
            height: 256,
            ..small(3)
        })
        .unwrap();
        let f = seq.frame(1);
        assert!(f.mask.count() > 0, "default density puts obstacles in view");
        let tol = 3.0 * seq.cfg.noise_sigma + 1.0 / 256.0 + 1e-4;
        let (mut in_mask, mut in_mask_differs) = (0, 0);
        for i in 0..f.mask.data.len() {
            let (d, g) = (f.disparity.data[i], f.ground_truth.data[i]);
            if d <= 0.0 || g <= 0.0 {
                continue;
            }
            let differs = (d - g).abs() > tol;
            // Farther away, the bottom of a car a metre in front of the road behind it is
            // within the noise.
            let near = d > (seq.camera.fx * seq.camera.baseline / 20.0) as f32;
            if f.mask.data[i] != 0 && near {
                in_mask += 1;
                in_mask_differs += differs as usize;
            } else if f.mask.data[i] == 0 {
                assert!(!differs, "pixel {i} outside the mask differs: {d} vs {g}");
            }
        }
        // Only contact points (feet, tyres on the road) can match their background.
        assert!(
            in_mask_differs as f64 >= 0.97 * in_mask as f64,
            "{in_mask_differs} of {in_mask}"
        );
    }

    #[test]
    fn same_seed_same_bytes_different_seed_different_scene() {
        let a = Sequence::new(small(7)).unwrap().frame(2);
        let b = Sequence::new(small(7)).unwrap().frame(2);
        let c = Sequence::new(small(8)).unwrap().frame(2);
        assert_eq!(
            a.disparity
                .data
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>(),
            b.disparity
                .data
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        );
        assert_eq!(a.mask, b.mask);
        assert_ne!(a.disparity, c.disparity);
    }

    /// Obstacle points a frame sees within the ego vehicle's width, under its roof and
    /// closer than `ahead` metres: what the camera would see just before driving into them.
    fn obstacle_points_in_the_way(seq: &Sequence, i: usize, ahead: f64) -> usize {
        let f = seq.frame(i);
        let (c, h) = (seq.camera, seq.scene.camera_height as f64);
        let mut n = 0;
        for v in 0..f.mask.height {
            for u in 0..f.mask.width {
                let z = match c.depth(f.visible.get(u, v)) {
                    Some(z) if f.mask.get(u, v) != 0 => z as f64,
                    _ => continue,
                };
                let x = (u as f64 - c.cx) * z / c.fx;
                let up = h - (v as f64 - c.cy) * z / c.fy;
                n += (z < ahead && x.abs() < 0.9 && up < 2.0) as usize;
            }
        }
        n
    }

    #[test]
    fn the_camera_never_drives_into_an_obstacle() {
        // Before cars were confined to a parking strip, they stood in the ego lane of most of
        // these seeds; the clearing catches what the weave still grazes and slower traffic.
        for (seeds, motion) in [
            (1_000_000..1_000_012u64, Motion::Varied),
            (2_000_000..2_000_008, Motion::Varied),
            (2_000_000..2_000_008, Motion::Straight),
        ] {
            for seed in seeds {
                let seq = Sequence::new(SynthConfig {
                    width: 160,
                    height: 80,
                    frames: 30,
                    seed,
                    motion,
                    ..SynthConfig::default()
                })
                .unwrap();
                for i in 0..30 {
                    let n = obstacle_points_in_the_way(&seq, i, 4.0);
                    assert_eq!(n, 0, "seed {seed} {motion:?} frame {i}: {n} points ahead");
                }
            }
        }
    }

    #[test]
    fn parked_cars_stand_in_a_parking_strip_beside_the_lanes() {
        let (mut streets, mut with_parking) = (0, 0);
        for seed in 0..200u64 {
            let scene = scene::generate(seed, 100.0);
            let lanes = scene.ground.half - scene.parking_strip;
            let parked = scene
                .objects
                .iter()
                .filter(|o| o.class == scene::CAR && o.velocity == [0.0; 3]);
            let mut any = false;
            for car in parked {
                any = true;
                let (lo, hi) = car.parts[0].bounds();
                let inner = lo[0].abs().min(hi[0].abs());
                let outer = lo[0].abs().max(hi[0].abs());
                assert!(outer <= scene.ground.half, "seed {seed}: over the curb");
                assert!(
                    inner >= lanes - 0.15,
                    "seed {seed}: {inner} m, lanes end at {lanes}"
                );
            }
            streets += 1;
            with_parking += any as usize;
        }
        // Most streets still have parked cars, whose background is what the GAN must fill.
        assert!(with_parking * 2 > streets, "{with_parking} of {streets}");
    }

    #[test]
    fn the_weaving_path_keeps_the_vehicle_inside_its_lane() {
        for seed in 1_000_000..1_000_040u64 {
            let seq = Sequence::new(SynthConfig {
                frames: 300,
                seed,
                motion: Motion::Varied,
                ..small(seed)
            })
            .unwrap();
            let (lane, x0) = (seq.scene.lane_width, seq.scene.camera_x);
            let (mut lo, mut hi) = (f32::MAX, f32::MIN);
            for i in 0..300 {
                let x = seq.pose(i).origin[0];
                (lo, hi) = (lo.min(x), hi.max(x));
            }
            // The lane is x0 ± lane/2; a 1.8 m wide vehicle keeps 0.1 m from its lines.
            let room = 0.5 * lane - 1.0 + 1e-4;
            assert!(
                lo >= x0 - room && hi <= x0 + room,
                "seed {seed}: camera x in {lo}..{hi}, lane centre {x0}, room {room}"
            );
            assert!(
                hi - lo > 0.5,
                "seed {seed}: the path still weaves ({lo}..{hi})"
            );
        }
    }

    #[test]
    fn stereo_effects_invalidate_left_occlusions() {
        // Background 10 px, a foreground bar 30 px at columns 50..60: the right camera cannot
        // see the 20 px of background just left of the bar.
        let w = 100;
        let mut row: Vec<f32> = (0..w)
            .map(|u| if (50..60).contains(&u) { 30.0 } else { 10.0 })
            .collect();
        let mut rng = render::frame_rng(0, 0);
        render::stereo_effects(&mut row, w, 0.0, 0.0, &mut rng);
        assert!(row[..10].iter().all(|d| *d == 0.0), "left border band");
        assert!(
            row[31..50].iter().all(|d| *d == 0.0),
            "occlusion band {:?}",
            &row[28..50]
        );
        assert!(row[15..29].iter().all(|d| *d == 10.0));
        assert!(row[50..60].iter().all(|d| *d == 30.0));
    }
}
