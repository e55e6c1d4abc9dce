//! Checkpoints of several files that must change together (weights, EMA,
//! optimizer moments and the JSON record that describes them). Each tensor
//! file is first written as `NAME.next-STEP`; the atomic write of the record
//! commits them, and they are then renamed into place. The run that resumes
//! a folder finishes an interrupted commit or discards an uncommitted one
//! ([`finish`]); a reader takes the committed step's file wherever it is
//! ([`committed_file`]), so that it never mixes files of two steps.

use anyhow::{Context, Result};
use std::collections::HashMap;
use std::path::Path;
use tch::Tensor;
use vpdd_models::checkpoint::{self, pending_path, PENDING};

/// Writes `file` of the checkpoint of `step` under its pending name.
pub fn write_tensors(dir: &Path, file: &str, step: u64, tensors: &[(String, Tensor)]) -> Result<()> {
    Ok(checkpoint::save_tensors(tensors, &pending_path(dir, file, step))?)
}

/// Commits the checkpoint of `step`: writes its record atomically, then
/// renames its pending files into place.
pub fn commit(dir: &Path, step: u64, record: &str, bytes: &[u8]) -> Result<()> {
    let path = dir.join(record);
    vpdd_data::atomic::write(&path, bytes).with_context(|| format!("{}: cannot write the checkpoint record", path.display()))?;
    finish(dir, step)
}

/// Renames the pending files of step `committed` into place and removes
/// those of any other step (written by a run killed before it committed
/// them), and the temporary files of writes that a killed run left half done
/// (one run at a time trains in a folder, so none of them is being written).
pub fn finish(dir: &Path, committed: u64) -> Result<()> {
    for entry in std::fs::read_dir(dir).with_context(|| format!("{}: unreadable", dir.display()))? {
        let path = entry?.path();
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        if name.starts_with('.') && name.ends_with(".tmp") {
            std::fs::remove_file(&path).with_context(|| format!("{}: cannot remove a half-written file", path.display()))?;
            continue;
        }
        let Some((file, step)) = name.rsplit_once(PENDING) else { continue };
        let Ok(step) = step.parse::<u64>() else { continue };
        if step == committed {
            std::fs::rename(&path, dir.join(file))
                .with_context(|| format!("{}: cannot complete the checkpoint of step {step}", path.display()))?;
        } else {
            std::fs::remove_file(&path).with_context(|| format!("{}: cannot discard an uncommitted checkpoint", path.display()))?;
        }
    }
    Ok(())
}

/// Removes the metrics logged after `step` (by a run killed after its last
/// checkpoint), so a resumed run's log has each step once.
pub fn drop_rows_after(jsonl: &Path, step: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(jsonl) else { return Ok(()) };
    let kept: String = text
        .lines()
        .filter(|l| serde_json::from_str::<serde_json::Value>(l).ok().and_then(|v| v["step"].as_u64()).is_some_and(|s| s <= step))
        .map(|l| format!("{l}\n"))
        .collect();
    Ok(vpdd_data::atomic::write(jsonl, kept.as_bytes())?)
}

pub fn read_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    Ok(Tensor::read_safetensors(path).with_context(|| format!("{}: unreadable tensors", path.display()))?.into_iter().collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A metrics log damaged by a kill (a half-written last row, a row of
    /// garbage) or holding rows past the committed step keeps exactly the
    /// whole rows up to that step, in order.
    #[test]
    fn damaged_and_later_metrics_rows_are_dropped() {
        let dir = std::env::temp_dir().join(format!("vpdd-commit-rows-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("metrics.jsonl");
        let row = |s: u64| format!("{{\"step\":{s},\"loss\":{}}}\n", 1.0 / s as f64);
        let good: String = (1..=4).map(row).collect();
        std::fs::write(&log, format!("{good}\u{0}\u{1}garbage\n{}{{\"step\":6,\"lo", row(5))).unwrap();
        drop_rows_after(&log, 4).unwrap();
        assert_eq!(std::fs::read_to_string(&log).unwrap(), good);
        drop_rows_after(&log, 0).unwrap();
        assert_eq!(std::fs::read_to_string(&log).unwrap(), "", "a fresh start keeps no row");
        drop_rows_after(&dir.join("absent.jsonl"), 3).unwrap();
        std::fs::remove_dir_all(dir).unwrap();
    }
}
