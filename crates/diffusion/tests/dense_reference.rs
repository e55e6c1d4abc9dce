//! The diffusion core against dense (J+J*+1)² matrices built here from the
//! paper's definitions, for a small vocabulary.

use tch::{Kind, Tensor};
use vpdd_diffusion::{Diffusion, Schedule, Vocab};

const J: usize = 5;
const JA: usize = 3;
const N: usize = J + JA + 1;
const M: usize = J + JA;
const K: usize = 10;

type Mat = Vec<Vec<f64>>;

/// (ᾱ at k=1 and K, γ̄ at k=1 and K). The paper's schedule (docs/ARCHITECTURE.md) leaves a replace
/// mass of only 1e-6 at every k, so a second one with a large replace mass
/// checks the β terms too.
const SCHEDULES: [([f64; 2], [f64; 2]); 2] = [([0.99999, 0.000009], [0.000009, 0.99999]), ([0.9, 0.01], [0.02, 0.6])];

thread_local! {
    static SCHEDULE: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// Runs `f` once under each schedule.
fn for_each_schedule(f: impl Fn()) {
    for i in 0..SCHEDULES.len() {
        SCHEDULE.with(|s| s.set(i));
        f();
    }
}

/// ᾱ_k, γ̄_k, k = 0..=K, linear from k=1 to K, computed independently of the crate.
fn cumulative() -> (Vec<f64>, Vec<f64>) {
    let ([a1, ak], [g1, gk]) = SCHEDULES[SCHEDULE.with(|s| s.get())];
    let mut a = vec![1.0];
    let mut g = vec![0.0];
    for k in 1..=K {
        let f = (k - 1) as f64 / (K - 1) as f64;
        a.push(a1 + f * (ak - a1));
        g.push(g1 + f * (gk - g1));
    }
    (a, g)
}

fn modality(c: usize) -> usize {
    if c < J {
        0
    } else if c < M {
        1
    } else {
        2
    }
}

/// The paper's unified Q_k: [Q_k]_{m,n} = q(x_k = m | x_{k-1} = n).
fn dense_q(k: usize) -> Mat {
    let (a, g) = cumulative();
    let alpha = a[k] / a[k - 1];
    let gamma = 1.0 - (1.0 - g[k]) / (1.0 - g[k - 1]);
    let beta = (1.0 - alpha - gamma) / J as f64;
    let beta_a = (1.0 - alpha - gamma) / JA as f64;
    let mut q = vec![vec![0.0; N]; N];
    for n in 0..N {
        for m in 0..N {
            q[m][n] = match (modality(n), modality(m)) {
                (2, 2) => 1.0,
                (2, _) => 0.0,
                (_, 2) => gamma,
                (0, 0) => beta + if m == n { alpha } else { 0.0 },
                (1, 1) => beta_a + if m == n { alpha } else { 0.0 },
                _ => 0.0,
            };
        }
    }
    q
}

fn matmul(a: &Mat, b: &Mat) -> Mat {
    (0..N).map(|i| (0..N).map(|j| (0..N).map(|l| a[i][l] * b[l][j]).sum()).collect()).collect()
}

fn identity() -> Mat {
    (0..N).map(|i| (0..N).map(|j| (i == j) as u8 as f64).collect()).collect()
}

/// Q_k ⋯ Q_{s+1}.
fn dense_between(s: usize, k: usize) -> Mat {
    (s + 1..=k).fold(identity(), |acc, t| matmul(&dense_q(t), &acc))
}

fn matvec(a: &Mat, x: &[f64]) -> Vec<f64> {
    (0..N).map(|i| (0..N).map(|j| a[i][j] * x[j]).sum()).collect()
}

fn diffusion() -> Diffusion {
    let (a, g) = SCHEDULES[SCHEDULE.with(|s| s.get())];
    Diffusion::new(Vocab::new(J, JA), Schedule::linear(K, a, g))
}

fn to_tensor(rows: &[Vec<f64>]) -> Tensor {
    let flat: Vec<f64> = rows.iter().flatten().copied().collect();
    Tensor::from_slice(&flat).view([1, rows.len() as i64, N as i64])
}

fn probs(t: &Tensor) -> Vec<Vec<f64>> {
    let t = t.exp().squeeze_dim(0).to_kind(Kind::Double);
    let rows = t.size()[0];
    (0..rows).map(|i| Vec::<f64>::try_from(t.get(i)).unwrap()).collect()
}

fn onehot(c: usize) -> Vec<f64> {
    (0..N).map(|i| (i == c) as u8 as f64).collect()
}

/// A random distribution over the classes of `c`'s modality (x̃0 as a model gives it).
fn random_in_modality(c: usize, seed: u64) -> Vec<f64> {
    let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let mut v: Vec<f64> = (0..N)
        .map(|i| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            if modality(i) == modality(c) {
                0.05 + (state >> 33) as f64 / (1u64 << 31) as f64
            } else {
                0.0
            }
        })
        .collect();
    let s: f64 = v.iter().sum();
    v.iter_mut().for_each(|x| *x /= s);
    v
}

fn ln(v: &[f64]) -> Vec<f64> {
    v.iter().map(|&x| if x > 0.0 { x.ln() } else { vpdd_diffusion::LOG_ZERO }).collect()
}

fn assert_close(a: &[f64], b: &[f64], tol: f64, what: &str) {
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "{what}: class {i}: {x} vs {y}");
    }
}

#[test]
fn dense_q_columns_sum_to_one() {
    for_each_schedule(|| {
        for k in 1..=K {
            let q = dense_q(k);
            for n in 0..N {
                let s: f64 = (0..N).map(|m| q[m][n]).sum();
                assert!((s - 1.0).abs() < 1e-12, "k={k} column {n} sums to {s}");
            }
        }
    });
}

