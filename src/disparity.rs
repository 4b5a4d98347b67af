//! Disparity and mask images and their file codecs (DESIGN §3).
//!
//! Disparity is `f32` pixels with `0.0` = invalid; every reader maps its format's invalid marker
//! (PFM `inf`, PNG `0`, NaN, negative values) to `0.0`.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;

use crate::error::{Error, Result};

/// Largest image accepted from any file or message, so a corrupt header cannot make us
/// allocate gigabytes before the data is checked.
pub const MAX_PIXELS: usize = 8192 * 8192;

/// A dense row-major image.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid<T> {
    pub width: usize,
    pub height: usize,
    pub data: Vec<T>,
}

pub type Disparity = Grid<f32>;
/// Non-zero = obstacle pixel to reconstruct.
pub type Mask = Grid<u8>;

impl<T: Copy + Default> Grid<T> {
    pub fn new(width: usize, height: usize) -> Self {
        Self::filled(width, height, T::default())
    }
    pub fn filled(width: usize, height: usize, value: T) -> Self {
        Grid {
            width,
            height,
            data: vec![value; width * height],
        }
    }
    pub fn from_vec(width: usize, height: usize, data: Vec<T>) -> Result<Self> {
        if data.len() != width * height {
            return Err(Error::Invalid(format!(
                "image data has {} values, {width}×{height} needs {}",
                data.len(),
                width * height
            )));
        }
        Ok(Grid {
            width,
            height,
            data,
        })
    }
    #[inline]
    pub fn get(&self, x: usize, y: usize) -> T {
        self.data[y * self.width + x]
    }
    #[inline]
    pub fn set(&mut self, x: usize, y: usize, v: T) {
        self.data[y * self.width + x] = v;
    }
    pub fn same_size<U>(&self, other: &Grid<U>) -> bool {
        self.width == other.width && self.height == other.height
    }
    /// Copy of the rectangle `[x0, x0+w) × [y0, y0+h)`; must lie inside the image.
    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> Self {
        let mut data = Vec::with_capacity(w * h);
        for y in y0..y0 + h {
            data.extend_from_slice(&self.data[y * self.width + x0..y * self.width + x0 + w]);
        }
        Grid {
            width: w,
            height: h,
            data,
        }
    }
}

impl Grid<f32> {
    /// Maps NaN, ±inf, non-positive values and values beyond the image width (no match can
    /// lie farther than the other image reaches) to the invalid marker 0.
    pub fn sanitize(&mut self) {
        let max = self.width as f32;
        for d in &mut self.data {
            if !d.is_finite() || *d <= 0.0 || *d > max {
                *d = 0.0;
            }
        }
    }
    pub fn valid_count(&self) -> usize {
        self.data.iter().filter(|d| **d > 0.0).count()
    }
    /// How strongly the measured values lock to whole pixels, as a stereo matcher's sub-pixel
    /// fit makes them: the valid pixels whose fractional part lies within 1/8 px of a whole
    /// pixel over those within 1/8 px of a half (1 for values spread evenly; symmetric in
    /// 1/16 px steps, OpenCV's disparity resolution). None under 1000 valid pixels.
    pub fn subpixel_locking(&self) -> Option<f64> {
        let (mut whole, mut half, mut n) = (0usize, 0usize, 0usize);
        for &d in self.data.iter().filter(|d| **d > 0.0 && d.is_finite()) {
            let f = d - d.floor();
            n += 1;
            whole += !(0.125..=0.875).contains(&f) as usize;
            half += ((f - 0.5).abs() < 0.125) as usize;
        }
        (n >= 1000).then(|| whole as f64 / half.max(1) as f64)
    }
    /// A copy with the pixels set in `mask` (same size) made invalid.
    pub fn without(&self, mask: &Grid<u8>) -> Self {
        let mut out = self.clone();
        for (v, m) in out.data.iter_mut().zip(&mask.data) {
            if *m != 0 {
                *v = 0.0;
            }
        }
        out
    }
    /// (min, max) over valid pixels, None when none is valid.
    pub fn valid_range(&self) -> Option<(f32, f32)> {
        let mut it = self.data.iter().copied().filter(|d| *d > 0.0);
        let first = it.next()?;
        Some(it.fold((first, first), |(lo, hi), d| (lo.min(d), hi.max(d))))
    }
}

