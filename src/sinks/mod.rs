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
    /// The colour of each point, for frames matched from camera images (see
    /// [`point_colours`]); computed once for every sink.
    pub colours: Option<Vec<[u8; 3]>>,
    /// Where each pixel's value came from (see [`provenance`]); computed once for every sink.
    pub provenance: Vec<u8>,
}

pub trait Sink {
    fn write(&mut self, p: &Processed) -> Result<()>;
    /// Writes summaries/footers and flushes; the output is complete after this.
    fn finish(&mut self) -> Result<()>;
}

/// The colour of each point: from the left camera image, for frames matched from images.
pub fn point_colours(filled: &FilledFrame, cloud: &Cloud) -> Option<Vec<[u8; 3]>> {
    let im = filled.frame.images.as_ref()?;
    let at = |i: usize| match &im.colour {
        Some(c) => c[i],
        None => [(im.left.data[i] >> 8) as u8; 3],
    };
    Some(cloud.pixels.iter().map(|&i| at(i as usize)).collect())
}

/// The provenance image of a filled frame (`frame::source` codes; `NONE` where the output
/// has no value).
pub fn provenance(f: &FilledFrame) -> Vec<u8> {
    use crate::frame::source;
    f.filled
        .data
        .iter()
        .zip(&f.filled_px.data)
        .zip(&f.fused_px.data)
        .map(|((&d, &filled), &fused)| {
            if d <= 0.0 {
                source::NONE
            } else if fused != 0 {
                source::FUSED
            } else if filled != 0 {
                source::GENERATED
            } else {
                source::MEASURED
            }
        })
        .collect()
}
