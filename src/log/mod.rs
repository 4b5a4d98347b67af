//! Reading driving logs: MCAP streaming, message decoding (ROS 2 CDR, Foxglove protobuf),
//! and frame assembly (disparity + mask + calibration paired by stamp).

pub mod assemble;
pub mod foxglove;
pub mod image;
pub mod reader;
pub mod ros2;
pub mod writer;

pub use assemble::{Assembler, AssemblerConfig, TopicFlags};
pub use reader::LogReader;
pub use writer::{ChunkCompression, Ros2Writer};
