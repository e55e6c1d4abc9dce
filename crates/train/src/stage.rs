//! The one training loop of the three stages (VQ-VAE, pre-training p_θ1,
//! fine-tuning p_θ2): Adam, gradient clipping, for the diffusion stages an
//! EMA of the weights and importance-sampled k, JSONL metrics with a PNG
//! curve, atomic checkpoints and an exact resume.
//!
//! A stage folder holds `model.safetensors` (the trained weights),
//! `ema.safetensors` (their EMA, what the policy uses),
//! `optimizer.safetensors` (Adam's moments), `state.json` (step, the
//! k-sampler's statistics, the inputs the stage was started with),
//! `metrics.jsonl` and `curves.png`. Each step draws its batch from a
//! generator seeded with (seed, step), so a resumed run sees the data a
//! straight run would have seen, and with the moments restored it takes
//! the same steps bit for bit.
//!
//! A checkpoint's tensor files are first written as `NAME.next-STEP`; the
//! atomic write of `state.json` commits them, and they are then renamed into
//! place. A run that resumes finishes an interrupted commit or discards an
//! uncommitted one, and a reader ([`vpdd_models::checkpoint::stage_file`]) takes the committed step's
//! file wherever it is, so the weights, the EMA, the moments and the state
//! always belong to the same step.

use crate::adam::Adam;
use crate::commit;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::path::{Path, PathBuf};
use tch::nn;
use tch::Tensor;
use vpdd_config::{DiffusionConfig, TrainConfig};
use vpdd_diffusion::{LossTerms, TimestepSampler};
use vpdd_dist::buckets::{Buckets, DEFAULT_BUCKET_BYTES};
use vpdd_dist::{Collective, Single};
use vpdd_models::checkpoint::{self, named_variables, read_state, StageState, EMA_FILE, MODEL_FILE, OPTIMIZER_FILE, STATE_FILE};

/// Whether `dir` holds a checkpoint that a run from `inputs` could not
/// continue (a stage of other inputs, or an unreadable state).
pub fn is_stale(dir: &Path, inputs: &serde_json::Value) -> bool {
    dir.join(STATE_FILE).exists() && read_state(dir).map_or(true, |s| &s.inputs != inputs)
}

/// A stage's output is done when its state says it reached its total with these inputs.
pub fn is_complete(dir: &Path, inputs: &serde_json::Value, total_steps: u64) -> bool {
    read_state(dir).map(|s| &s.inputs == inputs && s.step >= s.total_steps && s.total_steps == total_steps).unwrap_or(false)
}

/// The training settings a checkpoint depends on, as recorded in its inputs
/// (a resumed run must use the same). The schedule is named only when it is
/// not the default, so that checkpoints made before it existed still match.
pub fn train_inputs(t: &TrainConfig) -> serde_json::Value {
    let mut v = serde_json::json!({ "batch_size": t.batch_size, "lr": t.lr, "ema": t.ema, "grad_clip": t.grad_clip });
    if !t.lr_schedule.is_constant() {
        v["lr_schedule"] = serde_json::json!(t.lr_schedule);
    }
    if t.warmup_steps > 0 {
        v["warmup_steps"] = serde_json::json!(t.warmup_steps);
    }
    if let Some(n) = t.demos_per_task {
        v["demos_per_task"] = serde_json::json!(n);
    }
    // Only when used, so that checkpoints made before it existed still match.
    if t.aux_loss_weight != 0.0 {
        v["aux_loss_weight"] = serde_json::json!(t.aux_loss_weight);
    }
    v
}

/// Seeds torch's generator for the draws of step `step` from (seed, step)
/// alone, so that a resumed run draws what a straight one would.
pub fn seed_step(seed: u64, step: u64) {
    tch::manual_seed((seed.wrapping_mul(1_000_003) ^ step) as i64);
}

