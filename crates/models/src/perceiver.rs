//! p_θ1, the video denoiser (the paper's §3.2 and Appendix A.2/A.3): a
//! Perceiver that reads [language, timestep, history clip, noisy future clip]
//! and gives x̃0's logits over the J video codes at the future positions.
//!
//! Tokens are embedded through the frozen VQ-VAE codebook vectors, so codes
//! that look alike start alike; action and [MASK] ids embed to zero (the
//! official code). The four parts are conditioned multiplicatively on the
//! timestep, h = LN(h_t ⊙ [h_l, h_t, h_x, h_y] + E_pos), read into N latents by
//! one cross-attention, refined by self-attention blocks, and read back out at
//! the future clip's positions by a second cross-attention. The hidden states at the
//! future positions are z, what p_θ2 is fed. With `history_skip` (beyond the
//! paper) each future position's input also holds the history code at the
//! same place, so that "unchanged" is the easy answer.
//!
//! Its attention heads, feed-forwards and read-out take two shapes
//! (`video_model.head_dim`, `feed_forward`, `read_out`): heads splitting the
//! width, GELU MLPs and a read-out block with residual and MLP (`tiny`), or
//! the official code's 1 head of 32, GEGLU and the read-out's attention alone
//! (`paper`).

use crate::checkpoint::{read_state, stage_file, EMA_FILE, MODEL_FILE};
use crate::layers::{linear, Activation, Block, CrossBlock, Heads, LanguageEmbedding, Linear, Mlp, TimeEmbedding};
use anyhow::{bail, Context, Result};
use serde_json::json;
use std::path::Path;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};
use vpdd_config::{Config, FeedForwardKind, ReadOut, VideoModelConfig};

/// What p_θ1 is built from: `[video_model]` and the clip's token count, taken
/// from a [`Config`] in one place (`From<&Config>`).
#[derive(Debug, Clone, PartialEq)]
pub struct VideoDenoiserConfig {
    pub model: VideoModelConfig,
    /// Tokens of one clip (t·h·w of the VQ-VAE's grid).
    pub tokens: i64,
    /// J, the VQ-VAE's codes.
    pub codebook_size: i64,
}

impl From<&Config> for VideoDenoiserConfig {
    fn from(c: &Config) -> Self {
        Self { model: c.video_model.clone(), tokens: c.tokens_per_clip() as i64, codebook_size: c.vqvae.codebook_size as i64 }
    }
}

#[derive(Debug)]
pub struct VideoDenoiser {
    /// `[J, d]`, the VQ-VAE's code vectors (a buffer, never trained).
    codebook: Tensor,
    time: TimeEmbedding,
    language: LanguageEmbedding,
    history: Mlp,
    future: Mlp,
    /// With `history_skip`: the history code at each future position, added
    /// to that position's input (beyond the paper).
    skip: Option<Linear>,
    position: Tensor,
    ln_in: nn::LayerNorm,
    latents: Tensor,
    read_in: CrossBlock,
    blocks: Vec<Block>,
    read_out: CrossBlock,
    ln_out: nn::LayerNorm,
    head: Linear,
    tokens: i64,
    width: i64,
}

/// What p_θ1 gives for a batch.
pub struct VideoPrediction {
    /// `[B, L, J]`: x̃0's logits at the future clip's positions.
    pub logits: Tensor,
    /// `[B, L, W]`: z, the hidden states there.
    pub hidden: Tensor,
    /// `[B, L, d]`: the history clip's code vectors (the frozen codebook's).
    pub history: Tensor,
}

impl VideoDenoiser {
    /// p_θ1 of `config` (a [`Config`] converts), over the VQ-VAE codebook
    /// `codebook` `[J, d]` and sentence embeddings of `language_dim`.
    pub fn new(vs: &nn::Path, config: impl Into<VideoDenoiserConfig>, codebook: &Tensor, language_dim: i64) -> Self {
        let PerceiverShape { model: m, w, heads, ff, j, d, buffer, tokens, init } = PerceiverShape::of(vs, config.into(), codebook);
        Self {
            codebook: buffer,
            time: TimeEmbedding::new(vs / "time", w),
            language: LanguageEmbedding::new(vs / "language", language_dim, w),
            history: Mlp::new(vs / "history", d, w, w, Activation::Mish),
            future: Mlp::new(vs / "future", d, w, w, Activation::Mish),
            skip: m.history_skip.then(|| linear(vs / "history_skip", d, w)),
            position: vs.var("position", &[2 + 2 * tokens, w], init),
            ln_in: nn::layer_norm(vs / "ln_in", vec![w], Default::default()),
            latents: vs.var("latents", &[m.latents as i64, w], init),
            read_in: CrossBlock::new(vs / "read_in", w, heads, ff, 4 * w),
            blocks: (0..m.blocks).map(|i| Block::shaped(vs / "blocks" / i, w, heads, ff, 4 * w)).collect(),
            read_out: match m.read_out {
                ReadOut::Block => CrossBlock::new(vs / "read_out", w, heads, ff, 4 * w),
                ReadOut::Attention => CrossBlock::attention_only(&(vs / "read_out"), w, heads),
            },
            ln_out: nn::layer_norm(vs / "ln_out", vec![w], Default::default()),
            head: linear(vs / "head", w, j),
            tokens,
            width: w,
        }
    }

