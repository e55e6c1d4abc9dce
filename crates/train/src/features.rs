//! `vpdd baseline features train`: the R3M-Diffusion and VC-1-Diffusion
//! baselines (`vpdd_models::feature_head`), p_θ2's action denoiser trained
//! on the same robot demos and the same `[finetune]` schedule, with z the
//! frozen encoder's features of the history clip's frames instead of p_θ1's
//! hidden states. The encoder is frozen, so every demo frame's feature is
//! computed once before training. Features are of the demos' own frames:
//! the shifted copies of random-shift augmentation reuse their source's.

use crate::batches::{demo_batch, draw, open_tokens, Batch, DemoFrames, Item};
use crate::finetune::{action_vlb, demo_steps, proprio_for, proprio_stats, DemoSteps};
use crate::pretrain::{diffusion_of, token_hashes};
use crate::stage::StageTrainer;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use std::collections::HashMap;
use std::path::PathBuf;
use tch::{nn, Device, Kind, Tensor};
use vpdd_config::Config;
use vpdd_data::tokens::TokenDataset;
use vpdd_diffusion::{Diffusion, LossTerms};
use vpdd_models::feature_head::{feature_head_config, EncoderKind, FEATURE_BATCH, STAGE};
use vpdd_models::released::{features_of_frames, FrameFeatures};
use vpdd_models::ActionDenoiser;
use vpdd_text::Instructions;

pub struct FeatureOptions<'a> {
    /// Robot demo token datasets (with actions, stride 1); their frames are
    /// read from the episode datasets they were encoded from.
    pub tokens: Vec<PathBuf>,
    pub encoder: EncoderKind,
    /// The converted weights `encoder` was loaded from (hashed into the stage's inputs).
    pub weights: PathBuf,
    pub features: &'a dyn FrameFeatures,
    pub out: PathBuf,
    pub config: Config,
    pub instructions: Instructions,
    pub resume: bool,
    pub progress: bool,
}

/// The frozen encoder's feature of every frame of the demos the items come
/// from, `[frames, F]` per (dataset, source episode), on the CPU, and that
/// of the blank frame that pads a history clip before an episode's start.
pub struct DemoFeatures {
    episodes: HashMap<(usize, u32), Tensor>,
    blank: Tensor,
}

impl DemoFeatures {
    pub fn compute(
        encoder: &dyn FrameFeatures,
        frames: &DemoFrames,
        datasets: &[TokenDataset],
        items: &[Item],
        progress: bool,
    ) -> Result<Self> {
        if frames.views() != 1 {
            bail!("the feature baselines encode one camera's frames; these demos have {} views per step", frames.views());
        }
        let size = frames.size() as i64;
        let mut sources: Vec<(usize, u32)> =
            items.iter().map(|it| (it.dataset, datasets[it.dataset].meta.episodes[it.episode].source_episode)).collect();
        sources.sort_unstable();
        sources.dedup();
        let total: usize = sources.iter().map(|&(d, s)| frames.source_frames(d, s).map_or(0, |f| f.len() / frames.frame_bytes())).sum();
        let bar = if progress { ProgressBar::new(total as u64) } else { ProgressBar::hidden() };
        bar.set_style(ProgressStyle::with_template("features [{bar:30}] {pos}/{len} frames ({per_sec}, eta {eta})")?.progress_chars("=> "));
        let mut episodes = HashMap::new();
        for (d, s) in sources {
            let bytes = frames.source_frames(d, s)?;
            let n = (bytes.len() / frames.frame_bytes()) as i64;
            let x = Tensor::from_slice(bytes).view([n, size, size, 3]);
            episodes.insert((d, s), features_of_frames(encoder, &x, FEATURE_BATCH).to_device(Device::Cpu));
            bar.inc(n as u64);
        }
        bar.finish_and_clear();
        let blank =
            features_of_frames(encoder, &Tensor::zeros([1, size, size, 3], (Kind::Uint8, Device::Cpu)), 1).to_device(Device::Cpu).get(0);
        Ok(Self { episodes, blank })
    }

