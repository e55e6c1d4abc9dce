//! `vpdd pretrain` (the paper's Algorithm 1): p_θ1 learns to denoise the
//! future clip h steps after a history clip, from robot and actionless clips
//! alike. Only video positions exist in this stage's sequences, which is the
//! same as masking the action positions out of the loss.

use crate::batches::{all_clips, draw, make_batch, open_tokens, Batch};
use crate::stage::StageTrainer;
use anyhow::{bail, Context, Result};
use serde_json::json;
use std::path::{Path, PathBuf};
use tch::nn;
use tch::Tensor;
use vpdd_config::Config;
use vpdd_diffusion::{Diffusion, ForwardNoise, LossTerms, SeqLayout};
use vpdd_dist::{rank_rows, Collective, Single};
use vpdd_models::soda::Soda;
use vpdd_models::vqvae::TrainedVqVae;
use vpdd_models::VideoDenoiser;
use vpdd_text::Instructions;

pub struct PretrainOptions {
    /// Token datasets: robot demos and (optionally) actionless videos.
    pub tokens: Vec<PathBuf>,
    pub out: PathBuf,
    pub config: Config,
    pub instructions: Instructions,
    pub resume: bool,
    pub progress: bool,
}

/// What p_θ1's weights depend on; a resume, and p_θ2 built on it, must match.
pub fn pretrain_inputs(config: &Config, vqvae_hash: &str, token_hashes: &[String], instructions: &Instructions) -> serde_json::Value {
    let p = &config.pretrain;
    json!({
        "video_model": config.video_model, "grid": config.token_grid(), "diffusion": config.diffusion,
        "vocab": config.vocab(), "future_gap": config.data.future_gap, "vqvae": vqvae_hash, "tokens": token_hashes,
        "language": { "encoder": instructions.encoder, "dim": instructions.dim },
        "train": crate::stage::train_inputs(p), "seed": config.seed,
    })
}

pub fn token_hashes(dirs: &[PathBuf]) -> Result<Vec<String>> {
    dirs.iter()
        .map(|d| {
            let p = d.join("tokens.json");
            Ok(vpdd_config::hash_bytes(&std::fs::read(&p).with_context(|| format!("{}: cannot read", p.display()))?))
        })
        .collect()
}

pub fn diffusion_of(config: &Config) -> Diffusion {
    Diffusion::from_config(config.vocab(), &config.diffusion)
}

/// One loss evaluation of p_θ1 on a batch: (per-sequence loss terms `[B]`, x̃0 argmax accuracy at masked positions).
pub fn video_loss(
    model: &VideoDenoiser,
    d: &Diffusion,
    history: &Tensor,
    future: &Tensor,
    language: &Tensor,
    k: &[usize],
) -> (LossTerms, f64) {
    future_clip_loss(d, future, k, |x_k, kt| model.forward(history, x_k, kt, language).logits)
}

/// The loss of a video model whose x̃0 logits `[B, L, J]` for the noisy
/// future clip x_k `[B, L]` at steps `[B]` are `logits_of(x_k, k)`, on the
/// future clip `future` at steps `k`: (per-sequence loss terms `[B]`, x̃0
/// argmax accuracy at masked positions).
pub fn future_clip_loss(
    d: &Diffusion,
    future: &Tensor,
    k: &[usize],
    logits_of: impl FnOnce(&Tensor, &Tensor) -> Tensor,
) -> (LossTerms, f64) {
    future_clip_loss_with(d, future, k, &d.forward_noise(&future.size(), future.device()), logits_of)
}

/// [`future_clip_loss`] with the forward process's draws given.
pub fn future_clip_loss_with(
    d: &Diffusion,
    future: &Tensor,
    k: &[usize],
    noise: &ForwardNoise,
    logits_of: impl FnOnce(&Tensor, &Tensor) -> Tensor,
) -> (LossTerms, f64) {
    let layout = SeqLayout::new(future.size()[1] as usize, 0);
    let x_k = d.q_sample_with(future, k, noise);
    let kt = vpdd_diffusion::steps_tensor(k, future.device());
    let logits = logits_of(&x_k, &kt);
    let log_x0 = d.log_x0_from_logits(&layout, Some(&logits), None);
    let mask = layout.positions(true, false, future.device());
    let terms = d.loss_terms(&log_x0, future, &x_k, k, &mask);
    let accuracy = crate::stage::masked_accuracy(&logits, future, &x_k, d.vocab.mask() as i64);
    (terms, accuracy)
}

/// Pre-trains p_θ1 over the VQ-VAE's codebook vectors, in `vqvae`'s device.
pub fn pretrain(opts: &PretrainOptions, vqvae: &TrainedVqVae) -> Result<()> {
    let codebook = vqvae.model.codebook.embeddings.detach();
    pretrain_on(opts, &codebook, &vqvae.hash, &vqvae.weights)
}

/// Pre-trains the SODA baseline (`vpdd_models::soda`): its encoder and
/// denoiser end to end with the VLB, on p_θ1's clips, batches and `[pretrain]` schedule.
pub fn pretrain_soda(opts: &PretrainOptions, vqvae: &TrainedVqVae) -> Result<()> {
    let codebook = vqvae.model.codebook.embeddings.detach();
    let build = |vs: &nn::Path| Soda::new(vs, &opts.config, &codebook, opts.instructions.dim);
    let loss = |model: &Soda, d: &Diffusion, batch: &Batch, k: &[usize], noise: &ForwardNoise| {
        future_clip_loss_with(d, &batch.future, k, noise, |x_k, kt| model.forward(&batch.history, x_k, kt, &batch.language))
    };
    train_video_stage(opts, vpdd_models::soda::PRETRAIN_STAGE, &codebook, (&vqvae.hash, &vqvae.weights), build, loss, &Single)
}

