//! Layers shared by the models.

use crate::precision::{in_product_precision, linear as product};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// A linear layer whose product runs in the thread's precision
/// ([`crate::precision`]); its variables are `weight` and `bias` like
/// `nn::linear`'s, so checkpoints are the same.
#[derive(Debug)]
pub struct Linear(nn::Linear);

/// `nn::linear` with default initialisation, in the thread's precision.
pub fn linear<'a>(vs: impl std::borrow::Borrow<nn::Path<'a>>, input: i64, output: i64) -> Linear {
    Linear(nn::linear(vs, input, output, Default::default()))
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Tensor {
        product(x, &self.0.ws, self.0.bs.as_ref())
    }
}

/// Multi-head self-attention over `[N, L, C]`.
#[derive(Debug)]
pub struct SelfAttention {
    qkv: Linear,
    out: Linear,
    heads: i64,
}

impl SelfAttention {
    pub fn new(vs: nn::Path, dim: i64, heads: i64) -> Self {
        assert_eq!(dim % heads, 0, "attention width {dim} must be a multiple of its {heads} heads");
        Self { qkv: linear(&vs / "qkv", dim, 3 * dim), out: linear(&vs / "out", dim, dim), heads }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.forward_masked(x, false)
    }

    /// With `causal`, position i attends to positions ≤ i only.
    pub fn forward_masked(&self, x: &Tensor, causal: bool) -> Tensor {
        let (n, l, c) = x.size3().expect("[N, L, C]");
        let qkv = self.qkv.forward(x).view([n, l, 3, self.heads, c / self.heads]).permute([2, 0, 3, 1, 4]);
        self.out.forward(&attend(&qkv.get(0), &qkv.get(1), &qkv.get(2), causal))
    }
}

/// Scaled dot-product attention of heads `[N, heads, Lq, dh]` over `[N, heads, Lk, dh]`,
/// returned with the heads merged: `[N, Lq, heads·dh]`.
pub fn attend(q: &Tensor, k: &Tensor, v: &Tensor, causal: bool) -> Tensor {
    let (n, heads, lq, dh) = q.size4().expect("[N, heads, L, dh]");
    let y = in_product_precision(&[q, k, v], |t| {
        Tensor::scaled_dot_product_attention(&t[0], &t[1], &t[2], None::<&Tensor>, 0.0, causal, None, false)
    });
    y.transpose(1, 2).contiguous().view([n, lq, heads * dh])
}

/// Multi-head attention of queries `[N, Lq, C]` over a context `[N, Lk, C]`.
#[derive(Debug)]
pub struct CrossAttention {
    q: Linear,
    kv: Linear,
    out: Linear,
    heads: i64,
}

impl CrossAttention {
    pub fn new(vs: nn::Path, dim: i64, heads: i64) -> Self {
        assert_eq!(dim % heads, 0, "attention width {dim} must be a multiple of its {heads} heads");
        Self { q: linear(&vs / "q", dim, dim), kv: linear(&vs / "kv", dim, 2 * dim), out: linear(&vs / "out", dim, dim), heads }
    }

    pub fn forward(&self, x: &Tensor, context: &Tensor) -> Tensor {
        let (n, lq, c) = x.size3().expect("[N, Lq, C]");
        let lk = context.size()[1];
        let dh = c / self.heads;
        let q = self.q.forward(x).view([n, lq, self.heads, dh]).transpose(1, 2);
        let kv = self.kv.forward(context).view([n, lk, 2, self.heads, dh]).permute([2, 0, 3, 1, 4]);
        self.out.forward(&attend(&q, &kv.get(0), &kv.get(1), false))
    }
}

/// Linear → activation → Linear.
#[derive(Debug)]
pub struct Mlp {
    a: Linear,
    b: Linear,
    act: Activation,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Gelu,
    Mish,
}

impl Activation {
    pub fn apply(self, x: &Tensor) -> Tensor {
        match self {
            Activation::Gelu => x.gelu("tanh"),
            Activation::Mish => x.mish(),
        }
    }
}

impl Mlp {
    pub fn new(vs: nn::Path, input: i64, hidden: i64, output: i64, act: Activation) -> Self {
        Self { a: linear(&vs / "a", input, hidden), b: linear(&vs / "b", hidden, output), act }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.b.forward(&self.act.apply(&self.a.forward(x)))
    }
}

