//! `vpdd pretrain`, `vpdd finetune`, `vpdd eval metaworld`, `vpdd predict`.

use crate::embed::EncoderArgs;
use anyhow::{Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use std::time::Duration;
use vpdd_config::Config;
use vpdd_data::EpisodeDataset;
use vpdd_models::vqvae::load_vqvae;
use vpdd_pipeline::{instructions_of, EVAL_SEED_OFFSET};
use vpdd_policy::{evaluate, Actor, EvalOptions, Policy};

/// What every training command takes besides its inputs.
#[derive(Args, Debug)]
pub struct TrainingArgs {
    /// Output folder: weights, state, metrics.jsonl, curves.png (resumable).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value = vpdd_config::DEFAULT_PRESET)]
    pub config: String,
    /// Training steps (default: the stage's `steps` in the config).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Continue the checkpoint in --out.
    #[arg(long)]
    pub resume: bool,
}

impl TrainingArgs {
    /// The config, with --steps applied to the stage `pick` selects.
    pub fn config(&self, pick: impl Fn(&mut Config) -> &mut u64) -> Result<Config> {
        let mut config = crate::commands::load_config(&self.config)?;
        if let Some(s) = self.steps {
            *pick(&mut config) = s;
        }
        Ok(config)
    }
}

/// What both diffusion stages take besides their inputs.
#[derive(Args, Debug)]
pub struct StageArgs {
    #[command(flatten)]
    pub(crate) training: TrainingArgs,
    #[command(flatten)]
    pub(crate) encoder: EncoderArgs,
    /// Labelled demos per task to train on: the first N of each task's (default: the stage's
    /// `demos_per_task` in the config, else all). Actionless clips are all used.
    #[arg(long)]
    demos_per_task: Option<u32>,
}

impl StageArgs {
    /// The config with --steps and --demos-per-task applied to the stage `pick` selects.
    pub(crate) fn config(&self, pick: fn(&mut Config) -> &mut vpdd_config::TrainConfig) -> Result<Config> {
        let mut config = self.training.config(|c| &mut pick(c).steps)?;
        if let Some(n) = self.demos_per_task {
            anyhow::ensure!(n >= 1, "--demos-per-task must be at least 1");
            pick(&mut config).demos_per_task = Some(n);
        }
        Ok(config)
    }
}

#[derive(Args, Debug)]
pub struct PretrainArgs {
    /// Robot demo token datasets (`vqvae encode` of `collect` output).
    #[arg(long = "tokens", required = true)]
    tokens: Vec<PathBuf>,
    /// Actionless video token datasets (`vqvae encode` of `ingest` output).
    #[arg(long = "actionless")]
    actionless: Vec<PathBuf>,
    /// Leave the actionless videos out: the paper's "w/o human" ablation.
    #[arg(long)]
    no_actionless: bool,
    /// The VQ-VAE checkpoint folder that made the tokens.
    #[arg(long)]
    vqvae: PathBuf,
    #[command(flatten)]
    stage: StageArgs,
}

impl PretrainArgs {
    /// Pre-trains p_θ1, alone or, launched by `torchrun` (or with its
    /// variables set by hand), as one rank of a data-parallel world over NCCL.
    pub fn run(self) -> Result<()> {
        let start = std::time::Instant::now();
        let trained = alone_or_ranked(|nccl| {
            let (opts, vqvae) = self.options(nccl.map(|n| n.device))?;
            match nccl {
                None => vpdd_train::pretrain::pretrain(&opts, &vqvae)?,
                Some(c) => vpdd_train::pretrain::pretrain_in(&opts, &vqvae, c)?,
            }
            Ok((opts.config.pretrain.steps, opts.out))
        })?;
        report_trained("p_θ1", trained, start)
    }

    /// What a video model's pre-training on these datasets takes (p_θ1's, or
    /// the SODA baseline's), and the VQ-VAE that made them, on `device` or the config's.
    pub(crate) fn options(
        self,
        device: Option<tch::Device>,
    ) -> Result<(vpdd_train::pretrain::PretrainOptions, vpdd_models::vqvae::TrainedVqVae)> {
        let config = self.stage.config(|c| &mut c.pretrain)?;
        let vqvae = load_vqvae(&self.vqvae, device.unwrap_or_else(|| vpdd_models::vqvae::device(&config)))?;
        let mut tokens = self.tokens;
        if !self.no_actionless {
            tokens.extend(self.actionless);
        }
        let instructions = instructions_of(&self.stage.encoder.load()?, &tokens, &[])?;
        let (out, resume) = (self.stage.training.out, self.stage.training.resume);
        Ok((vpdd_train::pretrain::PretrainOptions { tokens, out, config, instructions, resume, progress: true }, vqvae))
    }
}

#[derive(Args, Debug)]
pub struct FinetuneArgs {
    /// Robot demo token datasets (with actions).
    #[arg(long = "tokens", required = true)]
    tokens: Vec<PathBuf>,
    /// The pre-training folder (p_θ1), kept frozen.
    #[arg(long)]
    pretrained: PathBuf,
    #[command(flatten)]
    stage: StageArgs,
}

impl FinetuneArgs {
    /// Fine-tunes p_θ2, alone or, launched by `torchrun`, as one rank of a
    /// data-parallel world over NCCL (as [`PretrainArgs::run`]).
    pub fn run(self) -> Result<()> {
        let config = self.stage.config(|c| &mut c.finetune)?;
        let instructions = instructions_of(&self.stage.encoder.load()?, &self.tokens, &[])?;
        let (out, resume, steps) = (self.stage.training.out, self.stage.training.resume, config.finetune.steps);
        let (tokens, video_model) = (self.tokens, self.pretrained);
        let opts = vpdd_train::finetune::FinetuneOptions { tokens, video_model, out, config, instructions, resume, progress: true };
        let start = std::time::Instant::now();
        let trained = alone_or_ranked(|nccl| {
            match nccl {
                None => vpdd_train::finetune::finetune(&opts)?,
                Some(c) => vpdd_train::finetune::finetune_in(&opts, c, c.device)?,
            }
            Ok((steps, opts.out.clone()))
        })?;
        report_trained("p_θ2", trained, start)
    }
}

/// Runs a training stage alone or, launched by `torchrun` (or with its
/// variables set by hand), as one rank of a data-parallel world over NCCL:
/// `train` gets the world (None alone). What rank 0, or the lone process,
/// returns comes back; the other ranks get None, as they report nothing.
pub(crate) fn alone_or_ranked<T>(train: impl FnOnce(Option<&vpdd_dist::nccl::Nccl>) -> Result<T>) -> Result<Option<T>> {
    match vpdd_dist::launch::Launch::from_env()? {
        None => train(None).map(Some),
        Some(launch) => {
            let nccl = vpdd_dist::nccl::Nccl::connect(&launch)?;
            let trained = train(Some(&nccl))?;
            Ok((launch.rank == 0).then_some(trained))
        }
    }
}

/// Says how long a stage trained `network` (to the step and into the folder
/// `trained` holds; nothing on a rank other than 0).
fn report_trained(network: &str, trained: Option<(u64, PathBuf)>, start: std::time::Instant) -> Result<()> {
    if let Some((steps, out)) = trained {
        println!("{network} trained to step {steps} in {:.0} s → {}", start.elapsed().as_secs_f64(), out.display());
    }
    Ok(())
}

/// Runs a training stage and says how long it took and where its weights are.
pub(crate) fn timed(network: &str, steps: u64, out: &Path, train: impl FnOnce() -> Result<()>) -> Result<()> {
    let start = std::time::Instant::now();
    train()?;
    report_trained(network, Some((steps, out.to_path_buf())), start)
}

/// `--execute`: planned actions executed per decision, at most the horizon.
pub(crate) fn set_execute(config: &mut Config, execute: Option<u32>) -> Result<()> {
    if let Some(n) = execute {
        anyhow::ensure!((1..=config.actions.horizon).contains(&n), "--execute must be in 1..={} (actions.horizon)", config.actions.horizon);
        config.eval.execute = n;
    }
    Ok(())
}

/// Where the trained parts of a policy are.
#[derive(Args, Debug, Clone)]
pub struct PolicyArgs {
    #[arg(long)]
    vqvae: PathBuf,
    /// The pre-training folder (p_θ1).
    #[arg(long)]
    pretrained: PathBuf,
    /// The fine-tuning folder (p_θ2).
    #[arg(long)]
    finetuned: PathBuf,
    #[arg(long, default_value = vpdd_config::DEFAULT_PRESET)]
    config: String,
    /// Reverse diffusion steps per action (default: eval.sample_steps; K for the full sampler).
    #[arg(long)]
    steps: Option<usize>,
    /// How executed actions are read: `sample` (the sampler's tokens), `argmax` or `median` (of
    /// x̃0's bins at the last step) (default: eval.action_decoding).
    #[arg(long, value_parser = crate::commands::config_value::<vpdd_config::ActionDecoding>)]
    decoding: Option<vpdd_config::ActionDecoding>,
    /// Planned actions executed per decision (default: eval.execute).
    #[arg(long)]
    execute: Option<u32>,
    #[command(flatten)]
    encoder: EncoderArgs,
}

impl PolicyArgs {
    /// The config file or preset given.
    pub fn config_name(&self) -> &str {
        &self.config
    }

    pub fn load(&self, instructions: &[&str]) -> Result<Policy> {
        let mut config = crate::commands::load_config(&self.config)?;
        if let Some(d) = self.decoding {
            config.eval.action_decoding = d;
        }
        set_execute(&mut config, self.execute)?;
        let vqvae = load_vqvae(&self.vqvae, vpdd_models::vqvae::device(&config))?;
        let instructions = instructions_of(&self.encoder.load()?, &[], instructions)?;
        let mut p = Policy::load(&config, vqvae, &self.pretrained, &self.finetuned, instructions)?;
        if let Some(s) = self.steps {
            anyhow::ensure!(
                (1..=config.diffusion.timesteps as usize).contains(&s),
                "--steps must be in 1..={}",
                config.diffusion.timesteps
            );
            p.steps = s;
        }
        Ok(p)
    }
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    policy: PolicyArgs,
    #[command(flatten)]
    episodes: EpisodeArgs,
}

/// `vpdd eval expert`: the scripted expert on the evaluation goals.
#[derive(Args, Debug)]
pub struct ExpertEvalArgs {
    #[arg(long, default_value = vpdd_config::DEFAULT_PRESET)]
    config: String,
    #[command(flatten)]
    episodes: EpisodeArgs,
}

/// Which episodes an evaluation runs and where its report goes.
#[derive(Args, Debug)]
pub struct EpisodeArgs {
    /// Tasks, comma-separated, or mt10 / mt50 (default: the config's).
    #[arg(long)]
    tasks: Option<String>,
    /// Episodes per task (default: eval.episodes_per_task).
    #[arg(long)]
    episodes: Option<u32>,
    #[arg(long)]
    max_steps: Option<u32>,
    /// Episodes run side by side, one simulator process each (default: eval.processes).
    #[arg(long)]
    parallel: Option<usize>,
    /// Rollout GIFs per task.
    #[arg(long, default_value_t = 1)]
    gifs: usize,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 120)]
    timeout: u64,
    /// Render every episode under a visual shift (the paper's generalization tests): `camera`
    /// orbits the cameras by --shift-degrees about the table's vertical axis, `texture` swaps the
    /// table's wood for the scene's metal.
    #[arg(long, default_value = "none")]
    shift: String,
    /// The camera shift's orbit in degrees.
    #[arg(long, default_value_t = 15.0, allow_hyphen_values = true)]
    shift_degrees: f64,
    /// The base seed of the episodes' goals (default: the config's seed + 1 000 003, disjoint from
    /// the demos'). The config's seed itself replays the demos' goals: success there and not on new
    /// goals is a policy that fits its demos and does not generalise.
    #[arg(long)]
    seed: Option<u64>,
}

