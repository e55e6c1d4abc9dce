//! The SODA baseline of the paper's comparison (Hudson et al. 2023, "SODA:
//! Bottleneck Diffusion Models for Representation Learning"; set up as the
//! VPDD paper's Appendix "Baselines" describes it). An encoder E_SODA, a
//! Perceiver built like p_θ1's, reads the history clip and the instruction
//! into a bottleneck z = E_SODA(e_t, l), its N latents after the
//! self-attention blocks. A denoiser predicts the future clip's x̃0 from x_k
//! through z alone, a layer being the paper's two equations,
//! x = Attn(x_k, z) then x = Attn(x, x); the two are trained end to end with
//! the VLB on the same videos as p_θ1 (`vpdd baseline soda pretrain`).
//! Fine-tuning then feeds p_θ2 the frozen z in place of p_θ1's hidden states
//! ([`soda_head_config`]): the same z at every action-denoising step, where
//! VPDD's changes with x̃0 from step K down to 1 — the difference the paper
//! credits its lead over SODA to.
//!
//! The official code's `diffuser/models/soda_model.py` (`pretrainModel`)
//! wires its denoiser the other way round: z is the initial latent array of
//! a Perceiver that reads x_k in, self-attends and is read out at x_k's
//! positions. Both keep the history behind z; the paper's equations are
//! the ones followed here.
//!
//! Unlike p_θ1, nothing of the history reaches the denoiser except through
//! z (`video_model.history_skip` is not used), or z would not be a
//! bottleneck. Sizes are `[video_model]`'s: latents, width, heads, feed-forward,
//! and `blocks` both for the encoder's self-attention and the denoiser's layers.

use crate::gpt2::ActionDenoiserConfig;
use crate::layers::{linear, Activation, Block, CrossBlock, LanguageEmbedding, Linear, Mlp, TimeEmbedding};
use crate::perceiver::{code_vectors, load_frozen_video_stage, PerceiverShape, VideoDenoiserConfig};
use anyhow::Result;
use std::path::Path;
use tch::nn::{self, Module};
use tch::{Device, Tensor};
use vpdd_config::Config;

/// The stage name of a pre-trained SODA in its `state.json`.
pub const PRETRAIN_STAGE: &str = "soda-pretrain";
/// The stage name of p_θ2 fine-tuned on SODA's z.
pub const HEAD_STAGE: &str = "soda-diffusion";

#[derive(Debug)]
pub struct Soda {
    /// `[J, d]`, the VQ-VAE's code vectors (a buffer, never trained).
    codebook: Tensor,
    // E_SODA
    language: LanguageEmbedding,
    history: Mlp,
    /// `[1 + L, W]`: the instruction's and the history positions' places.
    input_position: Tensor,
    ln_in: nn::LayerNorm,
    latents: Tensor,
    read_in: CrossBlock,
    blocks: Vec<Block>,
    ln_z: nn::LayerNorm,
    // The denoiser
    time: TimeEmbedding,
    future: Mlp,
    /// `[L, W]`: the future positions' places.
    future_position: Tensor,
    ln_future: nn::LayerNorm,
    /// Per layer: x = Attn(x, z), then x = Attn(x, x).
    layers: Vec<(CrossBlock, Block)>,
    ln_out: nn::LayerNorm,
    head: Linear,
    tokens: i64,
    width: i64,
    latent_count: i64,
}

