//! `vpdd experiment few-demos`: the paper's claim that pre-training on
//! actionless video pays most when labelled demos are few (issue 13, A).
//!
//! A grid of cells, n labelled demos per task × a variant of p_θ1, each
//! under the same fine-tuning of p_θ2 on those n demos:
//! - `none`: p_θ1 randomly initialised and frozen (no pre-training);
//! - `demos`: p_θ1 pre-trained on the n demos' videos only;
//! - `actionless`: p_θ1 pre-trained on the n demos' videos and actionless
//!   video: robot episodes of the same tasks and of other tasks on goals of
//!   their own (frames and instructions only), and human clips.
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
use vpdd_policy::eval::{wilson95, EvalReport};
use vpdd_text::TextEncoder;

/// A p_θ1 of the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    None,
    Demos,
    Actionless,
}

impl Variant {
    pub fn describe(self) -> &'static str {
        match self {
            Variant::None => "no pre-training (random p_θ1, frozen)",
            Variant::Demos => "pre-trained on the n demos' videos",
            Variant::Actionless => "pre-trained on the demos' and actionless videos",
        }
    }

    fn name(self) -> &'static str {
        match self {
            Variant::None => "none",
            Variant::Demos => "demos",
            Variant::Actionless => "actionless",
        }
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

impl FewDemosSpec {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read the experiment file", path.display()))?;
        let spec: Self = toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.message()))?;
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
        if self.episodes_per_task == 0 {
            bail!("episodes_per_task must be at least 1");
        }
        let a = &self.actionless;
        if self.variants.contains(&Variant::Actionless) && a.per_task == 0 && a.other_per_task == 0 && !a.human {
            bail!("the actionless variant needs actionless video: actionless.per_task, other_per_task or human");
        }
        if a.other_per_task > 0 && a.other_tasks.is_empty() {
            bail!("actionless.other_per_task is {} but actionless.other_tasks names no task", a.other_per_task);
        }
        Ok(())
    }

    /// The base config of the experiment file at `path`.
    pub fn base_config(&self, path: &Path) -> Result<Config> {
        let beside = path.parent().unwrap_or(Path::new(".")).join(&self.config);
        Ok(if beside.is_file() { Config::load(&beside.display().to_string())? } else { Config::load(&self.config)? })
    }
}

