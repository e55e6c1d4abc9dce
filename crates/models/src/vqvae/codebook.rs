//! The VQ-VAE's codebook: J code vectors of d, learned by exponential moving
//! averages of the encoder outputs assigned to them, with dead-code restart.

use tch::nn;
use tch::{Kind, Tensor};
use vpdd_dist::{Collective, Single};

/// The codebook, learned by exponential moving averages of the encoder
/// outputs assigned to each code (not by gradients).
#[derive(Debug)]
pub struct Codebook {
    /// J × d.
    pub embeddings: Tensor,
    /// EMA of how many encoder outputs each code received, `[J]`.
    pub ema_count: Tensor,
    /// EMA of their sum, `[J, d]`.
    pub ema_sum: Tensor,
    /// 1 once initialised from encoder outputs.
    initialised: Tensor,
    pub decay: f64,
}

impl Codebook {
    pub fn new(vs: &nn::Path, codes: i64, dim: i64, decay: f64) -> Self {
        let mut embeddings = vs.zeros_no_train("embeddings", &[codes, dim]);
        tch::no_grad(|| embeddings.copy_(&Tensor::randn([codes, dim], (Kind::Float, embeddings.device()))));
        Self {
            embeddings,
            ema_count: vs.ones_no_train("ema_count", &[codes]),
            ema_sum: vs.zeros_no_train("ema_sum", &[codes, dim]),
            initialised: vs.zeros_no_train("initialised", &[1]),
            decay,
        }
    }

    pub fn size(&self) -> i64 {
        self.embeddings.size()[0]
    }

    /// Nearest code of each row of `z` `[N, d]`.
    pub fn nearest(&self, z: &Tensor) -> Tensor {
        let zz = z.pow_tensor_scalar(2).sum_dim_intlist(-1, true, Kind::Float);
        let ee = self.embeddings.pow_tensor_scalar(2).sum_dim_intlist(-1, false, Kind::Float).unsqueeze(0);
        let d: Tensor = zz - z.matmul(&self.embeddings.tr()) * 2.0 + ee;
        d.argmin(-1, false)
    }

    /// One EMA step from encoder outputs `z` `[N, d]` assigned to `codes`
    /// `[N]` (VideoGPT): counts and sums decay towards this batch's, the
    /// embeddings become sum / (Laplace-smoothed) count, and every code whose
    /// EMA count fell below 1 is restarted at an encoder output of this
    /// batch, taken from `pool` `[M, d]` (M ≥ J) in order.
    pub fn ema_update(&mut self, z: &Tensor, codes: &Tensor, pool: &Tensor) {
        self.ema_update_in(z, codes, pool, &Single).expect("one process reduces nothing")
    }

    /// [`Self::ema_update`] on one rank of the data-parallel world `c`, whose
    /// `z` and `codes` are its rows of the global batch: the counts and sums
    /// of the outputs assigned to each code are summed over the ranks before
    /// the EMA step, so that every rank takes the step one process takes on
    /// the whole batch. `pool` must be the same on every rank.
    pub fn ema_update_in(&mut self, z: &Tensor, codes: &Tensor, pool: &Tensor, c: &dyn Collective) -> anyhow::Result<()> {
        let _guard = tch::no_grad_guard();
        let j = self.size();
        let onehot = codes.one_hot(j).to_kind(z.kind());
        let mut count = onehot.sum_dim_intlist(0, false, z.kind());
        let mut sum = onehot.tr().matmul(z);
        c.all_reduce_sum(&mut count)?;
        c.all_reduce_sum(&mut sum)?;
        let _ = self.ema_count.g_mul_scalar_(self.decay).g_add_(&(count * (1.0 - self.decay)));
        let _ = self.ema_sum.g_mul_scalar_(self.decay).g_add_(&(sum * (1.0 - self.decay)));
        let n = self.ema_count.sum(Kind::Float);
        let smoothed = (&self.ema_count + 1e-7) / (&n + j as f64 * 1e-7) * &n;
        let _ = self.embeddings.copy_(&(&self.ema_sum / smoothed.unsqueeze(1)));
        let alive = self.ema_count.ge(1.0).unsqueeze(1);
        let restart = pool.narrow(0, 0, j);
        let _ = self.embeddings.copy_(&self.embeddings.where_self(&alive, &restart));
        Ok(())
    }

    /// First training batch: the codebook starts at encoder outputs, so no
    /// code begins far from the data.
    pub(super) fn initialise_from(&mut self, pool: &Tensor) {
        let _guard = tch::no_grad_guard();
        let j = self.size();
        let _ = self.embeddings.copy_(&pool.narrow(0, 0, j));
        let _ = self.ema_sum.copy_(&pool.narrow(0, 0, j));
        let _ = self.ema_count.fill_(1.0);
        let _ = self.initialised.fill_(1.0);
    }

    pub(super) fn is_initialised(&self) -> bool {
        self.initialised.double_value(&[0]) > 0.5
    }
}

/// The random draws of [`random_rows`] of `n` rows of `d` numbers into `m`:
/// the tiling noise (when n < m) and the permutation, in the order it takes
/// them. A data-parallel rank draws them for the global batch's rows before
/// its forward pass, at the point of torch's generator where one process
/// draws them (nothing in the forward pass draws), so that every rank makes
/// the pool one process would.
pub struct PoolDraws {
    noise: Option<Tensor>,
    perm: Tensor,
}

impl PoolDraws {
    pub fn draw(n: i64, d: i64, m: i64, device: tch::Device) -> Self {
        let rows = if n < m { (m + n - 1) / n * n } else { n };
        let noise = (n < m).then(|| Tensor::randn([rows, d], (Kind::Float, device)));
        Self { noise, perm: Tensor::randperm(rows, (Kind::Int64, device)) }
    }
}

/// `m` rows of `z` in random order, repeating rows (with a little noise,
/// VideoGPT's tiling) when `z` has fewer than `m`.
pub(super) fn random_rows(z: &Tensor, m: i64) -> Tensor {
    random_rows_with(z, m, &PoolDraws::draw(z.size()[0], z.size()[1], m, z.device()))
}

/// [`random_rows`] from its draws.
pub(super) fn random_rows_with(z: &Tensor, m: i64, draws: &PoolDraws) -> Tensor {
    let n = z.size()[0];
    let tiled = match &draws.noise {
        Some(noise) => {
            let reps = (m + n - 1) / n;
            let t = z.repeat([reps, 1]);
            &t + noise.to_kind(t.kind()) * (0.01 / (z.size()[1] as f64).sqrt())
        }
        None => z.shallow_clone(),
    };
    assert_eq!(draws.perm.size()[0], tiled.size()[0], "pool draws for another number of rows");
    tiled.index_select(0, &draws.perm).narrow(0, 0, m)
}
