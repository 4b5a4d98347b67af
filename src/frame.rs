//! The values that flow between pipeline stages (DESIGN §1): `Frame` → `FilledFrame` →
//! geometry (`Cloud`, `Mesh`).

use crate::calib::StereoCamera;
use crate::disparity::{Disparity, Grid, Mask};
use crate::stereo::Grey;

/// A rectified camera pair, for logs that carry images rather than disparity: the matching
/// stage turns it into the frame's disparity.
#[derive(Clone, Debug)]
pub struct StereoImages {
    pub left: Grey,
    pub right: Grey,
    /// The left image's colour (RGB per pixel, row-major); None for grey images.
    pub colour: Option<Vec<[u8; 3]>>,
}

/// One disparity image with its obstacle mask and calibration, as read from a log.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Position in the run, from 0.
    pub index: u64,
    /// MCAP log time of the disparity message, ns.
    pub log_time: u64,
    /// Header stamp of the disparity message, ns.
    pub stamp: u64,
    pub topic: String,
    pub frame_id: String,
    pub disparity: Disparity,
    /// Obstacle pixels to reconstruct; None when no mask matched this frame.
    pub mask: Option<Mask>,
    /// Whether the log has a mask topic, so that a frame without a mask is one whose mask
    /// went missing (counted and reported), not one of a log without segmentation.
    pub mask_expected: bool,
    pub camera: StereoCamera,
    /// The image pair the disparity is (or is to be) matched from (boxed: most frames of
    /// disparity logs have none, and frames move between stages by value).
    pub images: Option<Box<StereoImages>>,
    /// The matcher's confidence per pixel (0–1), once matched.
    pub confidence: Option<Box<Grid<f32>>>,
}

/// A frame after inpainting.
#[derive(Clone, Debug)]
pub struct FilledFrame {
    pub frame: Frame,
    /// Disparity with the hole pixels replaced by estimates.
    pub filled: Disparity,
    /// Pixels whose value came from the inpainter (non-zero).
    pub filled_px: Mask,
    /// Why the frame was not inpainted, or None when it was.
    pub unfilled: Option<crate::stats::UnfilledReason>,
}

impl Frame {
    /// A short name for messages: topic and stamp.
    pub fn describe(&self) -> String {
        format!("topic {}, stamp {} ns", self.topic, self.stamp)
    }
}
