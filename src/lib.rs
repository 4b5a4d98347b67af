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
pub mod frame;
pub mod fuzz;
pub mod geometry;
pub mod inpaint;
pub mod log;
pub mod output;
pub mod pipeline;
pub mod sinks;
pub mod surface;
pub mod synth;

pub use calib::StereoCamera;
pub use disparity::{Disparity, Grid, Mask};
pub use error::{Error, Result};
pub use frame::Frame;

/// Sets up threading for depthfill's workload; call once at start, before any tensor op.
///
/// depthfill parallelises across hole regions, frames and pipeline stages. candle's
/// element-wise ops would otherwise run on a spinning pool of their own beside rayon's, which
/// measured slower here even for a lone network pass, so they run on the calling thread
/// unless `CANDLE_NUM_THREADS` says otherwise.
pub fn configure_threads() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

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
