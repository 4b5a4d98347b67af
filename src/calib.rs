//! Stereo camera model and its loaders (DESIGN §3).
//!
//! Supported files: Cityscapes camera JSON, KITTI `calib_cam_to_cam.txt`, Middlebury
//! `calib.txt`, ROS `camera_info` YAML. From logs: ROS `CameraInfo` (left + right) and
//! `stereo_msgs/DisparityImage` `f`/`t`.

use std::path::Path;

use nalgebra::{Matrix3, Matrix3x4};

use crate::error::{Error, Result};

/// Left rectified camera of a stereo pair. Depth Z = fx·B / (d + doffs).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StereoCamera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Baseline in metres.
    pub baseline: f64,
    /// Principal-point x offset between the cameras (cx_right − cx_left), in pixels.
    pub doffs: f64,
}

impl StereoCamera {
    /// Rejects cameras that cannot reproject (zero, negative or non-finite values).
    pub fn validate(&self) -> Result<()> {
        let all = [
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.baseline,
            self.doffs,
        ];
        if all.iter().any(|v| !v.is_finite()) {
            return Err(Error::Calib(format!("non-finite value in {self:?}")));
        }
        if self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(Error::Calib(format!(
                "focal length must be positive (fx = {}, fy = {})",
                self.fx, self.fy
            )));
        }
        if self.baseline <= 0.0 {
            return Err(Error::Calib(format!(
                "baseline must be positive, got {} m",
                self.baseline
            )));
        }
        Ok(())
    }

    /// Depth in metres for a disparity in pixels; None for invalid disparity.
    #[inline]
    pub fn depth(&self, d: f32) -> Option<f32> {
        let den = d as f64 + self.doffs;
        (d > 0.0 && den > 0.0).then(|| (self.fx * self.baseline / den) as f32)
    }

    /// (u − cx) / fx per pixel column: x = slope · z for a point at depth z, a table built
    /// once a frame so the per-pixel loops multiply instead of divide.
    pub fn column_slopes(&self, width: usize) -> Vec<f32> {
        (0..width)
            .map(|u| ((u as f64 - self.cx) / self.fx) as f32)
            .collect()
    }

    /// Disparity for a depth in metres (inverse of [`Self::depth`]).
    #[inline]
    pub fn disparity(&self, z: f64) -> f64 {
        self.fx * self.baseline / z - self.doffs
    }

    /// Same camera for an image resized by (sx, sy).
    pub fn scaled(&self, sx: f64, sy: f64) -> Self {
        StereoCamera {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            baseline: self.baseline,
            doffs: self.doffs * sx,
        }
    }

    /// From ROS projection matrices (row-major 3×4) of the left and right rectified cameras:
    /// right P[3] = −fx·B.
    pub fn from_projections(p_left: &[f64; 12], p_right: &[f64; 12]) -> Result<Self> {
        // Row-major 3×4, as ROS CameraInfo and KITTI store P = K [I | t].
        let (pl, pr) = (
            Matrix3x4::from_row_slice(p_left),
            Matrix3x4::from_row_slice(p_right),
        );
        let k = pl.fixed_view::<3, 3>(0, 0);
        if k[(0, 0)] == 0.0 {
            return Err(Error::Calib("left projection has fx = 0".into()));
        }
        let cam = StereoCamera {
            fx: k[(0, 0)],
            fy: k[(1, 1)],
            cx: k[(0, 2)],
            cy: k[(1, 2)],
            // P[0,3] = −fx·B for the right camera of a rectified pair.
            baseline: (pl[(0, 3)] - pr[(0, 3)]) / pr[(0, 0)],
            doffs: pr[(0, 2)] - pl[(0, 2)],
        };
        cam.validate()?;
        Ok(cam)
    }

    /// The intrinsic matrix K of the left rectified camera, or of the right one (whose
    /// principal point is `doffs` further right).
    pub fn intrinsics(&self, right: bool) -> Matrix3<f64> {
        let cx = if right { self.cx + self.doffs } else { self.cx };
        Matrix3::new(self.fx, 0.0, cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// The projection P = K [I | t] of the left (t = 0) or right (t = (−B, 0, 0)) rectified
    /// camera, in the ROS CameraInfo convention.
    pub fn projection(&self, right: bool) -> Matrix3x4<f64> {
        let mut p = Matrix3x4::zeros();
        p.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&self.intrinsics(right));
        if right {
            p[(0, 3)] = -self.fx * self.baseline;
        }
        p
    }

    /// From a `stereo_msgs/DisparityImage`'s focal length `f` and baseline `t`; the principal
    /// point is unknown there, so the image centre is assumed.
    pub fn from_f_t(f: f64, t: f64, width: usize, height: usize) -> Result<Self> {
        let cam = StereoCamera {
            fx: f,
            fy: f,
            cx: (width as f64 - 1.0) / 2.0,
            cy: (height as f64 - 1.0) / 2.0,
            baseline: t,
            doffs: 0.0,
        };
        cam.validate()?;
        Ok(cam)
    }

    /// Loads any supported calibration file, detecting the format from its content.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let cam = if text.trim_start().starts_with('{') {
            parse_cityscapes_json(&text)
        } else if text.contains("P_rect_02") {
            parse_kitti(&text)
        } else if text.contains("cam0=") {
            parse_middlebury(&text)
        } else if text.contains("projection_matrix") {
            parse_ros_yaml(&text)
        } else {
            Err(Error::Calib(
                "unknown format: expected Cityscapes JSON, KITTI calib_cam_to_cam.txt, \
                 Middlebury calib.txt or ROS camera_info YAML"
                    .into(),
            ))
        };
        cam.map_err(|e| Error::format(path, e.to_string()))
    }

    /// Cityscapes-like rig (DESIGN §6 / synth) at 2048×1024, scaled to `width`×`height`.
    pub fn cityscapes_like(width: usize, height: usize) -> Self {
        let (sx, sy) = (width as f64 / 2048.0, height as f64 / 1024.0);
        StereoCamera {
            fx: 2262.52,
            fy: 2262.52,
            cx: 1023.5,
            cy: 511.5,
            baseline: 0.2093,
            doffs: 0.0,
        }
        .scaled(sx, sy)
    }
}