/// Runs `draws` alone on torch's generator, which is one per process: ranks
/// that are threads of one process ([`vpdd_dist::threads`]) take their
/// seeded draws in turn, so each gets what its seed alone gives.
pub fn with_generator<T>(draws: impl FnOnce() -> T) -> T {
    static GENERATOR: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _alone = GENERATOR.lock().unwrap_or_else(|e| e.into_inner());
    draws()
}

/// Stops training when `what` (a loss, a gradient norm) of step `step` is
/// NaN or infinite, before anything of that step is applied or saved.
pub fn ensure_finite(stage: &str, what: &str, value: f64, step: u64) -> Result<()> {
    if !value.is_finite() {
        bail!("{stage}: the {what} is {value} at step {step}; stopped, the checkpoint of an earlier step is kept");
    }
    Ok(())
}

/// The record that commits a checkpoint of a stage: its file name, and its
/// bytes at a step (given the k-sampler of a diffusion stage).
pub struct StageRecordFile {
    pub file: &'static str,
    pub write: Box<dyn Fn(u64, Option<&TimestepSampler>) -> Result<Vec<u8>>>,
}

/// What one training loop needs to know of a stage beside its model: the
/// same loop trains the VQ-VAE and both diffusion stages.
pub struct LoopSpec {
    pub name: String,
    pub settings: TrainConfig,
    /// The weights' file (`model.safetensors`, `vqvae.safetensors`).
    pub model_file: &'static str,
    /// Keep an EMA of the weights in [`EMA_FILE`] (the diffusion stages: the policy uses it).
    pub ema: bool,
    /// The importance sampler of k (diffusion stages), restored on resume.
    pub sampler: Option<TimestepSampler>,
    pub record: StageRecordFile,
    /// The curves' title, fields, and the fields drawn on a log scale.
    pub curves: (String, Vec<&'static str>, Vec<&'static str>),
}

/// Where a resumed stage continues: its committed step (the caller has read
/// and checked its record) and, for a diffusion stage, the k-sampler's statistics.
pub struct ResumePoint {
    pub step: u64,
    pub sampler: Option<(Vec<f64>, Vec<u64>)>,
}

/// What an optimiser step did.
#[derive(Debug, Clone, Copy)]
pub struct Applied {
    pub loss: f64,
    pub grad_norm: f64,
    pub lr: f64,
}

pub struct StageTrainer {
    pub out: PathBuf,
    pub step: u64,
    pub total: u64,
    sampler: Option<TimestepSampler>,
    opt: Adam,
    ema: Option<Vec<(String, Tensor)>>,
    params: Vec<(String, Tensor)>,
    spec: LoopSpec,
    /// Rank 0's metrics file; the other ranks write nothing.
    log: Option<std::fs::File>,
    bar: ProgressBar,
    /// The gradient buckets of data-parallel training (none alone).
    buckets: Option<Buckets>,
}

impl StageTrainer {
    /// Starts diffusion stage `name` in `out` over the model in `vs`, or
    /// continues the checkpoint there with `resume` (refused when its inputs differ).
    #[allow(clippy::too_many_arguments)]
    pub fn start(
        name: &str,
        vs: &mut nn::VarStore,
        out: &Path,
        settings: &TrainConfig,
        inputs: serde_json::Value,
        diffusion: &DiffusionConfig,
        resume: bool,
        progress: bool,
    ) -> Result<Self> {
        Self::start_stage(name, vs, out, settings, inputs, Some(diffusion), resume, progress)
    }

    /// The stage for rank `c.rank()` of a data-parallel world: rank 0
    /// starts or resumes it with `open` (a [`Self::start`] in its folder) as
    /// one process would, then every rank takes its weights, optimiser
    /// moments, step and k-sampler (broadcast), so that all ranks begin from
    /// the same state; only rank 0 reads or writes the folder. A world of one
    /// is `open` alone.
    pub fn start_in(
        c: &dyn Collective,
        vs: &mut nn::VarStore,
        name: &str,
        settings: &TrainConfig,
        diffusion: &DiffusionConfig,
        open: impl FnOnce(&mut nn::VarStore) -> Result<Self>,
    ) -> Result<Self> {
        Self::join(c, vs, name, || Self::spec(name, settings, serde_json::Value::Null, Some(diffusion)), open)
    }

