//! Clips of consecutive frames drawn from episode datasets, split into a
//! training and a held-out part by episode (never by clip, so no held-out
//! frame was seen in training).

use crate::episodes::{DatasetError, EpisodeDataset};

/// One clip: `frames` consecutive frames of an episode from `start`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClipRef {
    pub dataset: usize,
    pub episode: usize,
    pub start: usize,
    /// Zero-filled frames before the episode's first one (then `start` is 0):
    /// the policy's history at an episode's first steps.
    pub padded: usize,
}

/// Every clip start of every episode, split by episode: an episode is
/// held out when a hash of (dataset, episode) falls below `held_out`; at least
/// one episode is held out whenever there are two or more. With stride 1,
/// robot episodes (datasets with actions) also give their zero-filled first
/// clips, which the VQ-VAE must encode for the policy.
pub fn split_clips(datasets: &[EpisodeDataset], frames: usize, stride: usize, held_out: f64) -> (Vec<ClipRef>, Vec<ClipRef>) {
    let mut episodes: Vec<(usize, usize, usize, f64)> = Vec::new();
    let padded_starts = |d: usize| if stride == 1 && datasets[d].meta.spec.action_dims > 0 { frames - 1 } else { 0 };
    for (d, ds) in datasets.iter().enumerate() {
        for (e, rec) in ds.meta.episodes.iter().enumerate() {
            let mut h = (d as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (e as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9) ^ rec.seed;
            h ^= h >> 31;
            h = h.wrapping_mul(0x94d0_49bb_1331_11eb);
            h ^= h >> 29;
            episodes.push((d, e, rec.length as usize + 1, (h >> 11) as f64 / (1u64 << 53) as f64));
        }
    }
    let mut hold: Vec<bool> = episodes.iter().map(|e| e.3 < held_out).collect();
    if held_out > 0.0 && episodes.len() >= 2 && !hold.iter().any(|&h| h) {
        let lowest = (0..episodes.len()).min_by(|&a, &b| episodes[a].3.total_cmp(&episodes[b].3)).expect("episodes");
        hold[lowest] = true;
    }
    let (mut train, mut test) = (Vec::new(), Vec::new());
    for ((d, e, n, _), held) in episodes.into_iter().zip(hold) {
        let starts = (0..n.saturating_sub(frames - 1)).step_by(stride.max(1));
        let padded = (1..=padded_starts(d).min(n)).map(|padded| ClipRef { dataset: d, episode: e, start: 0, padded });
        let refs = starts.map(|start| ClipRef { dataset: d, episode: e, start, padded: 0 }).chain(padded);
        if held {
            test.extend(refs)
        } else {
            train.extend(refs)
        }
    }
    (train, test)
}

/// The frames of a clip, `frames × size × size × 3` u8.
pub fn load_clip(datasets: &[EpisodeDataset], clip: ClipRef, frames: usize) -> Result<Vec<u8>, DatasetError> {
    let ds = &datasets[clip.dataset];
    if clip.padded == 0 {
        return ds.frames(clip.episode, clip.start, frames);
    }
    let frame_bytes = (ds.meta.spec.frame_size as usize).pow(2) * 3;
    let mut out = vec![0u8; clip.padded * frame_bytes];
    out.extend(ds.frames(clip.episode, 0, frames - clip.padded)?);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episodes::{DatasetSpec, Episode, EpisodeWriter};

    #[test]
    fn clips_cover_episodes_and_the_split_is_by_episode() {
        let dir = std::env::temp_dir().join(format!("vpdd-clips-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let spec = DatasetSpec {
            producer: "t".into(),
            frame_size: 2,
            camera: "c".into(),
            tasks: vec!["a".into()],
            action_dims: 1,
            proprio_dims: 0,
            settings: serde_json::json!({}),
        };
        let mut w = EpisodeWriter::create_or_resume(&dir, spec).unwrap();
        for i in 0..10u32 {
            // 6 actions → 7 frames, frame f filled with 10·episode + f
            let frames = (0..7).flat_map(|f| vec![(10 * i + f) as u8; 12]).collect();
            w.push(Episode {
                task: "a".into(),
                slot: i,
                seed: i as u64,
                success: true,
                frames,
                actions: vec![0.0; 6],
                ..Default::default()
            })
            .unwrap();
        }
        w.finish().unwrap();
        let ds = vec![EpisodeDataset::open(&dir).unwrap()];
        let (train, test) = split_clips(&ds, 4, 1, 0.2);
        assert_eq!(train.len() + test.len(), 10 * (4 + 3), "7 frames give 4 clips of 4, and 3 zero-filled ones");
        assert!(!test.is_empty() && !train.is_empty());
        for t in &test {
            assert!(train.iter().all(|c| c.episode != t.episode), "episode {} is in both parts", t.episode);
        }
        let padded = *train.iter().find(|c| c.padded == 3).unwrap();
        let clip = load_clip(&ds, padded, 4).unwrap();
        assert!(clip[..3 * 12].iter().all(|&b| b == 0), "three zero frames first");
        assert_eq!(clip[3 * 12] as usize, 10 * padded.episode, "then the episode's first frame");
        let c = train[1];
        let clip = load_clip(&ds, c, 4).unwrap();
        assert_eq!(clip.len(), 4 * 12);
        assert_eq!(clip[0] as usize, 10 * c.episode + c.start);
        assert_eq!(clip[3 * 12] as usize, 10 * c.episode + c.start + 3);
        let (all, none) = split_clips(&ds, 4, 2, 0.0);
        assert_eq!((all.len(), none.len()), (20, 0));
        std::fs::remove_dir_all(dir).unwrap();
    }
}
