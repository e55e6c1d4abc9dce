//! Layers shared by the models.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// Multi-head self-attention over `[N, L, C]`.
#[derive(Debug)]
pub struct SelfAttention {
    qkv: nn::Linear,
    out: nn::Linear,
    heads: i64,
}

impl SelfAttention {
    pub fn new(vs: nn::Path, dim: i64, heads: i64) -> Self {
        assert_eq!(dim % heads, 0, "attention width {dim} must be a multiple of its {heads} heads");
        Self {
            qkv: nn::linear(&vs / "qkv", dim, 3 * dim, Default::default()),
            out: nn::linear(&vs / "out", dim, dim, Default::default()),
            heads,
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        let (n, l, c) = x.size3().expect("[N, L, C]");
        let dh = c / self.heads;
        let qkv = self.qkv.forward(x).view([n, l, 3, self.heads, dh]).permute([2, 0, 3, 1, 4]);
        let (q, k, v) = (qkv.get(0), qkv.get(1), qkv.get(2));
        let att = (q.matmul(&k.transpose(-2, -1)) / (dh as f64).sqrt()).softmax(-1, Kind::Float);
        let y = att.matmul(&v).transpose(1, 2).contiguous().view([n, l, c]);
        self.out.forward(&y)
    }
}

/// Axial attention over a `[B, C, T, H, W]` grid (VideoGPT): self-attention
/// along t, along h and along w separately, the three results summed.
#[derive(Debug)]
pub struct AxialAttention {
    axes: Vec<SelfAttention>,
}

impl AxialAttention {
    pub fn new(vs: nn::Path, dim: i64, heads: i64) -> Self {
        Self { axes: ["t", "h", "w"].iter().map(|a| SelfAttention::new(&vs / *a, dim, heads)).collect() }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        let c = x.size5().expect("[B, C, T, H, W]").1;
        // channels last: [B, T, H, W, C]
        let xl = x.permute([0, 2, 3, 4, 1]);
        let along = |axis: i64, attn: &SelfAttention| {
            // move `axis` (1..=3 of [B, T, H, W, C]) next to C, fold the rest into the batch
            let perm: Vec<i64> = [0, 1, 2, 3].into_iter().filter(|&d| d != axis).chain([axis, 4]).collect();
            let moved = xl.permute(perm.as_slice());
            let sizes = moved.size();
            let y = attn.forward(&moved.reshape([-1, sizes[3], c])).view(sizes.as_slice());
            let mut inverse = [0i64; 5];
            for (i, &p) in perm.iter().enumerate() {
                inverse[p as usize] = i as i64;
            }
            y.permute(inverse)
        };
        let y = along(1, &self.axes[0]) + along(2, &self.axes[1]) + along(3, &self.axes[2]);
        y.permute([0, 4, 1, 2, 3])
    }
}
