//! The baselines whose p_θ2 is fed a frozen representation, as closed-loop
//! policies: R3M-Diffusion and VC-1-Diffusion (the frozen encoder embeds
//! each frame of the last clip) and SODA (the VQ-VAE encodes the last clip,
//! SODA's encoder reads its tokens and the instruction into z). p_θ2's
//! action denoiser, fed that z, denoises the H planned actions from
//! all-[MASK]; the evaluation loop executes them as it does VPDD's. None
//! imagines a future.

use crate::policy::{
    current_frames, decisions_of, history_codes, proprio_tensor, require_frames_of, require_trained_on, with_decoded_actions,
};
use crate::Decision;
use anyhow::{bail, ensure, Context, Result};
use serde_json::json;
use std::path::Path;
use tch::{nn, Device, Tensor};
use vpdd_config::Config;
use vpdd_data::ActionTokenizer;
use vpdd_diffusion::{Diffusion, SeqLayout};
use vpdd_models::checkpoint::{read_state, stage_file, StageState, EMA_FILE};
use vpdd_models::feature_head::{feature_head_config, features_of_histories, EncoderKind, STAGE};
use vpdd_models::gpt2::ActionDenoiserConfig;
use vpdd_models::released::FrameFeatures;
use vpdd_models::soda::{self, load_soda, soda_head_config, Soda};
use vpdd_models::vqvae::TrainedVqVae;
use vpdd_models::ActionDenoiser;
use vpdd_text::Instructions;

/// What gives a [`FeaturePolicy`]'s z.
pub enum Representation {
    /// A released encoder's features of each history frame.
    Frames { kind: EncoderKind, encoder: Box<dyn FrameFeatures> },
    /// A pre-trained SODA's bottleneck over the history clip's tokens.
    Soda { vqvae: TrainedVqVae, soda: Soda, _weights: nn::VarStore },
}

impl Representation {
    /// The baseline's name in reports.
    pub fn baseline(&self) -> &'static str {
        match self {
            Representation::Frames { kind, .. } => kind.baseline(),
            Representation::Soda { .. } => "soda",
        }
    }

    fn device(&self) -> Device {
        match self {
            Representation::Frames { encoder, .. } => encoder.device(),
            Representation::Soda { vqvae, .. } => vqvae.vs.device(),
        }
    }

    /// z `[B, T, F]` of raw history clips.
    fn z(&self, config: &Config, histories: &[Vec<u8>], language: &Tensor) -> Result<Tensor> {
        match self {
            Representation::Frames { encoder, .. } => {
                features_of_histories(&**encoder, histories, config.data.clip_frames as usize, config.data.frame_size as usize)
            }
            Representation::Soda { vqvae, soda, .. } => Ok(soda.represent(&history_codes(vqvae, histories)?, language)),
        }
    }
}

pub struct FeaturePolicy {
    pub config: Config,
    pub representation: Representation,
    pub head: ActionDenoiser,
    pub tokenizer: ActionTokenizer,
    pub instructions: Instructions,
    /// Reverse steps per decision.
    pub steps: usize,
    diffusion: Diffusion,
    _weights: nn::VarStore,
}

impl FeaturePolicy {
    /// The head trained in `dir` (`vpdd baseline features train`; EMA
    /// weights) on the encoder of the converted weights `weights`, checked
    /// to be the one it was trained on and to belong to `config` and `instructions`.
    pub fn load(config: &Config, kind: EncoderKind, weights: &Path, dir: &Path, instructions: Instructions) -> Result<Self> {
        let state = read_state(dir)?;
        if state.stage != STAGE {
            bail!("{} holds a {} checkpoint, not a feature baseline's ({STAGE})", dir.display(), state.stage);
        }
        let inputs = &state.inputs;
        let trained_kind: EncoderKind = serde_json::from_value(inputs["encoder"]["kind"].clone()).context("state.json: encoder.kind")?;
        ensure!(
            trained_kind == kind,
            "the head in {} was trained on {} features, not {}",
            dir.display(),
            trained_kind.baseline(),
            kind.baseline()
        );
        let bytes = std::fs::read(weights).with_context(|| format!("reading {}", weights.display()))?;
        ensure!(
            inputs["encoder"]["weights"] == json!(vpdd_config::hash_bytes(&bytes)),
            "the head in {} was trained on the features of other weights than {}",
            dir.display(),
            weights.display()
        );
        ensure!(
            inputs["clip_frames"] == json!(config.data.clip_frames) && config.data.views() == 1,
            "the head in {} takes {} single-camera frames a clip; this config's clips are {} frames of {} cameras",
            dir.display(),
            inputs["clip_frames"],
            config.data.clip_frames,
            config.data.views()
        );
        let encoder = kind.load(weights, vpdd_models::vqvae::device(config))?;
        let dim = encoder.dim();
        Self::load_head(config, Representation::Frames { kind, encoder }, feature_head_config(config), dim, dir, &state, instructions)
    }

