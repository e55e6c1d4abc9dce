//! `vpdd run`: collect → (ingest) → VQ-VAE → encode → pretrain → finetune →
//! eval → report, in one folder. Each stage is skipped when its output exists
//! and was made from the same inputs (config sections and the hashes of what
//! it read), and resumes from its last checkpoint when it was interrupted.

pub mod browser;
pub mod experiment;
mod report;
mod stages;

use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use vpdd_config::Config;
use vpdd_data::tokens::TokenDataset;
use vpdd_data::EpisodeDataset;
use vpdd_text::Instructions;
use vpdd_text::TextEncoder;

pub use report::write_report;
pub use stages::StageRecord;
use stages::{Clips, Stages, Weights};

pub struct RunOptions {
    pub config: Config,
    /// The config as the user named it (a preset or a file), for the report's commands.
    pub config_arg: String,
    pub out: PathBuf,
    /// Actionless videos to ingest and pre-train on.
    pub videos: Option<PathBuf>,
    pub encoder: vpdd_text::EncoderChoice,
    /// Episodes run side by side in evaluation (default: eval.processes).
    pub parallel: Option<usize>,
    pub progress: bool,
}

/// Embeddings of every instruction of the token datasets (through their
/// source datasets' caches when those are still there) and of `extra`.
pub fn instructions_of(encoder: &TextEncoder, token_dirs: &[PathBuf], extra: &[&str]) -> Result<Instructions> {
    let mut table = BTreeMap::new();
    let mut wanted: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    for dir in token_dirs {
        let ds = TokenDataset::open(dir)?;
        let source = Path::new(&ds.meta.source);
        if EpisodeDataset::open(source).is_ok() {
            table.extend(vpdd_text::embed_instructions(source, encoder)?);
        }
        wanted.extend(ds.meta.episodes.iter().map(|e| e.instruction.clone()));
    }
    wanted.sort();
    wanted.dedup();
    let missing: Vec<&str> = wanted.iter().filter(|w| !table.contains_key(*w)).map(String::as_str).collect();
    if !missing.is_empty() {
        let rows = Vec::<f32>::try_from(encoder.embed(&missing)?.flatten(0, -1))?;
        for (text, row) in missing.iter().zip(rows.chunks(encoder.dim())) {
            table.insert(text.to_string(), row.to_vec());
        }
    }
    Ok(Instructions { encoder: encoder.id().to_string(), dim: encoder.dim() as i64, table })
}

/// Where each stage's output goes inside a run folder.
pub struct RunLayout {
    pub demos: PathBuf,
    pub human: PathBuf,
    pub vqvae: PathBuf,
    pub tokens: PathBuf,
    pub human_tokens: PathBuf,
    pub pretrain: PathBuf,
    pub finetune: PathBuf,
    /// Demos on other goals than the training demos', for the offline diagnostic.
    pub heldout: PathBuf,
    pub offline: PathBuf,
    pub eval: PathBuf,
}

impl RunLayout {
    pub fn new(out: &Path) -> Self {
        let p = |n: &str| out.join(n);
        Self {
            demos: p("demos"),
            human: p("human"),
            vqvae: p("vqvae"),
            tokens: p("tokens"),
            human_tokens: p("human-tokens"),
            pretrain: p("pretrain"),
            finetune: p("finetune"),
            heldout: p("heldout"),
            offline: p("offline"),
            eval: p("eval"),
        }
    }
}

