//! `vpdd experiment few-demos`: the paper's claim that pre-training on
//! actionless video pays most when labelled demos are few (issue 13, A).
//!
//! A grid of cells, n labelled demos per task × a variant of p_θ1, each
//! under the same fine-tuning of p_θ2 on those n demos:
//! - `none`: p_θ1 randomly initialised and frozen (no pre-training);
//! - `demos`: p_θ1 pre-trained on the n demos' videos only;
//! - `actionless`: p_θ1 pre-trained on the n demos' videos and actionless
//!   video: robot episodes of the same tasks and of other tasks on goals of
//!   their own (frames and instructions only), and human clips;
//! - `without-human`: the paper's "VPDD w/o human", the same without the
//!   human clips (robot video only) in p_θ1's pre-training; the VQ-VAE every
//!   cell shares was still trained on all the experiment's video, human
//!   clips included when `actionless.human` is on.
//!
//! Everything the cells share is made once in the experiment's folder (demos,
//! actionless video, one VQ-VAE over all of it, the tokens); each cell has a
//! folder of its own under `cells/`. Every stage is skipped when its output
//! matches and resumes when interrupted, so the command can be stopped and run
//! again. The grid's results go to `results.md`, `results.json` and
//! `success.png` (success against demos, a line per variant, 95 % bands).

use crate::stages::{self, Clips, Stages, Weights};
use crate::{heldout_collect, instructions_of};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use vpdd_config::Config;
use vpdd_models::vqvae::TrainedVqVae;
use vpdd_policy::eval::EvalReport;
use vpdd_text::TextEncoder;

mod results;
mod unseen;
use results::percent;
pub use results::{markdown, write_results};
pub use unseen::{run_unseen_tasks, unseen_markdown, UnseenResults, UnseenTasksSpec, UNSEEN_VARIANTS};

/// A p_θ1 of the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    None,
    Demos,
    Actionless,
    #[serde(rename = "without-human")]
    WithoutHuman,
}

impl Variant {
    pub fn describe(self) -> &'static str {
        match self {
            Variant::None => "no pre-training (random p_θ1, frozen)",
            Variant::Demos => "pre-trained on the n demos' videos",
            Variant::Actionless => "pre-trained on the demos' and actionless videos",
            Variant::WithoutHuman => "pre-trained on the demos' and actionless robot videos, no human clips (VPDD w/o human)",
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Variant::None => "none",
            Variant::Demos => "demos",
            Variant::Actionless => "actionless",
            Variant::WithoutHuman => "without-human",
        }
    }

    /// Whether this p_θ1 pre-trains on actionless video.
    fn uses_actionless(self) -> bool {
        matches!(self, Variant::Actionless | Variant::WithoutHuman)
    }
}

/// The actionless video of the `actionless` variant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionlessSpec {
    /// Episodes per task of the config's own tasks.
    pub per_task: u32,
    /// Further tasks (names or mt10 / mt50); the config's own are left out of them.
    #[serde(default)]
    pub other_tasks: Vec<String>,
    /// Episodes per task of the further tasks.
    #[serde(default)]
    pub other_per_task: u32,
    /// Also ingest the sample human videos that `scripts/setup.sh` installs
    /// (or those of `--videos`).
    #[serde(default)]
    pub human: bool,
}

/// An experiment file (`configs/experiment-few-demos.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FewDemosSpec {
    /// The config every cell starts from: a preset name, or a file (relative
    /// to the experiment file's folder).
    pub config: String,
    /// Labelled demos per task, one column of cells each.
    pub demos: Vec<u32>,
    pub variants: Vec<Variant>,
    /// Evaluation episodes per task of every cell.
    pub episodes_per_task: u32,
    pub actionless: ActionlessSpec,
}

/// An experiment file of type `T`, read and parsed, errors naming the file.
fn read_experiment_file<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read the experiment file", path.display()))?;
    toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.message()))
}

/// The config `name` of the experiment file at `path`: a file beside it, or a preset.
fn config_beside(path: &Path, name: &str) -> Result<Config> {
    let beside = path.parent().unwrap_or(Path::new(".")).join(name);
    Ok(if beside.is_file() { Config::load(&beside.display().to_string())? } else { Config::load(name)? })
}

impl FewDemosSpec {
    pub fn load(path: &Path) -> Result<Self> {
        let spec: Self = read_experiment_file(path)?;
        spec.check().with_context(|| format!("{}", path.display()))?;
        Ok(spec)
    }

