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

/// [`linear`] whose weight and bias start at zero: a path added to a model
/// that changes nothing until training moves it.
pub fn zero_linear<'a>(vs: impl std::borrow::Borrow<nn::Path<'a>>, input: i64, output: i64) -> Linear {
    let zero = nn::LinearConfig { ws_init: nn::Init::Const(0.0), bs_init: Some(nn::Init::Const(0.0)), bias: true };
    Linear(nn::linear(vs, input, output, zero))
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Tensor {
        product(x, &self.0.ws, self.0.bs.as_ref())
    }
}

/// An attention's heads: `count` of width `dim` each. Their inner width
/// `count·dim` may differ from the model's (the official p_θ1: 1 head of 32
/// in a width of 256).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Heads {
    pub count: i64,
    pub dim: i64,
}

impl Heads {
    /// `count` heads splitting the model width `width` between them.
    pub fn splitting(width: i64, count: i64) -> Self {
        assert_eq!(width % count, 0, "attention width {width} must be a multiple of its {count} heads");
        Self { count, dim: width / count }
    }

    fn inner(self) -> i64 {
        self.count * self.dim
    }
}

/// Multi-head self-attention over `[N, L, C]`.
#[derive(Debug)]
pub struct SelfAttention {
    qkv: Linear,
    out: Linear,
    heads: Heads,
}

impl SelfAttention {
    pub fn new(vs: nn::Path, dim: i64, heads: i64) -> Self {
        Self::shaped(vs, dim, Heads::splitting(dim, heads))
    }

    pub fn shaped(vs: nn::Path, dim: i64, heads: Heads) -> Self {
        Self { qkv: linear(&vs / "qkv", dim, 3 * heads.inner()), out: linear(&vs / "out", heads.inner(), dim), heads }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.forward_masked(x, false)
    }

    /// With `causal`, position i attends to positions ≤ i only.
    pub fn forward_masked(&self, x: &Tensor, causal: bool) -> Tensor {
        let (n, l, _) = x.size3().expect("[N, L, C]");
        let qkv = self.qkv.forward(x).view([n, l, 3, self.heads.count, self.heads.dim]).permute([2, 0, 3, 1, 4]);
        self.out.forward(&attend(&qkv.get(0), &qkv.get(1), &qkv.get(2), causal))
    }

    /// [`Self::forward_masked`] at the last `rows` positions only: every
    /// position's keys and values, the queries of those rows alone.
    pub fn forward_last(&self, x: &Tensor, causal: bool, rows: i64) -> Tensor {
        let (n, l, _) = x.size3().expect("[N, L, C]");
        let Heads { count, dim: dh } = self.heads;
        let inner = self.heads.inner();
        let (ws, bs) = (&self.qkv.0.ws, self.qkv.0.bs.as_ref());
        let part = |t: &Tensor, from: i64, len: i64| product(t, &ws.narrow(0, from, len), bs.map(|b| b.narrow(0, from, len)).as_ref());
        let q = part(&x.narrow(1, l - rows, rows), 0, inner).view([n, rows, count, dh]).transpose(1, 2);
        let kv = part(x, inner, 2 * inner).view([n, l, 2, count, dh]).permute([2, 0, 3, 1, 4]);
        // Row i sits at position l - rows + i: causally it sees positions up to there.
        let mask = causal.then(|| {
            let col = Tensor::arange(l, (Kind::Int64, x.device())).view([1, l]);
            let row = Tensor::arange(rows, (Kind::Int64, x.device())).view([rows, 1]) + (l - rows);
            col.le_tensor(&row)
        });
        self.out.forward(&attend_where(&q, &kv.get(0), &kv.get(1), mask.as_ref(), false))
    }
}

/// Scaled dot-product attention of heads `[N, heads, Lq, dh]` over `[N, heads, Lk, dh]`,
/// returned with the heads merged: `[N, Lq, heads·dh]`.
pub fn attend(q: &Tensor, k: &Tensor, v: &Tensor, causal: bool) -> Tensor {
    attend_where(q, k, v, None, causal)
}

