//! Camera poses from a log: `tf2_msgs/msg/TFMessage` on `/tf` and `/tf_static`,
//! `nav_msgs/msg/Odometry` and `geometry_msgs/msg/PoseStamped`, chained to a camera's
//! `frame_id` and interpolated at a frame's stamp. Rigid motions are nalgebra isometries.

use std::collections::{HashMap, VecDeque};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use crate::log::ros2;

pub type Iso = Isometry3<f64>;

/// Where frame poses come from (`--pose-source`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PoseSource {
    /// The log's transforms, else its odometry, else its pose topic, else ICP.
    #[default]
    Auto,
    Tf,
    Odom,
    Icp,
    /// No poses: temporal fusion is off.
    None,
}

/// Which kind of message a pose sample came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SampleKind {
    Tf,
    TfStatic,
    Odom,
    Pose,
}

/// One transform read from a log: `child` in `parent` at `stamp_ns`.
#[derive(Clone, Debug)]
pub struct PoseSample {
    pub topic: String,
    pub kind: SampleKind,
    pub stamp_ns: u64,
    pub parent: String,
    pub child: String,
    pub transform: Iso,
}

/// The pose message types read, by schema name.
pub fn is_pose_schema(schema: &str) -> bool {
    [ros2::TF_NAME, ros2::ODOMETRY_NAME, ros2::POSE_STAMPED_NAME].contains(&schema)
}

/// A `geometry_msgs` transform as an isometry; None for a non-finite one or a quaternion too
/// far from unit length to be a rotation.
pub fn iso_of(t: &ros2::Transform) -> Option<Iso> {
    let (p, q) = (t.translation, t.rotation);
    let vals = [p.x, p.y, p.z, q.x, q.y, q.z, q.w];
    if vals.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let q = Quaternion::new(q.w, q.x, q.y, q.z);
    if (q.norm() - 1.0).abs() > 0.05 {
        return None;
    }
    Some(Isometry3::from_parts(
        Translation3::new(p.x, p.y, p.z),
        UnitQuaternion::from_quaternion(q),
    ))
}

pub fn transform_of(iso: &Iso) -> ros2::Transform {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    ros2::Transform {
        translation: ros2::Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        },
        rotation: ros2::Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    }
}

/// Decodes the pose samples of one message.
pub fn decode_samples(schema: &str, topic: &str, data: &[u8]) -> Result<Vec<PoseSample>, String> {
    let sample = |kind, h: &ros2::Header, child: &str, t: &ros2::Transform| {
        let transform = iso_of(t).ok_or_else(|| {
            format!(
                "transform {} → {child} is not a rigid motion (non-finite, or a quaternion of \
                 length ≠ 1)",
                h.frame_id
            )
        })?;
        Ok(PoseSample {
            topic: topic.to_string(),
            kind,
            stamp_ns: h.stamp.nanos(),
            parent: h.frame_id.trim_start_matches('/').to_string(),
            child: child.trim_start_matches('/').to_string(),
            transform,
        })
    };
    match schema {
        ros2::TF_NAME => {
            let m: ros2::TfMessage = ros2::decode(data)?;
            let kind = if topic.ends_with("tf_static") {
                SampleKind::TfStatic
            } else {
                SampleKind::Tf
            };
            m.transforms
                .iter()
                .map(|t| sample(kind, &t.header, &t.child_frame_id, &t.transform))
                .collect()
        }
        ros2::ODOMETRY_NAME => {
            let m: ros2::OdometryPose = ros2::decode(data)?;
            Ok(vec![sample(
                SampleKind::Odom,
                &m.header,
                &m.child_frame_id,
                &m.pose,
            )?])
        }
        ros2::POSE_STAMPED_NAME => {
            let m: ros2::PoseStamped = ros2::decode(data)?;
            // The body a pose topic describes is not named in the message: it is taken as
            // `base_link` (see `PoseTracker::camera_pose`).
            Ok(vec![sample(SampleKind::Pose, &m.header, BODY, &m.pose)?])
        }
        other => Err(format!("{other} is not a pose message")),
    }
}

