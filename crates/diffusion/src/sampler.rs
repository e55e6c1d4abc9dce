//! The reverse process: from all-[MASK] to tokens.

use crate::process::sample_categorical;
use crate::{Diffusion, SeqLayout, LOG_ZERO};
use tch::{Device, Kind, Tensor};

/// The steps visited when sampling with `steps` denoiser calls: K = k_0 >
/// k_1 > … > k_steps = 0, evenly spaced, each call jumping Δk at once.
pub fn step_schedule(timesteps: usize, steps: usize) -> Vec<usize> {
    assert!((1..=timesteps).contains(&steps), "steps must be in 1..={timesteps}, got {steps}");
    let mut ks: Vec<usize> = (0..=steps).map(|i| ((timesteps * (steps - i)) as f64 / steps as f64).round() as usize).collect();
    ks.dedup();
    ks
}

/// Keeps, per position, the most probable classes up to cumulative mass `r`
/// (at least one), renormalised; the rest get LOG_ZERO.
pub fn truncate_top_r(log_p: &Tensor, r: f64) -> Tensor {
    if r >= 1.0 {
        return log_p.shallow_clone();
    }
    if log_p.device() == Device::Cpu {
        return truncate_top_r_rows(log_p, r);
    }
    let (sorted, order) = log_p.sort(-1, true);
    let p = sorted.exp();
    let before = p.cumsum(-1, p.kind()) - &p;
    let keep_sorted = before.lt(r);
    let keep = keep_sorted.zeros_like().scatter(-1, &order, &keep_sorted);
    let kept = log_p.where_self(&keep, &log_p.full_like(LOG_ZERO));
    &kept - kept.logsumexp([-1], true)
}

/// [`truncate_top_r`] row by row in plain Rust: libtorch's CPU sort over the
/// classes costs ~20 ms per call here (×100 reverse steps per action), a
/// per-row `sort_unstable` a few.
fn truncate_top_r_rows(log_p: &Tensor, r: f64) -> Tensor {
    let shape = log_p.size();
    let n = *shape.last().expect("classes") as usize;
    let values = Vec::<f64>::try_from(log_p.to_kind(Kind::Double).contiguous().view([-1])).expect("f64 values");
    let mut out = vec![LOG_ZERO; values.len()];
    let mut order: Vec<usize> = Vec::with_capacity(n);
    for (row, o) in values.chunks(n).zip(out.chunks_mut(n)) {
        // A confident row (the usual case late in sampling) keeps its top class alone.
        let top = (0..n).max_by(|&a, &b| row[a].total_cmp(&row[b])).expect("classes");
        if row[top].exp() >= r {
            o[top] = 0.0;
            continue;
        }
        order.clear();
        order.extend(0..n);
        order.sort_unstable_by(|&a, &b| row[b].total_cmp(&row[a]));
        let mut mass = 0.0;
        let mut kept = 0;
        for &i in &order {
            if mass >= r {
                break;
            }
            mass += row[i].exp();
            kept += 1;
        }
        let log_mass = mass.ln();
        for &i in &order[..kept] {
            o[i] = row[i] - log_mass;
        }
    }
    Tensor::from_slice(&out).view(shape.as_slice()).to_kind(log_p.kind())
}

impl Diffusion {
    /// Samples `batch` sequences of `layout` from all-[MASK], calling
    /// `denoise(x_k, k)` → log x̃0 `[B, L, N]` once per visited step (see
    /// [`step_schedule`]). x̃0 is truncated to its top-`truncation` mass, and
    /// every draw is restricted to the position's own modality and [MASK].
    /// The last step lands on k = 0, where the posterior holds no [MASK].
    pub fn sample(
        &self,
        layout: &SeqLayout,
        batch: usize,
        steps: usize,
        truncation: f64,
        device: Device,
        mut denoise: impl FnMut(&Tensor, &[usize]) -> Tensor,
    ) -> Tensor {
        let _no_grad = tch::no_grad_guard();
        let ks = step_schedule(self.timesteps(), steps);
        let allowed = self.allowed_classes(layout, Kind::Float, device);
        let mut x = Tensor::full([batch as i64, layout.len() as i64], self.vocab.mask() as i64, (Kind::Int64, device));
        for pair in ks.windows(2) {
            let (k, s) = (vec![pair[0]; batch], vec![pair[1]; batch]);
            let log_x0 = truncate_top_r(&denoise(&x, &k), truncation);
            let post = self.q_posterior(&log_x0, &x, &k, &s);
            x = sample_categorical(&(post + allowed.to_kind(log_x0.kind())));
        }
        x
    }
}