    /// The head trained in `dir` (`vpdd baseline soda train`; EMA weights)
    /// on the SODA pre-trained in `soda_dir` over the tokens of `vqvae`,
    /// checked to be the SODA it was trained on and to belong to `config` and `instructions`.
    pub fn load_soda(config: &Config, vqvae: TrainedVqVae, soda_dir: &Path, dir: &Path, instructions: Instructions) -> Result<Self> {
        let state = read_state(dir)?;
        if state.stage != soda::HEAD_STAGE {
            bail!("{} holds a {} checkpoint, not a SODA baseline's head ({})", dir.display(), state.stage, soda::HEAD_STAGE);
        }
        require_frames_of(&vqvae, config)?;
        let (weights, soda, soda_inputs) = load_soda(soda_dir, config, vqvae.vs.device(), true)?;
        require_trained_on("SODA", soda_dir, &soda_inputs, &vqvae, &instructions)?;
        ensure!(
            state.inputs["soda_inputs"] == soda_inputs,
            "the head in {} was trained on another SODA than the one in {}",
            dir.display(),
            soda_dir.display()
        );
        let dim = soda.width();
        let representation = Representation::Soda { vqvae, soda, _weights: weights };
        Self::load_head(config, representation, soda_head_config(config), dim, dir, &state, instructions)
    }

    /// The head of `state` in `dir` on `representation` (of `z_dim` a position).
    fn load_head(
        config: &Config,
        representation: Representation,
        head_config: ActionDenoiserConfig,
        z_dim: i64,
        dir: &Path,
        state: &StageState,
        instructions: Instructions,
    ) -> Result<Self> {
        let inputs = &state.inputs;
        vpdd_models::gpt2::require_acting_config("the head", dir, inputs, config)?;
        ensure!(
            inputs["language"]["encoder"] == json!(instructions.encoder),
            "the head in {} was trained with instructions embedded by {}, not by {}",
            dir.display(),
            inputs["language"]["encoder"],
            instructions.encoder
        );
        let dim = inputs["language"]["dim"].as_i64().context("state.json: language.dim")?;
        let proprio_dims = inputs["proprio_dims"].as_i64().unwrap_or(0);
        let mut vs = nn::VarStore::new(representation.device());
        let head = ActionDenoiser::new(&vs.root(), head_config, z_dim, dim, proprio_dims);
        vpdd_models::checkpoint::load(&mut vs, &stage_file(dir, state, EMA_FILE))?;
        vs.freeze();
        let tokenizer = ActionTokenizer::load(&dir.join("actions.json"))?;
        Ok(Self::from_parts(config, representation, head, tokenizer, instructions, vs))
    }

    /// A policy from networks in memory (tests); `weights` keeps the head's store alive.
    pub fn from_parts(
        config: &Config,
        representation: Representation,
        head: ActionDenoiser,
        tokenizer: ActionTokenizer,
        instructions: Instructions,
        weights: nn::VarStore,
    ) -> Self {
        Self {
            config: config.clone(),
            representation,
            head,
            tokenizer,
            instructions,
            steps: config.eval.sample_steps as usize,
            diffusion: Diffusion::from_config(config.vocab(), &config.diffusion),
            _weights: weights,
        }
    }

    /// One decision per history clip, batched; see [`crate::Policy::act`].
    pub fn act(&self, histories: &[Vec<u8>], proprio: &[Vec<f32>], instructions: &[&str]) -> Result<Vec<Decision>> {
        ensure!(histories.len() == instructions.len() && !histories.is_empty(), "one instruction per history, at least one");
        let _guard = tch::no_grad_guard();
        let dev = self.representation.device();
        let b = histories.len();
        let proprio = proprio_tensor(proprio, b, self.head.proprio_dims() as usize, dev)?;
        let frame = self.head.takes_frames().then(|| current_frames(&self.config, histories, dev));
        let _precision = vpdd_models::precision::products_in(self.config.precision);
        let language = self.instructions.batch(instructions, dev)?;
        let z = self.representation.z(&self.config, histories, &language)?;
        let layout = SeqLayout::new(0, self.config.action_tokens() as usize);
        let d = &self.diffusion;
        let mut last_action_logits: Option<Tensor> = None;
        let context = self.head.context(None, &language, proprio.as_ref(), frame.as_ref(), None);
        let x = d.sample(&layout, b, self.steps, vpdd_diffusion::Truncation::of(&self.config.diffusion), dev, |x_k, k| {
            let kt = vpdd_diffusion::steps_tensor(k, dev);
            let logits = self.head.forward_in(&context, &z, x_k, &kt);
            let log_x0 = d.log_x0_from_logits(&layout, None, Some(&logits));
            last_action_logits = Some(logits);
            log_x0
        });
        decisions_of(&self.tokenizer, &with_decoded_actions(&self.config, x, last_action_logits, 0), 0, self.config.vocab().video as i64)
    }
}

impl FeaturePolicy {
    /// The SODA baseline of random weights at `config`'s sizes over
    /// `policy`'s VQ-VAE, tokenizer and instructions (tests and benchmarks).
    pub fn random_soda_beside(policy: crate::Policy) -> Self {
        let crate::Policy { config, vqvae, tokenizer, instructions, .. } = policy;
        let soda_vs = nn::VarStore::new(vqvae.vs.device());
        let codebook = vqvae.model.codebook.embeddings.detach();
        let soda = Soda::new(&soda_vs.root(), &config, &codebook, instructions.dim);
        let head_vs = nn::VarStore::new(vqvae.vs.device());
        let proprio = crate::policy::meta_world_proprio_dims(&config);
        let head = ActionDenoiser::new(&head_vs.root(), soda_head_config(&config), soda.width(), instructions.dim, proprio);
        let representation = Representation::Soda { vqvae, soda, _weights: soda_vs };
        Self::from_parts(&config, representation, head, tokenizer, instructions, head_vs)
    }
}
