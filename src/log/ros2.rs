//! ROS 2 messages in CDR (the `cdr` message encoding of ROS 2 MCAP logs) and their `ros2msg`
//! schema texts, for reading and for writing output logs that standard tools can decode.

use byteorder::{BigEndian, LittleEndian};
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn from_nanos(ns: u64) -> Self {
        Time {
            sec: (ns / 1_000_000_000) as i32,
            nanosec: (ns % 1_000_000_000) as u32,
        }
    }
    /// Nanoseconds since the epoch; stamps before 1970 clamp to 0.
    pub fn nanos(&self) -> u64 {
        (self.sec.max(0) as u64) * 1_000_000_000 + self.nanosec as u64
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/msg/Image`, borrowing its pixel data from the message buffer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Image<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(borrow, with = "serde_bytes")]
    pub data: &'a [u8],
}

/// `sensor_msgs/msg/CompressedImage`, borrowing its payload.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage<'a> {
    pub header: Header,
    pub format: String,
    #[serde(borrow, with = "serde_bytes")]
    pub data: &'a [u8],
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `stereo_msgs/msg/DisparityImage`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DisparityImage<'a> {
    pub header: Header,
    #[serde(borrow)]
    pub image: Image<'a>,
    pub f: f32,
    pub t: f32,
    pub valid_window: RegionOfInterest,
    pub min_disparity: f32,
    pub max_disparity: f32,
    pub delta_d: f32,
}

impl<'a> DisparityImage<'a> {
    /// A disparity image with focal length `f` (px) and baseline `t` (m), its header's copy
    /// of the image's, the whole image valid and a 0–`max_disparity` search range in 1/16 px.
    pub fn new(image: Image<'a>, f: f32, t: f32, max_disparity: f32) -> Self {
        DisparityImage {
            header: image.header.clone(),
            valid_window: RegionOfInterest {
                width: image.width,
                height: image.height,
                ..RegionOfInterest::default()
            },
            image,
            f,
            t,
            min_disparity: 0.0,
            max_disparity,
            delta_d: 1.0 / 16.0,
        }
    }
}

/// `sensor_msgs/msg/CameraInfo`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

pub const POINT_FIELD_UINT8: u8 = 2;
pub const POINT_FIELD_FLOAT32: u8 = 7;

/// `sensor_msgs/msg/PointCloud2`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointCloud2<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    #[serde(borrow, with = "serde_bytes")]
    pub data: &'a [u8],
    pub is_dense: bool,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// `geometry_msgs/msg/Transform`; `geometry_msgs/msg/Pose` has the same layout (a point and
/// a quaternion), so both decode as this.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/msg/TransformStamped`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `tf2_msgs/msg/TFMessage`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Transform,
}

/// The leading fields of `nav_msgs/msg/Odometry`: header, child frame and the pose. The
/// covariances and the twist that follow are not read (CDR is read front to back, so a
/// prefix decodes on its own).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OdometryPose {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: Transform,
}

/// Decodes a CDR payload (4-byte encapsulation header, then the body), either byte order.
pub fn decode<'a, T: Deserialize<'a>>(data: &'a [u8]) -> Result<T, String> {
    if data.len() < 4 {
        return Err(format!(
            "CDR payload of {} bytes has no encapsulation header",
            data.len()
        ));
    }
    let body = &data[4..];
    let r = match data[1] {
        0 => cdr_encoding::from_bytes::<T, BigEndian>(body),
        1 => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        k => return Err(format!("unsupported CDR encapsulation kind {k:#04x}")),
    };
    r.map(|(v, _)| v).map_err(|e| format!("CDR: {e}"))
}

/// Encodes as little-endian CDR with its encapsulation header.
pub fn encode<T: Serialize>(v: &T) -> Vec<u8> {
    encode_with_capacity(v, 256)
}

/// [`encode`] into a buffer sized for `capacity` bytes of message: for image and point-cloud
/// messages, which would otherwise be copied as the buffer grows.
pub fn encode_with_capacity<T: Serialize>(v: &T, capacity: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + capacity);
    out.extend([0u8, 1, 0, 0]);
    // CDR aligns relative to the start of its own output, which follows the 4-byte header.
    cdr_encoding::to_writer::<T, LittleEndian, _>(&mut out, v).expect("CDR encoding of plain data");
    out
}

const SEP: &str =
    "================================================================================\n";

const HEADER_DEPS: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
const TIME_DEF: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
const ROI_DEF: &str = "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\n\
                       uint32 height\nuint32 width\nbool do_rectify\n";
const IMAGE_BODY: &str = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n\
                          uint8 is_bigendian\nuint32 step\nuint8[] data\n";

pub const IMAGE_NAME: &str = "sensor_msgs/msg/Image";
pub const COMPRESSED_IMAGE_NAME: &str = "sensor_msgs/msg/CompressedImage";
pub const DISPARITY_NAME: &str = "stereo_msgs/msg/DisparityImage";
pub const CAMERA_INFO_NAME: &str = "sensor_msgs/msg/CameraInfo";
pub const POINTCLOUD2_NAME: &str = "sensor_msgs/msg/PointCloud2";
pub const TF_NAME: &str = "tf2_msgs/msg/TFMessage";
pub const ODOMETRY_NAME: &str = "nav_msgs/msg/Odometry";
pub const POSE_STAMPED_NAME: &str = "geometry_msgs/msg/PoseStamped";

