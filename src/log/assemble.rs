//! Frame assembly: chooses the disparity, mask and camera-info topics, decodes their
//! messages, pairs each disparity with the mask whose header stamp matches, and attaches the
//! calibration. Buffers are bounded, so memory does not grow with the log.

use std::collections::{HashMap, VecDeque};

use prost::Message as _;

use super::foxglove;
use super::image::{decode_compressed, AnyImage, GreyAndColour, RawImageRef};
use super::reader::ChannelInfo;
use super::ros2;
use crate::calib::StereoCamera;
use crate::disparity::{Disparity, Mask, PngScale};
use crate::error::{Error, Result};
use crate::frame::{Frame, StereoImages};
use crate::stats::SkipReason;
use crate::stereo::Grey;

/// Topic choices from the command line; None = detect by schema name.
#[derive(Clone, Debug, Default)]
pub struct TopicFlags {
    pub disparity: Option<String>,
    pub mask: Option<String>,
    /// Camera-info topics (left and/or right).
    pub camera_info: Vec<String>,
    /// Left and right camera image topics (stereo input).
    pub left: Option<String>,
    pub right: Option<String>,
    /// The left camera's rectified images in a log whose disparity is given, for the
    /// ego-motion from the images and the points' colours (default: the one topic named
    /// *left* and *rect*).
    pub image: Option<String>,
}

#[derive(Clone, Debug)]
pub struct AssemblerConfig {
    pub topics: TopicFlags,
    /// Largest header-stamp difference for a disparity and a mask to pair, ns (inclusive).
    pub stamp_tolerance_ns: u64,
    /// How long (log time, ns) a frame waits for its mask and a mask for its frame.
    pub pair_window_ns: u64,
    /// `--calib FILE`: overrides calibration from the log.
    pub calib: Option<StereoCamera>,
    /// Scale of 16UC1 disparity images.
    pub png_scale: PngScale,
    /// Instance/label ids that form the mask (empty = any non-zero).
    pub mask_labels: Vec<u16>,
    /// Pixels each mask is grown by (`--mask-grow`): masks that fall short of their
    /// obstacles' outlines leave the rim to be fused and blended onto.
    pub mask_grow: usize,
    /// Match image pairs even when the log has a disparity topic.
    pub stereo: bool,
    /// Take the images as rectified whatever their CameraInfo's D and R say.
    pub assume_rectified: bool,
    /// Decode `/tf`, odometry and pose topics and hand their samples on with the frames.
    pub read_poses: bool,
}

impl Default for AssemblerConfig {
    fn default() -> Self {
        AssemblerConfig {
            topics: TopicFlags::default(),
            stamp_tolerance_ns: 5_000_000,
            pair_window_ns: 2_000_000_000,
            calib: None,
            png_scale: PngScale::Kitti,
            mask_labels: Vec::new(),
            mask_grow: 0,
            stereo: false,
            assume_rectified: false,
            read_poses: true,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Role {
    Disparity,
    Mask,
    CameraInfo,
    Left,
    Right,
    /// The left camera image of a log whose disparity is given.
    Image,
    Pose,
}

/// What the assembler hands on: a frame, or a frame (or message) that had to be skipped.
#[derive(Debug)]
pub enum Event {
    Frame(Frame),
    Skipped {
        reason: SkipReason,
        error: Error,
        /// Log time of the message concerned.
        log_time: u64,
    },
}

fn is_raw_image_schema(schema: &str) -> bool {
    schema == ros2::IMAGE_NAME || schema == foxglove::RAW_IMAGE_NAME
}
/// Raw or compressed images: what masks and camera images may be.
fn is_image_schema(schema: &str) -> bool {
    is_raw_image_schema(schema)
        || schema == ros2::COMPRESSED_IMAGE_NAME
        || schema == foxglove::COMPRESSED_IMAGE_NAME
}
fn is_camera_schema(schema: &str) -> bool {
    schema == ros2::CAMERA_INFO_NAME || schema == foxglove::CAMERA_CALIBRATION_NAME
}
fn is_ground_truth(topic: &str) -> bool {
    let t = topic.to_ascii_lowercase();
    t.contains("ground_truth") || t.contains("groundtruth") || t.contains("/gt")
}
fn disparity_score(c: &ChannelInfo) -> u8 {
    if is_ground_truth(&c.topic) {
        0
    } else if c.schema_name == ros2::DISPARITY_NAME {
        2
    } else if is_raw_image_schema(&c.schema_name) && c.topic.to_ascii_lowercase().contains("disp") {
        1
    } else {
        0
    }
}
/// How much a topic's name suggests a mask: 2 for *mask*, 1 for instance/label/seg/obstacle.
fn mask_name_score(topic: &str) -> u8 {
    let t = topic.to_ascii_lowercase();
    if t.contains("mask") {
        2
    } else if ["instance", "label", "seg", "obstacle"]
        .iter()
        .any(|k| t.contains(k))
    {
        1
    } else {
        0
    }
}
fn mask_score(c: &ChannelInfo) -> u8 {
    if !is_image_schema(&c.schema_name) || is_ground_truth(&c.topic) {
        return 0;
    }
    mask_name_score(&c.topic)
}

/// How much a topic looks like the `side` ("left" or "right") camera's images: 2 for a
/// rectified image topic (`*rect*`), 1 for another image topic naming the side.
fn camera_image_score(c: &ChannelInfo, side: &str) -> u8 {
    let t = c.topic.to_ascii_lowercase();
    let other = ["disp", "depth", "mask", "seg", "label", "instance", "info"];
    if !is_image_schema(&c.schema_name)
        || is_ground_truth(&t)
        || other.iter().any(|k| t.contains(k))
    {
        return 0;
    }
    match (t.contains(side), t.contains("rect")) {
        (true, true) => 2,
        (true, false) => 1,
        _ => 0,
    }
}
fn left_score(c: &ChannelInfo) -> u8 {
    camera_image_score(c, "left")
}
/// A rectified left image topic, the only kind a disparity log's images are taken from.
fn rect_left_score(c: &ChannelInfo) -> u8 {
    (left_score(c) == 2) as u8
}
fn right_score(c: &ChannelInfo) -> u8 {
    camera_image_score(c, "right")
}

/// For an image topic of a type depthfill does not read whose name suggests a mask or
/// disparity, the role it suggests.
fn unreadable_image_role(c: &ChannelInfo) -> Option<&'static str> {
    let schema = c.schema_name.to_ascii_lowercase();
    if !schema.contains("image")
        || c.schema_name == ros2::DISPARITY_NAME
        || is_image_schema(&c.schema_name)
    {
        return None;
    }
    if mask_name_score(&c.topic) > 0 {
        Some("mask")
    } else if c.topic.to_ascii_lowercase().contains("disp") {
        Some("disparity")
    } else {
        None
    }
}

/// Of camera image topics that tie, the one colour topic (stereo_image_proc publishes
/// `image_rect` and `image_rect_color`: the same view, and the colour one colours the points).
fn colour_one<'a>(tops: &[&'a str]) -> Option<&'a str> {
    let colour: Vec<&str> = tops
        .iter()
        .copied()
        .filter(|t| t.contains("color") || t.contains("colour"))
        .collect();
    (tops.len() > 1 && colour.len() == 1).then(|| colour[0])
}

/// Picks the best-scoring channel; an error lists the candidates when two tie.
fn pick(
    channels: &[ChannelInfo],
    score: fn(&ChannelInfo) -> u8,
    what: &'static str,
    flag: &'static str,
) -> Result<Option<String>> {
    pick_with(channels, score, what, flag, |_| None)
}

