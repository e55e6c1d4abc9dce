//! Gradient buckets: the gradients are averaged over the ranks a bucket at a
//! time, each bucket one flat buffer, so that a world of GPUs makes a few
//! large all-reduces rather than one per parameter (PyTorch DDP's scheme and
//! its default of 25 MiB a bucket).
//!
//! DDP reduces a bucket as soon as the backward pass has filled it. tch has
//! no gradient hooks, so here the buckets are reduced after the backward
//! pass; NCCL still runs the bucket reductions back to back on the GPU
//! without waiting for the host between them. Buckets are filled from the
//! last parameter to the first, the order in which backward produces them.

use crate::Collective;
use anyhow::Result;
use tch::Tensor;

/// PyTorch DDP's default bucket size.
pub const DEFAULT_BUCKET_BYTES: usize = 25 << 20;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Buckets {
    /// Indices into the parameter list, each bucket in reduction order.
    pub groups: Vec<Vec<usize>>,
}

impl Buckets {
    /// Buckets of at most `cap` bytes over parameters of `bytes` each, last
    /// parameter first; a parameter larger than `cap` is a bucket of its own.
    pub fn new(bytes: &[usize], cap: usize) -> Self {
        let mut groups: Vec<Vec<usize>> = Vec::new();
        let mut filled = 0;
        for i in (0..bytes.len()).rev() {
            match groups.last_mut() {
                Some(g) if filled + bytes[i] <= cap => g.push(i),
                _ => {
                    groups.push(vec![i]);
                    filled = 0;
                }
            }
            filled += bytes[i];
        }
        Self { groups }
    }

    /// The buckets of `params`' tensors.
    pub fn of(params: &[Tensor], cap: usize) -> Self {
        let bytes: Vec<usize> = params.iter().map(|p| p.numel() * p.kind().elt_size_in_bytes()).collect();
        Self::new(&bytes, cap)
    }

    /// Replaces each gradient of `params` by its mean over the ranks, one
    /// all-reduce per bucket. Parameters without a gradient (unused by the
    /// loss, on every rank alike, since all ranks run the same graph) are
    /// left out. One rank alone changes nothing.
    pub fn average_gradients(&self, params: &[Tensor], c: &dyn Collective) -> Result<()> {
        if c.world() == 1 {
            return Ok(());
        }
        let scale = 1.0 / c.world() as f64;
        tch::no_grad(|| {
            for g in &self.groups {
                let grads: Vec<Tensor> = g.iter().map(|&i| params[i].grad()).filter(|g| g.defined()).collect();
                if grads.is_empty() {
                    continue;
                }
                let mut flat = Tensor::cat(&grads.iter().map(|g| g.reshape([-1])).collect::<Vec<_>>(), 0);
                c.all_reduce_sum(&mut flat)?;
                let _ = flat.g_mul_scalar_(scale);
                let mut at = 0;
                for mut grad in grads {
                    let n = grad.numel() as i64;
                    let _ = grad.copy_(&flat.narrow(0, at, n).view_as(&grad));
                    at += n;
                }
            }
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::threads::thread_ranks;
    use tch::Kind;

    #[test]
    fn buckets_hold_every_parameter_once_within_the_cap_last_first() {
        let bytes = [40, 8, 8, 100, 16, 4, 4];
        let b = Buckets::new(&bytes, 32);
        assert_eq!(b.groups, vec![vec![6, 5, 4], vec![3], vec![2, 1], vec![0]]);
        let mut all: Vec<usize> = b.groups.concat();
        all.sort();
        assert_eq!(all, (0..bytes.len()).collect::<Vec<_>>());
        for g in &b.groups {
            let size: usize = g.iter().map(|&i| bytes[i]).sum();
            assert!(size <= 32 || g.len() == 1, "{g:?} holds {size} bytes");
        }
        assert_eq!(Buckets::new(&bytes, usize::MAX).groups.len(), 1);
    }

    /// Over 3 thread ranks, each parameter's gradient becomes the mean of
    /// the ranks' gradients, whatever bucket it fell in; a parameter without
    /// a gradient stays without one.
    #[test]
    fn averaged_gradients_are_the_mean_over_ranks() {
        let world = 3;
        let shapes: [&[i64]; 4] = [&[2, 3], &[5], &[1], &[4, 2]];
        let handles: Vec<_> = thread_ranks(world)
            .into_iter()
            .map(|c| {
                std::thread::spawn(move || {
                    let r = c.rank() as f64;
                    let params: Vec<Tensor> =
                        shapes.iter().map(|s| Tensor::ones(*s, (Kind::Float, tch::Device::Cpu)).set_requires_grad(true)).collect();
                    // rank r's loss: (r + 1) · Σ_i (i + 1) · sum(p_i), except parameter 2, unused
                    let loss = params
                        .iter()
                        .enumerate()
                        .filter(|(i, _)| *i != 2)
                        .map(|(i, p)| p.sum(Kind::Float) * ((i + 1) as f64 * (r + 1.0)))
                        .reduce(|a, b| a + b)
                        .unwrap();
                    loss.backward();
                    Buckets::of(&params, 24).average_gradients(&params, &c).unwrap();
                    params
                        .iter()
                        .map(|p| p.grad())
                        .map(|g| g.defined().then(|| Vec::<f32>::try_from(&g.reshape([-1])).unwrap()))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        // the mean of (r + 1) over r = 0, 1, 2 is 2
        for h in handles {
            let grads = h.join().unwrap();
            for (i, g) in grads.iter().enumerate() {
                match g {
                    None => assert_eq!(i, 2),
                    Some(g) => assert!(g.iter().all(|&v| v == 2.0 * (i + 1) as f32), "parameter {i}: {g:?}"),
                }
            }
        }
    }
}