/// The body a `PoseStamped` topic is taken to describe when the transform tree names it;
/// otherwise the pose is the camera's own.
pub const BODY: &str = "base_link";

/// Longest gap between two samples of one transform that is interpolated across, ns.
pub const MAX_GAP_NS: u64 = 1_000_000_000;
/// How far past its first or last sample a transform is held, ns.
const HOLD_NS: u64 = 60_000_000;
/// How much history of each moving transform is kept, ns of stamp.
const KEEP_NS: u64 = 30_000_000_000;

#[derive(Clone, Debug)]
struct Series {
    parent: String,
    topic: String,
    samples: VecDeque<(u64, Iso)>,
}

impl Series {
    /// An empty history of the transform `s` belongs to.
    fn of(s: &PoseSample) -> Self {
        Series {
            parent: s.parent.clone(),
            topic: s.topic.clone(),
            samples: VecDeque::new(),
        }
    }

    fn at(&self, stamp: u64, child: &str) -> Result<Iso, String> {
        let s = &self.samples;
        let (first, last) = match (s.front(), s.back()) {
            (Some(f), Some(l)) => (f, l),
            _ => return Err(format!("no samples of {} → {child}", self.parent)),
        };
        if stamp <= first.0 {
            return if first.0 - stamp <= HOLD_NS {
                Ok(first.1)
            } else {
                Err(self.outside(stamp, child, first.0, last.0))
            };
        }
        if stamp >= last.0 {
            return if stamp - last.0 <= HOLD_NS {
                Ok(last.1)
            } else {
                Err(self.outside(stamp, child, first.0, last.0))
            };
        }
        let k = s.partition_point(|(t, _)| *t <= stamp);
        let (a, b) = (&s[k - 1], &s[k]);
        if b.0 - a.0 > MAX_GAP_NS {
            return Err(format!(
                "{} → {child} on {}: a time jump of {:.2} s between its samples at {} and {} ns",
                self.parent,
                self.topic,
                (b.0 - a.0) as f64 * 1e-9,
                a.0,
                b.0
            ));
        }
        let f = (stamp - a.0) as f64 / (b.0 - a.0) as f64;
        Ok(a.1.lerp_slerp(&b.1, f))
    }

    fn outside(&self, stamp: u64, child: &str, first: u64, last: u64) -> String {
        format!(
            "{} → {child} on {} has no sample near stamp {stamp} ns (samples from {first} to \
             {last} ns)",
            self.parent, self.topic
        )
    }
}

/// The transforms read so far, bounded in time, and the camera poses they give.
#[derive(Default)]
pub struct PoseTracker {
    fixed: HashMap<String, (String, Iso)>,
    tf: HashMap<String, Series>,
    odom: HashMap<String, Series>,
    pose: Option<Series>,
    out_of_order: u64,
}

/// A camera's pose in the root of its transform chain.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraPose {
    pub root: String,
    /// Camera (optical frame) → root.
    pub transform: Iso,
    /// The source it came from, for messages.
    pub source: &'static str,
}

impl PoseTracker {
    pub fn has_tf(&self) -> bool {
        !self.tf.is_empty()
    }
    pub fn has_odom(&self) -> bool {
        !self.odom.is_empty()
    }
    pub fn has_pose(&self) -> bool {
        self.pose.is_some()
    }
    /// Samples dropped because their stamp went back in time.
    pub fn out_of_order(&self) -> u64 {
        self.out_of_order
    }

    /// Adds a sample; one older than the newest of its transform is dropped with a warning
    /// naming its topic and stamp.
    pub fn add(&mut self, s: PoseSample) {
        let series = match s.kind {
            SampleKind::TfStatic => {
                self.fixed.insert(s.child, (s.parent, s.transform));
                return;
            }
            SampleKind::Tf => self
                .tf
                .entry(s.child.clone())
                .or_insert_with(|| Series::of(&s)),
            SampleKind::Odom => self
                .odom
                .entry(s.child.clone())
                .or_insert_with(|| Series::of(&s)),
            SampleKind::Pose => self.pose.get_or_insert_with(|| Series::of(&s)),
        };
        Self::push(series, &s, &mut self.out_of_order);
    }