    pub fn check(&self) -> Result<()> {
        if self.demos.is_empty() || self.demos.contains(&0) {
            bail!("demos must list at least one number of demos per task, each at least 1");
        }
        if self.variants.is_empty() {
            bail!("variants must name at least one of none, demos, actionless");
        }
        let (mut d, mut v) = (self.demos.clone(), self.variants.clone());
        d.sort_unstable();
        d.dedup();
        v.sort_unstable();
        v.dedup();
        if d.len() != self.demos.len() || v.len() != self.variants.len() {
            bail!("demos and variants must not repeat a value (demos {:?}, variants {:?})", self.demos, self.variants);
        }
        if self.episodes_per_task == 0 {
            bail!("episodes_per_task must be at least 1");
        }
        let a = &self.actionless;
        if self.variants.contains(&Variant::Actionless) && a.per_task == 0 && a.other_per_task == 0 && !a.human {
            bail!("the actionless variant needs actionless video: actionless.per_task, other_per_task or human");
        }
        if self.variants.contains(&Variant::WithoutHuman) && a.per_task == 0 && a.other_per_task == 0 {
            bail!("the without-human variant needs actionless robot video: actionless.per_task or other_per_task");
        }
        if a.other_per_task > 0 && a.other_tasks.is_empty() {
            bail!("actionless.other_per_task is {} but actionless.other_tasks names no task", a.other_per_task);
        }
        vpdd_sim::tasks::expand(&a.other_tasks).map_err(|e| anyhow::anyhow!("actionless.other_tasks: {e}"))?;
        Ok(())
    }

    /// The grid with the command line's cuts (demos, variants, evaluation
    /// episodes); the data every cell shares still follows the file.
    pub fn cut(&self, demos: Option<Vec<u32>>, variants: Option<Vec<Variant>>, episodes: Option<u32>) -> Result<Self> {
        let mut grid = self.clone();
        grid.demos = demos.unwrap_or(grid.demos);
        grid.variants = variants.unwrap_or(grid.variants);
        grid.episodes_per_task = episodes.unwrap_or(grid.episodes_per_task);
        grid.check().context("the experiment with the command line's changes")?;
        Ok(grid)
    }

    /// The base config of the experiment file at `path`.
    pub fn base_config(&self, path: &Path) -> Result<Config> {
        config_beside(path, &self.config)
    }
}

/// What an experiment command is run with, beside its experiment file.
pub struct ExperimentOptions {
    pub out: PathBuf,
    /// Human videos instead of the installed samples.
    pub videos: Option<PathBuf>,
    pub encoder: vpdd_text::EncoderChoice,
    pub parallel: Option<usize>,
    pub progress: bool,
}

/// One cell's outcome.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CellResult {
    /// The variant's name (`none`, `demos`, `actionless`; `unseen`, `oracle`).
    pub variant: String,
    pub demos_per_task: u32,
    pub eval: EvalReport,
    /// CPU time of the cell's own stages (pre-training where it has its own,
    /// fine-tuning, offline diagnostic, evaluation): wall time × threads.
    pub cpu_minutes: f64,
    /// The offline diagnostic's mean action error and predicted-future PSNR.
    pub action_error: Option<f64>,
    pub psnr_predicted: Option<f64>,
    pub psnr_copy_history: Option<f64>,
    /// Its SSIM, and FVD where the config names I3D weights (`eval.i3d`).
    #[serde(default)]
    pub ssim_predicted: Option<f64>,
    #[serde(default)]
    pub ssim_copy_history: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fvd_predicted: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fvd_copy_history: Option<f64>,
    /// The fraction of the predicted future's codes that are the real future's, and of the history's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token_accuracy_predicted: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token_accuracy_copy_history: Option<f64>,
    /// The offline diagnostic's GIFs of imagined futures, one per task,
    /// relative to the experiment's folder.
    #[serde(default)]
    pub gifs: Vec<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExperimentResults {
    pub spec: FewDemosSpec,
    pub config_hash: String,
    pub tasks: Vec<String>,
    pub cells: Vec<CellResult>,
    /// CPU minutes of the shared stages (collection, VQ-VAE, encoding, the random p_θ1).
    pub shared_cpu_minutes: f64,
}

/// Where the shared outputs go.
struct Shared {
    demos: PathBuf,
    heldout: PathBuf,
    own: PathBuf,
    other: PathBuf,
    human: PathBuf,
    vqvae: PathBuf,
    tokens: PathBuf,
    own_tokens: PathBuf,
    other_tokens: PathBuf,
    human_tokens: PathBuf,
    random_p1: PathBuf,
}