impl Grid<u8> {
    pub fn count(&self) -> usize {
        self.data.iter().filter(|m| **m != 0).count()
    }
}

pub fn check_size(width: usize, height: usize, what: &str) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(Error::ImageSize {
            what: what.to_string(),
            size: (width, height),
            reason: "is empty".into(),
        });
    }
    match width.checked_mul(height) {
        Some(n) if n <= MAX_PIXELS => Ok(()),
        _ => Err(Error::ImageSize {
            what: what.to_string(),
            size: (width, height),
            reason: format!("exceeds the limit of {MAX_PIXELS} pixels"),
        }),
    }
}

/// How a 16-bit PNG encodes disparity.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PngScale {
    /// d = (p − 1) / 256 for p > 0, p = 0 invalid.
    Cityscapes,
    /// d = p / 256, p = 0 invalid.
    Kitti,
}

impl PngScale {
    #[inline]
    pub fn decode(self, p: u16) -> f32 {
        match (self, p) {
            (_, 0) => 0.0,
            (PngScale::Cityscapes, p) => (p as f32 - 1.0) / 256.0,
            (PngScale::Kitti, p) => p as f32 / 256.0,
        }
    }
    #[inline]
    #[allow(
        clippy::neg_cmp_op_on_partial_ord,
        reason = "the negation also rejects NaN"
    )]
    pub fn encode(self, d: f32) -> u16 {
        if !(d > 0.0) {
            return 0;
        }
        match self {
            PngScale::Cityscapes => (d * 256.0 + 1.0).round().clamp(1.0, 65535.0) as u16,
            PngScale::Kitti => (d * 256.0).round().clamp(1.0, 65535.0) as u16,
        }
    }
}

fn open(path: &Path) -> Result<BufReader<std::fs::File>> {
    std::fs::File::open(path)
        .map(BufReader::new)
        .map_err(|e| Error::io(path, e))
}

/// Reads a PFM (Middlebury layout: rows bottom-to-top, little-endian when scale < 0).
/// Colour PFMs (`PF`) keep their first channel.
pub fn read_pfm(path: &Path) -> Result<Disparity> {
    let mut r = open(path)?;
    let bad = |m: &str| Error::format(path, format!("not a valid PFM: {m}"));
    let mut tokens = Vec::new();
    // Header: three whitespace-separated tokens lines: "Pf", "W H", "scale".
    let mut line = String::new();
    while tokens.len() < 4 {
        line.clear();
        let n = r
            .by_ref()
            .take(256)
            .read_line(&mut line)
            .map_err(|e| Error::io(path, e))?;
        if n == 0 {
            return Err(bad("header ends early"));
        }
        tokens.extend(line.split_whitespace().map(str::to_string));
    }
    let channels = match tokens[0].as_str() {
        "Pf" => 1,
        "PF" => 3,
        other => return Err(bad(&format!("magic {other:?}, expected Pf or PF"))),
    };
    let width: usize = tokens[1].parse().map_err(|_| bad("width"))?;
    let height: usize = tokens[2].parse().map_err(|_| bad("height"))?;
    let scale: f32 = tokens[3].parse().map_err(|_| bad("scale"))?;
    check_size(width, height, &path.display().to_string())?;
    let mut raw = vec![0u8; width * height * channels * 4];
    r.read_exact(&mut raw).map_err(|_| {
        bad(&format!(
            "data shorter than {width}×{height}×{channels} floats"
        ))
    })?;
    let mut out = Disparity::new(width, height);
    for y in 0..height {
        let src_row = height - 1 - y;
        for x in 0..width {
            let i = (src_row * width + x) * channels * 4;
            let b = [raw[i], raw[i + 1], raw[i + 2], raw[i + 3]];
            let v = if scale < 0.0 {
                f32::from_le_bytes(b)
            } else {
                f32::from_be_bytes(b)
            };
            out.set(x, y, v);
        }
    }
    out.sanitize();
    Ok(out)
}

