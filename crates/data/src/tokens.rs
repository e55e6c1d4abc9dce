//! Token datasets: the clips of an episode dataset as VQ-VAE codes (u16),
//! with each episode's actions as bins of the action tokenizer.
//!
//! A token dataset is a folder:
//! - `tokens.json`: schema, the hash of the VQ-VAE checkpoint that made the
//!   codes, the source dataset, the code grid and the clip layout, one record
//!   per episode;
//! - `tokens-NNNNN.safetensors`: `video` u16 `[clips, t·h·w]` (codes in
//!   row-major (t, h, w)) and, for datasets with actions, `actions` u16
//!   `[steps, dims]` (bins, 0..J*-1 per dimension), and for datasets with
//!   proprioception `proprio` f32 `[steps, P]` (the robot's state at the
//!   frame where each action is taken);
//! - `actions.json`: the action tokenizer the bins come from (robot data only).
//!
//! Clip c of an episode holds the `clip_frames` frames that end at frame
//! `first_end + c·stride`; with `pad_start` the first clips reach before the
//! episode's start and are filled there (black frames, or the first frame
//! repeated: `fill`), as the policy's history is at the start of an episode. The writer works in a `.partial` folder and
//! renames it into place when done, so a dataset that opens is complete.

use crate::atomic;
use crate::episodes::{invalid, io, DatasetError};
use safetensors::tensor::{Dtype, Metadata, TensorInfo, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use vpdd_config::HistoryFill;

pub const TOKEN_SCHEMA: u32 = 1;

/// How clips are cut from an episode's frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClipLayout {
    pub clip_frames: u32,
    pub stride: u32,
    /// Clips end at every `stride`-th frame from frame 0 (filled before
    /// the start) instead of from frame `clip_frames - 1`.
    pub pad_start: bool,
    /// What fills the frames before the start (absent in token datasets
    /// made before it existed: zeros).
    #[serde(default, skip_serializing_if = "HistoryFill::is_zeros")]
    pub fill: HistoryFill,
}

impl ClipLayout {
    pub fn first_end(&self) -> usize {
        if self.pad_start {
            0
        } else {
            self.clip_frames as usize - 1
        }
    }

    /// The frames each clip ends at, for an episode of `frames` frames.
    pub fn clip_ends(&self, frames: usize) -> impl Iterator<Item = usize> {
        (self.first_end()..frames).step_by(self.stride as usize)
    }

    /// The clip `gap` frames after clip `c` (rounded up to whole strides),
    /// held at the episode's last clip.
    pub fn clip_after(&self, c: usize, gap: usize, clips: usize) -> usize {
        (c + gap.div_ceil(self.stride as usize)).min(clips.saturating_sub(1))
    }
}

/// The `clip_frames` frames ending at frame `end` (`frames` is the episode's
/// `n × frame_bytes` bytes), filled by `fill` before the episode's first frame.
pub fn clip_ending_at(frames: &[u8], frame_bytes: usize, end: usize, clip_frames: usize, fill: HistoryFill) -> Vec<u8> {
    let first = (end + 1).saturating_sub(clip_frames);
    fill_front(&frames[first * frame_bytes..(end + 1) * frame_bytes], frame_bytes, clip_frames - (end + 1 - first), fill)
}