    /// [`Self::start_in`] for any stage loop: `open` starts or resumes it on
    /// rank 0, and the other ranks run the loop `replica` describes (its
    /// record is never written) from rank 0's state.
    pub fn join(
        c: &dyn Collective,
        vs: &mut nn::VarStore,
        name: &str,
        replica: impl FnOnce() -> LoopSpec,
        open: impl FnOnce(&mut nn::VarStore) -> Result<Self>,
    ) -> Result<Self> {
        if c.world() == 1 {
            return open(vs);
        }
        let device = vs.device();
        let opened = if c.is_root() { open(vs).map(Some) } else { Ok(None) };
        // Rank 0 says first whether it could open the stage, so that the
        // others stop with it rather than wait for a broadcast that never comes.
        let mut ok = Tensor::from_slice(&[f64::from(u8::from(opened.is_ok()))]).to_device(device);
        c.broadcast(&mut ok, 0)?;
        let mut t = match opened {
            Err(e) => return Err(e),
            Ok(Some(t)) => t,
            Ok(None) if ok.double_value(&[0]) == 0.0 => {
                bail!("rank 0 could not open the {name} stage (see its error)")
            }
            Ok(None) => Self::replica(replica(), vs)?,
        };
        t.take_state_of_root(c, device)?;
        t.buckets = Some(Buckets::of(&t.params.iter().map(|(_, p)| p.shallow_clone()).collect::<Vec<_>>(), DEFAULT_BUCKET_BYTES));
        Ok(t)
    }

    /// A rank other than 0: the stage's loop without its folder (no
    /// checkpoint, metrics or EMA), its state to come from rank 0.
    fn replica(mut spec: LoopSpec, vs: &mut nn::VarStore) -> Result<Self> {
        let params = named_variables(vs);
        let opt = Adam::new(&params);
        let total = spec.settings.steps;
        let sampler = spec.sampler.take();
        Ok(Self {
            out: PathBuf::new(),
            step: 0,
            total,
            sampler,
            opt,
            ema: None,
            params,
            spec,
            log: None,
            bar: ProgressBar::hidden(),
            buckets: None,
        })
    }

    /// Every rank takes rank 0's step, weights, Adam moments and k-sampler.
    fn take_state_of_root(&mut self, c: &dyn Collective, device: tch::Device) -> Result<()> {
        let mut head = Tensor::from_slice(&[self.step as f64, self.opt.steps as f64]).to_device(device);
        c.broadcast(&mut head, 0)?;
        let head = Vec::<f64>::try_from(&head.to_device(tch::Device::Cpu))?;
        (self.step, self.opt.steps) = (head[0] as u64, head[1] as u64);
        for (_, p) in &self.params {
            let mut v = p.detach();
            c.broadcast(&mut v, 0)?;
        }
        for m in self.opt.moments_mut() {
            c.broadcast(m, 0)?;
        }
        if let Some(s) = self.sampler.as_mut() {
            let mut loss_sq = Tensor::from_slice(&s.loss_sq).to_device(device);
            let mut counts = Tensor::from_slice(&s.counts.iter().map(|&n| n as f64).collect::<Vec<_>>()).to_device(device);
            c.broadcast(&mut loss_sq, 0)?;
            c.broadcast(&mut counts, 0)?;
            s.loss_sq = Vec::<f64>::try_from(&loss_sq.to_device(tch::Device::Cpu))?;
            s.counts = Vec::<f64>::try_from(&counts.to_device(tch::Device::Cpu))?.into_iter().map(|n| n as u64).collect();
        }
        self.bar.set_position(self.step);
        Ok(())
    }

