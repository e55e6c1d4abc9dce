//! p_θ2, the action denoiser (the paper's §3.2): a causal GPT2 stack over
//! [timestep, language, z, noisy action tokens], where z is p_θ1's hidden
//! states for the future clip (detached: fine-tuning never reaches p_θ1), with
//! one output head per action dimension over its J* bins. With
//! `history_input` (beyond the paper) each z position also gets the history
//! clip's code vector at that place. With proprioception (beyond the paper)
//! the robot's own state, standardised by the demos' statistics, is embedded
//! and added to the language token; with `frame_keypoints` (beyond the paper)
//! so are the current frame's keypoints ([`crate::frame`]). With
//! `token_coordinates` (beyond the paper) each z position also gets its place
//! in the token grid as Fourier features ([`grid_coordinate_features`]). With
//! `history_readout` (beyond the paper) a linear read-out of the whole history
//! clip is added to the language token ([`HistoryReadout`]). With
//! `cross_attend_z` (beyond the paper) z leaves the causal sequence, which
//! holds [timestep, language, noisy action tokens] alone, and every layer
//! reads z by cross-attention before its self-attention.

use crate::checkpoint::{read_state, stage_file, EMA_FILE, MODEL_FILE};
use crate::frame::FrameEncoder;
use crate::layers::{
    grid_coordinate_features, linear, zero_linear, Activation, Block, CrossBlock, Heads, LanguageEmbedding, Linear, Mlp, TimeEmbedding,
};
use anyhow::{bail, Context, Result};
use serde_json::json;
use std::path::Path;
use tch::nn::{self, Module};
use tch::{Device, Tensor};
use vpdd_config::{ActionModelConfig, Config, HistoryFill};
use vpdd_data::ActionTokenizer;

/// What p_θ2 is built from: `[action_model]` and the shapes it meets, taken
/// from a [`Config`] in one place (`From<&Config>`), so that the action
/// tokens per step are the layout's (`Config::action_dims`) everywhere.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionDenoiserConfig {
    pub model: ActionModelConfig,
    /// d, the VQ-VAE's code vectors (the history's, with `history_input`).
    pub code_dim: i64,
    /// Tokens of one clip: z's length.
    pub video_tokens: i64,
    /// The clip's token grid `[t, h, w]` (z's positions in row-major order).
    pub grid: [i64; 3],
    /// H planned steps of D action tokens, each over J* bins.
    pub horizon: i64,
    pub action_dims: i64,
    pub bins: i64,
    /// J: unified action ids start here.
    pub first_action_id: i64,
}

impl From<&Config> for ActionDenoiserConfig {
    fn from(c: &Config) -> Self {
        let vocab = c.vocab();
        Self {
            model: c.action_model.clone(),
            code_dim: c.vqvae.code_dim as i64,
            video_tokens: c.tokens_per_clip() as i64,
            grid: c.token_grid().map(i64::from),
            horizon: c.actions.horizon as i64,
            action_dims: c.action_dims() as i64,
            bins: vocab.action as i64,
            first_action_id: vocab.video as i64,
        }
    }
}

/// The robot's state `[B, P]` → `[B, W]`: standardised by the mean and std
/// of the demos (kept in the checkpoint, not trained), then an MLP.
#[derive(Debug)]
pub struct ProprioEmbedding {
    mean: Tensor,
    std: Tensor,
    mlp: Mlp,
}

impl ProprioEmbedding {
    pub(crate) fn new(vs: nn::Path, dims: i64, width: i64) -> Self {
        Self {
            mean: vs.zeros_no_train("mean", &[dims]),
            std: vs.ones_no_train("std", &[dims]),
            mlp: Mlp::new(&vs / "mlp", dims, width, width, Activation::Mish),
        }
    }

    pub(crate) fn forward(&self, proprio: &Tensor) -> Tensor {
        self.mlp.forward(&((proprio - &self.mean) / &self.std))
    }

    pub(crate) fn dims(&self) -> i64 {
        self.mean.size()[0]
    }

    /// Sets the standardisation (`[P]` mean and std, std floored so that a
    /// constant value does not divide by zero).
    pub(crate) fn set_stats(&self, mean: &Tensor, std: &Tensor) {
        tch::no_grad(|| {
            self.mean.shallow_clone().copy_(mean);
            self.std.shallow_clone().copy_(&std.clamp_min(1e-3));
        });
    }
}

/// The history's code vectors `[B, L, d]` → `[B, W]`: each cut to `rank`
/// values by one map shared by every place, then all L·rank values mapped
/// together by one linear map. That second map is a separate weight for
/// every place, which is what a linear probe of the scene needs (where the
/// object is, not only what is there); it starts at zero, so that a fresh
/// model acts as one without the read-out.
#[derive(Debug)]
pub struct HistoryReadout {
    reduce: Linear,
    readout: Linear,
}

