//! Pixel payloads of image messages (ROS `sensor_msgs/Image`, Foxglove `RawImage`) to
//! [`Disparity`] and [`Mask`], honouring encoding, byte order and row padding (`step`).

use crate::disparity::{check_size, Disparity, Mask, PngScale};
use crate::stereo::grey::luma;
use crate::stereo::Grey;

/// The fields every image message carries, borrowed from the decoded message.
pub struct RawImageRef<'a> {
    pub width: u32,
    pub height: u32,
    pub encoding: &'a str,
    pub big_endian: bool,
    pub step: u32,
    pub data: &'a [u8],
}

fn bytes_per_pixel(encoding: &str) -> Option<usize> {
    Some(match encoding.to_ascii_lowercase().as_str() {
        "mono8" | "8uc1" => 1,
        "mono16" | "16uc1" => 2,
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "32fc1" => 4,
        "64fc1" => 8,
        _ => return None,
    })
}

impl RawImageRef<'_> {
    /// Checks size, step and data length, and returns bytes per pixel.
    fn layout(&self) -> Result<usize, String> {
        let bpp = bytes_per_pixel(self.encoding)
            .ok_or_else(|| format!("unsupported image encoding {:?}", self.encoding))?;
        let (w, h) = (self.width as usize, self.height as usize);
        check_size(w, h, "image").map_err(|e| e.to_string())?;
        if (self.step as usize) < w * bpp {
            return Err(format!(
                "step {} is smaller than width {w} × {bpp} bytes per pixel",
                self.step
            ));
        }
        let need = self.step as usize * h;
        if self.data.len() != need {
            return Err(format!(
                "data length {} does not match step {} × height {h} = {need}",
                self.data.len(),
                self.step
            ));
        }
        Ok(bpp)
    }

    fn rows(&self) -> impl Iterator<Item = &[u8]> {
        self.data.chunks_exact(self.step as usize)
    }

    /// Disparity in pixels from 32FC1 / 64FC1, or 16UC1 scaled as `png_scale`.
    pub fn to_disparity(&self, png_scale: PngScale) -> Result<Disparity, String> {
        let bpp = self.layout()?;
        let (w, h) = (self.width as usize, self.height as usize);
        let mut out = Vec::with_capacity(w * h);
        let be = self.big_endian;
        let enc = self.encoding.to_ascii_lowercase();
        for row in self.rows() {
            let row = &row[..w * bpp];
            match enc.as_str() {
                "32fc1" => out.extend(row.chunks_exact(4).map(|b| {
                    let b = [b[0], b[1], b[2], b[3]];
                    if be {
                        f32::from_be_bytes(b)
                    } else {
                        f32::from_le_bytes(b)
                    }
                })),
                "64fc1" => out.extend(row.chunks_exact(8).map(|b| {
                    let b: [u8; 8] = b.try_into().expect("8 bytes");
                    (if be {
                        f64::from_be_bytes(b)
                    } else {
                        f64::from_le_bytes(b)
                    }) as f32
                })),
                "16uc1" | "mono16" => out.extend(row.chunks_exact(2).map(|b| {
                    let p = if be {
                        u16::from_be_bytes([b[0], b[1]])
                    } else {
                        u16::from_le_bytes([b[0], b[1]])
                    };
                    png_scale.decode(p)
                })),
                _ => return Err(format!("{:?} is not a disparity encoding", self.encoding)),
            }
        }
        let mut d = Disparity::from_vec(w, h, out).map_err(|e| e.to_string())?;
        d.sanitize();
        Ok(d)
    }

    /// Mask from mono8/8UC1 (non-zero = obstacle) or 16-bit instance ids (ids in `labels`,
    /// any non-zero id when `labels` is empty).
    pub fn to_mask(&self, labels: &[u16]) -> Result<Mask, String> {
        let bpp = self.layout()?;
        let (w, h) = (self.width as usize, self.height as usize);
        let mut out = Vec::with_capacity(w * h);
        let pick = |v: u16| crate::disparity::mask_value(v, labels);
        for row in self.rows() {
            let row = &row[..w * bpp];
            match bpp {
                1 => out.extend(row.iter().map(|&v| pick(v as u16))),
                2 => out.extend(row.chunks_exact(2).map(|b| {
                    pick(if self.big_endian {
                        u16::from_be_bytes([b[0], b[1]])
                    } else {
                        u16::from_le_bytes([b[0], b[1]])
                    })
                })),
                _ => {
                    return Err(format!(
                        "{:?} is not a mask encoding (mono8, 8UC1, 16UC1)",
                        self.encoding
                    ))
                }
            }
        }
        Mask::from_vec(w, h, out).map_err(|e| e.to_string())
    }

    /// Grey levels (and the colour, for colour encodings) of a camera image: mono8, mono16,
    /// rgb8, bgr8, rgba8 or bgra8.
    pub fn to_grey(&self) -> Result<GreyAndColour, String> {
        let bpp = self.layout()?;
        let (w, h) = (self.width as usize, self.height as usize);
        let enc = self.encoding.to_ascii_lowercase();
        let mut grey = Vec::with_capacity(w * h);
        let mut colour = (bpp >= 3).then(|| Vec::with_capacity(w * h));
        for row in self.rows() {
            let row = &row[..w * bpp];
            match enc.as_str() {
                "mono8" | "8uc1" => grey.extend(row.iter().map(|&v| v as u16 * 257)),
                "mono16" | "16uc1" => grey.extend(row.chunks_exact(2).map(|b| {
                    if self.big_endian {
                        u16::from_be_bytes([b[0], b[1]])
                    } else {
                        u16::from_le_bytes([b[0], b[1]])
                    }
                })),
                "rgb8" | "bgr8" | "rgba8" | "bgra8" => {
                    let bgr = enc.starts_with('b');
                    let c = colour
                        .as_mut()
                        .expect("colour encodings have a colour buffer");
                    for px in row.chunks_exact(bpp) {
                        let rgb = if bgr {
                            [px[2], px[1], px[0]]
                        } else {
                            [px[0], px[1], px[2]]
                        };
                        let y = luma(rgb[0] as u32, rgb[1] as u32, rgb[2] as u32);
                        grey.push(y as u16 * 257);
                        c.push(rgb);
                    }
                }
                _ => {
                    return Err(format!(
                        "{:?} is not a camera image encoding (mono8, mono16, rgb8, bgr8, rgba8, \
                         bgra8)",
                        self.encoding
                    ))
                }
            }
        }
        Ok((
            Grey::from_vec(w, h, grey).map_err(|e| e.to_string())?,
            colour,
        ))
    }
}

