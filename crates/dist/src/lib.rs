//! Data-parallel training: every rank holds the whole model, trains on its
//! slice of each global batch, and the ranks average their gradients before
//! each optimiser step, so that N ranks take the steps one process would take
//! on the N-times-larger batch.
//!
//! [`Collective`] is what the training loop needs of the ranks: a sum of
//! buffers over the ranks, a broadcast from one rank, and a barrier. Three
//! implementations: [`Single`] (one process: today's training, untouched),
//! [`threads::thread_ranks`] (N ranks as threads of one process, summing
//! exactly in rank order; for tests on the CPU) and [`nccl::Nccl`] (one
//! process per GPU, launched by `torchrun` or by hand with its environment
//! variables, see [`launch::Launch`]).

pub mod buckets;
pub mod launch;
pub mod nccl;
pub mod rendezvous;
pub mod threads;

use anyhow::{bail, Result};
use std::ops::Range;
use tch::Tensor;

/// The collective operations of data-parallel training. Buffers are
/// contiguous floating-point tensors on the rank's device, changed in place;
/// every rank must make the same calls in the same order with tensors of the
/// same shape and kind.
pub trait Collective {
    /// This process's rank in 0..world.
    fn rank(&self) -> usize;
    /// How many ranks train together.
    fn world(&self) -> usize;
    /// Replaces `t` by its element-wise sum over the ranks.
    fn all_reduce_sum(&self, t: &mut Tensor) -> Result<()>;
    /// Replaces `t` on every rank by its value on rank `root`.
    fn broadcast(&self, t: &mut Tensor, root: usize) -> Result<()>;
    /// Returns once every rank has called it.
    fn barrier(&self) -> Result<()>;
    /// Rank 0 alone writes checkpoints and metrics.
    fn is_root(&self) -> bool {
        self.rank() == 0
    }
}

/// One process training alone: every operation is the identity.
pub struct Single;

impl Collective for Single {
    fn rank(&self) -> usize {
        0
    }
    fn world(&self) -> usize {
        1
    }
    fn all_reduce_sum(&self, _: &mut Tensor) -> Result<()> {
        Ok(())
    }
    fn broadcast(&self, _: &mut Tensor, _: usize) -> Result<()> {
        Ok(())
    }
    fn barrier(&self) -> Result<()> {
        Ok(())
    }
}

/// The rows of a global batch of `global` sequences that `rank` of `world`
/// trains on: consecutive and disjoint, together all of them. The global
/// batch must split evenly, so that the mean of the ranks' mean losses is the
/// mean over the global batch.
pub fn rank_rows(global: usize, rank: usize, world: usize) -> Result<Range<usize>> {
    if world == 0 || rank >= world {
        bail!("rank {rank} of a world of {world}");
    }
    if global % world != 0 {
        bail!("a batch of {global} sequences does not split evenly over {world} ranks; choose a batch size that is a multiple of {world}");
    }
    let per = global / world;
    Ok(rank * per..(rank + 1) * per)
}

/// The rows of `local` `[n, ...]` of every rank of `c` (each rank the same
/// n), rank 0's first: `[world · n, ...]`, the same on every rank. Each rank
/// writes its rows into zeros and the ranks sum them, so the result is exact.
pub fn gather_rows(c: &dyn Collective, local: &Tensor) -> Result<Tensor> {
    if c.world() == 1 {
        return Ok(local.shallow_clone());
    }
    let n = local.size()[0];
    let mut size = local.size();
    size[0] = n * c.world() as i64;
    let mut all = Tensor::zeros(size.as_slice(), (local.kind(), local.device()));
    all.narrow(0, n * c.rank() as i64, n).copy_(local);
    c.all_reduce_sum(&mut all)?;
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rank_rows_split_a_batch_into_disjoint_slices_that_cover_it() {
        for world in 1..=4 {
            let global = 12;
            let mut seen = vec![0; global];
            for rank in 0..world {
                let r = rank_rows(global, rank, world).unwrap();
                assert_eq!(r.len(), global / world);
                for i in r {
                    seen[i] += 1;
                }
            }
            assert!(seen.iter().all(|&n| n == 1), "world {world}: {seen:?}");
        }
        let e = rank_rows(10, 0, 4).unwrap_err().to_string();
        assert!(e.contains("does not split evenly over 4 ranks"), "{e}");
        assert!(rank_rows(8, 4, 4).is_err());
    }

    #[test]
    fn gather_rows_puts_every_ranks_rows_in_rank_order_on_every_rank() {
        let ranks = threads::thread_ranks(3);
        let gathered: Vec<Vec<f32>> = std::thread::scope(|s| {
            let handles: Vec<_> = ranks
                .into_iter()
                .map(|rank| {
                    s.spawn(move || {
                        let r = rank.rank() as f32;
                        let local = Tensor::from_slice(&[r, r + 0.5, -r, 10.0 * r]).view([2, 2]);
                        let all = gather_rows(&rank, &local).unwrap();
                        assert_eq!(all.size(), [6, 2]);
                        Vec::<f32>::try_from(all.flatten(0, -1)).unwrap()
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let want = [0.0, 0.5, -0.0, 0.0, 1.0, 1.5, -1.0, 10.0, 2.0, 2.5, -2.0, 20.0];
        for g in gathered {
            assert_eq!(g, want);
        }
        let alone = Tensor::from_slice(&[1.0f32, 2.0]).view([1, 2]);
        assert_eq!(Vec::<f32>::try_from(gather_rows(&Single, &alone).unwrap().flatten(0, -1)).unwrap(), [1.0, 2.0]);
    }
}
