//! p_θ2, the action denoiser (the paper's §3.2): a causal GPT2 stack over
//! [timestep, language, z, noisy action tokens], where z is p_θ1's hidden
//! states for the future clip (detached: fine-tuning never reaches p_θ1), with
//! one output head per action dimension over its J* bins. With
//! `history_input` (beyond the paper) each z position also gets the history
//! clip's code vector at that place.

use crate::layers::{Block, LanguageEmbedding, TimeEmbedding};
use crate::perceiver::VideoPrediction;
use tch::nn::{self, Module};
use tch::Tensor;
use vpdd_config::Config;

#[derive(Debug)]
pub struct ActionDenoiser {
    time: TimeEmbedding,
    language: LanguageEmbedding,
    video: nn::Linear,
    /// With `history_input`: the history code at each z position (beyond the paper).
    history: Option<nn::Linear>,
    action: nn::Embedding,
    position: Tensor,
    blocks: Vec<Block>,
    ln_f: nn::LayerNorm,
    heads: Vec<nn::Linear>,
    /// J: unified action ids start here.
    first_action_id: i64,
    bins: i64,
    steps: i64,
    dims: i64,
    video_tokens: i64,
}

impl ActionDenoiser {
    /// p_θ2 of `config.action_model`, fed z of width `video_width`.
    pub fn new(vs: &nn::Path, config: &Config, video_width: i64, language_dim: i64) -> Self {
        let code_dim = config.vqvae.code_dim as i64;
        let m = &config.action_model;
        let w = m.width as i64;
        let vocab = config.vocab();
        let (steps, dims) = (config.actions.horizon as i64, config.actions.dims as i64);
        let video_tokens = config.tokens_per_clip() as i64;
        let bins = vocab.action as i64;
        Self {
            time: TimeEmbedding::new(vs / "time", w),
            language: LanguageEmbedding::new(vs / "language", language_dim, w),
            video: nn::linear(vs / "video", video_width, w, Default::default()),
            history: m.history_input.then(|| nn::linear(vs / "history", code_dim, w, Default::default())),
            // J* bins and [MASK].
            action: nn::embedding(vs / "action", bins + 1, w, Default::default()),
            position: vs.var("position", &[2 + video_tokens + steps * dims, w], nn::Init::Randn { mean: 0.0, stdev: 0.02 }),
            blocks: (0..m.layers).map(|i| Block::new(vs / "blocks" / i, w, m.heads as i64, m.inner as i64)).collect(),
            ln_f: nn::layer_norm(vs / "ln_f", vec![w], Default::default()),
            heads: (0..dims).map(|d| nn::linear(vs / "heads" / d, w, bins, Default::default())).collect(),
            first_action_id: vocab.video as i64,
            bins,
            steps,
            dims,
            video_tokens,
        }
    }

    /// x̃0's logits `[B, H·D, J*]` for the noisy actions `x_k` `[B, H·D]`
    /// (unified ids: bins J.., [MASK]) at steps `k` `[B]`, given p_θ1's
    /// output on the same noisy sequence (z `[B, L, W1]` and the history's
    /// code vectors) and the instruction embeddings `[B, D_l]`.
    pub fn forward(&self, video: &VideoPrediction, x_k: &Tensor, k: &Tensor, language: &Tensor) -> Tensor {
        let z = &video.hidden;
        let b = x_k.size()[0];
        let a = self.steps * self.dims;
        assert_eq!(x_k.size(), [b, a], "noisy action tokens [B, H·D]");
        assert_eq!(z.size()[..2], [b, self.video_tokens], "z [B, L, W]");
        let ids = (x_k - self.first_action_id).clamp(0, self.bins);
        let mut video_in = self.video.forward(&z.detach());
        if let Some(history) = &self.history {
            video_in = video_in + history.forward(&video.history.detach());
        }
        let seq = Tensor::cat(
            &[self.time.forward(k).unsqueeze(1), self.language.forward(language).unsqueeze(1), video_in, self.action.forward(&ids)],
            1,
        ) + &self.position;
        let mut h = seq;
        for block in &self.blocks {
            h = block.forward(&h, true);
        }
        let h = self.ln_f.forward(&h.narrow(1, 2 + self.video_tokens, a)).view([b, self.steps, self.dims, -1]);
        let per_dim: Vec<Tensor> = self.heads.iter().enumerate().map(|(d, head)| head.forward(&h.select(2, d as i64))).collect();
        Tensor::stack(&per_dim, 2).view([b, a, self.bins])
    }
}