pub struct ExperimentOptions {
    pub spec: FewDemosSpec,
    pub base: Config,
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
    pub variant: Variant,
    pub demos_per_task: u32,
    pub eval: EvalReport,
    /// CPU time of the cell's own stages (pre-training where it has its own,
    /// fine-tuning, offline diagnostic, evaluation): wall time × threads.
    pub cpu_minutes: f64,
    /// The offline diagnostic's mean action error and predicted-future PSNR.
    pub action_error: Option<f64>,
    pub psnr_predicted: Option<f64>,
    pub psnr_copy_history: Option<f64>,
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

/// The config of cell (`variant`, `n`): the base with n demos per task in both
/// stages, the experiment's evaluation episodes, and no pre-training steps for `none`.
pub fn cell_config(base: &Config, spec: &FewDemosSpec, variant: Variant, n: u32) -> Config {
    let mut c = base.clone();
    c.data.demos_per_task = *spec.demos.iter().max().expect("checked");
    c.pretrain.demos_per_task = Some(n);
    c.finetune.demos_per_task = Some(n);
    c.eval.episodes_per_task = spec.episodes_per_task;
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

pub fn run_few_demos(opts: &ExperimentOptions) -> Result<ExperimentResults> {
    let spec = &opts.spec;
    spec.check()?;
    let out = &opts.out;
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create the experiment folder", out.display()))?;
    let mut base = opts.base.clone();
    base.data.demos_per_task = *spec.demos.iter().max().expect("checked");
    vpdd_data::atomic::write(&out.join("config.toml"), base.to_toml().as_bytes())?;
    vpdd_data::atomic::write(&out.join("experiment.toml"), toml::to_string(spec)?.as_bytes())?;
    let cells = spec.demos.len() * spec.variants.len();
    eprintln!("vpdd experiment few-demos: config `{}` (hash {}), {cells} cells in {}", base.name, Config::hash_of(&base), out.display());
    let at = Shared::new(out);
    let mut st = Stages::open(out);
    let own_tasks = vpdd_sim::tasks::expand(&base.data.tasks).map_err(anyhow::Error::msg)?;

    stages::collect(&mut st, "collect", &vpdd_sim::CollectOptions::from_config(&base, at.demos.clone()), true)?;
    stages::collect(&mut st, "collect held-out", &heldout_collect(&base, at.heldout.clone()), false)?;
    let mut clip_sets = vec![at.demos.clone()];
    let mut actionless_sets: Vec<(PathBuf, PathBuf, Clips)> = Vec::new();
    if spec.variants.contains(&Variant::Actionless) {
        let a = &spec.actionless;
        let actionless = |tasks: Vec<String>, per_task: u32, dir: &Path| {
            let mut o = vpdd_sim::CollectOptions::from_config(&base, dir.to_path_buf());
            o.tasks = tasks;
            o.demos_per_task = per_task;
            o.actionless = true;
            // Goals of their own, apart from the demos', the held-out demos' and evaluation's.
            o.seed = base.seed + vpdd_sim::collect::ACTIONLESS_SEED_OFFSET;
            o
        };
        if a.per_task > 0 {
            stages::collect(&mut st, "collect actionless", &actionless(own_tasks.clone(), a.per_task, &at.own), false)?;
            actionless_sets.push((at.own.clone(), at.own_tokens.clone(), Clips::EveryStep));
        }
        let others: Vec<String> =
            vpdd_sim::tasks::expand(&a.other_tasks).map_err(anyhow::Error::msg)?.into_iter().filter(|t| !own_tasks.contains(t)).collect();
        if a.other_per_task > 0 && !others.is_empty() {
            stages::collect(&mut st, "collect actionless other", &actionless(others, a.other_per_task, &at.other), false)?;
            actionless_sets.push((at.other.clone(), at.other_tokens.clone(), Clips::EveryStep));
        }
        if a.human {
            let videos = match &opts.videos {
                Some(v) => v.clone(),
                None => vpdd_data::locate::in_project_venv("share/vpdd/videos")
                    .context("actionless.human: no sample videos in .venv/share/vpdd/videos; run scripts/setup.sh, or give --videos DIR")?,
            };
            stages::ingest(&mut st, &base, &videos, &at.human, opts.progress)?;
            actionless_sets.push((at.human.clone(), at.human_tokens.clone(), Clips::Every8));
        }
        clip_sets.extend(actionless_sets.iter().map(|s| s.0.clone()));
    }
    // One VQ-VAE for every cell, over all the video of the experiment.
    let vqvae = stages::vqvae(&mut st, &base, &clip_sets, &at.vqvae, opts.progress)?;
    stages::encode(&mut st, &base, &vqvae, &at.demos, &at.tokens, Clips::EveryStep, opts.progress)?;
    for (source, tokens, clips) in &actionless_sets {
        stages::encode(&mut st, &base, &vqvae, source, tokens, *clips, opts.progress)?;
    }
    let encoder = TextEncoder::from_config_or_default(&opts.encoder)?;
    let mut all_tokens = vec![at.tokens.clone()];
    all_tokens.extend(actionless_sets.iter().map(|s| s.1.clone()));
    let instructions = instructions_of(&encoder, &all_tokens, &[])?;
    if spec.variants.contains(&Variant::None) {
        // The random p_θ1 does not depend on n: one for every column.
        let c = cell_config(&base, spec, Variant::None, spec.demos[0]);
        stages::pretrain(&mut st, "pretrain none", &c, &vqvae, &all_tokens[..1], &instructions, &at.random_p1, opts.progress)?;
    }
    let shared_names: Vec<String> = st.records.keys().cloned().collect();
    let shared_cpu = cpu_minutes(&st.records, &shared_names.iter().map(String::as_str).collect::<Vec<_>>());

    let mut results = Vec::new();
    let parallel = opts.parallel.unwrap_or(base.eval.processes as usize);
    for &n in &spec.demos {
        for &variant in &spec.variants {
            let c = cell_config(&base, spec, variant, n);
            let dir = out.join("cells").join(format!("{}-n{n}", variant.name()));
            std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create", dir.display()))?;
            vpdd_data::atomic::write(&dir.join("config.toml"), c.to_toml().as_bytes())?;
            eprintln!("cell {} with {n} demos per task: {}", variant.name(), variant.describe());
            let mut cs = Stages::open(&dir);
            let pretrained = match variant {
                Variant::None => at.random_p1.clone(),
                Variant::Demos | Variant::Actionless => {
                    let tokens = if variant == Variant::Demos { &all_tokens[..1] } else { &all_tokens[..] };
                    let p = dir.join("pretrain");
                    stages::pretrain(&mut cs, "pretrain", &c, &vqvae, tokens, &instructions, &p, opts.progress)?;
                    p
                }
            };
            let finetune = dir.join("finetune");
            let inputs = stages::finetune(&mut cs, "finetune", &c, &pretrained, &all_tokens[..1], &instructions, &finetune, opts.progress)?;
            let w = Weights { vqvae: &at.vqvae, pretrain: &pretrained, finetune: &finetune, inputs: &inputs };
            stages::offline(&mut cs, &c, &w, &at.heldout, &instructions, &dir.join("offline"))?;
            let eval = stages::eval(&mut cs, "eval", &c, &w, &instructions, &encoder, parallel, &dir.join("eval"), opts.progress)?;
            let offline = crate::stages::read_json(&dir.join("offline").join("offline.json"));
            let mean = |k: &str| offline.as_ref().and_then(|o| o["mean"][k].as_f64());
            results.push(CellResult {
                variant,
                demos_per_task: n,
                eval,
                cpu_minutes: cpu_minutes(&cs.records, &["pretrain", "finetune", "offline", "eval"]),
                action_error: mean("action_error"),
                psnr_predicted: mean("psnr_predicted"),
                psnr_copy_history: mean("psnr_copy_clip"),
            });
            // The tables grow cell by cell, so a long grid shows what it has so far.
            write_results(
                out,
                &ExperimentResults {
                    spec: spec.clone(),
                    config_hash: Config::hash_of(&base),
                    tasks: own_tasks.clone(),
                    cells: results.clone(),
                    shared_cpu_minutes: shared_cpu,
                },
            )?;
        }
    }
    let r = ExperimentResults {
        spec: spec.clone(),
        config_hash: Config::hash_of(&base),
        tasks: own_tasks,
        cells: results,
        shared_cpu_minutes: shared_cpu,
    };
    eprintln!("  results: {}", out.join("results.md").display());
    Ok(r)
}

fn percent(k: u32, n: u32) -> String {
    let [lo, hi] = wilson95(k, n);
    format!("{:.0} % ({:.0}–{:.0})", 100.0 * k as f64 / n.max(1) as f64, 100.0 * lo, 100.0 * hi)
}

/// The results as Markdown: mean success per cell (Wilson 95 %), then per task.
pub fn markdown(r: &ExperimentResults) -> String {
    let cell = |v: Variant, n: u32| r.cells.iter().find(|c| c.variant == v && c.demos_per_task == n);
    let mut md = format!(
        "# Experiment: few demos (config hash `{}`)\n\nMean success over {} episodes per task on {}, Wilson 95 % intervals.\n\n",
        r.config_hash,
        r.spec.episodes_per_task,
        r.tasks.join(", ")
    );
    md += "| p_θ1 |";
    for n in &r.spec.demos {
        md += &format!(" {n} demo{} / task |", if *n == 1 { "" } else { "s" });
    }
    md += "\n|---|";
    md += &"---:|".repeat(r.spec.demos.len());
    md += "\n";
    for &v in &r.spec.variants {
        md += &format!("| {} |", v.describe());
        for &n in &r.spec.demos {
            md += &match cell(v, n) {
                Some(c) => format!(" {} |", percent(c.eval.mean.successes, c.eval.mean.episodes)),
                None => " — |".into(),
            };
        }
        md += "\n";
    }
    md += "\n## Per task\n\n| p_θ1 | demos / task |";
    for t in &r.tasks {
        md += &format!(" {t} |");
    }
    md += " offline action error | predicted future vs copying the history | CPU min |\n|---|---:|";
    md += &"---:|".repeat(r.tasks.len() + 3);
    md += "\n";
    for c in &r.cells {
        md += &format!("| {} | {} |", c.variant.name(), c.demos_per_task);
        for t in &r.tasks {
            md += &match c.eval.tasks.iter().find(|x| &x.task == t) {
                Some(x) => format!(" {}/{} |", x.successes, x.episodes),
                None => " — |".into(),
            };
        }
        let db = match (c.psnr_predicted, c.psnr_copy_history) {
            (Some(p), Some(h)) => format!("{p:.2} vs {h:.2} dB"),
            _ => "—".into(),
        };
        md += &format!(" {} | {db} | {:.1} |\n", c.action_error.map_or("—".into(), |e| format!("{e:.3}")), c.cpu_minutes);
    }
    md += &format!("\nShared stages (collection, VQ-VAE, encoding, the random p_θ1): {:.0} CPU minutes.\n", r.shared_cpu_minutes);
    md
}

/// `results.md`, `results.json` and `success.png` in `out`.
pub fn write_results(out: &Path, r: &ExperimentResults) -> Result<()> {
    vpdd_data::atomic::write(&out.join("results.json"), serde_json::to_string_pretty(r)?.as_bytes())?;
    vpdd_data::atomic::write(&out.join("results.md"), markdown(r).as_bytes())?;
    let series: Vec<vpdd_train::curves::BandSeries> = r
        .spec
        .variants
        .iter()
        .map(|&v| vpdd_train::curves::BandSeries {
            name: v.describe().into(),
            points: r
                .cells
                .iter()
                .filter(|c| c.variant == v)
                .map(|c| {
                    let [lo, hi] = c.eval.mean.ci95;
                    (c.demos_per_task as f64, c.eval.mean.rate, lo, hi)
                })
                .collect(),
        })
        .filter(|s| !s.points.is_empty())
        .collect();
    if !series.is_empty() {
        vpdd_train::curves::plot_bands(
            &out.join("success.png"),
            "Mean success against labelled demos",
            "demos per task",
            "success",
            &series,
        )?;
    }
    Ok(())
}