pub fn image_schema() -> String {
    format!("{IMAGE_BODY}{SEP}{HEADER_DEPS}{SEP}{TIME_DEF}")
}

pub fn disparity_schema() -> String {
    format!(
        "std_msgs/Header header\nsensor_msgs/Image image\nfloat32 f\nfloat32 t\n\
         sensor_msgs/RegionOfInterest valid_window\nfloat32 min_disparity\nfloat32 max_disparity\n\
         float32 delta_d\n{SEP}{HEADER_DEPS}{SEP}{TIME_DEF}{SEP}MSG: sensor_msgs/Image\n\
         {IMAGE_BODY}{SEP}{ROI_DEF}"
    )
}

pub fn camera_info_schema() -> String {
    format!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n\
         float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n\
         sensor_msgs/RegionOfInterest roi\n{SEP}{HEADER_DEPS}{SEP}{TIME_DEF}{SEP}{ROI_DEF}"
    )
}

pub fn pointcloud2_schema() -> String {
    format!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\n\
         bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n\
         {SEP}{HEADER_DEPS}{SEP}{TIME_DEF}{SEP}MSG: sensor_msgs/PointField\n\
         uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\n\
         uint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n"
    )
}

pub fn tf_schema() -> String {
    format!(
        "geometry_msgs/TransformStamped[] transforms\n{SEP}MSG: geometry_msgs/TransformStamped\n\
         std_msgs/Header header\nstring child_frame_id\nTransform transform\n{SEP}{HEADER_DEPS}\
         {SEP}{TIME_DEF}{SEP}MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation\n\
         {SEP}MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n{SEP}\
         MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
    )
}

/// The `ros2msg` schema text of a message type this crate writes.
pub fn schema_text(name: &str) -> Option<String> {
    Some(match name {
        IMAGE_NAME => image_schema(),
        DISPARITY_NAME => disparity_schema(),
        CAMERA_INFO_NAME => camera_info_schema(),
        POINTCLOUD2_NAME => pointcloud2_schema(),
        TF_NAME => tf_schema(),
        _ => return None,
    })
}

/// Little-endian bytes of `32FC1` pixels, as `Image::data` carries them.
pub fn f32_le_bytes(v: &[f32]) -> Vec<u8> {
    let mut bytes = vec![0u8; v.len() * 4];
    for (b, x) in bytes.chunks_exact_mut(4).zip(v) {
        b.copy_from_slice(&x.to_le_bytes());
    }
    bytes
}

/// The `stereo_msgs/msg/DisparityImage` this crate writes for `d`, whose `32FC1` bytes
/// ([`f32_le_bytes`]) are `data`: the whole image valid, the disparity range its valid
/// values span, 1/256 px steps, and `cam`'s focal length and baseline.
pub fn disparity_message<'a>(
    header: Header,
    d: &crate::Disparity,
    data: &'a [u8],
    cam: &crate::StereoCamera,
) -> DisparityImage<'a> {
    let (width, height) = (d.width as u32, d.height as u32);
    let (lo, hi) = d.valid_range().unwrap_or((0.0, 0.0));
    DisparityImage {
        header: header.clone(),
        image: Image {
            header,
            height,
            width,
            encoding: "32FC1".into(),
            is_bigendian: 0,
            step: width * 4,
            data,
        },
        f: cam.fx as f32,
        t: cam.baseline as f32,
        valid_window: RegionOfInterest {
            x_offset: 0,
            y_offset: 0,
            height,
            width,
            do_rectify: false,
        },
        min_disparity: lo,
        max_disparity: hi,
        delta_d: 1.0 / 256.0,
    }
}

/// Camera info for a rectified stereo camera: the left (`right = false`) or right camera.
pub fn camera_info_for(
    cam: &crate::StereoCamera,
    width: usize,
    height: usize,
    header: Header,
    right: bool,
) -> CameraInfo {
    // The message stores them row-major; nalgebra is column-major, so transpose first.
    let k = cam.intrinsics(right).transpose();
    let p = cam.projection(right).transpose();
    CameraInfo {
        header,
        height: height as u32,
        width: width as u32,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: k.as_slice().try_into().expect("3×3"),
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: p.as_slice().try_into().expect("3×4"),
        binning_x: 0,
        binning_y: 0,
        roi: RegionOfInterest::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_round_trips_through_cdr() {
        let data = [1u8, 2, 3, 4, 5, 6];
        let img = Image {
            header: Header {
                stamp: Time {
                    sec: 12,
                    nanosec: 34,
                },
                frame_id: "cam".into(),
            },
            height: 2,
            width: 3,
            encoding: "mono8".into(),
            is_bigendian: 0,
            step: 3,
            data: &data,
        };
        let bytes = encode(&img);
        let back: Image = decode(&bytes).unwrap();
        assert_eq!(back, img);
    }

    #[test]
    fn truncated_cdr_is_an_error_not_a_panic() {
        let info = camera_info_for(
            &crate::StereoCamera::cityscapes_like(64, 32),
            64,
            32,
            Header::default(),
            true,
        );
        let bytes = encode(&info);
        for cut in [0, 3, 4, 10, bytes.len() / 2, bytes.len() - 1] {
            assert!(decode::<CameraInfo>(&bytes[..cut]).is_err(), "cut at {cut}");
        }
        assert_eq!(decode::<CameraInfo>(&bytes).unwrap(), info);
    }
}