impl EpisodeArgs {
    /// The tasks to run and their instructions.
    pub(crate) fn tasks(&self, config: &Config) -> Result<(Vec<String>, Vec<&'static str>)> {
        let tasks = match &self.tasks {
            Some(t) => vpdd_sim::tasks::expand(&t.split(',').map(str::to_string).collect::<Vec<_>>()).map_err(anyhow::Error::msg)?,
            None => vpdd_sim::tasks::expand(&config.data.tasks).map_err(anyhow::Error::msg)?,
        };
        let texts = tasks
            .iter()
            .map(|t| vpdd_sim::tasks::instruction(t).with_context(|| format!("no instruction for {t}")))
            .collect::<Result<_>>()?;
        Ok((tasks, texts))
    }

    pub(crate) fn run(self, config: &Config, tasks: Vec<String>, actor: &Actor) -> Result<()> {
        let opts = EvalOptions {
            tasks,
            episodes: self.episodes.unwrap_or(config.eval.episodes_per_task),
            max_steps: self.max_steps.unwrap_or(config.eval.max_steps),
            parallel: self.parallel.unwrap_or(config.eval.processes as usize),
            seed: self.seed.unwrap_or(config.seed + EVAL_SEED_OFFSET),
            out: self.out,
            gifs: self.gifs,
            python: vpdd_sim::find_python(),
            timeout: Duration::from_secs(self.timeout),
            progress: true,
            shift: vpdd_sim::VisualShift::named(&self.shift, self.shift_degrees).map_err(anyhow::Error::msg)?,
        };
        let report = evaluate(actor, &opts)?;
        print!("{}", vpdd_policy::eval::markdown(&report));
        println!("wrote {}/eval.json, eval.md and {} GIFs", opts.out.display(), report.gifs.len());
        Ok(())
    }
}