/// Grey levels of a camera image, and its RGB colour per pixel when it has colour.
pub type GreyAndColour = (Grey, Option<Vec<[u8; 3]>>);

/// The pixels of any image message: raw (ROS `Image`, Foxglove `RawImage`) or compressed
/// (ROS `CompressedImage`, Foxglove `CompressedImage`: PNG or JPEG), decoded.
pub enum AnyImage<'a> {
    Raw(RawImageRef<'a>),
    Decoded(image::DynamicImage),
}

/// Decodes a compressed image payload. `format` is the message's own word for it (ROS:
/// "png", "jpeg", "rgb8; png compressed bgr8", ...; Foxglove: "png", "jpeg"); the bytes decide
/// when it names neither.
pub fn decode_compressed(format: &str, data: &[u8]) -> Result<image::DynamicImage, String> {
    use image::ImageFormat;
    let f = format.to_ascii_lowercase();
    let kind = if f.contains("png") {
        Some(ImageFormat::Png)
    } else if f.contains("jpeg") || f.contains("jpg") {
        Some(ImageFormat::Jpeg)
    } else {
        image::guess_format(data).ok()
    };
    let kind = match kind {
        Some(k @ (ImageFormat::Png | ImageFormat::Jpeg)) => k,
        _ => {
            return Err(format!(
                "compressed image format {format:?} is not PNG or JPEG"
            ))
        }
    };
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(data), kind);
    // A header claiming a huge image must not make the decoder allocate for it.
    let mut limits = image::Limits::default();
    limits.max_alloc = Some((crate::disparity::MAX_PIXELS * 8) as u64);
    reader.limits(limits);
    let img = reader
        .decode()
        .map_err(|e| format!("corrupt {kind:?} payload: {e}"))?;
    check_size(img.width() as usize, img.height() as usize, "image").map_err(|e| e.to_string())?;
    Ok(img)
}

