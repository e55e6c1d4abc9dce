//! `vpdd vqvae ...`.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use vpdd_data::tokens::{clip_ending_at, TokenDataset};
use vpdd_data::visual::{frames_to_images, grid, save_gif, save_png, upscale};
use vpdd_data::EpisodeDataset;
use vpdd_models::vqvae::device;
use vpdd_models::vqvae::{decode_codes, encode_clips, load_vqvae};
use vpdd_train::encode::{encode_dataset, EncodeOptions};
use vpdd_train::vqvae::{train_vqvae, VqVaeTrain};

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Clip datasets (repeat for several: robot demos, ingested human videos).
    #[arg(long = "data", required = true)]
    data: Vec<PathBuf>,
    #[command(flatten)]
    training: crate::stages::TrainingArgs,
    /// Fraction of episodes held out for evaluation.
    #[arg(long, default_value_t = 0.1)]
    held_out: f64,
    #[arg(long, default_value_t = 200)]
    eval_every: u64,
    #[arg(long, default_value_t = 500)]
    checkpoint_every: u64,
}

impl TrainArgs {
    pub fn run(self) -> Result<()> {
        let config = self.training.config(|c| &mut c.vqvae.steps)?;
        anyhow::ensure!((0.0..1.0).contains(&self.held_out), "--held-out must be in [0, 1)");
        anyhow::ensure!(self.eval_every >= 1 && self.checkpoint_every >= 1, "--eval-every and --checkpoint-every must be at least 1");
        let opts = VqVaeTrain {
            datasets: self.data,
            out: self.training.out,
            config,
            resume: self.training.resume,
            held_out: self.held_out,
            eval_every: self.eval_every,
            checkpoint_every: self.checkpoint_every,
            progress: true,
        };
        let start = std::time::Instant::now();
        let m = train_vqvae(&opts)?;
        println!(
            "step {}: loss {:.4}, train PSNR {:.2} dB, held-out PSNR {}, held-out codes used {}, {:.0} s",
            m.step,
            m.loss,
            m.psnr,
            m.held_out_psnr.map(|p| format!("{p:.2} dB")).unwrap_or_else(|| "-".into()),
            m.held_out_codes_used.map(|u| format!("{:.0} %", 100.0 * u)).unwrap_or_else(|| "-".into()),
            start.elapsed().as_secs_f64()
        );
        println!("checkpoint in {}", opts.out.display());
        Ok(())
    }
}

#[derive(Args, Debug)]
pub struct EncodeArgs {
    /// The episode dataset to encode (robot demos or ingested videos).
    #[arg(long)]
    data: PathBuf,
    /// The VQ-VAE checkpoint folder (`vqvae train --out`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The token dataset to write (replaced when it exists).
    #[arg(long)]
    out: PathBuf,
    /// Config (file or preset) whose [actions] section bins the actions.
    #[arg(long, default_value = vpdd_config::DEFAULT_PRESET)]
    config: String,
    /// Frames between clips: 1 gives a history clip at every step (robot demos).
    #[arg(long, default_value_t = 1)]
    stride: u32,
    /// Start clips at the episode's first full clip instead of zero-filling the history before it.
    #[arg(long)]
    no_pad_start: bool,
    /// Clips per encoder call.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Reuse this action tokenizer (actions.json) instead of fitting one on the dataset.
    #[arg(long)]
    action_tokenizer: Option<PathBuf>,
    /// Leave out the shifted copies that the config's data.shift_augment asks for.
    #[arg(long)]
    no_shift_augment: bool,
}

impl EncodeArgs {
    pub fn run(self) -> Result<()> {
        let config = crate::commands::load_config(&self.config)?;
        let vqvae = load_vqvae(&self.checkpoint, device(&config))?;
        let has_actions = vpdd_data::EpisodeDataset::open(&self.data)?.meta.spec.action_dims > 0;
        let opts = EncodeOptions {
            source: self.data,
            out: self.out,
            stride: self.stride,
            pad_start: !self.no_pad_start,
            batch: self.batch,
            actions: config.actions.clone(),
            action_tokenizer: self.action_tokenizer,
            // Robot demos only: a dataset without actions takes no copies.
            shift_augment: vpdd_train::encode::shift_record(&config).filter(|_| !self.no_shift_augment && has_actions),
            progress: true,
        };
        let start = std::time::Instant::now();
        let meta = encode_dataset(&opts, &vqvae)?;
        let clips: u64 = meta.episodes.iter().map(|e| e.clips as u64).sum();
        let secs = start.elapsed().as_secs_f64();
        println!(
            "{} episodes, {clips} clips of {} tokens ({:.0} clips/s) by VQ-VAE {} → {}",
            meta.episodes.len(),
            meta.tokens_per_clip(),
            clips as f64 / secs,
            meta.vqvae_hash,
            opts.out.display()
        );
        Ok(())
    }
}

#[derive(Args, Debug)]
pub struct DecodeArgs {
    /// The VQ-VAE checkpoint folder.
    #[arg(long)]
    checkpoint: PathBuf,
    /// A token dataset to decode (shown beside its source dataset's frames when that is still there).
    #[arg(long, conflicts_with = "data")]
    tokens: Option<PathBuf>,
    /// Or an episode dataset: its clips are encoded and decoded (a reconstruction check).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Which episode: of a token dataset, its index there (shifted copies follow their demo).
    #[arg(long, default_value_t = 0)]
    episode: usize,
    /// Clips shown in the PNG strip (evenly spaced over the episode).
    #[arg(long, default_value_t = 6)]
    clips: usize,
    /// Output prefix: writes PREFIX.png (strip) and PREFIX.gif (the episode, original | decoded).
    #[arg(long)]
    out: PathBuf,
    /// Upscaling of the pictures.
    #[arg(long, default_value_t = 3)]
    scale: u32,
}