impl EvalArgs {
    pub fn run(self) -> Result<()> {
        let config = crate::commands::load_config(&self.policy.config)?;
        let (tasks, texts) = self.episodes.tasks(&config)?;
        let policy = self.policy.load(&texts)?;
        self.episodes.run(&config, tasks, &Actor::Policy(&policy))
    }
}

impl ExpertEvalArgs {
    pub fn run(self) -> Result<()> {
        let config = crate::commands::load_config(&self.config)?;
        let (tasks, _) = self.episodes.tasks(&config)?;
        self.episodes.run(&config, tasks, &Actor::Expert(&config))
    }
}

#[derive(Args, Debug)]
pub struct PredictArgs {
    #[command(flatten)]
    policy: PolicyArgs,
    /// An episode dataset to take the history clip (and the real future) from.
    #[arg(long)]
    data: PathBuf,
    #[arg(long, default_value_t = 0)]
    episode: usize,
    /// The history clip ends at this step.
    #[arg(long, default_value_t = 0)]
    step: usize,
    /// The instruction (default: the episode's).
    #[arg(long)]
    instruction: Option<String>,
    /// Writes PREFIX.gif: history, then predicted | real future.
    #[arg(long)]
    out: PathBuf,
}

impl PredictArgs {
    pub fn run(self) -> Result<()> {
        let ds = EpisodeDataset::open(&self.data)?;
        let ep = ds.episode(self.episode)?;
        let instruction = self.instruction.clone().unwrap_or_else(|| ep.record.instruction.clone());
        let policy = self.policy.load(&[&instruction])?;
        ds.require_frames(&policy.config.data)?;
        let path = self.out.with_extension("gif");
        let scores = vpdd_policy::predict::save_prediction_gif(&policy, &ep.frames, self.step, &instruction, &path)?;
        let c = &policy.config;
        println!(
            "\"{instruction}\": history ending at step {}, future {} steps later; wrote {} (predicted | real)",
            self.step,
            c.data.future_gap,
            path.display()
        );
        println!(
            "against the real future: predicted {:.2} dB PSNR, SSIM {:.3}; copying the history clip {:.2} dB, SSIM {:.3} (FVD needs many clips: eval offline with eval.i3d)",
            scores.psnr_predicted, scores.ssim_predicted, scores.psnr_copy_history, scores.ssim_copy_history
        );
        Ok(())
    }
}

