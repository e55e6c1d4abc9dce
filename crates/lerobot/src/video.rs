//! LeRobot's camera streams through the `ffmpeg` program: decoding a file to
//! square RGB frames, and encoding frames as one constant-rate MP4.

use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

/// How exported videos are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum VideoCodec {
    /// H.264 in yuv420p (what every player and LeRobot's decoders read).
    #[default]
    H264,
    /// H.264 over RGB at quantiser 0: bit-exact frames, larger files.
    Lossless,
}

/// Every frame of `path` as `size`×`size` RGB: frames of another size are
/// scaled (shorter side to `size`, area averaging) and centre-cropped as
/// ingestion does; frames already that size pass untouched.
pub fn decode(ffmpeg: &Path, path: &Path, width: u32, height: u32, size: u32) -> Result<Vec<u8>> {
    let out = Command::new(ffmpeg)
        .args(vpdd_data::ingest::ffmpeg_args(path, size, None, 0, Some((width, height))))
        .stderr(Stdio::piped())
        .output()
        .with_context(|| format!("cannot run {} to decode {}", ffmpeg.display(), path.display()))?;
    if !out.status.success() {
        bail!("{}: ffmpeg cannot decode it: {}", path.display(), String::from_utf8_lossy(&out.stderr).lines().next().unwrap_or(""));
    }
    let frame = (size * size * 3) as usize;
    if out.stdout.len() % frame != 0 {
        bail!("{}: decoded {} bytes, not a whole number of {size}×{size} frames", path.display(), out.stdout.len());
    }
    Ok(out.stdout)
}

/// `frames` (`n × size × size × 3`) as an MP4 at `fps`, written to a
/// temporary name and renamed into place.
pub fn encode(ffmpeg: &Path, frames: &[u8], size: u32, fps: u32, codec: VideoCodec, path: &Path) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    }
    let tmp = vpdd_data::atomic::temp_path(path);
    let mut c = Command::new(ffmpeg);
    c.args(["-nostdin", "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", &format!("{size}x{size}")]).args([
        "-r",
        &fps.to_string(),
        "-i",
        "pipe:0",
    ]);
    match codec {
        VideoCodec::H264 => c.args(["-c:v", "libx264", "-crf", "18", "-pix_fmt", "yuv420p", "-g", "2"]),
        VideoCodec::Lossless => c.args(["-c:v", "libx264rgb", "-qp", "0", "-pix_fmt", "rgb24"]),
    };
    let mut child = c
        .args(["-movflags", "+faststart", "-f", "mp4"])
        .arg(&tmp)
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("cannot run {} to encode {}", ffmpeg.display(), path.display()))?;
    let mut stdin = child.stdin.take().expect("piped");
    let fed = stdin.write_all(frames);
    drop(stdin);
    let out = child.wait_with_output()?;
    if fed.is_err() || !out.status.success() {
        let _ = std::fs::remove_file(&tmp);
        bail!("{}: ffmpeg could not encode it: {}", path.display(), String::from_utf8_lossy(&out.stderr).lines().next().unwrap_or(""));
    }
    std::fs::rename(&tmp, path).with_context(|| format!("{}: cannot rename into place", path.display()))
}
