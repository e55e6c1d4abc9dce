//! Adam (Kingma & Ba, 2015) with PyTorch's defaults: β = (0.9, 0.999),
//! ε = 1e-8, no weight decay, bias-corrected moments. It is written out here
//! rather than taken from tch because an exact resume needs the moments in
//! the checkpoint, and tch's optimizer does not expose them.

use crate::fused::{on_values, Elem, Pass};
use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::path::Path;
use tch::{Kind, Tensor};

pub const BETA1: f64 = 0.9;
pub const BETA2: f64 = 0.999;
pub const EPS: f64 = 1e-8;

pub struct Adam {
    /// The trainable variables, by name, in a fixed order.
    params: Vec<(String, Tensor)>,
    /// First and second moments, one per parameter.
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Updates taken: the t of the bias correction.
    pub steps: u64,
}

impl Adam {
    /// Adam over the variables of `named` that require gradients.
    pub fn new(named: &[(String, Tensor)]) -> Self {
        let params: Vec<(String, Tensor)> =
            named.iter().filter(|(_, p)| p.requires_grad()).map(|(n, p)| (n.clone(), p.shallow_clone())).collect();
        let zeros = || params.iter().map(|(_, p)| p.zeros_like()).collect::<Vec<_>>();
        Self { m: zeros(), v: zeros(), params, steps: 0 }
    }

    pub fn zero_grad(&self) {
        for (_, p) in &self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// One update at learning rate `lr` from the gradients in place; a
    /// parameter without a gradient (unused this step) keeps its value and moments.
    pub fn step(&mut self, lr: f64) {
        self.steps += 1;
        let t = self.steps as i32;
        let (c1, c2) = (1.0 - BETA1.powi(t), 1.0 - BETA2.powi(t));
        for (((_, p), m), v) in self.params.iter().zip(&self.m).zip(&self.v) {
            let g = p.grad();
            if g.defined() {
                update(p, &g, m, v, lr / c1, c2.sqrt());
            }
        }
    }

    /// The first and second moments, in a fixed order (what data-parallel
    /// ranks take from rank 0 on resume).
    pub fn moments_mut(&mut self) -> impl Iterator<Item = &mut Tensor> {
        self.m.iter_mut().chain(self.v.iter_mut())
    }

    /// What a checkpoint keeps: `m.NAME`, `v.NAME` and the update count `steps`.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len() + 1);
        for (((n, _), m), v) in self.params.iter().zip(&self.m).zip(&self.v) {
            out.push((format!("m.{n}"), m.shallow_clone()));
            out.push((format!("v.{n}"), v.shallow_clone()));
        }
        out.push(("steps".into(), Tensor::from_slice(&[self.steps as i64])));
        out
    }

    /// Restores the state saved in `file` by a checkpoint; a checkpoint of an
    /// older vpdd has none, and then the moments restart (with a note).
    pub fn restore_or_restart(&mut self, file: &Path) -> Result<()> {
        if !file.is_file() {
            eprintln!("{}: no optimizer state (a checkpoint of an older vpdd); Adam's moments restart", file.display());
            return Ok(());
        }
        self.load_state(crate::commit::read_tensors(file)?).with_context(|| format!("{}: not this model's optimizer", file.display()))
    }

    /// Restores [`Adam::state`] of an optimizer over the same parameters.
    pub fn load_state(&mut self, mut saved: HashMap<String, Tensor>) -> Result<()> {
        let steps = saved.remove("steps").context("no update count (steps)")?;
        if steps.kind() != Kind::Int64 || steps.numel() != 1 {
            bail!("the update count is not one int64");
        }
        for (((n, p), m), v) in self.params.iter().zip(&mut self.m).zip(&mut self.v) {
            for (key, moment) in [(format!("m.{n}"), &mut *m), (format!("v.{n}"), &mut *v)] {
                let t = saved.remove(&key).with_context(|| format!("lacks {key}"))?;
                if t.size() != p.size() || t.kind() != p.kind() {
                    bail!("{key} is {:?} {:?}, the parameter {:?} {:?}", t.kind(), t.size(), p.kind(), p.size());
                }
                *moment = t.to_device(p.device());
            }
        }
        if let Some(extra) = saved.keys().next() {
            bail!("holds {extra}, which no parameter of this model has");
        }
        self.steps = steps.int64_value(&[]) as u64;
        Ok(())
    }
}