/// `vpdd eval offline`: the policy on held-out demo steps (a dataset it was not trained on).
#[derive(Args, Debug)]
pub struct OfflineEvalArgs {
    #[command(flatten)]
    policy: PolicyArgs,
    /// An episode dataset of held-out demos (e.g. `vpdd collect metaworld --seed 1000`).
    #[arg(long)]
    data: PathBuf,
    /// The demos the policy was fine-tuned on: the scene-blind reference (at
    /// each step the median of their actions) is scored beside the policy.
    #[arg(long)]
    demos: Option<PathBuf>,
    /// Held-out steps per task.
    #[arg(long, default_value_t = 32)]
    samples: usize,
    /// Steps decided in one batch.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Give the policy each probe's last frame repeated as its history clip:
    /// the scene without the motion so far (how much the actions copy it).
    #[arg(long)]
    still_history: bool,
    #[arg(long)]
    out: PathBuf,
}

impl OfflineEvalArgs {
    pub fn run(self) -> Result<()> {
        let ds = EpisodeDataset::open(&self.data)?;
        let mut texts: Vec<&str> = ds.meta.episodes.iter().map(|e| e.instruction.as_str()).collect();
        texts.sort();
        texts.dedup();
        let policy = self.policy.load(&texts)?;
        let blind = match &self.demos {
            Some(d) => Some(vpdd_policy::offline::SceneBlind::of_demos(&EpisodeDataset::open(d)?, policy.config.finetune.demos_per_task)?),
            None => None,
        };
        let opts = vpdd_policy::offline::OfflineOptions {
            blind: blind.as_ref(),
            still_history: self.still_history,
            ..vpdd_policy::offline::OfflineOptions::new(self.samples, self.batch)
        };
        let report = vpdd_policy::offline::evaluate_offline(&policy, &ds, &opts, &self.out)?;
        print!("{}", vpdd_policy::offline::markdown(&report));
        println!(
            "wrote {}/offline.json, offline.md, {} strips and {} GIFs of imagined futures",
            self.out.display(),
            report.strips.len(),
            report.gifs.len()
        );
        Ok(())
    }
}

