//! Clips of consecutive frames drawn from episode datasets, split into a
//! training and a held-out part by episode (never by clip, so no held-out
//! frame was seen in training).

use crate::episodes::{DatasetError, EpisodeDataset};
use crate::tokens::fill_front;
use vpdd_config::HistoryFill;

/// One clip: `frames` consecutive frames of an episode from `start`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClipRef {
    pub dataset: usize,
    pub episode: usize,
    pub start: usize,
    /// Filled frames before the episode's first one (then `start` is 0):
    /// the policy's history at an episode's first steps.
    pub padded: usize,
}

/// Every clip start of every episode, split by episode: an episode is
/// held out when a hash of (dataset, episode) falls below `held_out`; at least
/// one episode is held out whenever there are two or more. With stride 1,
/// robot episodes (datasets with actions) also give their filled first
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

/// The frames of a clip, `frames × (views · size) × size × 3` u8, its
/// padded frames made by `fill`.
pub fn load_clip(datasets: &[EpisodeDataset], clip: ClipRef, frames: usize, fill: HistoryFill) -> Result<Vec<u8>, DatasetError> {
    let ds = &datasets[clip.dataset];
    if clip.padded == 0 {
        return ds.frames(clip.episode, clip.start, frames);
    }
    Ok(fill_front(&ds.frames(clip.episode, 0, frames - clip.padded)?, ds.meta.spec.frame_bytes(), clip.padded, fill))
}

/// PSNR of two u8 clips of equal length (255 peak); 99 dB when equal.
pub fn psnr(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len(), "clips of equal size");
    let mse = a.iter().zip(b).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum::<f64>() / a.len().max(1) as f64;
    psnr_of_mse(mse, 255.0)
}

/// PSNR of a mean squared error `mse` on values whose range is `peak`
/// wide; 99 dB for no error.
pub fn psnr_of_mse(mse: f64, peak: f64) -> f64 {
    if mse <= 0.0 {
        99.0
    } else {
        10.0 * (peak * peak / mse).log10()
    }
}

/// The Gaussian window of SSIM (Wang et al. 2004): 11 taps, σ = 1.5, summing to 1.
fn ssim_window(taps: usize) -> Vec<f64> {
    let c = (taps as f64 - 1.0) / 2.0;
    let w: Vec<f64> = (0..taps).map(|i| (-((i as f64 - c).powi(2)) / (2.0 * 1.5 * 1.5)).exp()).collect();
    let sum: f64 = w.iter().sum();
    w.into_iter().map(|v| v / sum).collect()
}

/// `x` (`h × w`, row-major) filtered by the separable window `k` over the
/// valid positions only: `(h − t + 1) × (w − t + 1)`.
fn filter_valid(x: &[f64], h: usize, w: usize, k: &[f64]) -> Vec<f64> {
    let t = k.len();
    let (oh, ow) = (h + 1 - t, w + 1 - t);
    let rows: Vec<f64> =
        (0..h).flat_map(|r| (0..ow).map(move |c| (r, c))).map(|(r, c)| (0..t).map(|i| k[i] * x[r * w + c + i]).sum()).collect();
    (0..oh).flat_map(|r| (0..ow).map(move |c| (r, c))).map(|(r, c)| (0..t).map(|i| k[i] * rows[(r + i) * ow + c]).sum()).collect()
}

/// Mean SSIM (Wang et al. 2004: 11-tap Gaussian window of σ 1.5, K₁ 0.01,
/// K₂ 0.03, 255 peak, valid positions, each RGB channel) of two u8 clips of
/// equal length whose images are `size × size × 3` back to back (a
/// multi-view frame is its views' images in turn, so no window straddles
/// two views). 1 when equal.
pub fn ssim(a: &[u8], b: &[u8], size: usize) -> f64 {
    assert_eq!(a.len(), b.len(), "clips of equal size");
    let image = size * size * 3;
    assert!(size >= 1 && a.len() % image == 0, "whole {size}×{size}×3 images");
    let k = ssim_window(size.min(11));
    let (c1, c2) = ((0.01f64 * 255.0).powi(2), (0.03f64 * 255.0).powi(2));
    let (mut total, mut n) = (0.0, 0usize);
    for (ia, ib) in a.chunks_exact(image).zip(b.chunks_exact(image)) {
        for ch in 0..3 {
            let x: Vec<f64> = ia.iter().skip(ch).step_by(3).map(|&v| v as f64).collect();
            let y: Vec<f64> = ib.iter().skip(ch).step_by(3).map(|&v| v as f64).collect();
            let prod = |p: &[f64], q: &[f64]| p.iter().zip(q).map(|(u, v)| u * v).collect::<Vec<f64>>();
            let f = |z: &[f64]| filter_valid(z, size, size, &k);
            let (mx, my, xx, yy, xy) = (f(&x), f(&y), f(&prod(&x, &x)), f(&prod(&y, &y)), f(&prod(&x, &y)));
            for i in 0..mx.len() {
                let (vx, vy, cxy) = (xx[i] - mx[i] * mx[i], yy[i] - my[i] * my[i], xy[i] - mx[i] * my[i]);
                total += (2.0 * mx[i] * my[i] + c1) * (2.0 * cxy + c2) / ((mx[i] * mx[i] + my[i] * my[i] + c1) * (vx + vy + c2));
                n += 1;
            }
        }
    }
    total / n.max(1) as f64
}