impl HistoryReadout {
    fn new(vs: nn::Path, code_dim: i64, places: i64, rank: i64, width: i64) -> Self {
        Self { reduce: linear(&vs / "reduce", code_dim, rank), readout: zero_linear(&vs / "readout", places * rank, width) }
    }

    fn forward(&self, codes: &Tensor) -> Tensor {
        self.readout.forward(&self.reduce.forward(codes).flatten(1, 2))
    }
}

#[derive(Debug)]
pub struct ActionDenoiser {
    time: TimeEmbedding,
    language: LanguageEmbedding,
    video: Linear,
    /// With `history_input`: the history code at each z position (beyond the paper).
    history: Option<Linear>,
    /// With proprioception: its embedding, added to the language token.
    proprio: Option<ProprioEmbedding>,
    /// With `frame_keypoints`: the current frame's encoder, added to the language token.
    frame: Option<FrameEncoder>,
    /// With `history_readout`: the history clip's read-out, added to the language token.
    readout: Option<HistoryReadout>,
    /// With `token_coordinates`: the grid's features `[L, F]` (a constant) and
    /// their projection, added at each z position.
    coordinates: Option<(Tensor, Linear)>,
    action: nn::Embedding,
    position: Tensor,
    blocks: Vec<Block>,
    /// With `cross_attend_z`: each block's cross-attention over z, before it
    /// (its output added to the sequence); empty when z is in the sequence.
    cross: Vec<CrossBlock>,
    ln_f: nn::LayerNorm,
    heads: Vec<Linear>,
    /// J: unified action ids start here.
    first_action_id: i64,
    bins: i64,
    steps: i64,
    dims: i64,
    video_tokens: i64,
}

impl ActionDenoiser {
    /// p_θ2 of `config` (a [`Config`] converts), fed z of width
    /// `video_width` and, when `proprio_dims` > 0, the robot's state of that many values.
    pub fn new(vs: &nn::Path, config: impl Into<ActionDenoiserConfig>, video_width: i64, language_dim: i64, proprio_dims: i64) -> Self {
        let config = config.into();
        let (code_dim, m) = (config.code_dim, &config.model);
        let w = m.width as i64;
        let (steps, dims, video_tokens, bins) = (config.horizon, config.action_dims, config.video_tokens, config.bins);
        Self {
            time: TimeEmbedding::new(vs / "time", w),
            language: LanguageEmbedding::new(vs / "language", language_dim, w),
            video: linear(vs / "video", video_width, w),
            history: m.history_input.then(|| linear(vs / "history", code_dim, w)),
            proprio: (proprio_dims > 0).then(|| ProprioEmbedding::new(vs / "proprio", proprio_dims, w)),
            frame: (m.frame_keypoints > 0).then(|| FrameEncoder::new(vs / "frame", m.frame_keypoints as i64, w)),
            readout: (m.history_readout > 0)
                .then(|| HistoryReadout::new(vs / "readout", code_dim, video_tokens, m.history_readout as i64, w)),
            coordinates: m.token_coordinates.then(|| {
                let features = grid_coordinate_features(config.grid, vs.device());
                let projection = linear(vs / "coordinates", features.size()[1], w);
                (features, projection)
            }),
            // J* bins and [MASK].
            action: nn::embedding(vs / "action", bins + 1, w, Default::default()),
            position: vs.var("position", &[2 + video_tokens + steps * dims, w], nn::Init::Randn { mean: 0.0, stdev: 0.02 }),
            blocks: (0..m.layers).map(|i| Block::new(vs / "blocks" / i, w, m.heads as i64, m.inner as i64)).collect(),
            cross: if m.cross_attend_z {
                (0..m.layers).map(|i| CrossBlock::attention_only(&(vs / "cross" / i), w, Heads::splitting(w, m.heads as i64))).collect()
            } else {
                Vec::new()
            },
            ln_f: nn::layer_norm(vs / "ln_f", vec![w], Default::default()),
            heads: (0..dims).map(|d| linear(vs / "heads" / d, w, bins)).collect(),
            first_action_id: config.first_action_id,
            bins,
            steps,
            dims,
            video_tokens,
        }
    }

    /// Proprioceptive values it takes (0: none).
    pub fn proprio_dims(&self) -> i64 {
        self.proprio.as_ref().map_or(0, ProprioEmbedding::dims)
    }

    /// Whether it takes the decision's current frame.
    pub fn takes_frames(&self) -> bool {
        self.frame.is_some()
    }

    /// Sets the standardisation of the proprioception (`[P]` mean and std,
    /// std floored so that a constant value does not divide by zero).
    pub fn set_proprio_stats(&self, mean: &Tensor, std: &Tensor) {
        self.proprio.as_ref().expect("p_θ2 without proprioception").set_stats(mean, std);
    }