/// Adam's update of parameter `p` from its gradient `g` and moments `m`, `v`
/// in place: `m ← β₁m + (1 − β₁)g`, `v ← β₂v + (1 − β₂)g²`,
/// `p ← p − step · m / (√v / root_c2 + ε)`, where `step` is the learning rate
/// over the first moment's bias correction and `root_c2` the square root of
/// the second's. One loop over the values where they allow it
/// ([`crate::fused`]), ATen's calls otherwise.
fn update(p: &Tensor, g: &Tensor, m: &Tensor, v: &Tensor, step: f64, root_c2: f64) {
    struct Update {
        step: f64,
        root_c2: f64,
    }
    impl Pass<4> for Update {
        fn run<T: Elem>(self, [p, g, m, v]: [&mut [T]; 4]) {
            let (b1, b2, rest1, rest2) = (T::of(BETA1), T::of(BETA2), T::of(1.0 - BETA1), T::of(1.0 - BETA2));
            let (step, root_c2, eps) = (T::of(self.step), T::of(self.root_c2), T::of(EPS));
            for (((p, &g), m), v) in p.iter_mut().zip(g.iter()).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = *m * b1 + g * rest1;
                *v = *v * b2 + g * g * rest2;
                *p = *p - *m / (v.sqrt() / root_c2 + eps) * step;
            }
        }
    }
    if on_values([p, g, m, v], Update { step, root_c2 }) {
        return;
    }
    tch::no_grad(|| {
        let _ = m.shallow_clone().g_mul_scalar_(BETA1).g_add_(&(g * (1.0 - BETA1)));
        let _ = v.shallow_clone().g_mul_scalar_(BETA2).g_add_(&(g * g * (1.0 - BETA2)));
        let denom = v.sqrt() / root_c2 + EPS;
        let _ = p.shallow_clone().g_sub_(&(m / denom * step));
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Adam on f(x) = Σ c_i x_i² against the update written out in f64.
    #[test]
    fn updates_follow_the_formula_and_a_restored_state_continues_them() {
        let x0 = [0.5f64, -1.5, 2.0];
        let c = [1.0f64, 3.0, 0.5];
        let lrs = [0.1, 0.05, 0.2, 0.01, 0.1];
        // the reference
        let (mut x, mut m, mut v) = (x0, [0.0; 3], [0.0; 3]);
        for (t, lr) in lrs.iter().enumerate() {
            let t = t as i32 + 1;
            for i in 0..3 {
                let g = 2.0 * c[i] * x[i];
                m[i] = BETA1 * m[i] + (1.0 - BETA1) * g;
                v[i] = BETA2 * v[i] + (1.0 - BETA2) * g * g;
                let (mh, vh) = (m[i] / (1.0 - BETA1.powi(t)), v[i] / (1.0 - BETA2.powi(t)));
                x[i] -= lr * mh / (vh.sqrt() + EPS);
            }
        }
        let run = |steps: std::ops::Range<usize>, p: &Tensor, opt: &mut Adam| {
            let ct = Tensor::from_slice(&c);
            for s in steps {
                opt.zero_grad();
                (p * p * &ct).sum(Kind::Double).backward();
                opt.step(lrs[s]);
            }
        };
        let p = Tensor::from_slice(&x0).set_requires_grad(true);
        let mut opt = Adam::new(&[("x".into(), p.shallow_clone())]);
        run(0..2, &p, &mut opt);
        // a second optimizer over a copy, restored from the first's state, takes the rest
        let state: HashMap<String, Tensor> = opt.state().into_iter().map(|(n, t)| (n, t.copy())).collect();
        let q = p.detach().copy().set_requires_grad(true);
        let mut resumed = Adam::new(&[("x".into(), q.shallow_clone())]);
        resumed.load_state(state).unwrap();
        run(2..lrs.len(), &q, &mut resumed);
        let got = Vec::<f64>::try_from(&q.detach()).unwrap();
        for i in 0..3 {
            assert!((got[i] - x[i]).abs() < 1e-12, "x[{i}] = {} against {}", got[i], x[i]);
        }
        assert!(got != x0.to_vec(), "the parameters moved");
        assert_eq!(resumed.steps, 5);
        // a state of another model is refused, naming what is wrong
        let other = Tensor::zeros([2], (Kind::Double, tch::Device::Cpu)).set_requires_grad(true);
        let mut wrong = Adam::new(&[("x".into(), other)]);
        let e = wrong.load_state(opt.state().into_iter().collect()).unwrap_err().to_string();
        assert!(e.contains("m.x") && e.contains("[3]"), "{e}");
        let mut renamed = Adam::new(&[("y".into(), p.shallow_clone())]);
        let e = renamed.load_state(opt.state().into_iter().collect()).unwrap_err().to_string();
        assert!(e.contains("lacks m.y"), "{e}");
    }

    /// The loop over f32 memory equals ATen's calls on the same values (held
    /// in strided views, which take ATen's path) over several updates, to f32 rounding.
    #[test]
    fn the_loop_over_memory_is_atens_update() {
        tch::manual_seed(3);
        use crate::fused::tests::{max_relative, strided_copy as strided};
        let n = 1027;
        let (p, m) = (Tensor::randn([n], (Kind::Float, tch::Device::Cpu)), Tensor::zeros([n], (Kind::Float, tch::Device::Cpu)));
        let (v, p0) = (m.copy(), p.copy());
        let (ps, ms, vs) = (strided(&p), strided(&m), strided(&v));
        for t in 1..=4 {
            let g = Tensor::randn([n], (Kind::Float, tch::Device::Cpu)) * 10f64.powi(t - 3);
            let (c1, c2) = (1.0 - BETA1.powi(t), 1.0 - BETA2.powi(t));
            update(&p, &g, &m, &v, 1e-3 / c1, c2.sqrt());
            update(&ps, &strided(&g), &ms, &vs, 1e-3 / c1, c2.sqrt());
        }
        for (a, b) in [(&p, &ps), (&m, &ms), (&v, &vs)] {
            let d = max_relative(a, b);
            assert!(d < 1e-6, "{d}");
        }
        let moved = (&p - &p0).abs().max().double_value(&[]);
        assert!(moved > 1e-3, "the parameters moved by {moved}");
    }
}
