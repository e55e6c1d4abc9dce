//! The sentence embeddings of a stage's instructions, computed once by a
//! [`crate::TextEncoder`] and looked up by text afterwards (training batches,
//! the policy).

use anyhow::{Context, Result};
use std::collections::BTreeMap;
use tch::{Device, Tensor};

/// Sentence embeddings of every instruction a stage or a policy meets.
#[derive(Debug, Clone)]
pub struct Instructions {
    /// The encoder that made them (a checkpoint records it; the policy must use the same).
    pub encoder: String,
    pub dim: i64,
    pub table: BTreeMap<String, Vec<f32>>,
}

impl Instructions {
    /// `[B, dim]` embeddings of `texts`.
    pub fn batch(&self, texts: &[&str], device: Device) -> Result<Tensor> {
        let mut flat: Vec<f32> = Vec::with_capacity(texts.len() * self.dim as usize);
        for t in texts {
            flat.extend(self.table.get(*t).with_context(|| format!("no embedding for the instruction \"{t}\""))?);
        }
        Ok(Tensor::from_slice(&flat).view([texts.len() as i64, self.dim]).to_device(device))
    }
}