    /// [`Self::start`] for a stage trained without diffusion (a baseline
    /// trained by cross-entropy): no k-sampler; its curves are the loss and
    /// the `accuracy` it logs.
    pub fn start_supervised(
        name: &str,
        vs: &mut nn::VarStore,
        out: &Path,
        settings: &TrainConfig,
        inputs: serde_json::Value,
        resume: bool,
        progress: bool,
    ) -> Result<Self> {
        Self::start_stage(name, vs, out, settings, inputs, None, resume, progress)
    }

    #[allow(clippy::too_many_arguments)]
    fn start_stage(
        name: &str,
        vs: &mut nn::VarStore,
        out: &Path,
        settings: &TrainConfig,
        inputs: serde_json::Value,
        diffusion: Option<&DiffusionConfig>,
        resume: bool,
        progress: bool,
    ) -> Result<Self> {
        let timesteps = diffusion.map(|d| d.timesteps as usize);
        let mut resume_at = None;
        if out.join(STATE_FILE).exists() {
            if !resume {
                bail!("{} already holds a {name} checkpoint; pass --resume to continue it or choose another --out", out.display());
            }
            let state = read_state(out)?;
            if state.stage != name || state.inputs != inputs {
                bail!(
                    "the {} checkpoint in {} was made from other inputs ({}); it cannot be resumed with these ({})",
                    state.stage,
                    out.display(),
                    state.inputs,
                    inputs
                );
            }
            let sampler = (Some(state.sampler_counts.len()) == timesteps).then_some((state.sampler_loss_sq, state.sampler_counts));
            resume_at = Some(ResumePoint { step: state.step, sampler });
        }
        let spec = Self::spec(name, settings, inputs, diffusion);
        Self::open(spec, vs, out, resume_at, progress)
    }

    /// The loop's description of stage `name` with `inputs` (what its
    /// checkpoints record), trained by diffusion or not.
    fn spec(name: &str, settings: &TrainConfig, inputs: serde_json::Value, diffusion: Option<&DiffusionConfig>) -> LoopSpec {
        let (stage, total) = (name.to_string(), settings.steps);
        let curves = match diffusion {
            Some(_) => (name.into(), vec!["loss", "vlb", "masked_accuracy"], vec!["loss", "vlb"]),
            None => (name.into(), vec!["loss", "accuracy"], vec!["loss"]),
        };
        LoopSpec {
            name: name.into(),
            settings: settings.clone(),
            model_file: MODEL_FILE,
            ema: true,
            sampler: diffusion.map(|d| TimestepSampler::new(d.timesteps as usize, d.importance_warmup as u64)),
            record: StageRecordFile {
                file: STATE_FILE,
                write: Box::new(move |step, sampler| {
                    let state = StageState {
                        stage: stage.clone(),
                        step,
                        total_steps: total,
                        inputs: inputs.clone(),
                        sampler_loss_sq: sampler.map(|s| s.loss_sq.clone()).unwrap_or_default(),
                        sampler_counts: sampler.map(|s| s.counts.clone()).unwrap_or_default(),
                    };
                    Ok(serde_json::to_string_pretty(&state)?.into_bytes())
                }),
            },
            curves,
        }
    }

