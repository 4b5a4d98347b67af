//! The values that flow between pipeline stages (DESIGN §1): `Frame` → `FilledFrame` →
//! geometry (`Cloud`, `Mesh`).

use crate::calib::StereoCamera;
use crate::disparity::{Disparity, Mask};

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
