//! Weights on disk: safetensors, written to a temporary file and renamed, so
//! a crash never leaves a half-written checkpoint.

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tch::nn;
use tch::Tensor;

#[derive(Debug, thiserror::Error)]
#[error("checkpoint {path}: {reason}")]
pub struct CheckpointError {
    pub path: String,
    pub reason: String,
}

fn error(path: &Path) -> impl Fn(String) -> CheckpointError + '_ {
    move |reason| CheckpointError { path: path.display().to_string(), reason }
}

/// Writes named tensors to `path` atomically.
pub fn save_tensors(named: &[(String, Tensor)], path: &Path) -> Result<(), CheckpointError> {
    let err = error(path);
    let tmp = vpdd_data::atomic::temp_path(path);
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
    }
    // A failed write (a full disk, a file-size limit) leaves no temporary file behind.
    let written = Tensor::write_safetensors(named, &tmp)
        .map_err(|e| e.to_string())
        .and_then(|()| std::fs::File::open(&tmp).and_then(|f| f.sync_all()).map_err(|e| e.to_string()))
        .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| e.to_string()));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written.map_err(err)
}

/// Every variable of `vs` (trainable or not), by name.
pub fn named_variables(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
}

pub fn save(vs: &nn::VarStore, path: &Path) -> Result<(), CheckpointError> {
    save_tensors(&named_variables(vs), path)
}

/// Loads a checkpoint written by [`save`] into `vs`, whose model must match.
pub fn load(vs: &mut nn::VarStore, path: &Path) -> Result<(), CheckpointError> {
    let err = error(path);
    if !path.is_file() {
        return Err(err("no such file".into()));
    }
    vs.load(path).map_err(|e| err(format!("unreadable or from another model ({})", e.to_string().lines().next().unwrap_or(""))))
}

// The files of a trained stage (written by vpdd-train, read by every user of
// a trained model): tensor files are first written as `NAME.next-STEP`, the
// atomic write of the stage's record commits them, and they are then renamed
// into place.

/// The suffix of a tensor file written but not yet renamed into place.
pub const PENDING: &str = ".next-";

/// Where `file` of the checkpoint of `step` is written before its commit.
pub fn pending_path(dir: &Path, file: &str, step: u64) -> PathBuf {
    dir.join(format!("{file}{PENDING}{step}"))
}

/// Where `file` of the checkpoint committed at `step` is: still under its
/// pending name when the run was killed between the commit and the renames.
pub fn committed_file(dir: &Path, step: u64, file: &str) -> PathBuf {
    let pending = pending_path(dir, file, step);
    if pending.is_file() {
        pending
    } else {
        dir.join(file)
    }
}

/// A diffusion stage's trained weights.
pub const MODEL_FILE: &str = "model.safetensors";
/// Their exponential moving average: what the policy uses.
pub const EMA_FILE: &str = "ema.safetensors";
/// The stage's record, whose atomic write commits a checkpoint.
pub const STATE_FILE: &str = "state.json";
/// Adam's moments, for an exact resume.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";

/// What `state.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StageState {
    pub stage: String,
    pub step: u64,
    pub total_steps: u64,
    /// What the weights depend on (config sections, hashes of the token sets,
    /// the VQ-VAE and p_θ1 checkpoints, the text encoder): a resume must match.
    pub inputs: serde_json::Value,
    pub sampler_loss_sq: Vec<f64>,
    pub sampler_counts: Vec<u64>,
}

/// The committed state of the stage in `dir` (read only: a stage folder may
/// be read while its run is writing it).
pub fn read_state(dir: &Path) -> Result<StageState> {
    let path = dir.join(STATE_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| format!("{}: no checkpoint of a training stage there", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not a stage state", path.display()))
}

/// Where `file` (e.g. [`EMA_FILE`]) of the committed `state` in `dir` is:
/// still under its pending name when the run was killed between committing
/// the state and renaming the files.
pub fn stage_file(dir: &Path, state: &StageState, file: &str) -> PathBuf {
    committed_file(dir, state.step, file)
}
