//! Inpainters: given disparity and a hole mask, estimate the disparity inside the hole.
//!
//! Known pixels are valid (d > 0) and outside the hole; invalid pixels outside the hole are
//! neither data nor unknowns.

pub mod classical;
pub mod gan;

use std::sync::Arc;

use crate::disparity::{Disparity, Mask};
use crate::error::{Error, Result};

pub trait Inpainter: Send + Sync {
    /// Name for summaries and reports, e.g. `classical:harmonic`.
    fn name(&self) -> String;
    /// A copy of `disparity` whose hole pixels (non-zero in `hole`) hold estimates; a hole
    /// pixel stays 0 only where nothing around it can support an estimate.
    fn inpaint(&self, disparity: &Disparity, hole: &Mask) -> Result<Disparity>;
}

/// No reconstruction: the obstacles are cut out of the disparity and their pixels left
/// invalid (for point clouds without the dynamic objects, and as the pipeline's baseline
/// without an inpainting stage).
pub struct RemoveOnly;

impl Inpainter for RemoveOnly {
    fn name(&self) -> String {
        "none".into()
    }
    fn inpaint(&self, disparity: &Disparity, hole: &Mask) -> Result<Disparity> {
        check_inputs(disparity, hole)?;
        Ok(disparity.without(hole))
    }
}

/// Parses `gan:PATH`, `classical:harmonic`, `classical:row`, `classical:telea` or `none`.
pub fn from_spec(spec: &str) -> Result<Arc<dyn Inpainter>> {
    if spec == "none" {
        return Ok(Arc::new(RemoveOnly));
    }
    match spec.split_once(':') {
        Some(("classical", "harmonic")) => Ok(Arc::new(classical::Harmonic::default())),
        Some(("classical", "row")) => Ok(Arc::new(classical::RowBackground)),
        Some(("classical", "telea")) => Ok(Arc::new(classical::Telea::default())),
        Some(("gan", path)) => Ok(Arc::new(gan::GanInpainter::load(&resolve_model(path))?)),
        _ => Err(Error::Invalid(format!(
            "unknown inpainter {spec:?}: expected gan:PATH, classical:harmonic, classical:row, classical:telea or none"
        ))),
    }
}

/// A relative model path is looked up in the working directory, then in the source tree the
/// binary was built from (where `models/` ships). Without either, the shipped model's name
/// still loads: its weights are compiled in (see `gan::SHIPPED_MODEL`).
pub fn resolve_model(path: &str) -> std::path::PathBuf {
    let p = std::path::Path::new(path);
    let in_tree = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(p);
    if p.is_relative() && !p.exists() && in_tree.exists() {
        in_tree
    } else {
        p.to_path_buf()
    }
}

/// Checks that disparity and hole agree in size.
pub(crate) fn check_inputs(d: &Disparity, hole: &Mask) -> Result<()> {
    if !d.same_size(hole) {
        return Err(Error::Invalid(format!(
            "hole mask is {}×{}, disparity is {}×{}",
            hole.width, hole.height, d.width, d.height
        )));
    }
    Ok(())
}
