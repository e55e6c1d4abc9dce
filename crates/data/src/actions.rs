//! The action tokenizer: each action dimension is cut into bins, and a
//! continuous action becomes one bin index per dimension.

use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;
use vpdd_config::Binning;

#[derive(Debug, Error)]
pub enum ActionError {
    #[error("episode {episode}, step {step}, dim {dim}: action value {value} is not finite")]
    NotFinite { episode: String, step: usize, dim: usize, value: f32 },
    #[error("episode {episode}: {len} action values do not split into steps of {dims} dims")]
    Ragged { episode: String, len: usize, dims: usize },
    #[error("action has {got} dims, the tokenizer has {expected}")]
    Dims { got: usize, expected: usize },
    #[error("bin {bin} of dim {dim} is out of range (the dim has {bins} bins)")]
    Bin { dim: usize, bin: u16, bins: usize },
    #[error("no actions to fit the tokenizer on")]
    Empty,
    #[error("action tokenizer {path}: {reason}")]
    File { path: String, reason: String },
}

/// The bins of one action dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum DimBins {
    /// Bin b is [edges[b], edges[b+1]]; decodes to `means[b]`, the mean of
    /// the fitted values that fell into it (its midpoint when it held none,
    /// or for tokenizers saved without means). A midpoint decode turns a
    /// saturated +1 into 0.7–0.9 and a closed gripper into 0.5 on
    /// Meta-World's demos; the mean gives both back exactly.
    Edges {
        edges: Vec<f32>,
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        means: Vec<f32>,
    },
    /// Two bins split at `threshold`; decode to 0 and 1 (a gripper's state).
    Binary { threshold: f32 },
}

impl DimBins {
    pub fn bins(&self) -> usize {
        match self {
            DimBins::Edges { edges, .. } => edges.len() - 1,
            DimBins::Binary { .. } => 2,
        }
    }

    /// Values outside the fitted range fall in the first or last bin.
    fn encode(&self, x: f32) -> u16 {
        match self {
            DimBins::Edges { edges, .. } => bin_of(edges, x) as u16,
            DimBins::Binary { threshold } => (x > *threshold) as u16,
        }
    }

    fn decode(&self, b: u16) -> f32 {
        match self {
            DimBins::Edges { edges, means } => match means.get(b as usize) {
                Some(m) if m.is_finite() => *m,
                _ => 0.5 * (edges[b as usize] + edges[b as usize + 1]),
            },
            DimBins::Binary { .. } => b as f32,
        }
    }

    /// Width of bin `b` (0 for the binary kind, which decodes exactly).
    pub fn width(&self, b: u16) -> f32 {
        match self {
            DimBins::Edges { edges, .. } => edges[b as usize + 1] - edges[b as usize],
            DimBins::Binary { .. } => 0.0,
        }
    }
}

/// The bin of `x` among `edges` (bin b is [edges[b], edges[b+1]]). A value
/// that is repeated in the data (a gripper at ±1, a saturated ±1) makes
/// edges equal to it, and so a zero-width bin [x, x]: x falls there, at
/// either end of the range, so that it decodes to itself exactly. Any other
/// value falls in the bin whose interior or upper edge holds it; values
/// outside the fitted range fall in the first or last bin.
fn bin_of(edges: &[f32], x: f32) -> usize {
    let bins = edges.len() - 1;
    let first = edges.partition_point(|&e| e < x);
    let past = edges.partition_point(|&e| e <= x);
    if past >= first + 2 {
        // edges[first..past] all equal x: the zero-width bin starting at `first`.
        return first.min(bins - 1);
    }
    first.saturating_sub(1).min(bins - 1)
}

/// The actions of one episode, `steps × dims` row-major, named for errors.
pub struct EpisodeActions<'a> {
    pub name: &'a str,
    pub actions: &'a [f32],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionTokenizer {
    pub dims: Vec<DimBins>,
    /// What it was fitted on (a dataset's id), empty for fixed layouts.
    pub fitted_on: String,
}

fn check_episode(e: &EpisodeActions, dims: usize) -> Result<(), ActionError> {
    if dims == 0 || e.actions.len() % dims != 0 {
        return Err(ActionError::Ragged { episode: e.name.to_string(), len: e.actions.len(), dims });
    }
    for (i, &v) in e.actions.iter().enumerate() {
        if !v.is_finite() {
            return Err(ActionError::NotFinite { episode: e.name.to_string(), step: i / dims, dim: i % dims, value: v });
        }
    }
    Ok(())
}

/// The q-quantile of sorted values, linearly interpolated.
fn quantile(sorted: &[f32], q: f64) -> f32 {
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let f = (pos - lo as f64) as f32;
    sorted[lo] + f * (sorted[hi] - sorted[lo])
}

