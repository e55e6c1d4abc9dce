//! The feature baselines as closed-loop policies (R3M-Diffusion,
//! VC-1-Diffusion): the frozen encoder embeds each frame of the last clip,
//! and p_θ2's action denoiser, fed those features as z, denoises the H
//! planned actions from all-[MASK]; the evaluation loop executes them as it
//! does VPDD's. It imagines no future.

use crate::policy::{current_frames, decisions_of, proprio_tensor, with_argmax_actions};
use crate::Decision;
use anyhow::{bail, ensure, Context, Result};
use serde_json::json;
use std::path::Path;
use tch::{nn, Tensor};
use vpdd_config::Config;
use vpdd_data::ActionTokenizer;
use vpdd_diffusion::{Diffusion, SeqLayout};
use vpdd_models::checkpoint::{read_state, stage_file, EMA_FILE};
use vpdd_models::feature_head::{feature_head_config, features_of_histories, EncoderKind, STAGE};
use vpdd_models::released::FrameFeatures;
use vpdd_models::ActionDenoiser;
use vpdd_text::Instructions;

pub struct FeaturePolicy {
    pub config: Config,
    pub kind: EncoderKind,
    pub encoder: Box<dyn FrameFeatures>,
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
        if inputs["action_model"] != json!(config.action_model) || inputs["actions"] != json!(config.actions) {
            bail!("the head in {} was trained with another [action_model] or [actions] than this config's", dir.display());
        }
        ensure!(
            inputs["clip_frames"] == json!(config.data.clip_frames) && config.data.views() == 1,
            "the head in {} takes {} single-camera frames a clip; this config's clips are {} frames of {} cameras",
            dir.display(),
            inputs["clip_frames"],
            config.data.clip_frames,
            config.data.views()
        );
        ensure!(
            inputs["language"]["encoder"] == json!(instructions.encoder),
            "the head in {} was trained with instructions embedded by {}, not by {}",
            dir.display(),
            inputs["language"]["encoder"],
            instructions.encoder
        );
        let device = vpdd_models::vqvae::device(config);
        let encoder = kind.load(weights, device)?;
        let dim = inputs["language"]["dim"].as_i64().context("state.json: language.dim")?;
        let proprio_dims = inputs["proprio_dims"].as_i64().unwrap_or(0);
        let mut vs = nn::VarStore::new(device);
        let head = ActionDenoiser::new(&vs.root(), feature_head_config(config), encoder.dim(), dim, proprio_dims);
        vpdd_models::checkpoint::load(&mut vs, &stage_file(dir, &state, EMA_FILE))?;
        vs.freeze();
        let tokenizer = ActionTokenizer::load(&dir.join("actions.json"))?;
        Ok(Self::from_parts(config, kind, encoder, head, tokenizer, instructions, vs))
    }

    /// A policy from networks in memory (tests); `weights` keeps the head's store alive.
    pub fn from_parts(
        config: &Config,
        kind: EncoderKind,
        encoder: Box<dyn FrameFeatures>,
        head: ActionDenoiser,
        tokenizer: ActionTokenizer,
        instructions: Instructions,
        weights: nn::VarStore,
    ) -> Self {
        Self {
            config: config.clone(),
            kind,
            encoder,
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
        let dev = self.encoder.device();
        let b = histories.len();
        let proprio = proprio_tensor(proprio, b, self.head.proprio_dims() as usize, dev)?;
        let frame = self.head.takes_frames().then(|| current_frames(&self.config, histories, dev));
        let _precision = vpdd_models::precision::products_in(self.config.precision);
        let z =
            features_of_histories(&*self.encoder, histories, self.config.data.clip_frames as usize, self.config.data.frame_size as usize)?;
        let language = self.instructions.batch(instructions, dev)?;
        let layout = SeqLayout::new(0, self.config.action_tokens() as usize);
        let d = &self.diffusion;
        let mut last_action_logits: Option<Tensor> = None;
        let context = self.head.context(None, &language, proprio.as_ref(), frame.as_ref());
        let x = d.sample(&layout, b, self.steps, self.config.diffusion.truncation, dev, |x_k, k| {
            let kt = vpdd_diffusion::steps_tensor(k, dev);
            let logits = self.head.forward_in(&context, &z, x_k, &kt);
            let log_x0 = d.log_x0_from_logits(&layout, None, Some(&logits));
            last_action_logits = Some(logits);
            log_x0
        });
        decisions_of(&self.tokenizer, &with_argmax_actions(&self.config, x, last_action_logits, 0), 0, self.config.vocab().video as i64)
    }
}
