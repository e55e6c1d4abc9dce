//! The optimiser's elementwise passes (the gradient norm, clipping, EMA, and
//! Adam's update in [`crate::adam`]) as one loop over each tensor's memory
//! when the tensor is a contiguous CPU f32 or f64 one. Written with ATen, a
//! pass is up to a dozen calls and temporaries per tensor, and `tiny`'s p_θ2
//! holds 102 tensors, most of them a few hundred values. On the real
//! fine-tuning loop, five interleaved 200-step runs took 0.94 of the time at
//! the same values, a gain within the VM's spread in two of the five
//! (BENCHMARKS.md, N3). Any other tensor (on a GPU, bf16, a strided view)
//! takes the same formula through ATen.

use tch::{Device, Kind, Tensor};

/// The element types the loops run on.
pub(crate) trait Elem:
    Copy + std::ops::Add<Output = Self> + std::ops::Sub<Output = Self> + std::ops::Mul<Output = Self> + std::ops::Div<Output = Self>
{
    const KIND: Kind;
    /// `x` rounded to this type, as ATen rounds a scalar operand.
    fn of(x: f64) -> Self;
    fn wide(self) -> f64;
    fn sqrt(self) -> Self;
}

impl Elem for f32 {
    const KIND: Kind = Kind::Float;
    fn of(x: f64) -> Self {
        x as f32
    }
    fn wide(self) -> f64 {
        self as f64
    }
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
}

impl Elem for f64 {
    const KIND: Kind = Kind::Double;
    fn of(x: f64) -> Self {
        x
    }
    fn wide(self) -> f64 {
        self
    }
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
}

/// The values of `t` as a slice, when it is a contiguous CPU tensor of `T`.
///
/// # Safety
/// While the slice lives, nothing else may read or write `t`'s memory, and no
/// other slice of the same memory may exist (the callers pass tensors of
/// distinct storage: a parameter, its gradient, its moments, its EMA).
unsafe fn values<T: Elem>(t: &Tensor) -> Option<&mut [T]> {
    if !t.defined() || t.device() != Device::Cpu || t.kind() != T::KIND || !t.is_contiguous() {
        return None;
    }
    let n = t.numel();
    if n == 0 {
        return Some(&mut []);
    }
    Some(std::slice::from_raw_parts_mut(t.data_ptr() as *mut T, n))
}

/// Runs `pass` on the values of `tensors` when all of them are contiguous CPU
/// tensors of one kind (f32 or f64) and of one length; false otherwise (the
/// caller then takes ATen's path).
pub(crate) fn on_values<const N: usize>(tensors: [&Tensor; N], pass: impl Pass<N>) -> bool {
    fn run<T: Elem, const N: usize>(tensors: [&Tensor; N], pass: impl Pass<N>) -> bool {
        let n = tensors[0].numel();
        let mut slices = Vec::with_capacity(N);
        for t in tensors {
            // SAFETY: the memory of each tensor is read and written only here
            // (the callers hold no view of it), and `overlap` refused two views of one memory.
            match unsafe { values::<T>(t) } {
                Some(s) if s.len() == n => slices.push(s),
                _ => return false,
            }
        }
        let slices: [&mut [T]; N] = slices.try_into().unwrap_or_else(|_| unreachable!("N slices"));
        pass.run(slices);
        true
    }
    if overlap(&tensors) {
        return false;
    }
    match tensors[0].kind() {
        Kind::Float => run::<f32, N>(tensors, pass),
        Kind::Double => run::<f64, N>(tensors, pass),
        _ => false,
    }
}

/// Whether two of `tensors` share memory (a mistake of the caller's, such as
/// an EMA that is its parameter), which the loops' slices must not.
fn overlap(tensors: &[&Tensor]) -> bool {
    let span = |t: &Tensor| {
        let start = t.data_ptr() as usize;
        (start, start + t.numel() * t.kind().elt_size_in_bytes())
    };
    let spans: Vec<(usize, usize)> = tensors.iter().filter(|t| t.defined() && t.numel() > 0).map(|t| span(t)).collect();
    spans.iter().enumerate().any(|(i, a)| spans[..i].iter().any(|b| a.0 < b.1 && b.0 < a.1))
}

/// An elementwise loop over `N` slices of one type.
pub(crate) trait Pass<const N: usize> {
    fn run<T: Elem>(self, slices: [&mut [T]; N]);
}

/// Σ g² over `g`, accumulated in f64.
pub fn sum_of_squares(g: &Tensor) -> f64 {
    struct SumOfSquares<'a>(&'a mut f64);
    impl Pass<1> for SumOfSquares<'_> {
        fn run<T: Elem>(self, [g]: [&mut [T]; 1]) {
            *self.0 = g.iter().map(|&x| (x * x).wide()).sum();
        }
    }
    let mut total = 0.0;
    if !on_values([g], SumOfSquares(&mut total)) {
        total = g.pow_tensor_scalar(2).sum(Kind::Double).double_value(&[]);
    }
    total
}

