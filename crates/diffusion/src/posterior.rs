//! The posterior q(x_s | x_k, x̃0) of the mask-and-replace process.
//!
//! With u(x0) = x̃0(x0) / Q̄_k[x_k, x0] and S_m = Σ_{c∈m} u(c), Bayes' rule
//! gives every class c of a modality m
//!   log post(c) = A_m + log(ᾱ_s x̃0(c) + e^{B_m}),
//! with per-position scalars A_m, B_m, except the entry at c = x_k (which x_k
//! may simply have kept, or [MASK]). The scalars depend on x̃0 only through a
//! few per-position sums ([`X0Summary`]), so the posterior costs a few passes
//! over the tensor, and for a one-hot x0 (the true posterior of the loss)
//! nothing but the handful of distinct values is ever materialised.

use crate::process::LogCoefficients;
use crate::{Diffusion, Transition, LOG_ZERO};
use tch::{Kind, Tensor};

/// What the posterior needs of x̃0 at each position, `[B, L, 1]` each (logs).
pub(crate) struct X0Summary {
    /// x̃0(x_k).
    pub(crate) at_xk: Tensor,
    /// x̃0's mass on each modality without the entry at x_k (summed without
    /// it, so that X - x̃0(x_k) never cancels catastrophically).
    pub(crate) rest_video: Tensor,
    pub(crate) rest_action: Tensor,
    /// x̃0([MASK]).
    pub(crate) at_mask: Tensor,
}

/// The per-position scalars of the posterior, `[B, L, 1]` each.
pub(crate) struct Terms {
    pub(crate) a_video: Tensor,
    pub(crate) b_video: Tensor,
    pub(crate) a_action: Tensor,
    pub(crate) b_action: Tensor,
    /// The entry at c = x_k.
    pub(crate) at_xk: Tensor,
    /// log ᾱ_s, `[B, 1, 1]`.
    pub(crate) alpha_s: Tensor,
}

pub(crate) struct Cases {
    x: Tensor,
    is_mask: Tensor,
    is_video: Tensor,
    is_action: Tensor,
}

fn pick(cond: &Tensor, a: &Tensor, b: &Tensor) -> Tensor {
    a.where_self(cond, b)
}

/// log(α + β): a transition's diagonal, the chance of keeping a token or redrawing it.
fn log_diag(alpha: &Tensor, beta: &Tensor) -> Tensor {
    (alpha.exp() + beta.exp()).log()
}

impl Diffusion {
    pub(crate) fn cases(&self, x_k: &Tensor) -> Cases {
        let x = x_k.unsqueeze(-1);
        let is_mask = x.eq(self.vocab.mask() as i64);
        let is_video = x.lt(self.vocab.video as i64);
        let is_action = is_mask.logical_not().logical_and(&is_video.logical_not());
        Cases { x, is_mask, is_video, is_action }
    }

    fn summarize(&self, log_x0: &Tensor, c: &Cases) -> X0Summary {
        let (j, ja) = (self.vocab.video as i64, self.vocab.action as i64);
        let without_xk = log_x0.scatter_value(-1, &c.x, LOG_ZERO);
        X0Summary {
            at_xk: log_x0.gather(-1, &c.x, false),
            rest_video: without_xk.narrow(-1, 0, j).logsumexp([-1], true),
            rest_action: without_xk.narrow(-1, j, ja).logsumexp([-1], true),
            at_mask: log_x0.narrow(-1, j + ja, 1),
        }
    }

    /// The same summary for a one-hot x0 given as ids, without a dense tensor.
    fn summarize_onehot(&self, x0: &Tensor, c: &Cases, kind: Kind) -> X0Summary {
        let x0 = x0.unsqueeze(-1);
        let log_if = |cond: &Tensor| {
            Tensor::zeros(cond.size(), (kind, cond.device())).where_self(cond, &Tensor::full(cond.size(), LOG_ZERO, (kind, cond.device())))
        };
        let off_xk = x0.ne_tensor(&c.x);
        let x0_video = x0.lt(self.vocab.video as i64);
        let x0_mask = x0.eq(self.vocab.mask() as i64);
        let x0_action = x0_video.logical_not().logical_and(&x0_mask.logical_not());
        X0Summary {
            at_xk: log_if(&off_xk.logical_not()),
            rest_video: log_if(&x0_video.logical_and(&off_xk)),
            rest_action: log_if(&x0_action.logical_and(&off_xk)),
            at_mask: log_if(&x0_mask),
        }
    }