/// [`pick`], with `tie` choosing among the candidates that tie where it can.
fn pick_with<'a>(
    channels: &'a [ChannelInfo],
    score: fn(&ChannelInfo) -> u8,
    what: &'static str,
    flag: &'static str,
    tie: impl Fn(&[&'a str]) -> Option<&'a str>,
) -> Result<Option<String>> {
    let best = channels.iter().map(score).max().unwrap_or(0);
    if best == 0 {
        return Ok(None);
    }
    let mut tops: Vec<&str> = channels
        .iter()
        .filter(|c| score(c) == best)
        .map(|c| c.topic.as_str())
        .collect();
    tops.dedup();
    if tops.len() > 1 {
        if let Some(t) = tie(&tops) {
            return Ok(Some(t.to_string()));
        }
        return Err(Error::AmbiguousTopic {
            role: what,
            candidates: tops.iter().map(|t| t.to_string()).collect(),
            flag,
        });
    }
    Ok(Some(tops[0].to_string()))
}

#[derive(Clone, Debug)]
struct CameraRecord {
    topic: String,
    frame_id: String,
    p: [f64; 12],
    width: u32,
    height: u32,
    /// Why images of this camera are not rectified (D ≠ 0 or R ≠ I), if they are not.
    unrectified: Option<String>,
}

/// Why a camera's images are not rectified according to its calibration, if they are not: a
/// distortion D ≠ 0, or a rectification R that is neither identity nor unset (all zero).
fn unrectified(d: &[f64], r: &[f64]) -> Option<String> {
    let identity = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    if d.iter().any(|v| v.abs() > 1e-12) {
        return Some(format!("distortion D = {d:?}"));
    }
    let unset = r.iter().all(|v| *v == 0.0);
    let ident = r.len() == 9 && r.iter().zip(identity).all(|(a, b)| (a - b).abs() < 1e-9);
    (!unset && !ident).then(|| format!("rectification R = {r:?}"))
}

impl CameraRecord {
    /// The right camera of a pair: named so, or with the baseline term P[3] = −fx·B set.
    fn is_right(&self) -> bool {
        self.topic.to_ascii_lowercase().contains("right") || self.p[3] != 0.0
    }
}

/// The rig a camera-info topic belongs to: the topic without its last component and
/// without a `left`/`right` component before it (`/rig1/left/camera_info` → `/rig1`).
fn rig_namespace(topic: &str) -> &str {
    let base = topic.rsplit_once('/').map_or("", |(a, _)| a);
    match base.rsplit_once('/') {
        Some((ns, last)) => {
            let l = last.to_ascii_lowercase();
            if l.contains("left") || l.contains("right") {
                ns
            } else {
                base
            }
        }
        None => base,
    }
}

/// The cameras whose rig namespace is the deepest one holding `topic`.
fn deepest_namespace<'c>(cs: &[&'c CameraRecord], topic: &str) -> Vec<&'c CameraRecord> {
    let depth = |c: &CameraRecord| {
        let ns = rig_namespace(&c.topic);
        namespace_contains(ns, topic).then_some(ns.len())
    };
    let Some(best) = cs.iter().filter_map(|c| depth(c)).max() else {
        return Vec::new();
    };
    cs.iter()
        .copied()
        .filter(|c| depth(c) == Some(best))
        .collect()
}

/// Whether `ns` is `topic`'s namespace or one above it, component by component.
fn namespace_contains(ns: &str, topic: &str) -> bool {
    let ns = ns.trim_end_matches('/');
    ns.is_empty()
        || topic
            .strip_prefix(ns)
            .is_some_and(|rest| rest.starts_with('/'))
}

struct Pending {
    log_time: u64,
    stamp: u64,
    topic: String,
    frame_id: String,
    disparity: Disparity,
    f_t: Option<(f32, f32)>,
    mask: Option<(u64, Mask)>,
    /// Stereo input: the left image (and its colour) and, once paired, the right one.
    pair: Option<PendingPair>,
    /// A disparity frame's left camera image, once paired.
    image: Option<(u64, GreyAndColour)>,
}

struct PendingPair {
    left: Grey,
    colour: Option<Vec<[u8; 3]>>,
    right: Option<(u64, Grey)>,
}

/// A mask or right image waiting for its frame.
struct Waiting<T> {
    stamp: u64,
    log_time: u64,
    item: T,
}

/// Most bytes of frames and masks held for pairing. The window bounds them in time; this
/// bounds them in memory whatever the frame size or rate.
const PAIR_BUFFER_BYTES: usize = 512 << 20;

pub struct Assembler {
    cfg: AssemblerConfig,
    disparity_topic: Option<String>,
    mask_topic: Option<String>,
    /// Stereo input: the left and right image topics (the disparity topic is then None).
    left_topic: Option<String>,
    right_topic: Option<String>,
    /// Disparity input: the left camera's images, paired with the frames like masks.
    image_topic: Option<String>,
    /// Decided role per channel id (None = not ours).
    roles: HashMap<u16, Option<Role>>,
    /// Whether topics were fixed up front (flags or summary) or are discovered as they come.
    discovered: bool,
    /// The latest camera info of each topic.
    cameras: Vec<CameraRecord>,
    /// Frames waiting for their mask, in stamp order.
    pending: VecDeque<Pending>,
    masks: VecDeque<Waiting<Mask>>,
    rights: VecDeque<Waiting<Grey>>,
    images: VecDeque<Waiting<GreyAndColour>>,
    /// Newest log time of a disparity or mask message: the pairing window's clock.
    newest_log_time: u64,
    warned_full: bool,
    warned_image_size: bool,
    warned_image_decode: bool,
    next_index: u64,
    out: VecDeque<Event>,
    /// Pose samples read since the last frame was released.
    poses: Vec<crate::pose::PoseSample>,
    warned_poses: bool,
}

