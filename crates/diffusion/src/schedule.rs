//! The noise schedule: cumulative ᾱ_k and γ̄_k, and the transition between any
//! two steps s < k derived from them.

/// The coefficients of one mask-and-replace transition matrix: keep with
/// `alpha`, go to [MASK] with `gamma`, and the remaining `1 - alpha - gamma`
/// spread uniformly over the token's own modality.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    pub alpha: f64,
    pub gamma: f64,
}

impl Transition {
    /// The replace mass 1 - α - γ (never negative, even after rounding).
    pub fn replace(&self) -> f64 {
        (1.0 - self.alpha - self.gamma).max(0.0)
    }

    /// β for a modality of `classes` tokens.
    pub fn beta(&self, classes: usize) -> f64 {
        self.replace() / classes as f64
    }
}

/// ᾱ_k and γ̄_k for k = 0..=K; k = 0 is the identity (ᾱ_0 = 1, γ̄_0 = 0).
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    alpha_bar: Vec<f64>,
    gamma_bar: Vec<f64>,
}

impl Schedule {
    /// Cumulative ᾱ and γ̄ linear in k from their values at k = 1 to those at
    /// k = K (VQ-Diffusion's schedule, used by the paper).
    pub fn linear(timesteps: usize, alpha_bar: [f64; 2], gamma_bar: [f64; 2]) -> Self {
        assert!(timesteps >= 2, "a schedule needs at least 2 steps");
        let lerp = |[a, b]: [f64; 2], k: usize| a + (b - a) * (k - 1) as f64 / (timesteps - 1) as f64;
        let mut ab = vec![1.0];
        let mut gb = vec![0.0];
        for k in 1..=timesteps {
            ab.push(lerp(alpha_bar, k));
            gb.push(lerp(gamma_bar, k));
        }
        Self { alpha_bar: ab, gamma_bar: gb }
    }

    /// K.
    pub fn timesteps(&self) -> usize {
        self.alpha_bar.len() - 1
    }

    /// Q̄_k = Q_k ⋯ Q_1: from x_0 straight to x_k.
    pub fn cumulative(&self, k: usize) -> Transition {
        Transition { alpha: self.alpha_bar[k], gamma: self.gamma_bar[k] }
    }

    /// Q_{s→k} = Q_k ⋯ Q_{s+1} for s ≤ k. The family is closed under
    /// products: α multiplies, and so does the probability 1 - γ of staying
    /// unmasked.
    pub fn between(&self, s: usize, k: usize) -> Transition {
        assert!(s <= k && k <= self.timesteps(), "need 0 ≤ s ≤ k ≤ K, got s={s}, k={k}");
        Transition { alpha: self.alpha_bar[k] / self.alpha_bar[s], gamma: 1.0 - (1.0 - self.gamma_bar[k]) / (1.0 - self.gamma_bar[s]) }
    }

    /// The one-step Q_k.
    pub fn step(&self, k: usize) -> Transition {
        self.between(k - 1, k)
    }
}