impl Shared {
    fn new(out: &Path) -> Self {
        let p = |n: &str| out.join(n);
        Self {
            demos: p("demos"),
            heldout: p("heldout"),
            own: p("actionless"),
            other: p("actionless-other"),
            human: p("human"),
            vqvae: p("vqvae"),
            tokens: p("tokens"),
            own_tokens: p("actionless-tokens"),
            other_tokens: p("actionless-other-tokens"),
            human_tokens: p("human-tokens"),
            random_p1: p("pretrain-none"),
        }
    }
}

/// The config of cell (`variant`, `n`): the shared base (its demos collected)
/// with n demos per task in both stages, the grid's evaluation episodes, and
/// no pre-training steps for `none`.
pub fn cell_config(base: &Config, grid: &FewDemosSpec, variant: Variant, n: u32) -> Config {
    let mut c = base.clone();
    c.pretrain.demos_per_task = Some(n);
    c.finetune.demos_per_task = Some(n);
    c.eval.episodes_per_task = grid.episodes_per_task;
    if variant == Variant::None {
        c.pretrain.steps = 0;
    }
    c.name = format!("{}-{}-n{n}", base.name, variant.name());
    c
}

fn cpu_minutes(records: &std::collections::BTreeMap<String, crate::StageRecord>, names: &[&str]) -> f64 {
    let threads = tch::get_num_threads().max(1) as f64;
    names.iter().filter_map(|n| records.get(*n)).map(|r| r.seconds).sum::<f64>() * threads / 60.0
}

/// What every cell of an experiment reads.
struct CellShared<'a> {
    vqvae: &'a TrainedVqVae,
    vqvae_dir: &'a Path,
    heldout: &'a Path,
    /// The labelled demos (each cell fine-tunes on the first n per task).
    demos: &'a Path,
    instructions: &'a vpdd_text::Instructions,
    encoder: &'a TextEncoder,
}

/// A cell's p_θ1: one made outside the cell, or pre-trained in it on these tokens.
enum CellPretrain<'a> {
    Shared(&'a Path),
    On(&'a [PathBuf]),
}

/// Pre-trains (when the cell has its own p_θ1), fine-tunes on `robot_tokens`,
/// runs the offline diagnostic and evaluates, in the experiment folder
/// `out`'s `cells/NAME`, with `c`.
fn run_cell(
    c: &Config,
    (out, name): (&Path, &str),
    pretrain: CellPretrain,
    robot_tokens: &[PathBuf],
    shared: &CellShared,
    parallel: usize,
    progress: bool,
) -> Result<CellResult> {
    let cell = Path::new("cells").join(name);
    let dir = &out.join(&cell);
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    vpdd_data::atomic::write(&dir.join("config.toml"), c.to_toml().as_bytes())?;
    let mut cs = Stages::open(dir);
    let pretrained = match pretrain {
        CellPretrain::Shared(p) => p.to_path_buf(),
        CellPretrain::On(tokens) => {
            let p = dir.join("pretrain");
            stages::pretrain(&mut cs, "pretrain", c, shared.vqvae, tokens, shared.instructions, &p, progress)?;
            p
        }
    };
    let finetune = dir.join("finetune");
    let inputs = stages::finetune(&mut cs, "finetune", c, &pretrained, robot_tokens, shared.instructions, &finetune, progress)?;
    let w = Weights { vqvae: shared.vqvae_dir, pretrain: &pretrained, finetune: &finetune, inputs: &inputs };
    stages::offline(&mut cs, c, &w, (shared.heldout, shared.demos), shared.instructions, &dir.join("offline"))?;
    let eval = stages::eval(&mut cs, "eval", c, &w, shared.instructions, shared.encoder, parallel, &dir.join("eval"), progress)?;
    let offline = crate::stages::read_json(&dir.join("offline").join("offline.json"));
    let mean = |k: &str| offline.as_ref().and_then(|o| o["mean"][k].as_f64());
    let gifs = offline.as_ref().and_then(|o| o["gifs"].as_array().cloned()).unwrap_or_default();
    Ok(CellResult {
        variant: String::new(),
        demos_per_task: c.finetune.demos_per_task.unwrap_or(c.data.demos_per_task),
        eval,
        cpu_minutes: cpu_minutes(&cs.records, &["pretrain", "finetune", "offline", "eval"]),
        action_error: mean("action_error"),
        psnr_predicted: mean("psnr_predicted"),
        psnr_copy_history: mean("psnr_copy_clip"),
        ssim_predicted: mean("ssim_predicted"),
        ssim_copy_history: mean("ssim_copy_clip"),
        fvd_predicted: mean("fvd_predicted"),
        fvd_copy_history: mean("fvd_copy_clip"),
        token_accuracy_predicted: mean("token_accuracy_predicted"),
        token_accuracy_copy_history: mean("token_accuracy_copy_clip"),
        gifs: gifs.iter().filter_map(|g| g.as_str()).map(|g| cell.join("offline").join(g).to_string_lossy().into_owned()).collect(),
    })
}

/// Creates the experiment's folder and records in it the base config and the experiment as run.
fn open_experiment(out: &Path, base: &Config, spec: &impl Serialize) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create the experiment folder", out.display()))?;
    vpdd_data::atomic::write(&out.join("config.toml"), base.to_toml().as_bytes())?;
    vpdd_data::atomic::write(&out.join("experiment.toml"), toml::to_string(spec)?.as_bytes())?;
    Ok(())
}

