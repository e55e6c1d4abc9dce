//! The VPDD policy: the last 4 frames (filled at an episode's start as `data.history_fill` says)
//! are encoded by the VQ-VAE; video and action tokens are denoised jointly
//! from all-[MASK] (p_θ1 gives x̃0 for the future clip and z, p_θ2 gives x̃0
//! for the actions from z, at every reverse step); the first of the H
//! decoded actions is executed and the policy replans at the next step.

use anyhow::{ensure, Context, Result};
use std::path::Path;
use std::time::Instant;
use tch::nn;
use tch::{Device, Kind, Tensor};
use vpdd_config::{ActionDecoding, Config};
use vpdd_data::ActionTokenizer;
use vpdd_diffusion::{Diffusion, SeqLayout};
use vpdd_models::vqvae::encode_clips;
use vpdd_models::vqvae::TrainedVqVae;
use vpdd_models::{ActionDenoiser, VideoDenoiser};
use vpdd_text::Instructions;

pub struct Policy {
    pub config: Config,
    pub vqvae: TrainedVqVae,
    pub video: VideoDenoiser,
    pub action: ActionDenoiser,
    pub tokenizer: ActionTokenizer,
    pub instructions: Instructions,
    /// Reverse steps per decision (≤ K; fewer skip steps).
    pub steps: usize,
    diffusion: Diffusion,
    _weights: Vec<nn::VarStore>,
}

/// What the policy decided for one history.
#[derive(Debug, Clone)]
pub struct Decision {
    /// The action to execute now.
    pub action: Vec<f32>,
    /// All H planned actions.
    pub plan: Vec<Vec<f32>>,
    /// The imagined future clip's codes (t·h·w).
    pub imagined: Vec<u16>,
}

impl Policy {
    /// The trained policy: VQ-VAE, p_θ1 (pre-training folder) and p_θ2
    /// (fine-tuning folder), EMA weights, checked to belong together.
    pub fn load(config: &Config, vqvae: TrainedVqVae, pretrain: &Path, finetune: &Path, instructions: Instructions) -> Result<Self> {
        let dev = vqvae.vs.device();
        require_frames_of(&vqvae, config)?;
        let (video_vs, video, video_inputs) = vpdd_models::perceiver::load_video_model(pretrain, config, dev, true)?;
        require_trained_on("p_θ1", pretrain, &video_inputs, &vqvae, &instructions)?;
        let (action_vs, action, tokenizer, action_inputs) =
            vpdd_models::gpt2::load_action_model(finetune, config, video.width(), dev, true)?;
        ensure!(
            action_inputs["video_model_inputs"] == video_inputs,
            "p_θ2 in {} was fine-tuned on another p_θ1 than the one in {}",
            finetune.display(),
            pretrain.display()
        );
        Ok(Self::from_parts(config, vqvae, video, action, tokenizer, instructions, vec![video_vs, action_vs]))
    }

    /// A policy from networks in memory (tests, benchmarks); `weights` keeps their stores alive.
    pub fn from_parts(
        config: &Config,
        vqvae: TrainedVqVae,
        video: VideoDenoiser,
        action: ActionDenoiser,
        tokenizer: ActionTokenizer,
        instructions: Instructions,
        weights: Vec<nn::VarStore>,
    ) -> Self {
        Self {
            config: config.clone(),
            diffusion: Diffusion::from_config(config.vocab(), &config.diffusion),
            steps: config.eval.sample_steps as usize,
            vqvae,
            video,
            action,
            tokenizer,
            instructions,
            _weights: weights,
        }
    }

    fn device(&self) -> Device {
        self.vqvae.vs.device()
    }

    /// The weight stores of p_θ1 and p_θ2, in that order (for tests that
    /// give a network known outputs).
    pub fn weights(&self) -> &[nn::VarStore] {
        &self._weights
    }

    pub fn layout(&self) -> SeqLayout {
        SeqLayout::new(self.config.tokens_per_clip() as usize, self.config.action_tokens() as usize)
    }