/// A clip of `frames` (whole frames of `frame_bytes`, oldest first, at least
/// one) preceded by `missing` frames of `fill`: black, or `frames`' first
/// frame repeated. The one place a history reaching before an episode's start
/// is made, for training and acting alike.
pub fn fill_front(frames: &[u8], frame_bytes: usize, missing: usize, fill: HistoryFill) -> Vec<u8> {
    debug_assert!(frames.len() >= frame_bytes && frames.len() % frame_bytes == 0, "whole frames, at least one");
    let mut clip = Vec::with_capacity(frames.len() + missing * frame_bytes);
    match fill {
        HistoryFill::Zeros => clip.resize(missing * frame_bytes, 0),
        HistoryFill::FirstFrame => (0..missing).for_each(|_| clip.extend_from_slice(&frames[..frame_bytes])),
    }
    clip.extend_from_slice(frames);
    clip
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenEpisode {
    pub task: String,
    pub instruction: String,
    /// Index of the episode in the source dataset.
    pub source_episode: u32,
    pub clips: u32,
    /// Action steps (0 for actionless data).
    pub steps: u32,
    pub shard: u32,
    pub clip_offset: u64,
    pub step_offset: u64,
    /// A shifted copy of the source episode (random-shift augmentation): the
    /// (dx, dy) its frames were moved by. Absent for the episode itself.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shift: Option<[i32; 2]>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenMeta {
    pub schema: u32,
    /// Hash of the VQ-VAE checkpoint (weights file) that made the codes.
    pub vqvae_hash: String,
    /// The episode dataset the clips come from, as given to the encoder.
    pub source: String,
    /// Hash of the source's `meta.json` when it was encoded.
    pub source_hash: String,
    /// (t, h, w) of each clip's code grid.
    pub grid: [u32; 3],
    pub codebook_size: u32,
    pub layout: ClipLayout,
    pub frame_size: u32,
    pub action_dims: u32,
    /// Bins per action dimension (J*), 0 without actions.
    pub action_bins: u32,
    /// Proprioceptive values per action step, 0 for none.
    // Left out when 0, so that datasets made before it existed keep their description.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub proprio_dims: u32,
    /// The random-shift copies made of every episode, when any were.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shift_augment: Option<ShiftRecord>,
    pub episodes: Vec<TokenEpisode>,
    pub shards: u32,
}

/// How a token dataset's shifted copies were drawn (`clips::shift_offset`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShiftRecord {
    pub copies: u32,
    pub pixels: u32,
    pub seed: u64,
}

fn is_zero(x: &u32) -> bool {
    *x == 0
}

impl TokenMeta {
    pub fn tokens_per_clip(&self) -> usize {
        self.grid.iter().map(|&g| g as usize).product()
    }
}

/// One episode's tokens, as the encoder produces them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TokenEpisodeData {
    pub task: String,
    pub instruction: String,
    pub source_episode: u32,
    /// `clips × tokens_per_clip`.
    pub video: Vec<u16>,
    /// `steps × action_dims`.
    pub actions: Vec<u16>,
    /// `steps × proprio_dims`.
    pub proprio: Vec<f32>,
    /// For a shifted copy, the (dx, dy) of its frames.
    pub shift: Option<[i32; 2]>,
}

fn meta_path(dir: &Path) -> PathBuf {
    dir.join("tokens.json")
}

fn shard_path(dir: &Path, shard: u32) -> PathBuf {
    dir.join(format!("tokens-{shard:05}.safetensors"))
}

pub fn partial_dir(dir: &Path) -> PathBuf {
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    dir.with_file_name(format!("{name}.partial"))
}

