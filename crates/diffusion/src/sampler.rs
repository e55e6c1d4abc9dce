//! The reverse process: from all-[MASK] to tokens.

use crate::process::sample_categorical;
use crate::{Diffusion, SeqLayout, LOG_ZERO};
use tch::{Device, Kind, Tensor};
use vpdd_config::DiffusionConfig;

/// The steps visited when sampling with `steps` denoiser calls: K = k_0 >
/// k_1 > … > k_steps = 0, evenly spaced, each call jumping Δk at once.
pub fn step_schedule(timesteps: usize, steps: usize) -> Vec<usize> {
    assert!((1..=timesteps).contains(&steps), "steps must be in 1..={timesteps}, got {steps}");
    let mut ks: Vec<usize> = (0..=steps).map(|i| ((timesteps * (steps - i)) as f64 / steps as f64).round() as usize).collect();
    ks.dedup();
    ks
}

/// r, the top mass of x̃0 that each reverse step keeps, per modality: the
/// video positions' and the action positions' (`diffusion.truncation` and
/// `diffusion.action_truncation`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truncation {
    pub video: f64,
    pub action: f64,
}

impl Truncation {
    /// The truncation of `config`: `action_truncation` at the action
    /// positions where it is given, `truncation` everywhere else.
    pub fn of(config: &DiffusionConfig) -> Self {
        Self { video: config.truncation, action: config.action_truncation.unwrap_or(config.truncation) }
    }

    /// r at a video position (`true`) or an action position.
    pub fn at(&self, video: bool) -> f64 {
        if video {
            self.video
        } else {
            self.action
        }
    }

    /// x̃0 `[B, L, N]` of `layout`'s sequences, each position truncated to
    /// the top mass of its modality ([`truncate_top_r`]).
    pub fn apply(&self, layout: &SeqLayout, log_x0: &Tensor) -> Tensor {
        if self.video == self.action || layout.video == 0 || layout.action == 0 {
            return truncate_top_r(log_x0, self.at(layout.video > 0));
        }
        let (v, a) = (layout.video as i64, layout.action as i64);
        Tensor::cat(&[truncate_top_r(&log_x0.narrow(1, 0, v), self.video), truncate_top_r(&log_x0.narrow(1, v, a), self.action)], 1)
    }
}

/// One r at every position.
impl From<f64> for Truncation {
    fn from(r: f64) -> Self {
        Self { video: r, action: r }
    }
}

/// Keeps, per position, the most probable classes up to cumulative mass `r`
/// (at least one), renormalised; the rest get LOG_ZERO.
pub fn truncate_top_r(log_p: &Tensor, r: f64) -> Tensor {
    if r >= 1.0 {
        return log_p.shallow_clone();
    }
    if log_p.device() == Device::Cpu {
        truncate_top_r_rows(log_p, r)
    } else {
        truncate_top_r_sorted(log_p, r)
    }
}

/// [`truncate_top_r`] with tensor ops: one sort over the classes.
fn truncate_top_r_sorted(log_p: &Tensor, r: f64) -> Tensor {
    let (sorted, order) = log_p.sort(-1, true);
    let p = sorted.exp();
    let before = p.cumsum(-1, p.kind()) - &p;
    let keep_sorted = before.lt(r);
    let keep = keep_sorted.zeros_like().scatter(-1, &order, &keep_sorted);
    let kept = log_p.where_self(&keep, &log_p.full_like(LOG_ZERO));
    &kept - kept.logsumexp([-1], true)
}

/// Buckets of log-probability per row in [`truncate_top_r_rows`].
const BUCKETS: usize = 64;
/// Classes this far (in nats) below the top share the last bucket: e^-30 of
/// mass cannot move the cut.
const BUCKET_SPAN: f64 = 30.0;

/// [`truncate_top_r`] row by row in plain Rust. libtorch's CPU sort over the
/// classes cost ~20 ms per call here (×K reverse steps per action), and so
/// does a full per-row sort. Instead the classes go into buckets of equal
/// width in log-probability below the top; whole buckets are kept while the
/// mass before them is under r, and only the bucket where the cut falls is
/// sorted. The kept set is the same as after one full sort.
fn truncate_top_r_rows(log_p: &Tensor, r: f64) -> Tensor {
    let log_p = log_p.contiguous();
    match log_p.kind() {
        Kind::Double => truncate_rows::<f64>(&log_p, r),
        Kind::Float => truncate_rows::<f32>(&log_p, r),
        other => truncate_rows::<f32>(&log_p.to_kind(Kind::Float), r).to_kind(other),
    }
}

