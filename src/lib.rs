//! depthfill: reconstruct what dynamic obstacles hide in stereo disparity.
//!
//! Data flow (see DESIGN.md): MCAP log → [`log`] reader and frame assembly → [`inpaint`] →
//! [`geometry::reproject`] → [`geometry::mesh`] → [`sinks`] (Rerun, MCAP, PLY), driven by
//! [`pipeline`] on threads joined by bounded channels.

pub mod calib;
pub mod disparity;
pub mod error;
pub mod eval;
pub mod frame;
pub mod geometry;
pub mod inpaint;
pub mod log;
pub mod pipeline;
pub mod sinks;
pub mod surface;
pub mod synth;

pub use calib::StereoCamera;
pub use disparity::{Disparity, Grid, Mask};
pub use error::{Error, Result};
pub use frame::Frame;
