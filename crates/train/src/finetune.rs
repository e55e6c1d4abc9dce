//! `vpdd finetune` (the paper's Algorithm 2): p_θ2 learns to denoise the
//! next H actions of robot demos, fed at every diffusion step the hidden
//! states z that the frozen p_θ1 computes on the same noisy sequence.

use crate::batches::{acting_clips, demo_batch, draw, open_tokens, zero_action_bins, Batch, DemoFrames};
use crate::pretrain::{diffusion_of, token_hashes};
use crate::stage::StageTrainer;
use anyhow::{bail, Context, Result};
use serde_json::json;
use std::path::{Path, PathBuf};
use tch::nn;
use tch::{Device, Kind, Tensor};
use vpdd_config::Config;
use vpdd_data::tokens::TokenDataset;
use vpdd_data::ActionTokenizer;
use vpdd_diffusion::{Diffusion, ForwardNoise, LossTerms, SeqLayout};
use vpdd_dist::{rank_rows, Collective, Single};
use vpdd_models::perceiver::load_video_model;
use vpdd_models::{ActionDenoiser, VideoDenoiser};
use vpdd_text::Instructions;

pub struct FinetuneOptions {
    /// Robot demo token datasets (with actions, stride 1).
    pub tokens: Vec<PathBuf>,
    /// The pre-training stage folder (p_θ1).
    pub video_model: PathBuf,
    pub out: PathBuf,
    pub config: Config,
    pub instructions: Instructions,
    pub resume: bool,
    pub progress: bool,
}

/// The action tokenizer shared by the token datasets (`actions.json` of each, all equal).
pub fn shared_action_tokenizer(dirs: &[PathBuf]) -> Result<ActionTokenizer> {
    let mut found: Option<(ActionTokenizer, &Path)> = None;
    for d in dirs {
        let t = ActionTokenizer::load(&d.join("actions.json"))?;
        if let Some((first, where_)) = &found {
            if first.dims != t.dims {
                bail!("{} and {} bin actions differently; encode them with the same --action-tokenizer", where_.display(), d.display());
            }
        } else {
            found = Some((t, d));
        }
    }
    found.map(|f| f.0).context("no token dataset given")
}

/// One loss evaluation of p_θ2 on a robot batch: (per-sequence loss terms
/// over the action positions `[B]`, bin accuracy at masked positions).
pub fn action_loss(video: &VideoDenoiser, action: &ActionDenoiser, d: &Diffusion, batch: &Batch, k: &[usize]) -> (LossTerms, f64) {
    let noise = d.forward_noise(&[batch.future.size()[0], sequence_length(batch)], batch.future.device());
    action_loss_with(video, action, d, batch, k, &noise)
}

/// The tokens of one fine-tuning sequence of `batch`: the future clip's and the actions'.
fn sequence_length(batch: &Batch) -> i64 {
    batch.future.size()[1] + batch.actions.as_ref().expect("robot batches hold actions").size()[1]
}

/// [`action_loss`] given the forward process's draws `noise` (of the
/// sequences `[B, L + A]`): a data-parallel rank passes its rows of the
/// global batch's.
pub fn action_loss_with(
    video: &VideoDenoiser,
    action: &ActionDenoiser,
    d: &Diffusion,
    batch: &Batch,
    k: &[usize],
    noise: &ForwardNoise,
) -> (LossTerms, f64) {
    let Batch { history, future, language, .. } = batch;
    let bins = batch.actions.as_ref().expect("robot batches hold actions");
    let (l, a) = (future.size()[1], bins.size()[1]);
    let x0 = Tensor::cat(&[future.shallow_clone(), bins + d.vocab.video as i64], 1);
    let x_k = d.q_sample_with(&x0, k, noise);
    let kt = vpdd_diffusion::steps_tensor(k, future.device());
    let (z, history_codes) = tch::no_grad(|| video.hidden(history, &x_k.narrow(1, 0, l), &kt, language));
    let x_k_a = x_k.narrow(1, l, a);
    let context =
        action.context(Some(&history_codes), language, proprio_for(action, batch), batch.frame.as_ref(), batch.proprio_kept.as_ref());
    let logits = action.forward_in(&context, &z, &x_k_a, &kt);
    action_vlb(d, batch, &logits, &x_k_a, k)
}

/// The robot's state for `action`, if it takes one.
pub fn proprio_for<'a>(action: &ActionDenoiser, batch: &'a Batch) -> Option<&'a Tensor> {
    if action.proprio_dims() > 0 {
        batch.proprio.as_ref()
    } else {
        None
    }
}