    pub(crate) fn terms(&self, x0: &X0Summary, c: &Cases, k: &[usize], s: &[usize]) -> Terms {
        assert_eq!(k.len(), s.len());
        let coefficients = |ts: Vec<Transition>| self.log_coefficients(&ts, &x0.at_xk);
        let ck = coefficients(k.iter().map(|&k| self.schedule.cumulative(k)).collect());
        let cs = coefficients(s.iter().map(|&s| self.schedule.cumulative(s)).collect());
        let sk = coefficients(s.iter().zip(k).map(|(&s, &k)| self.schedule.between(s, k)).collect());
        let LogCoefficients { alpha: alpha_k, gamma: gamma_k, .. } = &ck;
        let mass_video = pick(&c.is_video, &x0.rest_video.logaddexp(&x0.at_xk), &x0.rest_video);
        let mass_action = pick(&c.is_action, &x0.rest_action.logaddexp(&x0.at_xk), &x0.rest_action);
        let zero = x0.at_xk.full_like(LOG_ZERO);
        // One modality m (its β at k, s and s→k, x̃0's rest and full mass on it).
        let block = |is_m: &Tensor, beta_k: &Tensor, beta_s: &Tensor, beta_sk: &Tensor, rest: &Tensor, mass: &Tensor| {
            // x_k ∈ m: u(c) = x̃0(c)/β̄_k off x_k, x̃0(x_k)/(ᾱ_k+β̄_k) at x_k.
            let log_s_m = (rest - beta_k).logaddexp(&(&x0.at_xk - log_diag(alpha_k, beta_k)));
            let a_own = beta_sk - beta_k;
            let b_own = beta_s + &log_s_m + beta_k;
            let at_xk = log_diag(&sk.alpha, beta_sk) + (&x0.at_xk + &cs.alpha - log_diag(alpha_k, beta_k)).logaddexp(&(beta_s + &log_s_m));
            // x_k = [MASK]: u = x̃0/γ̄_k on every ordinary token.
            let a_mask = &sk.gamma - gamma_k;
            let b_mask = beta_s + mass;
            let a = pick(is_m, &a_own, &pick(&c.is_mask, &a_mask, &zero));
            let b = pick(is_m, &b_own, &pick(&c.is_mask, &b_mask, &zero));
            (a, b, at_xk)
        };
        let (a_video, b_video, xk_video) = block(&c.is_video, &ck.beta_video, &cs.beta_video, &sk.beta_video, &x0.rest_video, &mass_video);
        let (a_action, b_action, xk_action) =
            block(&c.is_action, &ck.beta_action, &cs.beta_action, &sk.beta_action, &x0.rest_action, &mass_action);
        // [MASK] stays [MASK] (r = 1) and came from x̃0's ordinary mass via γ̄_s/γ̄_k or from x̃0([MASK]).
        let xk_mask = (&cs.gamma + mass_video.logaddexp(&mass_action) - gamma_k).logaddexp(&x0.at_mask);
        let at_xk = pick(&c.is_video, &xk_video, &pick(&c.is_action, &xk_action, &xk_mask));
        Terms { a_video, b_video, a_action, b_action, at_xk, alpha_s: cs.alpha }
    }

    /// log q(x_s | x_k, x̃0) for s < k, with x̃0 a distribution `[B, L, N]`
    /// (the x0-parameterisation): Σ_{x0} x̃0(x0) q(x_s | x_k, x0), where by
    /// Bayes q(x_s | x_k, x0) = Q_{s→k}[x_k, x_s] Q̄_s[x_s, x0] / Q̄_k[x_k, x0].
    ///
    /// s = k-1 is the ordinary posterior; s < k-1 skips steps exactly. x0
    /// values that cannot have produced x_k get no weight, and the result is
    /// normalised over x_s. x̃0 must give some mass to x_k's modality.
    pub fn q_posterior(&self, log_x0: &Tensor, x_k: &Tensor, k: &[usize], s: &[usize]) -> Tensor {
        let (j, ja) = (self.vocab.video as i64, self.vocab.action as i64);
        let c = self.cases(x_k);
        let t = self.terms(&self.summarize(log_x0, &c), &c, k, s);
        let out_v = (log_x0.narrow(-1, 0, j) + &t.alpha_s).logaddexp(&t.b_video) + &t.a_video;
        let out_a = (log_x0.narrow(-1, j, ja) + &t.alpha_s).logaddexp(&t.b_action) + &t.a_action;
        let out = Tensor::cat(&[out_v, out_a, t.at_xk.full_like(LOG_ZERO)], -1).scatter(-1, &c.x, &t.at_xk);
        &out - out.logsumexp([-1], true)
    }

