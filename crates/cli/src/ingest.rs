//! `vpdd ingest videos DIR`: actionless (human) videos to a clip dataset.

use anyhow::Result;
use clap::{Args, Subcommand};
use std::path::PathBuf;
use vpdd_data::ingest::{ingest_videos, IngestOptions, DEFAULT_INSTRUCTION, DEFAULT_STATIC_THRESHOLD};

#[derive(Subcommand, Debug)]
pub enum IngestCommand {
    /// Every video under DIR (mp4, webm, avi, mkv), decoded by ffmpeg, resized and centre-cropped, cut into
    /// 4-frame clips every 8 frames, near-static clips dropped; written as an actionless episode dataset.
    Videos(IngestArgs),
}

#[derive(Args, Debug)]
pub struct IngestArgs {
    /// A folder searched recursively for videos, or one video file.
    dir: PathBuf,
    /// Output dataset folder (an unfinished one made with the same settings is resumed).
    #[arg(long)]
    out: PathBuf,
    /// Config (file or preset) whose [data] section gives the frame size and clip length.
    #[arg(long, default_value = vpdd_config::DEFAULT_PRESET)]
    config: String,
    /// Frame size in pixels (square; default: the config's).
    #[arg(long)]
    size: Option<u32>,
    /// Frames from one clip's start to the next (paper: 8).
    #[arg(long, default_value_t = 8)]
    stride: usize,
    /// Drop clips whose mean frame-to-frame change is below this (intensity levels of 255).
    #[arg(long, default_value_t = DEFAULT_STATIC_THRESHOLD)]
    static_threshold: f32,
    /// Resample every video to this frame rate first (default: its own frames).
    #[arg(long)]
    fps: Option<f64>,
    /// A JSON object from video (path relative to DIR, file name or stem) to its instruction.
    #[arg(long)]
    captions: Option<PathBuf>,
    /// The instruction of a video without a caption.
    #[arg(long, default_value = DEFAULT_INSTRUCTION)]
    instruction: String,
    /// Longest run of clips in one episode.
    #[arg(long, default_value_t = 64)]
    max_episode_clips: usize,
    /// Videos decoded at once (default: one per core).
    #[arg(long)]
    jobs: Option<usize>,
}

impl IngestCommand {
    pub fn run(self) -> Result<()> {
        let Self::Videos(a) = self;
        let config = crate::commands::load_config(&a.config)?;
        let mut o = IngestOptions::from_config(&config, a.dir, a.out);
        o.frame_size = a.size.unwrap_or(o.frame_size);
        o.clip_stride = a.stride;
        o.static_threshold = a.static_threshold;
        o.fps = a.fps;
        o.captions = a.captions;
        o.default_instruction = a.instruction;
        o.max_episode_clips = a.max_episode_clips;
        o.jobs = a.jobs.unwrap_or(o.jobs);
        o.progress = true;
        anyhow::ensure!(o.frame_size >= 8, "--size must be at least 8");
        anyhow::ensure!(o.static_threshold.is_finite() && o.static_threshold >= 0.0, "--static-threshold must be a non-negative number");
        anyhow::ensure!(o.fps.is_none_or(|f| f.is_finite() && f > 0.0), "--fps must be a positive number");
        anyhow::ensure!(o.max_episode_clips >= 1 && o.jobs >= 1, "--max-episode-clips and --jobs must be at least 1");
        anyhow::ensure!(!o.default_instruction.trim().is_empty(), "--instruction must not be empty");
        let summary = ingest_videos(&o)?;
        println!("{}", summary.report());
        println!("wrote {} in {:.1} s", o.out.display(), summary.seconds);
        Ok(())
    }
}