/// [`pretrain`] given the codebook `[J, d]` and the hash of the checkpoint it comes from.
pub fn pretrain_on(opts: &PretrainOptions, codebook: &Tensor, vqvae_hash: &str, vqvae_weights: &Path) -> Result<()> {
    pretrain_on_ranks(opts, codebook, vqvae_hash, vqvae_weights, &Single)
}

/// [`pretrain`] as one rank of the data-parallel world `c`.
pub fn pretrain_in(opts: &PretrainOptions, vqvae: &TrainedVqVae, c: &dyn Collective) -> Result<()> {
    let codebook = vqvae.model.codebook.embeddings.detach();
    pretrain_on_ranks(opts, &codebook, &vqvae.hash, &vqvae.weights, c)
}

/// [`pretrain_on`] as one rank of the data-parallel world `c`.
pub fn pretrain_on_ranks(
    opts: &PretrainOptions,
    codebook: &Tensor,
    vqvae_hash: &str,
    vqvae_weights: &Path,
    c: &dyn Collective,
) -> Result<()> {
    let build = |vs: &nn::Path| VideoDenoiser::new(vs, &opts.config, codebook, opts.instructions.dim);
    let loss = |model: &VideoDenoiser, d: &Diffusion, batch: &Batch, k: &[usize], noise: &ForwardNoise| {
        future_clip_loss_with(d, &batch.future, k, noise, |x_k, kt| model.forward(&batch.history, x_k, kt, &batch.language).logits)
    };
    train_video_stage(opts, "pretrain", codebook, (vqvae_hash, vqvae_weights), build, loss, c)
}

/// Trains the video model that `build` makes, by `loss`, as the stage
/// `stage` on the clips of `opts.tokens` (made by the VQ-VAE `vqvae`, its
/// hash and weights file) under `[pretrain]`: p_θ1, and the SODA baseline
/// on the same videos. As one rank of `c`, it trains on its rows of each
/// global batch of `[pretrain] batch_size` sequences: every rank draws the
/// whole batch (its clips, k and the forward noise) from (seed, step) and
/// keeps its rows, so that any number of ranks takes the steps of one
/// process, and a run resumes with another world size.
pub fn train_video_stage<M>(
    opts: &PretrainOptions,
    stage: &str,
    codebook: &Tensor,
    vqvae: (&str, &Path),
    build: impl FnOnce(&nn::Path) -> M,
    loss: impl Fn(&M, &Diffusion, &Batch, &[usize], &ForwardNoise) -> (LossTerms, f64),
    c: &dyn Collective,
) -> Result<()> {
    let cfg = &opts.config;
    let datasets = open_tokens(&opts.tokens, Some(vqvae))?;
    let grid = datasets[0].meta.grid;
    if grid != cfg.token_grid() || codebook.size()[0] != cfg.vqvae.codebook_size as i64 {
        bail!(
            "the tokens have a {grid:?} grid of {} codes; the config expects {:?} of {}",
            codebook.size()[0],
            cfg.token_grid(),
            cfg.vqvae.codebook_size
        );
    }
    let items = all_clips(&datasets, cfg.pretrain.demos_per_task)?;
    if items.is_empty() {
        bail!("the token datasets hold no clip");
    }
    let b = cfg.pretrain.batch_size as usize;
    let rows = rank_rows(b, c.rank(), c.world()).context("[pretrain] batch_size over the data-parallel ranks")?;
    let dev = codebook.device();
    // The initial weights follow from the seed alone, so a run is reproducible
    // and a resumed run continues the one it resumes.
    let mut vs = nn::VarStore::new(dev);
    let model = crate::stage::with_generator(|| {
        tch::manual_seed(cfg.seed as i64);
        build(&vs.root())
    });
    let inputs = pretrain_inputs(cfg, vqvae.0, &token_hashes(&opts.tokens)?, &opts.instructions);
    let progress = opts.progress && c.is_root();
    let mut t = StageTrainer::start_in(c, &mut vs, stage, &cfg.pretrain, &cfg.diffusion, |vs| {
        StageTrainer::start(stage, vs, &opts.out, &cfg.pretrain, inputs, &cfg.diffusion, opts.resume, progress)
    })?;
    let d = diffusion_of(cfg);
    let future_len = cfg.tokens_per_clip() as i64;
    // Matrix products in the config's precision; weights and optimizer stay f32.
    let _precision = vpdd_models::precision::products_in(opts.config.precision);
    while !t.done() {
        let (batch, k, pk, noise) = crate::stage::with_generator(|| -> Result<_> {
            t.seed_step(cfg.seed);
            let drawn = draw(&items, b);
            let (k, pk) = t.sample_k(b);
            let batch = make_batch(&datasets, &drawn[rows.clone()], &opts.instructions, cfg.data.future_gap as usize, 0, &[], None, dev)?;
            let noise = d.forward_noise(&[b as i64, future_len], dev).rows(rows.clone());
            Ok((batch, k, pk, noise))
        })?;
        let (terms, accuracy) = loss(&model, &d, &batch, &k[rows.clone()], &noise);
        t.update_vlb_in(&terms, &k, &pk, rows.clone(), accuracy, c)?;
    }
    t.finish()
}