impl Assembler {
    /// `channels` is the log summary's channel list when it has one; topics are then resolved
    /// up front and ambiguities are errors. Without it, the first matching channel wins.
    pub fn new(cfg: AssemblerConfig, channels: Option<&[ChannelInfo]>) -> Result<Self> {
        let mut disparity_topic = cfg.topics.disparity.clone();
        let mut mask_topic = cfg.topics.mask.clone();
        let mut left_topic = cfg.topics.left.clone();
        let mut right_topic = cfg.topics.right.clone();
        let mut image_topic = cfg.topics.image.clone();
        if let Some(chs) = channels {
            let exists = |t: &str| chs.iter().any(|c| c.topic == t);
            let list = || {
                chs.iter()
                    .map(|c| format!("{} ({})", c.topic, c.schema_name))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            for t in disparity_topic
                .iter()
                .chain(mask_topic.iter())
                .chain(left_topic.iter())
                .chain(right_topic.iter())
                .chain(image_topic.iter())
                .chain(cfg.topics.camera_info.iter())
            {
                if !exists(t) {
                    return Err(Error::TopicNotInLog {
                        topic: t.clone(),
                        available: list(),
                    });
                }
            }
            let schema_of = |t: &str| {
                chs.iter()
                    .find(|c| c.topic == t)
                    .map_or("", |c| c.schema_name.as_str())
            };
            if let Some(t) = &disparity_topic {
                let schema = schema_of(t);
                if schema != ros2::DISPARITY_NAME && !is_image_schema(schema) {
                    return Err(Error::TopicType {
                        flag: "--disparity-topic",
                        topic: t.clone(),
                        schema: schema.to_string(),
                        expected: "a disparity image (stereo_msgs/msg/DisparityImage, \
                                   sensor_msgs/msg/Image or foxglove.RawImage)",
                    });
                }
            }
            if let Some(t) = &mask_topic {
                let schema = schema_of(t);
                if !is_image_schema(schema) {
                    return Err(Error::TopicType {
                        flag: "--mask-topic",
                        topic: t.clone(),
                        schema: schema.to_string(),
                        expected: "a mask image (sensor_msgs/msg/Image or CompressedImage, \
                                   foxglove.RawImage or CompressedImage)",
                    });
                }
            }
            for (flag, t) in [
                ("--left-topic", &left_topic),
                ("--right-topic", &right_topic),
                ("--image-topic", &image_topic),
            ] {
                if let Some(t) = t {
                    let schema = schema_of(t);
                    if !is_image_schema(schema) {
                        return Err(Error::TopicType {
                            flag,
                            topic: t.clone(),
                            schema: schema.to_string(),
                            expected: "a camera image (sensor_msgs/msg/Image or CompressedImage, \
                                       foxglove.RawImage or CompressedImage)",
                        });
                    }
                }
            }
            let stereo_wanted = cfg.stereo || left_topic.is_some() || right_topic.is_some();
            if disparity_topic.is_none() && !stereo_wanted {
                disparity_topic = pick(chs, disparity_score, "disparity", "--disparity-topic")?;
            }
            if disparity_topic.is_none() {
                // No disparity: match the camera images.
                if left_topic.is_none() {
                    left_topic =
                        pick_with(chs, left_score, "left image", "--left-topic", colour_one)?;
                }
                if right_topic.is_none() {
                    right_topic =
                        pick_with(chs, right_score, "right image", "--right-topic", colour_one)?;
                }
                if left_topic.is_none() || right_topic.is_none() {
                    return Err(Error::NoDisparityTopic { available: list() });
                }
            }
            if mask_topic.is_none() {
                mask_topic = pick(chs, mask_score, "mask", "--mask-topic")?;
            }
            if disparity_topic.is_some() && image_topic.is_none() {
                // Optional, so a choice left open is no error: the frames go without images.
                let (what, flag) = ("rectified left image", "--image-topic");
                image_topic = pick_with(chs, rect_left_score, what, flag, colour_one)
                    .unwrap_or_else(|e| {
                        tracing::info!("{e} (for ego-motion from the camera images)");
                        None
                    });
            }
            for (c, role) in chs
                .iter()
                .filter_map(|c| Some((c, unreadable_image_role(c)?)))
            {
                tracing::warn!(
                    "topic {} looks like a {role} but carries {}, which depthfill does not read; \
                     it is ignored",
                    c.topic,
                    c.schema_name
                );
            }
            tracing::info!(
                "topics: disparity {}, mask {}{}",
                match (&disparity_topic, &left_topic, &right_topic) {
                    (Some(d), _, _) => d.clone(),
                    (None, Some(l), Some(r)) => format!("matched from {l} and {r}"),
                    _ => "-".into(),
                },
                mask_topic
                    .as_deref()
                    .unwrap_or("(none: frames pass through unfilled)"),
                match (&disparity_topic, &image_topic) {
                    (Some(_), Some(t)) => format!(", camera images {t}"),
                    _ => String::new(),
                }
            );
        }
        // Matching takes the left images as they are.
        let matching = left_topic.is_some() || right_topic.is_some();
        if let (Some(t), true) = (&image_topic, matching) {
            tracing::warn!(
                "--image-topic {t} is ignored: the disparity is matched from the camera pair"
            );
        }
        let image_topic = image_topic.filter(|_| !matching);
        Ok(Assembler {
            image_topic,
            discovered: channels.is_none(),
            cfg,
            disparity_topic,
            mask_topic,
            left_topic,
            right_topic,
            roles: HashMap::new(),
            cameras: Vec::new(),
            pending: VecDeque::new(),
            masks: VecDeque::new(),
            rights: VecDeque::new(),
            images: VecDeque::new(),
            newest_log_time: 0,
            warned_full: false,
            warned_image_size: false,
            warned_image_decode: false,
            next_index: 0,
            out: VecDeque::new(),
            poses: Vec::new(),
            warned_poses: false,
        })
    }

    /// The topic whose messages become frames: the disparity, or the left images.
    pub fn disparity_topic(&self) -> Option<&str> {
        self.disparity_topic
            .as_deref()
            .or(self.left_topic.as_deref())
    }

    fn role_of(&mut self, channel: &mcap::Channel) -> Option<Role> {
        if let Some(r) = self.roles.get(&channel.id) {
            return *r;
        }
        let info = ChannelInfo {
            id: channel.id,
            topic: channel.topic.clone(),
            schema_name: channel
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default(),
            message_encoding: channel.message_encoding.clone(),
            message_count: None,
            latched: super::reader::is_latched(channel),
        };
        let t = info.topic.as_str();
        let role = if Some(t) == self.disparity_topic.as_deref() {
            Some(Role::Disparity)
        } else if Some(t) == self.left_topic.as_deref() {
            Some(Role::Left)
        } else if Some(t) == self.right_topic.as_deref() {
            Some(Role::Right)
        } else if Some(t) == self.image_topic.as_deref() {
            Some(Role::Image)
        } else if Some(t) == self.mask_topic.as_deref() {
            Some(Role::Mask)
        } else if self.cfg.read_poses
            && info.message_encoding == "cdr"
            && crate::pose::is_pose_schema(&info.schema_name)
        {
            Some(Role::Pose)
        } else if is_camera_schema(&info.schema_name)
            && (self.cfg.topics.camera_info.is_empty()
                || self.cfg.topics.camera_info.iter().any(|c| c == t))
        {
            Some(Role::CameraInfo)
        } else if self.discovered && self.disparity_topic.is_none() && disparity_score(&info) > 0 {
            tracing::info!("disparity topic: {t} (first candidate in a log without summary)");
            self.disparity_topic = Some(t.to_string());
            Some(Role::Disparity)
        } else if self.discovered && self.mask_topic.is_none() && mask_score(&info) > 0 {
            tracing::info!("mask topic: {t} (first candidate in a log without summary)");
            self.mask_topic = Some(t.to_string());
            Some(Role::Mask)
        } else {
            None
        };
        self.roles.insert(channel.id, role);
        role
    }

    /// Takes one message from the log; frames become available through [`Self::pop`].
    pub fn push(&mut self, msg: &mcap::Message) {
        let Some(role) = self.role_of(&msg.channel) else {
            return;
        };
        let topic = msg.channel.topic.as_str();
        let encoding = msg.channel.message_encoding.as_str();
        let schema = msg
            .channel
            .schema
            .as_ref()
            .map(|s| s.name.as_str())
            .unwrap_or("");
        if role == Role::Pose {
            self.on_pose(msg, topic, schema);
            return;
        }
        if role != Role::CameraInfo && msg.log_time > self.newest_log_time {
            // What the window has passed by now goes first: a message later than the window
            // pairs with nothing older.
            self.newest_log_time = msg.log_time;
            self.release(false);
        }
        let result = match role {
            Role::Disparity => self.on_disparity(msg, topic, encoding, schema),
            Role::Mask => self.on_mask(msg, topic, encoding, schema),
            Role::CameraInfo => self.on_camera(msg, topic, encoding, schema),
            Role::Left => self.on_left(msg, topic, encoding, schema),
            Role::Right | Role::Image => self.on_camera_image(msg, (topic, encoding, schema), role),
            Role::Pose => Ok(()),
        };
        if let Err((reason, error)) = result {
            self.out.push_back(Event::Skipped {
                reason,
                error,
                log_time: msg.log_time,
            });
        }
        self.release(false);
    }

    /// Flushes frames still waiting for a mask (end of log).
    pub fn finish(&mut self) {
        self.release(true);
    }

    pub fn pop(&mut self) -> Option<Event> {
        self.out.pop_front()
    }

    /// Discards the events ready so far; returns how many of them were frames (for
    /// benchmarks and fuzzing, which only count).
    pub fn discard_ready(&mut self) -> usize {
        let mut frames = 0;
        while let Some(ev) = self.out.pop_front() {
            frames += matches!(ev, Event::Frame(_)) as usize;
        }
        frames
    }

    fn on_disparity(
        &mut self,
        msg: &mcap::Message,
        topic: &str,
        encoding: &str,
        schema: &str,
    ) -> Result<(), (SkipReason, Error)> {
        let fail = |stamp: u64, m: String| {
            (
                SkipReason::UndecodableDisparity,
                Error::message(topic, stamp, m),
            )
        };
        let (stamp, frame_id, disparity, f_t) =
            if (encoding, schema) == ("cdr", ros2::DISPARITY_NAME) {
                let m: ros2::DisparityImage =
                    ros2::decode(&msg.data).map_err(|e| fail(msg.log_time, e))?;
                let stamp = m.header.stamp.nanos();
                let mut d = ros_image(&m.image)
                    .to_disparity(self.cfg.png_scale)
                    .map_err(|e| fail(stamp, e))?;
                honour_disparity_limits(&mut d, &m);
                (stamp, m.header.frame_id, d, Some((m.f, m.t)))
            } else if is_raw_image_schema(schema) {
                let scale = self.cfg.png_scale;
                let reason = SkipReason::UndecodableDisparity;
                let (stamp, frame_id, d) = with_image(
                    msg,
                    topic,
                    encoding,
                    schema,
                    "disparity",
                    reason,
                    |img| match img {
                        AnyImage::Raw(r) => r.to_disparity(scale),
                        AnyImage::Decoded(_) => Err("disparity must be a raw image".into()),
                    },
                )?;
                (stamp, frame_id, d, None)
            } else {
                return Err((
                    SkipReason::WrongSchema,
                    Error::message(
                        topic,
                        msg.log_time,
                        format!(
                        "schema {schema:?} with encoding {encoding:?} is not a disparity image \
                         (expected stereo_msgs/msg/DisparityImage or sensor_msgs/msg/Image in \
                         cdr, foxglove.RawImage in protobuf)"
                    ),
                    ),
                ));
            };
        self.add_pending(Pending {
            log_time: msg.log_time,
            stamp,
            topic: topic.to_string(),
            frame_id,
            disparity,
            f_t,
            mask: None,
            pair: None,
            image: None,
        });
        Ok(())
    }

    /// The left image of a pair starts a frame; its disparity comes from matching.
    fn on_left(
        &mut self,
        msg: &mcap::Message,
        topic: &str,
        encoding: &str,
        schema: &str,
    ) -> Result<(), (SkipReason, Error)> {
        let (stamp, frame_id, (left, colour)) = camera_image(msg, topic, encoding, schema)?;
        let mut pair = PendingPair {
            left,
            colour,
            right: None,
        };
        pair.right = take_closest(&mut self.rights, stamp, self.cfg.stamp_tolerance_ns);
        self.add_pending(Pending {
            log_time: msg.log_time,
            stamp,
            topic: topic.to_string(),
            frame_id,
            disparity: Disparity::new(pair.left.width, pair.left.height),
            f_t: None,
            mask: None,
            pair: Some(pair),
            image: None,
        });
        Ok(())
    }

    /// A right image goes to the waiting left image closest in stamp, and a disparity log's
    /// left camera image (`role` [`Role::Image`]) to the waiting disparity frame closest in
    /// stamp, each taking it from a farther one; else it waits for one.
    fn on_camera_image(
        &mut self,
        msg: &mcap::Message,
        (topic, encoding, schema): (&str, &str, &str),
        role: Role,
    ) -> Result<(), (SkipReason, Error)> {
        let tol = self.cfg.stamp_tolerance_ns;
        let log_time = msg.log_time;
        match (role, camera_image(msg, topic, encoding, schema)) {
            (Role::Image, Ok((stamp, _, item))) => {
                let item = Waiting {
                    stamp,
                    log_time,
                    item,
                };
                offer(&mut self.pending, tol, &mut self.images, item, |p| {
                    p.pair.is_none().then_some(&mut p.image)
                });
            }
            // A disparity log's images only serve the ego-motion and the colours: one that
            // cannot be read is warned about, not a skipped message.
            (Role::Image, Err((_, e))) => {
                if !self.warned_image_decode {
                    self.warned_image_decode = true;
                    tracing::warn!(
                        "{e}; frames go on without this topic's images where unreadable"
                    );
                }
            }
            (_, decoded) => {
                let (stamp, _, (grey, _)) = decoded?;
                let item = Waiting {
                    stamp,
                    log_time,
                    item: grey,
                };
                offer(&mut self.pending, tol, &mut self.rights, item, |p| {
                    p.pair.as_mut().map(|q| &mut q.right)
                });
            }
        }
        Ok(())
    }

    /// Queues a new frame in stamp order, with the waiting mask (and camera image) closest
    /// in stamp.
    fn add_pending(&mut self, mut p: Pending) {
        let stamp = p.stamp;
        let tol = self.cfg.stamp_tolerance_ns;
        if p.pair.is_none() {
            p.image = take_closest(&mut self.images, stamp, tol);
        }
        p.mask = take_closest(&mut self.masks, stamp, tol);
        // Kept in stamp order, so frames leave in stamp order whatever the file order.
        let at = self.pending.partition_point(|q| q.stamp <= p.stamp);
        self.pending.insert(at, p);
    }

    fn on_mask(
        &mut self,
        msg: &mcap::Message,
        topic: &str,
        encoding: &str,
        schema: &str,
    ) -> Result<(), (SkipReason, Error)> {
        let labels = &self.cfg.mask_labels;
        let (stamp, _, mask) = with_image(
            msg,
            topic,
            encoding,
            schema,
            "mask",
            SkipReason::UndecodableMask,
            |img| img.to_mask(labels),
        )?;
        let mask = match self.cfg.mask_grow {
            0 => mask,
            r => crate::disparity::dilate(&mask, r),
        };
        // The closest waiting disparity takes it, also from a farther mask it was given
        // earlier (which goes back to the buffer).
        let tol = self.cfg.stamp_tolerance_ns;
        let item = Waiting {
            stamp,
            log_time: msg.log_time,
            item: mask,
        };
        offer(&mut self.pending, tol, &mut self.masks, item, |p| {
            Some(&mut p.mask)
        });
        Ok(())
    }

    /// Pose samples wait for the next frame; a log that sends very many before any frame
    /// keeps the newest (static transforms always).
    fn on_pose(&mut self, msg: &mcap::Message, topic: &str, schema: &str) {
        const MAX_WAITING: usize = 100_000;
        match crate::pose::decode_samples(schema, topic, &msg.data) {
            Ok(samples) => self.poses.extend(samples),
            Err(e) => self.out.push_back(Event::Skipped {
                reason: SkipReason::UndecodablePose,
                error: Error::message(topic, msg.log_time, e),
                log_time: msg.log_time,
            }),
        }
        if self.poses.len() > MAX_WAITING {
            if !self.warned_poses {
                self.warned_poses = true;
                tracing::warn!(
                    "{topic}: more than {MAX_WAITING} pose samples before a frame; the oldest \
                     moving ones are dropped"
                );
            }
            let excess = self.poses.len() - MAX_WAITING / 2;
            let mut dropped = 0;
            self.poses.retain(|s| {
                let keep = s.kind == crate::pose::SampleKind::TfStatic || dropped >= excess;
                dropped += (!keep) as usize;
                keep
            });
        }
    }

    fn on_camera(
        &mut self,
        msg: &mcap::Message,
        topic: &str,
        encoding: &str,
        schema: &str,
    ) -> Result<(), (SkipReason, Error)> {
        let fail = |m: String| {
            (
                SkipReason::UndecodableCameraInfo,
                Error::message(topic, msg.log_time, m),
            )
        };
        let rec = match (encoding, schema) {
            ("cdr", ros2::CAMERA_INFO_NAME) => {
                let m: ros2::CameraInfo = ros2::decode(&msg.data).map_err(fail)?;
                CameraRecord {
                    topic: topic.to_string(),
                    unrectified: unrectified(&m.d, &m.r),
                    frame_id: m.header.frame_id,
                    p: m.p,
                    width: m.width,
                    height: m.height,
                }
            }
            ("protobuf", foxglove::CAMERA_CALIBRATION_NAME) => {
                let m = foxglove::CameraCalibration::decode(msg.data.as_ref())
                    .map_err(|e| fail(format!("protobuf: {e}")))?;
                let p: [f64; 12] =
                    m.p.as_slice()
                        .try_into()
                        .map_err(|_| fail(format!("P has {} values, expected 12", m.p.len())))?;
                CameraRecord {
                    topic: topic.to_string(),
                    unrectified: unrectified(&m.d, &m.r),
                    frame_id: m.frame_id,
                    p,
                    width: m.width,
                    height: m.height,
                }
            }
            _ => {
                return Err((
                    SkipReason::WrongSchema,
                    Error::message(
                        topic,
                        msg.log_time,
                        format!("schema {schema:?} / {encoding:?} is not camera info"),
                    ),
                ))
            }
        };
        if rec.p.iter().any(|v| !v.is_finite()) {
            return Err(fail("non-finite projection matrix".into()));
        }
        match self.cameras.iter_mut().find(|c| c.topic == rec.topic) {
            Some(c) => *c = rec,
            None => self.cameras.push(rec),
        }
        Ok(())
    }

    /// The left and right camera info of the rig that recorded `p`. With one rig in the log
    /// it is that rig; with several, the left camera is the one with the frame's `frame_id`
    /// (else the one whose namespace holds the disparity topic) and the right camera is the
    /// one in the left camera's namespace. A choice that stays open is an error.
    fn rig_for(
        &self,
        frame_id: &str,
        topic: &str,
    ) -> Result<(Option<&CameraRecord>, Option<&CameraRecord>)> {
        let (rights, lefts): (Vec<&CameraRecord>, Vec<&CameraRecord>) =
            self.cameras.iter().partition(|c| c.is_right());
        if lefts.len() <= 1 && rights.len() <= 1 {
            return Ok((lefts.first().copied(), rights.first().copied()));
        }
        let list = |cs: &[&CameraRecord]| {
            cs.iter()
                .map(|c| format!("{} (frame_id {:?})", c.topic, c.frame_id))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let ambiguous = |what: &str, cs: &[&CameraRecord]| {
            Error::Calib(format!(
                "several {what} cameras could calibrate frame_id {:?}: {}; choose with \
                 --camera-info-topic or --calib",
                frame_id,
                list(cs)
            ))
        };
        let left = if lefts.is_empty() {
            None
        } else {
            let by_id: Vec<&CameraRecord> = lefts
                .iter()
                .copied()
                .filter(|c| !frame_id.is_empty() && c.frame_id == frame_id)
                .collect();
            let cands = match by_id.len() {
                1 => by_id,
                0 => deepest_namespace(&lefts, topic),
                _ => deepest_namespace(&by_id, topic),
            };
            match cands.as_slice() {
                [one] => Some(*one),
                [] => return Err(ambiguous("left", &lefts)),
                many => return Err(ambiguous("left", many)),
            }
        };
        let right_cands: Vec<&CameraRecord> = match left {
            Some(l) => rights
                .iter()
                .copied()
                .filter(|r| rig_namespace(&r.topic) == rig_namespace(&l.topic))
                .collect(),
            None => deepest_namespace(&rights, topic),
        };
        let right = match right_cands.as_slice() {
            [one] => Some(*one),
            [] if left.is_some() => None,
            [] => return Err(ambiguous("right", &rights)),
            many => return Err(ambiguous("right", many)),
        };
        Ok((left, right))
    }

    fn camera_for(&self, p: &Pending) -> Result<StereoCamera> {
        if let Some(c) = self.cfg.calib {
            return Ok(c);
        }
        let (w, h) = (p.disparity.width, p.disparity.height);
        let scale = |cam: StereoCamera, rec: &CameraRecord| {
            if rec.width as usize != w && rec.width > 0 && rec.height > 0 {
                cam.scaled(w as f64 / rec.width as f64, h as f64 / rec.height as f64)
            } else {
                cam
            }
        };
        let (left, right) = self.rig_for(&p.frame_id, &p.topic)?;
        if let Some(r) = right {
            let mut lp = left.map(|l| l.p).unwrap_or(r.p);
            lp[3] = 0.0;
            return Ok(scale(StereoCamera::from_projections(&lp, &r.p)?, r));
        }
        match (left, p.f_t) {
            (Some(l), Some((_, t))) => {
                let mut rp = l.p;
                rp[3] = -l.p[0] * t as f64;
                Ok(scale(StereoCamera::from_projections(&l.p, &rp)?, l))
            }
            (None, Some((f, t))) => StereoCamera::from_f_t(f as f64, t as f64, w, h),
            (_, None) if p.pair.is_some() => Err(Error::Calib(
                "no calibration: the log has no right CameraInfo, which gives the camera pair's \
                 baseline; pass --calib FILE"
                    .into(),
            )),
            _ => Err(Error::Calib(
                "no calibration: the log has no right CameraInfo and the disparity carries no \
                 f/t; pass --calib FILE"
                    .into(),
            )),
        }
    }

    fn pending_bytes(p: &Pending) -> usize {
        let pair = p.pair.as_ref().map_or(0, |q| {
            q.left.held_bytes()
                + colour_bytes(&q.colour)
                + q.right.as_ref().map_or(0, |r| r.1.held_bytes())
        });
        let image = p.image.as_ref().map_or(0, |(_, i)| i.held_bytes());
        p.disparity.held_bytes() + p.mask.as_ref().map_or(0, |m| m.1.held_bytes()) + pair + image
    }

    /// Emits pending frames, in stamp order, once their mask is known or cannot come any more
    /// (the pairing window has passed), and forgets masks no frame can take any more.
    fn release(&mut self, all: bool) {
        let window = self.cfg.pair_window_ns;
        let now = self.newest_log_time;
        let expired = |log_time: u64| now > log_time.saturating_add(window);
        let no_masks = self.mask_topic.is_none() && !self.discovered;
        // Bytes held for pairing, counted once and kept up to date as items leave.
        let mut held: usize = self.pending.iter().map(Self::pending_bytes).sum::<usize>()
            + waiting_bytes(&self.masks)
            + waiting_bytes(&self.rights)
            + waiting_bytes(&self.images);
        while let Some(front) = self.pending.front() {
            // A mask (right image) with the very same stamp cannot be bettered.
            let exact_mask = front
                .mask
                .as_ref()
                .is_some_and(|(ms, _)| *ms == front.stamp);
            let exact_right = front
                .pair
                .as_ref()
                .is_none_or(|q| q.right.as_ref().is_some_and(|(rs, _)| *rs == front.stamp));
            let exact_image = self.image_topic.is_none()
                || front.image.as_ref().is_some_and(|(s, _)| *s == front.stamp);
            let exact = (no_masks || exact_mask) && exact_right && exact_image;
            let full = held > PAIR_BUFFER_BYTES;
            if !(all || exact || expired(front.log_time) || full) {
                break;
            }
            if full && !all && !exact && !expired(front.log_time) && !self.warned_full {
                self.warned_full = true;
                tracing::warn!(
                    "pairing buffer full ({} MiB) before the {} s window passed: frames go on \
                     without waiting longer for their masks",
                    PAIR_BUFFER_BYTES >> 20,
                    window as f64 / 1e9
                );
            }
            let p = self.pending.pop_front().expect("front exists");
            held -= Self::pending_bytes(&p);
            let ev = self.make_frame(p);
            self.out.push_back(ev);
        }
        let stale =
            |log_time: u64, held: usize| all || expired(log_time) || held > PAIR_BUFFER_BYTES;
        forget_stale(&mut self.masks, &mut held, stale);
        forget_stale(&mut self.rights, &mut held, stale);
        forget_stale(&mut self.images, &mut held, stale);
    }

    fn make_frame(&mut self, p: Pending) -> Event {
        let camera = match self.camera_for(&p) {
            Ok(c) => c,
            Err(e) => {
                return Event::Skipped {
                    reason: SkipReason::NoCalibration,
                    error: Error::message(&p.topic, p.stamp, e.to_string()),
                    log_time: p.log_time,
                }
            }
        };
        if let Some((_, m)) = &p.mask {
            if !m.same_size(&p.disparity) {
                return Event::Skipped {
                    reason: SkipReason::MaskSizeMismatch,
                    log_time: p.log_time,
                    error: Error::message(
                        &p.topic,
                        p.stamp,
                        format!(
                            "mask is {}×{}, disparity is {}×{}",
                            m.width, m.height, p.disparity.width, p.disparity.height
                        ),
                    ),
                };
            }
        }
        let images = match p.pair {
            None => self.camera_image_of(p.image, &p.topic, p.stamp, &p.disparity),
            Some(pair) => match self.stereo_images(&p.topic, p.stamp, &p.frame_id, pair) {
                Ok(i) => Some(Box::new(i)),
                Err((reason, error)) => {
                    return Event::Skipped {
                        reason,
                        error,
                        log_time: p.log_time,
                    }
                }
            },
        };
        let index = self.next_index;
        self.next_index += 1;
        Event::Frame(Frame {
            index,
            log_time: p.log_time,
            stamp: p.stamp,
            topic: p.topic,
            frame_id: p.frame_id,
            disparity: p.disparity,
            mask: p.mask.map(|m| m.1),
            mask_expected: self.mask_topic.is_some(),
            camera,
            images,
            confidence: None,
            poses: std::mem::take(&mut self.poses),
            fused: None,
            pose: None,
            context: false,
        })
    }

    /// A disparity frame's left camera image, where it has one of the disparity's size.
    fn camera_image_of(
        &mut self,
        image: Option<(u64, GreyAndColour)>,
        topic: &str,
        stamp: u64,
        disparity: &Disparity,
    ) -> Option<Box<StereoImages>> {
        let (_, (left, colour)) = image?;
        if !left.same_size(disparity) {
            if !self.warned_image_size {
                self.warned_image_size = true;
                tracing::warn!(
                    "{} at stamp {} ns: the camera image on {} is {}×{}, the disparity {}×{}; \
                     the images are not used (ego-motion comes from the log's poses or ICP)",
                    topic,
                    stamp,
                    self.image_topic.as_deref().unwrap_or("the image topic"),
                    left.width,
                    left.height,
                    disparity.width,
                    disparity.height
                );
            }
            return None;
        }
        Some(Box::new(StereoImages {
            left,
            right: None,
            colour,
        }))
    }

    /// A complete, rectified pair of the same size, or why not.
    fn stereo_images(
        &self,
        topic: &str,
        stamp: u64,
        frame_id: &str,
        pair: PendingPair,
    ) -> Result<StereoImages, (SkipReason, Error)> {
        let right_topic = self
            .right_topic
            .as_deref()
            .unwrap_or("the right image topic");
        let Some((_, right)) = pair.right else {
            return Err((
                SkipReason::UnpairedImage,
                Error::message(
                    topic,
                    stamp,
                    format!(
                        "no image on {right_topic} within ±{} ms of this stamp",
                        self.cfg.stamp_tolerance_ns as f64 / 1e6
                    ),
                ),
            ));
        };
        if !right.same_size(&pair.left) {
            return Err((
                SkipReason::ImageSizeMismatch,
                Error::message(
                    topic,
                    stamp,
                    format!(
                        "left image is {}×{}, the right one on {right_topic} is {}×{}",
                        pair.left.width, pair.left.height, right.width, right.height
                    ),
                ),
            ));
        }
        if self.cfg.calib.is_none() && !self.cfg.assume_rectified {
            let (l, r) = self.rig_for(frame_id, topic).unwrap_or((None, None));
            for c in [l, r].into_iter().flatten() {
                if let Some(why) = &c.unrectified {
                    return Err((
                        SkipReason::Unrectified,
                        Error::message(
                            topic,
                            stamp,
                            format!(
                                "the images are not rectified ({} has {why}); depthfill matches \
                                 rectified pairs only: read the image_rect topics, or pass \
                                 --assume-rectified if they are rectified already",
                                c.topic
                            ),
                        ),
                    ));
                }
            }
        }
        Ok(StereoImages {
            left: pair.left,
            right: Some(right),
            colour: pair.colour,
        })
    }
}

/// Gives a mask or right image to the waiting frame it belongs to: the closest in stamp within
/// `tol`, unless what that frame holds already is at least as close; what it held, or the
/// item when no frame takes it, waits in `waiting`. `slot` is the frame's place for such an
/// item, None for frames it is not for.
fn offer<T>(
    pending: &mut VecDeque<Pending>,
    tol: u64,
    waiting: &mut VecDeque<Waiting<T>>,
    item: Waiting<T>,
    slot: impl Fn(&mut Pending) -> Option<&mut Option<(u64, T)>>,
) {
    let best = pending
        .iter_mut()
        .enumerate()
        .filter_map(|(i, p)| {
            let frame = p.stamp;
            let held = slot(p)?.as_ref().map(|h| h.0);
            let d = frame.abs_diff(item.stamp);
            let better = held.is_none_or(|s| s.abs_diff(frame) > d);
            (d <= tol && better).then_some((i, d))
        })
        .min_by_key(|(_, d)| *d)
        .map(|(i, _)| i);
    let log_time = item.log_time;
    let unpaired = match best {
        Some(i) => {
            let s = slot(&mut pending[i]).expect("filtered on the slot");
            s.replace((item.stamp, item.item))
        }
        None => Some((item.stamp, item.item)),
    };
    if let Some((stamp, item)) = unpaired {
        waiting.push_back(Waiting {
            stamp,
            log_time,
            item,
        });
    }
}

/// Bytes an item held for pairing takes.
trait HeldBytes {
    fn held_bytes(&self) -> usize;
}

impl<T> HeldBytes for crate::disparity::Grid<T> {
    fn held_bytes(&self) -> usize {
        self.data.len() * std::mem::size_of::<T>()
    }
}

impl HeldBytes for GreyAndColour {
    fn held_bytes(&self) -> usize {
        self.0.held_bytes() + colour_bytes(&self.1)
    }
}

fn colour_bytes(c: &Option<Vec<[u8; 3]>>) -> usize {
    c.as_ref().map_or(0, |c| c.len() * 3)
}

fn waiting_bytes<T: HeldBytes>(q: &VecDeque<Waiting<T>>) -> usize {
    q.iter().map(|w| w.item.held_bytes()).sum()
}

/// Forgets the oldest waiting items while `stale(log time, bytes held)` says no frame can
/// take them any more, keeping `held` up to date.
fn forget_stale<T: HeldBytes>(
    q: &mut VecDeque<Waiting<T>>,
    held: &mut usize,
    stale: impl Fn(u64, usize) -> bool,
) {
    while let Some(w) = q.front() {
        if !stale(w.log_time, *held) {
            break;
        }
        *held -= w.item.held_bytes();
        q.pop_front();
    }
}

/// A camera image message as grey levels (and colour).
fn camera_image(
    msg: &mcap::Message,
    topic: &str,
    encoding: &str,
    schema: &str,
) -> Result<(u64, String, GreyAndColour), (SkipReason, Error)> {
    let reason = SkipReason::UndecodableImage;
    with_image(msg, topic, encoding, schema, "camera", reason, |img| {
        img.to_grey()
    })
}

/// Decodes an image message of any kind (raw or compressed, ROS 2 or Foxglove) and hands its
/// pixels to `f`; returns the header stamp, frame id and what `f` made of them. Decoding
/// failures carry `reason`; a schema that is no image is [`SkipReason::WrongSchema`].
fn with_image<T>(
    msg: &mcap::Message,
    topic: &str,
    encoding: &str,
    schema: &str,
    role: &str,
    reason: SkipReason,
    f: impl FnOnce(&AnyImage) -> Result<T, String>,
) -> Result<(u64, String, T), (SkipReason, Error)> {
    let fail = |stamp: u64, m: String| (reason, Error::message(topic, stamp, m));
    let fox_stamp =
        |t: Option<foxglove::Timestamp>| t.map_or(msg.log_time, |t| t.nanos_since_epoch());
    match (encoding, schema) {
        ("cdr", ros2::IMAGE_NAME) => {
            let m: ros2::Image = ros2::decode(&msg.data).map_err(|e| fail(msg.log_time, e))?;
            let stamp = m.header.stamp.nanos();
            let v = f(&AnyImage::Raw(ros_image(&m))).map_err(|e| fail(stamp, e))?;
            Ok((stamp, m.header.frame_id, v))
        }
        ("cdr", ros2::COMPRESSED_IMAGE_NAME) => {
            let m: ros2::CompressedImage =
                ros2::decode(&msg.data).map_err(|e| fail(msg.log_time, e))?;
            let stamp = m.header.stamp.nanos();
            let img = decode_compressed(&m.format, m.data).map_err(|e| fail(stamp, e))?;
            let v = f(&AnyImage::Decoded(img)).map_err(|e| fail(stamp, e))?;
            Ok((stamp, m.header.frame_id, v))
        }
        ("protobuf", foxglove::RAW_IMAGE_NAME) => {
            let m = foxglove::RawImage::decode(msg.data.as_ref())
                .map_err(|e| fail(msg.log_time, format!("protobuf: {e}")))?;
            let stamp = fox_stamp(m.timestamp);
            let v = f(&AnyImage::Raw(fox_image(&m))).map_err(|e| fail(stamp, e))?;
            Ok((stamp, m.frame_id, v))
        }
        ("protobuf", foxglove::COMPRESSED_IMAGE_NAME) => {
            let m = foxglove::CompressedImage::decode(msg.data.as_ref())
                .map_err(|e| fail(msg.log_time, format!("protobuf: {e}")))?;
            let stamp = fox_stamp(m.timestamp);
            let img = decode_compressed(&m.format, &m.data).map_err(|e| fail(stamp, e))?;
            let v = f(&AnyImage::Decoded(img)).map_err(|e| fail(stamp, e))?;
            Ok((stamp, m.frame_id, v))
        }
        _ => Err((
            SkipReason::WrongSchema,
            Error::message(
                topic,
                msg.log_time,
                format!(
                    "schema {schema:?} with encoding {encoding:?} is not a {role} image (expected \
                     sensor_msgs/msg/Image or CompressedImage in cdr, foxglove.RawImage or \
                     CompressedImage in protobuf)"
                ),
            ),
        )),
    }
}

/// Applies what a `DisparityImage` says is invalid: values outside
/// [`min_disparity`, `max_disparity`] (when the message gives a range) and pixels outside
/// `valid_window` (when it gives one; zero width or height means the whole image).
fn honour_disparity_limits(d: &mut Disparity, m: &ros2::DisparityImage) {
    let (lo, hi) = (m.min_disparity, m.max_disparity);
    if lo.is_finite() && hi.is_finite() && hi > lo {
        for v in &mut d.data {
            if *v > 0.0 && (*v < lo || *v > hi) {
                *v = 0.0;
            }
        }
    }
    let r = &m.valid_window;
    let (w, h) = (d.width, d.height);
    let (x0, y0) = ((r.x_offset as usize).min(w), (r.y_offset as usize).min(h));
    let (x1, y1) = (
        x0.saturating_add(r.width as usize).min(w),
        y0.saturating_add(r.height as usize).min(h),
    );
    let whole = (x0, y0, x1, y1) == (0, 0, w, h);
    if r.width > 0 && r.height > 0 && !whole && w > 0 {
        for (y, row) in d.data.chunks_exact_mut(w).enumerate() {
            if y < y0 || y >= y1 {
                row.fill(0.0);
            } else {
                row[..x0].fill(0.0);
                row[x1..].fill(0.0);
            }
        }
    }
}

/// Takes from `waiting` the item closest in stamp to `stamp` within `tol`, with its stamp.
fn take_closest<T>(waiting: &mut VecDeque<Waiting<T>>, stamp: u64, tol: u64) -> Option<(u64, T)> {
    let i = closest(waiting.iter().map(|w| w.stamp), stamp, tol)?;
    let w = waiting.remove(i).expect("index from the buffer");
    Some((w.stamp, w.item))
}

/// Index of the stamp closest to `target` within `tol`.
fn closest(stamps: impl Iterator<Item = u64>, target: u64, tol: u64) -> Option<usize> {
    stamps
        .enumerate()
        .map(|(i, s)| (i, s.abs_diff(target)))
        .filter(|(_, d)| *d <= tol)
        .min_by_key(|(_, d)| *d)
        .map(|(i, _)| i)
}

fn ros_image<'a>(m: &'a ros2::Image<'a>) -> RawImageRef<'a> {
    RawImageRef {
        width: m.width,
        height: m.height,
        encoding: &m.encoding,
        big_endian: m.is_bigendian != 0,
        step: m.step,
        data: m.data,
    }
}

fn fox_image(m: &foxglove::RawImage) -> RawImageRef<'_> {
    // Foxglove RawImage has no byte-order field: its data is little-endian.
    RawImageRef {
        width: m.width,
        height: m.height,
        encoding: &m.encoding,
        big_endian: false,
        step: m.step,
        data: &m.data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ch(id: u16, topic: &str, schema: &str) -> ChannelInfo {
        ChannelInfo {
            id,
            topic: topic.into(),
            schema_name: schema.into(),
            message_encoding: "cdr".into(),
            message_count: None,
            latched: false,
        }
    }

    #[test]
    fn topics_are_detected_by_schema_and_name() {
        let chs = [
            ch(1, "/stereo/disparity", ros2::DISPARITY_NAME),
            ch(2, "/stereo/ground_truth/disparity", ros2::IMAGE_NAME),
            ch(3, "/stereo/obstacle_mask", ros2::IMAGE_NAME),
            ch(4, "/stereo/instances", ros2::IMAGE_NAME),
            ch(5, "/stereo/left/camera_info", ros2::CAMERA_INFO_NAME),
        ];
        let a = Assembler::new(AssemblerConfig::default(), Some(&chs)).unwrap();
        assert_eq!(a.disparity_topic.as_deref(), Some("/stereo/disparity"));
        assert_eq!(a.mask_topic.as_deref(), Some("/stereo/obstacle_mask"));
    }

    #[test]
    fn ambiguous_disparity_topics_list_the_candidates() {
        let chs = [
            ch(1, "/a/disparity", ros2::DISPARITY_NAME),
            ch(2, "/b/disparity", ros2::DISPARITY_NAME),
        ];
        let e = Assembler::new(AssemblerConfig::default(), Some(&chs))
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("/a/disparity")
                && e.contains("/b/disparity")
                && e.contains("--disparity-topic"),
            "{e}"
        );
    }

    #[test]
    fn a_flag_naming_a_missing_topic_is_an_error() {
        let chs = [ch(1, "/a/disparity", ros2::DISPARITY_NAME)];
        let mut cfg = AssemblerConfig::default();
        cfg.topics.mask = Some("/nope".into());
        let e = Assembler::new(cfg, Some(&chs)).err().unwrap().to_string();
        assert!(e.contains("/nope is not in the log"), "{e}");
    }

    fn message(id: u16, topic: &str, schema: &str, data: Vec<u8>) -> mcap::Message<'static> {
        mcap::Message {
            channel: crate::fuzz::channel(id, topic, schema, "cdr"),
            sequence: 0,
            log_time: 0,
            publish_time: 0,
            data: std::borrow::Cow::Owned(data),
        }
    }

