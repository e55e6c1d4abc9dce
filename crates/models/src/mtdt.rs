//! Video-MTDT, the paper's first baseline (§5, "Baselines"): a multi-task
//! Decision Transformer over the same video tokens and action bins as VPDD,
//! trained by behaviour cloning on the same demos. A causal GPT2 reads
//! [instruction (+ robot state), the history clip's codes, BOS, the plan's
//! first H·D − 1 action tokens] and predicts each of the H·D action tokens
//! from what precedes it; a decision decodes them one by one (greedy).
//!
//! It has p_θ2's sizes (`[action_model]`: layers, width, heads, inner) and
//! reads the history through the same frozen VQ-VAE code vectors as p_θ1,
//! so that what differs from VPDD is the method: no video prediction, no
//! diffusion. Returns-to-go are left out: every demo succeeds, so a return
//! token would be the same constant in every sequence.

use crate::gpt2::ProprioEmbedding;
use crate::layers::{linear, Block, LanguageEmbedding, Linear};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};
use vpdd_config::Config;

/// The name of its training stage (`state.json`'s `stage`).
pub const STAGE: &str = "mtdt";

/// What Video-MTDT is built from, taken from a [`Config`] in one place.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoMtdtConfig {
    pub layers: i64,
    pub width: i64,
    pub heads: i64,
    pub inner: i64,
    /// Tokens of one clip (the history's length).
    pub video_tokens: i64,
    /// H planned steps of D action tokens, each over J* bins.
    pub horizon: i64,
    pub action_dims: i64,
    pub bins: i64,
}

impl From<&Config> for VideoMtdtConfig {
    fn from(c: &Config) -> Self {
        let m = &c.action_model;
        Self {
            layers: m.layers as i64,
            width: m.width as i64,
            heads: m.heads as i64,
            inner: m.inner as i64,
            video_tokens: c.tokens_per_clip() as i64,
            horizon: c.actions.horizon as i64,
            action_dims: c.action_dims() as i64,
            bins: c.vocab().action as i64,
        }
    }
}

#[derive(Debug)]
pub struct VideoMtdt {
    /// `[J, d]`, the VQ-VAE's code vectors (a buffer, never trained).
    codebook: Tensor,
    code: Linear,
    language: LanguageEmbedding,
    proprio: Option<ProprioEmbedding>,
    /// J* bins and BOS.
    action: nn::Embedding,
    position: Tensor,
    blocks: Vec<Block>,
    ln_f: nn::LayerNorm,
    heads: Vec<Linear>,
    config: VideoMtdtConfig,
}

impl VideoMtdt {
    /// Video-MTDT of `config` over the VQ-VAE codebook `codebook` `[J, d]`,
    /// sentence embeddings of `language_dim` and, when `proprio_dims` > 0,
    /// the robot's state of that many values.
    pub fn new(vs: &nn::Path, config: impl Into<VideoMtdtConfig>, codebook: &Tensor, language_dim: i64, proprio_dims: i64) -> Self {
        let config = config.into();
        let w = config.width;
        let (j, d) = codebook.size2().expect("codebook [J, d]");
        let mut buffer = vs.zeros_no_train("codebook", &[j, d]);
        tch::no_grad(|| buffer.copy_(codebook));
        let a = config.horizon * config.action_dims;
        Self {
            codebook: buffer,
            code: linear(vs / "code", d, w),
            language: LanguageEmbedding::new(vs / "language", language_dim, w),
            proprio: (proprio_dims > 0).then(|| ProprioEmbedding::new(vs / "proprio", proprio_dims, w)),
            action: nn::embedding(vs / "action", config.bins + 1, w, Default::default()),
            position: vs.var("position", &[1 + config.video_tokens + a, w], nn::Init::Randn { mean: 0.0, stdev: 0.02 }),
            blocks: (0..config.layers).map(|i| Block::new(vs / "blocks" / i, w, config.heads, config.inner)).collect(),
            ln_f: nn::layer_norm(vs / "ln_f", vec![w], Default::default()),
            heads: (0..config.action_dims).map(|i| linear(vs / "heads" / i, w, config.bins)).collect(),
            config,
        }
    }

    /// Action tokens of a plan (H·D).
    pub fn action_tokens(&self) -> i64 {
        self.config.horizon * self.config.action_dims
    }

    /// Proprioceptive values it takes (0: none).
    pub fn proprio_dims(&self) -> i64 {
        self.proprio.as_ref().map_or(0, ProprioEmbedding::dims)
    }

    /// Sets the standardisation of the proprioception (as p_θ2's).
    pub fn set_proprio_stats(&self, mean: &Tensor, std: &Tensor) {
        self.proprio.as_ref().expect("Video-MTDT without proprioception").set_stats(mean, std);
    }