fn calib_err(m: impl Into<String>) -> Error {
    Error::Calib(m.into())
}

/// Cityscapes camera JSON: `intrinsic.{fx,fy,u0,v0}`, `extrinsic.baseline`.
pub fn parse_cityscapes_json(text: &str) -> Result<StereoCamera> {
    let v: serde_json::Value =
        serde_json::from_str(text).map_err(|e| calib_err(format!("JSON: {e}")))?;
    let num = |section: &str, key: &str| -> Result<f64> {
        v.get(section)
            .and_then(|s| s.get(key))
            .and_then(|x| x.as_f64())
            .ok_or_else(|| calib_err(format!("missing number {section}.{key}")))
    };
    let cam = StereoCamera {
        fx: num("intrinsic", "fx")?,
        fy: num("intrinsic", "fy")?,
        cx: num("intrinsic", "u0")?,
        cy: num("intrinsic", "v0")?,
        baseline: num("extrinsic", "baseline")?,
        doffs: 0.0,
    };
    cam.validate()?;
    Ok(cam)
}

fn numbers(s: &str) -> Result<Vec<f64>> {
    s.split(|c: char| c.is_whitespace() || c == ',' || c == ';' || c == '[' || c == ']')
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| calib_err(format!("not a number: {t:?}")))
        })
        .collect()
}

fn key_value<'a>(text: &'a str, key: &str, sep: char) -> Option<&'a str> {
    text.lines().find_map(|l| {
        let (k, v) = l.split_once(sep)?;
        (k.trim() == key).then_some(v.trim())
    })
}

fn matrix12(v: Vec<f64>, what: &str) -> Result<[f64; 12]> {
    v.try_into()
        .map_err(|v: Vec<f64>| calib_err(format!("{what} has {} values, expected 12", v.len())))
}

/// KITTI `calib_cam_to_cam.txt`: the colour pair P_rect_02 / P_rect_03.
pub fn parse_kitti(text: &str) -> Result<StereoCamera> {
    let p = |key: &str| -> Result<[f64; 12]> {
        let v = key_value(text, key, ':').ok_or_else(|| calib_err(format!("missing {key}")))?;
        matrix12(numbers(v)?, key)
    };
    StereoCamera::from_projections(&p("P_rect_02")?, &p("P_rect_03")?)
}

/// Middlebury 2014 `calib.txt`: cam0/cam1 intrinsics, doffs, baseline in millimetres.
pub fn parse_middlebury(text: &str) -> Result<StereoCamera> {
    let get =
        |key: &str| key_value(text, key, '=').ok_or_else(|| calib_err(format!("missing {key}")));
    let k = numbers(get("cam0")?)?;
    if k.len() != 9 {
        return Err(calib_err("cam0 must be a 3×3 matrix"));
    }
    let one = |key: &str| -> Result<f64> {
        numbers(get(key)?)?
            .first()
            .copied()
            .ok_or_else(|| calib_err(format!("{key} is empty")))
    };
    let doffs = match get("doffs") {
        Ok(_) => one("doffs")?,
        Err(_) => 0.0,
    };
    let cam = StereoCamera {
        fx: k[0],
        fy: k[4],
        cx: k[2],
        cy: k[5],
        baseline: one("baseline")? / 1000.0,
        doffs,
    };
    cam.validate()?;
    Ok(cam)
}

