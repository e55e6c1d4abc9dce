//! The variational bound and the importance sampling of k.

use crate::Diffusion;
use tch::{Kind, Tensor};

impl Diffusion {
    /// The VLB term L_{k-1} of each sequence, `[B]`, averaged over the
    /// positions where `loss_mask` `[B, L]` (or `[L]`) is true.
    ///
    /// For k > 1 it is KL(q(x_{k-1} | x_k, x0) ‖ p_θ(x_{k-1} | x_k)), with
    /// p_θ(x_{k-1} | x_k) = q(x_{k-1} | x_k, x̃0) and x̃0 = `log_x0_model`; at
    /// k = 1 it is the decoder's -log p_θ(x0 | x_1). Positions outside the
    /// mask (conditions, absent actions, padding) contribute nothing, not even
    /// a NaN.
    pub fn vlb_loss(&self, log_x0_model: &Tensor, x0: &Tensor, x_k: &Tensor, k: &[usize], loss_mask: &Tensor) -> Tensor {
        let device = log_x0_model.device();
        let s: Vec<usize> = k.iter().map(|&k| k - 1).collect();
        let log_model = self.q_posterior(log_x0_model, x_k, k, &s);
        let kl = self.kl_true_posterior(x0, x_k, k, &s, &log_model);
        let decoder_nll = -log_model.gather(-1, &x0.unsqueeze(-1), false).squeeze_dim(-1);
        let first: Vec<bool> = k.iter().map(|&k| k == 1).collect();
        let first = Tensor::from_slice(&first).to_device(device).unsqueeze(-1);
        let per_position = decoder_nll.where_self(&first, &kl);
        mean_where(&per_position, loss_mask)
    }

    /// The auxiliary term of each sequence, `[B]`: -log x̃0(x0) averaged over
    /// the positions where `loss_mask` is true, times 2 - (k-1)/K (the
    /// official code's adaptive weight: 2 at k = 1 down to about 1 at k = K).
    /// The official code swaps in the decoder NLL at k = 1, where the VLB
    /// term already is that NLL; this keeps x̃0's cross-entropy at every k.
    pub fn x0_cross_entropy(&self, log_x0_model: &Tensor, x0: &Tensor, k: &[usize], loss_mask: &Tensor) -> Tensor {
        let (kind, device) = (log_x0_model.kind(), log_x0_model.device());
        let nll = -log_x0_model.gather(-1, &x0.unsqueeze(-1), false).squeeze_dim(-1);
        let kk = self.timesteps() as f64;
        let scale: Vec<f64> = k.iter().map(|&k| 2.0 - (k - 1) as f64 / kk).collect();
        mean_where(&nll, loss_mask) * Tensor::from_slice(&scale).to_kind(kind).to_device(device)
    }

    /// Both per-sequence terms of a diffusion stage's loss at steps `k`.
    pub fn loss_terms(&self, log_x0_model: &Tensor, x0: &Tensor, x_k: &Tensor, k: &[usize], loss_mask: &Tensor) -> LossTerms {
        LossTerms { vlb: self.vlb_loss(log_x0_model, x0, x_k, k, loss_mask), x0_ce: self.x0_cross_entropy(log_x0_model, x0, k, loss_mask) }
    }
}

/// A diffusion stage's per-sequence loss terms `[B]` at the drawn steps.
pub struct LossTerms {
    /// L_{k-1} ([`Diffusion::vlb_loss`]): the importance sampler's statistic.
    pub vlb: Tensor,
    /// The auxiliary x̃0 cross-entropy ([`Diffusion::x0_cross_entropy`]).
    pub x0_ce: Tensor,
}

/// The mean of `per_position` `[B, L]` over the positions where `mask`
/// (`[B, L]` or `[L]`) is true, per row; masked-out values (even NaN) are ignored.
fn mean_where(per_position: &Tensor, mask: &Tensor) -> Tensor {
    let kind = per_position.kind();
    let mask = mask.expand_as(per_position);
    let counted = per_position.where_self(&mask, &per_position.zeros_like());
    let n = mask.to_kind(kind).sum_dim_intlist(-1, false, kind).clamp_min(1.0);
    counted.sum_dim_intlist(-1, false, kind) / n
}

