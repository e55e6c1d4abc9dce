//! Pictures a person can look at: contact sheets (PNG) and clips (GIF).

use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, ImageFormat, RgbImage, RgbaImage};
use std::io::Cursor;
use std::path::Path;

/// Frames `n × size × size × 3` (u8, row-major) as images.
pub fn frames_to_images(frames: &[u8], size: u32) -> Vec<RgbImage> {
    let bytes = (size * size * 3) as usize;
    frames.chunks_exact(bytes).map(|f| RgbImage::from_raw(size, size, f.to_vec()).expect("frame size")).collect()
}

/// A grid of images, `cols` wide, with a 2-pixel white gutter.
pub fn grid(images: &[RgbImage], cols: usize) -> RgbImage {
    let cols = cols.clamp(1, images.len().max(1));
    let rows = images.len().div_ceil(cols).max(1);
    let (w, h) = images.first().map(|i| i.dimensions()).unwrap_or((1, 1));
    let gap = 2;
    let mut sheet = RgbImage::from_pixel(cols as u32 * (w + gap) + gap, rows as u32 * (h + gap) + gap, image::Rgb([255, 255, 255]));
    for (i, img) in images.iter().enumerate() {
        let (x, y) = ((i % cols) as u32 * (w + gap) + gap, (i / cols) as u32 * (h + gap) + gap);
        image::imageops::replace(&mut sheet, img, x as i64, y as i64);
    }
    sheet
}

/// Nearest-neighbour upscaling, so that 32×32 frames are visible.
pub fn upscale(img: &RgbImage, factor: u32) -> RgbImage {
    image::imageops::resize(img, img.width() * factor, img.height() * factor, image::imageops::FilterType::Nearest)
}

pub fn save_png(img: &RgbImage, path: &Path) -> std::io::Result<()> {
    let mut buf = Cursor::new(Vec::new());
    img.write_to(&mut buf, ImageFormat::Png).map_err(std::io::Error::other)?;
    crate::atomic::write(path, buf.get_ref())
}

/// An animated, looping GIF of `images` at `fps`.
pub fn save_gif(images: &[RgbImage], fps: u32, path: &Path) -> std::io::Result<()> {
    let mut buf = Vec::new();
    {
        let mut enc = GifEncoder::new_with_speed(&mut buf, 10);
        enc.set_repeat(Repeat::Infinite).map_err(std::io::Error::other)?;
        let delay = Delay::from_numer_denom_ms(1000, fps.max(1));
        for img in images {
            let rgba: RgbaImage = image::DynamicImage::ImageRgb8(img.clone()).to_rgba8();
            enc.encode_frame(Frame::from_parts(rgba, 0, 0, delay)).map_err(std::io::Error::other)?;
        }
    }
    crate::atomic::write(path, &buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_and_gif_decode_back() {
        let frames: Vec<u8> = (0..3 * 8 * 8 * 3).map(|i| (i * 5) as u8).collect();
        let imgs = frames_to_images(&frames, 8);
        assert_eq!(imgs.len(), 3);
        let sheet = grid(&imgs, 2);
        assert_eq!(sheet.dimensions(), (2 * 10 + 2, 2 * 10 + 2));
        assert_eq!(sheet.get_pixel(2, 2), imgs[0].get_pixel(0, 0));
        let dir = std::env::temp_dir().join(format!("vpdd-vis-{}", std::process::id()));
        save_png(&sheet, &dir.join("s.png")).unwrap();
        let back = image::open(dir.join("s.png")).unwrap().to_rgb8();
        assert_eq!(back, sheet);
        save_gif(&imgs, 10, &dir.join("c.gif")).unwrap();
        let gif = image::open(dir.join("c.gif")).unwrap();
        assert_eq!((gif.width(), gif.height()), (8, 8));
        std::fs::remove_dir_all(dir).unwrap();
    }
}
