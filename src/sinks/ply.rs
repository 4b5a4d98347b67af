//! Binary little-endian PLY point clouds (x, y, z float, filled and source uchar, and red,
//! green, blue uchar for frames matched from camera images) and meshes.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use super::{Processed, Sink};
use crate::error::{Error, Result};
use crate::geometry::{Cloud, Mesh};

fn create(path: &Path) -> Result<BufWriter<std::fs::File>> {
    std::fs::File::create(path)
        .map(BufWriter::new)
        .map_err(|e| Error::io(path, e))
}

/// Writes a cloud; `colours` (one per point) adds red, green and blue properties.
pub fn write_cloud(path: &Path, c: &Cloud, colours: Option<&[[u8; 3]]>) -> Result<()> {
    let mut f = create(path)?;
    let io = |e| Error::io(path, e);
    let rgb = if colours.is_some() {
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    } else {
        ""
    };
    write!(
        f,
        "ply\nformat binary_little_endian 1.0\ncomment depthfill point cloud (camera optical frame, metres)\n\
         element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar filled\nproperty uchar source\n{rgb}end_header\n",
        c.len()
    )
    .map_err(io)?;
    for (k, (p, fl)) in c.points.iter().zip(&c.filled).enumerate() {
        for v in p {
            f.write_all(&v.to_le_bytes()).map_err(io)?;
        }
        f.write_all(&[*fl, c.source[k]]).map_err(io)?;
        if let Some(cs) = colours {
            f.write_all(&cs[k]).map_err(io)?;
        }
    }
    f.flush().map_err(io)
}

pub fn write_mesh(path: &Path, m: &Mesh) -> Result<()> {
    let mut f = create(path)?;
    let io = |e| Error::io(path, e);
    write!(
        f,
        "ply\nformat binary_little_endian 1.0\ncomment depthfill mesh (camera optical frame, metres)\n\
         element vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar filled\n\
         element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        m.vertices.len(),
        m.triangles.len()
    )
    .map_err(io)?;
    for (p, fl) in m.vertices.iter().zip(&m.filled) {
        for v in p {
            f.write_all(&v.to_le_bytes()).map_err(io)?;
        }
        f.write_all(&[*fl]).map_err(io)?;
    }
    for t in &m.triangles {
        f.write_all(&[3u8]).map_err(io)?;
        for i in t {
            f.write_all(&(*i as i32).to_le_bytes()).map_err(io)?;
        }
    }
    f.flush().map_err(io)
}

/// One `cloud_<frame>_<stamp>.ply` (and `mesh_<frame>_<stamp>.ply`) per frame in a folder.
/// The frame number keeps frames with the same stamp apart and sorts files in run order.
pub struct PlySink {
    dir: PathBuf,
}

impl PlySink {
    /// Writes into `dir`, which exists (the pipeline's staging folder, see `output::StagedDir`).
    pub fn new(dir: &Path) -> Self {
        PlySink {
            dir: dir.to_path_buf(),
        }
    }
}

pub fn cloud_name(index: u64, stamp: u64) -> String {
    format!("cloud_{index:06}_{stamp:020}.ply")
}

pub fn mesh_name(index: u64, stamp: u64) -> String {
    format!("mesh_{index:06}_{stamp:020}.ply")
}

impl Sink for PlySink {
    fn write(&mut self, p: &Processed) -> Result<()> {
        let f = &p.filled.frame;
        let colours = p.colours.as_deref();
        write_cloud(
            &self.dir.join(cloud_name(f.index, f.stamp)),
            &p.cloud,
            colours,
        )?;
        if let Some(m) = &p.mesh {
            write_mesh(&self.dir.join(mesh_name(f.index, f.stamp)), m)?;
        }
        Ok(())
    }
    fn finish(&mut self) -> Result<()> {
        Ok(())
    }
}
