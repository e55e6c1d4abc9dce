//! Episode datasets: robot demos (frames + actions) on disk.
//!
//! A dataset is a folder:
//! - `meta.json`: schema version, producer, frame size, camera, tasks, action
//!   dims and bounds, one record per episode (task, instruction, seed,
//!   success, length, shard, offset), and `complete`;
//! - `shard-NNNNN.safetensors`: whole episodes back to back, `frames` u8
//!   `[steps + episodes, views · size, size, 3]` (a multi-view frame is
//!   its views stacked top to bottom), `actions` f32 `[steps, dims]` and,
//!   for datasets with proprioception, `proprio` f32 `[steps + episodes, P]`
//!   (the robot's own state at each frame).
//!
//! An episode of T actions has T + 1 frames: frame t is what the robot saw
//! before action t, frame T what it saw at the end. Actionless videos (human
//! clips, `action_dims = 0`) keep the same layout: an episode of F frames has
//! `length = F - 1` and its `actions` array is `[steps, 0]`, so readers of
//! frames never need to know whether actions exist. Shards are written
//! atomically before `meta.json` names them, and `meta.json` says `complete`
//! only once the writer finished, so an interrupted writer never leaves a
//! dataset that looks complete, and a new writer can resume it.

use crate::atomic;
use memmap2::Mmap;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use thiserror::Error;

pub const SCHEMA_VERSION: u32 = 1;

#[derive(Debug, Error)]
pub enum DatasetError {
    #[error("dataset {path}: {reason}")]
    Invalid { path: String, reason: String },
    #[error("dataset {path}: {source}")]
    Io { path: String, source: std::io::Error },
}

pub(crate) fn invalid(path: &Path, reason: impl Into<String>) -> DatasetError {
    DatasetError::Invalid { path: path.display().to_string(), reason: reason.into() }
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io { path: path.display().to_string(), source }
}

/// What a dataset holds, fixed when it is created.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    /// What made it, e.g. `vpdd collect metaworld`.
    pub producer: String,
    /// Each view is `frame_size`² RGB.
    pub frame_size: u32,
    /// The (first) camera.
    pub camera: String,
    /// Multi-view data: every camera, `camera` first; each frame is their
    /// views stacked top to bottom. Empty: the one view `camera` (left out,
    /// so that single-view datasets keep their spec).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<String>,
    pub tasks: Vec<String>,
    pub action_dims: u32,
    /// Proprioceptive values recorded at each frame (Meta-World: the
    /// end-effector position and the gripper opening); 0 for none.
    // Left out when 0, so that datasets made before it existed keep their spec.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub proprio_dims: u32,
    /// Free-form settings of the producer (noise, seed, ...) that a resumed
    /// writer must match.
    pub settings: serde_json::Value,
}

fn is_zero(x: &u32) -> bool {
    *x == 0
}

impl DatasetSpec {
    /// The cameras of each frame, in the order their views are stacked.
    pub fn cameras(&self) -> Vec<String> {
        vpdd_config::cameras_of(&self.camera, &self.cameras)
    }

    /// Views per frame.
    pub fn views(&self) -> usize {
        self.cameras.len().max(1)
    }

    /// Bytes of one frame (all its views).
    pub fn frame_bytes(&self) -> usize {
        self.views() * (self.frame_size as usize).pow(2) * 3
    }

    /// The centre fraction of the camera's view its frames keep, for
    /// simulator datasets (1 for those collected before the setting
    /// existed); `None` for other producers (ingested videos).
    pub fn view_crop(&self) -> Option<f64> {
        let crop = self.settings.get("view_crop").and_then(serde_json::Value::as_f64);
        crop.or_else(|| self.producer.starts_with("vpdd collect").then_some(1.0))
    }
}