    /// Proprioceptive values per decision the policy takes (0: none).
    pub fn proprio_dims(&self) -> usize {
        self.action.proprio_dims() as usize
    }

    /// One decision per history clip (`F × (views · S) × S × 3` u8 each), in one
    /// batched reverse process. `proprio` holds the robot's state at each
    /// history's last frame (ignored, and may be empty, for a policy that
    /// takes none).
    pub fn act(&self, histories: &[Vec<u8>], proprio: &[Vec<f32>], instructions: &[&str]) -> Result<Vec<Decision>> {
        Ok(self.act_timed(histories, proprio, instructions)?.0)
    }

    /// [`Self::act`], with where its time went.
    pub fn act_timed(&self, histories: &[Vec<u8>], proprio: &[Vec<f32>], instructions: &[&str]) -> Result<(Vec<Decision>, DecisionTimes)> {
        let start = Instant::now();
        ensure!(histories.len() == instructions.len() && !histories.is_empty(), "one instruction per history, at least one");
        let _guard = tch::no_grad_guard();
        let dev = self.device();
        let b = histories.len();
        let proprio = proprio_tensor(proprio, b, self.proprio_dims(), dev)?;
        // The current frame is each history clip's last.
        let frame = self.action.takes_frames().then(|| current_frames(&self.config, histories, dev));
        let layout = self.layout();
        let (l, a) = (layout.video as i64, layout.action as i64);
        let history = history_codes(&self.vqvae, histories)?;
        let _precision = vpdd_models::precision::products_in(self.config.precision);
        let language = self.instructions.batch(instructions, dev)?;
        let mut times = DecisionTimes { encode_ms: ms_since(start), ..Default::default() };
        let shared = Instant::now();
        let d = &self.diffusion;
        let j = self.config.vocab().video as i64;
        // p_θ2's logits at the last reverse step, for argmax and median decoding.
        let mut last_action_logits: Option<Tensor> = None;
        // What the reverse steps share is embedded once per decision.
        let video_context = self.video.context(&history, &language);
        let action_context = self.action.context(Some(video_context.history_codes()), &language, proprio.as_ref(), frame.as_ref(), None);
        times.shared_ms = ms_since(shared);
        let sampling = Instant::now();
        let x = d.sample(&layout, b, self.steps, vpdd_diffusion::Truncation::of(&self.config.diffusion), dev, |x_k, k| {
            let kt = vpdd_diffusion::steps_tensor(k, dev);
            let t = Instant::now();
            let video = self.video.forward_in(&video_context, &x_k.narrow(1, 0, l), &kt);
            times.video_ms += ms_since(t);
            let t = Instant::now();
            let action = self.action.forward_in(&action_context, &video.hidden, &x_k.narrow(1, l, a), &kt);
            times.action_ms += ms_since(t);
            let log_x0 = d.log_x0_from_logits(&layout, Some(&video.logits), Some(&action));
            last_action_logits = Some(action);
            log_x0
        });
        times.bookkeeping_ms = ms_since(sampling) - times.video_ms - times.action_ms;
        let decisions = decisions_of(&self.tokenizer, &with_decoded_actions(&self.config, x, last_action_logits, l), layout.video, j)?;
        times.total_ms = ms_since(start);
        Ok((decisions, times))
    }
}

/// Where one batched decision's time went, in ms (libtorch on the CPU runs
/// each op to completion, so wall times split exactly).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DecisionTimes {
    /// The VQ-VAE's encoding of the histories, frames, proprioception, language.
    pub encode_ms: f64,
    /// The per-decision embeddings every reverse step shares (p_θ1's and p_θ2's contexts).
    pub shared_ms: f64,
    /// p_θ1's and p_θ2's forwards, summed over the reverse steps.
    pub video_ms: f64,
    pub action_ms: f64,
    /// The sampler's own work: truncation, posterior, draws.
    pub bookkeeping_ms: f64,
    pub total_ms: f64,
}