#[cfg(test)]
mod tests {
    #[test]
    fn psnr_matches_its_formula() {
        let a = vec![0u8; 100];
        let mut b = a.clone();
        assert_eq!(psnr(&a, &b), 99.0);
        b[0] = 10; // mse = 100 / 100 = 1
        assert!((psnr(&a, &b) - 20.0 * 255f64.log10()).abs() < 1e-9);
        let c = vec![255u8; 100]; // mse = 255²: 0 dB
        assert!(psnr(&a, &c).abs() < 1e-9);
        // On a unit range (the VQ-VAE's clips in [-0.5, 0.5]): 10·log10(1/mse).
        assert!((psnr_of_mse(0.01, 1.0) - 20.0).abs() < 1e-9);
        assert_eq!(psnr_of_mse(0.0, 1.0), 99.0);
    }

    /// SSIM of one channel straight from its definition: every 11×11 window,
    /// its weighted means, variances and covariance summed term by term.
    fn ssim_direct(x: &[f64], y: &[f64], size: usize) -> f64 {
        let t = size.min(11);
        let k = ssim_window(t);
        let (c1, c2) = ((0.01f64 * 255.0).powi(2), (0.03f64 * 255.0).powi(2));
        let mut total = 0.0;
        for r in 0..=size - t {
            for c in 0..=size - t {
                let (mut mx, mut my, mut xx, mut yy, mut xy) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for i in 0..t {
                    for j in 0..t {
                        let (w, u, v) = (k[i] * k[j], x[(r + i) * size + c + j], y[(r + i) * size + c + j]);
                        mx += w * u;
                        my += w * v;
                        xx += w * u * u;
                        yy += w * v * v;
                        xy += w * u * v;
                    }
                }
                let (vx, vy, cxy) = (xx - mx * mx, yy - my * my, xy - mx * my);
                total += (2.0 * mx * my + c1) * (2.0 * cxy + c2) / ((mx * mx + my * my + c1) * (vx + vy + c2));
            }
        }
        total / ((size - t + 1) * (size - t + 1)) as f64
    }

    #[test]
    fn ssim_matches_its_definition_and_its_closed_form_on_flat_images() {
        let size = 16;
        let mut seed = 7u64;
        let mut noise = |n: usize| -> Vec<u8> {
            (0..n)
                .map(|_| {
                    seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    (seed >> 56) as u8
                })
                .collect()
        };
        // two images (e.g. two views or two frames) of random pixels against a blend of them
        let a = noise(2 * size * size * 3);
        let b: Vec<u8> = a.iter().zip(noise(a.len())).map(|(&p, q)| ((p as u16 * 3 + q as u16) / 4) as u8).collect();
        let channel = |img: &[u8], i: usize, ch: usize| -> Vec<f64> {
            img[i * size * size * 3..(i + 1) * size * size * 3].iter().skip(ch).step_by(3).map(|&v| v as f64).collect()
        };
        let direct: f64 = (0..2)
            .flat_map(|i| (0..3).map(move |ch| (i, ch)))
            .map(|(i, ch)| ssim_direct(&channel(&a, i, ch), &channel(&b, i, ch), size))
            .sum::<f64>()
            / 6.0;
        let got = ssim(&a, &b, size);
        assert!((got - direct).abs() < 1e-12, "{got} vs {direct}");
        assert!(got > 0.3 && got < 0.99, "a blend is similar, not equal: {got}");
        assert!((ssim(&a, &a, size) - 1.0).abs() < 1e-12);
        // flat images p and q: no variance, so SSIM is the luminance term alone
        let (p, q) = (60.0, 200.0);
        let flat = |v: f64| vec![v as u8; size * size * 3];
        let c1 = (0.01f64 * 255.0).powi(2);
        let expected = (2.0 * p * q + c1) / (p * p + q * q + c1);
        assert!((ssim(&flat(p), &flat(q), size) - expected).abs() < 1e-9);
        // more noise, less similarity
        let worse: Vec<u8> = a.iter().zip(noise(a.len())).map(|(&p, q)| ((p as u16 + q as u16) / 2) as u8).collect();
        assert!(ssim(&a, &worse, size) < got);
    }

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
            cameras: vec![],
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
        let clip = load_clip(&ds, padded, 4, HistoryFill::Zeros).unwrap();
        assert!(clip[..3 * 12].iter().all(|&b| b == 0), "three zero frames first");
        assert_eq!(clip[3 * 12] as usize, 10 * padded.episode, "then the episode's first frame");
        let clip = load_clip(&ds, padded, 4, HistoryFill::FirstFrame).unwrap();
        assert!(clip.chunks(12).all(|f| f == &clip[3 * 12..]), "the first frame four times");
        assert_eq!(clip[0] as usize, 10 * padded.episode);
        let c = train[1];
        assert_eq!(load_clip(&ds, c, 4, HistoryFill::FirstFrame).unwrap(), load_clip(&ds, c, 4, HistoryFill::Zeros).unwrap());
        let clip = load_clip(&ds, c, 4, HistoryFill::Zeros).unwrap();
        assert_eq!(clip.len(), 4 * 12);
        assert_eq!(clip[0] as usize, 10 * c.episode + c.start);
        assert_eq!(clip[3 * 12] as usize, 10 * c.episode + c.start + 3);
        let (all, none) = split_clips(&ds, 4, 2, 0.0);
        assert_eq!((all.len(), none.len()), (20, 0));
        std::fs::remove_dir_all(dir).unwrap();
    }
}

