//! Grey levels of a camera image, the matcher's input.

use crate::disparity::Grid;

/// Grey levels at 16 bits (8-bit images are scaled by 257, so both use the full range).
pub type Grey = Grid<u16>;

/// ITU-R BT.601 luma of RGB samples, in the samples' own range.
#[inline]
pub fn luma(r: u32, g: u32, b: u32) -> u32 {
    (299 * r + 587 * g + 114 * b + 500) / 1000
}

/// Grey image of a decoded `image` crate picture (any colour type).
pub fn from_dynamic(img: &image::DynamicImage) -> Grey {
    let g = img.to_luma16();
    let (w, h) = (g.width() as usize, g.height() as usize);
    Grid {
        width: w,
        height: h,
        data: g.into_raw(),
    }
}

/// Reads an image file (PNG, JPEG) as grey levels.
pub fn read(path: &std::path::Path) -> crate::Result<Grey> {
    let img = crate::disparity::decode_image(path)?;
    crate::disparity::check_size(
        img.width() as usize,
        img.height() as usize,
        &path.display().to_string(),
    )?;
    Ok(from_dynamic(&img))
}

/// The high byte of each grey level, one byte a pixel.
pub fn to_u8(img: &Grey) -> Vec<u8> {
    img.data.iter().map(|&v| (v >> 8) as u8).collect()
}

/// Writes an 8-bit grey PNG.
pub fn write_png8(path: &std::path::Path, img: &Grey) -> crate::Result<()> {
    image::GrayImage::from_raw(img.width as u32, img.height as u32, to_u8(img))
        .expect("size matches")
        .save(path)
        .map_err(|e| crate::Error::format(path, e.to_string()))
}
