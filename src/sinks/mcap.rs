//! Output MCAP: densified `sensor_msgs/msg/PointCloud2` (x, y, z float32, `filled` and
//! `source` uint8, and `rgb` when the frame came from camera images), the inpainted
//! `stereo_msgs/msg/DisparityImage` with its provenance image, the left `CameraInfo`, the
//! camera poses used for fusion on `/tf` and, for matched frames, the matcher's confidence,
//! on the input's stamps, zstd-compressed chunks.

use std::path::Path;

use super::{Processed, Sink};
use crate::error::Result;
use crate::log::ros2::{self, Header, Time};
use crate::log::{ChunkCompression, Ros2Writer};

pub struct McapSink {
    writer: Ros2Writer,
    points: u16,
    disparity: u16,
    camera_info: u16,
    prefix: String,
    /// `<prefix>/confidence`, made when the first matched frame comes (so logs with
    /// disparity get the same output as ever).
    confidence: Option<u16>,
    provenance: u16,
    /// `/tf`, made when the first frame with a pose comes.
    tf: Option<u16>,
}

/// Point layout: x, y, z float32 at 0, 4, 8; filled uint8 at 12 (1 = not measured in this
/// frame); source uint8 at 13 (`frame::source`: 0 measured, 1 from other frames, 2
/// generated); 16 bytes per point.
pub const POINT_STEP: usize = 16;
/// With colour: `rgb` at 16, a float32 whose bits are 0x00RRGGBB (the PCL / RViz packing).
pub const POINT_STEP_RGB: usize = 20;

impl McapSink {
    /// Topics are `<prefix>/points`, `<prefix>/disparity`, `<prefix>/provenance`,
    /// `<prefix>/camera_info`, and `/tf`.
    pub fn create(path: &Path, prefix: &str, compression: ChunkCompression) -> Result<Self> {
        let mut writer = Ros2Writer::create_with(
            path,
            concat!("depthfill ", env!("CARGO_PKG_VERSION")),
            compression,
        )?;
        let points = writer.channel(ros2::POINTCLOUD2_NAME, &format!("{prefix}/points"))?;
        let disparity = writer.channel(ros2::DISPARITY_NAME, &format!("{prefix}/disparity"))?;
        let provenance = writer.channel(ros2::IMAGE_NAME, &format!("{prefix}/provenance"))?;
        let camera_info =
            writer.channel(ros2::CAMERA_INFO_NAME, &format!("{prefix}/camera_info"))?;
        Ok(McapSink {
            writer,
            points,
            disparity,
            camera_info,
            prefix: prefix.to_string(),
            confidence: None,
            provenance,
            tf: None,
        })
    }
}

pub fn point_cloud_bytes(p: &Processed) -> Vec<u8> {
    let colours = p.colours.as_deref();
    let step = if colours.is_some() {
        POINT_STEP_RGB
    } else {
        POINT_STEP
    };
    let mut data = vec![0u8; p.cloud.len() * step];
    for (k, (pt, fl)) in p.cloud.points.iter().zip(&p.cloud.filled).enumerate() {
        let o = k * step;
        data[o + 13] = p.cloud.source[k];
        data[o..o + 4].copy_from_slice(&pt[0].to_le_bytes());
        data[o + 4..o + 8].copy_from_slice(&pt[1].to_le_bytes());
        data[o + 8..o + 12].copy_from_slice(&pt[2].to_le_bytes());
        data[o + 12] = *fl;
        if let Some(c) = colours {
            let [r, g, b] = c[k];
            let packed = (r as u32) << 16 | (g as u32) << 8 | b as u32;
            data[o + 16..o + 20].copy_from_slice(&packed.to_le_bytes());
        }
    }
    data
}

