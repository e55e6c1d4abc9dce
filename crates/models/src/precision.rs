//! Mixed precision: matrix products (linear layers, attention, convolutions)
//! in bfloat16, everything else (weights, optimizer, norms, softmax inside
//! attention's f32 accumulation, losses) in f32. On CPUs with AMX units bf16
//! products run several times faster than f32 ones; on CPUs without bf16
//! units they are emulated and far slower ([`cpu_has_bf16_units`] warns).
//!
//! tch's `autocast` only acts on CUDA, so the layers cast their operands
//! themselves: the weights stay f32 (what the optimizer updates and the
//! checkpoint holds), the cast copies are made per call and autograd flows
//! back through them. The precision is set for the current thread by a guard,
//! like `no_grad_guard`: a training loop or a policy holds one while it works.

use std::cell::Cell;
use tch::{Kind, Tensor};
use vpdd_config::Precision;

thread_local! {
    static PRODUCTS: Cell<Precision> = const { Cell::new(Precision::F32) };
}

/// Restores the previous precision when dropped.
#[must_use = "the precision holds only while the guard lives"]
pub struct PrecisionGuard {
    before: Precision,
}

impl Drop for PrecisionGuard {
    fn drop(&mut self) {
        PRODUCTS.with(|p| p.set(self.before));
    }
}

/// Runs this thread's matrix products in `precision` until the guard drops.
pub fn products_in(precision: Precision) -> PrecisionGuard {
    if precision == Precision::Bf16 {
        // Once per process: the policy takes a guard at every decision.
        static CHECKED: std::sync::Once = std::sync::Once::new();
        CHECKED.call_once(|| {
            if cpu_has_bf16_units(&std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default()) == Some(false) {
                eprintln!(
                    "warning: precision = \"bf16\", but this CPU has neither AMX nor AVX512-BF16: its bf16 products are \
                     emulated, 10-30x slower than f32 (BENCHMARKS.md); use precision = \"f32\" here"
                )
            }
        });
    }
    PrecisionGuard { before: PRODUCTS.with(|p| p.replace(precision)) }
}

/// Whether the CPU described by `cpuinfo` (Linux's /proc/cpuinfo) does bf16
/// products in hardware (the `amx_bf16` or `avx512_bf16` flag); `None` when
/// the text lists no flags (another OS, or no such file).
pub fn cpu_has_bf16_units(cpuinfo: &str) -> Option<bool> {
    let flags = cpuinfo.lines().find(|l| l.starts_with("flags"))?;
    Some(flags.split_whitespace().any(|f| f == "amx_bf16" || f == "avx512_bf16"))
}

/// The precision this thread's matrix products run in.
pub fn products() -> Precision {
    PRODUCTS.with(Cell::get)
}

/// The kind operands of a product are cast to, `None` for f32 (no cast).
fn product_kind() -> Option<Kind> {
    match products() {
        Precision::F32 => None,
        Precision::Bf16 => Some(Kind::BFloat16),
    }
}

/// `f` of the operands cast to the product precision, its result back in f32.
pub fn in_product_precision(operands: &[&Tensor], f: impl FnOnce(&[Tensor]) -> Tensor) -> Tensor {
    match product_kind() {
        None => f(&operands.iter().map(|t| t.shallow_clone()).collect::<Vec<_>>()),
        Some(kind) => f(&operands.iter().map(|t| t.to_kind(kind)).collect::<Vec<_>>()).to_kind(Kind::Float),
    }
}

/// `x · wᵀ + b` in the product precision.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Tensor {
    match b {
        Some(b) => in_product_precision(&[x, w, b], |t| t[0].linear(&t[1], Some(&t[2]))),
        None => in_product_precision(&[x, w], |t| t[0].linear::<Tensor>(&t[1], None)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn bf16_units_are_read_from_the_cpu_flags() {
        assert_eq!(cpu_has_bf16_units("processor : 0\nflags\t\t: fpu sse avx2 amx_bf16 amx_tile\n"), Some(true));
        assert_eq!(cpu_has_bf16_units("flags\t: fpu avx512f avx512_bf16\n"), Some(true));
        // AMD EPYC of a session whose bf16 products measured 10x slower than f32
        assert_eq!(cpu_has_bf16_units("model name : AMD EPYC\nflags : fpu sse avx2 fma\n"), Some(false));
        assert_eq!(cpu_has_bf16_units(""), None);
    }

    #[test]
    fn a_guard_sets_the_precision_for_its_lifetime_and_products_stay_close() {
        tch::manual_seed(0);
        let x = Tensor::randn([64, 96], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let w = Tensor::randn([32, 96], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let exact = x.matmul(&w.tr());
        assert_eq!(products(), Precision::F32);
        let f32_result = linear(&x, &w, None);
        assert!(f32_result.equal(&exact), "f32 is the plain product");
        let y = {
            let _bf16 = products_in(Precision::Bf16);
            assert_eq!(products(), Precision::Bf16);
            linear(&x, &w, None)
        };
        assert_eq!(products(), Precision::F32, "dropping the guard restores f32");
        assert_eq!(y.kind(), Kind::Float, "results come back in f32");
        // bf16 keeps 8 bits of mantissa: each operand is off by ≤ 2⁻⁹
        // relative, a 96-term sum of products by about that times its norm.
        let err = (&y - &exact).abs().max().double_value(&[]);
        let scale = exact.abs().max().double_value(&[]);
        assert!(err > 0.0 && err < 0.02 * scale, "bf16 error {err} against a scale of {scale}");
        // Gradients reach the f32 operands through the casts.
        y.sum(Kind::Float).backward();
        assert_eq!(w.grad().kind(), Kind::Float);
        assert!(w.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0);
    }
}
