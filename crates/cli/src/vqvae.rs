//! `vpdd vqvae ...`.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use vpdd_config::Config;
use vpdd_train::vqvae::{train_vqvae, VqVaeTrain};

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Clip datasets (repeat for several: robot demos, ingested human videos).
    #[arg(long = "data", required = true)]
    data: Vec<PathBuf>,
    /// Output folder: vqvae.safetensors, vqvae.json, metrics.jsonl.
    #[arg(long)]
    out: PathBuf,
    /// Config (file or preset) whose [vqvae] and [data] sections are used.
    #[arg(long, default_value = vpdd_config::DEFAULT_PRESET)]
    config: String,
    /// Training steps (default: vqvae.steps of the config).
    #[arg(long)]
    steps: Option<u64>,
    /// Continue the checkpoint in --out.
    #[arg(long)]
    resume: bool,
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
        let mut config = Config::load(&self.config)?;
        if let Some(s) = self.steps {
            config.vqvae.steps = s;
        }
        anyhow::ensure!((0.0..1.0).contains(&self.held_out), "--held-out must be in [0, 1)");
        anyhow::ensure!(self.eval_every >= 1 && self.checkpoint_every >= 1, "--eval-every and --checkpoint-every must be at least 1");
        let opts = VqVaeTrain {
            datasets: self.data,
            out: self.out,
            config,
            resume: self.resume,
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