/// The rows of [`truncate_top_r_rows`] in the tensor's own float type (a
/// conversion costs as much as the truncation).
fn truncate_rows<T>(log_p: &Tensor, r: f64) -> Tensor
where
    T: tch::kind::Element + Copy + Into<f64> + FromF64,
{
    let shape = log_p.size();
    let n = *shape.last().expect("classes") as usize;
    let values = Vec::<T>::try_from(&log_p.view([-1])).expect("float values");
    let mut out = vec![T::from_f64(LOG_ZERO); values.len()];
    let mut top_r = TopR::default();
    for (row, o) in values.chunks(n).zip(out.chunks_mut(n)) {
        for &(i, v) in top_r.of_row(row, r) {
            o[i] = T::from_f64(v);
        }
    }
    Tensor::from_slice(&out).view(shape.as_slice())
}

/// The top-r truncation of one row at a time, with its scratch space kept
/// between rows.
#[derive(Default)]
pub(crate) struct TopR {
    kept: Vec<(usize, f64)>,
    probs: Vec<f64>,
    cut: Vec<u128>,
}

impl TopR {
    /// The classes that the top-`r` truncation keeps of `row` (normalised
    /// log-probabilities), each with its renormalised log-probability.
    pub(crate) fn of_row<T: Copy + Into<f64>>(&mut self, row: &[T], r: f64) -> &[(usize, f64)] {
        let n = row.len();
        let v = |i: usize| -> f64 { row[i].into() };
        self.kept.clear();
        let top = (0..n).max_by(|&a, &b| v(a).total_cmp(&v(b))).expect("classes");
        let hi = v(top);
        // A confident row (the usual case late in sampling) keeps its top class alone.
        if r >= 1.0 {
            self.kept.extend((0..n).map(|i| (i, v(i))));
            return &self.kept;
        }
        if hi.exp() >= r {
            self.kept.push((top, 0.0));
            return &self.kept;
        }
        self.probs.clear();
        self.probs.extend((0..n).map(|i| v(i).exp()));
        let q = &self.probs;
        let lo = (0..n).map(v).fold(hi, f64::min).max(hi - BUCKET_SPAN);
        let width = ((hi - lo) / BUCKETS as f64).max(f64::MIN_POSITIVE);
        let bucket = |x: f64| (((hi - x) / width) as usize).min(BUCKETS - 1);
        let mut in_bucket = [0.0f64; BUCKETS];
        for (i, &p) in q.iter().enumerate() {
            in_bucket[bucket(v(i))] += p;
        }
        let (mut mass, mut c) = (0.0, 0);
        while c < BUCKETS - 1 && mass + in_bucket[c] < r {
            mass += in_bucket[c];
            c += 1;
        }
        self.cut.clear();
        for i in 0..n {
            match bucket(v(i)).cmp(&c) {
                std::cmp::Ordering::Less => self.kept.push((i, 0.0)),
                std::cmp::Ordering::Equal => self.cut.push(descending_key(v(i), i)),
                std::cmp::Ordering::Greater => {}
            }
        }
        self.cut.sort_unstable();
        for &key in &self.cut {
            if mass >= r {
                break;
            }
            let i = key as u64 as usize;
            mass += q[i];
            self.kept.push((i, 0.0));
        }
        let log_mass = mass.ln();
        for (i, lv) in self.kept.iter_mut() {
            *lv = v(*i) - log_mass;
        }
        &self.kept
    }
}

/// The float types a truncated row is written in.
trait FromF64 {
    fn from_f64(x: f64) -> Self;
}
impl FromF64 for f32 {
    fn from_f64(x: f64) -> Self {
        x as f32
    }
}
impl FromF64 for f64 {
    fn from_f64(x: f64) -> Self {
        x
    }
}