    /// The logits `[B, n, J*]` of action tokens 0..n given `history` codes
    /// `[B, L]`, the first n − 1 tokens `previous` `[B, n − 1]` (bins), the
    /// instruction embeddings `[B, D_l]` and, for a model with
    /// proprioception, the robot's state `[B, P]`. Token i is dimension i mod D.
    pub fn forward(&self, history: &Tensor, previous: &Tensor, language: &Tensor, proprio: Option<&Tensor>) -> Tensor {
        let (b, l) = history.size2().expect("history [B, L]");
        assert_eq!(l, self.config.video_tokens, "history tokens [B, L]");
        let n = previous.size()[1] + 1;
        assert!(n <= self.action_tokens(), "at most H·D action tokens");
        let codes = self.codebook.index_select(0, &history.flatten(0, -1)).view([b, l, -1]);
        let mut condition = self.language.forward(language);
        match (&self.proprio, proprio) {
            (Some(embed), Some(p)) => condition = condition + embed.forward(p),
            (None, None) => {}
            _ => panic!("Video-MTDT's proprioception and its input disagree"),
        }
        // BOS is id J*, after the bins.
        let bos = Tensor::full([b, 1], self.config.bins, (Kind::Int64, history.device()));
        let actions = self.action.forward(&Tensor::cat(&[bos, previous.shallow_clone()], 1));
        let seq = Tensor::cat(&[condition.unsqueeze(1), self.code.forward(&codes), actions], 1);
        let mut h = seq + self.position.narrow(0, 0, 1 + l + n);
        for block in &self.blocks {
            h = block.forward(&h, true);
        }
        let h = self.ln_f.forward(&h.narrow(1, 1 + l, n));
        let d = self.config.action_dims;
        let per_token: Vec<Tensor> = (0..n).map(|i| self.heads[(i % d) as usize].forward(&h.select(1, i))).collect();
        Tensor::stack(&per_token, 1)
    }

    /// The plan's H·D bins, each the most likely given those before it
    /// (greedy decoding): `[B, H·D]`.
    pub fn decode(&self, history: &Tensor, language: &Tensor, proprio: Option<&Tensor>) -> Tensor {
        let b = history.size()[0];
        let mut bins = Tensor::zeros([b, 0], (Kind::Int64, history.device()));
        for _ in 0..self.action_tokens() {
            let logits = self.forward(history, &bins, language, proprio);
            let next = logits.select(1, -1).argmax(-1, true);
            bins = Tensor::cat(&[bins, next], 1);
        }
        bins
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// Each action token's logits depend on the history, the instruction and
    /// the tokens before it, never on those after it (the causal mask), and
    /// greedy decoding gives H·D bins.
    #[test]
    fn each_token_sees_only_what_precedes_it() {
        tch::manual_seed(0);
        let c = crate::testing::small_diffusion_config();
        let vs = nn::VarStore::new(Device::Cpu);
        let codebook = Tensor::randn([c.vqvae.codebook_size as i64, c.vqvae.code_dim as i64], (Kind::Float, Device::Cpu));
        let m = VideoMtdt::new(&vs.root(), &c, &codebook, 8, 0);
        let (l, a) = (c.tokens_per_clip() as i64, m.action_tokens());
        let history = Tensor::randint(c.vqvae.codebook_size as i64, [2, l], (Kind::Int64, Device::Cpu));
        let language = Tensor::randn([2, 8], (Kind::Float, Device::Cpu));
        let previous = Tensor::randint(c.actions.bins as i64, [2, a - 1], (Kind::Int64, Device::Cpu));
        let logits = m.forward(&history, &previous, &language, None);
        assert_eq!(logits.size(), [2, a, c.actions.bins as i64]);
        // change token 1 (of A = 4): the logits of tokens 0 and 1 (which precede it or predict it)
        // stay, those of tokens 2 and 3 change
        assert_eq!(a, 4);
        let other = previous.copy();
        let _ = other.narrow(1, 1, 1).copy_(&((previous.narrow(1, 1, 1) + 1).remainder(c.actions.bins as i64)));
        let changed = m.forward(&history, &other, &language, None);
        let diff = |i: i64| (logits.select(1, i) - changed.select(1, i)).abs().max().double_value(&[]);
        for i in 0..=1 {
            assert!(diff(i) < 1e-6, "token {i} saw a later token: {}", diff(i));
        }
        assert!(diff(2) > 1e-6 && diff(3) > 1e-6, "tokens 2 and 3 must see token 1");
        // the history and the instruction reach every token
        let moved = m.forward(&history.ones_like(), &previous, &language, None);
        assert!((moved.select(1, 0) - logits.select(1, 0)).abs().max().double_value(&[]) > 1e-6);
        // a prefix gives the same logits as the whole sequence
        let prefix = m.forward(&history, &previous.narrow(1, 0, 2), &language, None);
        assert!((prefix - logits.narrow(1, 0, 3)).abs().max().double_value(&[]) < 1e-5);
        let plan = m.decode(&history, &language, None);
        assert_eq!(plan.size(), [2, a]);
        assert!(plan.min().int64_value(&[]) >= 0 && plan.max().int64_value(&[]) < c.actions.bins as i64);
    }
}
