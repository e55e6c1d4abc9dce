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
    /// normalised over x_s. x̃0 must give some mass to x_k's modality.
    ///
    /// Written out for mask-and-replace matrices, with u(x0) = x̃0(x0) /
    /// Q̄_k[x_k, x0] and S_m = Σ_{c∈m} u(c), every class c of a modality m gets
    ///   log post(c) = A_m + log(ᾱ_s x̃0(c) + e^{B_m})
    /// with per-position scalars A_m, B_m, except two entries fixed afterwards:
    /// c = x_k (which x_k may simply have kept) and [MASK]. So the whole
    /// posterior costs a few passes over the tensor instead of matrix products.
    pub fn q_posterior(&self, log_x0: &Tensor, x_k: &Tensor, k: &[usize], s: &[usize]) -> Tensor {
        assert_eq!(k.len(), s.len());
        let (j, ja) = (self.vocab.video as i64, self.vocab.action as i64);
        let mask_id = self.vocab.mask() as i64;
        let cum_k: Vec<Transition> = k.iter().map(|&k| self.schedule.cumulative(k)).collect();
        let cum_s: Vec<Transition> = s.iter().map(|&s| self.schedule.cumulative(s)).collect();
        let s_to_k: Vec<Transition> = s.iter().zip(k).map(|(&s, &k)| self.schedule.between(s, k)).collect();
        let (ck, cs, sk) = (self.log_coefficients(&cum_k, log_x0), self.log_coefficients(&cum_s, log_x0), self.log_coefficients(&s_to_k, log_x0));

        // Per position [B, L, 1]: which case, x̃0 at x_k, and each modality's mass
        // of x̃0 with and without the entry at x_k (summed without it, so that
        // X - x̃0(x_k) never cancels catastrophically).
        let x = x_k.unsqueeze(-1);
        let is_mask = x.eq(mask_id);
        let is_video = x.lt(j);
        let is_action = is_mask.logical_not().logical_and(&is_video.logical_not());
        let at_xk = log_x0.gather(-1, &x, false);
        let without_xk = log_x0.scatter_value(-1, &x, LOG_ZERO);
        let rest_v = without_xk.narrow(-1, 0, j).logsumexp([-1], true);
        let rest_a = without_xk.narrow(-1, j, ja).logsumexp([-1], true);
        let log_m = log_x0.narrow(-1, j + ja, 1);
        let mass_v = rest_v.where_self(&is_video.logical_not(), &rest_v.logaddexp(&at_xk));
        let mass_a = rest_a.where_self(&is_action.logical_not(), &rest_a.logaddexp(&at_xk));

        let zero = at_xk.full_like(LOG_ZERO);
        let pick = |cond: &Tensor, a: &Tensor, b: &Tensor| a.where_self(cond, b);
        // log(α + β): a transition's diagonal, the chance of keeping a token or redrawing it.
        let log_diag = |alpha: &Tensor, beta: &Tensor| (alpha.exp() + beta.exp()).log();
        // One modality m whose own tokens x_k may be (m's β at k, s and s→k, its rest mass, its full mass).
        let block = |is_m: &Tensor, beta_k: &Tensor, beta_s: &Tensor, beta_sk: &Tensor, rest: &Tensor, mass: &Tensor| {
            // x_k ∈ m: u(c) = x̃0(c)/β̄_k off x_k, x̃0(x_k)/(ᾱ_k+β̄_k) at x_k.
            let log_s_m = (rest - beta_k).logaddexp(&(&at_xk - log_diag(&ck.alpha, beta_k)));
            let a_own = beta_sk - beta_k;
            let b_own = beta_s + &log_s_m + beta_k;
            let spike = log_diag(&sk.alpha, beta_sk) + (&at_xk + &cs.alpha - log_diag(&ck.alpha, beta_k)).logaddexp(&(beta_s + &log_s_m));
            // x_k = [MASK]: u = x̃0/γ̄_k on every ordinary token.
            let a_mask = &sk.gamma - &ck.gamma;
            let b_mask = beta_s + mass;
            let a = pick(is_m, &a_own, &pick(&is_mask, &a_mask, &zero));
            let b = pick(is_m, &b_own, &pick(&is_mask, &b_mask, &zero));
            (a, b, spike)
        };
        let (a_v, b_v, spike_v) = block(&is_video, &ck.beta_video, &cs.beta_video, &sk.beta_video, &rest_v, &mass_v);
        let (a_a, b_a, spike_a) = block(&is_action, &ck.beta_action, &cs.beta_action, &sk.beta_action, &rest_a, &mass_a);
        let out_v = (log_x0.narrow(-1, 0, j) + &cs.alpha).logaddexp(&b_v) + a_v;
        let out_a = (log_x0.narrow(-1, j, ja) + &cs.alpha).logaddexp(&b_a) + a_a;
        // [MASK] stays [MASK] (r = 1) and came from x̃0's ordinary mass via γ̄_s/γ̄_k or from x̃0([MASK]).
        let spike_m = (&cs.gamma + mass_v.logaddexp(&mass_a) - &ck.gamma).logaddexp(&log_m);
        let spike = pick(&is_video, &spike_v, &pick(&is_action, &spike_a, &spike_m));
        let out = Tensor::cat(&[out_v, out_a, zero], -1).scatter(-1, &x, &spike);
        &out - out.logsumexp([-1], true)
    }

    /// Draws x_k ~ q(x_k | x_0) for token ids `x0` `[B, L]` directly: kept
    /// with ᾱ_k, [MASK] with γ̄_k, else uniform over the token's modality.
    pub fn q_sample(&self, x0: &Tensor, k: &[usize]) -> Tensor {
        let (j, ja) = (self.vocab.video as i64, self.vocab.action as i64);
        let device = x0.device();
        let column = |f: &dyn Fn(Transition) -> f64| {
            let v: Vec<f64> = k.iter().map(|&k| f(self.schedule.cumulative(k))).collect();
            Tensor::from_slice(&v).to_device(device).view([-1, 1])
        };
        let (alpha, gamma) = (column(&|t| t.alpha), column(&|t| t.gamma));
        let u = Tensor::rand(x0.size(), (Kind::Double, device));
        let is_video = x0.lt(j);
        let is_mask = x0.eq(j + ja);
        let uniform_v = Tensor::randint(j, x0.size(), (Kind::Int64, device));
        let uniform_a = Tensor::randint(ja, x0.size(), (Kind::Int64, device)) + j;
        let replaced = uniform_v.where_self(&is_video, &uniform_a);
        let masked = x0.full_like(j + ja);
        let out = x0.where_self(&u.lt_tensor(&alpha), &masked.where_self(&u.lt_tensor(&(&alpha + &gamma)), &replaced));
        // [MASK] (an absent token) is absorbing.
        x0.where_self(&is_mask, &out)
    }
}

/// One draw per row of a batch of log-distributions `[..., N]` (Gumbel-max).
pub fn sample_categorical(log_p: &Tensor) -> Tensor {
    let u = Tensor::rand_like(log_p).clamp(1e-20, 1.0 - 1e-7);
    let gumbel = -(-u.log()).log();
    (log_p + gumbel).argmax(-1, false)
}
