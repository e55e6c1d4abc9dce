//! Training batches drawn from token datasets: (history clip, future clip,
//! instruction, and for robot data the next H actions), read through the
//! shards row by row (only the clips and actions a batch needs are read).

use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use tch::{Device, Kind, Tensor};
use vpdd_data::tokens::{TokenDataset, TokenEpisode};
use vpdd_data::ActionTokenizer;
use vpdd_text::Instructions;

/// One training example: clip `clip` of episode `episode` of dataset `dataset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Item {
    pub dataset: usize,
    pub episode: usize,
    pub clip: usize,
}

/// A batch on `device`: history and future codes `[B, L]`, instruction
/// embeddings `[B, D_l]`, and (robot data) action bins `[B, H·D]` and, where
/// the datasets hold it, the proprioception at the history's last frame `[B, P]`,
/// and where [`DemoFrames`] are given, that frame itself `[B, 3, S, S]` in [0, 1].
pub struct Batch {
    pub history: Tensor,
    pub future: Tensor,
    pub language: Tensor,
    pub actions: Option<Tensor>,
    pub proprio: Option<Tensor>,
    pub frame: Option<Tensor>,
    /// `[B]`: 1 where p_θ2 gets the sequence's proprioception, 0 where
    /// fine-tuning leaves it out (`action_model.proprio_dropout`); None: all kept.
    pub proprio_kept: Option<Tensor>,
}

/// The frames of the demos that token datasets were encoded from, for a p_θ2
/// that sees the current frame (`action_model.frame_keypoints`): the token
/// datasets hold codes only, so the frames are read from each one's source
/// episode dataset, whole, into memory, and a shifted copy's frame is shifted
/// as its clips were.
pub struct DemoFrames {
    size: usize,
    views: usize,
    /// Per token dataset, per source episode: its frames.
    episodes: Vec<Vec<Vec<u8>>>,
}

impl DemoFrames {
    pub fn load(datasets: &[TokenDataset]) -> Result<Self> {
        let (mut episodes, mut views) = (Vec::new(), 1);
        for ds in datasets {
            let demos =
                crate::encode::source_of(ds).context("the demos' frames are read from the episodes their tokens were encoded from")?;
            views = demos.meta.spec.views();
            if demos.meta.spec.frame_size != ds.meta.frame_size {
                bail!(
                    "{} holds {}-px frames, token dataset {} {}-px",
                    demos.dir.display(),
                    demos.meta.spec.frame_size,
                    ds.dir.display(),
                    ds.meta.frame_size
                );
            }
            episodes.push((0..demos.len()).map(|i| Ok(demos.episode(i)?.frames)).collect::<Result<Vec<_>>>()?);
        }
        let size = datasets.first().map_or(0, |d| d.meta.frame_size as usize);
        Ok(Self { size, views, episodes })
    }

    /// Every frame of source episode `source` of dataset `dataset`, unshifted, back to back.
    pub fn source_frames(&self, dataset: usize, source: u32) -> Result<&[u8]> {
        Ok(self.episodes[dataset].get(source as usize).context("a token episode without its source episode")?)
    }

    /// Bytes of one frame (all its views).
    pub fn frame_bytes(&self) -> usize {
        self.views * self.size * self.size * 3
    }

    /// Cameras per frame, stacked along its height.
    pub fn views(&self) -> usize {
        self.views
    }

    /// A frame's side in pixels.
    pub fn size(&self) -> usize {
        self.size
    }

    /// Frame `step` (what the robot saw before action `step`) of the episode
    /// of dataset `dataset` that `record` describes.
    pub fn frame(&self, dataset: usize, record: &TokenEpisode, step: usize) -> Result<Vec<u8>> {
        let bytes = self.frame_bytes();
        let frames = self.source_frames(dataset, record.source_episode)?;
        let frame = frames.get(step * bytes..(step + 1) * bytes).context("a step past its source episode's frames")?;
        Ok(crate::encode::frames_as_encoded(frame, record.shift, self.size).into_owned())
    }
}

