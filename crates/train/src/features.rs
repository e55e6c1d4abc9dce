//! `vpdd baseline features train` and `vpdd baseline soda train`: p_θ2's
//! action denoiser trained on the same robot demos and the same
//! `[finetune]` schedule, with z a frozen representation instead of p_θ1's
//! hidden states: a released encoder's features of the history clip's frames
//! (R3M-Diffusion and VC-1-Diffusion, `vpdd_models::feature_head`), or the
//! bottleneck of a pre-trained SODA over the history clip's tokens
//! (`vpdd_models::soda`). A released encoder is frozen, so every demo
//! frame's feature is computed once before training; features are of the
//! demos' own frames (the shifted copies of random-shift augmentation reuse
//! their source's). SODA's z is computed on each batch's own history tokens,
//! so shifted copies get theirs.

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
use vpdd_config::{Config, HistoryFill};
use vpdd_data::tokens::TokenDataset;
use vpdd_diffusion::{Diffusion, LossTerms};
use vpdd_models::feature_head::{feature_head_config, EncoderKind, FEATURE_BATCH, STAGE};
use vpdd_models::released::{features_of_frames, FrameFeatures};
use vpdd_models::soda::{self, soda_head_config, Soda};
use vpdd_models::ActionDenoiser;
use vpdd_text::Instructions;

/// What a head's z is.
pub enum HeadInput<'a> {
    /// A released encoder's features of the history clip's frames, one z position a frame.
    Frames {
        encoder: EncoderKind,
        /// The converted weights `encoder` was loaded from (hashed into the stage's inputs).
        weights: PathBuf,
        features: &'a dyn FrameFeatures,
    },
    /// A pre-trained SODA's bottleneck, its N latents.
    Soda {
        model: &'a Soda,
        /// The inputs SODA was pre-trained on (its `state.json`'s).
        inputs: serde_json::Value,
    },
}