/// Where an experiment runs, whichever it is.
#[derive(Args, Debug)]
pub struct ExperimentArgs {
    /// The experiment's folder (default: runs/<experiment>-<config name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Human videos for the actionless video (default: the samples scripts/setup.sh installs).
    #[arg(long)]
    videos: Option<PathBuf>,
    /// Evaluation episodes run side by side (default: eval.processes).
    #[arg(long)]
    parallel: Option<usize>,
    #[command(flatten)]
    encoder: EncoderArgs,
}

impl ExperimentArgs {
    fn options(self, experiment: &str, base: &Config) -> vpdd_pipeline::experiment::ExperimentOptions {
        vpdd_pipeline::experiment::ExperimentOptions {
            out: self.out.unwrap_or_else(|| PathBuf::from("runs").join(format!("{experiment}-{}", base.name))),
            videos: self.videos,
            encoder: self.encoder.choice(),
            parallel: self.parallel,
            progress: true,
        }
    }
}

#[derive(Args, Debug)]
pub struct FewDemosArgs {
    /// The experiment file: base config, demos per task, variants, actionless video.
    #[arg(long, default_value = "configs/experiment-few-demos.toml")]
    spec: PathBuf,
    /// Demos per task, comma-separated (default: the file's).
    #[arg(long, value_delimiter = ',')]
    demos: Option<Vec<u32>>,
    /// Variants, comma-separated, of none, demos, actionless, without-human (default: the file's).
    #[arg(long, value_delimiter = ',')]
    variants: Option<Vec<String>>,
    /// Evaluation episodes per task of every cell (default: the file's).
    #[arg(long)]
    episodes: Option<u32>,
    #[command(flatten)]
    run: ExperimentArgs,
}

impl FewDemosArgs {
    pub fn run(self) -> Result<()> {
        use vpdd_pipeline::experiment::{run_few_demos, FewDemosSpec, Variant};
        let file = FewDemosSpec::load(&self.spec)?;
        let variants = match self.variants {
            None => None,
            Some(v) => Some(
                v.iter()
                    .map(|name| {
                        serde_json::from_value::<Variant>(serde_json::json!(name))
                            .map_err(|_| anyhow::anyhow!("--variants: `{name}` is not one of none, demos, actionless, without-human"))
                    })
                    .collect::<Result<_>>()?,
            ),
        };
        let grid = file.cut(self.demos, variants, self.episodes)?;
        let base = file.base_config(&self.spec)?.with_overrides(crate::commands::sets())?;
        crate::bench::diffusion_self_check(&base)?;
        let opts = self.run.options("few-demos", &base);
        let r = run_few_demos(&file, &grid, &base, &opts)?;
        print!("{}", vpdd_pipeline::experiment::markdown(&r));
        Ok(())
    }
}

#[derive(Args, Debug)]
pub struct UnseenTasksArgs {
    /// The experiment file: base config, unseen tasks, pre-training tasks, actionless video.
    #[arg(long, default_value = "configs/experiment-unseen-tasks.toml")]
    spec: PathBuf,
    /// Actionless episodes per pre-training task (default: the file's).
    #[arg(long)]
    per_task: Option<u32>,
    /// Evaluation episodes per task (default: the file's).
    #[arg(long)]
    episodes: Option<u32>,
    #[command(flatten)]
    run: ExperimentArgs,
}

impl UnseenTasksArgs {
    pub fn run(self) -> Result<()> {
        use vpdd_pipeline::experiment::{run_unseen_tasks, unseen_markdown, UnseenTasksSpec};
        let mut spec = UnseenTasksSpec::load(&self.spec)?;
        spec.per_task = self.per_task.unwrap_or(spec.per_task);
        spec.episodes_per_task = self.episodes.unwrap_or(spec.episodes_per_task);
        spec.check().context("the experiment with the command line's changes")?;
        let base = spec.base_config(&self.spec)?.with_overrides(crate::commands::sets())?;
        crate::bench::diffusion_self_check(&base)?;
        let opts = self.run.options("unseen-tasks", &base);
        print!("{}", unseen_markdown(&run_unseen_tasks(&spec, &base, &opts)?));
        Ok(())
    }
}
