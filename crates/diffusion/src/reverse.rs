//! One reverse step x_k → x_s on the CPU, row by row: x̃0's top-r
//! truncation, the posterior q(x_s | x_k, x̃0) and the draw, without the
//! `[B, L, N]` posterior ever being made. At a position of modality m the
//! posterior (posterior.rs) restricted to what the position may hold (m and
//! [MASK]) is a mixture of three parts:
//!   p(x_k) = e^{at_xk}, and for c ∈ m, c ≠ x_k,
//!   p(c) = e^{A_m + log ᾱ_s} x̃0(c) + e^{A_m + B_m},
//! that is "x_k stays", "a class of x̃0's kept mass" and "uniform over m";
//! so a draw costs x̃0's kept classes, not N. The tensor path (truncation,
//! posterior, Gumbel draw) took a quarter of a `tiny` decision (issue 18).

use crate::posterior::X0Summary;
use crate::sampler::{TopR, Truncation};
use crate::{Diffusion, SeqLayout, LOG_ZERO};
use tch::{Device, Kind, Tensor};

/// One position's posterior as the three parts of a mixture.
#[derive(Debug, Clone)]
pub(crate) struct Mixture {
    x_k: usize,
    /// The position's modality: its first class and how many.
    first: usize,
    count: usize,
    /// The parts' weights, relative: x_k stays, x̃0's kept classes, uniform over m.
    stay: f64,
    from_x0: f64,
    uniform: f64,
    /// x̃0's kept classes of m other than x_k, with their probabilities.
    kept: Vec<(usize, f64)>,
}

impl Mixture {
    fn in_modality(&self, c: usize) -> bool {
        (self.first..self.first + self.count).contains(&c)
    }

    /// Classes of m other than x_k.
    fn others(&self) -> usize {
        self.count - usize::from(self.in_modality(self.x_k))
    }

    /// The class drawn by the uniforms `u` (which part) and `v` (which class in it), each in [0, 1).
    pub(crate) fn draw(&self, u: f64, v: f64) -> usize {
        let total = self.stay + self.from_x0 + self.uniform;
        let t = u * total;
        if t < self.stay || total <= 0.0 {
            return self.x_k;
        }
        if t < self.stay + self.from_x0 {
            let mass: f64 = self.kept.iter().map(|k| k.1).sum();
            let mut target = v * mass;
            for &(c, p) in &self.kept {
                if target < p {
                    return c;
                }
                target -= p;
            }
            return self.kept.last().expect("x̃0's part has mass only with kept classes").0;
        }
        let others = self.others();
        let mut i = ((v * others as f64) as usize).min(others - 1);
        if self.in_modality(self.x_k) && self.first + i >= self.x_k {
            i += 1;
        }
        self.first + i
    }

    /// Its probabilities over all `n` classes, normalised.
    #[cfg(test)]
    pub(crate) fn dense(&self, n: usize) -> Vec<f64> {
        let mut p = vec![0.0; n];
        let kept_mass: f64 = self.kept.iter().map(|k| k.1).sum();
        for (c, pc) in p.iter_mut().enumerate().skip(self.first).take(self.count) {
            if c != self.x_k {
                *pc += self.uniform / self.others() as f64;
            }
        }
        for &(c, q) in &self.kept {
            p[c] += self.from_x0 * q / kept_mass;
        }
        p[self.x_k] += self.stay;
        let total: f64 = p.iter().sum();
        p.iter().map(|x| x / total).collect()
    }
}

/// x̃0's kept classes (top-`r_of(row)`) of each row of `n` log-probabilities.
fn kept_of_rows<T: Copy + Into<f64>>(values: &[T], n: usize, r_of: impl Fn(usize) -> f64) -> Vec<Vec<(usize, f64)>> {
    let mut top_r = TopR::default();
    values.chunks(n).enumerate().map(|(i, row)| top_r.of_row(row, r_of(i)).to_vec()).collect()
}

/// log Σ e^v over `values`, or, when there are none, what a logsumexp over
/// `count` entries at LOG_ZERO gives (the tensor path's value).
fn log_sum_or_empty(values: impl Iterator<Item = f64>, count: usize) -> f64 {
    let sum: f64 = values.map(f64::exp).sum();
    if sum > 0.0 {
        sum.ln()
    } else {
        LOG_ZERO + (count as f64).ln()
    }
}

impl Diffusion {
    /// One reverse step x_k → x_s of the sequences `x_k` `[B, L]` of
    /// `layout` at steps `k` → `s`, given log x̃0 `[B, L, N]` (before its
    /// top-`r` truncation, r per modality): equal in distribution to the Gumbel draw from
    /// q_posterior(r.apply(log x̃0)) restricted to each position's
    /// own modality and [MASK]. Uniforms come from libtorch's generator, so
    /// `tch::manual_seed` makes it reproducible.
    pub(crate) fn reverse_step_rows(
        &self,
        layout: &SeqLayout,
        log_x0: &Tensor,
        x_k: &Tensor,
        k: &[usize],
        s: &[usize],
        r: Truncation,
    ) -> Tensor {
        let rows = self.posteriors(layout, log_x0, x_k, k, s, r);
        let u = Vec::<f64>::try_from(Tensor::rand([2 * rows.len() as i64], (Kind::Double, Device::Cpu))).expect("uniforms");
        let x: Vec<i64> = rows.iter().zip(u.chunks(2)).map(|(p, u)| p.draw(u[0], u[1]) as i64).collect();
        Tensor::from_slice(&x).view(x_k.size().as_slice()).to_device(x_k.device())
    }

