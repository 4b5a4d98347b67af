//! Disparity to 3-D: reprojection to points and triangulation to meshes.

pub mod mesh;
pub mod reproject;

pub use mesh::{Mesh, MeshConfig, MeshMode, MeshStats};
pub use reproject::{reproject, Cloud};