#[test]
fn one_step_matches_dense_q() {
    for_each_schedule(|| {
        let d = diffusion();
        let rows: Vec<Vec<f64>> = (0..N).map(|c| ln(&onehot(c))).collect();
        for k in 1..=K {
            let got = probs(&d.q_xk_given_xkm1(&to_tensor(&rows), &[k]));
            let q = dense_q(k);
            for c in 0..N {
                assert_close(&got[c], &matvec(&q, &onehot(c)), 1e-9, &format!("Q_{k} e_{c}"));
            }
        }
    });
}

#[test]
fn closed_form_equals_product_of_one_step_matrices() {
    for_each_schedule(|| {
        let d = diffusion();
        let mut x0s: Vec<Vec<f64>> = (0..N).map(onehot).collect();
        x0s.push(random_in_modality(1, 7));
        x0s.push(random_in_modality(J + 1, 8));
        let rows: Vec<Vec<f64>> = x0s.iter().map(|x| ln(x)).collect();
        for k in 1..=K {
            let got = probs(&d.q_xk_given_x0(&to_tensor(&rows), &[k]));
            let qbar = dense_between(0, k);
            for (i, x0) in x0s.iter().enumerate() {
                assert_close(&got[i], &matvec(&qbar, x0), 1e-6, &format!("Q̄_{k} x0[{i}]"));
            }
        }
    });
}

/// Bayes' rule on the dense matrices, mixed over x̃0.
fn dense_posterior(x0: &[f64], xk: usize, k: usize, s: usize) -> Vec<f64> {
    let qsk = dense_between(s, k);
    let qs = dense_between(0, s);
    let qk = dense_between(0, k);
    let mut out = vec![0.0; N];
    for (x, &w) in x0.iter().enumerate() {
        if w == 0.0 || qk[xk][x] == 0.0 {
            continue;
        }
        for c in 0..N {
            out[c] += w * qsk[xk][c] * qs[c][x] / qk[xk][x];
        }
    }
    let z: f64 = out.iter().sum();
    out.iter().map(|v| v / z).collect()
}

#[test]
fn posterior_equals_bayes_rule_on_dense_matrices() {
    for_each_schedule(|| {
        let d = diffusion();
        for k in 1..=K {
            for s in [k - 1, k / 2, 0] {
                if s >= k {
                    continue;
                }
                let mut cases = vec![];
                for xk in 0..N {
                    // x0 of the modality that x_k can have come from.
                    let sources: Vec<usize> =
                        if xk == M { vec![0, 3, J, J + 2] } else { vec![xk, if xk < J { (xk + 1) % J } else { J + (xk - J + 1) % JA }] };
                    for &x0 in &sources {
                        cases.push((onehot(x0), xk));
                        cases.push((random_in_modality(x0, (k * 31 + xk * 7 + x0) as u64), xk));
                    }
                }
                let rows: Vec<Vec<f64>> = cases.iter().map(|(x0, _)| ln(x0)).collect();
                let xk: Vec<i64> = cases.iter().map(|(_, xk)| *xk as i64).collect();
                let x_k = Tensor::from_slice(&xk).view([1, -1]);
                let got = probs(&d.q_posterior(&to_tensor(&rows), &x_k, &[k], &[s]));
                for (i, (x0, xk)) in cases.iter().enumerate() {
                    let want = dense_posterior(x0, *xk, k, s);
                    assert_close(&got[i], &want, 1e-6, &format!("posterior k={k} s={s} x_k={xk} case {i}"));
                }
            }
        }
    });
}

#[test]
fn at_k_equal_capital_k_the_mass_is_on_mask() {
    let d = diffusion();
    let rows: Vec<Vec<f64>> = (0..M).map(|c| ln(&onehot(c))).collect();
    for p in probs(&d.q_xk_given_x0(&to_tensor(&rows), &[K])) {
        assert!(p[M] >= 0.9999, "mass on [MASK] at K: {}", p[M]);
    }
}

#[test]
fn no_probability_crosses_modality() {
    for_each_schedule(|| {
        let d = diffusion();
        let rows: Vec<Vec<f64>> = (0..M).map(|c| ln(&random_in_modality(c, c as u64))).collect();
        let xk: Vec<i64> = (0..M as i64).collect();
        let x_k = Tensor::from_slice(&xk).view([1, -1]);
        for k in 1..=K {
            let forward = probs(&d.q_xk_given_x0(&to_tensor(&rows), &[k]));
            let post = probs(&d.q_posterior(&to_tensor(&rows), &x_k, &[k], &[k - 1]));
            for c in 0..M {
                for other in 0..M {
                    if modality(other) != modality(c) {
                        assert_eq!(forward[c][other], 0.0, "q(x_k|x0) leaks from {c} to {other}");
                        assert_eq!(post[c][other], 0.0, "posterior leaks from {c} to {other}");
                    }
                }
            }
        }
    });
}

#[test]
fn skip_schedule_transition_is_the_product() {
    let sched = Schedule::linear(K, [0.99999, 0.000009], [0.000009, 0.99999]);
    let t = sched.between(2, 7);
    let q = dense_between(2, 7);
    // an ordinary column: α + β on the diagonal, γ on [MASK]
    assert!((q[M][1] - t.gamma).abs() < 1e-12);
    assert!((q[1][1] - (t.alpha + t.beta(J))).abs() < 1e-12);
    assert!((q[2][1] - t.beta(J)).abs() < 1e-12);
}
