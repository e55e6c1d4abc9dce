//! `vpdd vqvae decode`: an episode's clips through the VQ-VAE and back,
//! shown beside the original frames where they are known (a reconstruction
//! check), as a PNG strip and a GIF.

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use vpdd_config::HistoryFill;
use vpdd_data::tokens::{clip_ending_at, TokenDataset};
use vpdd_data::visual::{frames_to_images, grid, save_gif, save_png, upscale};
use vpdd_data::EpisodeDataset;
use vpdd_models::vqvae::{decode_codes, encode_clips, TrainedVqVae};

/// An episode's codes, clip by clip, with the frames they came from where known.
pub struct EpisodeCodes {
    /// `clips × t·h·w` codes.
    pub codes: Vec<u16>,
    /// The episode's frames (a shifted copy's moved the same way), when known.
    pub original: Option<Vec<u8>>,
    /// The frame each clip ends at.
    pub ends: Vec<usize>,
    /// What fills a clip's frames before the episode's start.
    pub fill: HistoryFill,
    /// Task, instruction and (for a shifted copy) its offset, for people.
    pub what: String,
}

/// Episode `episode` of the token dataset `dir`, with its source frames when
/// the source dataset is still there and unchanged.
pub fn codes_of_token_episode(vqvae: &TrainedVqVae, dir: &Path, episode: usize) -> Result<EpisodeCodes> {
    let size = vqvae.config.data.frame_size;
    let ds = TokenDataset::open(dir)?;
    ds.require_vqvae(&vqvae.hash, &vqvae.weights)?;
    let ep = ds.episode(episode)?;
    let ends: Vec<usize> = ds.meta.layout.clip_ends(usize::MAX).take(ep.record.clips as usize).collect();
    let original = crate::encode::source_of(&ds)
        .ok()
        .and_then(|s| s.episode(ep.record.source_episode as usize).ok().map(|e| e.frames))
        // A shifted copy is shown beside its source's frames moved the same way.
        .map(|frames| crate::encode::frames_as_encoded(&frames, ep.record.shift, size as usize).into_owned());
    let copy =
        ep.record.shift.map_or(String::new(), |[dx, dy]| format!(", shifted copy ({dx}, {dy}) of demo {}", ep.record.source_episode));
    let what = format!("{} \"{}\"{copy}", ep.record.task, ep.record.instruction);
    Ok(EpisodeCodes { codes: ep.video, original, ends, fill: ds.meta.layout.fill, what })
}

/// Every clip of episode `episode` of the episode dataset `dir`, encoded.
pub fn codes_of_episode(vqvae: &TrainedVqVae, dir: &Path, episode: usize) -> Result<EpisodeCodes> {
    let d = &vqvae.config.data;
    let (frame_bytes, f) = (d.frame_bytes(), d.clip_frames as usize);
    let ds = EpisodeDataset::open(dir)?;
    ds.require_frames(d).with_context(|| format!("the VQ-VAE in {} was trained on other frames", vqvae.weights.display()))?;
    let ep = ds.episode(episode)?;
    let ends: Vec<usize> = (0..ep.frames.len() / frame_bytes).collect();
    let clips: Vec<u8> = ends.iter().flat_map(|&e| clip_ending_at(&ep.frames, frame_bytes, e, f, d.history_fill)).collect();
    let codes = clips.chunks(64 * f * frame_bytes).map(|c| encode_clips(vqvae, c)).collect::<Result<Vec<_>>>()?.concat();
    let what = format!("{} \"{}\"", ep.record.task, ep.record.instruction);
    Ok(EpisodeCodes { codes, original: Some(ep.frames), ends, fill: d.history_fill, what })
}

/// What [`save_reconstruction`] wrote.
pub struct Reconstruction {
    pub clips: usize,
    /// PSNR of the decoded clips against the original ones, when known.
    pub psnr: Option<f64>,
    pub png: PathBuf,
    pub gif: PathBuf,
}

/// The decoded clips of `e` as `out`.png (a strip of `shown` clips evenly
/// spaced over the episode, original | decoded per row) and `out`.gif (the
/// last frame of each clip: the episode as the tokens see it), upscaled `scale`×.
pub fn save_reconstruction(vqvae: &TrainedVqVae, e: &EpisodeCodes, shown: usize, scale: u32, out: &Path) -> Result<Reconstruction> {
    let d = &vqvae.config.data;
    let (size, views, f) = (d.frame_size, d.views(), d.clip_frames as usize);
    let frame_bytes = d.frame_bytes();
    let decoded = decode_codes(vqvae, &e.codes)?;
    let clip_bytes = f * frame_bytes;
    let n = decoded.len() / clip_bytes;
    let clip_images = |c: usize| frames_to_images(&decoded[c * clip_bytes..(c + 1) * clip_bytes], size, views);
    let original_clip =
        |c: usize| e.original.as_ref().map(|o| frames_to_images(&clip_ending_at(o, frame_bytes, e.ends[c], f, e.fill), size, views));
    let k = shown.clamp(1, n);
    let rows: Vec<usize> = (0..k).map(|i| if k == 1 { 0 } else { i * (n - 1) / (k - 1) }).collect();
    let mut cells = Vec::new();
    for &c in &rows {
        cells.extend(original_clip(c).unwrap_or_default());
        cells.extend(clip_images(c));
    }
    let cols = if e.original.is_some() { 2 * f } else { f };
    let strip = upscale(&grid(&cells, cols), scale);
    let gif: Vec<_> = (0..n)
        .map(|c| {
            let dec = clip_images(c).pop().expect("a frame");
            let img = match original_clip(c) {
                Some(mut o) => grid(&[o.pop().expect("a frame"), dec], 2),
                None => dec,
            };
            upscale(&img, scale)
        })
        .collect();
    let (png, gif_path) = (out.with_extension("png"), out.with_extension("gif"));
    save_png(&strip, &png)?;
    save_gif(&gif, 10, &gif_path)?;
    // Clips of equal size: the PSNR of them all is the one over their concatenation.
    let psnr = e.original.as_ref().map(|o| {
        let originals: Vec<u8> = (0..n).flat_map(|c| clip_ending_at(o, frame_bytes, e.ends[c], f, e.fill)).collect();
        vpdd_data::clips::psnr(&originals, &decoded)
    });
    Ok(Reconstruction { clips: n, psnr, png, gif: gif_path })
}