    fn push(series: &mut Series, s: &PoseSample, out_of_order: &mut u64) {
        if let Some(&(last, _)) = series.samples.back() {
            if s.stamp_ns < last {
                *out_of_order += 1;
                tracing::warn!(
                    "{}: transform {} → {} at stamp {} ns is older than its previous sample \
                     ({last} ns); poses out of order are dropped",
                    s.topic,
                    s.parent,
                    s.child,
                    s.stamp_ns
                );
                return;
            }
            if s.stamp_ns == last {
                series.samples.pop_back();
            }
        }
        if s.parent != series.parent {
            tracing::warn!(
                "{}: transform to {} changed its parent from {} to {} at stamp {} ns; the \
                 history is dropped",
                s.topic,
                s.child,
                series.parent,
                s.parent,
                s.stamp_ns
            );
            series.parent = s.parent.clone();
            series.samples.clear();
        }
        series.samples.push_back((s.stamp_ns, s.transform));
        while series
            .samples
            .front()
            .is_some_and(|(t, _)| s.stamp_ns - t > KEEP_NS)
        {
            series.samples.pop_front();
        }
    }

    /// Follows fixed transforms from `frame` upwards to `to` (or to the top when None).
    fn fixed_chain(&self, frame: &str, to: Option<&str>) -> (String, Iso) {
        let (mut cur, mut acc) = (frame.to_string(), Iso::identity());
        for _ in 0..64 {
            if Some(cur.as_str()) == to {
                break;
            }
            let Some((parent, t)) = self.fixed.get(&cur) else {
                break;
            };
            acc = t * acc;
            cur = parent.clone();
        }
        (cur, acc)
    }

    fn chain(
        &self,
        frame: &str,
        stamp: u64,
        moving: &HashMap<String, Series>,
    ) -> Result<(String, Iso), String> {
        let (mut cur, mut acc, mut moved) = (frame.to_string(), Iso::identity(), false);
        for _ in 0..64 {
            if let Some(series) = moving.get(&cur) {
                acc = series.at(stamp, &cur)? * acc;
                cur = series.parent.clone();
                moved = true;
            } else if let Some((parent, t)) = self.fixed.get(&cur) {
                acc = t * acc;
                cur = parent.clone();
            } else {
                break;
            }
        }
        if !moved {
            return Err(format!(
                "no moving transform in the chain above {frame} (it ends at {cur})"
            ));
        }
        Ok((cur, acc))
    }

    /// The pose of camera frame `frame` at `stamp` from one source (`Tf`, `Odom`, or
    /// `Auto`: transforms, then odometry, then the pose topic).
    pub fn camera_pose(
        &self,
        frame: &str,
        stamp: u64,
        source: PoseSource,
    ) -> Result<CameraPose, String> {
        let frame = frame.trim_start_matches('/');
        let wrap = |r: Result<(String, Iso), String>, source| {
            r.map(|(root, transform)| CameraPose {
                root,
                transform,
                source,
            })
        };
        match source {
            PoseSource::Tf => wrap(self.chain(frame, stamp, &self.tf), "/tf"),
            PoseSource::Odom => wrap(self.chain(frame, stamp, &self.odom), "odometry"),
            PoseSource::Auto => {
                let mut why = Vec::new();
                if self.has_tf() {
                    match self.chain(frame, stamp, &self.tf) {
                        Ok(r) => return wrap(Ok(r), "/tf"),
                        Err(e) => why.push(e),
                    }
                }
                if self.has_odom() {
                    match self.chain(frame, stamp, &self.odom) {
                        Ok(r) => return wrap(Ok(r), "odometry"),
                        Err(e) => why.push(e),
                    }
                }
                if let Some(series) = &self.pose {
                    let (top, body_cam) = self.fixed_chain(frame, Some(BODY));
                    let body_cam = if top == BODY {
                        body_cam
                    } else {
                        Iso::identity()
                    };
                    match series.at(stamp, BODY) {
                        Ok(t) => {
                            return wrap(Ok((series.parent.clone(), t * body_cam)), "pose topic")
                        }
                        Err(e) => why.push(e),
                    }
                }
                if why.is_empty() {
                    why.push("the log has no /tf, odometry or pose topic".into());
                }
                Err(why.join("; "))
            }
            PoseSource::Icp | PoseSource::None => Err("not a log source".into()),
        }
    }
}

