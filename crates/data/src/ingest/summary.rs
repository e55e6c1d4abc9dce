//! What an ingestion did: counts, the files it could not (fully) read, and
//! `ingest-report.json`.

use super::{IngestError, VideoStatus, REPORT_FILE, VIDEO_EXTENSIONS};
use crate::atomic;
use crate::episodes::DatasetError;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Default)]
pub struct IngestSummary {
    /// Video files found.
    pub videos: usize,
    /// Of those, fully recorded by an earlier, interrupted run.
    pub already_done: usize,
    pub read: usize,
    /// Files that were unreadable or damaged, with ffmpeg's reason.
    pub problems: Vec<(PathBuf, VideoStatus)>,
    pub frames_decoded: u64,
    pub frames_written: u64,
    pub clips_kept: u64,
    pub clips_dropped: u64,
    pub episodes_written: u64,
    /// Files under the folder with other extensions (not tried).
    pub other_files: usize,
    /// Captions that name no video.
    pub unused_captions: usize,
    pub seconds: f64,
}

impl IngestSummary {
    pub fn report(&self) -> String {
        let mut s = format!(
            "{} videos: {} read, {} unreadable, {} damaged{}; {} frames decoded ({:.0}/s), {} clips kept, {} dropped as static; {} episodes, {} frames written",
            self.videos,
            self.read,
            self.problems.iter().filter(|p| matches!(p.1, VideoStatus::Unreadable(_))).count(),
            self.problems.iter().filter(|p| matches!(p.1, VideoStatus::Damaged(_))).count(),
            if self.already_done > 0 { format!(", {} done by an earlier run", self.already_done) } else { String::new() },
            self.frames_decoded,
            self.frames_decoded as f64 / self.seconds.max(1e-9),
            self.clips_kept,
            self.clips_dropped,
            self.episodes_written,
            self.frames_written,
        );
        for (path, status) in &self.problems {
            match status {
                VideoStatus::Unreadable(why) => s += &format!("\n  unreadable, skipped: {}: {why}", path.display()),
                VideoStatus::Damaged(why) => s += &format!("\n  damaged, frames before the error kept: {}: {why}", path.display()),
                VideoStatus::Read => {}
            }
        }
        if self.other_files > 0 {
            s += &format!("\n  {} files with other extensions ignored (videos are {})", self.other_files, VIDEO_EXTENSIONS.join(", "));
        }
        if self.unused_captions > 0 {
            s += &format!("\n  {} captions name no video", self.unused_captions);
        }
        s
    }
}

impl IngestSummary {
    /// Counts what became of the video at `path`.
    pub(super) fn record(&mut self, path: &Path, status: VideoStatus, frames: u64, kept: u64, dropped: u64) {
        self.frames_decoded += frames;
        self.clips_kept += kept;
        self.clips_dropped += dropped;
        match status {
            VideoStatus::Read => self.read += 1,
            VideoStatus::Damaged(_) => {
                self.read += 1;
                self.problems.push((path.to_path_buf(), status));
            }
            VideoStatus::Unreadable(_) => self.problems.push((path.to_path_buf(), status)),
        }
    }
}

/// `ingest-report.json`: the counts and the files that were not (fully) read,
/// written before the dataset is marked complete.
pub(super) fn write_report(dir: &Path, s: &IngestSummary) -> Result<(), IngestError> {
    let problems: Vec<serde_json::Value> = s
        .problems
        .iter()
        .map(|(path, status)| {
            let (kind, why) = match status {
                VideoStatus::Unreadable(w) => ("unreadable", w.as_str()),
                VideoStatus::Damaged(w) => ("damaged", w.as_str()),
                VideoStatus::Read => ("read", ""),
            };
            serde_json::json!({ "path": path.display().to_string(), "status": kind, "error": why })
        })
        .collect();
    let json = serde_json::json!({
        "videos": s.videos,
        "already_done": s.already_done,
        "read": s.read,
        "frames_decoded": s.frames_decoded,
        "frames_written": s.frames_written,
        "clips_kept": s.clips_kept,
        "clips_dropped": s.clips_dropped,
        "episodes_written": s.episodes_written,
        "problems": problems,
    });
    let path = dir.join(REPORT_FILE);
    atomic::write(&path, &serde_json::to_vec_pretty(&json).expect("report serialises"))
        .map_err(|source| DatasetError::Io { path: path.display().to_string(), source }.into())
}