/// Every clip of every episode (pre-training: robot and actionless alike),
/// leaving out shifted copies: p_θ1 learns the camera's own view, the
/// augmentation is for the policy.
pub fn all_clips(datasets: &[TokenDataset], demos_per_task: Option<u32>) -> Result<Vec<Item>> {
    let mut items = Vec::new();
    for (d, ds) in datasets.iter().enumerate() {
        for e in used_episodes(ds, demos_per_task)?.into_iter().filter(|&e| ds.meta.episodes[e].shift.is_none()) {
            items.extend((0..ds.meta.episodes[e].clips as usize).map(|clip| Item { dataset: d, episode: e, clip }));
        }
    }
    Ok(items)
}

/// The episodes of `ds` a stage trains on: of a dataset with actions, the
/// first `demos_per_task` demos of each task by their index in the source
/// demo dataset (so that n = 1 ⊂ 5 ⊂ 20), each with its shifted copies;
/// every episode otherwise.
pub fn used_episodes(ds: &TokenDataset, demos_per_task: Option<u32>) -> Result<Vec<usize>> {
    let all: Vec<usize> = (0..ds.meta.episodes.len()).collect();
    let Some(n) = demos_per_task.filter(|_| ds.meta.action_dims > 0) else { return Ok(all) };
    let mut by_task: BTreeMap<&str, std::collections::BTreeSet<u32>> = Default::default();
    for r in &ds.meta.episodes {
        by_task.entry(&r.task).or_default().insert(r.source_episode);
    }
    let mut kept: std::collections::BTreeSet<(&str, u32)> = Default::default();
    for (task, demos) in by_task {
        if demos.len() < n as usize {
            bail!(
                "token dataset {} holds {} demos of {task}, fewer than the {n} per task asked for (demos_per_task)",
                ds.dir.display(),
                demos.len()
            );
        }
        kept.extend(demos.into_iter().take(n as usize).map(|d| (task, d)));
    }
    Ok(all.into_iter().filter(|&e| kept.contains(&(ds.meta.episodes[e].task.as_str(), ds.meta.episodes[e].source_episode))).collect())
}

/// The clips at which the robot acts (fine-tuning): clip c must end at frame
/// c (stride 1, filled start) so that action c is the one taken there.
pub fn acting_clips(datasets: &[TokenDataset], demos_per_task: Option<u32>) -> Result<Vec<Item>> {
    let mut items = Vec::new();
    for (d, ds) in datasets.iter().enumerate() {
        let l = ds.meta.layout;
        if ds.meta.action_dims == 0 {
            bail!("token dataset {} has no actions: fine-tuning needs robot demos", ds.dir.display());
        }
        if l.stride != 1 || !l.pad_start {
            bail!(
                "token dataset {}: fine-tuning needs a clip at every step; re-encode it with --stride 1 (and without --no-pad-start)",
                ds.dir.display()
            );
        }
        for e in used_episodes(ds, demos_per_task)? {
            let rec = &ds.meta.episodes[e];
            items.extend((0..(rec.steps as usize).min(rec.clips as usize)).map(|clip| Item { dataset: d, episode: e, clip }));
        }
    }
    Ok(items)
}

/// `batch` items drawn uniformly with torch's generator.
/// A robot batch of `items` as every action model trains on it: the
/// config's future gap and action horizon, `pad` past an episode's end.
pub fn demo_batch(
    c: &vpdd_config::Config,
    datasets: &[TokenDataset],
    items: &[Item],
    instructions: &Instructions,
    pad: &[u16],
    frames: Option<&DemoFrames>,
    device: Device,
) -> Result<Batch> {
    make_batch(datasets, items, instructions, c.data.future_gap as usize, c.actions.horizon as usize, pad, frames, device)
}

pub fn draw(items: &[Item], batch: usize) -> Vec<Item> {
    let idx = Vec::<i64>::try_from(Tensor::randint(items.len() as i64, [batch as i64], (Kind::Int64, Device::Cpu))).expect("indices");
    idx.into_iter().map(|i| items[i as usize]).collect()
}