/// [`attend`], each query seeing only the keys where `mask` `[Lq, Lk]` is true.
fn attend_where(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>, causal: bool) -> Tensor {
    let (n, heads, lq, dh) = q.size4().expect("[N, heads, L, dh]");
    let y = in_product_precision(&[q, k, v], |t| Tensor::scaled_dot_product_attention(&t[0], &t[1], &t[2], mask, 0.0, causal, None, false));
    y.transpose(1, 2).contiguous().view([n, lq, heads * dh])
}

/// Multi-head attention of queries `[N, Lq, C]` over a context `[N, Lk, C]`.
#[derive(Debug)]
pub struct CrossAttention {
    q: Linear,
    kv: Linear,
    out: Linear,
    heads: Heads,
}

impl CrossAttention {
    pub fn new(vs: nn::Path, dim: i64, heads: Heads) -> Self {
        let inner = heads.inner();
        Self { q: linear(&vs / "q", dim, inner), kv: linear(&vs / "kv", dim, 2 * inner), out: linear(&vs / "out", inner, dim), heads }
    }

    pub fn forward(&self, x: &Tensor, context: &Tensor) -> Tensor {
        let (n, lq, _) = x.size3().expect("[N, Lq, C]");
        let lk = context.size()[1];
        let Heads { count, dim: dh } = self.heads;
        let q = self.q.forward(x).view([n, lq, count, dh]).transpose(1, 2);
        let kv = self.kv.forward(context).view([n, lk, 2, count, dh]).permute([2, 0, 3, 1, 4]);
        self.out.forward(&attend(&q, &kv.get(0), &kv.get(1), false))
    }

