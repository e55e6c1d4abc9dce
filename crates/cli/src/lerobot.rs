//! `vpdd dataset import lerobot` and `vpdd dataset export lerobot`.

use anyhow::Result;
use clap::{Args, Subcommand};
use std::path::PathBuf;
use vpdd_lerobot::{ExportOptions, ImportOptions, VideoCodec};

#[derive(Subcommand, Debug)]
pub enum ImportCommand {
    /// A LeRobot dataset (codebase v3.0 or v2.1) as a vpdd episode dataset: frames from the camera's
    /// mp4 files (or image column), actions and state from the data tables, the task as instruction.
    Lerobot(ImportArgs),
}

#[derive(Subcommand, Debug)]
pub enum ExportCommand {
    /// A vpdd episode dataset as a LeRobot v3.0 dataset (data and episode tables, tasks, stats, mp4).
    Lerobot(ExportArgs),
}

#[derive(Args, Debug)]
pub struct ImportArgs {
    /// The LeRobot dataset's folder (the one holding meta/info.json).
    dir: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// The camera feature to take frames from (default: the first video or image feature).
    #[arg(long)]
    camera: Option<String>,
    /// The action feature.
    #[arg(long, default_value = "action")]
    action: String,
    /// A vector feature to keep as proprioception, e.g. observation.state (default: none).
    #[arg(long)]
    state: Option<String>,
    /// Frames are scaled and centre-cropped to this config's data.frame_size.
    #[arg(long, default_value = vpdd_config::DEFAULT_PRESET)]
    config: String,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// The vpdd episode dataset.
    dir: PathBuf,
    /// The LeRobot dataset's folder (new).
    #[arg(long)]
    out: PathBuf,
    /// Frames per second recorded in the dataset (Meta-World steps at 80).
    #[arg(long, default_value_t = vpdd_lerobot::META_WORLD_FPS)]
    fps: u32,
    /// `h264` (yuv420p, what players read) or `lossless` (H.264 over RGB at quantiser 0: bit-exact).
    #[arg(long, default_value = "h264")]
    codec: String,
    #[arg(long, default_value = "sawyer")]
    robot_type: String,
}

/// Meta-World's task name for its instructions; any other instruction names its own task.
fn task_of(instruction: &str) -> String {
    vpdd_sim::tasks::task_of_instruction(instruction).map(str::to_string).unwrap_or_else(|| instruction.to_string())
}

impl ImportArgs {
    pub fn run(self) -> Result<()> {
        let config = crate::commands::load_config(&self.config)?;
        let opts = ImportOptions {
            camera: self.camera,
            action: self.action,
            state: self.state,
            frame_size: config.data.frame_size,
            ffmpeg: vpdd_data::visual::ffmpeg_program(),
            task_of,
        };
        let meta = vpdd_lerobot::import(&self.dir, &self.out, &opts)?;
        let frames: u64 = meta.episodes.iter().map(|e| e.length as u64 + 1).sum();
        println!(
            "imported {} episodes ({frames} frames, {}×{} from {}) of tasks {} into {}",
            meta.episodes.len(),
            meta.spec.frame_size,
            meta.spec.frame_size,
            meta.spec.camera,
            meta.spec.tasks.join(", "),
            self.out.display()
        );
        Ok(())
    }
}

impl ExportArgs {
    pub fn run(self) -> Result<()> {
        let codec = match self.codec.as_str() {
            "h264" => VideoCodec::H264,
            "lossless" => VideoCodec::Lossless,
            other => anyhow::bail!("--codec is `h264` or `lossless`, not `{other}`"),
        };
        let ds = vpdd_data::EpisodeDataset::open(&self.dir)?;
        let opts = ExportOptions { fps: self.fps, codec, robot_type: self.robot_type, ffmpeg: vpdd_data::visual::ffmpeg_program() };
        vpdd_lerobot::export(&ds, &self.out, &opts)?;
        println!("wrote {} episodes as LeRobot v3.0 in {}", ds.len(), self.out.display());
        Ok(())
    }
}
