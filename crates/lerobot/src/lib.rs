//! LeRobot datasets in and out of vpdd episode datasets.
//!
//! LeRobot (huggingface/lerobot) keeps a dataset as `meta/info.json` (fps,
//! features, path templates), Parquet tables of per-frame values and tasks,
//! and one MP4 stream per camera. Two layouts are read:
//!
//! - **v3.0**: `data/chunk-XXX/file-YYY.parquet` with many episodes per file,
//!   `meta/episodes/chunk-XXX/file-YYY.parquet` (one row per episode: its
//!   data file, its row range, and per camera the video file and the time span
//!   inside it), `meta/tasks.parquet` (task strings as the pandas index), and
//!   `videos/<key>/chunk-XXX/file-YYY.mp4` holding episodes back to back;
//! - **v2.1**: one Parquet file and one MP4 per episode
//!   (`data/chunk-XXX/episode_NNNNNN.parquet`), `meta/episodes.jsonl`,
//!   `meta/tasks.jsonl`.
//!
//! v3.0 is written. A LeRobot row is one frame with the action taken there;
//! a vpdd episode has one frame more than actions. Export writes every frame
//! and repeats the last action on the last one; import drops each episode's
//! last action, so a vpdd → LeRobot → vpdd round trip gives the same frames
//! (exactly, with the lossless codec) and the same actions. vpdd's own
//! per-episode facts (task name, seed, success, slot) travel as extra
//! `vpdd/*` columns of the episodes table, which LeRobot ignores.

mod columns;
mod export;
mod import;
pub mod video;

use std::path::PathBuf;

pub use export::export;
pub use import::import;
pub use video::VideoCodec;

/// The frames per second vpdd's Meta-World demos are stepped at (its control rate).
pub const META_WORLD_FPS: u32 = 80;

/// How `import` reads a LeRobot dataset.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// The camera feature (`observation.images.front`); default: the only one, or the first.
    pub camera: Option<String>,
    /// The action feature.
    pub action: String,
    /// A feature to keep as proprioception (`observation.state`), or none.
    pub state: Option<String>,
    /// Frames are scaled and centre-cropped to this square size.
    pub frame_size: u32,
    pub ffmpeg: PathBuf,
    /// The vpdd task name of an instruction (Meta-World's name where it is one of its instructions).
    pub task_of: fn(&str) -> String,
}

/// How `export` writes one.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    pub fps: u32,
    pub codec: VideoCodec,
    pub robot_type: String,
    pub ffmpeg: PathBuf,
}

const DATA_FILE: &str = "data/chunk-000/file-000.parquet";
const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";

fn camera_key(camera: &str) -> String {
    format!("observation.images.{camera}")
}