impl DecisionTimes {
    pub fn add(&mut self, o: &Self) {
        *self = self.zip(o, |a, b| a + b);
    }

    pub fn scaled(&self, f: f64) -> Self {
        self.zip(self, |a, _| a * f)
    }

    /// The sampler's bookkeeping as a share of the reverse steps (bookkeeping
    /// and both networks' forwards).
    pub fn bookkeeping_share(&self) -> f64 {
        self.bookkeeping_ms / (self.bookkeeping_ms + self.video_ms + self.action_ms).max(1e-9)
    }

    fn zip(&self, o: &Self, f: impl Fn(f64, f64) -> f64) -> Self {
        Self {
            encode_ms: f(self.encode_ms, o.encode_ms),
            shared_ms: f(self.shared_ms, o.shared_ms),
            video_ms: f(self.video_ms, o.video_ms),
            action_ms: f(self.action_ms, o.action_ms),
            bookkeeping_ms: f(self.bookkeeping_ms, o.bookkeeping_ms),
            total_ms: f(self.total_ms, o.total_ms),
        }
    }
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// The current frame of each history clip (its last) `[B, 3, views·S, S]` in [0, 1].
pub(crate) fn current_frames(config: &Config, histories: &[Vec<u8>], dev: Device) -> Tensor {
    let (size, bytes) = (config.data.frame_size as usize, config.data.frame_bytes());
    let last: Vec<u8> = histories.iter().flat_map(|h| h[h.len().saturating_sub(bytes)..].iter().copied()).collect();
    vpdd_models::frame::frames_to_tensor(&last, size, config.data.views() as usize, dev)
}

/// The sampled sequences `x` `[B, L + A]` with their action positions
/// replaced by the argmax or the median bin of p_θ2's last logits where
/// `eval.action_decoding` says so.
pub(crate) fn with_decoded_actions(config: &Config, x: Tensor, last_action_logits: Option<Tensor>, l: i64) -> Tensor {
    let bins = match (config.eval.action_decoding, last_action_logits) {
        (ActionDecoding::Argmax, Some(logits)) => logits.argmax(-1, false),
        (ActionDecoding::Median, Some(logits)) => median_bins(&logits),
        _ => return x,
    };
    let j = config.vocab().video as i64;
    Tensor::cat(&[x.narrow(1, 0, l), bins.to_kind(x.kind()) + j], 1)
}

/// The median bin of each distribution `logits` `[.., N]` over ordered bins:
/// the first bin whose cumulative probability reaches one half.
pub(crate) fn median_bins(logits: &Tensor) -> Tensor {
    let n = *logits.size().last().expect("logits over bins");
    let cdf = logits.to_kind(Kind::Float).softmax(-1, Kind::Float).cumsum(-1, Kind::Float);
    cdf.lt(0.5).sum_dim_intlist(-1, false, Kind::Int64).clamp_max(n - 1)
}

/// The decisions of sampled sequences `x` `[B, video + A]`: the first
/// `video` positions are the imagined future clip's codes, the rest action
/// ids (`first_action`, J, + bin).
pub(crate) fn decisions_of(tokenizer: &ActionTokenizer, x: &Tensor, video: usize, first_action: i64) -> Result<Vec<Decision>> {
    let len = x.size()[1] as usize;
    let x = Vec::<i64>::try_from(x.to_device(Device::Cpu).to_kind(Kind::Int64).flatten(0, -1))?;
    x.chunks(len)
        .map(|row| {
            let (codes, actions) = row.split_at(video);
            let bins: Vec<u16> = actions
                .iter()
                .map(|&id| u16::try_from(id - first_action).context("a sampled action id outside the action bins"))
                .collect::<Result<_>>()?;
            let plan = decode_plan(tokenizer, &bins)?;
            Ok(Decision { action: plan[0].clone(), plan, imagined: codes.iter().map(|&c| c as u16).collect() })
        })
        .collect()
}

/// Refuses a VQ-VAE trained on other frames (size, cameras) than `config`'s.
pub(crate) fn require_frames_of(vqvae: &TrainedVqVae, config: &Config) -> Result<()> {
    ensure!(
        vqvae.config.data.cameras() == config.data.cameras() && vqvae.config.data.frame_size == config.data.frame_size,
        "the VQ-VAE in {} was trained on {}-px frames of {}, this config's are {}-px of {} (data.frame_size, data.cameras)",
        vqvae.weights.display(),
        vqvae.config.data.frame_size,
        vqvae.config.data.cameras().join(" + "),
        config.data.frame_size,
        config.data.cameras().join(" + ")
    );
    Ok(())
}

/// Refuses a network (`what`, trained in `dir` with the stage `inputs`)
/// whose tokens came from another VQ-VAE than `vqvae`, or whose
/// instructions another encoder embedded than `instructions`'.
pub(crate) fn require_trained_on(
    what: &str,
    dir: &Path,
    inputs: &serde_json::Value,
    vqvae: &TrainedVqVae,
    instructions: &Instructions,
) -> Result<()> {
    ensure!(
        inputs["vqvae"] == serde_json::json!(vqvae.hash),
        "{what} in {} was trained on tokens of VQ-VAE {}, not of {} ({})",
        dir.display(),
        inputs["vqvae"],
        vqvae.hash,
        vqvae.weights.display()
    );
    ensure!(
        inputs["language"]["encoder"] == serde_json::json!(instructions.encoder),
        "{what} in {} was trained with instructions embedded by {}, not by {}",
        dir.display(),
        inputs["language"]["encoder"],
        instructions.encoder
    );
    Ok(())
}

/// The robot's state at each of `b` decisions as `[b, p]` (none when the
/// policy takes none, `p` = 0), refused when the rows do not fit.
pub(crate) fn proprio_tensor(proprio: &[Vec<f32>], b: usize, p: usize, dev: Device) -> Result<Option<Tensor>> {
    if p == 0 {
        return Ok(None);
    }
    ensure!(
        proprio.len() == b && proprio.iter().all(|row| row.len() == p),
        "this policy takes {p} proprioceptive values per decision; got {} rows for {b} histories",
        proprio.len()
    );
    Ok(Some(Tensor::from_slice(&proprio.concat()).view([b as i64, p as i64]).to_device(dev)))
}

/// The H planned actions of a plan's H·D bins.
pub(crate) fn decode_plan(tokenizer: &ActionTokenizer, bins: &[u16]) -> Result<Vec<Vec<f32>>> {
    Ok(bins.chunks(tokenizer.dims.len()).map(|step| tokenizer.decode(step)).collect::<Result<Vec<_>, _>>()?)
}

/// The history clips' codes `[B, L]` on the VQ-VAE's device.
pub(crate) fn history_codes(vqvae: &TrainedVqVae, histories: &[Vec<u8>]) -> Result<Tensor> {
    let codes = encode_clips(vqvae, &histories.concat())?;
    let codes = Tensor::from_slice(&codes.iter().map(|&c| c as i64).collect::<Vec<_>>());
    Ok(codes.view([histories.len() as i64, -1]).to_device(vqvae.vs.device()))
}

/// The future clip's codes that p_θ1 alone predicts from history codes `[B, L]`
/// (the paper's video prediction): a reverse process over video positions only.
pub fn predict_future(video: &VideoDenoiser, config: &Config, history: &Tensor, language: &Tensor, steps: usize) -> Tensor {
    let d = Diffusion::from_config(config.vocab(), &config.diffusion);
    let layout = SeqLayout::new(config.tokens_per_clip() as usize, 0);
    let dev = history.device();
    let context = video.context(history, language);
    d.sample(&layout, history.size()[0] as usize, steps, vpdd_diffusion::Truncation::of(&config.diffusion), dev, |x_k, k| {
        let kt = vpdd_diffusion::steps_tensor(k, dev);
        d.log_x0_from_logits(&layout, Some(&video.forward_in(&context, x_k, &kt).logits), None)
    })
}

/// Proprioceptive values a p_θ2 of `config` takes in Meta-World (0 when
/// `action_model.proprio` is off).
pub fn meta_world_proprio_dims(config: &Config) -> i64 {
    if config.action_model.proprio {
        vpdd_sim::PROPRIO_DIMS as i64
    } else {
        0
    }
}

/// The width of a random policy's instruction embeddings: fixed vectors, one
/// per instruction, that only have to differ, so a small width does.
const RANDOM_INSTRUCTION_DIM: i64 = 8;

impl Policy {
    /// A policy of randomly initialised networks at `config`'s sizes, with
    /// uniform action bins over [-1, 1] and a fixed embedding for each of
    /// `instructions`: what benchmarks and smoke tests run.
    pub fn random(config: &Config, instructions: &[&str]) -> Result<Self> {
        let dev = vpdd_models::vqvae::device(config);
        let vqvae = vpdd_models::testing::random_vqvae(config, "random");
        let dim = RANDOM_INSTRUCTION_DIM;
        let codebook = vqvae.model.codebook.embeddings.detach();
        let video_vs = nn::VarStore::new(dev);
        let video = VideoDenoiser::new(&video_vs.root(), config, &codebook, dim);
        let action_vs = nn::VarStore::new(dev);
        let action = ActionDenoiser::new(&action_vs.root(), config, video.width(), dim, meta_world_proprio_dims(config));
        let d = config.actions.dims as usize;
        let range: Vec<f32> = [vec![-1.0f32; d], vec![1.0f32; d]].concat();
        let tokenizer = ActionTokenizer::fit(
            vpdd_config::Binning::Uniform,
            config.actions.bins as usize,
            d,
            &[vpdd_data::EpisodeActions { name: "[-1, 1]", actions: &range }],
        )?;
        let table = instructions
            .iter()
            .enumerate()
            .map(|(i, s)| (s.to_string(), (0..dim).map(|j| ((i as i64 * 7 + j) as f32).sin()).collect()))
            .collect();
        let instructions = Instructions { encoder: "random".into(), dim, table };
        Ok(Self::from_parts(config, vqvae, video, action, tokenizer, instructions, vec![video_vs, action_vs]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A p_θ2 whose logits ignore their input: bin 7 gets the largest
    /// logit, bin 3 one just below, so that both sit inside the top-0.88 mass.
    fn policy_preferring_bin_7(decoding: ActionDecoding) -> Policy {
        policy_with_bin_logits(decoding, &[(7, 8.0), (3, 7.8)])
    }

    /// A p_θ2 whose logits ignore their input: `logits` at the bins named,
    /// 0 at the others.
    fn policy_with_bin_logits(decoding: ActionDecoding, logits: &[(i64, f64)]) -> Policy {
        tch::manual_seed(3);
        let mut c: Config = vpdd_models::testing::small_diffusion_config();
        c.actions.dims = 4;
        c.eval.sample_steps = 4;
        c.eval.action_decoding = decoding;
        // The paper's r, whose top mass holds both of the preferred bins.
        c.diffusion.truncation = 0.88;
        let p = Policy::random(&c, &["reach the goal"]).unwrap();
        tch::no_grad(|| {
            for (name, mut v) in p._weights[1].variables() {
                if name.starts_with("heads.") {
                    let _ = v.zero_();
                    if name.ends_with(".bias") {
                        for &(bin, logit) in logits {
                            let _ = v.get(bin).fill_(logit);
                        }
                    }
                }
            }
        });
        p
    }

    fn executed_bins(p: &Policy) -> Vec<u16> {
        let clip = p.config.data.clip_frames as usize * p.config.data.frame_bytes();
        let histories: Vec<Vec<u8>> = (0..6).map(|i| vec![(i * 40) as u8; clip]).collect();
        let decisions = p.act(&histories, &[], &["reach the goal"; 6]).unwrap();
        decisions.iter().flat_map(|d| d.plan.iter().flat_map(|a| p.tokenizer.encode(a).unwrap())).collect()
    }

    /// A decision's time splits into its parts: both networks ran, none is
    /// negative, and they add up to no more than the whole.
    #[test]
    fn a_timed_decision_splits_into_its_parts() {
        let p = policy_preferring_bin_7(ActionDecoding::Sample);
        let clip = p.config.data.clip_frames as usize * p.config.data.frame_bytes();
        let (decisions, t) = p.act_timed(&vec![vec![90u8; clip]; 3], &[], &["reach the goal"; 3]).unwrap();
        assert_eq!(decisions.len(), 3);
        let parts = [t.encode_ms, t.shared_ms, t.video_ms, t.action_ms, t.bookkeeping_ms];
        assert!(parts.iter().all(|&x| x >= 0.0) && t.video_ms > 0.0 && t.action_ms > 0.0, "{t:?}");
        assert!(parts.iter().sum::<f64>() <= t.total_ms * 1.0001, "{t:?}");
        let share = t.bookkeeping_share();
        assert!((share - t.bookkeeping_ms / (t.bookkeeping_ms + t.video_ms + t.action_ms)).abs() < 1e-12 && share < 1.0);
        let mean = t.scaled(0.5);
        assert_eq!((mean.total_ms, mean.action_ms), (t.total_ms / 2.0, t.action_ms / 2.0));
    }

    /// Argmax decoding takes x̃0's most probable bin at every action
    /// position; the paper's sampler draws from the top-r mass and so also
    /// commits the runner-up.
    #[test]
    fn argmax_decoding_commits_the_most_probable_bin_where_sampling_draws_others() {
        let argmax = executed_bins(&policy_preferring_bin_7(ActionDecoding::Argmax));
        assert_eq!(argmax.len(), 6 * 2 * 4, "6 decisions of 2 steps × 4 dims");
        assert!(argmax.iter().all(|&b| b == 7), "{argmax:?}");
        let sampled = executed_bins(&policy_preferring_bin_7(ActionDecoding::Sample));
        assert!(sampled.contains(&7) && sampled.contains(&3), "{sampled:?}");
        assert!(sampled.iter().all(|&b| b == 7 || b == 3), "only the two bins inside the top-r mass: {sampled:?}");
    }

    /// Median decoding commits, at every action position, the bin where the
    /// cumulative probability first reaches one half: with bin 7 the most
    /// probable (p ≈ 0.45) and bins 2 and 3 at p ≈ 0.27 each, that is bin 3,
    /// not the argmax's 7.
    #[test]
    fn median_decoding_commits_the_bin_where_half_the_probability_is_reached() {
        let median = executed_bins(&policy_with_bin_logits(ActionDecoding::Median, &[(7, 8.0), (2, 7.5), (3, 7.5)]));
        assert_eq!(median.len(), 6 * 2 * 4);
        assert!(median.iter().all(|&b| b == 3), "{median:?}");
    }

    /// The median bin minimises the expected distance in bins, Σ_i p_i |i − m|
    /// (checked against every m by brute force), on random distributions.
    #[test]
    fn the_median_bin_minimises_the_expected_distance_in_bins() {
        tch::manual_seed(11);
        let logits = Tensor::randn([64, 9], (Kind::Float, Device::Cpu)) * 3.0;
        let median = Vec::<i64>::try_from(median_bins(&logits)).unwrap();
        let p = Vec::<f64>::try_from(logits.softmax(-1, Kind::Double).flatten(0, -1)).unwrap();
        for (row, &m) in median.iter().enumerate() {
            let p = &p[row * 9..(row + 1) * 9];
            let cost = |m: i64| (0..9).map(|i| p[i as usize] * (i - m).abs() as f64).sum::<f64>();
            let best = (0..9).map(cost).fold(f64::INFINITY, f64::min);
            assert!(cost(m) <= best + 1e-9, "row {row}: bin {m} costs {} > {best}", cost(m));
        }
    }
}