/// p_θ2's loss given its `logits` `[B, A, J*]` for the noisy action tokens
/// `x_k_a` `[B, A]` at steps `k`: (per-sequence loss terms over the action
/// positions `[B]`, bin accuracy at masked positions). VPDD's p_θ2 reads
/// p_θ1's hidden states; a feature baseline's head a frozen encoder's features.
pub fn action_vlb(d: &Diffusion, batch: &Batch, logits: &Tensor, x_k_a: &Tensor, k: &[usize]) -> (LossTerms, f64) {
    let bins = batch.actions.as_ref().expect("robot batches hold actions");
    let layout = SeqLayout::new(0, bins.size()[1] as usize);
    let log_x0 = d.log_x0_from_logits(&layout, None, Some(logits));
    let x0_a = bins + d.vocab.video as i64;
    let terms = d.loss_terms(&log_x0, &x0_a, x_k_a, k, &layout.positions(false, true, bins.device()));
    let accuracy = crate::stage::masked_accuracy(logits, bins, x_k_a, d.vocab.mask() as i64);
    (terms, accuracy)
}

pub fn finetune_inputs(
    config: &Config,
    video_inputs: &serde_json::Value,
    token_hashes: &[String],
    tokenizer: &ActionTokenizer,
    proprio_dims: u32,
) -> serde_json::Value {
    let f = &config.finetune;
    let mut inputs = json!({
        "action_model": config.action_model, "actions": config.actions, "video_model_inputs": video_inputs,
        "tokens": token_hashes, "action_tokenizer": tokenizer,
        "train": crate::stage::train_inputs(f), "seed": config.seed,
    });
    // Only when used, so that checkpoints made before proprioception existed still match.
    if proprio_dims > 0 {
        inputs["proprio_dims"] = json!(proprio_dims);
    }
    vpdd_models::gpt2::record_acting_config(&mut inputs, config);
    inputs
}

/// The proprioceptive values per step that p_θ2 of `config` takes from
/// `datasets`: 0 when `action_model.proprio` is off; an error when it is on
/// and a dataset has none or they disagree.
pub fn proprio_dims_of(config: &Config, datasets: &[TokenDataset]) -> Result<u32> {
    if !config.action_model.proprio {
        return Ok(0);
    }
    let dims = datasets.first().map_or(0, |d| d.meta.proprio_dims);
    for d in datasets {
        if d.meta.proprio_dims == 0 {
            bail!(
                "action_model.proprio is on, but token dataset {} holds no proprioception; collect the demos again \
                 with this vpdd (it records the robot's state) and re-encode them",
                d.dir.display()
            );
        }
        if d.meta.proprio_dims != dims {
            bail!("token datasets hold {dims} and {} proprioceptive values per step ({})", d.meta.proprio_dims, d.dir.display());
        }
    }
    Ok(dims)
}

/// Mean and std `[P]` of the proprioception over every action step of the
/// episodes of `datasets` that fine-tuning uses (`demos_per_task`).
pub fn proprio_stats(datasets: &[TokenDataset], dims: usize, demos_per_task: Option<u32>) -> Result<(Tensor, Tensor)> {
    let mut rows = Vec::new();
    for d in datasets {
        for e in crate::batches::used_episodes(d, demos_per_task)? {
            rows.extend(d.proprio(e)?);
        }
    }
    if rows.is_empty() {
        bail!("the token datasets hold no proprioceptive row");
    }
    let t = Tensor::from_slice(&rows).view([-1, dims as i64]);
    Ok((t.mean_dim(0, false, tch::Kind::Float), t.std_dim(0, false, false)))
}

/// What an action model trains on from robot demo tokens: their shared
/// action tokenizer, every acting step of the demos used, the bins that pad
/// a plan past an episode's end, and the robot state's size (0: none used).
pub struct DemoSteps {
    pub tokenizer: ActionTokenizer,
    pub items: Vec<crate::batches::Item>,
    pub pad: Vec<u16>,
    pub proprio_dims: u32,
}

/// The [`DemoSteps`] of the token datasets `datasets` (opened from `dirs`) under `c`.
pub fn demo_steps(c: &Config, dirs: &[PathBuf], datasets: &[TokenDataset]) -> Result<DemoSteps> {
    let tokenizer = shared_action_tokenizer(dirs)?;
    // The policy will fill its history as the config says: the demos' first clips must have been cut the same way.
    if let Some(ds) = datasets.iter().find(|d| d.meta.layout.fill != c.data.history_fill) {
        bail!(
            "token dataset {} was encoded with data.history_fill = \"{}\" and this config has \"{}\"; encode the demos again",
            ds.dir.display(),
            ds.meta.layout.fill.name(),
            c.data.history_fill.name()
        );
    }
    let items = acting_clips(datasets, c.finetune.demos_per_task)?;
    if items.is_empty() {
        bail!("the token datasets hold no action step");
    }
    let pad = zero_action_bins(&tokenizer)?;
    let proprio_dims = proprio_dims_of(c, datasets)?;
    Ok(DemoSteps { tokenizer, items, pad, proprio_dims })
}

