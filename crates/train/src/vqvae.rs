//! `vpdd vqvae train`: the VQ-VAE on one or more clip datasets.

use crate::stage::{LoopSpec, ResumePoint, StageRecordFile, StageTrainer};
use anyhow::{bail, Context, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use tch::nn;
use tch::{Kind, Tensor};
use vpdd_config::{Config, HistoryFill, TrainConfig, VqVaeConfig};
use vpdd_data::clips::{load_clip, psnr_of_mse, split_clips, ClipRef};
use vpdd_data::EpisodeDataset;
use vpdd_dist::{rank_rows, Collective, Single};
use vpdd_models::vqvae::{device, meta_path, read_meta, PoolDraws, VqVaeCheckpoint, META_FILE, WEIGHTS_FILE};
use vpdd_models::VqVae;

#[derive(Debug, Clone)]
pub struct VqVaeTrain {
    pub datasets: Vec<PathBuf>,
    pub out: PathBuf,
    pub config: Config,
    /// Continue from the checkpoint in `out` instead of refusing it.
    pub resume: bool,
    /// Fraction of episodes held out for evaluation.
    pub held_out: f64,
    pub eval_every: u64,
    pub checkpoint_every: u64,
    pub progress: bool,
}

/// What a VQ-VAE's weights depend on: the clip datasets (hashes of their
/// meta.json, which lists every episode), the [vqvae] settings but the step
/// count, the clip shape, the held-out fraction and the seed. A checkpoint is
/// resumed, or taken as done, only with the same.
pub fn vqvae_inputs(config: &Config, datasets: &[PathBuf], held_out: f64) -> Result<serde_json::Value> {
    let hashes = datasets.iter().map(|d| crate::encode::source_hash(d)).collect::<Result<Vec<_>>>()?;
    let mut vqvae = serde_json::to_value(&config.vqvae)?;
    vqvae.as_object_mut().map(|o| o.remove("steps"));
    let mut inputs = serde_json::json!({
        "datasets": hashes, "vqvae": vqvae, "frame_size": config.data.frame_size, "clip_frames": config.data.clip_frames,
        "held_out": held_out, "seed": config.seed, "precision": config.precision,
    });
    // Named only for several views, so that one-view checkpoints keep their inputs.
    if config.data.views() > 1 {
        inputs["cameras"] = serde_json::json!(config.data.cameras());
    }
    // Named only when not zeros, for the same reason.
    if !config.data.history_fill.is_zeros() {
        inputs["history_fill"] = serde_json::json!(config.data.history_fill);
    }
    Ok(inputs)
}

#[derive(Debug, Clone, Serialize)]
pub struct Metrics {
    pub step: u64,
    pub loss: f64,
    pub mse: f64,
    pub psnr: f64,
    pub perplexity: f64,
    pub codes_used: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub held_out_psnr: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub held_out_codes_used: Option<f64>,
}

/// Whether weights of one config fit the model of the other (the training
/// settings — steps, lr, batch — may differ between runs).
pub fn same_architecture(a: &VqVaeConfig, b: &VqVaeConfig) -> bool {
    (a.codebook_size, a.code_dim, a.hidden, a.res_blocks, a.downsample)
        == (b.codebook_size, b.code_dim, b.hidden, b.res_blocks, b.downsample)
}

/// The clips' frames as the VQ-VAE's input, every view a clip of its own;
/// `shape` is (view size, views).
fn batch(datasets: &[EpisodeDataset], clips: &[ClipRef], frames: usize, fill: HistoryFill, shape: (i64, i64)) -> Result<Tensor> {
    let mut bytes = Vec::new();
    for &c in clips {
        bytes.extend(load_clip(datasets, c, frames, fill)?);
    }
    Ok(vpdd_models::vqvae::clips_to_tensor(&bytes, clips.len() as i64, frames as i64, shape.0, shape.1))
}

/// Mean MSE and the fraction of codes used over (up to 64 of) the held-out clips.
fn evaluate(
    model: &mut VqVae,
    datasets: &[EpisodeDataset],
    clips: &[ClipRef],
    frames: usize,
    fill: HistoryFill,
    shape: (i64, i64),
    dev: tch::Device,
) -> Result<(f64, f64)> {
    let _guard = tch::no_grad_guard();
    // Measured in f32 whatever the training's precision, so that PSNRs compare.
    let _f32 = vpdd_models::precision::products_in(vpdd_config::Precision::F32);
    let every = clips.len().div_ceil(64).max(1);
    let picked: Vec<ClipRef> = clips.iter().step_by(every).copied().collect();
    let mut sum = 0.0;
    let mut used = vec![false; model.codebook.size() as usize];
    for chunk in picked.chunks(16) {
        let out = model.forward(&batch(datasets, chunk, frames, fill, shape)?.to_device(dev), false)?;
        sum += out.mse.double_value(&[]) * chunk.len() as f64;
        for c in Vec::<i64>::try_from(out.codes.flatten(0, -1))? {
            used[c as usize] = true;
        }
    }
    Ok((sum / picked.len() as f64, used.iter().filter(|&&u| u).count() as f64 / used.len() as f64))
}

/// Where training in `opts.out` resumes: nowhere for a new folder; the
/// checkpoint's step when `--resume` is given and it was made from `inputs`
/// with this architecture; an error otherwise.
fn resume_point(opts: &VqVaeTrain, inputs: &serde_json::Value) -> Result<Option<ResumePoint>> {
    let c = &opts.config;
    if meta_path(&opts.out).exists() {
        if !opts.resume {
            bail!("{} already holds a VQ-VAE checkpoint; pass --resume to continue it or choose another --out", opts.out.display());
        }
        let text = std::fs::read_to_string(meta_path(&opts.out))?;
        let meta: VqVaeCheckpoint = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a VQ-VAE checkpoint description", meta_path(&opts.out).display()))?;
        if !same_architecture(&meta.vqvae, &c.vqvae)
            || meta.data.frame_size != c.data.frame_size
            || meta.data.clip_frames != c.data.clip_frames
            || meta.data.views() != c.data.views()
        {
            bail!(
                "the checkpoint in {} was made with another [vqvae] / frame size / clip length / data.cameras config; it cannot be resumed with this one",
                opts.out.display()
            );
        }
        if &meta.inputs != inputs {
            bail!(
                "the checkpoint in {} was trained on other clips or settings ({}); it cannot be resumed with these ({inputs})",
                opts.out.display(),
                meta.inputs
            );
        }
        return Ok(Some(ResumePoint { step: meta.step, sampler: None }));
    }
    Ok(None)
}

/// The stage loop of the VQ-VAE: Adam at a constant rate, no clipping or
/// weight EMA (the codebook's own EMA is in the model), `vqvae.json` as the record.
fn loop_spec(c: &Config, checkpoint_every: u64, inputs: serde_json::Value) -> LoopSpec {
    let (data, vqvae) = (c.data.clone(), c.vqvae.clone());
    LoopSpec {
        name: "vqvae".into(),
        settings: TrainConfig {
            batch_size: c.vqvae.batch_size,
            lr: c.vqvae.lr,
            steps: c.vqvae.steps,
            ema: 0.0,
            grad_clip: 0.0,
            checkpoint_every,
            lr_schedule: Default::default(),
            warmup_steps: 0,
            demos_per_task: None,
            aux_loss_weight: 0.0,
        },
        model_file: WEIGHTS_FILE,
        ema: false,
        sampler: None,
        record: StageRecordFile {
            file: META_FILE,
            write: Box::new(move |step, _| {
                let meta = VqVaeCheckpoint { step, data: data.clone(), vqvae: vqvae.clone(), inputs: inputs.clone() };
                Ok(serde_json::to_string_pretty(&meta)?.into_bytes())
            }),
        },
        curves: (format!("VQ-VAE `{}`", c.name), vec!["loss", "psnr", "held_out_psnr", "held_out_codes_used"], vec!["loss"]),
    }
}

pub fn train_vqvae(opts: &VqVaeTrain) -> Result<Metrics> {
    train_vqvae_in(opts, &Single, device(&opts.config))
}

/// [`train_vqvae`] as one rank of the data-parallel world `c`, on `dev`:
/// `[vqvae] batch_size` is the global batch; every rank draws all of it
/// (its clips and the codebook's restart pool) from (seed, step) and keeps
/// its rows; the gradients are averaged and the codebook learns from the
/// whole batch ([`VqVae::forward_in`]); batch norm normalises by each rank's
/// rows and its running statistics are averaged over the ranks after every
/// step. Rank 0 alone evaluates the held-out clips and writes the folder;
/// every rank returns its last metrics.
pub fn train_vqvae_in(opts: &VqVaeTrain, c: &dyn Collective, dev: tch::Device) -> Result<Metrics> {
    let cfg = &opts.config;
    // Matrix products in the config's precision; weights and optimizer stay f32.
    let _precision = vpdd_models::precision::products_in(cfg.precision);
    let datasets: Vec<EpisodeDataset> = opts.datasets.iter().map(|d| EpisodeDataset::open(d)).collect::<Result<_, _>>()?;
    if datasets.is_empty() {
        bail!("no clip dataset given");
    }
    for ds in &datasets {
        ds.require_frames(&cfg.data)?;
    }
    let frames = cfg.data.clip_frames as usize;
    let shape = (cfg.data.frame_size as i64, cfg.data.views() as i64);
    let (train, held) = split_clips(&datasets, frames, 1, opts.held_out);
    if train.is_empty() {
        bail!("the datasets hold no clip of {frames} frames to train on");
    }
    let b = cfg.vqvae.batch_size as usize;
    let rows = rank_rows(b, c.rank(), c.world()).context("[vqvae] batch_size over the data-parallel ranks")?;
    let mut vs = nn::VarStore::new(dev);
    // The initial weights follow from the seed alone (see `stage`).
    let mut model = crate::stage::with_generator(|| {
        tch::manual_seed(cfg.seed as i64);
        VqVae::new(&vs.root(), cfg)
    });
    let inputs = vqvae_inputs(cfg, &opts.datasets, opts.held_out)?;
    let total = cfg.vqvae.steps;
    let replica = || loop_spec(cfg, opts.checkpoint_every, serde_json::Value::Null);
    let mut t = StageTrainer::join(c, &mut vs, "vqvae", replica, |vs| {
        let resume = resume_point(opts, &inputs)?;
        StageTrainer::open(loop_spec(cfg, opts.checkpoint_every, inputs.clone()), vs, &opts.out, resume, opts.progress && c.is_root())
    })?;
    let batch_norm = batch_norm_statistics(&vs);
    // The encoder outputs of one global batch: a code vector per token of each clip.
    let pool_rows = (b * cfg.tokens_per_clip() as usize) as i64;
    let mut last = None;
    while !t.done() {
        let (picked, draws) = crate::stage::with_generator(|| -> Result<_> {
            t.seed_step(cfg.seed);
            let idx = Vec::<i64>::try_from(Tensor::randint(train.len() as i64, [b as i64], (Kind::Int64, tch::Device::Cpu)))?;
            let draws = PoolDraws::draw(pool_rows, cfg.vqvae.code_dim as i64, cfg.vqvae.codebook_size as i64, dev);
            Ok((idx[rows.clone()].iter().map(|&i| train[i as usize]).collect::<Vec<ClipRef>>(), draws))
        })?;
        let x = batch(&datasets, &picked, frames, cfg.data.history_fill, shape)?.to_device(dev);
        let out = model.forward_in(&x, true, c, Some(&draws))?;
        let applied = t.apply_in(&out.loss, c)?;
        average_over_ranks(&batch_norm, c)?;
        let step = t.step;
        let mse = crate::stage::mean_over_ranks(c, &[out.mse.double_value(&[])], dev)?[0];
        let mut m = Metrics {
            step,
            loss: applied.loss,
            mse,
            psnr: psnr_of_mse(mse, 1.0),
            // of this rank's rows (the logged ones, rank 0's)
            perplexity: out.perplexity,
            codes_used: out.used,
            held_out_psnr: None,
            held_out_codes_used: None,
        };
        if c.is_root() && !held.is_empty() && (step % opts.eval_every == 0 || step == total) {
            let (mse, used) = evaluate(&mut model, &datasets, &held, frames, cfg.data.history_fill, shape, dev)?;
            m.held_out_psnr = Some(psnr_of_mse(mse, 1.0));
            m.held_out_codes_used = Some(used);
        }
        let serde_json::Value::Object(row) = serde_json::to_value(&m)? else { unreachable!("metrics serialise to an object") };
        t.record(applied, row)?;
        last = Some(m);
    }
    let step = t.step;
    t.finish()?;
    last.ok_or_else(|| anyhow::anyhow!("the checkpoint in {} is already at step {step} of {total}", opts.out.display()))
}

/// Batch norm's running means and variances in `vs`.
fn batch_norm_statistics(vs: &nn::VarStore) -> Vec<Tensor> {
    vpdd_models::checkpoint::named_variables(vs)
        .into_iter()
        .filter(|(n, _)| n.ends_with("running_mean") || n.ends_with("running_var"))
        .map(|(_, t)| t)
        .collect()
}

/// Replaces each of `buffers` by its mean over the ranks of `c`.
fn average_over_ranks(buffers: &[Tensor], c: &dyn Collective) -> Result<()> {
    if c.world() == 1 {
        return Ok(());
    }
    tch::no_grad(|| {
        for b in buffers {
            let mut v = b.detach();
            c.all_reduce_sum(&mut v)?;
            let _ = v.g_mul_scalar_(1.0 / c.world() as f64);
        }
        Ok(())
    })
}

/// Whether `dir` holds a VQ-VAE trained to `config.vqvae.steps` from `inputs` ([`vqvae_inputs`]).
pub fn is_complete(dir: &Path, config: &Config, inputs: &serde_json::Value) -> bool {
    read_meta(dir).is_some_and(|m| {
        m.step >= config.vqvae.steps && &m.inputs == inputs && vpdd_models::checkpoint::committed_file(dir, m.step, WEIGHTS_FILE).is_file()
    })
}

/// Whether `dir` holds a VQ-VAE checkpoint that training from `inputs` could
/// not continue (made from other clips or settings).
pub fn is_stale(dir: &Path, inputs: &serde_json::Value) -> bool {
    meta_path(dir).exists() && read_meta(dir).is_none_or(|m| &m.inputs != inputs)
}