/// A key whose ascending order is class `i`'s descending log-probability,
/// then its index: plain integer sorts are several times faster than sorting
/// indices through a comparator. All 64 bits of the f64 are kept: rounding to
/// f32 would tie classes that an f64 sort orders (a long tail of nearly equal
/// classes differs by less than an f32 step).
fn descending_key(log_p: f64, i: usize) -> u128 {
    let bits = log_p.to_bits();
    let ascending = if bits >> 63 == 1 { !bits } else { bits | (1 << 63) };
    (u128::from(!ascending) << 64) | i as u128
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A row whose kept set needs classes far below the top, beside random
    /// rows from flat to peaked: the bucketed version keeps what one sort of
    /// the tensor keeps.
    #[test]
    fn row_wise_truncation_equals_the_sorted_one_on_long_tails() {
        // Several draws: the tail's classes differ by less than an f32 step
        // in some of them (an f32 sort key once kept other classes there).
        for seed in 0..8 {
            tch::manual_seed(seed);
            let n = 3000;
            let noise = Tensor::rand([n], (Kind::Double, Device::Cpu)) * 1e-3;
            let long_tail = (Tensor::full([n], (0.5f64 / (n - 1) as f64).ln(), (Kind::Double, Device::Cpu)) + &noise).index_put_(
                &[Some(Tensor::from_slice(&[7i64]))],
                &Tensor::from_slice(&[0.5f64.ln()]),
                false,
            );
            let scales = Tensor::from_slice(&[0.3f64, 1.0, 3.0, 8.0, 20.0]).view([5, 1]);
            let random = (Tensor::randn([5, n], (Kind::Double, Device::Cpu)) * scales).log_softmax(-1, Kind::Double);
            let log_p = Tensor::cat(&[long_tail.log_softmax(-1, Kind::Double).view([1, n]), random], 0).view([1, 6, n]);
            let rows = truncate_top_r_rows(&log_p, 0.88);
            let sorted = truncate_top_r_sorted(&log_p, 0.88);
            let kept_rows = rows.gt(LOG_ZERO / 2.0);
            assert!(kept_rows.equal(&sorted.gt(LOG_ZERO / 2.0)), "seed {seed}: the same classes are kept");
            let long_tail_kept = i64::try_from(kept_rows.get(0).get(0).sum(Kind::Int64)).unwrap();
            assert!(long_tail_kept > 1000, "the long-tail row needs most of its tail: {long_tail_kept}");
            let diff = f64::try_from((rows.exp() - sorted.exp()).abs().max()).unwrap();
            assert!(diff < 1e-9, "{diff}");
        }
    }
}

impl Diffusion {
    /// Samples `batch` sequences of `layout` from all-[MASK], calling
    /// `denoise(x_k, k)` → log x̃0 `[B, L, N]` once per visited step (see
    /// [`step_schedule`]). x̃0 is truncated to its top-`truncation` mass (one
    /// r, or one per modality: [`Truncation`]), and every draw is restricted
    /// to the position's own modality and [MASK].
    /// The last step lands on k = 0, where the posterior holds no [MASK].
    pub fn sample(
        &self,
        layout: &SeqLayout,
        batch: usize,
        steps: usize,
        truncation: impl Into<Truncation>,
        device: Device,
        mut denoise: impl FnMut(&Tensor, &[usize]) -> Tensor,
    ) -> Tensor {
        let _no_grad = tch::no_grad_guard();
        let truncation = truncation.into();
        let ks = step_schedule(self.timesteps(), steps);
        let allowed = self.allowed_classes(layout, Kind::Float, device);
        let mut x = Tensor::full([batch as i64, layout.len() as i64], self.vocab.mask() as i64, (Kind::Int64, device));
        for pair in ks.windows(2) {
            let (k, s) = (vec![pair[0]; batch], vec![pair[1]; batch]);
            x = self.reverse_step(layout, &denoise(&x, &k), &x, &k, &s, truncation, &allowed);
        }
        x
    }

    /// One reverse step x_k → x_s from log x̃0 `[B, L, N]`: x̃0 truncated to
    /// its top-`truncation` mass, the posterior, a draw restricted by
    /// `allowed` ([`Diffusion::allowed_classes`]). On the CPU, row by row
    /// (reverse.rs); elsewhere with tensor ops.
    #[allow(clippy::too_many_arguments)]
    pub fn reverse_step(
        &self,
        layout: &SeqLayout,
        log_x0: &Tensor,
        x_k: &Tensor,
        k: &[usize],
        s: &[usize],
        truncation: impl Into<Truncation>,
        allowed: &Tensor,
    ) -> Tensor {
        let truncation = truncation.into();
        if x_k.device() == Device::Cpu {
            self.reverse_step_rows(layout, log_x0, x_k, k, s, truncation)
        } else {
            let post = self.q_posterior(&truncation.apply(layout, log_x0), x_k, k, s);
            sample_categorical(&(post + allowed.to_kind(log_x0.kind())))
        }
    }
}