    /// The training loop of `spec` over the model in `vs`, in `out`: from
    /// the initial weights, or continuing the committed checkpoint at `resume`.
    pub fn open(mut spec: LoopSpec, vs: &mut nn::VarStore, out: &Path, resume: Option<ResumePoint>, progress: bool) -> Result<Self> {
        let mut step = 0;
        if let Some(r) = &resume {
            commit::finish(out, r.step)?;
            checkpoint::load(vs, &out.join(spec.model_file))?;
            if let (Some(s), Some((loss_sq, counts))) = (spec.sampler.as_mut(), r.sampler.clone()) {
                s.loss_sq = loss_sq;
                s.counts = counts;
            }
            step = r.step;
        }
        std::fs::create_dir_all(out)?;
        // Rows logged after the committed step (or, starting afresh, by a run
        // killed before its first checkpoint) go, so each step is logged once.
        commit::drop_rows_after(&out.join("metrics.jsonl"), step)?;
        let params = named_variables(vs);
        let mut opt = Adam::new(&params);
        let ema = match (spec.ema, resume.is_some()) {
            (false, _) => None,
            (true, true) => {
                let path = out.join(EMA_FILE);
                let loaded = commit::read_tensors(&path)?;
                Some(
                    params
                        .iter()
                        .map(|(n, p)| {
                            let e = loaded.get(n).with_context(|| format!("{}: lacks {n}", path.display()))?;
                            anyhow::ensure!(e.size() == p.size(), "{}: {n} has another shape", path.display());
                            Ok((n.clone(), e.to_device(p.device())))
                        })
                        .collect::<Result<_>>()?,
                )
            }
            (true, false) => Some(params.iter().map(|(n, p)| (n.clone(), p.detach().copy())).collect()),
        };
        if resume.is_some() {
            opt.restore_or_restart(&out.join(OPTIMIZER_FILE))?;
        }
        let log = std::fs::OpenOptions::new().create(true).append(true).open(out.join("metrics.jsonl"))?;
        let total = spec.settings.steps;
        let bar = if progress { ProgressBar::new(total) } else { ProgressBar::hidden() };
        bar.set_style(
            ProgressStyle::with_template(&format!("{} [{{bar:30}}] {{pos}}/{{len}} {{msg}} ({{elapsed}}, eta {{eta}})", spec.name))?
                .progress_chars("=> "),
        );
        bar.set_position(step);
        Ok(Self {
            out: out.to_path_buf(),
            step,
            total,
            sampler: spec.sampler.take(),
            opt,
            ema,
            params,
            spec,
            log: Some(log),
            bar,
            buckets: None,
        })
    }

    pub fn done(&self) -> bool {
        self.step >= self.total
    }

    /// Seeds torch's generator for this step's draws (batch, k, noise).
    pub fn seed_step(&self, seed: u64) {
        seed_step(seed, self.step);
    }

    /// `b` diffusion steps k drawn by the importance sampler, with their probabilities.
    pub fn sample_k(&mut self, b: usize) -> (Vec<usize>, Vec<f64>) {
        self.sampler.as_mut().expect("a diffusion stage samples k").sample(b)
    }

    /// One optimiser step on `loss`: backward, clip, Adam, EMA; logs
    /// `metrics` (plus step, loss, grad norm) and checkpoints when due.
    pub fn update(&mut self, loss: &Tensor, metrics: serde_json::Map<String, serde_json::Value>) -> Result<f64> {
        let applied = self.apply(loss)?;
        self.record(applied, metrics)?;
        Ok(applied.loss)
    }

    /// The optimiser step alone (backward, clip, Adam, EMA), for a stage
    /// that measures something on the updated weights before [`Self::record`].
    pub fn apply(&mut self, loss: &Tensor) -> Result<Applied> {
        self.apply_in(loss, &Single)
    }

    /// [`Self::apply`] on one rank of `c`: the gradients are averaged over
    /// the ranks before clipping, and the loss reported is the ranks' mean.
    pub fn apply_in(&mut self, loss: &Tensor, c: &dyn Collective) -> Result<Applied> {
        let value = mean_over_ranks(c, &[loss.double_value(&[])], loss.device())?[0];
        let name = &self.spec.name;
        ensure_finite(name, "loss", value, self.step + 1)?;
        self.opt.zero_grad();
        loss.backward();
        if let Some(b) = &self.buckets {
            let params: Vec<Tensor> = self.params.iter().map(|(_, p)| p.shallow_clone()).collect();
            b.average_gradients(&params, c)?;
        }
        let norm = self.clip_gradients();
        ensure_finite(name, "gradient norm", norm, self.step + 1)?;
        let lr = self.spec.settings.lr_at(self.step);
        self.opt.step(lr);
        if let Some(ema) = &self.ema {
            for ((_, e), (_, p)) in ema.iter().zip(&self.params) {
                crate::fused::ema_(e, p, self.spec.settings.ema);
            }
        }
        self.step += 1;
        Ok(Applied { loss: value, grad_norm: norm, lr })
    }