pub fn finetune(opts: &FinetuneOptions) -> Result<()> {
    finetune_in(opts, &Single, vpdd_models::vqvae::device(&opts.config))
}

/// [`finetune`] as one rank of the data-parallel world `c`, on `dev`, the
/// way [`crate::pretrain::train_video_stage`] trains p_θ1: `[finetune]
/// batch_size` is the global batch; every rank draws all of it (its demo
/// steps, k and the forward noise) from (seed, step) and keeps its rows, so
/// that any number of ranks takes the steps of one process and a run
/// resumes with another world size. Rank 0 alone writes the folder.
pub fn finetune_in(opts: &FinetuneOptions, c: &dyn Collective, dev: Device) -> Result<()> {
    let cfg = &opts.config;
    // Building p_θ1 before its weights load draws from torch's generator:
    // alone, so that ranks that are threads do not shift each other's draws.
    let (_video_vs, video, video_inputs) = crate::stage::with_generator(|| load_video_model(&opts.video_model, cfg, dev, true))?;
    let vqvae_hash = video_inputs["vqvae"].as_str().unwrap_or_default().to_string();
    let datasets = open_tokens(&opts.tokens, Some((&vqvae_hash, &opts.video_model.join("state.json"))))?;
    if video_inputs["language"]["encoder"] != json!(opts.instructions.encoder) {
        bail!(
            "p_θ1 in {} was trained on instructions embedded by {}, not by {}",
            opts.video_model.display(),
            video_inputs["language"]["encoder"],
            opts.instructions.encoder
        );
    }
    let DemoSteps { tokenizer, items, pad, proprio_dims } = demo_steps(cfg, &opts.tokens, &datasets)?;
    let frames = (cfg.action_model.frame_keypoints > 0).then(|| DemoFrames::load(&datasets)).transpose()?;
    let b = cfg.finetune.batch_size as usize;
    let rows = rank_rows(b, c.rank(), c.world()).context("[finetune] batch_size over the data-parallel ranks")?;
    // The initial weights follow from the seed alone, so a run is reproducible
    // and a resumed run continues the one it resumes.
    let mut vs = nn::VarStore::new(dev);
    let model = crate::stage::with_generator(|| {
        tch::manual_seed(cfg.seed as i64);
        ActionDenoiser::new(&vs.root(), cfg, video.width(), opts.instructions.dim, proprio_dims as i64)
    });
    if proprio_dims > 0 {
        // Before the trainer copies the weights into the EMA, which keeps these constants.
        let (mean, std) = proprio_stats(&datasets, proprio_dims as usize, cfg.finetune.demos_per_task)?;
        model.set_proprio_stats(&mean.to_device(dev), &std.to_device(dev));
    }
    let inputs = finetune_inputs(cfg, &video_inputs, &token_hashes(&opts.tokens)?, &tokenizer, proprio_dims);
    let progress = opts.progress && c.is_root();
    let mut t = StageTrainer::start_in(c, &mut vs, "finetune", &cfg.finetune, &cfg.diffusion, |vs| {
        StageTrainer::start("finetune", vs, &opts.out, &cfg.finetune, inputs, &cfg.diffusion, opts.resume, progress)
    })?;
    if c.is_root() {
        tokenizer.save(&opts.out.join("actions.json"))?;
    }
    let d = diffusion_of(cfg);
    let length = (cfg.tokens_per_clip() + cfg.action_tokens()) as i64;
    // Matrix products in the config's precision; weights and optimizer stay f32.
    let _precision = vpdd_models::precision::products_in(cfg.precision);
    while !t.done() {
        let dropout = cfg.action_model.proprio_dropout;
        let (drawn, k, pk, noise, kept) = crate::stage::with_generator(|| {
            t.seed_step(cfg.seed);
            let drawn = draw(&items, b);
            let (k, pk) = t.sample_k(b);
            let noise = d.forward_noise(&[b as i64, length], dev).rows(rows.clone());
            // Drawn only when on, so that runs without it take the draws they always took.
            let kept = (dropout > 0.0).then(|| Tensor::rand([b as i64], (Kind::Float, Device::Cpu)).ge(dropout).to_kind(Kind::Float));
            (drawn, k, pk, noise, kept)
        });
        let mut batch = demo_batch(cfg, &datasets, &drawn[rows.clone()], &opts.instructions, &pad, frames.as_ref(), dev)?;
        batch.proprio_kept = kept.map(|k| k.narrow(0, rows.start as i64, rows.len() as i64).to_device(dev));
        let (terms, accuracy) = action_loss_with(&video, &model, &d, &batch, &k[rows.clone()], &noise);
        t.update_vlb_in(&terms, &k, &pk, rows.clone(), accuracy, c)?;
    }
    t.finish()
}