impl EpisodeDataset {
    /// Refuses a dataset whose frames are not what `data` describes (size,
    /// and for simulator data the view crop): a model trained on one view
    /// does not see another.
    pub fn require_frames(&self, data: &vpdd_config::DataConfig) -> Result<(), DatasetError> {
        let s = &self.meta.spec;
        if s.frame_size != data.frame_size {
            return Err(invalid(&self.dir, format!("has {0}×{0} frames, config data.frame_size is {1}", s.frame_size, data.frame_size)));
        }
        // Simulator data names the cameras it rendered; other producers (videos,
        // LeRobot) name their own, so only their count can be checked.
        let same_views =
            if s.producer.starts_with("vpdd collect") { s.cameras() == data.cameras() } else { s.views() == data.views() as usize };
        if !same_views {
            return Err(invalid(
                &self.dir,
                format!(
                    "has {} view(s) a frame ({}), the config's data.cameras gives {} ({})",
                    s.views(),
                    s.cameras().join(" + "),
                    data.views(),
                    data.cameras().join(" + ")
                ),
            ));
        }
        match s.view_crop() {
            Some(crop) if (crop - data.view_crop).abs() > 1e-6 => Err(invalid(
                &self.dir,
                format!("was rendered with view_crop = {crop}, config data.view_crop is {}; collect it again", data.view_crop),
            )),
            _ => Ok(()),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeRecord {
    pub task: String,
    pub instruction: String,
    /// The producer's slot for this episode (e.g. demo index within its task).
    pub slot: u32,
    pub seed: u64,
    pub success: bool,
    /// Actions (the episode has `length + 1` frames).
    pub length: u32,
    pub shard: u32,
    /// First action row of the episode in its shard (its first frame row is
    /// `offset + index within shard`).
    pub offset: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Meta {
    pub schema: u32,
    #[serde(flatten)]
    pub spec: DatasetSpec,
    /// Per dimension [min, max] over all actions.
    pub action_bounds: Vec<[f32; 2]>,
    pub episodes: Vec<EpisodeRecord>,
    pub shards: u32,
    pub complete: bool,
}

/// One episode in memory, as a producer builds it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Episode {
    pub task: String,
    pub instruction: String,
    pub slot: u32,
    pub seed: u64,
    pub success: bool,
    /// `(length + 1) × (views · size) × size × 3`.
    pub frames: Vec<u8>,
    /// `length × dims`.
    pub actions: Vec<f32>,
    /// `(length + 1) × proprio_dims`: the robot's state at each frame.
    pub proprio: Vec<f32>,
}

fn meta_path(dir: &Path) -> PathBuf {
    dir.join("meta.json")
}

fn shard_path(dir: &Path, shard: u32) -> PathBuf {
    dir.join(format!("shard-{shard:05}.safetensors"))
}

fn read_meta(dir: &Path) -> Result<Meta, DatasetError> {
    let path = meta_path(dir);
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    let meta: Meta = serde_json::from_slice(&bytes).map_err(|e| invalid(&path, format!("not a vpdd dataset meta.json: {e}")))?;
    if meta.schema != SCHEMA_VERSION {
        return Err(invalid(&path, format!("schema {} (this vpdd reads schema {SCHEMA_VERSION})", meta.schema)));
    }
    Ok(meta)
}

/// Writes episodes shard by shard; resumes an incomplete dataset.
pub struct EpisodeWriter {
    dir: PathBuf,
    meta: Meta,
    pending: Vec<Episode>,
    pending_bytes: usize,
    /// A shard is written once it holds this many episodes...
    pub shard_episodes: usize,
    /// ... or this many frame bytes (long actionless videos: few episodes, many frames).
    pub shard_bytes: usize,
}

impl EpisodeWriter {
    /// Creates `dir`, or resumes it when it holds an incomplete dataset of the
    /// same spec. A complete dataset, or one with another spec, is refused.
    pub fn create_or_resume(dir: &Path, spec: DatasetSpec) -> Result<Self, DatasetError> {
        let meta = if meta_path(dir).exists() {
            let meta = read_meta(dir)?;
            if meta.complete {
                return Err(invalid(dir, "already holds a complete dataset; remove it or write elsewhere"));
            }
            if meta.spec != spec {
                return Err(invalid(
                    dir,
                    format!(
                        "holds an unfinished dataset made with other settings ({}); remove it or use the same settings to resume",
                        serde_json::to_string(&meta.spec).unwrap_or_default()
                    ),
                ));
            }
            meta
        } else {
            if dir.exists() && std::fs::read_dir(dir).map_err(io(dir))?.next().is_some() {
                return Err(invalid(dir, "exists, is not empty and holds no dataset; refusing to write into it"));
            }
            let meta = Meta { schema: SCHEMA_VERSION, spec, action_bounds: vec![], episodes: vec![], shards: 0, complete: false };
            std::fs::create_dir_all(dir).map_err(io(dir))?;
            let w = Self::new(dir, meta);
            w.write_meta()?;
            return Ok(w);
        };
        Ok(Self::new(dir, meta))
    }

    fn new(dir: &Path, meta: Meta) -> Self {
        Self { dir: dir.to_path_buf(), meta, pending: vec![], pending_bytes: 0, shard_episodes: 16, shard_bytes: usize::MAX }
    }

    /// Episodes already on disk (to skip when resuming).
    pub fn done(&self) -> &[EpisodeRecord] {
        &self.meta.episodes
    }

    fn write_meta(&self) -> Result<(), DatasetError> {
        let path = meta_path(&self.dir);
        let json = serde_json::to_vec_pretty(&self.meta).expect("meta serialises");
        atomic::write(&path, &json).map_err(io(&path))
    }

    pub fn push(&mut self, episode: Episode) -> Result<(), DatasetError> {
        let (size, frame_bytes) = (self.meta.spec.frame_size as usize, self.meta.spec.frame_bytes());
        let dims = self.meta.spec.action_dims as usize;
        // Without actions the frames alone say how long the episode is.
        let steps = if dims == 0 { (episode.frames.len() / frame_bytes).max(1) - 1 } else { episode.actions.len() / dims };
        let proprio_dims = self.meta.spec.proprio_dims as usize;
        let views = self.meta.spec.views();
        if episode.actions.len() != steps * dims
            || episode.frames.len() != (steps + 1) * frame_bytes
            || episode.proprio.len() != (steps + 1) * proprio_dims
        {
            return Err(invalid(
                &self.dir,
                format!(
                    "episode of {} actions, {} frame bytes and {} proprioceptive values does not fit {dims} action dims, \
                     {views} × {size}×{size} frames and {proprio_dims} proprioceptive dims",
                    episode.actions.len(),
                    episode.frames.len(),
                    episode.proprio.len()
                ),
            ));
        }
        self.pending_bytes += episode.frames.len();
        self.pending.push(episode);
        if self.pending.len() >= self.shard_episodes || self.pending_bytes >= self.shard_bytes {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes the pending episodes as one shard, then records them.
    pub fn flush(&mut self) -> Result<(), DatasetError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let size = self.meta.spec.frame_size as usize;
        let dims = self.meta.spec.action_dims as usize;
        let frame_bytes = self.meta.spec.frame_bytes();
        let height = self.meta.spec.views() * size;
        let shard = self.meta.shards;
        let mut frames = Vec::new();
        let mut actions = Vec::new();
        let mut proprio = Vec::new();
        let mut records = Vec::new();
        // Steps come from the frames (push checked they agree with the
        // actions), which also holds for actionless episodes.
        let mut steps = 0usize;
        self.pending_bytes = 0;
        for e in self.pending.drain(..) {
            let length = e.frames.len() / frame_bytes - 1;
            records.push(EpisodeRecord {
                task: e.task,
                instruction: e.instruction,
                slot: e.slot,
                seed: e.seed,
                success: e.success,
                length: length as u32,
                shard,
                offset: steps as u64,
            });
            steps += length;
            frames.extend_from_slice(&e.frames);
            actions.extend_from_slice(&e.actions);
            proprio.extend_from_slice(&e.proprio);
        }
        let frame_rows = frames.len() / frame_bytes;
        let action_bytes: Vec<u8> = actions.iter().flat_map(|a| a.to_le_bytes()).collect();
        let proprio_bytes: Vec<u8> = proprio.iter().flat_map(|a| a.to_le_bytes()).collect();
        let proprio_dims = self.meta.spec.proprio_dims as usize;
        let mut tensors = vec![
            ("frames", TensorView::new(Dtype::U8, vec![frame_rows, height, size, 3], &frames).expect("frame shape")),
            ("actions", TensorView::new(Dtype::F32, vec![steps, dims], &action_bytes).expect("action shape")),
        ];
        if proprio_dims > 0 {
            tensors.push(("proprio", TensorView::new(Dtype::F32, vec![frame_rows, proprio_dims], &proprio_bytes).expect("proprio shape")));
        }
        let bytes = safetensors::tensor::serialize(tensors, &None).map_err(|e| invalid(&self.dir, e.to_string()))?;
        let path = shard_path(&self.dir, shard);
        atomic::write(&path, &bytes).map_err(io(&path))?;
        for chunk in actions.chunks(dims.max(1)) {
            if self.meta.action_bounds.is_empty() {
                self.meta.action_bounds = chunk.iter().map(|&a| [a, a]).collect();
            }
            for (b, &a) in self.meta.action_bounds.iter_mut().zip(chunk) {
                b[0] = b[0].min(a);
                b[1] = b[1].max(a);
            }
        }
        self.meta.episodes.extend(records);
        self.meta.shards += 1;
        self.write_meta()
    }

    /// Flushes and marks the dataset complete.
    pub fn finish(mut self) -> Result<Meta, DatasetError> {
        self.flush()?;
        self.meta.complete = true;
        self.write_meta()?;
        Ok(self.meta)
    }
}

/// The first frame row of each episode in its shard: its first action row
/// plus one frame for each episode before it in that shard (each has one frame
/// more than actions). Episodes are ranked by (offset, order in meta.json), so
/// episodes without actions, which share an offset, keep their write order.
fn first_frame_rows(episodes: &[EpisodeRecord]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..episodes.len()).collect();
    order.sort_by_key(|&i| (episodes[i].shard, episodes[i].offset, i));
    let mut rows = vec![0; episodes.len()];
    let mut before_in_shard = 0;
    for (k, &i) in order.iter().enumerate() {
        if k > 0 && episodes[order[k - 1]].shard != episodes[i].shard {
            before_in_shard = 0;
        }
        rows[i] = episodes[i].offset as usize + before_in_shard;
        before_in_shard += 1;
    }
    rows
}

/// A complete dataset, opened for reading; shards are memory-mapped on first use.
pub struct EpisodeDataset {
    pub dir: PathBuf,
    pub meta: Meta,
    shards: Mutex<HashMap<u32, std::sync::Arc<Mmap>>>,
    /// Per episode, the row of its first frame in its shard.
    first_rows: Vec<usize>,
}

/// One episode, borrowed from its mapped shard.
pub struct EpisodeView<'a> {
    pub record: &'a EpisodeRecord,
    /// `(length + 1) × (views · size) × size × 3`.
    pub frames: Vec<u8>,
    /// `length × dims`.
    pub actions: Vec<f32>,
    /// `(length + 1) × proprio_dims` (empty without proprioception).
    pub proprio: Vec<f32>,
}

impl EpisodeDataset {
    pub fn open(dir: &Path) -> Result<Self, DatasetError> {
        if !dir.is_dir() {
            return Err(invalid(dir, "no such folder"));
        }
        if !meta_path(dir).exists() {
            return Err(invalid(dir, "has no meta.json: not a vpdd dataset"));
        }
        let meta = read_meta(dir)?;
        if !meta.complete {
            return Err(invalid(
                dir,
                format!("is incomplete ({} episodes written); re-run the command that made it to resume", meta.episodes.len()),
            ));
        }
        let first_rows = first_frame_rows(&meta.episodes);
        Ok(Self { dir: dir.to_path_buf(), meta, shards: Mutex::new(HashMap::new()), first_rows })
    }

    pub fn len(&self) -> usize {
        self.meta.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.meta.episodes.is_empty()
    }

    fn shard(&self, shard: u32) -> Result<std::sync::Arc<Mmap>, DatasetError> {
        let mut shards = self.shards.lock().unwrap();
        if let Some(m) = shards.get(&shard) {
            return Ok(m.clone());
        }
        let path = shard_path(&self.dir, shard);
        let file = File::open(&path).map_err(io(&path))?;
        // SAFETY: shards are written once (temp file + rename) and never modified in place.
        let map = std::sync::Arc::new(unsafe { Mmap::map(&file) }.map_err(io(&path))?);
        SafeTensors::deserialize(&map).map_err(|e| invalid(&path, format!("not a readable shard: {e:?}")))?;
        shards.insert(shard, map.clone());
        Ok(map)
    }

    pub fn episode(&self, index: usize) -> Result<EpisodeView<'_>, DatasetError> {
        let record = self.record(index)?;
        let frames = self.frames(index, 0, record.length as usize + 1)?;
        Ok(EpisodeView { record, frames, actions: self.actions(index)?, proprio: self.proprio(index)? })
    }

    /// The proprioception of episode `index` at each of its frames,
    /// `(length + 1) × proprio_dims` (empty for a dataset without it).
    pub fn proprio(&self, index: usize) -> Result<Vec<f32>, DatasetError> {
        let record = self.record(index)?;
        let dims = self.meta.spec.proprio_dims as usize;
        if dims == 0 {
            return Ok(Vec::new());
        }
        // One row per frame: it starts at the episode's first frame row.
        self.f32_rows(record, "proprio", dims, self.first_rows[index], record.length as usize + 1)
    }

    /// The actions of episode `index`, `length × dims`, without its frames.
    pub fn actions(&self, index: usize) -> Result<Vec<f32>, DatasetError> {
        let record = self.record(index)?;
        self.f32_rows(record, "actions", self.meta.spec.action_dims as usize, record.offset as usize, record.length as usize)
    }

    /// Rows `first..first + rows` (of `width` values) of the f32 tensor `name` in `record`'s shard.
    fn f32_rows(&self, record: &EpisodeRecord, name: &str, width: usize, first: usize, rows: usize) -> Result<Vec<f32>, DatasetError> {
        let (path, map) = (shard_path(&self.dir, record.shard), self.shard(record.shard)?);
        let st = SafeTensors::deserialize(&map).map_err(|e| invalid(&path, format!("{e:?}")))?;
        let t = st.tensor(name).ok().filter(|t| t.dtype() == Dtype::F32).ok_or_else(|| invalid(&path, format!("lacks f32 `{name}`")))?;
        let (b0, b1) = (first * width * 4, (first + rows) * width * 4);
        let bytes = t.data().get(b0..b1).ok_or_else(|| invalid(&path, format!("its `{name}` is shorter than meta.json says")))?;
        Ok(bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
    }

    fn record(&self, index: usize) -> Result<&EpisodeRecord, DatasetError> {
        self.meta.episodes.get(index).ok_or_else(|| invalid(&self.dir, format!("no episode {index} (it has {})", self.len())))
    }

    /// Frames `start..start + count` of episode `index`, `count × (views · size) × size × 3`
    /// u8, copied from the mapped shard without reading the rest of the episode.
    pub fn frames(&self, index: usize, start: usize, count: usize) -> Result<Vec<u8>, DatasetError> {
        let record = self.record(index)?;
        if start + count > record.length as usize + 1 {
            return Err(invalid(&self.dir, format!("episode {index} has {} frames, not {}", record.length + 1, start + count)));
        }
        let (path, map) = (shard_path(&self.dir, record.shard), self.shard(record.shard)?);
        let st = SafeTensors::deserialize(&map).map_err(|e| invalid(&path, format!("{e:?}")))?;
        let frames = st.tensor("frames").ok().filter(|f| f.dtype() == Dtype::U8).ok_or_else(|| invalid(&path, "lacks u8 `frames`"))?;
        let frame_bytes = self.meta.spec.frame_bytes();
        let f0 = (self.first_rows[index] + start) * frame_bytes;
        let bytes = frames.data().get(f0..f0 + count * frame_bytes).ok_or_else(|| invalid(&path, "is shorter than meta.json says"))?;
        Ok(bytes.to_vec())
    }
}

#[cfg(test)]
mod tests;

/// Per-task counts of a dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskStats {
    pub task: String,
    pub episodes: usize,
    pub successes: usize,
    pub steps: u64,
    pub min_length: u32,
    pub max_length: u32,
}

impl EpisodeDataset {
    pub fn task_stats(&self) -> Vec<TaskStats> {
        let mut out: Vec<TaskStats> = Vec::new();
        for e in &self.meta.episodes {
            let i = match out.iter().position(|s| s.task == e.task) {
                Some(i) => i,
                None => {
                    out.push(TaskStats { task: e.task.clone(), episodes: 0, successes: 0, steps: 0, min_length: u32::MAX, max_length: 0 });
                    out.len() - 1
                }
            };
            let s = &mut out[i];
            s.episodes += 1;
            s.successes += e.success as usize;
            s.steps += e.length as u64;
            s.min_length = s.min_length.min(e.length);
            s.max_length = s.max_length.max(e.length);
        }
        out
    }