    /// Logs the step just applied with `metrics` (plus step, loss, grad norm,
    /// learning rate) and checkpoints when due.
    pub fn record(&mut self, applied: Applied, mut metrics: serde_json::Map<String, serde_json::Value>) -> Result<()> {
        metrics.insert("step".into(), self.step.into());
        metrics.insert("loss".into(), applied.loss.into());
        metrics.insert("grad_norm".into(), applied.grad_norm.into());
        metrics.insert("lr".into(), applied.lr.into());
        let Some(log) = self.log.as_mut() else {
            return Ok(()); // a rank other than 0
        };
        writeln!(log, "{}", serde_json::Value::Object(metrics))?;
        self.bar.set_message(format!("loss {:.4}", applied.loss));
        self.bar.set_position(self.step);
        if self.step % self.spec.settings.checkpoint_every.max(1) == 0 || self.done() {
            self.checkpoint()?;
        }
        Ok(())
    }

    /// The optimiser step of a diffusion stage: the importance-weighted batch
    /// loss from the per-sequence terms at the drawn `k` (probabilities `pk`),
    /// the VLB plus `aux_loss_weight` times x̃0's cross-entropy; logged with
    /// both unweighted terms and x̃0's argmax accuracy at the masked positions
    /// ([`masked_accuracy`]). Only the VLB steers the sampler of k, as in the
    /// official code.
    pub fn update_vlb(&mut self, terms: &LossTerms, k: &[usize], pk: &[f64], accuracy: f64) -> Result<f64> {
        self.update_vlb_in(terms, k, pk, 0..k.len(), accuracy, &Single)
    }

    /// [`Self::update_vlb`] on one rank of `c`, whose `terms` are of the
    /// sequences `rows` of the global batch drawn at `k` (probabilities `pk`,
    /// both of the global batch): the k-sampler of every rank records the
    /// VLB of the whole global batch, as one process would, and the logged
    /// terms and accuracy are the ranks' means.
    pub fn update_vlb_in(
        &mut self,
        terms: &LossTerms,
        k: &[usize],
        pk: &[f64],
        rows: std::ops::Range<usize>,
        accuracy: f64,
        c: &dyn Collective,
    ) -> Result<f64> {
        let mean = |t: &Tensor| t.mean(tch::Kind::Float).double_value(&[]);
        let device = terms.vlb.device();
        let means = mean_over_ranks(c, &[mean(&terms.vlb), mean(&terms.x0_ce), accuracy], device)?;
        // The VLB of every sequence of the global batch, in its order (the ranks' rows are consecutive).
        let global_vlb = vpdd_dist::gather_rows(c, &terms.vlb.detach().to_kind(tch::Kind::Double))?;
        let global_vlb = Vec::<f64>::try_from(&global_vlb.to_device(tch::Device::Cpu))?;
        anyhow::ensure!(global_vlb.len() == k.len(), "{} sequences over the ranks, {} drawn", global_vlb.len(), k.len());
        let sampler = self.sampler.as_mut().expect("a diffusion stage samples k");
        sampler.update(k, &global_vlb);
        let pk = &pk[rows];
        let mut loss = sampler.weighted(&terms.vlb, pk);
        let aux = self.spec.settings.aux_loss_weight;
        if aux > 0.0 {
            loss = loss + sampler.weighted(&terms.x0_ce, pk) * aux;
        }
        let mut m = serde_json::Map::new();
        m.insert("vlb".into(), means[0].into());
        m.insert("x0_ce".into(), means[1].into());
        m.insert("masked_accuracy".into(), means[2].into());
        let applied = self.apply_in(&loss, c)?;
        self.record(applied, m)?;
        Ok(applied.loss)
    }