/// Writes a little-endian PFM; invalid pixels are written as `inf` (Middlebury convention).
pub fn write_pfm(path: &Path, d: &Disparity) -> Result<()> {
    let mut buf = Vec::with_capacity(d.data.len() * 4 + 32);
    write!(buf, "Pf\n{} {}\n-1\n", d.width, d.height).expect("write to Vec");
    for y in (0..d.height).rev() {
        for x in 0..d.width {
            let v = d.get(x, y);
            let v = if v > 0.0 { v } else { f32::INFINITY };
            buf.extend_from_slice(&v.to_le_bytes());
        }
    }
    std::fs::write(path, buf).map_err(|e| Error::io(path, e))
}

pub fn decode_image(path: &Path) -> Result<image::DynamicImage> {
    image::ImageReader::open(path)
        .map_err(|e| Error::io(path, e))?
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?
        .decode()
        .map_err(|e| Error::format(path, e.to_string()))
}

/// Mask value (255 = obstacle) of a label: in `labels`, or any non-zero label when empty.
#[inline]
pub fn mask_value(label: u16, labels: &[u16]) -> u8 {
    let hit = if labels.is_empty() {
        label != 0
    } else {
        labels.contains(&label)
    };
    if hit {
        255
    } else {
        0
    }
}

/// 4-neighbours of pixel `p` in a `w`×`h` image.
#[inline]
pub fn neighbours4(p: usize, w: usize, h: usize) -> impl Iterator<Item = usize> {
    let (x, y) = (p % w, p / w);
    [
        (x > 0).then(|| p - 1),
        (x + 1 < w).then(|| p + 1),
        (y > 0).then(|| p - w),
        (y + 1 < h).then(|| p + w),
    ]
    .into_iter()
    .flatten()
}

/// Reads a disparity PNG: 16-bit with the given scale, or 8-bit as integer pixels.
pub fn read_png_disparity(path: &Path, scale: PngScale) -> Result<Disparity> {
    let img = decode_image(path)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    check_size(w, h, &path.display().to_string())?;
    let data = match img {
        image::DynamicImage::ImageLuma8(g) => g.into_raw().into_iter().map(f32::from).collect(),
        image::DynamicImage::ImageLuma16(g) => {
            g.into_raw().into_iter().map(|p| scale.decode(p)).collect()
        }
        other => {
            return Err(Error::format(
                path,
                format!(
                    "disparity PNG must be 8- or 16-bit grey, found {:?}",
                    other.color()
                ),
            ))
        }
    };
    Disparity::from_vec(w, h, data)
}

pub fn write_png_disparity(path: &Path, d: &Disparity, scale: PngScale) -> Result<()> {
    let raw: Vec<u16> = d.data.iter().map(|&v| scale.encode(v)).collect();
    let img =
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(d.width as u32, d.height as u32, raw)
            .expect("buffer matches size");
    img.save(path)
        .map_err(|e| Error::format(path, e.to_string()))
}

/// Reads disparity by extension: `.pfm`, or `.png` with `scale` for 16-bit files.
pub fn read_disparity(path: &Path, scale: PngScale) -> Result<Disparity> {
    match ext(path).as_deref() {
        Some("pfm") => read_pfm(path),
        Some("png") => read_png_disparity(path, scale),
        _ => Err(Error::format(
            path,
            "unknown disparity format: expected .pfm or .png",
        )),
    }
}

