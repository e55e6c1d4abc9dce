//! `vpdd eval placements`: where an evaluation's episodes failed.

use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::time::Duration;
use vpdd_policy::eval::EvalReport;
use vpdd_policy::placement::{fill_placements, placement_table};

#[derive(Args, Debug)]
pub struct PlacementArgs {
    /// An evaluation's eval.json (`vpdd eval metaworld` or `vpdd run`).
    eval: PathBuf,
    /// The config it was evaluated under (camera, crop and frame size of the simulator that
    /// replays goals recorded without their placement).
    #[arg(long, default_value = vpdd_config::DEFAULT_PRESET)]
    config: String,
    #[arg(long, default_value_t = 120)]
    timeout: u64,
}

impl PlacementArgs {
    pub fn run(self) -> Result<()> {
        let text = std::fs::read_to_string(&self.eval).with_context(|| format!("{}: cannot read", self.eval.display()))?;
        let mut report: EvalReport =
            serde_json::from_str(&text).with_context(|| format!("{}: not an evaluation report (eval.json)", self.eval.display()))?;
        let config = crate::commands::load_config(&self.config)?;
        fill_placements(&mut report.episodes, &config, &vpdd_sim::find_python(), Duration::from_secs(self.timeout))?;
        let table = placement_table(&report.episodes);
        if table.is_empty() {
            println!("every task of {} succeeded or failed in all its episodes: no split to show", self.eval.display());
        } else {
            print!("{}", table.trim_start());
        }
        Ok(())
    }
}
