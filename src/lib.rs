//! depthfill: reconstruct what dynamic obstacles hide in stereo disparity.
//!
//! Data flow (see DESIGN.md): MCAP log → [`log`] reader and frame assembly → [`inpaint`] →
//! [`geometry::reproject`] → [`geometry::mesh`] → [`sinks`] (Rerun, MCAP, PLY), driven by
//! [`pipeline`] on threads joined by bounded channels.

pub mod bench;
pub mod calib;
pub mod disparity;
pub mod error;
pub mod eval;
pub mod fleet;
pub mod frame;
pub mod fusion;
pub mod fuzz;
pub mod geometry;
pub mod inpaint;
pub mod log;
pub mod output;
pub mod pipeline;
pub mod pose;
pub mod selfsup;
pub mod sinks;
pub mod stats;
pub mod stereo;
pub mod storage;
pub mod surface;
pub mod synth;

pub use calib::StereoCamera;
pub use disparity::{Disparity, Grid, Mask};
pub use error::{Error, Result};
pub use frame::Frame;

/// Peak resident memory of this process in MiB (Linux `VmHWM`), if the OS tells.
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: f64 = s
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb / 1024.0)
}
