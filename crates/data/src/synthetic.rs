//! Synthetic token datasets of any size, for measuring the data path and the
//! memory of training at scale (`vpdd dataset synth-tokens`, `vpdd bench
//! tokens`): actionless clips of uniformly random codes, in the layout a real
//! encoding writes, so that every reader treats them as it treats real ones.

use crate::episodes::{invalid, DatasetError};
use crate::tokens::{ClipLayout, TokenEpisodeData, TokenMeta, TokenWriter, TOKEN_SCHEMA};
use std::path::Path;

/// What a synthetic token dataset holds.
#[derive(Debug, Clone)]
pub struct SyntheticTokens {
    pub clips: u64,
    pub clips_per_episode: u32,
    /// (t, h, w) of a clip's code grid.
    pub grid: [u32; 3],
    pub codebook_size: u32,
    pub frame_size: u32,
    pub clip_frames: u32,
    /// The tasks and instructions its episodes cycle through.
    pub tasks: Vec<(String, String)>,
    /// The VQ-VAE the codes are said to come from (checked like a real one's).
    pub vqvae_hash: String,
    pub seed: u64,
}

/// SplitMix64: a fast generator whose stream follows from the seed alone.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
}

/// Writes `spec` to `dir` (replacing a dataset there) one shard at a time, so
/// that writing a million clips holds one shard in memory, not the dataset.
pub fn write_synthetic_tokens(dir: &Path, spec: &SyntheticTokens) -> Result<TokenMeta, DatasetError> {
    if spec.tasks.is_empty() || spec.clips_per_episode == 0 || spec.codebook_size == 0 || spec.codebook_size > 1 << 16 {
        return Err(invalid(dir, "a synthetic token dataset needs tasks, clips per episode and a codebook of 1..65536 codes"));
    }
    let meta = TokenMeta {
        schema: TOKEN_SCHEMA,
        vqvae_hash: spec.vqvae_hash.clone(),
        source: format!("synthetic: {} clips, seed {}", spec.clips, spec.seed),
        source_hash: String::new(),
        grid: spec.grid,
        codebook_size: spec.codebook_size,
        layout: ClipLayout { clip_frames: spec.clip_frames, stride: 1, pad_start: false, fill: vpdd_config::HistoryFill::Zeros },
        frame_size: spec.frame_size,
        action_dims: 0,
        action_bins: 0,
        proprio_dims: 0,
        shift_augment: None,
        episodes: vec![],
        shards: 0,
    };
    let l = meta.tokens_per_clip();
    let mut w = TokenWriter::create(dir, meta)?;
    let mut rng = SplitMix(spec.seed);
    let (mut written, mut episode) = (0u64, 0u32);
    while written < spec.clips {
        let clips = (spec.clips - written).min(spec.clips_per_episode as u64) as usize;
        let (task, instruction) = &spec.tasks[episode as usize % spec.tasks.len()];
        let video = (0..clips * l).map(|_| (rng.next() % spec.codebook_size as u64) as u16).collect();
        w.push(TokenEpisodeData {
            task: task.clone(),
            instruction: instruction.clone(),
            source_episode: episode,
            video,
            ..Default::default()
        })?;
        written += clips as u64;
        episode += 1;
    }
    w.finish(&[])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tokens::TokenDataset;

    fn spec(clips: u64) -> SyntheticTokens {
        SyntheticTokens {
            clips,
            clips_per_episode: 7,
            grid: [1, 2, 3],
            codebook_size: 5,
            frame_size: 8,
            clip_frames: 4,
            tasks: vec![("a".into(), "do a".into()), ("b".into(), "do b".into())],
            vqvae_hash: "h".into(),
            seed: 3,
        }
    }

    /// The dataset holds exactly the clips asked for, in whole episodes of
    /// the asked length but the last, every code within the codebook, every
    /// code of the codebook used, and the same codes again from the same seed.
    #[test]
    fn synthetic_tokens_hold_the_clips_asked_for_reproducibly() {
        let dir = std::env::temp_dir().join(format!("vpdd-synth-{}", std::process::id()));
        let m = write_synthetic_tokens(&dir, &spec(30)).unwrap();
        let ds = TokenDataset::open(&dir).unwrap();
        let clips: Vec<u32> = ds.meta.episodes.iter().map(|e| e.clips).collect();
        assert_eq!(clips, vec![7, 7, 7, 7, 2]);
        let tasks: Vec<&str> = ds.meta.episodes.iter().map(|e| e.task.as_str()).collect();
        assert_eq!(tasks, vec!["a", "b", "a", "b", "a"]);
        let codes: Vec<u16> = (0..ds.len()).flat_map(|e| ds.episode(e).unwrap().video).collect();
        assert_eq!(codes.len(), 30 * 6);
        assert!(codes.iter().all(|&c| c < 5));
        assert!((0..5).all(|c| codes.contains(&c)), "a code never drawn: {codes:?}");
        ds.require_vqvae("h", Path::new("synthetic")).unwrap();
        assert_eq!(m.episodes, ds.meta.episodes);
        write_synthetic_tokens(&dir, &spec(30)).unwrap();
        let again: Vec<u16> = (0..ds.len()).flat_map(|e| TokenDataset::open(&dir).unwrap().episode(e).unwrap().video).collect();
        assert_eq!(again, codes, "the same seed gave other codes");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