    /// Scales the gradients to a total norm ≤ grad_clip (when it is > 0); returns the norm before.
    fn clip_gradients(&self) -> f64 {
        let grads: Vec<Tensor> = self.params.iter().map(|(_, p)| p.grad()).filter(|g| g.defined()).collect();
        let total: f64 = grads.iter().map(crate::fused::sum_of_squares).sum::<f64>().sqrt();
        let clip = self.spec.settings.grad_clip;
        if clip > 0.0 && total > clip {
            for g in &grads {
                crate::fused::scale_(g, clip / (total + 1e-6));
            }
        }
        total
    }

    fn checkpoint(&self) -> Result<()> {
        commit::write_tensors(&self.out, self.spec.model_file, self.step, &self.params)?;
        if let Some(ema) = &self.ema {
            commit::write_tensors(&self.out, EMA_FILE, self.step, ema)?;
        }
        commit::write_tensors(&self.out, OPTIMIZER_FILE, self.step, &self.opt.state())?;
        let record = (self.spec.record.write)(self.step, self.sampler.as_ref())?;
        commit::commit(&self.out, self.step, self.spec.record.file, &record)?;
        let (title, fields, log) = &self.spec.curves;
        crate::curves::plot_metrics(&self.out.join("metrics.jsonl"), &self.out.join("curves.png"), title, fields, log)
    }

    /// Ends the stage; a stage of 0 steps still leaves its (initial) weights,
    /// e.g. the randomly initialised p_θ1 of the "without pre-training" baseline.
    pub fn finish(self) -> Result<()> {
        self.bar.finish_and_clear();
        if self.log.is_some() && !self.out.join(self.spec.record.file).exists() {
            self.checkpoint()?;
        }
        Ok(())
    }
}

/// x̃0's argmax accuracy at the positions that x_k masked (`[B, L, N]`
/// logits, `[B, L]` targets and noisy ids). Unmasked positions are left out:
/// they mostly hold x0 already, and counting them makes a model that copies
/// its input look accurate. 0 when nothing is masked.
pub fn masked_accuracy(logits: &Tensor, target: &Tensor, x_k: &Tensor, mask_id: i64) -> f64 {
    let masked = x_k.eq(mask_id);
    let right = logits.argmax(-1, false).eq_tensor(target).logical_and(&masked);
    let n = masked.sum(tch::Kind::Float).double_value(&[]);
    if n == 0.0 {
        0.0
    } else {
        right.sum(tch::Kind::Float).double_value(&[]) / n
    }
}