    /// A human-readable report: what the dataset is, per-task counts, action ranges.
    pub fn report(&self) -> String {
        let m = &self.meta;
        let steps: u64 = m.episodes.iter().map(|e| e.length as u64).sum();
        let mut s = format!(
            "dataset {}\n  made by {}; {} episodes, {} steps, {} shards; frames {}×{} from camera {}\n\n",
            self.dir.display(),
            m.spec.producer,
            m.episodes.len(),
            steps,
            m.shards,
            m.spec.frame_size,
            m.spec.frame_size,
            m.spec.cameras().join(" + ")
        );
        s += "| task | episodes | success | steps | length min / mean / max |\n|---|---:|---:|---:|---|\n";
        for t in self.task_stats() {
            s += &format!(
                "| {} | {} | {} | {} | {} / {:.1} / {} |\n",
                t.task,
                t.episodes,
                t.successes,
                t.steps,
                t.min_length,
                t.steps as f64 / t.episodes as f64,
                t.max_length
            );
        }
        if m.spec.action_dims == 0 {
            return s + "\nno actions (actionless video)\n";
        }
        if m.spec.proprio_dims > 0 {
            s += &format!("\nproprioception: {} values per frame\n", m.spec.proprio_dims);
        }
        s += "\naction ranges:\n";
        for (d, [lo, hi]) in m.action_bounds.iter().enumerate() {
            s += &format!("  dim {d}: [{lo:.3}, {hi:.3}]\n");
        }
        s
    }

    /// Writes `<prefix>.png` (every `every`-th frame of episode `index` in a
    /// grid) and `<prefix>.gif` (the whole episode); returns both paths.
    pub fn write_pictures(&self, index: usize, prefix: &Path) -> Result<(PathBuf, PathBuf), DatasetError> {
        let ep = self.episode(index)?;
        let size = self.meta.spec.frame_size;
        let scale = (128 / size).max(1);
        let images: Vec<_> = crate::visual::frames_to_images(&ep.frames, size, self.meta.spec.views() as u32)
            .iter()
            .map(|i| crate::visual::upscale(i, scale))
            .collect();
        let every = images.len().div_ceil(24).max(1);
        let picked: Vec<_> = images.iter().step_by(every).cloned().collect();
        let png = prefix.with_extension("png");
        let gif = prefix.with_extension("gif");
        crate::visual::save_png(&crate::visual::grid(&picked, 8), &png).map_err(io(&png))?;
        crate::visual::save_gif(&images, 20, &gif).map_err(io(&gif))?;
        Ok((png, gif))
    }
}
