//! The stages that `vpdd run` and `vpdd experiment` are made of. Each one
//! skips when its output exists and was made from the same inputs (config
//! sections and the hashes of what it read), moves an output made from other
//! inputs aside, and otherwise runs, resuming from its last checkpoint.

use crate::{instructions_of, EVAL_SEED_OFFSET, OFFLINE_SAMPLES, VQVAE_HELD_OUT};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;
use vpdd_config::Config;
use vpdd_data::EpisodeDataset;
use vpdd_models::vqvae::TrainedVqVae;
use vpdd_text::Instructions;
use vpdd_text::TextEncoder;

/// What `stages.json` records per stage.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StageRecord {
    /// Wall time of the run that made the output (kept when later runs skip it).
    pub seconds: f64,
    pub status: String,
    pub note: String,
}

/// The stages' bookkeeping: prints one line per stage and keeps `stages.json`.
pub(crate) struct Stages {
    path: PathBuf,
    pub(crate) records: BTreeMap<String, StageRecord>,
    /// The stages this run ran or skipped, in order (`records` also keeps older ones).
    pub(crate) touched: Vec<String>,
}

impl Stages {
    /// The records of `out`; an unreadable `stages.json` (it only keeps the
    /// stages' timings) is named and started afresh rather than stopping the run.
    pub(crate) fn open(out: &Path) -> Self {
        let path = out.join("stages.json");
        let records = match std::fs::read(&path) {
            Err(_) => BTreeMap::new(),
            Ok(b) => serde_json::from_slice(&b).unwrap_or_else(|e| {
                eprintln!("  warning: {} is unreadable ({e}); the earlier stages' timings are dropped", path.display());
                BTreeMap::new()
            }),
        };
        Self { path, records, touched: Vec::new() }
    }

    pub(crate) fn skip(&mut self, name: &str, why: String) -> Result<()> {
        eprintln!("  stage {name:<22} skipped: {why}");
        self.touched.push(name.into());
        let r = self.records.entry(name.into()).or_default();
        r.status = "skipped".into();
        r.note = why;
        self.save()
    }