pub fn write_disparity(path: &Path, d: &Disparity, scale: PngScale) -> Result<()> {
    match ext(path).as_deref() {
        Some("pfm") => write_pfm(path, d),
        Some("png") => write_png_disparity(path, d, scale),
        _ => Err(Error::format(
            path,
            "unknown output format: expected .pfm or .png",
        )),
    }
}

/// Reads a mask PNG. 8-bit: non-zero = obstacle. 16-bit label images: pixels whose label is in
/// `labels` (any non-zero label when `labels` is empty).
pub fn read_mask(path: &Path, labels: &[u16]) -> Result<Mask> {
    let img = decode_image(path)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let pick = |v: u16| mask_value(v, labels);
    let data: Vec<u8> = match img {
        image::DynamicImage::ImageLuma16(g) => g.into_raw().into_iter().map(pick).collect(),
        other => other
            .into_luma8()
            .into_raw()
            .into_iter()
            .map(|v| pick(v as u16))
            .collect(),
    };
    Mask::from_vec(w, h, data)
}

pub fn write_mask_png(path: &Path, m: &Mask) -> Result<()> {
    let img = image::GrayImage::from_raw(m.width as u32, m.height as u32, m.data.clone())
        .expect("buffer matches size");
    img.save(path)
        .map_err(|e| Error::format(path, e.to_string()))
}

fn ext(path: &Path) -> Option<String> {
    path.extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
}

/// Labels the 4-connected regions of `mask` into `label`, resized to the mask (0 outside it,
/// regions numbered from 1 in raster order of their first pixel); returns how many there are.
pub fn label_regions(mask: &Mask, label: &mut Vec<u32>) -> u32 {
    let (w, h) = (mask.width, mask.height);
    label.clear();
    label.resize(w * h, 0);
    let mut n = 0;
    let mut stack = Vec::new();
    for start in 0..w * h {
        if mask.data[start] == 0 || label[start] != 0 {
            continue;
        }
        n += 1;
        label[start] = n;
        stack.push(start);
        while let Some(p) = stack.pop() {
            for q in neighbours4(p, w, h) {
                if mask.data[q] != 0 && label[q] == 0 {
                    label[q] = n;
                    stack.push(q);
                }
            }
        }
    }
    n
}