/// `g ← s·g` in place.
pub fn scale_(g: &Tensor, s: f64) {
    struct Scale(f64);
    impl Pass<1> for Scale {
        fn run<T: Elem>(self, [g]: [&mut [T]; 1]) {
            let s = T::of(self.0);
            g.iter_mut().for_each(|x| *x = *x * s);
        }
    }
    if !on_values([g], Scale(s)) {
        tch::no_grad(|| {
            let _ = g.shallow_clone().g_mul_scalar_(s);
        });
    }
}

/// The exponential moving average `e ← d·e + (1 − d)·p` in place.
pub fn ema_(e: &Tensor, p: &Tensor, d: f64) {
    struct Ema(f64);
    impl Pass<2> for Ema {
        fn run<T: Elem>(self, [e, p]: [&mut [T]; 2]) {
            let (d, rest) = (T::of(self.0), T::of(1.0 - self.0));
            for (e, &p) in e.iter_mut().zip(p.iter()) {
                *e = *e * d + p * rest;
            }
        }
    }
    if !on_values([e, p], Ema(d)) {
        tch::no_grad(|| {
            let _ = e.shallow_clone().g_mul_scalar_(d).g_add_(&(p * (1.0 - d)));
        });
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The values of the 1-d `t` in a strided (non-contiguous) view of new
    /// memory, which takes ATen's path.
    pub(crate) fn strided_copy(t: &Tensor) -> Tensor {
        let n = t.numel() as i64;
        let mut view = Tensor::zeros([n, 2], (t.kind(), Device::Cpu)).select(1, 0);
        view.copy_(t);
        assert!(!view.is_contiguous() || n <= 1);
        view
    }

    /// A random tensor of `n` values of `kind`, and the same values in a
    /// strided view.
    fn pair(n: i64, kind: Kind) -> (Tensor, Tensor) {
        let t = Tensor::randn([n], (kind, Device::Cpu));
        let view = strided_copy(&t);
        (t, view)
    }

    /// The largest difference of `a` from `b`, relative to `b`'s largest value.
    pub(crate) fn max_relative(a: &Tensor, b: &Tensor) -> f64 {
        let d = (a - b).abs().max().double_value(&[]);
        d / b.abs().max().double_value(&[]).max(1e-30)
    }

    /// Each pass on contiguous memory equals ATen's formula on the same
    /// values (a strided view of them) to rounding, at sizes that leave a
    /// remainder after any vector width, f32 and f64.
    #[test]
    fn the_loops_over_memory_equal_atens_formulas() {
        tch::manual_seed(5);
        for (kind, tol) in [(Kind::Float, 1e-6), (Kind::Double, 1e-14)] {
            for n in [1i64, 7, 300, 4099] {
                let (g, g_view) = pair(n, kind);
                let reference = g_view.pow_tensor_scalar(2).sum(Kind::Double).double_value(&[]);
                let fused = sum_of_squares(&g);
                assert!((fused - reference).abs() <= 1e-6 * reference, "Σg² {fused} against {reference} ({kind:?}, {n})");
                assert_eq!(sum_of_squares(&g_view), reference, "the strided view takes ATen's path");

                scale_(&g, 0.37);
                scale_(&g_view, 0.37);
                assert!(max_relative(&g, &g_view) <= tol, "scale ({kind:?}, {n})");
                assert!(max_relative(&g, &(&g_view / 0.37)) > 0.5, "the scale was applied");

                let (e, e_view) = pair(n, kind);
                ema_(&e, &g, 0.995);
                ema_(&e_view, &g_view, 0.995);
                assert!(max_relative(&e, &e_view) <= tol, "EMA ({kind:?}, {n})");
            }
        }
    }

    /// Two views of one memory are never handed to a loop as two slices.
    #[test]
    fn views_of_one_memory_overlap() {
        let e = Tensor::from_slice(&[1.0f32, -2.0, 3.0, 4.0]);
        assert!(overlap(&[&e, &e.shallow_clone()]));
        assert!(overlap(&[&e.copy(), &e, &e.narrow(0, 3, 1)]));
        assert!(!overlap(&[&e.narrow(0, 0, 2), &e.narrow(0, 2, 2), &e.copy()]));
        struct Touch;
        impl Pass<2> for Touch {
            fn run<T: Elem>(self, _: [&mut [T]; 2]) {
                panic!("ran on one memory twice");
            }
        }
        assert!(!on_values([&e, &e.shallow_clone()], Touch));
    }

    /// A bf16 tensor, which has no loop here, is still updated (by ATen).
    #[test]
    fn other_kinds_take_atens_path() {
        let g = Tensor::from_slice(&[1.0f32, -2.0, 3.0]).to_kind(Kind::BFloat16);
        assert_eq!(sum_of_squares(&g), 14.0);
        scale_(&g, 0.5);
        let e = g.zeros_like();
        ema_(&e, &g, 0.75);
        let got = Vec::<f32>::try_from(&e.to_kind(Kind::Float)).unwrap();
        assert_eq!(got, [0.125, -0.25, 0.375]);
    }
}