    pub(crate) fn run(&mut self, name: &str, f: impl FnOnce() -> Result<String>) -> Result<()> {
        eprintln!("  stage {name:<22} running");
        self.touched.push(name.into());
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

/// Moves the output of a stage whose inputs changed to `NAME.previous`
/// (replacing an older one there), so that the stage starts anew without
/// destroying what the last run made.
pub(crate) fn set_aside(dir: &Path) -> Result<()> {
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

pub(crate) fn read_json(path: &Path) -> Option<serde_json::Value> {
    std::fs::read(path).ok().and_then(|b| serde_json::from_slice(&b).ok())
}

/// Scripted-expert episodes into `collect.out`, unless it already holds a
/// complete dataset of exactly that spec; an unfinished one of that spec is
/// resumed, and one of another spec (finished or not) is set aside.
pub(crate) fn collect(stages: &mut Stages, name: &str, collect: &vpdd_sim::CollectOptions, table: bool) -> Result<()> {
    let out = &collect.out;
    let spec = collect.dataset_spec()?;
    match EpisodeDataset::open(out) {
        Ok(ds) if ds.meta.spec == spec => stages.skip(name, format!("{} holds {} episodes", out.display(), ds.len())),
        other => stages.run(name, || {
            let written = std::fs::read(out.join("meta.json")).ok().and_then(|b| serde_json::from_slice::<vpdd_data::Meta>(&b).ok());
            if other.is_ok() || written.is_some_and(|m| m.spec != spec) {
                set_aside(out)?;
            }
            let summary = vpdd_sim::collect_demos(collect)?;
            if table {
                println!("{}", vpdd_sim::collect::summary_table(&summary));
            }
            Ok(format!("{} episodes in {}", summary.iter().map(|t| t.kept).sum::<u32>(), out.display()))
        }),
    }
}

/// Actionless videos cut into a clip dataset at `out`.
pub(crate) fn ingest(stages: &mut Stages, c: &Config, videos: &Path, out: &Path, progress: bool) -> Result<()> {
    let mut o = vpdd_data::ingest::IngestOptions::from_config(c, videos.to_path_buf(), out.to_path_buf());
    o.progress = progress;
    let planned = vpdd_data::ingest::planned_spec(&o)?;
    match EpisodeDataset::open(out) {
        Ok(ds) if ds.meta.spec == planned => stages.skip("ingest", format!("{} holds these videos, complete", out.display())),
        other => stages.run("ingest", || {
            if other.is_ok() {
                set_aside(out)?;
            }
            Ok(vpdd_data::ingest::ingest_videos(&o)?.report())
        }),
    }
}

/// The VQ-VAE trained on `clip_sets` into `out`, loaded.
pub(crate) fn vqvae(stages: &mut Stages, c: &Config, clip_sets: &[PathBuf], out: &Path, progress: bool) -> Result<TrainedVqVae> {
    let inputs = vpdd_train::vqvae::vqvae_inputs(c, clip_sets, VQVAE_HELD_OUT)?;
    if vpdd_train::vqvae::is_complete(out, c, &inputs) {
        stages.skip("vqvae", format!("{} is trained to step {}", out.display(), c.vqvae.steps))?;
    } else {
        stages.run("vqvae", || {
            if vpdd_train::vqvae::is_stale(out, &inputs) {
                set_aside(out)?;
            }
            let train = vpdd_train::vqvae::VqVaeTrain {
                datasets: clip_sets.to_vec(),
                out: out.to_path_buf(),
                config: c.clone(),
                resume: true,
                held_out: VQVAE_HELD_OUT,
                eval_every: (c.vqvae.steps / 10).max(1),
                checkpoint_every: (c.vqvae.steps / 10).max(1),
                progress,
            };
            let m = vpdd_train::vqvae::train_vqvae(&train)?;
            Ok(format!("step {}, held-out PSNR {:.2} dB", m.step, m.held_out_psnr.unwrap_or(f64::NAN)))
        })?;
    }
    vpdd_models::vqvae::load_vqvae(out, vpdd_models::vqvae::device(c))
}

/// How a clip dataset is cut into token clips.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Clips {
    /// Robot demos and actionless robot video: a clip at every step, the
    /// first ones filled before the start (data.history_fill), as the policy sees them (with the config's
    /// shifted copies for demos).
    EveryStep,
    /// Human clips every 8 frames, as the paper cuts Ego4D.
    Every8,
}

/// `source` encoded into `out` by `vqvae`.
pub(crate) fn encode(
    stages: &mut Stages,
    c: &Config,
    vqvae: &TrainedVqVae,
    source: &Path,
    out: &Path,
    clips: Clips,
    progress: bool,
) -> Result<()> {
    let has_actions = EpisodeDataset::open(source)?.meta.spec.action_dims > 0;
    let (stride, pad_start) = match clips {
        Clips::EveryStep => (1, true),
        Clips::Every8 => (8, false),
    };
    let eo = vpdd_train::encode::EncodeOptions {
        source: source.to_path_buf(),
        out: out.to_path_buf(),
        stride,
        pad_start,
        fill: c.data.history_fill,
        batch: 64,
        actions: c.actions.clone(),
        action_tokenizer: None,
        shift_augment: vpdd_train::encode::shift_record(c).filter(|_| has_actions),
        progress,
    };
    let name = format!("encode {}", source.file_name().unwrap_or_default().to_string_lossy());
    if vpdd_train::encode::is_up_to_date(&eo, vqvae) {
        return stages.skip(&name, format!("{} matches VQ-VAE {}", out.display(), vqvae.hash));
    }
    stages.run(&name, || {
        let m = vpdd_train::encode::encode_dataset(&eo, vqvae)?;
        Ok(format!("{} clips → {}", m.episodes.iter().map(|e| e.clips as u64).sum::<u64>(), out.display()))
    })
}

/// p_θ1 pre-trained on `tokens` into `out` (`c.pretrain.steps` = 0 leaves it
/// at its seeded random initialisation: the "no pre-training" baseline).
#[allow(clippy::too_many_arguments)]
pub(crate) fn pretrain(
    stages: &mut Stages,
    name: &str,
    c: &Config,
    vqvae: &TrainedVqVae,
    tokens: &[PathBuf],
    instructions: &Instructions,
    out: &Path,
    progress: bool,
) -> Result<()> {
    let inputs = vpdd_train::pretrain::pretrain_inputs(c, &vqvae.hash, &vpdd_train::pretrain::token_hashes(tokens)?, instructions);
    if vpdd_train::stage::is_complete(out, &inputs, c.pretrain.steps) {
        return stages.skip(name, format!("{} is trained to step {}", out.display(), c.pretrain.steps));
    }
    stages.run(name, || {
        if vpdd_train::stage::is_stale(out, &inputs) {
            set_aside(out)?;
        }
        let po = vpdd_train::pretrain::PretrainOptions {
            tokens: tokens.to_vec(),
            out: out.to_path_buf(),
            config: c.clone(),
            instructions: instructions.clone(),
            resume: true,
            progress,
        };
        vpdd_train::pretrain::pretrain(&po, vqvae)?;
        Ok(format!("p_θ1 at step {}", c.pretrain.steps))
    })
}

/// p_θ2 fine-tuned on `robot_tokens` beside the frozen p_θ1 in `pretrained`,
/// into `out`; returns the stage's inputs, which identify the weights.
#[allow(clippy::too_many_arguments)]
pub(crate) fn finetune(
    stages: &mut Stages,
    name: &str,
    c: &Config,
    pretrained: &Path,
    robot_tokens: &[PathBuf],
    instructions: &Instructions,
    out: &Path,
    progress: bool,
) -> Result<serde_json::Value> {
    let tokenizer = vpdd_train::finetune::shared_action_tokenizer(robot_tokens)?;
    let video_inputs = vpdd_models::checkpoint::read_state(pretrained)?.inputs;
    let proprio_dims = vpdd_train::finetune::proprio_dims_of(c, &vpdd_train::batches::open_tokens(robot_tokens, None)?)?;
    let inputs = vpdd_train::finetune::finetune_inputs(
        c,
        &video_inputs,
        &vpdd_train::pretrain::token_hashes(robot_tokens)?,
        &tokenizer,
        proprio_dims,
    );
    if vpdd_train::stage::is_complete(out, &inputs, c.finetune.steps) {
        stages.skip(name, format!("{} is trained to step {}", out.display(), c.finetune.steps))?;
        return Ok(inputs);
    }
    stages.run(name, || {
        if vpdd_train::stage::is_stale(out, &inputs) {
            set_aside(out)?;
        }
        let fo = vpdd_train::finetune::FinetuneOptions {
            tokens: robot_tokens.to_vec(),
            video_model: pretrained.to_path_buf(),
            out: out.to_path_buf(),
            config: c.clone(),
            instructions: instructions.clone(),
            resume: true,
            progress,
        };
        vpdd_train::finetune::finetune(&fo)?;
        Ok(format!("p_θ2 at step {}", c.finetune.steps))
    })?;
    Ok(inputs)
}

/// The trained policy's three parts, where they are and what made them.
pub(crate) struct Weights<'a> {
    pub vqvae: &'a Path,
    pub pretrain: &'a Path,
    pub finetune: &'a Path,
    /// The fine-tuning stage's inputs (they include p_θ1's).
    pub inputs: &'a serde_json::Value,
}

impl Weights<'_> {
    fn load(&self, c: &Config, instructions: Instructions) -> Result<vpdd_policy::Policy> {
        let vqvae = vpdd_models::vqvae::load_vqvae(self.vqvae, vpdd_models::vqvae::device(c))?;
        vpdd_policy::Policy::load(c, vqvae, self.pretrain, self.finetune, instructions)
    }

