//! `vpdd eval placements`: where an evaluation's episodes failed.

use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::time::Duration;
use vpdd_policy::eval::EvalReport;
use vpdd_policy::placement::{fill_placements, placement_table};

#[derive(Args, Debug)]
pub struct PlacementArgs {
    /// Evaluations' eval.json (`vpdd eval metaworld` or `vpdd run`); several are pooled, each
    /// episode counted once per file (the same goal under two policies counts twice).
    #[arg(required = true, num_args = 1..)]
    evals: Vec<PathBuf>,
    /// The config it was evaluated under (camera, crop and frame size of the simulator that
    /// replays goals recorded without their placement).
    #[arg(long, default_value = vpdd_config::DEFAULT_PRESET)]
    config: String,
    #[arg(long, default_value_t = 120)]
    timeout: u64,
}

impl PlacementArgs {
    pub fn run(self) -> Result<()> {
        let config = crate::commands::load_config(&self.config)?;
        let mut episodes = Vec::new();
        for path in &self.evals {
            let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
            let report: EvalReport =
                serde_json::from_str(&text).with_context(|| format!("{}: not an evaluation report (eval.json)", path.display()))?;
            episodes.extend(report.episodes);
        }
        // One simulator replays the older files' goals for all of them.
        fill_placements(&mut episodes, &config, &vpdd_sim::find_python(), Duration::from_secs(self.timeout))?;
        let table = placement_table(&episodes);
        if table.is_empty() {
            println!("every task succeeded or failed in all its episodes: no split to show");
        } else {
            print!("{}", table.trim_start());
        }
        Ok(())
    }
}