/// Expert episodes of `tasks` with frames and instructions only, on goals of
/// their own (apart from the demos', the held-out demos' and evaluation's).
fn actionless_collect(base: &Config, tasks: Vec<String>, per_task: u32, dir: &Path) -> vpdd_sim::CollectOptions {
    let mut o = vpdd_sim::CollectOptions::from_config(base, dir.to_path_buf());
    o.tasks = tasks;
    o.demos_per_task = per_task;
    o.actionless = true;
    o.seed = base.seed + vpdd_sim::collect::ACTIONLESS_SEED_OFFSET;
    // Spreading goals is a choice of labelled demos; videos keep random ones.
    o.demo_goals = vpdd_config::DemoGoals::Random;
    o
}

/// The human videos to ingest: `--videos`, or the samples `scripts/setup.sh` installs.
fn human_videos(given: &Option<PathBuf>) -> Result<PathBuf> {
    match given {
        Some(v) => Ok(v.clone()),
        None => vpdd_data::locate::in_project_venv("share/vpdd/videos")
            .context("human videos: none in .venv/share/vpdd/videos; run scripts/setup.sh, or give --videos DIR"),
    }
}

/// One set of actionless video: its episode dataset, its token folder, which
/// clips to encode, and whether it is human video.
struct ActionlessSet {
    source: PathBuf,
    tokens: PathBuf,
    clips: Clips,
    human: bool,
}

/// The actionless video the `actionless` variant pre-trains on, collected or
/// ingested, robot video first.
fn collect_actionless(
    st: &mut Stages,
    file: &FewDemosSpec,
    grid: &FewDemosSpec,
    base: &Config,
    own_tasks: &[String],
    at: &Shared,
    opts: &ExperimentOptions,
) -> Result<Vec<ActionlessSet>> {
    let mut sets = Vec::new();
    let a = &file.actionless;
    let set =
        |source: &PathBuf, tokens: &PathBuf, clips, human| ActionlessSet { source: source.clone(), tokens: tokens.clone(), clips, human };
    if a.per_task > 0 {
        stages::collect(st, "collect actionless", &actionless_collect(base, own_tasks.to_vec(), a.per_task, &at.own), false)?;
        sets.push(set(&at.own, &at.own_tokens, Clips::EveryStep, false));
    }
    let others: Vec<String> =
        vpdd_sim::tasks::expand(&a.other_tasks).map_err(anyhow::Error::msg)?.into_iter().filter(|t| !own_tasks.contains(t)).collect();
    if a.other_per_task > 0 && !others.is_empty() {
        stages::collect(st, "collect actionless other", &actionless_collect(base, others, a.other_per_task, &at.other), false)?;
        sets.push(set(&at.other, &at.other_tokens, Clips::EveryStep, false));
    }
    if a.human {
        stages::ingest(st, base, &human_videos(&opts.videos)?, &at.human, opts.progress)?;
        sets.push(set(&at.human, &at.human_tokens, Clips::Every8, true));
    }
    if sets.is_empty() && grid.variants.contains(&Variant::Actionless) {
        bail!("the actionless variant has no actionless video: actionless.other_tasks are all the config's own tasks, and per_task is 0 and human off");
    }
    if grid.variants.contains(&Variant::WithoutHuman) && sets.iter().all(|s| s.human) {
        bail!("the without-human variant has no actionless robot video: give actionless.per_task or other_tasks with other_per_task");
    }
    Ok(sets)
}