    fn identity(&self, c: &Config) -> serde_json::Value {
        // I3D weights change the offline diagnostic's FVD, not what the policy does.
        let eval = vpdd_config::EvalConfig { i3d: None, ..c.eval.clone() };
        serde_json::json!({
            "finetune": self.inputs, "finetune_step": c.finetune.steps, "pretrain_step": c.pretrain.steps, "eval": eval,
        })
    }
}

/// The offline diagnostic on the held-out demos in `heldout`, into `out`,
/// with the scene-blind reference of the training demos in `demos`.
pub(crate) fn offline(
    stages: &mut Stages,
    c: &Config,
    w: &Weights,
    (heldout, demos): (&Path, &Path),
    instructions: &Instructions,
    out: &Path,
) -> Result<()> {
    let heldout_demos = EpisodeDataset::open(heldout)?;
    let training_demos = EpisodeDataset::open(demos)?;
    let mut inputs = w.identity(c);
    inputs["heldout"] = serde_json::to_value(&heldout_demos.meta)?;
    inputs["blind_reference"] = serde_json::json!({ "demos": training_demos.meta, "per_task": c.finetune.demos_per_task });
    inputs["samples"] = OFFLINE_SAMPLES.into();
    // 2: SSIM beside PSNR; 3: token accuracy beside both; 4: a GIF per task of
    // the imagined future. Diagnostics recorded before the current version are
    // made again.
    inputs["metrics"] = 4.into();
    if let Some(i3d) = &c.eval.i3d {
        let bytes = std::fs::read(i3d).with_context(|| format!("eval.i3d: cannot read {}", i3d.display()))?;
        inputs["i3d"] = vpdd_config::hash_bytes(&bytes).into();
    }
    let inputs_path = out.join("inputs.json");
    if read_json(&inputs_path) == Some(inputs.clone()) && out.join("offline.json").is_file() {
        return stages.skip("offline", format!("{} holds the offline diagnostic of these weights", out.display()));
    }
    stages.run("offline", || {
        // The record of an earlier diagnostic goes first, so that a run that dies
        // after writing the new results never leaves them under the old inputs.
        let _ = std::fs::remove_file(&inputs_path);
        let policy = w.load(c, instructions.clone())?;
        let blind = vpdd_policy::offline::SceneBlind::of_demos(&training_demos, c.finetune.demos_per_task)?;
        let opts =
            vpdd_policy::offline::OfflineOptions { blind: Some(&blind), ..vpdd_policy::offline::OfflineOptions::new(OFFLINE_SAMPLES, 16) };
        let r = vpdd_policy::offline::evaluate_offline(&policy, &heldout_demos, &opts, out)?;
        vpdd_data::atomic::write(&inputs_path, serde_json::to_string_pretty(&inputs)?.as_bytes())?;
        print!("{}", vpdd_policy::offline::markdown(&r));
        Ok(format!(
            "action error {:.3} (early {:.3} vs {:.3} scene-blind); future PSNR {:.2} dB vs {:.2} dB copying the history",
            r.mean.action_error,
            r.mean.action_error_early,
            r.mean.blind_error_early.unwrap_or(f64::NAN),
            r.mean.psnr_predicted,
            r.mean.psnr_copy_clip
        ))
    })
}

