//! `vpdd run`: collect → (ingest) → VQ-VAE → encode → pretrain → finetune →
//! eval → report, in one folder. Each stage is skipped when its output exists
//! and was made from the same inputs (config sections and the hashes of what
//! it read), and resumes from its last checkpoint when it was interrupted.

mod report;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;
use vpdd_config::Config;
use vpdd_data::tokens::TokenDataset;
use vpdd_data::EpisodeDataset;
use vpdd_text::TextEncoder;
use vpdd_train::batches::Instructions;

pub use report::write_report;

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

/// What `stages.json` records per stage.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StageRecord {
    /// Wall time of the run that made the output (kept when later runs skip it).
    pub seconds: f64,
    pub status: String,
    pub note: String,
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

/// The stages' bookkeeping: prints one line per stage and keeps `stages.json`.
struct Stages {
    path: PathBuf,
    records: BTreeMap<String, StageRecord>,
}

impl Stages {
    fn open(out: &Path) -> Self {
        let path = out.join("stages.json");
        let records = std::fs::read(&path).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default();
        Self { path, records }
    }

    fn skip(&mut self, name: &str, why: String) -> Result<()> {
        eprintln!("  stage {name:<22} skipped: {why}");
        let r = self.records.entry(name.into()).or_default();
        r.status = "skipped".into();
        r.note = why;
        self.save()
    }

    fn run(&mut self, name: &str, f: impl FnOnce() -> Result<String>) -> Result<()> {
        eprintln!("  stage {name:<22} running");
        let start = Instant::now();
        let note = f().with_context(|| format!("stage {name}"))?;
        let seconds = start.elapsed().as_secs_f64();
        eprintln!("  stage {name:<22} ok: {note} ({seconds:.0} s)");
        self.records.insert(name.into(), StageRecord { seconds, status: "ran".into(), note });
        self.save()
    }