    /// KL(q(x_s | x_k, x0) ‖ p) per position `[B, L]` for data x0 (ids) and a
    /// model's log p `[B, L, N]` (normalised). The true posterior has at most
    /// four distinct values — at x0, at x_k, at [MASK], and one shared by the
    /// rest of x0's modality — so the KL needs only Σ_{c∈m} log p(c) and p
    /// at those classes, never a dense true posterior.
    pub fn kl_true_posterior(&self, x0: &Tensor, x_k: &Tensor, k: &[usize], s: &[usize], log_p: &Tensor) -> Tensor {
        let kind = log_p.kind();
        let (j, ja) = (self.vocab.video as i64, self.vocab.action as i64);
        let c = self.cases(x_k);
        let t = self.terms(&self.summarize_onehot(x0, &c, kind), &c, k, s);
        let x0i = x0.unsqueeze(-1);
        let x0_video = x0i.lt(j);
        let x0_mask = x0i.eq(j + ja);
        let (a, b) = (pick(&x0_video, &t.a_video, &t.a_action), pick(&x0_video, &t.b_video, &t.b_action));
        let n = pick(&x0_video, &x0i.full_like(j), &x0i.full_like(ja)).to_kind(kind);
        let xk_is_x0 = x0i.eq_tensor(&c.x);
        // x_k is a second special class of x0's modality when it is an ordinary token other than x0.
        let xk_in_block = c.is_mask.logical_not().logical_and(&xk_is_x0.logical_not());
        let specials_in_block = xk_in_block.to_kind(kind) + x0_mask.logical_not().to_kind(kind);
        let count_base = (&n - &specials_in_block).clamp_min(0.0);

        let base = &a + (&t.alpha_s + LOG_ZERO).logaddexp(&b);
        let at_x0 = pick(&xk_is_x0, &t.at_xk, &(&a + t.alpha_s.logaddexp(&b)));
        let at_xk = t.at_xk.shallow_clone();
        let zero = base.full_like(LOG_ZERO);
        let at_x0 = pick(&x0_mask, &zero, &at_x0); // an absent x0 is [MASK] = x_k: counted at x_k
        let at_xk = pick(&xk_is_x0.logical_and(&x0_mask.logical_not()), &zero, &at_xk);
        let base = pick(&x0_mask, &zero, &base);
        let log_count = count_base.clamp_min(1.0).log().where_self(&count_base.gt(0.0), &zero);
        let z = Tensor::cat(&[&base + &log_count, at_x0.shallow_clone(), at_xk.shallow_clone()], -1).logsumexp([-1], true);
        let (lq_base, lq_x0, lq_xk) = (&base - &z, &at_x0 - &z, &at_xk - &z);

        let lp_x0 = log_p.gather(-1, &x0i, false);
        let lp_xk = log_p.gather(-1, &c.x, false);
        let sum_video = log_p.narrow(-1, 0, j).sum_dim_intlist(-1, true, kind);
        let sum_action = log_p.narrow(-1, j, ja).sum_dim_intlist(-1, true, kind);
        let sum_block = pick(&x0_video, &sum_video, &sum_action);
        let in_block_x0 = x0_mask.logical_not().to_kind(kind);
        let sum_base = sum_block - &lp_x0 * &in_block_x0 - &lp_xk * xk_in_block.to_kind(kind);
        let term = |lq: &Tensor, lp: &Tensor| lq.exp() * (lq - lp);
        let kl = term(&lq_x0, &lp_x0) + term(&lq_xk, &lp_xk) + lq_base.exp() * (&count_base * &lq_base - sum_base);
        kl.squeeze_dim(-1)
    }
}