    /// x̃0's logits `[B, H·D, J*]` for the noisy actions `x_k` `[B, H·D]`
    /// (unified ids: bins J.., [MASK]) at steps `k` `[B]`, given p_θ1's
    /// output on the same noisy sequence (z `[B, L, W1]` and the history's
    /// code vectors), the instruction embeddings `[B, D_l]` and, for a model
    /// with proprioception, the robot's state `[B, P]`, and for a model with
    /// `frame_keypoints`, the current frame `[B, 3, S, S]` in [0, 1].
    /// z is p_θ1's hidden states `[B, L, W]` (`VideoPrediction::hidden` of [`crate::perceiver`]) and,
    /// for a model with `history_input`, `history_codes` the history's code
    /// vectors `[B, L, d]` (`VideoPrediction::history`); a feature
    /// baseline's z is a frozen encoder's features, with no history codes.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        z: &Tensor,
        history_codes: Option<&Tensor>,
        x_k: &Tensor,
        k: &Tensor,
        language: &Tensor,
        proprio: Option<&Tensor>,
        frame: Option<&Tensor>,
    ) -> Tensor {
        self.forward_in(&self.context(history_codes, language, proprio, frame, None), z, x_k, k)
    }

    /// The inputs that every reverse step of one decision shares, embedded
    /// once: the condition token (instruction, proprioception, the current
    /// frame's keypoints) and what is added at each z position beside z
    /// (history codes, grid coordinates). Arguments as [`Self::forward`]'s;
    /// `proprio_kept` `[B]` (1 keeps, 0 leaves out each sequence's
    /// proprioception) is fine-tuning's `action_model.proprio_dropout`.
    pub fn context(
        &self,
        history_codes: Option<&Tensor>,
        language: &Tensor,
        proprio: Option<&Tensor>,
        frame: Option<&Tensor>,
        proprio_kept: Option<&Tensor>,
    ) -> ActionContext {
        let mut beside_z = match (&self.history, history_codes) {
            (Some(history), Some(codes)) => Some(history.forward(&codes.detach())),
            (Some(_), None) => panic!("p_θ2 with history_input is called with the history's code vectors"),
            (None, _) => None,
        };
        if let Some((features, projection)) = &self.coordinates {
            let c = projection.forward(features);
            beside_z = Some(match beside_z {
                Some(h) => h + c,
                None => c.unsqueeze(0),
            });
        }
        let mut condition = self.language.forward(language);
        if let Some(readout) = &self.readout {
            let codes = history_codes.expect("p_θ2 with history_readout is called with the history's code vectors");
            condition = condition + readout.forward(&codes.detach());
        }
        match (&self.proprio, proprio) {
            (Some(embed), Some(p)) => {
                let embedded = embed.forward(p);
                condition = condition
                    + match proprio_kept {
                        Some(kept) => embedded * kept.to_kind(language.kind()).unsqueeze(-1),
                        None => embedded,
                    };
            }
            (None, None) => {}
            (Some(_), None) => panic!("p_θ2 was built with proprioception and is called without it"),
            (None, Some(_)) => panic!("p_θ2 was built without proprioception and is called with it"),
        }
        match (&self.frame, frame) {
            (Some(encoder), Some(f)) => condition = condition + encoder.forward(f),
            (None, None) => {}
            (Some(_), None) => panic!("p_θ2 was built with frame keypoints and is called without a frame"),
            (None, Some(_)) => panic!("p_θ2 was built without frame keypoints and is called with a frame"),
        }
        ActionContext { condition: condition.unsqueeze(1), beside_z }
    }

    /// [`Self::forward`] with the decision's shared inputs already embedded
    /// ([`Self::context`]): what a sampler calls at each reverse step.
    pub fn forward_in(&self, context: &ActionContext, z: &Tensor, x_k: &Tensor, k: &Tensor) -> Tensor {
        let b = x_k.size()[0];
        let a = self.steps * self.dims;
        assert_eq!(x_k.size(), [b, a], "noisy action tokens [B, H·D]");
        assert_eq!(z.size()[..2], [b, self.video_tokens], "z [B, L, W]");
        assert_eq!(context.condition.size()[0], b, "a context of as many sequences as x_k");
        let ids = (x_k - self.first_action_id).clamp(0, self.bins);
        let mut video_in = self.video.forward(&z.detach());
        if let Some(beside) = &context.beside_z {
            video_in = video_in + beside;
        }
        let head = Tensor::cat(&[self.time.forward(k).unsqueeze(1), context.condition.shallow_clone()], 1);
        let actions = self.action.forward(&ids);
        // Only the action positions are read out, so the last block computes those rows alone.
        let (last, rest) = self.blocks.split_last().expect("p_θ2 has a block");
        let l = self.video_tokens;
        // With cross_attend_z, z leaves the sequence as the memory every layer
        // reads; the position table stays whole, z's rows placing the memory.
        // Every layer normalises that one memory the same way before its own
        // affine, so it is normalised once and each layer reads it folded
        // (`CrossBlock::read_normalized`: the memory's 256 keys and values are
        // never formed for the sequence's 18 queries).
        let (mut h, memory) = if self.cross.is_empty() {
            (Tensor::cat(&[head, video_in, actions], 1) + &self.position, None)
        } else {
            let own_positions = Tensor::cat(&[self.position.narrow(0, 0, 2), self.position.narrow(0, 2 + l, a)], 0);
            let memory = CrossBlock::normalized(&(video_in + self.position.narrow(0, 2, l)));
            (Tensor::cat(&[head, actions], 1) + own_positions, Some(memory))
        };
        // Block i's input: the sequence, plus its cross-attention's reading of z when z is a memory.
        let read_z = |h: Tensor, i: usize| match &memory {
            Some(m) => &h + self.cross[i].read_normalized(&h, m),
            None => h,
        };
        for (i, block) in rest.iter().enumerate() {
            h = block.forward(&read_z(h, i), true);
        }
        let h = last.forward_last(&read_z(h, rest.len()), true, a);
        let h = self.ln_f.forward(&h).view([b, self.steps, self.dims, -1]);
        let per_dim: Vec<Tensor> = self.heads.iter().enumerate().map(|(d, head)| head.forward(&h.select(2, d as i64))).collect();
        Tensor::stack(&per_dim, 2).view([b, a, self.bins])
    }
}