impl Soda {
    /// SODA of `config`'s `[video_model]` sizes (a [`Config`] converts), over
    /// the VQ-VAE codebook `codebook` `[J, d]` and sentence embeddings of `language_dim`.
    pub fn new(vs: &nn::Path, config: impl Into<VideoDenoiserConfig>, codebook: &Tensor, language_dim: i64) -> Self {
        let PerceiverShape { model: m, w, heads, ff, j, d, buffer, tokens, init } = PerceiverShape::of(vs, config.into(), codebook);
        let enc = vs / "encoder";
        let den = vs / "denoiser";
        Self {
            codebook: buffer,
            language: LanguageEmbedding::new(&enc / "language", language_dim, w),
            history: Mlp::new(&enc / "history", d, w, w, Activation::Mish),
            input_position: enc.var("position", &[1 + tokens, w], init),
            ln_in: nn::layer_norm(&enc / "ln_in", vec![w], Default::default()),
            latents: enc.var("latents", &[m.latents as i64, w], init),
            read_in: CrossBlock::new(&enc / "read_in", w, heads, ff, 4 * w),
            blocks: (0..m.blocks).map(|i| Block::shaped(&enc / "blocks" / i, w, heads, ff, 4 * w)).collect(),
            ln_z: nn::layer_norm(&enc / "ln_z", vec![w], Default::default()),
            time: TimeEmbedding::new(&den / "time", w),
            future: Mlp::new(&den / "future", d, w, w, Activation::Mish),
            future_position: den.var("position", &[tokens, w], init),
            ln_future: nn::layer_norm(&den / "ln_in", vec![w], Default::default()),
            layers: (0..m.blocks.max(1))
                .map(|i| {
                    let layer = &den / "layers" / i;
                    (CrossBlock::new(&layer / "cross", w, heads, ff, 4 * w), Block::shaped(&layer / "self", w, heads, ff, 4 * w))
                })
                .collect(),
            ln_out: nn::layer_norm(&den / "ln_out", vec![w], Default::default()),
            head: linear(&den / "head", w, j),
            tokens,
            width: w,
            latent_count: m.latents as i64,
        }
    }

    /// The width of z's vectors.
    pub fn width(&self) -> i64 {
        self.width
    }

    /// N, z's vectors per history clip.
    pub fn latents(&self) -> i64 {
        self.latent_count
    }

    /// z `[B, N, W]` = E_SODA(history clip's codes `[B, L]`, instruction embeddings `[B, D_l]`).
    pub fn represent(&self, history: &Tensor, language: &Tensor) -> Tensor {
        let b = history.size()[0];
        assert_eq!(history.size(), [b, self.tokens], "history tokens [B, L]");
        let h_x = self.history.forward(&code_vectors(&self.codebook, history));
        let h_l = self.language.forward(language).unsqueeze(1);
        let h = self.ln_in.forward(&(Tensor::cat(&[h_l, h_x], 1) + &self.input_position));
        let mut z = self.read_in.forward(&self.latents.unsqueeze(0).expand([b, -1, -1], false), &h);
        for block in &self.blocks {
            z = block.forward(&z, false);
        }
        self.ln_z.forward(&z)
    }

    /// x̃0's logits `[B, L, J]` at the future clip's positions for the noisy
    /// future clip `x_k` `[B, L]` (unified ids) at steps `k` `[B]`, given z alone.
    pub fn denoise(&self, z: &Tensor, x_k: &Tensor, k: &Tensor) -> Tensor {
        let b = x_k.size()[0];
        assert_eq!(x_k.size(), [b, self.tokens], "noisy future tokens [B, L]");
        assert_eq!(z.size(), [b, self.latent_count, self.width], "z [B, N, W]");
        // The timestep conditions multiplicatively, as in p_θ1.
        let h_t = self.time.forward(k).unsqueeze(1);
        let h_y = self.future.forward(&code_vectors(&self.codebook, x_k));
        let mut x = self.ln_future.forward(&(h_y * &h_t + &self.future_position));
        for (cross, own) in &self.layers {
            x = own.forward(&cross.forward(&x, z), false);
        }
        self.head.forward(&self.ln_out.forward(&x))
    }

    /// [`Self::denoise`] of [`Self::represent`]: what pre-training trains.
    pub fn forward(&self, history: &Tensor, x_k: &Tensor, k: &Tensor, language: &Tensor) -> Tensor {
        self.denoise(&self.represent(history, language), x_k, k)
    }
}

/// p_θ2's config under `c` with z SODA's N latents: nothing else of p_θ2
/// changes, so the comparison with VPDD is of the representation alone. z
/// has no grid place a position, so it carries no history code and no
/// token-grid coordinates.
pub fn soda_head_config(c: &Config) -> ActionDenoiserConfig {
    crate::feature_head::head_config_over(c, c.video_model.latents as i64)
}

/// SODA as pre-trained in `dir` (its EMA weights, or the raw ones with
/// `ema = false`), frozen, with the inputs it was trained on.
pub fn load_soda(dir: &Path, config: &Config, device: Device, ema: bool) -> Result<(nn::VarStore, Soda, serde_json::Value)> {
    load_frozen_video_stage(dir, config, device, ema, (PRETRAIN_STAGE, "SODA"), |vs, codebook, dim| Soda::new(vs, config, codebook, dim))
}
