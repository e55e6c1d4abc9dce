//! Finding the project's virtualenv (`.venv/`, made by scripts/setup.sh) from
//! wherever a binary or test runs: a fresh clone keeps no absolute paths.

use std::path::PathBuf;

/// `.venv/<rel>` in the nearest folder above the current folder or above the
/// running binary that has it.
pub fn in_project_venv(rel: &str) -> Option<PathBuf> {
    let mut starts: Vec<PathBuf> = std::env::current_dir().into_iter().collect();
    starts.extend(std::env::current_exe());
    starts.iter().flat_map(|s| s.ancestors()).map(|d| d.join(".venv").join(rel)).find(|p| p.exists())
}