    /// z `[B, T, F]` of the items' history clips (T = `clip_frames`, the
    /// last being the frame the action is taken at).
    pub fn history(&self, datasets: &[TokenDataset], items: &[Item], clip_frames: usize, device: Device) -> Result<Tensor> {
        let mut rows = Vec::with_capacity(items.len() * clip_frames);
        for it in items {
            let source = datasets[it.dataset].meta.episodes[it.episode].source_episode;
            let f = self.episodes.get(&(it.dataset, source)).context("an item whose episode's features were not computed")?;
            for i in 0..clip_frames {
                // Acting clip c ends at frame c; frames before the start are blank.
                rows.push(match (it.clip + i + 1).checked_sub(clip_frames) {
                    Some(frame) if (frame as i64) < f.size()[0] => f.get(frame as i64),
                    Some(_) => bail!("a clip past its episode's frames"),
                    None => self.blank.shallow_clone(),
                });
            }
        }
        Ok(Tensor::stack(&rows, 0).view([items.len() as i64, clip_frames as i64, -1]).to_device(device))
    }
}

/// The loss of a feature head on a robot batch whose history features are `z`.
pub fn feature_action_loss(head: &ActionDenoiser, d: &Diffusion, batch: &Batch, z: &Tensor, k: &[usize]) -> (LossTerms, f64) {
    let bins = batch.actions.as_ref().expect("robot batches hold actions");
    let x_k = d.q_sample(&(bins + d.vocab.video as i64), k);
    let kt = vpdd_diffusion::steps_tensor(k, bins.device());
    let logits = head.forward(z, None, &x_k, &kt, &batch.language, proprio_for(head, batch), batch.frame.as_ref());
    action_vlb(d, batch, &logits, &x_k, k)
}

pub fn train_feature_head(opts: &FeatureOptions) -> Result<()> {
    let c = &opts.config;
    let dev = vpdd_models::vqvae::device(c);
    let datasets = open_tokens(&opts.tokens, None)?;
    let DemoSteps { tokenizer, items, pad, proprio_dims } = demo_steps(c, &opts.tokens, &datasets)?;
    let frames = DemoFrames::load(&datasets)?;
    let features = DemoFeatures::compute(opts.features, &frames, &datasets, &items, opts.progress)?;
    tch::manual_seed(c.seed as i64);
    let mut vs = nn::VarStore::new(dev);
    let head = ActionDenoiser::new(&vs.root(), feature_head_config(c), opts.features.dim(), opts.instructions.dim, proprio_dims as i64);
    if proprio_dims > 0 {
        let (mean, std) = proprio_stats(&datasets, proprio_dims as usize, c.finetune.demos_per_task)?;
        head.set_proprio_stats(&mean.to_device(dev), &std.to_device(dev));
    }
    let weights = std::fs::read(&opts.weights).with_context(|| format!("reading {}", opts.weights.display()))?;
    let inputs = json!({
        "baseline": opts.encoder.baseline(),
        "encoder": { "kind": opts.encoder, "weights": vpdd_config::hash_bytes(&weights), "dim": opts.features.dim() },
        "action_model": c.action_model, "actions": c.actions, "clip_frames": c.data.clip_frames,
        "tokens": token_hashes(&opts.tokens)?, "action_tokenizer": tokenizer,
        "language": { "encoder": opts.instructions.encoder, "dim": opts.instructions.dim },
        "proprio_dims": proprio_dims, "train": crate::stage::train_inputs(&c.finetune), "seed": c.seed,
    });
    let mut t = StageTrainer::start(STAGE, &mut vs, &opts.out, &c.finetune, inputs, &c.diffusion, opts.resume, opts.progress)?;
    tokenizer.save(&opts.out.join("actions.json"))?;
    let d = diffusion_of(c);
    let b = c.finetune.batch_size as usize;
    let keypoint_frames = head.takes_frames().then_some(&frames);
    let _precision = vpdd_models::precision::products_in(c.precision);
    while !t.done() {
        t.seed_step(c.seed);
        let drawn = draw(&items, b);
        let batch = demo_batch(c, &datasets, &drawn, &opts.instructions, &pad, keypoint_frames, dev)?;
        let z = features.history(&datasets, &drawn, c.data.clip_frames as usize, dev)?;
        let (k, pk) = t.sample_k(b);
        let (terms, accuracy) = feature_action_loss(&head, &d, &batch, &z, &k);
        t.update_vlb(&terms, &k, &pk, accuracy)?;
    }
    t.finish()
}