impl AnyImage<'_> {
    pub fn size(&self) -> (usize, usize) {
        match self {
            AnyImage::Raw(r) => (r.width as usize, r.height as usize),
            AnyImage::Decoded(d) => (d.width() as usize, d.height() as usize),
        }
    }

    pub fn to_mask(&self, labels: &[u16]) -> Result<Mask, String> {
        match self {
            AnyImage::Raw(r) => r.to_mask(labels),
            AnyImage::Decoded(d) => {
                let (w, h) = (d.width() as usize, d.height() as usize);
                let values: Vec<u16> = match d {
                    image::DynamicImage::ImageLuma8(g) => {
                        g.as_raw().iter().map(|&v| v as u16).collect()
                    }
                    image::DynamicImage::ImageLuma16(g) => g.as_raw().clone(),
                    _ => {
                        return Err(format!(
                            "a {:?} compressed mask: expected 8- or 16-bit grey labels",
                            d.color()
                        ))
                    }
                };
                let m = values
                    .into_iter()
                    .map(|v| crate::disparity::mask_value(v, labels))
                    .collect();
                Mask::from_vec(w, h, m).map_err(|e| e.to_string())
            }
        }
    }

    pub fn to_grey(&self) -> Result<GreyAndColour, String> {
        match self {
            AnyImage::Raw(r) => r.to_grey(),
            AnyImage::Decoded(d) => {
                let colour = d
                    .color()
                    .has_color()
                    .then(|| d.to_rgb8().pixels().map(|p| p.0).collect::<Vec<[u8; 3]>>());
                Ok((crate::stereo::grey::from_dynamic(d), colour))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img<'a>(
        enc: &'a str,
        w: u32,
        h: u32,
        step: u32,
        be: bool,
        data: &'a [u8],
    ) -> RawImageRef<'a> {
        RawImageRef {
            width: w,
            height: h,
            encoding: enc,
            big_endian: be,
            step,
            data,
        }
    }

    #[test]
    fn padded_rows_and_big_endian_floats_decode() {
        // 2×2 32FC1 big-endian with 4 bytes of padding per row.
        let mut data = Vec::new();
        for row in [[1.5f32, 2.0], [f32::NAN, 1.75]] {
            for v in row {
                data.extend_from_slice(&v.to_be_bytes());
            }
            data.extend_from_slice(&[9, 9, 9, 9]);
        }
        let d = img("32FC1", 2, 2, 12, true, &data)
            .to_disparity(PngScale::Kitti)
            .unwrap();
        assert_eq!(d.data, vec![1.5, 2.0, 0.0, 1.75]);
    }

    #[test]
    fn sixteen_bit_disparity_uses_the_scale() {
        let data: Vec<u8> = [256u16, 0, 512, 1]
            .iter()
            .flat_map(|p| p.to_le_bytes())
            .collect();
        let d = img("16UC1", 4, 1, 8, false, &data)
            .to_disparity(PngScale::Kitti)
            .unwrap();
        assert_eq!(d.data, vec![1.0, 0.0, 2.0, 1.0 / 256.0]);
    }

    #[test]
    fn bad_layouts_are_reported() {
        let data = [0u8; 8];
        let e = img("32FC1", 4, 1, 8, false, &data)
            .to_disparity(PngScale::Kitti)
            .unwrap_err();
        assert!(e.contains("step 8 is smaller"), "{e}");
        let e = img("32FC1", 2, 2, 8, false, &data)
            .to_disparity(PngScale::Kitti)
            .unwrap_err();
        assert!(e.contains("data length 8"), "{e}");
        let e = img("rgb8", 2, 1, 6, false, &data[..6])
            .to_disparity(PngScale::Kitti)
            .unwrap_err();
        assert!(e.contains("is not a disparity encoding"), "{e}");
        let e = img("yuv422", 2, 1, 4, false, &data[..4])
            .to_disparity(PngScale::Kitti)
            .unwrap_err();
        assert!(e.contains("unsupported image encoding"), "{e}");
        let e = img("32FC1", 20000, 20000, 80000, false, &data)
            .to_disparity(PngScale::Kitti)
            .unwrap_err();
        assert!(e.contains("exceeds the limit"), "{e}");
    }

    #[test]
    fn instance_ids_select_labels() {
        let data: Vec<u8> = [0u16, 7, 9, 7]
            .iter()
            .flat_map(|p| p.to_le_bytes())
            .collect();
        let m = img("16UC1", 4, 1, 8, false, &data).to_mask(&[7]).unwrap();
        assert_eq!(m.data, vec![0, 255, 0, 255]);
        let m = img("16UC1", 4, 1, 8, false, &data).to_mask(&[]).unwrap();
        assert_eq!(m.data, vec![0, 255, 255, 255]);
    }
}
