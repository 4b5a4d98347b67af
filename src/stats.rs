//! What a run counts: why frames were skipped or written unfilled, and where its time went.
//! The names are the run summary's JSON keys.

use serde::{Deserialize, Serialize};

/// Why a frame (or a message) could not be written.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum SkipReason {
    UndecodableDisparity,
    UndecodableMask,
    UndecodableCameraInfo,
    /// A message whose schema and encoding are not the topic's role.
    WrongSchema,
    NoCalibration,
    MaskSizeMismatch,
    /// A chunk of the log failed its CRC, names an unknown compression or holds corrupt records.
    DamagedChunk,
    InpaintingFailed,
    /// A camera image that could not be decoded (corrupt payload, unsupported encoding).
    UndecodableImage,
    /// A left image with no right image within the stamp tolerance.
    UnpairedImage,
    ImageSizeMismatch,
    /// Camera images whose calibration says they are not rectified.
    Unrectified,
    MatchingFailed,
    /// A `/tf`, odometry or pose message that could not be decoded or is not a rigid motion.
    UndecodablePose,
}

impl SkipReason {
    pub fn as_str(self) -> &'static str {
        match self {
            SkipReason::UndecodableDisparity => "undecodable disparity message",
            SkipReason::UndecodableMask => "undecodable mask message",
            SkipReason::UndecodableCameraInfo => "undecodable camera info",
            SkipReason::WrongSchema => "wrong schema",
            SkipReason::NoCalibration => "no calibration",
            SkipReason::MaskSizeMismatch => "mask size differs from disparity",
            SkipReason::DamagedChunk => "damaged chunk",
            SkipReason::InpaintingFailed => "inpainting failed",
            SkipReason::UndecodableImage => "undecodable camera image",
            SkipReason::UnpairedImage => "left image without a right image",
            SkipReason::ImageSizeMismatch => "left and right images differ in size",
            SkipReason::Unrectified => "images not rectified",
            SkipReason::MatchingFailed => "stereo matching failed",
            SkipReason::UndecodablePose => "undecodable pose message",
        }
    }
}

impl std::fmt::Display for SkipReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why a frame was written without inpainting.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum UnfilledReason {
    /// The log has a mask topic, but no mask came within the stamp tolerance and the window.
    UnpairedMask,
    /// The log has no mask topic.
    NoMaskTopic,
    /// The mask has no pixel set.
    EmptyMask,
}

impl UnfilledReason {
    pub fn as_str(self) -> &'static str {
        match self {
            UnfilledReason::UnpairedMask => "unpaired_mask",
            UnfilledReason::NoMaskTopic => "no_mask_topic",
            UnfilledReason::EmptyMask => "empty_mask",
        }
    }
}

impl std::fmt::Display for UnfilledReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Seconds of work per stage (not counting waits on other stages), the settling of the
/// outputs (fsync and rename) and the wall time of the run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageSeconds {
    pub read: f64,
    /// Stereo matching of image pairs (0 for logs with disparity).
    #[serde(default, rename = "match")]
    pub matching: f64,
    /// Temporal fusion, ego-motion included (0 when off).
    #[serde(default)]
    pub fusion: f64,
    pub inpaint: f64,
    pub geometry: f64,
    pub sinks: f64,
    #[serde(default)]
    pub settle: f64,
    pub wall: f64,
}

impl StageSeconds {
    /// (name, seconds) of every stage, as the JSON names them.
    pub fn named(&self) -> [(&'static str, f64); 8] {
        [
            ("read", self.read),
            ("match", self.matching),
            ("fusion", self.fusion),
            ("inpaint", self.inpaint),
            ("geometry", self.geometry),
            ("sinks", self.sinks),
            ("settle", self.settle),
            ("wall", self.wall),
        ]
    }
}
