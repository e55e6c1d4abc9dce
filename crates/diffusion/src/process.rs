//! The forward process q and its posterior, in log space.

use crate::{Diffusion, Transition, LOG_ZERO};
use tch::{Kind, Tensor};

/// A transition's log-coefficients for each sequence of a batch, `[B, 1, 1]`,
/// so that sequences may sit at different k.
pub(crate) struct LogCoefficients {
    pub alpha: Tensor,
    pub gamma: Tensor,
    pub beta_video: Tensor,
    pub beta_action: Tensor,
}

fn ln(x: f64) -> f64 {
    if x > 0.0 {
        x.ln().max(LOG_ZERO)
    } else {
        LOG_ZERO
    }
}

impl Diffusion {
    pub(crate) fn log_coefficients(&self, ts: &[Transition], like: &Tensor) -> LogCoefficients {
        let column = |f: &dyn Fn(&Transition) -> f64| {
            let v: Vec<f64> = ts.iter().map(|t| ln(f(t))).collect();
            Tensor::from_slice(&v).to_kind(like.kind()).to_device(like.device()).view([-1, 1, 1])
        };
        LogCoefficients {
            alpha: column(&|t| t.alpha),
            gamma: column(&|t| t.gamma),
            beta_video: column(&|t| t.beta(self.vocab.video)),
            beta_action: column(&|t| t.beta(self.vocab.action)),
        }
    }

    /// `[B, L, N]` log one-hot of token ids `[B, L]`.
    pub fn log_onehot(&self, ids: &Tensor, kind: Kind) -> Tensor {
        let mut size = ids.size();
        size.push(self.vocab.size() as i64);
        Tensor::full(size.as_slice(), LOG_ZERO, (kind, ids.device())).scatter_value(-1, &ids.unsqueeze(-1), 0.0)
    }

    /// Q p for a batch of (not necessarily normalised) distributions `log_p`
    /// over the unified vocabulary: the column view of Q.
    ///
    /// For a class c of modality m: (Q p)(c) = α p(c) + β_m Σ_{c'∈m} p(c');
    /// for [MASK]: (Q p)(M) = γ Σ_{c'≠M} p(c') + p(M).
    pub(crate) fn apply_transition(&self, log_p: &Tensor, ts: &[Transition]) -> Tensor {
        let c = self.log_coefficients(ts, log_p);
        let (j, ja) = (self.vocab.video as i64, self.vocab.action as i64);
        let lv = log_p.narrow(-1, 0, j);
        let la = log_p.narrow(-1, j, ja);
        let lm = log_p.narrow(-1, j + ja, 1);
        let sv = lv.logsumexp([-1], true);
        let sa = la.logsumexp([-1], true);
        let out_v = (&lv + &c.alpha).logaddexp(&(&sv + &c.beta_video));
        let out_a = (&la + &c.alpha).logaddexp(&(&sa + &c.beta_action));
        let out_m = (sv.logaddexp(&sa) + &c.gamma).logaddexp(&lm);
        Tensor::cat(&[out_v, out_a, out_m], -1).clamp_min(LOG_ZERO)
    }

    /// log q(x_k | x_0) for a distribution over x_0 `[B, L, N]` (one-hot for
    /// data, x̃0 for a model's prediction); `k[b]` is sequence b's step.
    pub fn q_xk_given_x0(&self, log_x0: &Tensor, k: &[usize]) -> Tensor {
        let ts: Vec<Transition> = k.iter().map(|&k| self.schedule.cumulative(k)).collect();
        self.apply_transition(log_x0, &ts)
    }

    /// log q(x_k | x_{k-1}) for a distribution over x_{k-1}.
    pub fn q_xk_given_xkm1(&self, log_xkm1: &Tensor, k: &[usize]) -> Tensor {
        let ts: Vec<Transition> = k.iter().map(|&k| self.schedule.step(k)).collect();
        self.apply_transition(log_xkm1, &ts)
    }

    /// Draws x_k ~ q(x_k | x_0) for token ids `x0` `[B, L]` directly: kept
    /// with ᾱ_k, [MASK] with γ̄_k, else uniform over the token's modality.
    pub fn q_sample(&self, x0: &Tensor, k: &[usize]) -> Tensor {
        self.q_sample_with(x0, k, &self.forward_noise(&x0.size(), x0.device()))
    }

    /// The random draws of [`Self::q_sample`] for token ids of shape `size`,
    /// in the order it has always drawn them, so that a batch drawn here and
    /// cut into rows ([`ForwardNoise::rows`]) gives each data-parallel rank the
    /// noise of its rows of the global batch.
    pub fn forward_noise(&self, size: &[i64], device: tch::Device) -> ForwardNoise {
        let (j, ja) = (self.vocab.video as i64, self.vocab.action as i64);
        ForwardNoise {
            u: Tensor::rand(size, (Kind::Double, device)),
            video: Tensor::randint(j, size, (Kind::Int64, device)),
            action: Tensor::randint(ja, size, (Kind::Int64, device)) + j,
        }
    }

    /// [`Self::q_sample`] from given draws (of `x0`'s shape).
    pub fn q_sample_with(&self, x0: &Tensor, k: &[usize], noise: &ForwardNoise) -> Tensor {
        let (j, ja) = (self.vocab.video as i64, self.vocab.action as i64);
        let device = x0.device();
        assert_eq!(noise.u.size(), x0.size(), "forward noise of another shape than x0");
        let column = |f: &dyn Fn(Transition) -> f64| {
            let v: Vec<f64> = k.iter().map(|&k| f(self.schedule.cumulative(k))).collect();
            Tensor::from_slice(&v).to_device(device).view([-1, 1])
        };
        let (alpha, gamma) = (column(&|t| t.alpha), column(&|t| t.gamma));
        let is_video = x0.lt(j);
        let is_mask = x0.eq(j + ja);
        let replaced = noise.video.where_self(&is_video, &noise.action);
        let masked = x0.full_like(j + ja);
        let u = &noise.u;
        let out = x0.where_self(&u.lt_tensor(&alpha), &masked.where_self(&u.lt_tensor(&(&alpha + &gamma)), &replaced));
        // [MASK] (an absent token) is absorbing.
        x0.where_self(&is_mask, &out)
    }
}

/// The random draws of the forward process for a batch of token ids: a
/// uniform number per token (kept, masked or replaced) and the replacement
/// token of either modality.
pub struct ForwardNoise {
    u: Tensor,
    video: Tensor,
    action: Tensor,
}

impl ForwardNoise {
    /// The draws of sequences `rows` of the batch.
    pub fn rows(&self, rows: std::ops::Range<usize>) -> Self {
        let cut = |t: &Tensor| t.narrow(0, rows.start as i64, rows.len() as i64);
        Self { u: cut(&self.u), video: cut(&self.video), action: cut(&self.action) }
    }
}

/// One draw per row of a batch of log-distributions `[..., N]` (Gumbel-max).
pub fn sample_categorical(log_p: &Tensor) -> Tensor {
    let u = Tensor::rand_like(log_p).clamp(1e-20, 1.0 - 1e-7);
    let gumbel = -(-u.log()).log();
    (log_p + gumbel).argmax(-1, false)
}