    pub fn width(&self) -> i64 {
        self.width
    }

    /// The part of the input that every reverse step of one decision shares:
    /// the history clip's codes `[B, L]` and the instruction embeddings
    /// `[B, D_l]`, embedded once. The timestep multiplies every input before
    /// the layer norm, so nothing past the embeddings (the read-in's keys and
    /// values included) is the same from one step to the next.
    pub fn context(&self, history: &Tensor, language: &Tensor) -> VideoContext {
        assert_eq!(history.size(), [history.size()[0], self.tokens], "history tokens [B, L]");
        let history_codes = code_vectors(&self.codebook, history);
        let skip = self.skip.as_ref().map(|skip| skip.forward(&history_codes));
        VideoContext {
            language: self.language.forward(language).unsqueeze(1),
            history: self.history.forward(&history_codes),
            skip,
            history_codes,
        }
    }

    /// x̃0's logits and z for the noisy future clip `x_k` `[B, L]` (unified
    /// ids) at steps `k` `[B]`, given the history clip's codes `[B, L]` and the
    /// instruction embeddings `[B, D_l]`.
    pub fn forward(&self, history: &Tensor, x_k: &Tensor, k: &Tensor, language: &Tensor) -> VideoPrediction {
        self.forward_in(&self.context(history, language), x_k, k)
    }

    /// [`Self::forward`] with the history and instruction already embedded
    /// ([`Self::context`]): what a sampler calls at each reverse step.
    pub fn forward_in(&self, context: &VideoContext, x_k: &Tensor, k: &Tensor) -> VideoPrediction {
        let hidden = self.hidden_in(context, x_k, k);
        VideoPrediction { logits: self.head.forward(&hidden), hidden, history: context.history_codes.shallow_clone() }
    }

    /// [`Self::forward`] without x̃0's logits, which p_θ2's fine-tuning never
    /// reads (at `tiny`'s sizes the head is a 64 → 512 product at each of the
    /// 256 positions): (z `[B, L, W]`, the history's code vectors `[B, L, d]`).
    pub fn hidden(&self, history: &Tensor, x_k: &Tensor, k: &Tensor, language: &Tensor) -> (Tensor, Tensor) {
        let context = self.context(history, language);
        (self.hidden_in(&context, x_k, k), context.history_codes)
    }

    fn hidden_in(&self, context: &VideoContext, x_k: &Tensor, k: &Tensor) -> Tensor {
        let b = x_k.size()[0];
        assert_eq!(x_k.size(), [b, self.tokens], "noisy future tokens [B, L]");
        assert_eq!(context.history.size()[0], b, "a context of as many sequences as x_k");
        let h_t = self.time.forward(k).unsqueeze(1);
        let mut h_y = self.future.forward(&code_vectors(&self.codebook, x_k));
        if let Some(skip) = &context.skip {
            h_y = h_y + skip;
        }
        let parts = Tensor::cat(&[context.language.shallow_clone(), h_t.shallow_clone(), context.history.shallow_clone(), h_y], 1);
        let h = self.ln_in.forward(&(parts * &h_t + &self.position));
        let mut latents = self.read_in.forward(&self.latents.unsqueeze(0).expand([b, -1, -1], false), &h);
        for block in &self.blocks {
            latents = block.forward(&latents, false);
        }
        // Only the future positions are read back out: nothing downstream uses the others.
        let queries = h.narrow(1, 2 + self.tokens, self.tokens);
        self.ln_out.forward(&self.read_out.forward(&queries, &latents))
    }
}

/// p_θ1's embeddings of one batch's history clips and instructions
/// ([`VideoDenoiser::context`]).
pub struct VideoContext {
    /// `[B, L, d]`: the history's code vectors.
    history_codes: Tensor,
    /// `[B, 1, W]`, `[B, L, W]`: the instruction's and the history's inputs.
    language: Tensor,
    history: Tensor,
    /// With `history_skip`: `[B, L, W]`, added to the future positions.
    skip: Option<Tensor>,
}