/// p_θ2's embeddings of the inputs one decision's reverse steps share
/// ([`ActionDenoiser::context`]).
pub struct ActionContext {
    /// `[B, 1, W]`: the condition token.
    condition: Tensor,
    /// `[B or 1, L, W]`: added at each z position beside z's projection.
    beside_z: Option<Tensor>,
}

impl ActionContext {
    /// `[B, 1, W]`: the condition token (instruction, proprioception, keypoints).
    pub fn condition(&self) -> &Tensor {
        &self.condition
    }
}

/// What an action model's checkpoint records, beside its own sections, of the
/// config it must act under: how the history is filled before an episode's
/// start (named only when not zeros, so that older checkpoints still match).
pub fn record_acting_config(inputs: &mut serde_json::Value, config: &Config) {
    if !config.data.history_fill.is_zeros() {
        inputs["history_fill"] = json!(config.data.history_fill);
    }
}

/// That the action model `name` in `dir`, trained from `inputs`, can act
/// under `config`: the same [action_model] and [actions], and histories
/// filled the same way ([`record_acting_config`]).
pub fn require_acting_config(name: &str, dir: &Path, inputs: &serde_json::Value, config: &Config) -> Result<()> {
    if inputs["action_model"] != json!(config.action_model) || inputs["actions"] != json!(config.actions) {
        bail!("{name} in {} was trained with another [action_model] or [actions] than this config's", dir.display());
    }
    let trained = inputs.get("history_fill").map_or(Ok(HistoryFill::Zeros), |f| serde_json::from_value(f.clone()))?;
    if trained != config.data.history_fill {
        bail!(
            "{name} in {} was trained on histories filled with data.history_fill = \"{}\"; this config has \"{}\"",
            dir.display(),
            trained.name(),
            config.data.history_fill.name()
        );
    }
    Ok(())
}

/// p_θ2 as trained in `dir`, frozen, with the action tokenizer it was trained with.
pub fn load_action_model(
    dir: &Path,
    config: &Config,
    video_width: i64,
    device: Device,
    ema: bool,
) -> Result<(nn::VarStore, ActionDenoiser, ActionTokenizer, serde_json::Value)> {
    let state = read_state(dir)?;
    if state.stage != "finetune" {
        bail!("{} holds a {} checkpoint, not p_θ2's (finetune)", dir.display(), state.stage);
    }
    require_acting_config("p_θ2", dir, &state.inputs, config)?;
    let dim = state.inputs["video_model_inputs"]["language"]["dim"].as_i64().context("state.json: language dim")?;
    let proprio_dims = state.inputs["proprio_dims"].as_i64().unwrap_or(0);
    let mut vs = nn::VarStore::new(device);
    let model = ActionDenoiser::new(&vs.root(), config, video_width, dim, proprio_dims);
    crate::checkpoint::load(&mut vs, &stage_file(dir, &state, if ema { EMA_FILE } else { MODEL_FILE }))?;
    vs.freeze();
    let tokenizer = ActionTokenizer::load(&dir.join("actions.json"))?;
    Ok((vs, model, tokenizer, state.inputs))
}
