//! Output MCAP: densified `sensor_msgs/msg/PointCloud2` (x, y, z float32 + `filled` uint8),
//! the inpainted `stereo_msgs/msg/DisparityImage` and the left `CameraInfo`, on the input's
//! stamps, zstd-compressed chunks.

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
}

/// Point layout: x, y, z float32 at 0, 4, 8; filled uint8 at 12; 16 bytes per point.
pub const POINT_STEP: usize = 16;

impl McapSink {
    /// Topics are `<prefix>/points`, `<prefix>/disparity`, `<prefix>/camera_info`.
    pub fn create(path: &Path, prefix: &str, compression: ChunkCompression) -> Result<Self> {
        let mut writer = Ros2Writer::create_with(
            path,
            concat!("depthfill ", env!("CARGO_PKG_VERSION")),
            compression,
        )?;
        let points = writer.channel(ros2::POINTCLOUD2_NAME, &format!("{prefix}/points"))?;
        let disparity = writer.channel(ros2::DISPARITY_NAME, &format!("{prefix}/disparity"))?;
        let camera_info =
            writer.channel(ros2::CAMERA_INFO_NAME, &format!("{prefix}/camera_info"))?;
        Ok(McapSink {
            writer,
            points,
            disparity,
            camera_info,
        })
    }
}

pub fn point_cloud_bytes(p: &Processed) -> Vec<u8> {
    let mut data = vec![0u8; p.cloud.len() * POINT_STEP];
    for (k, (pt, fl)) in p.cloud.points.iter().zip(&p.cloud.filled).enumerate() {
        let o = k * POINT_STEP;
        data[o..o + 4].copy_from_slice(&pt[0].to_le_bytes());
        data[o + 4..o + 8].copy_from_slice(&pt[1].to_le_bytes());
        data[o + 8..o + 12].copy_from_slice(&pt[2].to_le_bytes());
        data[o + 12] = *fl;
    }
    data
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
        let data = point_cloud_bytes(p);
        let cloud = ros2::PointCloud2 {
            header: header.clone(),
            height: 1,
            width: p.cloud.len() as u32,
            fields: vec![
                field("x", 0, ros2::POINT_FIELD_FLOAT32),
                field("y", 4, ros2::POINT_FIELD_FLOAT32),
                field("z", 8, ros2::POINT_FIELD_FLOAT32),
                field("filled", 12, ros2::POINT_FIELD_UINT8),
            ],
            is_bigendian: false,
            point_step: POINT_STEP as u32,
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
        let info = ros2::camera_info_for(&f.camera, d.width, d.height, header, false);
        self.writer
            .write(self.camera_info, f.log_time, &ros2::encode(&info))
    }

    fn finish(&mut self) -> Result<()> {
        self.writer.finish()
    }
}