impl VideoContext {
    /// `[B, L, d]`: the history clip's code vectors (p_θ2's `history_input`).
    pub fn history_codes(&self) -> &Tensor {
        &self.history_codes
    }
}

/// What p_θ1 and the SODA baseline's encoder take alike from
/// `[video_model]` and the VQ-VAE's codebook.
pub(crate) struct PerceiverShape {
    pub model: VideoModelConfig,
    /// The model's width.
    pub w: i64,
    pub heads: Heads,
    pub ff: FeedForwardKind,
    /// J and d: the codebook's codes and their vectors' size.
    pub j: i64,
    pub d: i64,
    /// `[J, d]`: the codebook's vectors as a buffer of `vs`, never trained.
    pub buffer: Tensor,
    /// Tokens of one clip.
    pub tokens: i64,
    /// Of the learned positions and latents.
    pub init: nn::Init,
}

impl PerceiverShape {
    pub fn of(vs: &nn::Path, config: VideoDenoiserConfig, codebook: &Tensor) -> Self {
        let m = &config.model;
        let w = m.width as i64;
        let heads = match m.head_dim {
            Some(d) => Heads { count: m.heads as i64, dim: d as i64 },
            None => Heads::splitting(w, m.heads as i64),
        };
        let (j, d) = codebook.size2().expect("codebook [J, d]");
        assert_eq!(j, config.codebook_size, "codebook rows vs vqvae.codebook_size");
        let mut buffer = vs.zeros_no_train("codebook", &[j, d]);
        tch::no_grad(|| buffer.copy_(codebook));
        let init = nn::Init::Randn { mean: 0.0, stdev: 0.02 };
        Self { w, heads, ff: m.feed_forward, j, d, buffer, tokens: config.tokens, init, model: config.model }
    }
}

/// Code vectors `[B, L, d]` of ids `[B, L]` in `codebook` `[J, d]`; ids ≥ J
/// (action bins, [MASK]) give zeros.
pub(crate) fn code_vectors(codebook: &Tensor, ids: &Tensor) -> Tensor {
    let j = codebook.size()[0];
    let is_code = ids.lt(j);
    let safe = ids.where_self(&is_code, &ids.zeros_like());
    let v = codebook.index_select(0, &safe.flatten(0, -1)).view([ids.size()[0], ids.size()[1], -1]);
    v * is_code.unsqueeze(-1).to_kind(Kind::Float)
}

/// p_θ1 as trained in `dir` (its EMA weights, or the raw ones with `ema = false`), frozen.
pub fn load_video_model(
    dir: &Path,
    config: &Config,
    device: Device,
    ema: bool,
) -> Result<(nn::VarStore, VideoDenoiser, serde_json::Value)> {
    load_frozen_video_stage(dir, config, device, ema, ("pretrain", "p_θ1"), |vs, codebook, dim| {
        VideoDenoiser::new(vs, config, codebook, dim)
    })
}

/// A video model of `config`'s `[video_model]` that the stage `stage.0`
/// (named `stage.1` in errors) trained in `dir`, built by `build` over a
/// zero codebook that its weights file then fills in, and frozen.
pub(crate) fn load_frozen_video_stage<M>(
    dir: &Path,
    config: &Config,
    device: Device,
    ema: bool,
    (stage, name): (&str, &str),
    build: impl FnOnce(&nn::Path, &Tensor, i64) -> M,
) -> Result<(nn::VarStore, M, serde_json::Value)> {
    let state = read_state(dir)?;
    if state.stage != stage {
        bail!("{} holds a {} checkpoint, not {name}'s ({stage})", dir.display(), state.stage);
    }
    if state.inputs["video_model"] != json!(config.video_model) || state.inputs["grid"] != json!(config.token_grid()) {
        bail!("{name} in {} was trained with another [video_model] or token grid than this config's", dir.display());
    }
    let dim = state.inputs["language"]["dim"].as_i64().context("state.json: language.dim")?;
    let mut vs = nn::VarStore::new(device);
    let j = config.vqvae.codebook_size as i64;
    let zeros = Tensor::zeros([j, config.vqvae.code_dim as i64], (Kind::Float, device));
    let model = build(&vs.root(), &zeros, dim);
    let file = stage_file(dir, &state, if ema { EMA_FILE } else { MODEL_FILE });
    crate::checkpoint::load(&mut vs, &file)?;
    vs.freeze();
    Ok((vs, model, state.inputs))
}
