//! `vpdd eval compare`: two evaluations of the same goals, episode by episode.

use anyhow::{Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use vpdd_policy::compare::{compare, markdown};
use vpdd_policy::eval::EvalReport;

#[derive(Args, Debug)]
pub struct CompareArgs {
    /// The first evaluation's eval.json.
    a: PathBuf,
    /// The second's, on the same tasks, episodes and goals.
    b: PathBuf,
    /// What to call them in the table (default: their folders' names).
    #[arg(long, num_args = 2, value_names = ["A", "B"])]
    names: Option<Vec<String>>,
}

fn read_report(path: &Path) -> Result<EvalReport> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not an evaluation report (eval.json)", path.display()))
}

/// The name of the folder an eval.json sits in (or the file's own name).
fn folder_name(path: &Path) -> String {
    let named = if path.is_file() { path.parent().unwrap_or(path) } else { path };
    named.file_name().map_or_else(|| path.display().to_string(), |n| n.to_string_lossy().into_owned())
}

impl CompareArgs {
    pub fn run(self) -> Result<()> {
        let (a, b) = (read_report(&self.a)?, read_report(&self.b)?);
        let rows = compare(&a, &b).with_context(|| format!("{} against {}", self.a.display(), self.b.display()))?;
        let names = self.names.unwrap_or_else(|| vec![folder_name(&self.a), folder_name(&self.b)]);
        print!("{}", markdown(&rows, &names[0], &names[1]));
        Ok(())
    }
}
