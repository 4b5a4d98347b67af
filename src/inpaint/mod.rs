//! Inpainters: given disparity and a hole mask, estimate the disparity inside the hole.
//!
//! Known pixels are valid (d > 0) and outside the hole; invalid pixels outside the hole are
//! neither data nor unknowns.

pub mod check;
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
    /// What the inpainter has to say about the calls since the last report (the self-check's
    /// choices), and a fresh start; None for most.
    fn take_report(&self) -> Option<String> {
        None
    }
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
    spec.parse::<InpainterSpec>()
        .map_err(Error::Invalid)?
        .build()
}

/// Which inpainter to use, as written on the command line: `gan:PATH`, `classical:harmonic`,
/// `classical:row`, `classical:telea` or `none`. Parsing checks the name; [`Self::build`]
/// loads the model.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum InpainterSpec {
    /// Obstacles removed, not filled.
    None,
    Harmonic,
    Row,
    Telea,
    /// A weights file written by `depthfill train` (see [`resolve_model`]).
    Gan(std::path::PathBuf),
    /// `check:SPEC`: SPEC, or harmonic fill where harmonic predicts the region's ring of
    /// measured pixels better (see [`check::RingCheck`]).
    Check(Box<InpainterSpec>),
}

impl std::str::FromStr for InpainterSpec {
    type Err = String;
    fn from_str(spec: &str) -> std::result::Result<Self, String> {
        match spec.split_once(':') {
            None if spec == "none" => Ok(InpainterSpec::None),
            Some(("classical", "harmonic")) => Ok(InpainterSpec::Harmonic),
            Some(("classical", "row")) => Ok(InpainterSpec::Row),
            Some(("classical", "telea")) => Ok(InpainterSpec::Telea),
            Some(("gan", path)) if !path.is_empty() => Ok(InpainterSpec::Gan(path.into())),
            Some(("check", inner)) if !inner.starts_with("check:") => {
                Ok(InpainterSpec::Check(Box::new(inner.parse()?)))
            }
            _ => Err(format!(
                "unknown inpainter {spec:?}: expected gan:PATH, classical:harmonic, \
                 classical:row, classical:telea, none, or check: before one of them"
            )),
        }
    }
}

impl InpainterSpec {
    /// The weights file a GAN spec loads (resolved as [`resolve_model`] does).
    pub fn model_path(&self) -> Option<std::path::PathBuf> {
        match self {
            InpainterSpec::Gan(p) => Some(resolve_model(&p.to_string_lossy())),
            InpainterSpec::Check(inner) => inner.model_path(),
            _ => None,
        }
    }

    pub fn build(&self) -> Result<Arc<dyn Inpainter>> {
        Ok(match self {
            InpainterSpec::None => Arc::new(RemoveOnly),
            InpainterSpec::Harmonic => Arc::new(classical::Harmonic::default()),
            InpainterSpec::Row => Arc::new(classical::RowBackground),
            InpainterSpec::Telea => Arc::new(classical::Telea::default()),
            InpainterSpec::Gan(path) => Arc::new(gan::GanInpainter::load(&resolve_model(
                &path.to_string_lossy(),
            ))?),
            InpainterSpec::Check(inner) => Arc::new(check::RingCheck::new(
                inner.build()?,
                Arc::new(classical::Harmonic::default()),
                CHECK_RING_PX,
            )),
        })
    }
}

/// Ring width of `check:` (px): wide enough to hold structure, narrow enough to be the
/// hole's own surroundings.
pub const CHECK_RING_PX: usize = 8;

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
        return Err(Error::SizeMismatch {
            what: "hole mask",
            got: (hole.width, hole.height),
            other: "disparity",
            expected: (d.width, d.height),
        });
    }
    Ok(())
}