/// Closed-loop evaluation of the weights on `tasks` (`c.eval`'s episodes,
/// goals from the evaluation seeds) into `out`; returns its report.
#[allow(clippy::too_many_arguments)]
pub(crate) fn eval(
    stages: &mut Stages,
    name: &str,
    c: &Config,
    w: &Weights,
    instructions: &Instructions,
    encoder: &TextEncoder,
    parallel: usize,
    out: &Path,
    progress: bool,
) -> Result<vpdd_policy::EvalReport> {
    let tasks = vpdd_sim::tasks::expand(&c.data.tasks).map_err(anyhow::Error::msg)?;
    let mut inputs = w.identity(c);
    inputs["tasks"] = serde_json::to_value(&tasks)?;
    inputs["parallel"] = parallel.into();
    let inputs_path = out.join("inputs.json");
    let report_path = out.join("eval.json");
    if read_json(&inputs_path) == Some(inputs.clone()) {
        if let Some(report) = read_json(&report_path).and_then(|v| serde_json::from_value(v).ok()) {
            stages.skip(name, format!("{} holds the evaluation of these weights", out.display()))?;
            return Ok(report);
        }
    }
    let mut report = None;
    stages.run(name, || {
        // As for the offline diagnostic: the old record goes before the new results are written.
        let _ = std::fs::remove_file(&inputs_path);
        let texts: Vec<&str> = tasks.iter().filter_map(|t| vpdd_sim::tasks::instruction(t)).collect();
        let mut table = instructions.table.clone();
        table.extend(instructions_of(encoder, &[], &texts)?.table);
        let policy = w.load(c, Instructions { table, ..instructions.clone() })?;
        let eo = vpdd_policy::EvalOptions {
            tasks: tasks.clone(),
            episodes: c.eval.episodes_per_task,
            max_steps: c.eval.max_steps,
            parallel,
            seed: c.seed + EVAL_SEED_OFFSET,
            out: out.to_path_buf(),
            gifs: 1,
            python: vpdd_sim::find_python(),
            timeout: std::time::Duration::from_secs(120),
            progress,
            shift: Default::default(),
        };
        let r = vpdd_policy::evaluate(&vpdd_policy::Actor::Policy(&policy), &eo)?;
        vpdd_data::atomic::write(&inputs_path, serde_json::to_string_pretty(&inputs)?.as_bytes())?;
        print!("{}", vpdd_policy::eval::markdown(&r));
        let note = format!("mean success {:.0} % over {} episodes", 100.0 * r.mean.rate, r.mean.episodes);
        report = Some(r);
        Ok(note)
    })?;
    Ok(report.expect("the stage ran"))
}