/// Draws k ∈ 1..=K with probability ∝ sqrt(E[L_k²]) once every k has been
/// seen `warmup` times, uniformly before that (Nichol & Dhariwal; the
/// official code).
#[derive(Debug, Clone, PartialEq)]
pub struct TimestepSampler {
    /// Running mean of L_k² (EMA 0.9), index k-1.
    pub loss_sq: Vec<f64>,
    pub counts: Vec<u64>,
    pub warmup: u64,
}

impl TimestepSampler {
    pub fn new(timesteps: usize, warmup: u64) -> Self {
        Self { loss_sq: vec![0.0; timesteps], counts: vec![0; timesteps], warmup }
    }

    pub fn timesteps(&self) -> usize {
        self.counts.len()
    }

    pub fn is_warm(&self) -> bool {
        self.counts.iter().all(|&c| c >= self.warmup)
    }

    /// q(k) for k = 1..=K.
    pub fn probabilities(&self) -> Vec<f64> {
        let kk = self.timesteps();
        if !self.is_warm() {
            return vec![1.0 / kk as f64; kk];
        }
        let mut w: Vec<f64> = self.loss_sq.iter().map(|l| (l + 1e-10).sqrt() + 1e-4).collect();
        // The decoder term k = 1 lives on another scale (an NLL, not a KL):
        // give it L_2's weight, as the official code does.
        if kk > 1 {
            w[0] = w[1];
        }
        let total: f64 = w.iter().sum();
        w.iter().map(|x| x / total).collect()
    }

    /// `batch` draws of k with their probabilities q(k), using torch's
    /// generator (seeded with `tch::manual_seed`).
    pub fn sample(&self, batch: usize) -> (Vec<usize>, Vec<f64>) {
        let p = self.probabilities();
        let idx = Tensor::from_slice(&p).multinomial(batch as i64, true);
        let idx: Vec<i64> = idx.try_into().expect("indices");
        let k = idx.iter().map(|&i| i as usize + 1).collect();
        let pk = idx.iter().map(|&i| p[i as usize]).collect();
        (k, pk)
    }

    /// 1 / (K q(k)): the weights that make E_{k~q}[w L_k] the mean of L_k over
    /// all k, whatever q is.
    pub fn weights(&self, pk: &[f64]) -> Vec<f64> {
        pk.iter().map(|p| 1.0 / (self.timesteps() as f64 * p)).collect()
    }

    /// Records the observed L_k of each drawn k.
    pub fn update(&mut self, k: &[usize], losses: &[f64]) {
        for (&k, &l) in k.iter().zip(losses) {
            let i = k - 1;
            self.loss_sq[i] = if self.counts[i] == 0 { l * l } else { 0.9 * self.loss_sq[i] + 0.1 * l * l };
            self.counts[i] += 1;
        }
    }

    /// The importance-weighted batch loss from per-sequence L_k `[B]`, and
    /// records the terms for the next draws.
    pub fn weighted_loss(&mut self, per_sequence: &Tensor, k: &[usize], pk: &[f64]) -> Tensor {
        let losses: Vec<f64> = per_sequence.detach().to_kind(Kind::Double).to_device(tch::Device::Cpu).try_into().expect("losses");
        self.update(k, &losses);
        self.weighted(per_sequence, pk)
    }

    /// The importance-weighted batch mean of per-sequence terms `[B]` drawn
    /// at probabilities `pk`, recording nothing (for terms beside the VLB).
    pub fn weighted(&self, per_sequence: &Tensor, pk: &[f64]) -> Tensor {
        let w = Tensor::from_slice(&self.weights(pk)).to_kind(per_sequence.kind()).to_device(per_sequence.device());
        (per_sequence * w).mean(per_sequence.kind())
    }
}
