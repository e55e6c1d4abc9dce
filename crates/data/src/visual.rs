//! Pictures a person can look at: contact sheets (PNG) and clips (GIF, and
//! MP4 through the `ffmpeg` program that ingestion uses).

use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, ImageFormat, RgbImage, RgbaImage};
use std::io::Cursor;
use std::path::Path;

/// Frames `n × (views · size) × size × 3` (u8, row-major: each frame its
/// views stacked top to bottom) as images `size` wide, `views · size` high.
pub fn frames_to_images(frames: &[u8], size: u32, views: u32) -> Vec<RgbImage> {
    let height = views * size;
    let bytes = (height * size * 3) as usize;
    frames.chunks_exact(bytes).map(|f| RgbImage::from_raw(size, height, f.to_vec()).expect("frame size")).collect()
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

/// The ffmpeg program: `$VPDD_FFMPEG`, else `ffmpeg` on the PATH.
pub fn ffmpeg_program() -> std::path::PathBuf {
    std::env::var_os("VPDD_FFMPEG").map(std::path::PathBuf::from).unwrap_or_else(|| "ffmpeg".into())
}

/// An H.264 MP4 of `images` (all one size) at `fps`, written through
/// `ffmpeg` (frames piped in raw) to a temporary file renamed into place.
/// Odd sizes are padded by a pixel, as yuv420p needs even ones.
pub fn save_mp4(images: &[RgbImage], fps: u32, path: &Path) -> std::io::Result<()> {
    use std::io::Write;
    let (w, h) = images.first().map(|i| i.dimensions()).ok_or_else(|| std::io::Error::other("an mp4 needs at least one frame"))?;
    if images.iter().any(|i| i.dimensions() != (w, h)) {
        return Err(std::io::Error::other("the frames of an mp4 must all be one size"));
    }
    let tmp = crate::atomic::temp_path(path);
    let mut child = std::process::Command::new(ffmpeg_program())
        .args([
            "-v",
            "error",
            "-y",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "-s",
            &format!("{w}x{h}"),
            "-r",
            &fps.max(1).to_string(),
            "-i",
            "-",
        ])
        .args([
            "-vf",
            "pad=ceil(iw/2)*2:ceil(ih/2)*2",
            "-c:v",
            "libx264",
            "-crf",
            "15",
            "-pix_fmt",
            "yuv420p",
            "-movflags",
            "+faststart",
            "-f",
            "mp4",
        ])
        .arg(&tmp)
        .stdin(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .map_err(|e| std::io::Error::new(e.kind(), format!("cannot run {} for {}: {e}", ffmpeg_program().display(), path.display())))?;
    let mut stdin = child.stdin.take().expect("piped");
    let fed: std::io::Result<()> = images.iter().try_for_each(|i| stdin.write_all(i.as_raw()));
    drop(stdin);
    let out = child.wait_with_output()?;
    if let Err(e) = fed.and_then(|_| {
        if out.status.success() {
            Ok(())
        } else {
            Err(std::io::Error::other(String::from_utf8_lossy(&out.stderr).trim().to_string()))
        }
    }) {
        let _ = std::fs::remove_file(&tmp);
        return Err(std::io::Error::new(e.kind(), format!("ffmpeg could not write {}: {e}", path.display())));
    }
    std::fs::rename(&tmp, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_and_gif_decode_back() {
        let frames: Vec<u8> = (0..3 * 8 * 8 * 3).map(|i| (i * 5) as u8).collect();
        let imgs = frames_to_images(&frames, 8, 1);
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

    /// Frames of an odd size, blocky like the upscaled rollouts, come back
    /// from the MP4 (decoded by ffmpeg again) padded to even, in order, close
    /// to what went in (yuv420p halves the colour resolution).
    #[test]
    fn mp4_decodes_back_to_the_frames() {
        let (w, h) = (33u32, 17u32);
        let imgs: Vec<RgbImage> = (0..6u32)
            .map(|t| RgbImage::from_fn(w, h, |x, y| image::Rgb([(x / 2 * 14) as u8, (y / 2 * 28) as u8, (t * 40) as u8])))
            .collect();
        let dir = std::env::temp_dir().join(format!("vpdd-mp4-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("c.mp4");
        save_mp4(&imgs, 10, &path).unwrap();
        let out = std::process::Command::new(ffmpeg_program())
            .args(["-v", "error", "-i"])
            .arg(&path)
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let (pw, ph) = (w + 1, h + 1);
        let frames: Vec<&[u8]> = out.stdout.chunks((pw * ph * 3) as usize).collect();
        assert_eq!(frames.len(), 6, "{} bytes", out.stdout.len());
        for (t, (f, img)) in frames.iter().zip(&imgs).enumerate() {
            let mut err = 0.0;
            for (x, y, p) in img.enumerate_pixels() {
                let at = ((y * pw + x) * 3) as usize;
                err += (0..3).map(|c| (f[at + c] as f64 - p[c] as f64).abs()).sum::<f64>();
            }
            let mean = err / (w * h * 3) as f64;
            assert!(mean < 6.0, "frame {t}: mean error {mean:.1}");
        }
        // No frames, or frames of two sizes, are errors that leave no file.
        assert!(save_mp4(&[], 10, &dir.join("none.mp4")).is_err());
        assert!(save_mp4(&[imgs[0].clone(), RgbImage::new(4, 4)], 10, &dir.join("mixed.mp4")).is_err());
        assert!(!dir.join("none.mp4").exists() && !dir.join("mixed.mp4").exists());
        std::fs::remove_dir_all(dir).unwrap();
    }
}
