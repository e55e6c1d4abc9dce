//! Unified discrete diffusion over video codes, action bins and [MASK]
//! (the paper's §2.3, §3.2 and Appendix A), independent of any network.
//!
//! The vocabulary has J video codes, J* action bins and one [MASK] (ids in
//! [`Vocab`]). The forward process keeps a token with probability α_k, moves
//! it to [MASK] with γ_k, and otherwise replaces it uniformly *within its own
//! modality* (β_k = (1-α_k-γ_k)/J for video, β*_k = (1-α_k-γ_k)/J* for
//! actions). Every transition of this family, one step or many, has the same
//! shape, so one routine ([`Diffusion::apply_transition`]) applies Q_k, Q̄_k
//! and Q_{s→k} alike.
//!
//! Everything is computed on log-probabilities shaped `[batch, positions,
//! J+J*+1]`. An impossible event is [`LOG_ZERO`] rather than -inf: exp() of it
//! is exactly 0 in f32 and f64, while sums and differences stay finite, so
//! backward passes never meet `-inf - -inf`.

mod layout;
mod loss;
mod posterior;
mod process;
mod reverse;
mod sampler;
mod schedule;
pub mod self_check;

pub use layout::SeqLayout;
pub use loss::{LossTerms, TimestepSampler};
pub use process::{sample_categorical, ForwardNoise};
pub use sampler::{step_schedule, truncate_top_r, Truncation};
pub use schedule::{Schedule, Transition};
pub use vpdd_config::Vocab;

use tch::{Device, Tensor};
use vpdd_config::DiffusionConfig;

/// log(0) as used throughout: finite, but exp() of it underflows to exactly 0.
pub const LOG_ZERO: f64 = -1.0e4;

/// Diffusion steps `k`, one per sequence, as the `[B]` int64 tensor on
/// `device` that the denoisers take.
pub fn steps_tensor(k: &[usize], device: Device) -> Tensor {
    Tensor::from_slice(&k.iter().map(|&k| k as i64).collect::<Vec<_>>()).to_device(device)
}

/// The diffusion process for one vocabulary and schedule.
#[derive(Debug, Clone)]
pub struct Diffusion {
    pub vocab: Vocab,
    pub schedule: Schedule,
}

impl Diffusion {
    pub fn new(vocab: Vocab, schedule: Schedule) -> Self {
        Self { vocab, schedule }
    }

    pub fn from_config(vocab: Vocab, config: &DiffusionConfig) -> Self {
        Self::new(vocab, Schedule::linear(config.timesteps as usize, config.alpha_bar, config.gamma_bar))
    }

    /// K.
    pub fn timesteps(&self) -> usize {
        self.schedule.timesteps()
    }
}