/// A pre-LayerNorm transformer block: x + attn(LN x), then x + mlp(LN x).
#[derive(Debug)]
pub struct Block {
    ln1: nn::LayerNorm,
    attn: SelfAttention,
    ln2: nn::LayerNorm,
    mlp: Mlp,
}

impl Block {
    pub fn new(vs: nn::Path, dim: i64, heads: i64, inner: i64) -> Self {
        Self {
            ln1: nn::layer_norm(&vs / "ln1", vec![dim], Default::default()),
            attn: SelfAttention::new(&vs / "attn", dim, heads),
            ln2: nn::layer_norm(&vs / "ln2", vec![dim], Default::default()),
            mlp: Mlp::new(&vs / "mlp", dim, inner, dim, Activation::Gelu),
        }
    }

    pub fn forward(&self, x: &Tensor, causal: bool) -> Tensor {
        let x = x + self.attn.forward_masked(&self.ln1.forward(x), causal);
        &x + self.mlp.forward(&self.ln2.forward(&x))
    }
}

/// A pre-LayerNorm cross-attention block: queries attend to a context, then an MLP.
#[derive(Debug)]
pub struct CrossBlock {
    ln_q: nn::LayerNorm,
    ln_kv: nn::LayerNorm,
    attn: CrossAttention,
    ln2: nn::LayerNorm,
    mlp: Mlp,
}

impl CrossBlock {
    pub fn new(vs: nn::Path, dim: i64, heads: i64, inner: i64) -> Self {
        Self {
            ln_q: nn::layer_norm(&vs / "ln_q", vec![dim], Default::default()),
            ln_kv: nn::layer_norm(&vs / "ln_kv", vec![dim], Default::default()),
            attn: CrossAttention::new(&vs / "attn", dim, heads),
            ln2: nn::layer_norm(&vs / "ln2", vec![dim], Default::default()),
            mlp: Mlp::new(&vs / "mlp", dim, inner, dim, Activation::Gelu),
        }
    }

    pub fn forward(&self, x: &Tensor, context: &Tensor) -> Tensor {
        let x = x + self.attn.forward(&self.ln_q.forward(x), &self.ln_kv.forward(context));
        &x + self.mlp.forward(&self.ln2.forward(&x))
    }
}

/// The diffusion step k `[B]` as sinusoids (DDPM's), then a 2-layer Mish MLP.
#[derive(Debug)]
pub struct TimeEmbedding {
    mlp: Mlp,
    dim: i64,
}

impl TimeEmbedding {
    pub fn new(vs: nn::Path, dim: i64) -> Self {
        Self { mlp: Mlp::new(vs, dim, 4 * dim, dim, Activation::Mish), dim }
    }

    pub fn forward(&self, k: &Tensor) -> Tensor {
        self.mlp.forward(&sinusoidal(k, self.dim))
    }
}

/// `[B, dim]`: sin/cos of k at geometrically spaced frequencies 1 … 1/10000.
pub fn sinusoidal(k: &Tensor, dim: i64) -> Tensor {
    let half = dim / 2;
    let freqs = (Tensor::arange(half, (Kind::Float, k.device())) * (-(10000f64.ln()) / (half - 1).max(1) as f64)).exp();
    let args = k.to_kind(Kind::Float).unsqueeze(-1) * freqs.unsqueeze(0);
    Tensor::cat(&[args.sin(), args.cos()], -1)
}

/// The instruction's sentence embedding: LayerNorm → Linear → Mish → Linear.
#[derive(Debug)]
pub struct LanguageEmbedding {
    ln: nn::LayerNorm,
    mlp: Mlp,
}

impl LanguageEmbedding {
    pub fn new(vs: nn::Path, input: i64, dim: i64) -> Self {
        Self {
            ln: nn::layer_norm(&vs / "ln", vec![input], Default::default()),
            mlp: Mlp::new(&vs / "mlp", input, dim, dim, Activation::Mish),
        }
    }

    pub fn forward(&self, l: &Tensor) -> Tensor {
        self.mlp.forward(&self.ln.forward(l))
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