    fn save(&self) -> Result<()> {
        Ok(vpdd_data::atomic::write(&self.path, serde_json::to_string_pretty(&self.records)?.as_bytes())?)
    }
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

/// Moves the output of a stage whose inputs changed to `NAME.previous`
/// (replacing an older one there), so that the stage starts anew without
/// destroying what the last run made.
fn set_aside(dir: &Path) -> Result<()> {
    if !dir.exists() {
        return Ok(());
    }
    let mut name = dir.file_name().unwrap_or_default().to_os_string();
    name.push(".previous");
    let to = dir.with_file_name(name);
    if to.exists() {
        std::fs::remove_dir_all(&to).with_context(|| format!("{}: cannot remove", to.display()))?;
    }
    std::fs::rename(dir, &to).with_context(|| format!("{}: cannot move it to {}", dir.display(), to.display()))?;
    eprintln!("  {} was made from other inputs: moved to {}", dir.display(), to.display());
    Ok(())
}

pub fn run(opts: &RunOptions) -> Result<()> {
    let c = &opts.config;
    let out = &opts.out;
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create the run folder", out.display()))?;
    vpdd_data::atomic::write(&out.join("config.toml"), c.to_toml().as_bytes())?;
    eprintln!("vpdd run: config `{}` (hash {}) in {}", c.name, Config::hash_of(c), out.display());
    let at = RunLayout::new(out);
    let mut stages = Stages::open(out);

    let collect = vpdd_sim::CollectOptions::from_config(c, at.demos.clone());
    match EpisodeDataset::open(&at.demos) {
        Ok(ds) if ds.meta.spec == collect.dataset_spec()? => {
            stages.skip("collect", format!("{} holds {} demos", at.demos.display(), ds.len()))?
        }
        other => stages.run("collect", || {
            if other.is_ok() {
                set_aside(&at.demos)?;
            }
            let summary = vpdd_sim::collect_demos(&collect)?;
            println!("{}", vpdd_sim::collect::summary_table(&summary));
            Ok(format!("{} demos in {}", summary.iter().map(|t| t.kept).sum::<u32>(), at.demos.display()))
        })?,
    }

    let mut heldout = vpdd_sim::CollectOptions::from_config(c, at.heldout.clone());
    heldout.demos_per_task = HELDOUT_DEMOS;
    heldout.seed = c.seed + HELDOUT_SEED_OFFSET;
    match EpisodeDataset::open(&at.heldout) {
        Ok(ds) if ds.meta.spec == heldout.dataset_spec()? => {
            stages.skip("collect held-out", format!("{} holds {} demos", at.heldout.display(), ds.len()))?
        }
        _ => stages.run("collect held-out", || {
            let _ = std::fs::remove_dir_all(&at.heldout);
            let summary = vpdd_sim::collect_demos(&heldout)?;
            Ok(format!("{} demos in {}", summary.iter().map(|t| t.kept).sum::<u32>(), at.heldout.display()))
        })?,
    }

    let mut clip_sets = vec![at.demos.clone()];
    match &opts.videos {
        None => stages.skip("ingest", "no actionless videos given (--videos DIR)".into())?,
        Some(videos) => {
            let mut o = vpdd_data::ingest::IngestOptions::from_config(c, videos.clone(), at.human.clone());
            o.progress = opts.progress;
            let planned = vpdd_data::ingest::planned_spec(&o)?;
            match EpisodeDataset::open(&at.human) {
                Ok(ds) if ds.meta.spec == planned => {
                    stages.skip("ingest", format!("{} holds these videos, complete", at.human.display()))?
                }
                other => stages.run("ingest", || {
                    if other.is_ok() {
                        set_aside(&at.human)?;
                    }
                    Ok(vpdd_data::ingest::ingest_videos(&o)?.report())
                })?,
            }
            clip_sets.push(at.human.clone());
        }
    }

    let vqvae_inputs = vpdd_train::vqvae::vqvae_inputs(c, &clip_sets, VQVAE_HELD_OUT)?;
    if vpdd_train::vqvae::is_complete(&at.vqvae, c, &vqvae_inputs) {
        stages.skip("vqvae", format!("{} is trained to step {}", at.vqvae.display(), c.vqvae.steps))?;
    } else {
        stages.run("vqvae", || {
            if vpdd_train::vqvae::is_stale(&at.vqvae, &vqvae_inputs) {
                set_aside(&at.vqvae)?;
            }
            let train = vpdd_train::vqvae::VqVaeTrain {
                datasets: clip_sets.clone(),
                out: at.vqvae.clone(),
                config: c.clone(),
                resume: true,
                held_out: VQVAE_HELD_OUT,
                eval_every: (c.vqvae.steps / 10).max(1),
                checkpoint_every: (c.vqvae.steps / 10).max(1),
                progress: opts.progress,
            };
            let m = vpdd_train::vqvae::train_vqvae(&train)?;
            Ok(format!("step {}, held-out PSNR {:.2} dB", m.step, m.held_out_psnr.unwrap_or(f64::NAN)))
        })?;
    }
    let vqvae = vpdd_train::vqvae::load_vqvae(&at.vqvae, vpdd_models::vqvae::device(c))?;

    let mut encodes = vec![(at.demos.clone(), at.tokens.clone(), 1, true, vpdd_train::encode::shift_record(c))];
    if opts.videos.is_some() {
        // Human clips every 8 frames, as the paper cuts Ego4D.
        encodes.push((at.human.clone(), at.human_tokens.clone(), 8, false, None));
    }
    for (source, tokens, stride, pad_start, shift_augment) in &encodes {
        let eo = vpdd_train::encode::EncodeOptions {
            source: source.clone(),
            out: tokens.clone(),
            stride: *stride,
            pad_start: *pad_start,
            batch: 64,
            actions: c.actions.clone(),
            action_tokenizer: None,
            shift_augment: *shift_augment,
            progress: opts.progress,
        };
        let name = format!("encode {}", source.file_name().unwrap_or_default().to_string_lossy());
        if vpdd_train::encode::is_up_to_date(&eo, &vqvae) {
            stages.skip(&name, format!("{} matches VQ-VAE {}", tokens.display(), vqvae.hash))?;
        } else {
            stages.run(&name, || {
                let m = vpdd_train::encode::encode_dataset(&eo, &vqvae)?;
                Ok(format!("{} clips → {}", m.episodes.iter().map(|e| e.clips as u64).sum::<u64>(), tokens.display()))
            })?;
        }
    }

    let encoder = TextEncoder::from_config_or_default(&opts.encoder)?;
    let mut all_tokens = vec![at.tokens.clone()];
    if opts.videos.is_some() {
        all_tokens.push(at.human_tokens.clone());
    }
    let instructions = instructions_of(&encoder, &all_tokens, &[])?;
    let pre_inputs =
        vpdd_train::pretrain::pretrain_inputs(c, &vqvae.hash, &vpdd_train::pretrain::token_hashes(&all_tokens)?, &instructions);
    if vpdd_train::stage::is_complete(&at.pretrain, &pre_inputs, c.pretrain.steps) {
        stages.skip("pretrain", format!("{} is trained to step {}", at.pretrain.display(), c.pretrain.steps))?;
    } else {
        stages.run("pretrain", || {
            if vpdd_train::stage::is_stale(&at.pretrain, &pre_inputs) {
                set_aside(&at.pretrain)?;
            }
            let po = vpdd_train::pretrain::PretrainOptions {
                tokens: all_tokens.clone(),
                out: at.pretrain.clone(),
                config: c.clone(),
                instructions: instructions.clone(),
                resume: true,
                progress: opts.progress,
            };
            vpdd_train::pretrain::pretrain(&po, &vqvae)?;
            Ok(format!("p_θ1 at step {}", c.pretrain.steps))
        })?;
    }

    let robot_tokens = vec![at.tokens.clone()];
    let tokenizer = vpdd_train::finetune::shared_action_tokenizer(&robot_tokens)?;
    let video_inputs = vpdd_train::stage::read_state(&at.pretrain)?.inputs;
    let proprio_dims = vpdd_train::finetune::proprio_dims_of(c, &vpdd_train::batches::open_tokens(&robot_tokens, None)?)?;
    let fine_inputs = vpdd_train::finetune::finetune_inputs(
        c,
        &video_inputs,
        &vpdd_train::pretrain::token_hashes(&robot_tokens)?,
        &tokenizer,
        proprio_dims,
    );
    if vpdd_train::stage::is_complete(&at.finetune, &fine_inputs, c.finetune.steps) {
        stages.skip("finetune", format!("{} is trained to step {}", at.finetune.display(), c.finetune.steps))?;
    } else {
        stages.run("finetune", || {
            if vpdd_train::stage::is_stale(&at.finetune, &fine_inputs) {
                set_aside(&at.finetune)?;
            }
            let fo = vpdd_train::finetune::FinetuneOptions {
                tokens: robot_tokens.clone(),
                video_model: at.pretrain.clone(),
                out: at.finetune.clone(),
                config: c.clone(),
                instructions: instructions.clone(),
                resume: true,
                progress: opts.progress,
            };
            vpdd_train::finetune::finetune(&fo)?;
            Ok(format!("p_θ2 at step {}", c.finetune.steps))
        })?;
    }

    let heldout_demos = EpisodeDataset::open(&at.heldout)?;
    let offline_inputs = serde_json::json!({
        "finetune": fine_inputs, "finetune_step": c.finetune.steps, "pretrain_step": c.pretrain.steps,
        "eval": c.eval, "heldout": heldout_demos.meta, "samples": OFFLINE_SAMPLES,
    });
    let offline_inputs_path = at.offline.join("inputs.json");
    if read_json(&offline_inputs_path) == Some(offline_inputs.clone()) && at.offline.join("offline.json").is_file() {
        stages.skip("offline", format!("{} holds the offline diagnostic of these weights", at.offline.display()))?;
    } else {
        stages.run("offline", || {
            let policy = vpdd_policy::Policy::load(
                c,
                vpdd_train::vqvae::load_vqvae(&at.vqvae, vpdd_models::vqvae::device(c))?,
                &at.pretrain,
                &at.finetune,
                instructions.clone(),
            )?;
            let r = vpdd_policy::offline::evaluate_offline(&policy, &heldout_demos, OFFLINE_SAMPLES, 16, &at.offline)?;
            vpdd_data::atomic::write(&offline_inputs_path, serde_json::to_string_pretty(&offline_inputs)?.as_bytes())?;
            print!("{}", vpdd_policy::offline::markdown(&r));
            Ok(format!(
                "action error {:.3}; future PSNR {:.2} dB vs {:.2} dB copying the history",
                r.mean.action_error, r.mean.psnr_predicted, r.mean.psnr_copy_clip
            ))
        })?;
    }

    let tasks = vpdd_sim::tasks::expand(&c.data.tasks).map_err(anyhow::Error::msg)?;
    let parallel = opts.parallel.unwrap_or(c.eval.processes as usize);
    let eval_inputs = serde_json::json!({
        "finetune": fine_inputs, "finetune_step": c.finetune.steps, "pretrain_step": c.pretrain.steps,
        "eval": c.eval, "tasks": tasks, "parallel": parallel,
    });
    let eval_inputs_path = at.eval.join("inputs.json");
    let done = read_json(&eval_inputs_path) == Some(eval_inputs.clone()) && at.eval.join("eval.json").is_file();
    if done {
        stages.skip("eval", format!("{} holds the evaluation of these weights", at.eval.display()))?;
    } else {
        stages.run("eval", || {
            let texts: Vec<&str> = tasks.iter().filter_map(|t| vpdd_sim::tasks::instruction(t)).collect();
            let mut table = instructions.table.clone();
            table.extend(instructions_of(&encoder, &[], &texts)?.table);
            let instructions = Instructions { table, ..instructions.clone() };
            let policy = vpdd_policy::Policy::load(c, vqvae, &at.pretrain, &at.finetune, instructions)?;
            let eo = vpdd_policy::EvalOptions {
                tasks: tasks.clone(),
                episodes: c.eval.episodes_per_task,
                max_steps: c.eval.max_steps,
                parallel,
                seed: c.seed + EVAL_SEED_OFFSET,
                out: at.eval.clone(),
                gifs: 1,
                python: vpdd_sim::find_python(),
                timeout: std::time::Duration::from_secs(120),
                progress: opts.progress,
            };
            let r = vpdd_policy::evaluate(&vpdd_policy::Actor::Policy(&policy), &eo)?;
            vpdd_data::atomic::write(&eval_inputs_path, serde_json::to_string_pretty(&eval_inputs)?.as_bytes())?;
            print!("{}", vpdd_policy::eval::markdown(&r));
            Ok(format!("mean success {:.0} % over {} episodes", 100.0 * r.mean.rate, r.mean.episodes))
        })?;
    }

    let report = write_report(opts, &at, &stages.records)?;
    eprintln!("  report: {}", report.display());
    Ok(())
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

fn read_json(path: &Path) -> Option<serde_json::Value> {
    std::fs::read(path).ok().and_then(|b| serde_json::from_slice(&b).ok())
}
