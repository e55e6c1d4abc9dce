//! `vpdd baseline mtdt train|eval`: the paper's Video-MTDT baseline, trained
//! on the same demo tokens as p_θ2 and evaluated by the same loop as VPDD.

use crate::embed::EncoderArgs;
use crate::stages::{set_execute, timed, EpisodeArgs, StageArgs};
use anyhow::Result;
use clap::{Args, Subcommand};
use std::path::PathBuf;
use vpdd_models::vqvae::load_vqvae;
use vpdd_pipeline::instructions_of;
use vpdd_policy::mtdt::MtdtPolicy;
use vpdd_policy::Actor;

#[derive(Subcommand, Debug)]
pub enum BaselineCommand {
    /// Video-MTDT: a multi-task Decision Transformer over the same video tokens and action bins,
    /// trained by behaviour cloning (the paper's first baseline).
    Mtdt {
        #[command(subcommand)]
        what: MtdtCommand,
    },
}

#[derive(Subcommand, Debug)]
pub enum MtdtCommand {
    /// Train it on robot demo tokens, with p_θ2's sizes and the `[finetune]` schedule.
    Train(MtdtTrainArgs),
    /// Closed-loop evaluation in the simulator, as `vpdd eval metaworld` runs VPDD.
    Eval(MtdtEvalArgs),
}

#[derive(Args, Debug)]
pub struct MtdtTrainArgs {
    /// Robot demo token datasets (with actions).
    #[arg(long = "tokens", required = true)]
    tokens: Vec<PathBuf>,
    /// The VQ-VAE the tokens were encoded with.
    #[arg(long)]
    vqvae: PathBuf,
    #[command(flatten)]
    stage: StageArgs,
}

#[derive(Args, Debug)]
pub struct MtdtEvalArgs {
    #[arg(long)]
    vqvae: PathBuf,
    /// The training folder of `vpdd baseline mtdt train`.
    #[arg(long)]
    model: PathBuf,
    #[arg(long, default_value = vpdd_config::DEFAULT_PRESET)]
    config: String,
    /// Planned actions executed per decision (default: eval.execute).
    #[arg(long)]
    execute: Option<u32>,
    #[command(flatten)]
    encoder: EncoderArgs,
    #[command(flatten)]
    episodes: EpisodeArgs,
}

impl BaselineCommand {
    pub fn run(self) -> Result<()> {
        match self {
            BaselineCommand::Mtdt { what: MtdtCommand::Train(a) } => a.run(),
            BaselineCommand::Mtdt { what: MtdtCommand::Eval(a) } => a.run(),
        }
    }
}

impl MtdtTrainArgs {
    fn run(self) -> Result<()> {
        let config = self.stage.config(|c| &mut c.finetune)?;
        let instructions = instructions_of(&self.stage.encoder.load()?, &self.tokens, &[])?;
        let vqvae = load_vqvae(&self.vqvae, vpdd_models::vqvae::device(&config))?;
        let (out, resume, steps) = (self.stage.training.out, self.stage.training.resume, config.finetune.steps);
        let opts = vpdd_train::mtdt::MtdtOptions { tokens: self.tokens, vqvae: &vqvae, out, config, instructions, resume, progress: true };
        timed("Video-MTDT", steps, &opts.out, || vpdd_train::mtdt::train_mtdt(&opts))
    }
}

impl MtdtEvalArgs {
    fn run(self) -> Result<()> {
        let mut config = crate::commands::load_config(&self.config)?;
        set_execute(&mut config, self.execute)?;
        let (tasks, texts) = self.episodes.tasks(&config)?;
        let vqvae = load_vqvae(&self.vqvae, vpdd_models::vqvae::device(&config))?;
        let instructions = instructions_of(&self.encoder.load()?, &[], &texts)?;
        let policy = MtdtPolicy::load(&config, vqvae, &self.model, instructions)?;
        self.episodes.run(&config, tasks, &Actor::Mtdt(&policy))
    }
}
