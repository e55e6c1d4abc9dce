//! N ranks as threads of one process, for testing data-parallel training on
//! the CPU. A sum over ranks is taken in f64 in rank order by every rank
//! alike, so all ranks hold the same result, and with integer or small
//! inputs it is exact. A rank that fails leaves the others waiting at the
//! next operation: this is a test harness, not a launcher.

use crate::Collective;
use anyhow::{bail, Result};
use std::sync::{Arc, Barrier, Mutex};
use tch::{Kind, Tensor};

struct Shared {
    world: usize,
    barrier: Barrier,
    /// What each rank put in for the operation under way.
    slots: Mutex<Vec<Vec<f64>>>,
}

/// One rank of a [`thread_ranks`] group; move it into its thread.
pub struct ThreadRank {
    rank: usize,
    shared: Arc<Shared>,
}

/// The ranks of a world of `world` threads.
pub fn thread_ranks(world: usize) -> Vec<ThreadRank> {
    let shared = Arc::new(Shared { world, barrier: Barrier::new(world), slots: Mutex::new(vec![Vec::new(); world]) });
    (0..world).map(|rank| ThreadRank { rank, shared: shared.clone() }).collect()
}

impl ThreadRank {
    /// Puts this rank's `values` in, waits for all, and returns every rank's.
    fn gather(&self, values: Vec<f64>) -> Vec<Vec<f64>> {
        self.shared.slots.lock().expect("slots")[self.rank] = values;
        self.shared.barrier.wait();
        let all = self.shared.slots.lock().expect("slots").clone();
        // nobody may put in the next operation's values before all have read these
        self.shared.barrier.wait();
        all
    }
}

fn values(t: &Tensor) -> Result<Vec<f64>> {
    if !matches!(t.kind(), Kind::Float | Kind::Double | Kind::BFloat16 | Kind::Half) {
        bail!("collectives take floating-point buffers, not {:?}", t.kind());
    }
    Ok(Vec::<f64>::try_from(&t.detach().to_kind(Kind::Double).reshape([-1]))?)
}

fn write(t: &mut Tensor, v: &[f64]) {
    let src = Tensor::from_slice(v).to_kind(t.kind()).reshape(t.size());
    tch::no_grad(|| {
        let _ = t.copy_(&src);
    });
}

impl Collective for ThreadRank {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world(&self) -> usize {
        self.shared.world
    }
    fn all_reduce_sum(&self, t: &mut Tensor) -> Result<()> {
        let all = self.gather(values(t)?);
        let n = all[self.rank].len();
        if let Some((r, v)) = all.iter().enumerate().find(|(_, v)| v.len() != n) {
            bail!("rank {} reduces {n} values, rank {r} {}", self.rank, v.len());
        }
        let sum: Vec<f64> = (0..n).map(|i| all.iter().map(|v| v[i]).sum()).collect();
        write(t, &sum);
        Ok(())
    }
    fn broadcast(&self, t: &mut Tensor, root: usize) -> Result<()> {
        let all = self.gather(values(t)?);
        if all[root].len() != all[self.rank].len() {
            bail!("rank {} receives {} values, rank {root} sends {}", self.rank, all[self.rank].len(), all[root].len());
        }
        write(t, &all[root]);
        Ok(())
    }
    fn barrier(&self) -> Result<()> {
        self.shared.barrier.wait();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sums and broadcasts against the values written out; a mismatch of
    /// sizes is reported by every rank.
    #[test]
    fn sums_and_broadcasts_what_every_rank_holds() {
        let world = 3;
        let handles: Vec<_> = thread_ranks(world)
            .into_iter()
            .map(|c| {
                std::thread::spawn(move || {
                    let r = c.rank() as f32;
                    let mut t = Tensor::from_slice(&[r, 10.0 * r, 0.5]);
                    c.all_reduce_sum(&mut t).unwrap();
                    let sum = Vec::<f32>::try_from(&t).unwrap();
                    let mut b = Tensor::from_slice(&[r + 1.0, r + 2.0]).view([1, 2]);
                    c.broadcast(&mut b, 2).unwrap();
                    let got = Vec::<f32>::try_from(&b.view([-1])).unwrap();
                    let mut odd = Tensor::zeros([1 + c.rank() as i64], (Kind::Float, tch::Device::Cpu));
                    let e = c.all_reduce_sum(&mut odd).unwrap_err().to_string();
                    c.barrier().unwrap();
                    (sum, got, e)
                })
            })
            .collect();
        for h in handles {
            let (sum, got, e) = h.join().unwrap();
            assert_eq!(sum, vec![3.0, 30.0, 1.5]);
            assert_eq!(got, vec![3.0, 4.0], "rank 2's values");
            assert!(e.contains("reduces") && e.contains("values, rank"), "{e}");
        }
    }
}