/// Frames `n × size × size × 3` moved by (`dx`, `dy`) pixels: output pixel
/// (x, y) is input pixel (x + dx, y + dy), the nearest edge pixel where that
/// falls outside the frame (as random-shift augmentation pads by repeating
/// the border and crops). All-zero frames (a clip's padding) stay zero.
/// Multi-view frames are their views back to back, so each view is shifted
/// on its own (by the same offset) and no view's border bleeds into the next.
pub fn shift_frames(frames: &[u8], size: usize, dx: i32, dy: i32) -> Vec<u8> {
    let frame_bytes = size * size * 3;
    let mut out = vec![0u8; frames.len()];
    let at = |v: usize, d: i32| (v as i64 + d as i64).clamp(0, size as i64 - 1) as usize;
    for (src, dst) in frames.chunks_exact(frame_bytes).zip(out.chunks_exact_mut(frame_bytes)) {
        for y in 0..size {
            let sy = at(y, dy);
            for x in 0..size {
                let (s, d) = ((sy * size + at(x, dx)) * 3, (y * size + x) * 3);
                dst[d..d + 3].copy_from_slice(&src[s..s + 3]);
            }
        }
    }
    out
}

/// The offset of shifted copy `copy` (1-based) of episode `episode`, in
/// [-pixels, pixels]² but never (0, 0), a pure function of its arguments so that encoding
/// twice gives the same copies.
pub fn shift_offset(seed: u64, episode: u64, copy: u64, pixels: u32) -> (i32, i32) {
    let mut h = seed ^ episode.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ copy.wrapping_mul(0xd1b5_4a32_d192_ed03);
    let mut next = || {
        h = h.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = h;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    };
    let span = 2 * pixels as u64 + 1;
    loop {
        let dx = (next() % span) as i32 - pixels as i32;
        let dy = (next() % span) as i32 - pixels as i32;
        // (0, 0) would make the copy a duplicate of the demo.
        if (dx, dy) != (0, 0) || pixels == 0 {
            return (dx, dy);
        }
    }
}

#[cfg(test)]
mod shift_tests {
    use super::*;

    /// A frame whose every pixel differs: (x, y) holds (x, y, 7).
    fn ramp(size: usize) -> Vec<u8> {
        (0..size * size).flat_map(|i| [(i % size) as u8, (i / size) as u8, 7]).collect()
    }

    #[test]
    fn shifted_frames_match_the_pad_and_crop_formula() {
        let size = 8;
        let two: Vec<u8> = [ramp(size), ramp(size).iter().map(|v| v / 2).collect()].concat();
        assert_eq!(shift_frames(&two, size, 0, 0), two);
        for (dx, dy) in [(1, 0), (0, -2), (3, 2), (-3, -1)] {
            let out = shift_frames(&two, size, dx, dy);
            for f in 0..2 {
                for y in 0..size {
                    for x in 0..size {
                        let (sx, sy) = ((x as i32 + dx).clamp(0, 7) as usize, (y as i32 + dy).clamp(0, 7) as usize);
                        let i = f * size * size * 3;
                        assert_eq!(
                            out[i + (y * size + x) * 3..][..3],
                            two[i + (sy * size + sx) * 3..][..3],
                            "shift ({dx}, {dy}) frame {f} pixel ({x}, {y})"
                        );
                    }
                }
            }
        }
        assert!(shift_frames(&vec![0u8; size * size * 3], size, 2, -3).iter().all(|&v| v == 0));
    }

    #[test]
    fn shift_offsets_are_reproducible_bounded_and_cover_the_square() {
        let mut seen = std::collections::BTreeSet::new();
        for e in 0..200 {
            for c in 1..=4 {
                let (dx, dy) = shift_offset(5, e, c, 2);
                assert_eq!((dx, dy), shift_offset(5, e, c, 2));
                assert!(dx.abs() <= 2 && dy.abs() <= 2, "({dx}, {dy})");
                seen.insert((dx, dy));
            }
        }
        assert_eq!(seen.len(), 24, "every offset of [-2, 2]² but (0, 0) is drawn");
        assert!(!seen.contains(&(0, 0)));
        assert_ne!(shift_offset(5, 0, 1, 4), shift_offset(6, 0, 1, 4));
    }
}