pub struct FeatureOptions<'a> {
    /// Robot demo token datasets (with actions, stride 1); their frames are
    /// read from the episode datasets they were encoded from.
    pub tokens: Vec<PathBuf>,
    pub input: HeadInput<'a>,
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
    /// last being the frame the action is taken at), filled before an
    /// episode's start as the policy's history is (`fill`).
    pub fn history(
        &self,
        datasets: &[TokenDataset],
        items: &[Item],
        clip_frames: usize,
        fill: HistoryFill,
        device: Device,
    ) -> Result<Tensor> {
        let mut rows = Vec::with_capacity(items.len() * clip_frames);
        for it in items {
            let source = datasets[it.dataset].meta.episodes[it.episode].source_episode;
            let f = self.episodes.get(&(it.dataset, source)).context("an item whose episode's features were not computed")?;
            for i in 0..clip_frames {
                // Acting clip c ends at frame c; frames before the start are blank or the first frame's.
                rows.push(match (it.clip + i + 1).checked_sub(clip_frames) {
                    Some(frame) if (frame as i64) < f.size()[0] => f.get(frame as i64),
                    Some(_) => bail!("a clip past its episode's frames"),
                    None if fill == HistoryFill::FirstFrame => f.get(0),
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

/// The frozen z of a batch drawn as `drawn`.
enum ZOf<'a> {
    Frames(DemoFeatures),
    Soda(&'a Soda),
}

impl ZOf<'_> {
    fn of(&self, c: &Config, datasets: &[TokenDataset], drawn: &[Item], batch: &Batch, dev: Device) -> Result<Tensor> {
        match self {
            ZOf::Frames(features) => features.history(datasets, drawn, c.data.clip_frames as usize, c.data.history_fill, dev),
            ZOf::Soda(soda) => Ok(tch::no_grad(|| soda.represent(&batch.history, &batch.language))),
        }
    }
}

pub fn train_feature_head(opts: &FeatureOptions) -> Result<()> {
    let c = &opts.config;
    let dev = vpdd_models::vqvae::device(c);
    let datasets = open_tokens(&opts.tokens, None)?;
    let DemoSteps { tokenizer, items, pad, proprio_dims } = demo_steps(c, &opts.tokens, &datasets)?;
    // A released encoder reads the demos' frames; SODA's head reads them only for its keypoints.
    let frames = match opts.input {
        HeadInput::Frames { .. } => Some(DemoFrames::load(&datasets)?),
        HeadInput::Soda { .. } => (c.action_model.frame_keypoints > 0).then(|| DemoFrames::load(&datasets)).transpose()?,
    };
    let (stage, head_config, z_dim, representation, z_of) = match &opts.input {
        HeadInput::Frames { encoder, weights, features } => {
            let bytes = std::fs::read(weights).with_context(|| format!("reading {}", weights.display()))?;
            let representation = json!({
                "baseline": encoder.baseline(),
                "encoder": { "kind": encoder, "weights": vpdd_config::hash_bytes(&bytes), "dim": features.dim() },
            });
            let frames = frames.as_ref().expect("loaded for a released encoder");
            let z = ZOf::Frames(DemoFeatures::compute(*features, frames, &datasets, &items, opts.progress)?);
            (STAGE, feature_head_config(c), features.dim(), representation, z)
        }
        HeadInput::Soda { model, inputs } => {
            if let Some(ds) = datasets.iter().find(|ds| inputs["vqvae"] != json!(ds.meta.vqvae_hash)) {
                bail!(
                    "SODA was pre-trained on the tokens of VQ-VAE {}; those in {} are of {}",
                    inputs["vqvae"],
                    ds.dir.display(),
                    ds.meta.vqvae_hash
                );
            }
            if inputs["language"]["encoder"] != json!(opts.instructions.encoder) {
                bail!(
                    "SODA was pre-trained on instructions embedded by {}, not by {}",
                    inputs["language"]["encoder"],
                    opts.instructions.encoder
                );
            }
            let representation = json!({ "baseline": "soda", "soda_inputs": inputs });
            (soda::HEAD_STAGE, soda_head_config(c), model.width(), representation, ZOf::Soda(model))
        }
    };
    tch::manual_seed(c.seed as i64);
    let mut vs = nn::VarStore::new(dev);
    let head = ActionDenoiser::new(&vs.root(), head_config, z_dim, opts.instructions.dim, proprio_dims as i64);
    if proprio_dims > 0 {
        let (mean, std) = proprio_stats(&datasets, proprio_dims as usize, c.finetune.demos_per_task)?;
        head.set_proprio_stats(&mean.to_device(dev), &std.to_device(dev));
    }
    let mut inputs = json!({
        "action_model": c.action_model, "actions": c.actions, "clip_frames": c.data.clip_frames,
        "tokens": token_hashes(&opts.tokens)?, "action_tokenizer": tokenizer,
        "language": { "encoder": opts.instructions.encoder, "dim": opts.instructions.dim },
        "proprio_dims": proprio_dims, "train": crate::stage::train_inputs(&c.finetune), "seed": c.seed,
    });
    for (key, value) in representation.as_object().expect("a JSON object") {
        inputs[key] = value.clone();
    }
    vpdd_models::gpt2::record_acting_config(&mut inputs, c);
    let mut t = StageTrainer::start(stage, &mut vs, &opts.out, &c.finetune, inputs, &c.diffusion, opts.resume, opts.progress)?;
    tokenizer.save(&opts.out.join("actions.json"))?;
    let d = diffusion_of(c);
    let b = c.finetune.batch_size as usize;
    let keypoint_frames = frames.as_ref().filter(|_| head.takes_frames());
    let _precision = vpdd_models::precision::products_in(c.precision);
    while !t.done() {
        t.seed_step(c.seed);
        let drawn = draw(&items, b);
        let batch = demo_batch(c, &datasets, &drawn, &opts.instructions, &pad, keypoint_frames, dev)?;
        let z = z_of.of(c, &datasets, &drawn, &batch, dev)?;
        let (k, pk) = t.sample_k(b);
        let (terms, accuracy) = feature_action_loss(&head, &d, &batch, &z, &k);
        t.update_vlb(&terms, &k, &pk, accuracy)?;
    }
    t.finish()
}