/// The mean over the ranks of each of `values` (themselves alone when training alone).
pub(crate) fn mean_over_ranks(c: &dyn Collective, values: &[f64], device: tch::Device) -> Result<Vec<f64>> {
    if c.world() == 1 {
        return Ok(values.to_vec());
    }
    let mut t = Tensor::from_slice(values).to_device(device);
    c.all_reduce_sum(&mut t)?;
    Ok(Vec::<f64>::try_from(&(t / c.world() as f64).to_device(tch::Device::Cpu))?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A NaN loss stops training with an error naming it, and the checkpoint
    /// on disk stays the last good one.
    #[test]
    fn a_non_finite_loss_stops_training_and_keeps_the_last_checkpoint() {
        let out = std::env::temp_dir().join(format!("vpdd-stage-nan-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let c = vpdd_config::Config::preset("tiny").unwrap();
        let settings = TrainConfig { steps: 10, checkpoint_every: 1, ..c.finetune.clone() };
        let mut vs = nn::VarStore::new(tch::Device::Cpu);
        let w = vs.root().var("w", &[3], nn::Init::Const(1.0));
        let mut t = StageTrainer::start("test", &mut vs, &out, &settings, serde_json::json!({}), &c.diffusion, false, false).unwrap();
        t.update(&(&w * &w).sum(tch::Kind::Float), serde_json::Map::new()).unwrap();
        let good = std::fs::read(out.join(MODEL_FILE)).unwrap();
        for bad in [f64::NAN, f64::INFINITY] {
            let e = t.update(&((&w * &w).sum(tch::Kind::Float) * bad), serde_json::Map::new()).unwrap_err().to_string();
            assert!(e.contains("the loss is") && e.contains("at step 2") && e.contains("checkpoint of an earlier step is kept"), "{e}");
        }
        assert_eq!(std::fs::read(out.join(MODEL_FILE)).unwrap(), good, "the checkpoint of step 1 was overwritten");
        assert_eq!(read_state(&out).unwrap().step, 1);
        assert!(Vec::<f32>::try_from(&w.detach()).unwrap().iter().all(|v| v.is_finite()), "the weights took the bad step");
        std::fs::remove_dir_all(out).unwrap();
    }

    /// A checkpoint write that fails (here: a folder squats the temporary
    /// file's name, which stops root as well as anyone) ends training with an
    /// error naming the file; the previous checkpoint stays committed, intact
    /// and resumable.
    #[test]
    fn a_failed_checkpoint_write_keeps_the_previous_checkpoint() {
        let out = std::env::temp_dir().join(format!("vpdd-stage-write-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let c = vpdd_config::Config::preset("tiny").unwrap();
        let settings = TrainConfig { steps: 10, checkpoint_every: 1, ..c.finetune.clone() };
        let start = |vs: &mut nn::VarStore, resume: bool| {
            StageTrainer::start("test", vs, &out, &settings, serde_json::json!({}), &c.diffusion, resume, false).unwrap()
        };
        let mut vs = nn::VarStore::new(tch::Device::Cpu);
        let w = vs.root().var("w", &[3], nn::Init::Const(1.0));
        let mut t = start(&mut vs, false);
        let loss = |w: &Tensor| (w * w).sum(tch::Kind::Float);
        t.update(&loss(&w), serde_json::Map::new()).unwrap();
        let good: Vec<Vec<u8>> =
            [MODEL_FILE, EMA_FILE, OPTIMIZER_FILE, STATE_FILE].iter().map(|f| std::fs::read(out.join(f)).unwrap()).collect();
        let squat = out.join(format!(".{MODEL_FILE}.next-2.{}.tmp", std::process::id()));
        std::fs::create_dir_all(squat.join("x")).unwrap();
        let e = format!("{:#}", t.update(&loss(&w), serde_json::Map::new()).unwrap_err());
        assert!(e.contains("model.safetensors.next-2"), "{e}");
        drop(t);
        let now: Vec<Vec<u8>> =
            [MODEL_FILE, EMA_FILE, OPTIMIZER_FILE, STATE_FILE].iter().map(|f| std::fs::read(out.join(f)).unwrap()).collect();
        assert!(now == good, "the checkpoint of step 1 changed");
        std::fs::remove_dir_all(&squat).unwrap();
        let mut vs = nn::VarStore::new(tch::Device::Cpu);
        let w = vs.root().var("w", &[3], nn::Init::Const(0.0));
        let mut t = start(&mut vs, true);
        assert_eq!(t.step, 1, "resumed from the last committed checkpoint");
        t.update(&loss(&w), serde_json::Map::new()).unwrap();
        assert_eq!(read_state(&out).unwrap().step, 2);
        let left: Vec<_> = std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        assert!(left.iter().all(|n| !n.contains(".next-") && !n.ends_with(".tmp")), "{left:?}");
        std::fs::remove_dir_all(out).unwrap();
    }
}
