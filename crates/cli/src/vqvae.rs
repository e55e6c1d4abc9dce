//! `vpdd vqvae ...`.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use vpdd_models::vqvae::device;
use vpdd_models::vqvae::load_vqvae;
use vpdd_train::decode::{codes_of_episode, codes_of_token_episode, save_reconstruction};
use vpdd_train::encode::{encode_dataset, EncodeOptions};
use vpdd_train::vqvae::{train_vqvae, train_vqvae_in, VqVaeTrain};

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
        let trained = crate::stages::alone_or_ranked(|nccl| match nccl {
            None => train_vqvae(&opts),
            Some(c) => train_vqvae_in(&opts, c, c.device),
        })?;
        // Rank 0 reports for a data-parallel world.
        let Some(m) = trained else { return Ok(()) };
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
    /// Start clips at the episode's first full clip instead of filling the history before it (with the config's
    /// data.history_fill).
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
            fill: config.data.history_fill,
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
        let e = match (&self.tokens, &self.data) {
            (Some(dir), None) => codes_of_token_episode(&vqvae, dir, self.episode)?,
            (None, Some(dir)) => codes_of_episode(&vqvae, dir, self.episode)?,
            _ => anyhow::bail!("give --tokens DIR (a token dataset) or --data DIR (an episode dataset)"),
        };
        let r = save_reconstruction(&vqvae, &e, self.clips, self.scale, &self.out)?;
        match r.psnr {
            Some(psnr) => println!("episode {} {}: {} clips, reconstruction PSNR {psnr:.2} dB", self.episode, e.what, r.clips),
            None => println!("episode {} {}: {} clips (no original frames to compare with)", self.episode, e.what, r.clips),
        }
        println!(
            "wrote {} (rows: clips; {}) and {}",
            r.png.display(),
            if e.original.is_some() { "original | decoded" } else { "decoded" },
            r.gif.display()
        );
        Ok(())
    }
}