/// The batch of `items`; the target is the clip `gap` frames after the
/// history, and actions (when `horizon` > 0) the next `horizon` steps padded
/// at the episode's end with `pad` (the bins of a zero action), with the
/// current frames when `frames` are given.
#[allow(clippy::too_many_arguments)]
pub fn make_batch(
    datasets: &[TokenDataset],
    items: &[Item],
    instructions: &Instructions,
    gap: usize,
    horizon: usize,
    pad: &[u16],
    frames: Option<&DemoFrames>,
    device: Device,
) -> Result<Batch> {
    let l = datasets[0].meta.tokens_per_clip();
    let (mut history, mut future, mut actions, mut proprio, mut frame) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let proprio_dims = datasets.iter().map(|d| d.meta.proprio_dims as usize).min().unwrap_or(0);
    let with_proprio = horizon > 0 && proprio_dims > 0;
    let mut texts = Vec::new();
    for it in items {
        // Only the two clips (and the actions) an item needs are read from the shard.
        let ds = &datasets[it.dataset];
        let record = &ds.meta.episodes[it.episode];
        let target = ds.meta.layout.clip_after(it.clip, gap, record.clips as usize);
        history.extend(ds.clips(it.episode, it.clip, 1)?.into_iter().map(|c| c as i64));
        future.extend(ds.clips(it.episode, target, 1)?.into_iter().map(|c| c as i64));
        if horizon > 0 {
            let d = ds.meta.action_dims as usize;
            let bins = ds.actions(it.episode)?;
            for s in it.clip..it.clip + horizon {
                let row = if s < record.steps as usize { &bins[s * d..(s + 1) * d] } else { pad };
                actions.extend(row.iter().map(|&b| b as i64));
            }
            if with_proprio {
                // Acting clip c ends at frame c, where action c is taken.
                let p = ds.proprio(it.episode)?;
                proprio.extend_from_slice(&p[it.clip * proprio_dims..(it.clip + 1) * proprio_dims]);
            }
        }
        if let Some(f) = frames {
            frame.extend(f.frame(it.dataset, record, it.clip)?);
        }
        texts.push(record.instruction.clone());
    }
    let b = items.len() as i64;
    let texts: Vec<&str> = texts.iter().map(String::as_str).collect();
    Ok(Batch {
        history: Tensor::from_slice(&history).view([b, l as i64]).to_device(device),
        future: Tensor::from_slice(&future).view([b, l as i64]).to_device(device),
        language: instructions.batch(&texts, device)?,
        actions: (horizon > 0).then(|| Tensor::from_slice(&actions).view([b, -1]).to_device(device)),
        proprio: with_proprio.then(|| Tensor::from_slice(&proprio).view([b, proprio_dims as i64]).to_device(device)),
        frame: frames.map(|f| vpdd_models::frame::frames_to_tensor(&frame, f.size, f.views, device)),
        proprio_kept: None,
    })
}

/// The bins of the all-zero action, which pads the action window at an episode's end.
pub fn zero_action_bins(tokenizer: &ActionTokenizer) -> Result<Vec<u16>> {
    Ok(tokenizer.encode(&vec![0.0; tokenizer.dims.len()])?)
}

/// Opens token datasets, all made by the VQ-VAE `vqvae_hash` with the same grid.
pub fn open_tokens(dirs: &[std::path::PathBuf], vqvae_hash: Option<(&str, &std::path::Path)>) -> Result<Vec<TokenDataset>> {
    let sets: Vec<TokenDataset> = dirs.iter().map(|d| TokenDataset::open(d)).collect::<Result<_, _>>()?;
    let Some(first) = sets.first() else { bail!("no token dataset given") };
    for s in &sets {
        if let Some((hash, path)) = vqvae_hash {
            s.require_vqvae(hash, path)?;
        }
        if s.meta.vqvae_hash != first.meta.vqvae_hash {
            bail!(
                "token datasets {} and {} were made by different VQ-VAE checkpoints ({} vs {}); encode both with the same one",
                first.dir.display(),
                s.dir.display(),
                first.meta.vqvae_hash,
                s.meta.vqvae_hash
            );
        }
    }
    Ok(sets)
}
