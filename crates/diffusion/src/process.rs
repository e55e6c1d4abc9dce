//! The forward process q and its posterior, in log space.

use crate::{Diffusion, Transition, LOG_ZERO};
use tch::{Kind, Tensor};

/// A transition's log-coefficients for each sequence of a batch, `[B, 1, 1]`,
/// so that sequences may sit at different k.
struct LogCoefficients {
    alpha: Tensor,
    gamma: Tensor,
    beta_video: Tensor,
    beta_action: Tensor,
}

fn ln(x: f64) -> f64 {
    if x > 0.0 {
        x.ln().max(LOG_ZERO)
    } else {
        LOG_ZERO
    }
}

fn is_log_zero(t: &Tensor) -> Tensor {
    t.le(LOG_ZERO / 2.0)
}

impl Diffusion {
    fn log_coefficients(&self, ts: &[Transition], like: &Tensor) -> LogCoefficients {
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

    /// Q[x, ·] for observed tokens x `[B, L]`: the row view of Q, i.e. the
    /// likelihood q(x | x' = c) as a function of the earlier token c.
    ///
    /// The non-[MASK] block of Q is symmetric, so for an ordinary x its row
    /// equals its column; a [MASK] x came from any ordinary token with γ and
    /// from [MASK] with 1.
    fn log_transition_row(&self, x: &Tensor, ts: &[Transition], kind: Kind) -> Tensor {
        let n = self.vocab.size() as i64;
        let block = self.apply_transition(&self.log_onehot(x, kind), ts).narrow(-1, 0, n - 1);
        let is_mask = x.eq(self.vocab.mask() as i64).unsqueeze(-1);
        let gamma = self.log_coefficients(ts, &block).gamma;
        let ordinary = block.where_self(&is_mask.logical_not(), &gamma.expand_as(&block));
        let zero = Tensor::zeros_like(&is_mask).to_kind(kind);
        let masked = zero.where_self(&is_mask, &(zero.full_like(LOG_ZERO)));
        Tensor::cat(&[ordinary, masked], -1)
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

    /// log q(x_s | x_k, x̃0) for s < k, with x̃0 a distribution `[B, L, N]`
    /// (the x0-parameterisation): Σ_{x0} x̃0(x0) q(x_s | x_k, x0), where by
    /// Bayes q(x_s | x_k, x0) = Q_{s→k}[x_k, x_s] Q̄_s[x_s, x0] / Q̄_k[x_k, x0].
    ///
    /// s = k-1 is the ordinary posterior; s < k-1 skips steps exactly. x0
    /// values that cannot have produced x_k get no weight, and the result is
    /// normalised over x_s.
    pub fn q_posterior(&self, log_x0: &Tensor, x_k: &Tensor, k: &[usize], s: &[usize]) -> Tensor {
        assert_eq!(k.len(), s.len());
        let kind = log_x0.kind();
        let cum_k: Vec<Transition> = k.iter().map(|&k| self.schedule.cumulative(k)).collect();
        let cum_s: Vec<Transition> = s.iter().map(|&s| self.schedule.cumulative(s)).collect();
        let s_to_k: Vec<Transition> = s.iter().zip(k).map(|(&s, &k)| self.schedule.between(s, k)).collect();

        let log_qk = self.log_transition_row(x_k, &cum_k, kind);
        let w = (log_x0 - &log_qk).where_self(&is_log_zero(&log_qk).logical_not(), &log_qk.full_like(LOG_ZERO));
        // Normalise the weights before the matrix product so its logaddexps
        // see values near 0; the scale cancels in the final normalisation.
        let w = &w - w.logsumexp([-1], true);
        let log_post = self.log_transition_row(x_k, &s_to_k, kind) + self.apply_transition(&w, &cum_s);
        (&log_post - log_post.logsumexp([-1], true)).clamp_min(LOG_ZERO)
    }

    /// Draws x_k ~ q(x_k | x_0) for token ids `x0` `[B, L]`.
    pub fn q_sample(&self, x0: &Tensor, k: &[usize]) -> Tensor {
        sample_categorical(&self.q_xk_given_x0(&self.log_onehot(x0, Kind::Float), k))
    }
}

/// One draw per row of a batch of log-distributions `[..., N]` (Gumbel-max).
pub fn sample_categorical(log_p: &Tensor) -> Tensor {
    let u = Tensor::rand_like(log_p).clamp(1e-20, 1.0 - 1e-7);
    let gumbel = -(-u.log()).log();
    (log_p + gumbel).argmax(-1, false)
}