/// Square dilation by `r` pixels: every pixel with a set pixel within `r` (Chebyshev
/// distance). A row pass with prefix sums, then a column pass.
pub fn dilate(m: &Mask, r: usize) -> Mask {
    let (w, h) = (m.width, m.height);
    // One line of `n` pixels: `set(i)` reads a flag, `out(i)` marks a dilated one.
    fn pass(n: usize, r: usize, set: impl Fn(usize) -> bool, mut out: impl FnMut(usize)) {
        let mut prefix = vec![0u32; n + 1];
        for i in 0..n {
            prefix[i + 1] = prefix[i] + set(i) as u32;
        }
        for i in 0..n {
            if prefix[(i + r + 1).min(n)] > prefix[i.saturating_sub(r)] {
                out(i);
            }
        }
    }
    let mut rows = Mask::new(w, h);
    for y in 0..h {
        let (src, dst) = (
            &m.data[y * w..(y + 1) * w],
            &mut rows.data[y * w..(y + 1) * w],
        );
        pass(w, r, |x| src[x] != 0, |x| dst[x] = 255);
    }
    // The column pass runs down the rows with a count per column of the marked rows within
    // ±r, so it reads memory in order.
    let mut out = Mask::new(w, h);
    let mut count = vec![0u32; w];
    let add = |count: &mut [u32], y: usize, sign: i32| {
        for (c, &v) in count.iter_mut().zip(&rows.data[y * w..(y + 1) * w]) {
            *c = c.wrapping_add_signed(sign * (v != 0) as i32);
        }
    };
    for y in 0..r.min(h) {
        add(&mut count, y, 1);
    }
    for y in 0..h {
        if y + r < h {
            add(&mut count, y + r, 1);
        }
        for (o, &c) in out.data[y * w..(y + 1) * w].iter_mut().zip(&count) {
            if c > 0 {
                *o = 255;
            }
        }
        if y >= r {
            add(&mut count, y - r, -1);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sub_pixel_locking_is_about_one_for_even_values_and_large_for_a_matchers() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut even = Disparity::new(100, 50);
        for v in even.data.iter_mut() {
            *v = rng.random_range(1.0..60.0);
        }
        let k = even.subpixel_locking().unwrap();
        assert!((0.9..1.1).contains(&k), "{k}");
        // A parabola fit pulls sub-pixel values towards whole pixels.
        let mut locked = even.clone();
        for v in locked.data.iter_mut() {
            let (w, f) = (v.floor(), *v - v.floor());
            *v = w + 0.5 + (f - 0.5).signum() * (2.0 * (f - 0.5).abs()).sqrt() * 0.5;
        }
        assert!(locked.subpixel_locking().unwrap() > 2.0);
        // 1/16-px steps (OpenCV's resolution) spread evenly are not locking.
        let mut sixteenths = even.clone();
        for v in sixteenths.data.iter_mut() {
            *v = (*v * 16.0).floor() / 16.0;
        }
        let k = sixteenths.subpixel_locking().unwrap();
        assert!((0.9..1.1).contains(&k), "{k}");
        assert_eq!(Disparity::new(10, 10).subpixel_locking(), None);
    }

    #[test]
    fn dilation_marks_every_pixel_within_r_of_a_set_one_up_to_the_frame_edges() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for (w, h, r) in [(17, 9, 0), (17, 9, 1), (31, 12, 3), (8, 5, 6), (1, 7, 2)] {
            let mut m = Mask::new(w, h);
            for v in m.data.iter_mut() {
                if rng.random_bool(0.04) {
                    *v = 255;
                }
            }
            let d = dilate(&m, r);
            for y in 0..h {
                for x in 0..w {
                    let near = (y.saturating_sub(r)..(y + r + 1).min(h)).any(|yy| {
                        (x.saturating_sub(r)..(x + r + 1).min(w)).any(|xx| m.get(xx, yy) != 0)
                    });
                    assert_eq!(d.get(x, y) != 0, near, "{w}×{h}, r {r}, pixel ({x}, {y})");
                }
            }
        }
    }

    #[test]
    fn png_scales_round_trip_to_1_256_px() {
        for scale in [PngScale::Cityscapes, PngScale::Kitti] {
            for d in [0.0f32, 0.5, 1.0, 17.25, 200.0] {
                let back = scale.decode(scale.encode(d));
                assert!((back - d).abs() <= 1.0 / 512.0, "{scale:?} {d} -> {back}");
            }
        }
        assert_eq!(PngScale::Cityscapes.decode(1), 0.0);
        assert_eq!(PngScale::Kitti.decode(256), 1.0);
    }

    #[test]
    fn pfm_round_trip_keeps_orientation_and_invalid() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.pfm");
        let mut d = Disparity::new(3, 2);
        d.set(0, 0, 1.0);
        d.set(2, 1, 2.5);
        write_pfm(&p, &d).unwrap();
        let back = read_pfm(&p).unwrap();
        assert_eq!(back, d);
    }

    #[test]
    fn pfm_with_huge_header_is_refused_before_allocating() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("huge.pfm");
        std::fs::write(&p, b"Pf\n20000 20000\n-1\n\0\0\0\0").unwrap();
        let err = read_pfm(&p).unwrap_err().to_string();
        assert!(err.contains("exceeds the limit"), "{err}");
    }

    #[test]
    fn sanitize_maps_nan_inf_negative_to_invalid() {
        let mut d = Disparity::from_vec(
            6,
            1,
            vec![f32::NAN, f32::INFINITY, -2.0, 3.0, f32::MAX, 6.5],
        )
        .unwrap();
        d.sanitize();
        assert_eq!(d.data, vec![0.0, 0.0, 0.0, 3.0, 0.0, 0.0]);
    }
}