impl ActionTokenizer {
    /// Fits `bins` bins per dimension on the demos: equal-mass (quantile) or
    /// equal-width over the observed range (uniform).
    pub fn fit(binning: Binning, bins: usize, dims: usize, episodes: &[EpisodeActions]) -> Result<Self, ActionError> {
        for e in episodes {
            check_episode(e, dims)?;
        }
        let mut columns = vec![Vec::new(); dims];
        for e in episodes {
            for (i, &v) in e.actions.iter().enumerate() {
                columns[i % dims].push(v);
            }
        }
        if columns[0].is_empty() {
            return Err(ActionError::Empty);
        }
        let dims = columns
            .into_iter()
            .map(|mut col| {
                col.sort_by(f32::total_cmp);
                let edges: Vec<f32> = match binning {
                    Binning::Quantile => (0..=bins).map(|i| quantile(&col, i as f64 / bins as f64)).collect(),
                    Binning::Uniform => {
                        let (lo, hi) = (col[0], col[col.len() - 1]);
                        (0..=bins).map(|i| lo + (hi - lo) * i as f32 / bins as f32).collect()
                    }
                };
                let mut sums = vec![(0.0f64, 0usize); bins];
                for &v in &col {
                    let s = &mut sums[bin_of(&edges, v)];
                    s.0 += v as f64;
                    s.1 += 1;
                }
                let means = sums
                    .iter()
                    .zip(edges.windows(2))
                    .map(|(&(sum, n), e)| if n == 0 { 0.5 * (e[0] + e[1]) } else { (sum / n as f64) as f32 })
                    .collect();
                DimBins::Edges { edges, means }
            })
            .collect();
        Ok(Self { dims, fitted_on: String::new() })
    }

    /// RLBench (PerAct's discretisation as the paper uses it): 360 bins per
    /// position axis over the scene bounds, 1° bins for each Euler angle in
    /// [-180°, 180°), and the binary gripper state.
    pub fn rlbench(position_bounds: [[f32; 2]; 3]) -> Self {
        let uniform = |lo: f32, hi: f32, n: usize| DimBins::Edges {
            edges: (0..=n).map(|i| lo + (hi - lo) * i as f32 / n as f32).collect(),
            means: vec![],
        };
        let mut dims: Vec<DimBins> = position_bounds.iter().map(|[lo, hi]| uniform(*lo, *hi, 360)).collect();
        dims.extend((0..3).map(|_| uniform(-180.0, 180.0, 360)));
        dims.push(DimBins::Binary { threshold: 0.5 });
        Self { dims, fitted_on: String::new() }
    }

    /// J*: the action vocabulary shared by all dims (the largest bin count).
    pub fn vocab_size(&self) -> usize {
        self.dims.iter().map(DimBins::bins).max().unwrap_or(0)
    }

    pub fn encode(&self, action: &[f32]) -> Result<Vec<u16>, ActionError> {
        if action.len() != self.dims.len() {
            return Err(ActionError::Dims { got: action.len(), expected: self.dims.len() });
        }
        check_episode(&EpisodeActions { name: "(input)", actions: action }, self.dims.len())?;
        Ok(action.iter().zip(&self.dims).map(|(&x, d)| d.encode(x)).collect())
    }

    /// All steps of an episode, `steps × dims` bins.
    pub fn encode_episode(&self, episode: &EpisodeActions) -> Result<Vec<u16>, ActionError> {
        check_episode(episode, self.dims.len())?;
        Ok(episode.actions.chunks(self.dims.len()).flat_map(|a| a.iter().zip(&self.dims).map(|(&x, d)| d.encode(x))).collect())
    }

    pub fn decode(&self, bins: &[u16]) -> Result<Vec<f32>, ActionError> {
        if bins.len() != self.dims.len() {
            return Err(ActionError::Dims { got: bins.len(), expected: self.dims.len() });
        }
        bins.iter()
            .zip(&self.dims)
            .enumerate()
            .map(
                |(dim, (&b, d))| {
                    if (b as usize) < d.bins() {
                        Ok(d.decode(b))
                    } else {
                        Err(ActionError::Bin { dim, bin: b, bins: d.bins() })
                    }
                },
            )
            .collect()
    }

    /// The fitted range of each dimension.
    pub fn bounds(&self) -> Vec<[f32; 2]> {
        self.dims
            .iter()
            .map(|d| match d {
                DimBins::Edges { edges, .. } => [edges[0], edges[edges.len() - 1]],
                DimBins::Binary { .. } => [0.0, 1.0],
            })
            .collect()
    }

    pub fn save(&self, path: &Path) -> Result<(), ActionError> {
        let json = serde_json::to_vec_pretty(self).expect("tokenizer serialises");
        crate::atomic::write(path, &json).map_err(|e| ActionError::File { path: path.display().to_string(), reason: e.to_string() })
    }

    pub fn load(path: &Path) -> Result<Self, ActionError> {
        let err = |reason: String| ActionError::File { path: path.display().to_string(), reason };
        let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
        let t: Self = serde_json::from_slice(&bytes).map_err(|e| err(format!("not an action tokenizer: {e}")))?;
        for (i, d) in t.dims.iter().enumerate() {
            if let DimBins::Edges { edges, means } = d {
                if edges.len() < 2 || edges.windows(2).any(|w| !(w[0] <= w[1])) {
                    return Err(err(format!("dim {i}: bin edges must be at least 2 and non-decreasing")));
                }
                if !means.is_empty() && means.len() != edges.len() - 1 {
                    return Err(err(format!("dim {i}: {} bin means for {} bins", means.len(), edges.len() - 1)));
                }
            }
        }
        Ok(t)
    }
}

#[cfg(test)]
mod tests;