    /// The posterior of every position as a [`Mixture`], row-major.
    pub(crate) fn posteriors(
        &self,
        layout: &SeqLayout,
        log_x0: &Tensor,
        x_k: &Tensor,
        k: &[usize],
        s: &[usize],
        r: Truncation,
    ) -> Vec<Mixture> {
        let (b, l, n) = log_x0.size3().expect("log x̃0 [B, L, N]");
        assert_eq!((l as usize, n as usize), (layout.len(), self.vocab.size()), "log x̃0 [B, L, N] of the layout and vocabulary");
        assert_eq!(x_k.size(), [b, l], "x_k [B, L]");
        let values = log_x0.to_device(Device::Cpu).contiguous();
        let r_of = |row: usize| r.at(layout.is_video(row));
        let kept_per_row = match values.kind() {
            Kind::Double => kept_of_rows(&Vec::<f64>::try_from(values.view([-1])).expect("values"), n as usize, r_of),
            _ => kept_of_rows(&Vec::<f32>::try_from(values.to_kind(Kind::Float).view([-1])).expect("values"), n as usize, r_of),
        };
        let (j, ja, mask) = (self.vocab.video, self.vocab.action, self.vocab.mask());
        let l = layout.len();
        let xs: Vec<usize> =
            Vec::<i64>::try_from(x_k.to_device(Device::Cpu).view([-1])).expect("ids").into_iter().map(|x| x as usize).collect();
        // The summary of x̃0 that the posterior's terms need, per position.
        let mut summary: [Vec<f64>; 4] = Default::default();
        for (row_kept, &xk) in kept_per_row.iter().zip(&xs) {
            let at = |c: usize| row_kept.iter().find(|k| k.0 == c).map_or(LOG_ZERO, |k| k.1);
            let rest = |lo: usize, count: usize| {
                log_sum_or_empty(row_kept.iter().filter(|k| (lo..lo + count).contains(&k.0) && k.0 != xk).map(|k| k.1), count)
            };
            summary[0].push(at(xk));
            summary[1].push(rest(0, j));
            summary[2].push(rest(j, ja));
            summary[3].push(at(mask));
        }
        let (kind, device) = (log_x0.kind(), log_x0.device());
        let column = |v: &[f64]| Tensor::from_slice(v).view([-1, l as i64, 1]).to_kind(kind).to_device(device);
        let x0 = X0Summary {
            at_xk: column(&summary[0]),
            rest_video: column(&summary[1]),
            rest_action: column(&summary[2]),
            at_mask: column(&summary[3]),
        };
        let terms = self.terms(&x0, &self.cases(x_k), k, s);
        let values_of =
            |t: &Tensor| Vec::<f64>::try_from(t.to_device(Device::Cpu).to_kind(Kind::Double).contiguous().view([-1])).expect("terms");
        let (a_video, b_video, a_action, b_action) =
            (values_of(&terms.a_video), values_of(&terms.b_video), values_of(&terms.a_action), values_of(&terms.b_action));
        let (at_xk, alpha_s) = (values_of(&terms.at_xk), values_of(&terms.alpha_s));
        kept_per_row
            .into_iter()
            .enumerate()
            .map(|(i, row_kept)| {
                let xk = xs[i];
                let (first, count, a, b) =
                    if layout.is_video(i) { (0, j, a_video[i], b_video[i]) } else { (j, ja, a_action[i], b_action[i]) };
                let mut row = Mixture { x_k: xk, first, count, stay: 0.0, from_x0: 0.0, uniform: 0.0, kept: Vec::new() };
                row.kept = row_kept.into_iter().filter(|&(c, _)| row.in_modality(c) && c != xk).map(|(c, v)| (c, v.exp())).collect();
                let kept_mass: f64 = row.kept.iter().map(|k| k.1).sum();
                let log_of = |x: f64| if x > 0.0 { x.ln() } else { f64::NEG_INFINITY };
                // The parts' log-weights; x_k outside m and [MASK] cannot stay (the position may not hold it).
                let stay = if row.in_modality(xk) || xk == mask { at_xk[i] } else { f64::NEG_INFINITY };
                let from_x0 = a + alpha_s[i / l] + log_of(kept_mass);
                let uniform = a + b + log_of(row.others() as f64);
                let top = stay.max(from_x0).max(uniform);
                (row.stay, row.from_x0, row.uniform) = ((stay - top).exp(), (from_x0 - top).exp(), (uniform - top).exp());
                row
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Truncation;
    use crate::{truncate_top_r, Schedule, Vocab};

    fn diffusion() -> Diffusion {
        Diffusion::new(Vocab::new(6, 3), Schedule::linear(100, [0.99999, 0.000009], [0.000009, 0.99999]))
    }

    /// Sequences at different steps, x̃0 from flat to peaked, x_k drawn from
    /// q(x_k | x0) so that it holds [MASK]s and tokens of both modalities.
    fn cases(d: &Diffusion, layout: &SeqLayout) -> (Tensor, Tensor, Vec<usize>, Vec<usize>) {
        tch::manual_seed(11);
        let b = 6;
        let (j, ja) = (d.vocab.video as i64, d.vocab.action as i64);
        let scales = Tensor::from_slice(&[0.3f64, 1.0, 2.0, 4.0, 8.0, 1.5]).view([b, 1, 1]);
        let video = Tensor::randn([b, layout.video as i64, j], (Kind::Double, Device::Cpu)) * &scales;
        let action = Tensor::randn([b, layout.action as i64, ja], (Kind::Double, Device::Cpu)) * &scales;
        let log_x0 = d.log_x0_from_logits(layout, Some(&video), Some(&action));
        let x0 = Tensor::cat(
            &[
                Tensor::randint(j, [b, layout.video as i64], (Kind::Int64, Device::Cpu)),
                Tensor::randint(ja, [b, layout.action as i64], (Kind::Int64, Device::Cpu)) + j,
            ],
            1,
        );
        let (k, s) = (vec![100, 70, 40, 20, 5, 1], vec![90, 35, 39, 0, 2, 0]);
        (log_x0, d.q_sample(&x0, &k), k, s)
    }

    /// x̃0 truncated position by position, each at its own modality's r.
    fn truncated_by_position(log_x0: &Tensor, layout: &SeqLayout, r: Truncation) -> Tensor {
        let rows: Vec<Tensor> = (0..layout.len()).map(|i| truncate_top_r(&log_x0.narrow(1, i as i64, 1), r.at(i < layout.video))).collect();
        Tensor::cat(&rows, 1)
    }

    /// The mixture's probabilities are the tensor path's posterior, restricted
    /// to each position's modality and [MASK] and renormalised; with one r
    /// per modality, the video rows keep the video's top mass and the action
    /// rows the actions'.
    #[test]
    fn posteriors_equal_the_dense_posterior() {
        let d = diffusion();
        let layout = SeqLayout::new(5, 4);
        let (log_x0, x_k, k, s) = cases(&d, &layout);
        let masks = i64::try_from(x_k.eq(d.vocab.mask() as i64).sum(Kind::Int64)).unwrap();
        assert!(masks > 0 && masks < x_k.numel() as i64, "both [MASK]s and tokens in x_k: {masks}");
        let n = d.vocab.size();
        let per_kind = [Truncation { video: 0.5, action: 0.88 }, Truncation { video: 1.0, action: 0.3 }];
        for r in [Truncation::from(0.88), 0.5.into(), 1.0.into()].into_iter().chain(per_kind) {
            let allowed = d.allowed_classes(&layout, Kind::Double, Device::Cpu);
            let truncated = truncated_by_position(&log_x0, &layout, r);
            let apply_diff = f64::try_from((r.apply(&layout, &log_x0).exp() - truncated.exp()).abs().max()).unwrap();
            assert!(apply_diff < 1e-12, "the tensor path's truncation, {r:?}: {apply_diff}");
            let post = d.q_posterior(&truncated, &x_k, &k, &s) + allowed;
            let dense = Vec::<f64>::try_from(post.softmax(-1, Kind::Double).view([-1])).unwrap();
            let rows = d.posteriors(&layout, &log_x0, &x_k, &k, &s, r);
            for (i, row) in rows.iter().enumerate() {
                let want = &dense[i * n..(i + 1) * n];
                let got = row.dense(n);
                let diff = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
                assert!(diff < 1e-9, "{r:?}, position {i}: {want:?} against {got:?}");
            }
        }
    }

    /// Draws from a position's mixture have its probabilities.
    #[test]
    fn draws_follow_the_posteriors() {
        let d = diffusion();
        let layout = SeqLayout::new(5, 4);
        let (log_x0, x_k, k, s) = cases(&d, &layout);
        let n = d.vocab.size();
        // Many copies of the batch in one step: each copy draws independently.
        let draws = 40_000;
        let copies = |v: &[usize]| v.repeat(draws);
        let x = d
            .reverse_step_rows(
                &layout,
                &log_x0.repeat([draws as i64, 1, 1]),
                &x_k.repeat([draws as i64, 1]),
                &copies(&k),
                &copies(&s),
                0.88.into(),
            )
            .view([draws as i64, -1]);
        let rows = d.posteriors(&layout, &log_x0, &x_k, &k, &s, 0.88.into());
        for (i, row) in rows.iter().enumerate() {
            let counts = x.select(1, i as i64).bincount(None::<Tensor>, n as i64);
            let freq = Vec::<f64>::try_from(counts.to_kind(Kind::Double) / draws as f64).unwrap();
            let want = row.dense(n);
            let diff = want.iter().zip(&freq).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(diff < 0.012, "position {i}: frequencies {freq:?} against {want:?}");
        }
    }
}
