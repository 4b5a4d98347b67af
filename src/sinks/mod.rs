//! Outputs of a run: Rerun recording, MCAP log, PLY files. Each sink takes processed frames
//! in order and must leave a valid file behind after `finish`.

pub mod mcap;
pub mod ply;
pub mod rerun;

use crate::error::Result;
use crate::frame::FilledFrame;
use crate::geometry::{Cloud, Mesh, MeshStats};

/// A frame through every stage.
pub struct Processed {
    pub filled: FilledFrame,
    pub cloud: Cloud,
    pub mesh: Option<Mesh>,
    pub mesh_stats: Option<MeshStats>,
}

pub trait Sink {
    fn write(&mut self, p: &Processed) -> Result<()>;
    /// Writes summaries/footers and flushes; the output is complete after this.
    fn finish(&mut self) -> Result<()>;
}