/// An encoded `sensor_msgs/msg/Image` of `bytes_per_px`-byte pixels.
fn image(
    header: &Header,
    width: usize,
    height: usize,
    encoding: &str,
    bytes_per_px: usize,
    data: &[u8],
) -> Vec<u8> {
    let img = ros2::Image {
        header: header.clone(),
        height: height as u32,
        width: width as u32,
        encoding: encoding.into(),
        is_bigendian: 0,
        step: (width * bytes_per_px) as u32,
        data,
    };
    ros2::encode_with_capacity(&img, data.len() + 128)
}

impl Sink for McapSink {
    fn write(&mut self, p: &Processed) -> Result<()> {
        let f = &p.filled.frame;
        let header = Header {
            stamp: Time::from_nanos(f.stamp),
            frame_id: f.frame_id.clone(),
        };
        let field = |name: &str, offset: u32, datatype: u8| ros2::PointField {
            name: name.into(),
            offset,
            datatype,
            count: 1,
        };
        let colours = p.colours.as_deref();
        let data = point_cloud_bytes(p);
        let mut fields = vec![
            field("x", 0, ros2::POINT_FIELD_FLOAT32),
            field("y", 4, ros2::POINT_FIELD_FLOAT32),
            field("z", 8, ros2::POINT_FIELD_FLOAT32),
            field("filled", 12, ros2::POINT_FIELD_UINT8),
            field("source", 13, ros2::POINT_FIELD_UINT8),
        ];
        if colours.is_some() {
            fields.push(field("rgb", 16, ros2::POINT_FIELD_FLOAT32));
        }
        let step = if colours.is_some() {
            POINT_STEP_RGB
        } else {
            POINT_STEP
        };
        let cloud = ros2::PointCloud2 {
            header: header.clone(),
            height: 1,
            width: p.cloud.len() as u32,
            fields,
            is_bigendian: false,
            point_step: step as u32,
            row_step: data.len() as u32,
            data: &data,
            is_dense: true,
        };
        let msg = ros2::encode_with_capacity(&cloud, data.len() + 256);
        self.writer.write(self.points, f.log_time, &msg)?;

        let d = &p.filled.filled;
        let bytes = ros2::f32_le_bytes(&d.data);
        let disp = ros2::disparity_message(header.clone(), d, &bytes, &f.camera);
        let msg = ros2::encode_with_capacity(&disp, bytes.len() + 256);
        self.writer.write(self.disparity, f.log_time, &msg)?;
        let msg = image(&header, d.width, d.height, "mono8", 1, &p.provenance);
        self.writer.write(self.provenance, f.log_time, &msg)?;
        if let Some(pose) = &f.pose {
            let ch = match self.tf {
                Some(ch) => ch,
                None => *self.tf.insert(self.writer.channel(ros2::TF_NAME, "/tf")?),
            };
            let tf = ros2::TfMessage {
                transforms: vec![ros2::TransformStamped {
                    header: Header {
                        stamp: header.stamp,
                        frame_id: pose.root.clone(),
                    },
                    child_frame_id: f.frame_id.clone(),
                    transform: crate::pose::transform_of(&pose.transform),
                }],
            };
            self.writer.write(ch, f.log_time, &ros2::encode(&tf))?;
        }
        if let Some(c) = &f.confidence {
            let ch = match self.confidence {
                Some(ch) => ch,
                None => {
                    let topic = format!("{}/confidence", self.prefix);
                    let ch = self.writer.channel(ros2::IMAGE_NAME, &topic)?;
                    *self.confidence.insert(ch)
                }
            };
            let bytes = ros2::f32_le_bytes(&c.data);
            let msg = image(&header, c.width, c.height, "32FC1", 4, &bytes);
            self.writer.write(ch, f.log_time, &msg)?;
        }
        let info = ros2::camera_info_for(&f.camera, d.width, d.height, header, false);
        self.writer
            .write(self.camera_info, f.log_time, &ros2::encode(&info))
    }

    fn finish(&mut self) -> Result<()> {
        self.writer.finish()
    }
}
