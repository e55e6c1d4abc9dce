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
}