pub fn run(opts: &RunOptions) -> Result<()> {
    let c = &opts.config;
    let out = &opts.out;
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create the run folder", out.display()))?;
    vpdd_data::atomic::write(&out.join("config.toml"), c.to_toml().as_bytes())?;
    eprintln!("vpdd run: config `{}` (hash {}) in {}", c.name, Config::hash_of(c), out.display());
    let at = RunLayout::new(out);
    let mut st = Stages::open(out);

    stages::collect(&mut st, "collect", &vpdd_sim::CollectOptions::from_config(c, at.demos.clone()), true)?;
    stages::collect(&mut st, "collect held-out", &heldout_collect(c, at.heldout.clone()), false)?;
    let mut clip_sets = vec![at.demos.clone()];
    match &opts.videos {
        None => st.skip("ingest", "no actionless videos given (--videos DIR)".into())?,
        Some(videos) => {
            stages::ingest(&mut st, c, videos, &at.human, opts.progress)?;
            clip_sets.push(at.human.clone());
        }
    }
    let vqvae = stages::vqvae(&mut st, c, &clip_sets, &at.vqvae, opts.progress)?;
    stages::encode(&mut st, c, &vqvae, &at.demos, &at.tokens, Clips::EveryStep, opts.progress)?;
    let mut all_tokens = vec![at.tokens.clone()];
    if opts.videos.is_some() {
        stages::encode(&mut st, c, &vqvae, &at.human, &at.human_tokens, Clips::Every8, opts.progress)?;
        all_tokens.push(at.human_tokens.clone());
    }

    let encoder = TextEncoder::from_config_or_default(&opts.encoder)?;
    let instructions = instructions_of(&encoder, &all_tokens, &[])?;
    stages::pretrain(&mut st, "pretrain", c, &vqvae, &all_tokens, &instructions, &at.pretrain, opts.progress)?;
    let robot_tokens = [at.tokens.clone()];
    let fine_inputs = stages::finetune(&mut st, "finetune", c, &at.pretrain, &robot_tokens, &instructions, &at.finetune, opts.progress)?;
    let weights = Weights { vqvae: &at.vqvae, pretrain: &at.pretrain, finetune: &at.finetune, inputs: &fine_inputs };
    stages::offline(&mut st, c, &weights, (&at.heldout, &at.demos), &instructions, &at.offline)?;
    let parallel = opts.parallel.unwrap_or(c.eval.processes as usize);
    stages::eval(&mut st, "eval", c, &weights, &instructions, &encoder, parallel, &at.eval, opts.progress)?;

    let report = write_report(opts, &at, &st.records)?;
    eprintln!("  report: {}", report.display());
    look_at_report(&report.with_file_name("report.html"), &opts.out.join("report.png"));
    Ok(())
}

/// Opens the report in headless Chromium, where there is one: a screenshot
/// beside it and a warning for each problem the browser found. Without a
/// browser, or when it fails, the run still stands.
fn look_at_report(report: &std::path::Path, screenshot: &std::path::Path) {
    let Some(chromium) = browser::find_chromium() else {
        eprintln!("  report not opened in a browser: no Chromium (scripts/setup.sh installs it)");
        return;
    };
    match browser::check_report(&chromium, report, screenshot) {
        Ok(check) if check.problems().is_empty() => eprintln!(
            "  report opened in Chromium at {} px: {} images, {} videos, no errors; screenshot {}",
            browser::WINDOW_WIDTH,
            check.images,
            check.videos,
            screenshot.display()
        ),
        Ok(check) => check.problems().iter().for_each(|p| eprintln!("  warning: the report in Chromium: {p}")),
        Err(e) => eprintln!("  warning: the report could not be checked in Chromium: {e:#}"),
    }
}

/// The held-out demos of the offline diagnostic: other goals than the demos' and evaluation's.
/// They are random and stop at their first success whatever the demos do
/// (`data.demo_goals`, `data.demo_length`), so that every recipe is measured
/// on the same steps.
pub fn heldout_collect(c: &Config, out: PathBuf) -> vpdd_sim::CollectOptions {
    let mut heldout = vpdd_sim::CollectOptions::from_config(c, out);
    heldout.demos_per_task = HELDOUT_DEMOS;
    heldout.seed = c.seed + HELDOUT_SEED_OFFSET;
    heldout.demo_goals = vpdd_config::DemoGoals::Random;
    heldout.demo_length = None;
    heldout
}

/// Goals of evaluation episodes are drawn from seeds offset from the demos'.
pub const EVAL_SEED_OFFSET: u64 = 1_000_003;
/// The held-out demos' seeds, apart from both the demos' and the evaluation's.
pub const HELDOUT_SEED_OFFSET: u64 = 2_000_029;
/// Held-out demos per task, and the steps of them that the offline diagnostic decides.
pub const HELDOUT_DEMOS: u32 = 2;
pub const OFFLINE_SAMPLES: usize = 32;
/// Fraction of the clip episodes the VQ-VAE holds out for its PSNR.
pub const VQVAE_HELD_OUT: f64 = 0.1;