/// Rotation angle of `t`, degrees.
pub fn angle_deg(t: &Iso) -> f64 {
    t.rotation.angle().to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn sample(kind: SampleKind, stamp: u64, parent: &str, child: &str, t: Iso) -> PoseSample {
        PoseSample {
            topic: if kind == SampleKind::TfStatic {
                "/tf_static".into()
            } else {
                "/tf".into()
            },
            kind,
            stamp_ns: stamp,
            parent: parent.into(),
            child: child.into(),
            transform: t,
        }
    }

    fn moving(x: f64) -> Iso {
        Iso::translation(x, 0.0, 0.0)
    }

    #[test]
    fn a_camera_pose_chains_the_static_mount_and_interpolates_the_moving_transform() {
        let mut tr = PoseTracker::default();
        let mount = Iso::from_parts(
            Translation3::new(1.0, 0.0, 1.5),
            UnitQuaternion::from_euler_angles(-1.0, 0.0, -1.5),
        );
        tr.add(sample(SampleKind::TfStatic, 0, "base_link", "cam", mount));
        tr.add(sample(
            SampleKind::Tf,
            1_000,
            "map",
            "base_link",
            moving(0.0),
        ));
        tr.add(sample(
            SampleKind::Tf,
            101_000,
            "map",
            "base_link",
            moving(1.0),
        ));
        let p = tr.camera_pose("cam", 51_000, PoseSource::Tf).unwrap();
        assert_eq!(p.root, "map");
        let want = moving(0.5) * mount;
        assert!((p.transform.translation.vector - want.translation.vector).norm() < 1e-12);
        assert!(p.transform.rotation.angle_to(&want.rotation) < 1e-12);
    }

    #[test]
    fn a_tree_without_a_path_to_the_camera_is_an_error_naming_the_frames() {
        let mut tr = PoseTracker::default();
        tr.add(sample(SampleKind::Tf, 0, "map", "base_link", moving(0.0)));
        let e = tr
            .camera_pose("stereo_left", 0, PoseSource::Tf)
            .unwrap_err();
        assert!(e.contains("stereo_left"), "{e}");
    }

    #[test]
    fn samples_out_of_order_are_dropped_and_counted() {
        let mut tr = PoseTracker::default();
        tr.add(sample(SampleKind::Tf, 200, "map", "cam", moving(2.0)));
        tr.add(sample(SampleKind::Tf, 100, "map", "cam", moving(1.0)));
        assert_eq!(tr.out_of_order(), 1);
        let p = tr.camera_pose("cam", 200, PoseSource::Tf).unwrap();
        assert_eq!(p.transform.translation.vector, Vector3::new(2.0, 0.0, 0.0));
    }

    #[test]
    fn a_time_jump_between_samples_is_not_interpolated_across() {
        let mut tr = PoseTracker::default();
        tr.add(sample(SampleKind::Tf, 0, "map", "cam", moving(0.0)));
        tr.add(sample(
            SampleKind::Tf,
            5_000_000_000,
            "map",
            "cam",
            moving(9.0),
        ));
        let e = tr
            .camera_pose("cam", 2_000_000_000, PoseSource::Tf)
            .unwrap_err();
        assert!(e.contains("time jump"), "{e}");
        // Beyond the samples: refused too.
        assert!(tr
            .camera_pose("cam", 9_000_000_000, PoseSource::Tf)
            .is_err());
    }

    /// `nav_msgs/msg/Odometry` in full, as a driver writes it (the crate reads its prefix).
    #[derive(serde::Serialize)]
    struct Odometry {
        header: ros2::Header,
        child_frame_id: String,
        pose: ros2::Transform,
        pose_covariance: [[f64; 6]; 6],
        twist: [f64; 6],
        twist_covariance: [[f64; 6]; 6],
    }

    #[test]
    fn odometry_chains_with_the_static_mount_and_a_pose_topic_is_base_links_pose() {
        let mount = Iso::from_parts(
            Translation3::new(1.2, 0.0, 1.4),
            UnitQuaternion::from_euler_angles(-1.57, 0.0, -1.57),
        );
        let at = |stamp: u64| ros2::Header {
            stamp: ros2::Time::from_nanos(stamp),
            frame_id: "odom".into(),
        };
        let mut tr = PoseTracker::default();
        tr.add(sample(SampleKind::TfStatic, 0, "base_link", "cam", mount));
        for (k, x) in [0.0, 1.0].iter().enumerate() {
            let stamp = 1_000_000_000 + k as u64 * 100_000_000;
            let msg = Odometry {
                header: at(stamp),
                child_frame_id: "base_link".into(),
                pose: transform_of(&moving(*x)),
                pose_covariance: [[0.5; 6]; 6],
                twist: [9.0; 6],
                twist_covariance: [[0.5; 6]; 6],
            };
            let s = decode_samples(ros2::ODOMETRY_NAME, "/odom", &ros2::encode(&msg)).unwrap();
            assert_eq!(
                (s[0].parent.as_str(), s[0].child.as_str()),
                ("odom", "base_link")
            );
            tr.add(s.into_iter().next().unwrap());
        }
        let p = tr
            .camera_pose("cam", 1_050_000_000, PoseSource::Odom)
            .unwrap();
        assert_eq!(p.root, "odom");
        let want = moving(0.5) * mount;
        assert!((p.transform.translation.vector - want.translation.vector).norm() < 1e-9);
        // Without /tf, `auto` takes the odometry.
        assert_eq!(
            tr.camera_pose("cam", 1_050_000_000, PoseSource::Auto)
                .unwrap()
                .source,
            "odometry"
        );

        // A PoseStamped topic alone: its pose is base_link's, the mount is chained on.
        let mut tr = PoseTracker::default();
        tr.add(sample(SampleKind::TfStatic, 0, "base_link", "cam", mount));
        let msg = ros2::PoseStamped {
            header: at(5),
            pose: transform_of(&moving(3.0)),
        };
        let s = decode_samples(ros2::POSE_STAMPED_NAME, "/pose", &ros2::encode(&msg)).unwrap();
        tr.add(s.into_iter().next().unwrap());
        let p = tr.camera_pose("cam", 5, PoseSource::Auto).unwrap();
        assert_eq!(p.source, "pose topic");
        let want = moving(3.0) * mount;
        assert!((p.transform.translation.vector - want.translation.vector).norm() < 1e-9);
    }

    #[test]
    fn tf_messages_round_trip_through_cdr() {
        let t = Iso::from_parts(
            Translation3::new(1.0, 2.0, 3.0),
            UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
        );
        let msg = ros2::TfMessage {
            transforms: vec![ros2::TransformStamped {
                header: ros2::Header {
                    stamp: ros2::Time::from_nanos(5_000_000_123),
                    frame_id: "map".into(),
                },
                child_frame_id: "base_link".into(),
                transform: transform_of(&t),
            }],
        };
        let bytes = ros2::encode(&msg);
        let s = decode_samples(ros2::TF_NAME, "/tf", &bytes).unwrap();
        assert_eq!(s.len(), 1);
        assert_eq!(s[0].stamp_ns, 5_000_000_123);
        assert_eq!(
            (s[0].parent.as_str(), s[0].child.as_str()),
            ("map", "base_link")
        );
        assert!((s[0].transform.translation.vector - t.translation.vector).norm() < 1e-12);
        // A quaternion that is not a rotation is refused.
        let mut bad = msg.clone();
        bad.transforms[0].transform.rotation.w = 3.0;
        assert!(decode_samples(ros2::TF_NAME, "/tf", &ros2::encode(&bad)).is_err());
    }
}