/// Runs the cells of `grid` (the experiment file `file` with the command
/// line's cuts). The data, VQ-VAE and tokens that every cell shares follow
/// the file (and the largest n of either), so that a cut grid reuses them.
pub fn run_few_demos(file: &FewDemosSpec, grid: &FewDemosSpec, base: &Config, opts: &ExperimentOptions) -> Result<ExperimentResults> {
    file.check()?;
    grid.check()?;
    let spec = grid;
    let out = &opts.out;
    let mut base = base.clone();
    base.data.demos_per_task = *file.demos.iter().chain(&grid.demos).max().expect("checked");
    open_experiment(out, &base, spec)?;
    let cells = spec.demos.len() * spec.variants.len();
    eprintln!("vpdd experiment few-demos: config `{}` (hash {}), {cells} cells in {}", base.name, Config::hash_of(&base), out.display());
    let at = Shared::new(out);
    let mut st = Stages::open(out);
    let own_tasks = vpdd_sim::tasks::expand(&base.data.tasks).map_err(anyhow::Error::msg)?;

    stages::collect(&mut st, "collect", &vpdd_sim::CollectOptions::from_config(&base, at.demos.clone()), true)?;
    stages::collect(&mut st, "collect held-out", &heldout_collect(&base, at.heldout.clone()), false)?;
    let actionless_sets = if file.variants.iter().chain(&grid.variants).any(|v| v.uses_actionless()) {
        collect_actionless(&mut st, file, grid, &base, &own_tasks, &at, opts)?
    } else {
        Vec::new()
    };
    let mut clip_sets = vec![at.demos.clone()];
    clip_sets.extend(actionless_sets.iter().map(|s| s.source.clone()));
    // One VQ-VAE for every cell, over all the video of the experiment.
    let vqvae = stages::vqvae(&mut st, &base, &clip_sets, &at.vqvae, opts.progress)?;
    stages::encode(&mut st, &base, &vqvae, &at.demos, &at.tokens, Clips::EveryStep, opts.progress)?;
    for s in &actionless_sets {
        stages::encode(&mut st, &base, &vqvae, &s.source, &s.tokens, s.clips, opts.progress)?;
    }
    let encoder = TextEncoder::from_config_or_default(&opts.encoder)?;
    let mut all_tokens = vec![at.tokens.clone()];
    all_tokens.extend(actionless_sets.iter().map(|s| s.tokens.clone()));
    // the demos' tokens, then the actionless robot video's (human video comes last)
    let robot_tokens = 1 + actionless_sets.iter().filter(|s| !s.human).count();
    let instructions = instructions_of(&encoder, &all_tokens, &[])?;
    if spec.variants.contains(&Variant::None) {
        // The random p_θ1 does not depend on n: one for every column.
        let mut c = cell_config(&base, spec, Variant::None, spec.demos[0]);
        // With no steps it reads nothing: the same p_θ1 whatever the grid's n.
        c.pretrain.demos_per_task = None;
        stages::pretrain(&mut st, "pretrain none", &c, &vqvae, &all_tokens[..1], &instructions, &at.random_p1, opts.progress)?;
    }
    let shared_cpu = cpu_minutes(&st.records, &st.touched.iter().map(String::as_str).collect::<Vec<_>>());

    let mut r = ExperimentResults {
        spec: spec.clone(),
        config_hash: Config::hash_of(&base),
        tasks: own_tasks,
        cells: Vec::new(),
        shared_cpu_minutes: shared_cpu,
    };
    let parallel = opts.parallel.unwrap_or(base.eval.processes as usize);
    let shared = CellShared {
        vqvae: &vqvae,
        vqvae_dir: &at.vqvae,
        heldout: &at.heldout,
        demos: &at.demos,
        instructions: &instructions,
        encoder: &encoder,
    };
    for &n in &spec.demos {
        for &variant in &spec.variants {
            let c = cell_config(&base, spec, variant, n);
            let name = format!("{}-n{n}", variant.name());
            eprintln!("cell {} with {n} demos per task: {}", variant.name(), variant.describe());
            let pretrain = match variant {
                Variant::None => CellPretrain::Shared(&at.random_p1),
                Variant::Demos => CellPretrain::On(&all_tokens[..1]),
                Variant::Actionless => CellPretrain::On(&all_tokens[..]),
                Variant::WithoutHuman => CellPretrain::On(&all_tokens[..robot_tokens]),
            };
            let mut cell = run_cell(&c, (out, &name), pretrain, &all_tokens[..1], &shared, parallel, opts.progress)?;
            cell.variant = variant.name().into();
            cell.demos_per_task = n;
            r.cells.push(cell);
            // The tables grow cell by cell, so a long grid shows what it has so far.
            write_results(out, &r)?;
        }
    }
    eprintln!("  results: {}", out.join("results.md").display());
    Ok(r)
}