impl DecodeArgs {
    pub fn run(self) -> Result<()> {
        let vqvae = load_vqvae(&self.checkpoint, tch::Device::cuda_if_available())?;
        let d = &vqvae.config.data;
        let (size, f) = (d.frame_size, d.clip_frames as usize);
        let frame_bytes = (size * size * 3) as usize;
        // (codes of every clip, the episode's frames when known, where each clip ends)
        let (codes, original, ends, what) = match (&self.tokens, &self.data) {
            (Some(dir), None) => {
                let ds = TokenDataset::open(dir)?;
                ds.require_vqvae(&vqvae.hash, &vqvae.weights)?;
                let ep = ds.episode(self.episode)?;
                let ends: Vec<usize> = ds.meta.layout.clip_ends(usize::MAX).take(ep.record.clips as usize).collect();
                let src = EpisodeDataset::open(std::path::Path::new(&ds.meta.source)).ok();
                let original = src
                    .filter(|s| vpdd_train::encode::source_hash(&s.dir).ok().as_deref() == Some(ds.meta.source_hash.as_str()))
                    .and_then(|s| s.episode(ep.record.source_episode as usize).ok().map(|e| e.frames))
                    // A shifted copy is shown beside its source's frames moved the same way.
                    .map(|frames| match ep.record.shift {
                        Some([dx, dy]) => vpdd_data::clips::shift_frames(&frames, size as usize, dx, dy),
                        None => frames,
                    });
                let copy = ep
                    .record
                    .shift
                    .map_or(String::new(), |[dx, dy]| format!(", shifted copy ({dx}, {dy}) of demo {}", ep.record.source_episode));
                let what = format!("{} \"{}\"{copy}", ep.record.task, ep.record.instruction);
                (ep.video, original, ends, what)
            }
            (None, Some(dir)) => {
                let ds = EpisodeDataset::open(dir)?;
                let ep = ds.episode(self.episode)?;
                let ends: Vec<usize> = (0..ep.frames.len() / frame_bytes).collect();
                let clips: Vec<u8> = ends.iter().flat_map(|&e| clip_ending_at(&ep.frames, frame_bytes, e, f)).collect();
                let codes = clips.chunks(64 * f * frame_bytes).map(|c| encode_clips(&vqvae, c)).collect::<Result<Vec<_>>>()?.concat();
                let what = format!("{} \"{}\"", ep.record.task, ep.record.instruction);
                (codes, Some(ep.frames), ends, what)
            }
            _ => anyhow::bail!("give --tokens DIR (a token dataset) or --data DIR (an episode dataset)"),
        };
        let decoded = decode_codes(&vqvae, &codes)?;
        let clip_bytes = f * frame_bytes;
        let n = decoded.len() / clip_bytes;
        let clip_images = |c: usize| frames_to_images(&decoded[c * clip_bytes..(c + 1) * clip_bytes], size);
        let original_clip = |c: usize| original.as_ref().map(|o| frames_to_images(&clip_ending_at(o, frame_bytes, ends[c], f), size));
        // Strip: one row per chosen clip, its original frames then the decoded ones.
        let k = self.clips.clamp(1, n);
        let shown: Vec<usize> = (0..k).map(|i| if k == 1 { 0 } else { i * (n - 1) / (k - 1) }).collect();
        let mut cells = Vec::new();
        for &c in &shown {
            cells.extend(original_clip(c).unwrap_or_default());
            cells.extend(clip_images(c));
        }
        let cols = if original.is_some() { 2 * f } else { f };
        let strip = upscale(&grid(&cells, cols), self.scale);
        // GIF: the last frame of each clip, i.e. the episode as the tokens see it.
        let gif: Vec<_> = (0..n)
            .map(|c| {
                let dec = clip_images(c).pop().expect("a frame");
                let img = match original_clip(c) {
                    Some(mut o) => grid(&[o.pop().expect("a frame"), dec], 2),
                    None => dec,
                };
                upscale(&img, self.scale)
            })
            .collect();
        let (png, gif_path) = (self.out.with_extension("png"), self.out.with_extension("gif"));
        save_png(&strip, &png)?;
        save_gif(&gif, 10, &gif_path)?;
        if let Some(o) = &original {
            // Clips of equal size: the PSNR of them all is the one over their concatenation.
            let originals: Vec<u8> = (0..n).flat_map(|c| clip_ending_at(o, frame_bytes, ends[c], f)).collect();
            println!(
                "episode {} {what}: {n} clips, reconstruction PSNR {:.2} dB",
                self.episode,
                vpdd_data::clips::psnr(&originals, &decoded)
            );
        } else {
            println!("episode {} {what}: {n} clips (no original frames to compare with)", self.episode);
        }
        println!(
            "wrote {} (rows: clips; {}) and {}",
            png.display(),
            if original.is_some() { "original | decoded" } else { "decoded" },
            gif_path.display()
        );
        Ok(())
    }
}