/// The `data: [...]` list following `key:` in a ROS camera_info YAML, for each document.
fn yaml_matrices(text: &str, key: &str) -> Result<Vec<Vec<f64>>> {
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(i) = rest.find(&format!("{key}:")) {
        rest = &rest[i + key.len() + 1..];
        let d = rest
            .find("data")
            .ok_or_else(|| calib_err(format!("{key} without data")))?;
        let open = rest[d..].find('[').map(|o| d + o);
        let close = rest[d..].find(']').map(|c| d + c);
        match (open, close) {
            (Some(o), Some(c)) if o < c => out.push(numbers(&rest[o + 1..c])?),
            _ => return Err(calib_err(format!("{key}.data is not a [..] list"))),
        }
    }
    Ok(out)
}

/// ROS `camera_info` YAML (camera_calibration_parsers layout). The baseline comes from the
/// right camera's projection (P[3] = −fx·B): give the right camera's file, or a file holding
/// the left and the right documents.
pub fn parse_ros_yaml(text: &str) -> Result<StereoCamera> {
    let ps = yaml_matrices(text, "projection_matrix")?
        .into_iter()
        .map(|p| matrix12(p, "projection_matrix"))
        .collect::<Result<Vec<_>>>()?;
    let right = ps
        .iter()
        .find(|p| p[3] != 0.0)
        .ok_or_else(|| {
            calib_err(
                "no projection_matrix with P[3] = −fx·B ≠ 0: the baseline needs the right camera's info",
            )
        })?;
    let left = ps.iter().find(|p| p[3] == 0.0).unwrap_or(right);
    let mut left = *left;
    left[3] = 0.0;
    StereoCamera::from_projections(&left, right)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(name: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("calib")
            .join(name)
    }

    #[test]
    fn cityscapes_sample_loads() {
        let c = StereoCamera::load(&sample("cityscapes_camera.json")).unwrap();
        assert_eq!((c.fx, c.cx, c.cy), (2262.52, 1096.98, 513.137));
        assert!((c.baseline - 0.209313).abs() < 1e-9);
    }

    #[test]
    fn kitti_sample_gives_the_colour_pair_baseline() {
        let c = StereoCamera::load(&sample("kitti_calib_cam_to_cam.txt")).unwrap();
        assert!((c.fx - 721.5377).abs() < 1e-6);
        // (P2[0,3] − P3[0,3]) / fx = (44.85728 + 339.5242) / 721.5377
        assert!((c.baseline - 0.532725).abs() < 1e-5, "{}", c.baseline);
        assert_eq!(c.doffs, 0.0);
    }

    #[test]
    fn middlebury_sample_converts_millimetres_and_keeps_doffs() {
        let c = StereoCamera::load(&sample("middlebury_calib.txt")).unwrap();
        assert!((c.baseline - 0.17773).abs() < 1e-9);
        assert_eq!(c.doffs, 62.736);
        // Z = B·f / (d + doffs)
        let z = c.depth(100.0).unwrap() as f64;
        assert!((z - 0.17773 * 1758.23 / 162.736).abs() < 1e-3);
    }

    #[test]
    fn ros_yaml_sample_takes_baseline_from_right_projection() {
        let c = StereoCamera::load(&sample("ros_camera_info.yaml")).unwrap();
        assert!((c.baseline - 0.12).abs() < 1e-9, "{}", c.baseline);
        assert_eq!(c.fx, 700.0);
    }

    #[test]
    fn a_camera_survives_its_own_projection_matrices() {
        let cam = StereoCamera {
            fx: 721.5,
            fy: 720.0,
            cx: 609.6,
            cy: 172.9,
            baseline: 0.54,
            doffs: 3.0,
        };
        let row_major = |right| {
            let p: [f64; 12] = cam
                .projection(right)
                .transpose()
                .as_slice()
                .try_into()
                .unwrap();
            p
        };
        let back = StereoCamera::from_projections(&row_major(false), &row_major(true)).unwrap();
        assert!((back.baseline - cam.baseline).abs() < 1e-12, "{back:?}");
        assert_eq!(
            (back.fx, back.fy, back.cx, back.cy),
            (cam.fx, cam.fy, cam.cx, cam.cy)
        );
        assert!((back.doffs - cam.doffs).abs() < 1e-12);
        assert_eq!(cam.intrinsics(true)[(0, 2)], cam.cx + cam.doffs);
    }

    #[test]
    fn zero_focal_or_baseline_is_rejected() {
        let mut c = StereoCamera::cityscapes_like(1024, 512);
        c.baseline = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("baseline"));
        let mut c = StereoCamera::cityscapes_like(1024, 512);
        c.fx = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("focal"));
    }

    #[test]
    fn garbage_file_names_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.txt");
        std::fs::write(&p, "hello").unwrap();
        let e = StereoCamera::load(&p).unwrap_err().to_string();
        assert!(e.contains("x.txt") && e.contains("unknown format"), "{e}");
    }
}