    fn header(stamp: u64) -> ros2::Header {
        ros2::Header {
            stamp: ros2::Time::from_nanos(stamp),
            frame_id: "cam".into(),
        }
    }

    /// A `width`×1 mask with only pixel `on` set, stamped `stamp`, logged at `log_time`.
    fn mask_image(stamp: u64, log_time: u64, width: usize, on: usize) -> mcap::Message<'static> {
        let mut data = vec![0u8; width];
        data[on] = 255;
        let img = ros2::Image {
            header: header(stamp),
            height: 1,
            width: width as u32,
            encoding: "mono8".into(),
            is_bigendian: 0,
            step: width as u32,
            data: &data,
        };
        let mut m = message(2, "/mask", ros2::IMAGE_NAME, ros2::encode(&img));
        m.log_time = log_time;
        m
    }

    fn mask_msg(stamp: u64, on: usize) -> mcap::Message<'static> {
        mask_image(stamp, 0, 2, on)
    }

    fn disparity_msg(stamp: u64) -> mcap::Message<'static> {
        let data: Vec<u8> = [10f32, 11.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let image = ros2::Image {
            header: header(stamp),
            height: 1,
            width: 2,
            encoding: "32FC1".into(),
            is_bigendian: 0,
            step: 8,
            data: &data,
        };
        let m = ros2::DisparityImage::new(image, 400.0, 0.3, 64.0);
        message(1, "/disparity", ros2::DISPARITY_NAME, ros2::encode(&m))
    }

    #[test]
    fn a_disparity_takes_the_closest_mask_even_when_it_arrives_later() {
        let chs = [
            ch(1, "/disparity", ros2::DISPARITY_NAME),
            ch(2, "/mask", ros2::IMAGE_NAME),
        ];
        let mut a = Assembler::new(AssemblerConfig::default(), Some(&chs)).unwrap();
        // Within the 5 ms tolerance both masks qualify; the one at the same stamp must win.
        a.push(&mask_msg(1_000_000, 0));
        a.push(&disparity_msg(2_000_000));
        a.push(&mask_msg(2_000_000, 1));
        a.finish();
        let frames: Vec<Frame> = std::iter::from_fn(|| a.pop())
            .filter_map(|e| match e {
                Event::Frame(f) => Some(f),
                Event::Skipped { .. } => None,
            })
            .collect();
        assert_eq!(frames.len(), 1);
        assert_eq!(frames[0].mask.as_ref().unwrap().data, vec![0, 255]);
    }

    /// A 16×1 mask with pixel `k` set.
    fn numbered_mask(stamp: u64, log_time: u64, k: usize) -> mcap::Message<'static> {
        mask_image(stamp, log_time, 16, k)
    }

    fn wide_disparity(stamp: u64, log_time: u64) -> mcap::Message<'static> {
        let data: Vec<u8> = [10f32; 16].iter().flat_map(|v| v.to_le_bytes()).collect();
        let image = ros2::Image {
            header: header(stamp),
            height: 1,
            width: 16,
            encoding: "32FC1".into(),
            is_bigendian: 0,
            step: 64,
            data: &data,
        };
        let m = ros2::DisparityImage::new(image, 400.0, 0.3, 15.0);
        let mut m = message(1, "/disparity", ros2::DISPARITY_NAME, ros2::encode(&m));
        m.log_time = log_time;
        m
    }

    /// (frame stamp, number of the mask it took) for every frame, by stamp.
    fn pairs(msgs: &[mcap::Message<'static>]) -> Vec<(u64, Option<usize>)> {
        let chs = [
            ch(1, "/disparity", ros2::DISPARITY_NAME),
            ch(2, "/mask", ros2::IMAGE_NAME),
        ];
        let mut a = Assembler::new(AssemblerConfig::default(), Some(&chs)).unwrap();
        let mut out = Vec::new();
        let mut take = |a: &mut Assembler| {
            while let Some(ev) = a.pop() {
                if let Event::Frame(f) = ev {
                    let k = f
                        .mask
                        .as_ref()
                        .and_then(|m| m.data.iter().position(|&v| v != 0));
                    out.push((f.stamp, k));
                }
            }
        };
        for m in msgs {
            a.push(m);
            take(&mut a);
        }
        a.finish();
        take(&mut a);
        out.sort();
        out
    }

    #[test]
    fn any_reordering_of_messages_within_the_pair_window_gives_the_same_pairs() {
        use rand::{Rng, SeedableRng};
        // 16 frames at 10 Hz; mask k is stamped within ±4 ms of frame k (the tolerance is
        // 5 ms) and logged 0–300 ms after it.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let t0 = 1_000_000_000_000u64;
        let mut msgs = Vec::new();
        for k in 0..16u64 {
            let stamp = t0 + k * 100_000_000;
            msgs.push(wide_disparity(stamp, stamp));
            let jitter = rng.random_range(0..=8_000_000u64);
            let delay = rng.random_range(0..300_000_000u64);
            msgs.push(numbered_mask(
                stamp + jitter - 4_000_000,
                stamp + delay,
                k as usize,
            ));
        }
        let expected: Vec<(u64, Option<usize>)> = (0..16u64)
            .map(|k| (t0 + k * 100_000_000, Some(k as usize)))
            .collect();
        msgs.sort_by_key(|m| m.log_time);
        assert_eq!(pairs(&msgs), expected);
        for _ in 0..200 {
            // Each message moves by up to 1.5 s of log time (the window is 2 s).
            let mut shuffled: Vec<(u64, mcap::Message<'static>)> = msgs
                .iter()
                .map(|m| {
                    (
                        m.log_time + rng.random_range(0..1_500_000_000u64),
                        m.clone(),
                    )
                })
                .collect();
            shuffled.sort_by_key(|(k, _)| *k);
            let order: Vec<mcap::Message<'static>> = shuffled.into_iter().map(|(_, m)| m).collect();
            assert_eq!(pairs(&order), expected);
        }
    }

    #[test]
    fn disparity_outside_the_messages_range_or_valid_window_is_no_measurement() {
        let data: Vec<u8> = [2f32, 9.0, 30.0, 12.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let image = ros2::Image {
            header: header(1_000),
            height: 1,
            width: 4,
            encoding: "32FC1".into(),
            is_bigendian: 0,
            step: 16,
            data: &data,
        };
        let mut m = ros2::DisparityImage::new(image, 400.0, 0.3, 20.0);
        m.min_disparity = 5.0;
        m.valid_window = ros2::RegionOfInterest {
            x_offset: 0,
            y_offset: 0,
            width: 3,
            height: 1,
            do_rectify: false,
        };
        let mut d = Disparity::from_vec(4, 1, vec![2.0, 9.0, 30.0, 12.0]).unwrap();
        honour_disparity_limits(&mut d, &m);
        // 2 < min 5, 30 > max 20, and x = 3 lies outside the 3-pixel window.
        assert_eq!(d.data, vec![0.0, 9.0, 0.0, 0.0]);
    }

    fn camera(topic: &str, frame_id: &str, fx: f64, baseline: f64, right: bool) -> CameraRecord {
        let tx = if right { -fx * baseline } else { 0.0 };
        CameraRecord {
            topic: topic.into(),
            frame_id: frame_id.into(),
            p: [fx, 0.0, 8.0, tx, 0.0, fx, 4.0, 0.0, 0.0, 0.0, 1.0, 0.0],
            width: 16,
            height: 8,
            unrectified: None,
        }
    }

    fn pending(topic: &str, frame_id: &str) -> Pending {
        Pending {
            log_time: 0,
            stamp: 0,
            topic: topic.into(),
            frame_id: frame_id.into(),
            disparity: Disparity::new(16, 8),
            f_t: None,
            mask: None,
            pair: None,
            image: None,
        }
    }

    #[test]
    fn a_disparity_logs_camera_images_come_with_their_frames_and_an_unreadable_one_skips_nothing() {
        let chs = [
            ch(1, "/disparity", ros2::DISPARITY_NAME),
            ch(2, "/mask", ros2::IMAGE_NAME),
            ch(3, "/stereo/left/image_rect", ros2::IMAGE_NAME),
        ];
        let image = |stamp: u64, encoding: &str| {
            let data = [40u8, 200];
            let img = ros2::Image {
                header: header(stamp),
                height: 1,
                width: 2,
                encoding: encoding.into(),
                is_bigendian: 0,
                step: 2,
                data: &data,
            };
            message(
                3,
                "/stereo/left/image_rect",
                ros2::IMAGE_NAME,
                ros2::encode(&img),
            )
        };
        let mut a = Assembler::new(AssemblerConfig::default(), Some(&chs)).unwrap();
        for (stamp, encoding) in [(1_000_000, "mono8"), (2_000_000, "yuv422")] {
            a.push(&image(stamp, encoding));
            a.push(&disparity_msg(stamp));
            a.push(&mask_msg(stamp, 0));
        }
        a.finish();
        let events: Vec<Event> = std::iter::from_fn(|| a.pop()).collect();
        let frames: Vec<&Frame> = events
            .iter()
            .filter_map(|e| match e {
                Event::Frame(f) => Some(f),
                Event::Skipped { .. } => None,
            })
            .collect();
        assert_eq!(frames.len(), 2, "{events:?}");
        assert_eq!(events.len(), 2, "nothing skipped: {events:?}");
        let im = frames[0].images.as_ref().expect("the mono8 image");
        assert_eq!(im.left.data, vec![40 * 257, 200 * 257]);
        assert!(im.right.is_none());
        assert!(frames[1].images.is_none(), "the yuv422 image is not read");
    }

    #[test]
    fn a_disparity_log_takes_its_one_rectified_left_image_topic_the_colour_one_of_two() {
        let image_topic = |topics: &[&str]| {
            let mut chs = vec![ch(1, "/stereo/disparity", ros2::DISPARITY_NAME)];
            for (k, t) in topics.iter().enumerate() {
                chs.push(ch(2 + k as u16, t, ros2::IMAGE_NAME));
            }
            Assembler::new(AssemblerConfig::default(), Some(&chs))
                .unwrap()
                .image_topic
        };
        assert_eq!(
            image_topic(&["/stereo/left/image_rect", "/stereo/left/image_raw"]).as_deref(),
            Some("/stereo/left/image_rect")
        );
        assert_eq!(
            image_topic(&["/stereo/left/image_rect", "/stereo/left/image_rect_color"]).as_deref(),
            Some("/stereo/left/image_rect_color")
        );
        // Two rigs: no guess (--image-topic chooses).
        assert_eq!(
            image_topic(&["/front/left/image_rect", "/rear/left/image_rect"]),
            None
        );
        assert_eq!(image_topic(&["/stereo/left/image_raw"]), None);
    }

    #[test]
    fn an_image_log_with_mono_and_colour_rectified_topics_matches_the_colour_pair() {
        let topics = [
            "/stereo/left/image_rect",
            "/stereo/left/image_rect_color",
            "/stereo/right/image_rect",
            "/stereo/right/image_rect_color",
        ];
        let chs: Vec<ChannelInfo> = topics
            .iter()
            .enumerate()
            .map(|(k, t)| ch(1 + k as u16, t, ros2::IMAGE_NAME))
            .collect();
        let a = Assembler::new(AssemblerConfig::default(), Some(&chs)).unwrap();
        assert_eq!(
            a.left_topic.as_deref(),
            Some("/stereo/left/image_rect_color")
        );
        assert_eq!(
            a.right_topic.as_deref(),
            Some("/stereo/right/image_rect_color")
        );
        // Two colour topics of one side stay a choice for the user.
        let mut two = chs.clone();
        two.push(ch(9, "/stereo/left/image_rect_colour", ros2::IMAGE_NAME));
        let e = Assembler::new(AssemblerConfig::default(), Some(&two))
            .err()
            .expect("ambiguous");
        assert!(e.to_string().contains("--left-topic"), "{e}");
    }

    #[test]
    fn a_disparity_frame_keeps_its_camera_image_only_where_the_sizes_agree() {
        let mut a = Assembler::new(AssemblerConfig::default(), None).unwrap();
        let with_image = |w: usize, h: usize| {
            let mut p = pending("/disparity", "cam");
            p.f_t = Some((500.0, 0.1));
            p.image = Some((0, (Grey::new(w, h), None)));
            p
        };
        let Event::Frame(f) = a.make_frame(with_image(16, 8)) else {
            panic!("a frame");
        };
        let im = f
            .images
            .expect("the image of the disparity's size comes along");
        assert!(im.right.is_none(), "nothing to match in a disparity log");
        // Another size cannot be the disparity's view: the frame goes on without it.
        let Event::Frame(f) = a.make_frame(with_image(8, 8)) else {
            panic!("the frame is kept");
        };
        assert!(f.images.is_none());
    }

    #[test]
    fn with_two_rigs_a_frame_takes_its_own_rig_by_frame_id_or_namespace_and_an_open_choice_is_an_error(
    ) {
        let mut a = Assembler::new(AssemblerConfig::default(), None).unwrap();
        a.cameras = vec![
            camera("/rig1/left/camera_info", "rig1_left", 500.0, 0.25, false),
            camera("/rig1/right/camera_info", "rig1_right", 500.0, 0.25, true),
            camera("/rig2/left/camera_info", "rig2_left", 800.0, 0.12, false),
            camera("/rig2/right/camera_info", "rig2_right", 800.0, 0.12, true),
        ];
        // By frame_id, whatever the topic.
        let cam = a.camera_for(&pending("/disparity", "rig2_left")).unwrap();
        assert_eq!((cam.fx, cam.baseline), (800.0, 0.12));
        // By namespace when the frame_id names no camera.
        let cam = a
            .camera_for(&pending("/rig1/stereo/disparity", ""))
            .unwrap();
        assert_eq!((cam.fx, cam.baseline), (500.0, 0.25));
        // Neither: the candidates are listed.
        let e = a
            .camera_for(&pending("/disparity", "other"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/rig1/left/camera_info") && e.contains("/rig2/left/camera_info"),
            "{e}"
        );
    }

    #[test]
    fn closest_respects_the_tolerance() {
        assert_eq!(closest([100u64, 205, 300].into_iter(), 200, 10), Some(1));
        assert_eq!(closest([100u64, 300].into_iter(), 200, 10), None);
    }
}