    /// [`Self::forward`] over the context `γ ⊙ normalized + β` (a layer
    /// norm's affine of `normalized` `[N, Lk, C]`), with the key and value
    /// projections folded into the queries instead of applied to the context:
    /// the scores are `(q·W_kᵢ ⊙ γ)·normalizedᵀ` (the key bias and β add
    /// a constant to each query's scores, which the softmax drops) and head
    /// i reads `W_vᵢ·(γ ⊙ p·normalized + β) + b_vᵢ` (p's rows sum to 1).
    /// It costs 2·heads·Lq·Lk·C products per sequence where [`Self::forward`]
    /// costs 2·Lk·C·inner for the context's keys and values and
    /// 2·heads·Lq·Lk·dh for the attention, so it pays when the queries are
    /// few beside the context (p_θ2's 4 heads of 18 queries over z's 256
    /// positions at width 128: 4.7 M against 9.6 M).
    fn forward_folded(&self, x: &Tensor, normalized: &Tensor, gamma: &Tensor, beta: &Tensor) -> Tensor {
        let (n, lq, _) = x.size3().expect("[N, Lq, C]");
        let c = normalized.size()[2];
        let Heads { count, dim: dh } = self.heads;
        let inner = self.heads.inner();
        let q = self.q.forward(x).view([n, lq, count, dh]).transpose(1, 2);
        let (ws, bs) = (&self.kv.0.ws, self.kv.0.bs.as_ref().expect("attention projections have biases"));
        let (w_k, w_v) = (ws.narrow(0, 0, inner).view([count, dh, c]), ws.narrow(0, inner, inner).view([count, dh, c]));
        let b_v = bs.narrow(0, inner, inner).view([1, count, 1, dh]);
        // Products in the thread's precision; the softmax and the affine in f32.
        let product = |a: &Tensor, b: &Tensor| in_product_precision(&[a, b], |t| t[0].matmul(&t[1]));
        // [N, heads, Lq, C] → [N, heads·Lq, C]: one product per sequence for every head's scores.
        let folded = (product(&q, &w_k) * (gamma * (dh as f64).powf(-0.5))).view([n, count * lq, c]);
        let p = product(&folded, &normalized.transpose(1, 2)).softmax(-1, Kind::Float);
        let read = product(&p, normalized).view([n, count, lq, c]) * gamma + beta;
        let y = product(&read, &w_v.transpose(1, 2)) + b_v;
        self.out.forward(&y.transpose(1, 2).contiguous().view([n, lq, inner]))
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

/// A block's feed-forward of hidden width `inner`: Linear → GELU → Linear
/// (`mlp`, GPT2's), or the official p_θ1's GEGLU: Linear to 2·inner, the
/// first half times GELU of the second, Linear back (Shazeer 2020).
#[derive(Debug)]
pub enum FeedForward {
    Gelu(Mlp),
    Geglu { a: Linear, b: Linear },
}

impl FeedForward {
    pub fn new(vs: &nn::Path, kind: vpdd_config::FeedForwardKind, dim: i64, inner: i64) -> Self {
        match kind {
            vpdd_config::FeedForwardKind::Gelu => FeedForward::Gelu(Mlp::new(vs / "mlp", dim, inner, dim, Activation::Gelu)),
            vpdd_config::FeedForwardKind::Geglu => {
                FeedForward::Geglu { a: linear(vs / "geglu" / "a", dim, 2 * inner), b: linear(vs / "geglu" / "b", inner, dim) }
            }
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        match self {
            FeedForward::Gelu(mlp) => mlp.forward(x),
            FeedForward::Geglu { a, b } => {
                let h = a.forward(x).chunk(2, -1);
                b.forward(&(&h[0] * h[1].gelu("none")))
            }
        }
    }
}

/// A pre-LayerNorm transformer block: x + attn(LN x), then x + ff(LN x).
#[derive(Debug)]
pub struct Block {
    ln1: nn::LayerNorm,
    attn: SelfAttention,
    ln2: nn::LayerNorm,
    ff: FeedForward,
}

impl Block {
    /// `heads` splitting `dim`, a GELU MLP of `inner`.
    pub fn new(vs: nn::Path, dim: i64, heads: i64, inner: i64) -> Self {
        Self::shaped(vs, dim, Heads::splitting(dim, heads), vpdd_config::FeedForwardKind::Gelu, inner)
    }

    pub fn shaped(vs: nn::Path, dim: i64, heads: Heads, ff: vpdd_config::FeedForwardKind, inner: i64) -> Self {
        Self {
            ln1: nn::layer_norm(&vs / "ln1", vec![dim], Default::default()),
            attn: SelfAttention::shaped(&vs / "attn", dim, heads),
            ln2: nn::layer_norm(&vs / "ln2", vec![dim], Default::default()),
            ff: FeedForward::new(&vs, ff, dim, inner),
        }
    }

    pub fn forward(&self, x: &Tensor, causal: bool) -> Tensor {
        let x = x + self.attn.forward_masked(&self.ln1.forward(x), causal);
        &x + self.ff.forward(&self.ln2.forward(&x))
    }

    /// [`Self::forward`]'s output at the last `rows` positions alone, for a
    /// last block whose other outputs nothing reads (p_θ2's z positions).
    pub fn forward_last(&self, x: &Tensor, causal: bool, rows: i64) -> Tensor {
        let l = x.size()[1];
        let x = x.narrow(1, l - rows, rows) + self.attn.forward_last(&self.ln1.forward(x), causal, rows);
        &x + self.ff.forward(&self.ln2.forward(&x))
    }
}

/// A pre-LayerNorm cross-attention block: queries attend to a context
/// (both LayerNormed), with a residual, then a feed-forward with a residual;
/// or, built by [`CrossBlock::attention_only`], the attention's output alone
/// (the official p_θ1's read-out).
#[derive(Debug)]
pub struct CrossBlock {
    ln_q: nn::LayerNorm,
    ln_kv: nn::LayerNorm,
    attn: CrossAttention,
    ff: Option<(nn::LayerNorm, FeedForward)>,
}

impl CrossBlock {
    pub fn new(vs: nn::Path, dim: i64, heads: Heads, ff: vpdd_config::FeedForwardKind, inner: i64) -> Self {
        let mut block = Self::attention_only(&vs, dim, heads);
        block.ff = Some((nn::layer_norm(&vs / "ln2", vec![dim], Default::default()), FeedForward::new(&vs, ff, dim, inner)));
        block
    }

    pub fn attention_only(vs: &nn::Path, dim: i64, heads: Heads) -> Self {
        Self {
            ln_q: nn::layer_norm(vs / "ln_q", vec![dim], Default::default()),
            ln_kv: nn::layer_norm(vs / "ln_kv", vec![dim], Default::default()),
            attn: CrossAttention::new(vs / "attn", dim, heads),
            ff: None,
        }
    }

    /// The context's layer norm before its affine (ε as the blocks' own
    /// norms, `nn::LayerNormConfig`'s default): what every attention-only
    /// block reading the same context through [`Self::read_normalized`] shares.
    pub fn normalized(context: &Tensor) -> Tensor {
        let width = *context.size().last().expect("a context of at least one dimension");
        context.layer_norm([width], None::<&Tensor>, None::<&Tensor>, 1e-5, false)
    }

    /// An attention-only block's [`Self::forward`] given its context as
    /// [`Self::normalized`] gives it: the context's keys and values are
    /// never formed ([`CrossAttention::forward_folded`]), for queries few
    /// beside the context.
    pub fn read_normalized(&self, x: &Tensor, normalized: &Tensor) -> Tensor {
        assert!(self.ff.is_none(), "read_normalized is an attention-only block's");
        let affine = |t: &Option<Tensor>| t.as_ref().expect("the context's layer norm has an affine").shallow_clone();
        self.attn.forward_folded(&self.ln_q.forward(x), normalized, &affine(&self.ln_kv.ws), &affine(&self.ln_kv.bs))
    }

    pub fn forward(&self, x: &Tensor, context: &Tensor) -> Tensor {
        let y = self.attn.forward(&self.ln_q.forward(x), &self.ln_kv.forward(context));
        match &self.ff {
            Some((ln, ff)) => {
                let x = x + y;
                &x + ff.forward(&ln.forward(&x))
            }
            None => y,
        }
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

/// Octaves of [`grid_coordinate_features`]: periods of 2, 1, 1/2 and 1/4
/// of the grid's span, the finest about 4 cells of a 16-cell axis.
pub const COORDINATE_OCTAVES: i64 = 4;

/// `[t·h·w, 3·(1 + 2·COORDINATE_OCTAVES)]`: for each cell of a `[t, h, w]`
/// grid in row-major order, its coordinate on each axis scaled to [-1, 1]
/// (0 on an axis of one cell) and sin/cos of (π/2)·2^o times it, o <
/// octaves (NeRF's positional encoding). Nearby cells get nearby features,
/// which a table of learned position vectors does not give. The coarsest
/// period is twice the span: at π·x the two ends of an axis would share
/// every sinusoid, and the ends are where the policy needs them apart.
pub fn grid_coordinate_features(grid: [i64; 3], device: tch::Device) -> Tensor {
    let axis = |n: i64| {
        if n == 1 {
            Tensor::zeros([1], (Kind::Float, device))
        } else {
            Tensor::linspace(-1.0, 1.0, n, (Kind::Float, device))
        }
    };
    let [t, h, w] = grid;
    let (at, ah, aw) = (axis(t).view([t, 1, 1]), axis(h).view([1, h, 1]), axis(w).view([1, 1, w]));
    let coords =
        Tensor::stack(&[at.expand([t, h, w], false), ah.expand([t, h, w], false), aw.expand([t, h, w], false)], -1).view([t * h * w, 3]);
    let mut parts = vec![coords.shallow_clone()];
    for o in 0..COORDINATE_OCTAVES {
        let arg = &coords * (std::f64::consts::FRAC_PI_2 * 2f64.powi(o as i32));
        parts.push(arg.sin());
        parts.push(arg.cos());
    }
    Tensor::cat(&parts, -1)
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

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn row(t: &Tensor, i: i64) -> Vec<f32> {
        Vec::<f32>::try_from(t.get(i)).unwrap()
    }

    fn var(vs: &nn::VarStore, name: &str) -> Tensor {
        vs.variables().remove(name).unwrap_or_else(|| panic!("no variable {name}"))
    }

    /// GEGLU against its formula: (x·A + a) split in halves h₁, h₂, then
    /// (h₁ ⊙ GELU(h₂))·B + b, GELU exact (erf).
    #[test]
    fn geglu_feed_forward_is_the_formula() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let ff = FeedForward::new(&vs.root(), vpdd_config::FeedForwardKind::Geglu, 6, 10);
        let x = Tensor::randn([3, 6], (Kind::Float, Device::Cpu));
        let (wa, ba) = (var(&vs, "geglu.a.weight"), var(&vs, "geglu.a.bias"));
        let (wb, bb) = (var(&vs, "geglu.b.weight"), var(&vs, "geglu.b.bias"));
        assert_eq!((wa.size(), wb.size()), (vec![20, 6], vec![6, 10]));
        let h = x.matmul(&wa.tr()) + ba;
        let (h1, h2) = (h.narrow(1, 0, 10), h.narrow(1, 10, 10));
        let erf_gelu = &h2 * 0.5 * ((&h2 / 2f64.sqrt()).erf() + 1.0);
        let expected = (h1 * erf_gelu).matmul(&wb.tr()) + bb;
        assert!(ff.forward(&x).allclose(&expected, 1e-5, 1e-6, false));
    }

    /// A last block computed at its last rows alone gives the full block's
    /// output there, causal or not, at any row count.
    #[test]
    fn a_block_at_its_last_rows_is_the_full_block_there() {
        tch::manual_seed(2);
        let vs = nn::VarStore::new(Device::Cpu);
        let block = Block::new(vs.root(), 16, 4, 32);
        let x = Tensor::randn([3, 11, 16], (Kind::Float, Device::Cpu));
        for causal in [true, false] {
            let full = block.forward(&x, causal);
            for rows in [1, 4, 11] {
                let last = block.forward_last(&x, causal, rows);
                let want = full.narrow(1, 11 - rows, rows);
                let diff = f64::try_from((&last - &want).abs().max()).unwrap();
                assert!(diff < 1e-5, "causal {causal}, {rows} rows: {diff}");
            }
        }
        // Causality matters at the rows: their outputs differ with and without it.
        let (c, nc) = (block.forward_last(&x, true, 4), block.forward_last(&x, false, 4));
        assert!(f64::try_from((c - nc).abs().max()).unwrap() > 1e-3);
    }

    /// Attention whose heads are narrower than the model (1 head of 4 in a
    /// width of 8, the official shape) against a dense computation:
    /// softmax(q·kᵀ/√4)·v, then the output projection back to 8.
    #[test]
    fn narrow_head_attention_is_the_dense_formula() {
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let attn = CrossAttention::new(vs.root() / "x", 8, Heads { count: 1, dim: 4 });
        let (x, ctx) = (Tensor::randn([2, 3, 8], (Kind::Float, Device::Cpu)), Tensor::randn([2, 5, 8], (Kind::Float, Device::Cpu)));
        let lin = |t: &Tensor, n: &str| t.matmul(&var(&vs, &format!("x.{n}.weight")).tr()) + var(&vs, &format!("x.{n}.bias"));
        let q = lin(&x, "q");
        let kv = lin(&ctx, "kv");
        let (k, v) = (kv.narrow(2, 0, 4), kv.narrow(2, 4, 4));
        let p = (q.matmul(&k.transpose(1, 2)) / 2.0).softmax(-1, Kind::Float);
        let expected = lin(&p.matmul(&v), "out");
        assert!(attn.forward(&x, &ctx).allclose(&expected, 1e-5, 1e-6, false));
    }

    /// Each query of a cross-attention read-out depends on its own row only,
    /// so reading out the future positions alone gives the rows that the
    /// official code's read-out over every position gives there.
    #[test]
    fn an_attention_only_read_out_of_some_rows_equals_those_rows_of_all() {
        tch::manual_seed(2);
        let vs = nn::VarStore::new(Device::Cpu);
        let read_out = CrossBlock::attention_only(&vs.root(), 8, Heads { count: 1, dim: 4 });
        let (x, latents) = (Tensor::randn([2, 6, 8], (Kind::Float, Device::Cpu)), Tensor::randn([2, 4, 8], (Kind::Float, Device::Cpu)));
        let all = read_out.forward(&x, &latents);
        let some = read_out.forward(&x.narrow(1, 3, 3), &latents);
        assert!(some.allclose(&all.narrow(1, 3, 3), 1e-5, 1e-6, false));
        // and no residual: the output is not the input plus something small
        assert!(!all.allclose(&x, 0.5, 0.5, false));
    }

    /// An attention-only block reading a normalised context with the keys and
    /// values folded into the queries gives [`CrossBlock::forward`]'s output
    /// and gradients (the dense computation: the context's layer norm with
    /// its affine, its keys and values), with the layer norm's affine and
    /// every bias random so that none of the folds holds by accident.
    #[test]
    fn a_folded_read_of_a_normalised_context_is_the_cross_block() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let block = CrossBlock::attention_only(&(vs.root() / "c"), 16, Heads { count: 4, dim: 4 });
        tch::no_grad(|| {
            for (_, v) in vs.variables() {
                let _ = v.shallow_clone().copy_(&(Tensor::randn_like(&v) * 0.5 + 0.3));
            }
        });
        let x = Tensor::randn([3, 5, 16], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let ctx = (Tensor::randn([3, 9, 16], (Kind::Float, Device::Cpu)) * 2.0 + 1.0).set_requires_grad(true);
        let weights = Tensor::randn([3, 5, 16], (Kind::Float, Device::Cpu));
        let grads = |y: Tensor| {
            let mut inputs: Vec<Tensor> = vec![x.shallow_clone(), ctx.shallow_clone()];
            inputs.extend(vs.trainable_variables());
            let g = Tensor::run_backward(&[(&y * &weights).sum(Kind::Float)], &inputs, false, false);
            (y.detach(), g)
        };
        let (want, want_g) = grads(block.forward(&x, &ctx));
        let (got, got_g) = grads(block.read_normalized(&x, &CrossBlock::normalized(&ctx)));
        let close = |a: &Tensor, b: &Tensor| f64::try_from((a - b).abs().max()).unwrap() / (1.0 + f64::try_from(b.abs().max()).unwrap());
        assert!(close(&got, &want) < 1e-5, "outputs differ by {}", close(&got, &want));
        assert_eq!(got_g.len(), 2 + 10, "x, the context and the block's 10 variables (two layer norms, three projections)");
        for (i, (g, w)) in got_g.iter().zip(&want_g).enumerate() {
            assert!(close(g, w) < 1e-4, "gradient {i} differs by {}", close(g, w));
        }
    }

    /// Each cell's features are its coordinates and their sinusoids, by the
    /// formula; an axis of one cell is 0; cells are in row-major order.
    #[test]
    fn grid_coordinates_follow_the_formula_in_row_major_order() {
        let f = grid_coordinate_features([1, 3, 5], Device::Cpu);
        assert_eq!(f.size(), [15, 3 * (1 + 2 * COORDINATE_OCTAVES)]);
        for (cell, (r, c)) in [(0, (0, 0)), (7, (1, 2)), (14, (2, 4))] {
            let coords = [0.0f64, -1.0 + r as f64, -1.0 + c as f64 * 0.5];
            let mut expected: Vec<f64> = coords.to_vec();
            for o in 0..COORDINATE_OCTAVES {
                let s = std::f64::consts::FRAC_PI_2 * 2f64.powi(o as i32);
                expected.extend(coords.iter().map(|x| (s * x).sin()));
                expected.extend(coords.iter().map(|x| (s * x).cos()));
            }
            for (got, want) in row(&f, cell).iter().zip(&expected) {
                assert!((*got as f64 - want).abs() < 1e-5, "cell {cell}: {got} against {want}");
            }
        }
    }

    /// What the features are for: on 8 × 8 to 32 × 32 grids every cell's
    /// nearest other cell in feature space is one of its four neighbours, so
    /// a place seldom seen in training still gets an input near ones that
    /// were. (At π·x instead of (π/2)·x the two ends of an axis coincide in
    /// every sinusoid and cell (0, 0) is nearest to (0, 15): the test fails.)
    #[test]
    fn grid_coordinates_put_each_cell_nearest_to_a_neighbour() {
        for n in [8, 16, 32] {
            let f = grid_coordinate_features([1, n, n], Device::Cpu);
            let d = (f.unsqueeze(1) - f.unsqueeze(0)).square().sum_dim_intlist([-1].as_slice(), false, Kind::Float);
            let d = d + Tensor::eye(n * n, (Kind::Float, Device::Cpu)) * 1e9;
            let nearest = Vec::<i64>::try_from(d.argmin(1, false)).unwrap();
            for (cell, near) in nearest.into_iter().enumerate() {
                let (r, c, nr, nc) = (cell as i64 / n, cell as i64 % n, near / n, near % n);
                assert_eq!((r - nr).abs() + (c - nc).abs(), 1, "{n}×{n}: cell ({r}, {c}) is nearest to ({nr}, {nc})");
            }
        }
    }
}