fn u16_bytes(v: &[u16]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Writes a token dataset shard by shard into `DIR.partial`, then renames it to `DIR`.
pub struct TokenWriter {
    dir: PathBuf,
    partial: PathBuf,
    meta: TokenMeta,
    pending: Vec<TokenEpisodeData>,
    pending_tokens: usize,
    /// Tokens per shard before it is written out.
    pub shard_tokens: usize,
}

impl TokenWriter {
    /// `meta` without episodes; an old `.partial` folder is discarded.
    pub fn create(dir: &Path, mut meta: TokenMeta) -> Result<Self, DatasetError> {
        let partial = partial_dir(dir);
        if partial.exists() {
            std::fs::remove_dir_all(&partial).map_err(io(&partial))?;
        }
        std::fs::create_dir_all(&partial).map_err(io(&partial))?;
        meta.episodes.clear();
        meta.shards = 0;
        Ok(Self { dir: dir.to_path_buf(), partial, meta, pending: Vec::new(), pending_tokens: 0, shard_tokens: 8 << 20 })
    }

    pub fn push(&mut self, episode: TokenEpisodeData) -> Result<(), DatasetError> {
        let (l, d, p) = (self.meta.tokens_per_clip(), self.meta.action_dims as usize, self.meta.proprio_dims as usize);
        if episode.video.len() % l != 0 || (d == 0 && !episode.actions.is_empty()) || (d > 0 && episode.actions.len() % d != 0) {
            return Err(invalid(&self.dir, format!("episode {}: ragged tokens", episode.source_episode)));
        }
        let steps = if d == 0 { 0 } else { episode.actions.len() / d };
        if episode.proprio.len() != steps * p {
            return Err(invalid(
                &self.dir,
                format!("episode {}: {} proprioceptive values for {steps} steps of {p}", episode.source_episode, episode.proprio.len()),
            ));
        }
        self.pending_tokens += episode.video.len() + episode.actions.len();
        self.pending.push(episode);
        if self.pending_tokens >= self.shard_tokens {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<(), DatasetError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let (l, d) = (self.meta.tokens_per_clip(), self.meta.action_dims as usize);
        let shard = self.meta.shards;
        let (mut video, mut actions, mut proprio) = (Vec::new(), Vec::new(), Vec::new());
        for e in self.pending.drain(..) {
            self.meta.episodes.push(TokenEpisode {
                task: e.task,
                instruction: e.instruction,
                source_episode: e.source_episode,
                clips: (e.video.len() / l) as u32,
                steps: if d == 0 { 0 } else { (e.actions.len() / d) as u32 },
                shard,
                clip_offset: (video.len() / l) as u64,
                step_offset: if d == 0 { 0 } else { (actions.len() / d) as u64 },
                shift: e.shift,
            });
            video.extend(e.video);
            actions.extend(e.actions);
            proprio.extend(e.proprio);
        }
        self.pending_tokens = 0;
        let (vb, ab) = (u16_bytes(&video), u16_bytes(&actions));
        let pb: Vec<u8> = proprio.iter().flat_map(|x| x.to_le_bytes()).collect();
        let p = self.meta.proprio_dims as usize;
        let mut tensors = vec![("video", TensorView::new(Dtype::U16, vec![video.len() / l, l], &vb).expect("video shape"))];
        if d > 0 {
            tensors.push(("actions", TensorView::new(Dtype::U16, vec![actions.len() / d, d], &ab).expect("action shape")));
        }
        if p > 0 {
            tensors.push(("proprio", TensorView::new(Dtype::F32, vec![proprio.len() / p, p], &pb).expect("proprio shape")));
        }
        let bytes = safetensors::tensor::serialize(tensors, &None).map_err(|e| invalid(&self.partial, e.to_string()))?;
        let path = shard_path(&self.partial, shard);
        atomic::write(&path, &bytes).map_err(io(&path))?;
        self.meta.shards += 1;
        Ok(())
    }

    /// Writes the last shard and `tokens.json`, then moves the folder into place
    /// (replacing an older dataset there).
    pub fn finish(mut self, extra_files: &[(&str, Vec<u8>)]) -> Result<TokenMeta, DatasetError> {
        self.flush()?;
        for (name, bytes) in extra_files {
            let path = self.partial.join(name);
            atomic::write(&path, bytes).map_err(io(&path))?;
        }
        let path = meta_path(&self.partial);
        atomic::write(&path, &serde_json::to_vec_pretty(&self.meta).expect("meta serialises")).map_err(io(&path))?;
        if self.dir.exists() {
            std::fs::remove_dir_all(&self.dir).map_err(io(&self.dir))?;
        }
        std::fs::rename(&self.partial, &self.dir).map_err(io(&self.dir))?;
        Ok(self.meta)
    }
}

/// A token dataset opened for reading. Its shards are read by positional
/// reads of the rows a batch needs, not mapped: the pages of a mapped shard
/// that sampling has touched count in the process's resident memory, which
/// then grows with the dataset (BENCHMARKS.md, "Scaling"); read rows leave
/// only the kernel's page cache behind.
pub struct TokenDataset {
    pub dir: PathBuf,
    pub meta: TokenMeta,
    shards: Vec<Shard>,
}

/// One episode's tokens.
pub struct TokenEpisodeView<'a> {
    pub record: &'a TokenEpisode,
    /// `clips × tokens_per_clip`.
    pub video: Vec<u16>,
    /// `steps × action_dims`.
    pub actions: Vec<u16>,
    /// `steps × proprio_dims`.
    pub proprio: Vec<f32>,
}

/// A shard file opened for positional reads, with its tensors' places.
struct Shard {
    path: PathBuf,
    file: File,
    tensors: HashMap<String, ShardTensor>,
}

/// Where a tensor's bytes lie in its shard file.
struct ShardTensor {
    dtype: Dtype,
    shape: Vec<usize>,
    offset: u64,
}

/// The largest safetensors header read (the format's own limit).
const MAX_HEADER: u64 = 100 << 20;

impl Shard {
    /// Reads the header alone and checks that it describes the file exactly
    /// (contiguous tensors whose sizes match their shapes, ending at the
    /// file's end), as safetensors' own deserializer does over a whole buffer.
    fn open(path: &Path) -> Result<Self, DatasetError> {
        let bad = |why: String| invalid(path, format!("not a readable token shard: {why}"));
        let file = File::open(path).map_err(io(path))?;
        let len = file.metadata().map_err(io(path))?.len();
        let mut n = [0u8; 8];
        if len < 8 {
            return Err(bad(format!("{len} bytes, shorter than a safetensors header")));
        }
        file.read_exact_at(&mut n, 0).map_err(io(path))?;
        let n = u64::from_le_bytes(n);
        if n > MAX_HEADER || 8 + n > len {
            return Err(bad(format!("a header of {n} bytes in a file of {len}")));
        }
        let mut header = vec![0u8; n as usize];
        file.read_exact_at(&mut header, 8).map_err(io(path))?;
        let meta: Metadata = serde_json::from_slice(&header).map_err(|e| bad(format!("its header: {e}")))?;
        let mut infos: Vec<(String, &TensorInfo)> = meta.tensors().into_iter().collect();
        infos.sort_by_key(|(_, info)| info.data_offsets);
        let (mut end, mut tensors) = (0usize, HashMap::new());
        for (name, info) in infos {
            let (s, e) = info.data_offsets;
            let bytes = info.shape.iter().try_fold(info.dtype.size(), |a, &d| a.checked_mul(d));
            if s != end || e < s || bytes != Some(e - s) {
                return Err(bad(format!("tensor `{name}`: offsets {s}..{e} do not follow on or do not fit its shape")));
            }
            end = e;
            tensors.insert(name, ShardTensor { dtype: info.dtype, shape: info.shape.clone(), offset: 8 + n + s as u64 });
        }
        if 8 + n + end as u64 != len {
            return Err(bad(format!("{len} bytes where its header describes {}: truncated or appended to", 8 + n + end as u64)));
        }
        Ok(Self { path: path.to_path_buf(), file, tensors })
    }

    /// Tensor `name`, checked to be of `dtype` with `rows`-long rows of `width`.
    fn tensor(&self, name: &str, dtype: Dtype, width: usize, rows: usize) -> Result<&ShardTensor, DatasetError> {
        let t = self.tensors.get(name).ok_or_else(|| invalid(&self.path, format!("lacks `{name}`")))?;
        if t.dtype != dtype || t.shape.len() != 2 || t.shape[1] != width || t.shape[0] < rows {
            return Err(invalid(
                &self.path,
                format!(
                    "its `{name}` is {:?} {:?}, not {dtype:?} with at least {rows} rows of {width} as tokens.json says",
                    t.dtype, t.shape
                ),
            ));
        }
        Ok(t)
    }

    /// The bytes of rows `from..to` of tensor `name` (`dtype`, rows of `width`).
    fn rows(&self, name: &str, dtype: Dtype, width: usize, from: usize, to: usize) -> Result<Vec<u8>, DatasetError> {
        let t = self.tensor(name, dtype, width, to)?;
        let row = (width * dtype.size()) as u64;
        let mut bytes = vec![0u8; (to - from) * width * dtype.size()];
        self.file.read_exact_at(&mut bytes, t.offset + from as u64 * row).map_err(io(&self.path))?;
        Ok(bytes)
    }
}

impl TokenDataset {
    pub fn open(dir: &Path) -> Result<Self, DatasetError> {
        let path = meta_path(dir);
        if !path.is_file() {
            let why = if partial_dir(dir).exists() {
                "has no tokens.json: its encoding was interrupted (a .partial folder is beside it); re-run `vpdd vqvae encode`"
            } else {
                "has no tokens.json: not a vpdd token dataset (make one with `vpdd vqvae encode`)"
            };
            return Err(invalid(dir, why));
        }
        let bytes = std::fs::read(&path).map_err(io(&path))?;
        let meta: TokenMeta =
            serde_json::from_slice(&bytes).map_err(|e| invalid(&path, format!("not a token dataset description: {e}")))?;
        if meta.schema != TOKEN_SCHEMA {
            return Err(invalid(&path, format!("schema {} (this vpdd reads token schema {TOKEN_SCHEMA})", meta.schema)));
        }
        let shards = (0..meta.shards).map(|s| Shard::open(&shard_path(dir, s))).collect::<Result<Vec<_>, _>>()?;
        let ds = Self { dir: dir.to_path_buf(), meta, shards };
        // Every record is checked against its shard's header, without reading
        // the tokens: opening costs the same for a thousand clips or a million.
        for record in &ds.meta.episodes {
            ds.check_record(record)?;
        }
        Ok(ds)
    }

    /// That `record`'s rows lie within its shard's tensors.
    fn check_record(&self, record: &TokenEpisode) -> Result<(), DatasetError> {
        let shard = self.shard(record)?;
        let clips = record.clip_offset + record.clips as u64;
        shard.tensor("video", Dtype::U16, self.meta.tokens_per_clip(), clips as usize)?;
        let steps = (record.step_offset + record.steps as u64) as usize;
        if self.meta.action_dims > 0 {
            shard.tensor("actions", Dtype::U16, self.meta.action_dims as usize, steps)?;
        }
        if self.meta.proprio_dims > 0 {
            shard.tensor("proprio", Dtype::F32, self.meta.proprio_dims as usize, steps)?;
        }
        Ok(())
    }

    fn shard(&self, record: &TokenEpisode) -> Result<&Shard, DatasetError> {
        self.shards.get(record.shard as usize).ok_or_else(|| invalid(&shard_path(&self.dir, record.shard), "missing shard"))
    }

    /// Refuses tokens made by another VQ-VAE checkpoint than `hash` (the one at `checkpoint`).
    pub fn require_vqvae(&self, hash: &str, checkpoint: &Path) -> Result<(), DatasetError> {
        if self.meta.vqvae_hash != hash {
            return Err(invalid(
                &self.dir,
                format!(
                    "its tokens were made by VQ-VAE checkpoint {}, not by {} ({}); re-encode with `vpdd vqvae encode`",
                    self.meta.vqvae_hash,
                    hash,
                    checkpoint.display()
                ),
            ));
        }
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.meta.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.meta.episodes.is_empty()
    }

    fn record(&self, index: usize) -> Result<&TokenEpisode, DatasetError> {
        self.meta.episodes.get(index).ok_or_else(|| invalid(&self.dir, format!("no episode {index} (it has {})", self.len())))
    }

    /// Rows `from..to` of the u16 tensor `name` (rows of `width`) in `record`'s shard.
    fn u16_rows(&self, record: &TokenEpisode, name: &str, width: usize, from: usize, to: usize) -> Result<Vec<u16>, DatasetError> {
        let bytes = self.shard(record)?.rows(name, Dtype::U16, width, from, to)?;
        Ok(bytes.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect())
    }

    /// Codes of clips `first..first + count` of episode `index`, `count × t·h·w`.
    pub fn clips(&self, index: usize, first: usize, count: usize) -> Result<Vec<u16>, DatasetError> {
        let record = self.record(index)?;
        if first + count > record.clips as usize {
            return Err(invalid(&self.dir, format!("episode {index} has {} clips, not {}", record.clips, first + count)));
        }
        let c0 = record.clip_offset as usize + first;
        self.u16_rows(record, "video", self.meta.tokens_per_clip(), c0, c0 + count)
    }

    /// Action bins of episode `index`, `steps × dims` (empty without actions).
    pub fn actions(&self, index: usize) -> Result<Vec<u16>, DatasetError> {
        let record = self.record(index)?;
        let d = self.meta.action_dims as usize;
        if d == 0 {
            return Ok(Vec::new());
        }
        let s0 = record.step_offset as usize;
        self.u16_rows(record, "actions", d, s0, s0 + record.steps as usize)
    }

    /// Proprioception of episode `index` at each action step, `steps × proprio_dims` (empty without it).
    pub fn proprio(&self, index: usize) -> Result<Vec<f32>, DatasetError> {
        let record = self.record(index)?;
        let p = self.meta.proprio_dims as usize;
        if p == 0 {
            return Ok(Vec::new());
        }
        let s0 = record.step_offset as usize;
        let bytes = self.shard(record)?.rows("proprio", Dtype::F32, p, s0, s0 + record.steps as usize)?;
        Ok(bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
    }

    pub fn episode(&self, index: usize) -> Result<TokenEpisodeView<'_>, DatasetError> {
        let record = self.record(index)?;
        Ok(TokenEpisodeView {
            record,
            video: self.clips(index, 0, record.clips as usize)?,
            actions: self.actions(index)?,
            proprio: self.proprio(index)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(dims: u32) -> TokenMeta {
        TokenMeta {
            schema: TOKEN_SCHEMA,
            vqvae_hash: "abc".into(),
            source: "demos".into(),
            source_hash: "s".into(),
            grid: [1, 2, 2],
            codebook_size: 8,
            layout: ClipLayout { clip_frames: 4, stride: 1, pad_start: true, fill: HistoryFill::Zeros },
            frame_size: 8,
            action_dims: dims,
            action_bins: if dims == 0 { 0 } else { 5 },
            proprio_dims: if dims == 0 { 0 } else { 3 },
            shift_augment: None,
            episodes: vec![],
            shards: 0,
        }
    }

    #[test]
    fn round_trip_across_shards_and_stale_checkpoint_is_refused() {
        let dir = std::env::temp_dir().join(format!("vpdd-tokens-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        for dims in [0u32, 2] {
            let mut w = TokenWriter::create(&dir, meta(dims)).unwrap();
            w.shard_tokens = 10;
            let eps: Vec<TokenEpisodeData> = (0..5u16)
                .map(|e| TokenEpisodeData {
                    task: format!("t{e}"),
                    instruction: "i".into(),
                    source_episode: e as u32,
                    video: (0..4 * (e + 1)).map(|x| x * 10 + e).collect(),
                    actions: if dims == 0 { vec![] } else { (0..2 * e).collect() },
                    proprio: if dims == 0 { vec![] } else { (0..3 * e).map(|x| x as f32 * 0.5 + e as f32).collect() },
                    shift: (e == 3).then_some([2, -1]),
                })
                .collect();
            for e in &eps {
                w.push(e.clone()).unwrap();
            }
            // Before finish nothing new is in place: on the first pass there is
            // no dataset; on the second the first pass's stays whole until replaced.
            match TokenDataset::open(&dir) {
                Err(_) => assert_eq!(dims, 0, "the first pass's dataset vanished before the second finished"),
                Ok(old) => assert_eq!((dims, old.meta.action_dims, old.len()), (2, 0, 5), "a partial dataset was in place"),
            }
            let m = w.finish(&[]).unwrap();
            assert!(m.shards > 1);
            let ds = TokenDataset::open(&dir).unwrap();
            assert_eq!(ds.meta.action_dims, dims, "finish replaced the older dataset");
            assert!(!partial_dir(&dir).exists());
            for (i, e) in eps.iter().enumerate() {
                let v = ds.episode(i).unwrap();
                assert_eq!((&v.video, &v.actions, &v.record.task), (&e.video, &e.actions, &e.task));
                assert_eq!(v.proprio, e.proprio, "episode {i}: a proprioceptive row per action step");
                assert_eq!(v.record.clips as usize, i + 1);
                assert_eq!(v.record.shift, e.shift, "episode {i}: a shifted copy is recorded as one");
            }
            ds.require_vqvae("abc", Path::new("x")).unwrap();
            let err = ds.require_vqvae("def", Path::new("ckpt")).unwrap_err().to_string();
            assert!(err.contains("made by VQ-VAE checkpoint abc, not by def (ckpt)"), "{err}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
        let err = TokenDataset::open(&dir).err().unwrap().to_string();
        assert!(err.contains("not a vpdd token dataset"), "{err}");
    }

    /// Every damaged copy of a token shard or of tokens.json is refused when
    /// the dataset is opened, with one line naming the file, and left as it was.
    #[test]
    fn every_damaged_token_file_is_a_one_line_error_naming_it() {
        use crate::damage::{damaged_copies, safetensors_header_len};
        let dir = std::env::temp_dir().join(format!("vpdd-tokens-damaged-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut w = TokenWriter::create(&dir, meta(2)).unwrap();
        for e in 0..3u16 {
            w.push(TokenEpisodeData {
                task: format!("t{e}"),
                instruction: "i".into(),
                source_episode: e as u32,
                video: (0..4 * (e + 2)).collect(),
                actions: (0..2 * (e + 1)).collect(),
                proprio: (0..3 * (e + 1)).map(|x| x as f32).collect(),
                shift: None,
            })
            .unwrap();
        }
        w.finish(&[]).unwrap();
        TokenDataset::open(&dir).unwrap();
        let shard = shard_path(&dir, 0);
        let record = meta_path(&dir);
        let (shard_bytes, record_bytes) = (std::fs::read(&shard).unwrap(), std::fs::read(&record).unwrap());
        let mut tried = 0;
        for (file, good, copies) in [
            (&shard, &shard_bytes, damaged_copies(&shard_bytes, safetensors_header_len(&shard_bytes))),
            (&record, &record_bytes, damaged_copies(&record_bytes, 0)),
        ] {
            let name = file.file_name().unwrap().to_string_lossy().into_owned();
            for (what, bad) in copies {
                std::fs::write(file, &bad).unwrap();
                let e = TokenDataset::open(&dir).err().unwrap_or_else(|| panic!("{name} {what} was read as whole")).to_string();
                assert!(e.contains(&name) && e.lines().count() == 1, "{name} {what}: {e}");
                assert_eq!(std::fs::read(file).unwrap(), bad, "reading {name} changed it");
                tried += 1;
            }
            std::fs::write(file, good).unwrap();
        }
        // tokens.json of a longer dataset than the shard holds
        let mut m: serde_json::Value = serde_json::from_slice(&record_bytes).unwrap();
        m["episodes"][2]["clips"] = 40.into();
        std::fs::write(&record, serde_json::to_vec(&m).unwrap()).unwrap();
        let e = TokenDataset::open(&dir).err().unwrap().to_string();
        assert!(e.contains(&shard.file_name().unwrap().to_string_lossy().into_owned()) && e.lines().count() == 1, "{e}");
        tried += 1;
        eprintln!("{tried} damaged token files, each a one-line error naming the file");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn clips_end_at_each_stride_and_are_filled_before_the_start() {
        let frames: Vec<u8> = (1..=6).collect(); // 6 frames of 1 byte
        let zeros = HistoryFill::Zeros;
        assert_eq!(clip_ending_at(&frames, 1, 0, 4, zeros), vec![0, 0, 0, 1]);
        assert_eq!(clip_ending_at(&frames, 1, 2, 4, zeros), vec![0, 1, 2, 3]);
        assert_eq!(clip_ending_at(&frames, 1, 5, 4, zeros), vec![3, 4, 5, 6]);
        let first = HistoryFill::FirstFrame;
        assert_eq!(clip_ending_at(&frames, 1, 0, 4, first), vec![1, 1, 1, 1]);
        assert_eq!(clip_ending_at(&frames, 1, 1, 4, first), vec![1, 1, 1, 2]);
        assert_eq!(clip_ending_at(&frames, 1, 5, 4, first), vec![3, 4, 5, 6], "a clip inside the episode has no fill");
        // frames of 2 bytes: the fill repeats whole frames
        let wide: Vec<u8> = (1..=4).collect();
        assert_eq!(clip_ending_at(&wide, 2, 1, 3, first), vec![1, 2, 1, 2, 3, 4]);
        assert_eq!(clip_ending_at(&wide, 2, 1, 3, zeros), vec![0, 0, 1, 2, 3, 4]);
        let padded = ClipLayout { clip_frames: 4, stride: 1, pad_start: true, fill: zeros };
        // a layout written before `fill` existed reads as zeros, and zeros are not written
        let old: ClipLayout = serde_json::from_str(r#"{"clip_frames":4,"stride":1,"pad_start":true}"#).unwrap();
        assert_eq!(old, padded);
        assert!(!serde_json::to_string(&padded).unwrap().contains("fill"));
        let filled = ClipLayout { fill: first, ..padded };
        assert_eq!(serde_json::from_str::<ClipLayout>(&serde_json::to_string(&filled).unwrap()).unwrap(), filled);
        assert_eq!(padded.clip_ends(6).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4, 5]);
        let strided = ClipLayout { clip_frames: 4, stride: 8, pad_start: false, fill: zeros };
        assert_eq!(strided.clip_ends(20).collect::<Vec<_>>(), vec![3, 11, 19]);
        assert_eq!(padded.clip_after(1, 20, 6), 5);
        assert_eq!(padded.clip_after(1, 3, 6), 4);
        assert_eq!(strided.clip_after(0, 20, 3), 2, "20 frames = 3 strides of 8, held at the last clip");
    }
}
