//! Weights on disk: safetensors, written to a temporary file and renamed, so
//! a crash never leaves a half-written checkpoint.

use std::path::Path;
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
