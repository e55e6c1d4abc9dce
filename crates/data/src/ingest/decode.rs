//! One video through ffmpeg: raw RGB frames read one at a time, cut into
//! episodes, sent to the writer with what became of the file.

use super::cutter::ClipCutter;
use super::{IngestError, IngestOptions, VideoStatus, TASK};
use crate::episodes::Episode;
use std::io::Read;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::SyncSender;

/// ffmpeg's arguments that decode the first video stream of `path` to raw
/// `size`×`size` RGB on stdout. Frames are scaled (shorter side to `size`, area
/// averaging, so downscaling does not alias) and centre-cropped, unless
/// `source` says they are that size already (then they pass untouched, so a
/// lossless video round-trips byte for byte). Without `fps`, decoded frames
/// pass through as they are (the rawvideo muxer would otherwise duplicate
/// frames of variable-rate files to a constant rate).
pub fn ffmpeg_args(path: &Path, size: u32, fps: Option<f64>, threads: usize, source: Option<(u32, u32)>) -> Vec<std::ffi::OsString> {
    let mut filters: Vec<String> = fps.map(|f| format!("fps={f}")).into_iter().collect();
    if source != Some((size, size)) {
        filters.push(format!("scale={size}:{size}:force_original_aspect_ratio=increase:flags=area,crop={size}:{size}"));
    }
    let mut args: Vec<std::ffi::OsString> =
        ["-nostdin", "-hide_banner", "-v", "error", "-threads", &threads.to_string(), "-i"].map(Into::into).into();
    args.push(path.into());
    args.extend(["-map", "0:v:0", "-an", "-sn", "-dn"].map(Into::into));
    if !filters.is_empty() {
        args.extend(["-vf".into(), filters.join(",").into()]);
    }
    if fps.is_none() {
        args.extend(["-fps_mode", "passthrough"].map(Into::into));
    }
    args.extend(["-pix_fmt", "rgb24", "-f", "rawvideo", "pipe:1"].map(Into::into));
    args
}

/// Checks that the decoder runs at all, so a missing ffmpeg is one error up
/// front rather than every video reported unreadable.
pub fn check_ffmpeg(ffmpeg: &Path) -> Result<(), IngestError> {
    match Command::new(ffmpeg).arg("-version").stdout(Stdio::null()).stderr(Stdio::null()).status() {
        Ok(s) if s.success() => Ok(()),
        Ok(s) => Err(IngestError::Ffmpeg(format!("`{} -version` failed ({s})", ffmpeg.display()))),
        Err(e) => Err(IngestError::Ffmpeg(format!(
            "cannot run the video decoder `{}` ({e}); install ffmpeg (scripts/setup.sh does) or set VPDD_FFMPEG",
            ffmpeg.display()
        ))),
    }
}

/// What a decoder thread sends the writer, in order, for one video.
pub(super) enum Event {
    Episode(Episode),
    Done { status: VideoStatus, frames: u64, kept: u64, dropped: u64 },
}

/// Kills the child when dropped, so an abandoned decode never lingers.
struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

pub(super) struct Job<'a> {
    pub(super) opts: &'a IngestOptions,
    pub(super) slot: u32,
    pub(super) path: &'a Path,
    pub(super) instruction: &'a str,
    pub(super) first_frame: usize,
    pub(super) threads: usize,
}

/// Decodes one video and sends its episodes, then a `Done`. Returns early if
/// the writer has gone.
pub(super) fn decode_video(job: &Job, out: &SyncSender<Event>) {
    let opts = job.opts;
    let size = opts.frame_size as usize;
    let frame_bytes = size * size * 3;
    let child = Command::new(&opts.ffmpeg)
        .args(ffmpeg_args(job.path, opts.frame_size, opts.fps, job.threads, None))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn();
    let mut child = match child {
        Ok(c) => KillOnDrop(c),
        Err(e) => {
            let status = VideoStatus::Unreadable(format!("cannot start {}: {e}", opts.ffmpeg.display()));
            let _ = out.send(Event::Done { status, frames: 0, kept: 0, dropped: 0 });
            return;
        }
    };
    let errors = last_error_line(child.0.stderr.take().expect("piped"));
    let mut stdout = child.0.stdout.take().expect("piped");
    let mut cutter =
        ClipCutter::new(frame_bytes, opts.clip_frames, opts.clip_stride, opts.static_threshold, opts.max_episode_clips, job.first_frame);
    let mut frame = vec![0u8; frame_bytes];
    let mut frames = 0u64;
    let episode = |(start, frames): (usize, Vec<u8>)| {
        Event::Episode(Episode {
            task: TASK.into(),
            instruction: job.instruction.into(),
            slot: job.slot,
            seed: start as u64,
            success: true,
            frames,
            actions: vec![],
            proprio: vec![],
        })
    };
    // A partial last frame (a stream cut short) is dropped.
    while stdout.read_exact(&mut frame).is_ok() {
        frames += 1;
        if let Some(ep) = cutter.push(&frame) {
            if out.send(episode(ep)).is_err() {
                return;
            }
        }
    }
    drop(stdout);
    let exit = child.0.wait();
    let last_error = errors.join().unwrap_or_default();
    let (kept, dropped) = (cutter.kept, cutter.dropped);
    if let Some(ep) = cutter.finish() {
        if out.send(episode(ep)).is_err() {
            return;
        }
    }
    let status = video_status(exit, last_error, frames);
    let _ = out.send(Event::Done { status, frames, kept, dropped });
}

/// What became of a video, from ffmpeg's exit, the last line it printed and
/// the frames read.
fn video_status(exit: std::io::Result<std::process::ExitStatus>, last_error: String, frames: u64) -> VideoStatus {
    // At `-v error` whatever ffmpeg prints is an error: a decoder that hit
    // corrupt data may still exit 0.
    let failed = match exit {
        Ok(s) if s.success() && last_error.is_empty() => None,
        Ok(s) if s.success() => Some(last_error),
        Ok(s) => Some(if last_error.is_empty() { format!("ffmpeg {s}") } else { last_error }),
        Err(e) => Some(e.to_string()),
    };
    match failed {
        None if frames > 0 => VideoStatus::Read,
        None => VideoStatus::Unreadable("no video frames".into()),
        Some(why) if frames == 0 => VideoStatus::Unreadable(why),
        Some(why) => VideoStatus::Damaged(format!("{why} (after {frames} frames)")),
    }
}

/// ffmpeg may write many errors for a damaged file: they are drained on a
/// thread, so that a full stderr pipe never stalls the frames, keeping the
/// last non-empty line.
fn last_error_line(mut stderr: std::process::ChildStderr) -> std::thread::JoinHandle<String> {
    std::thread::spawn(move || {
        let mut text = Vec::new();
        let _ = stderr.read_to_end(&mut text);
        let text = String::from_utf8_lossy(&text);
        text.lines().map(str::trim).filter(|l| !l.is_empty()).last().unwrap_or("").to_string()
    })
}
