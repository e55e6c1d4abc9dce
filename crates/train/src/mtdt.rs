//! `vpdd baseline mtdt train`: Video-MTDT (`vpdd_models::mtdt`), the paper's
//! Decision Transformer baseline, trained by behaviour cloning on the same
//! robot demos' tokens as p_θ2: the cross-entropy of each of the next H
//! steps' action tokens given the history clip and the tokens before it.
//! The same batches (history clip, action bins, robot state), the same
//! `[finetune]` schedule and the same checkpoints and resume as fine-tuning.

use crate::batches::{demo_batch, draw, open_tokens, Batch};
use crate::finetune::{demo_steps, proprio_stats, DemoSteps};
use crate::pretrain::token_hashes;
use crate::stage::StageTrainer;
use anyhow::Result;
use serde_json::json;
use std::path::PathBuf;
use tch::{nn, Kind, Tensor};
use vpdd_config::Config;
use vpdd_models::mtdt::{VideoMtdt, STAGE};
use vpdd_models::vqvae::TrainedVqVae;
use vpdd_text::Instructions;

pub struct MtdtOptions<'a> {
    /// Robot demo token datasets (with actions, stride 1).
    pub tokens: Vec<PathBuf>,
    /// The VQ-VAE the tokens were encoded with (its code vectors embed the history).
    pub vqvae: &'a TrainedVqVae,
    pub out: PathBuf,
    pub config: Config,
    pub instructions: Instructions,
    pub resume: bool,
    pub progress: bool,
}

/// What Video-MTDT's weights depend on; a resume, and a policy loading them, must match.
pub fn mtdt_inputs(
    c: &Config,
    vqvae_hash: &str,
    token_hashes: &[String],
    instructions: &Instructions,
    proprio_dims: u32,
) -> serde_json::Value {
    let mut inputs = json!({
        "baseline": "video-mtdt", "action_model": c.action_model, "actions": c.actions, "grid": c.token_grid(),
        "vqvae": vqvae_hash, "tokens": token_hashes, "language": { "encoder": instructions.encoder, "dim": instructions.dim },
        "proprio_dims": proprio_dims, "train": crate::stage::train_inputs(&c.finetune), "seed": c.seed,
    });
    vpdd_models::gpt2::record_acting_config(&mut inputs, c);
    inputs
}

/// The behaviour-cloning loss on a robot batch (mean cross-entropy over the
/// H·D action tokens, each given the ones before it) and the share of
/// tokens whose most likely bin is the demo's.
pub fn bc_loss(model: &VideoMtdt, batch: &Batch) -> (Tensor, f64) {
    let bins = batch.actions.as_ref().expect("robot batches hold actions");
    let a = bins.size()[1];
    let proprio = if model.proprio_dims() > 0 { batch.proprio.as_ref() } else { None };
    let logits = model.forward(&batch.history, &bins.narrow(1, 0, a - 1), &batch.language, proprio);
    let classes = logits.size()[2];
    let loss = logits.view([-1, classes]).cross_entropy_for_logits(&bins.view([-1]));
    let accuracy = logits.argmax(-1, false).eq_tensor(bins).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
    (loss, accuracy)
}

pub fn train_mtdt(opts: &MtdtOptions) -> Result<()> {
    let c = &opts.config;
    let dev = opts.vqvae.vs.device();
    let datasets = open_tokens(&opts.tokens, Some((&opts.vqvae.hash, &opts.vqvae.weights)))?;
    let DemoSteps { tokenizer, items, pad, proprio_dims } = demo_steps(c, &opts.tokens, &datasets)?;
    tch::manual_seed(c.seed as i64);
    let mut vs = nn::VarStore::new(dev);
    let codebook = opts.vqvae.model.codebook.embeddings.detach();
    let model = VideoMtdt::new(&vs.root(), c, &codebook, opts.instructions.dim, proprio_dims as i64);
    if proprio_dims > 0 {
        let (mean, std) = proprio_stats(&datasets, proprio_dims as usize, c.finetune.demos_per_task)?;
        model.set_proprio_stats(&mean.to_device(dev), &std.to_device(dev));
    }
    let inputs = mtdt_inputs(c, &opts.vqvae.hash, &token_hashes(&opts.tokens)?, &opts.instructions, proprio_dims);
    let mut t = StageTrainer::start_supervised(STAGE, &mut vs, &opts.out, &c.finetune, inputs, opts.resume, opts.progress)?;
    tokenizer.save(&opts.out.join("actions.json"))?;
    let b = c.finetune.batch_size as usize;
    let _precision = vpdd_models::precision::products_in(c.precision);
    while !t.done() {
        t.seed_step(c.seed);
        let batch = demo_batch(c, &datasets, &draw(&items, b), &opts.instructions, &pad, None, dev)?;
        let (loss, accuracy) = bc_loss(&model, &batch);
        let mut metrics = serde_json::Map::new();
        metrics.insert("accuracy".into(), accuracy.into());
        t.update(&loss, metrics)?;
    }
    t.finish()
}
