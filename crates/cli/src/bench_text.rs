//! `vpdd bench ingest` and `vpdd bench embed`: throughput of the actionless
//! video ingestion and of the language encoder.

use crate::bench::{median, timed_after_warmup};
use anyhow::{ensure, Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;
use vpdd_data::ingest::{ingest_videos, IngestOptions};

#[derive(Args, Debug)]
pub struct IngestBench {
    /// Folder of videos (default: the sample videos scripts/setup.sh unpacks into .venv/share/vpdd/videos).
    dir: Option<PathBuf>,
    /// Frame size (square).
    #[arg(long, default_value_t = 64)]
    size: u32,
    /// Decoder counts to compare, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    jobs: Vec<usize>,
    #[arg(long, default_value_t = 3)]
    repeats: usize,
}

impl IngestBench {
    pub fn run(&self) -> Result<()> {
        ensure!(self.repeats >= 1 && self.jobs.iter().all(|&j| j >= 1), "--repeats and --jobs must be at least 1");
        let dir = match &self.dir {
            Some(d) => d.clone(),
            None => vpdd_data::locate::in_project_venv("share/vpdd/videos")
                .context("no sample videos in .venv/share/vpdd/videos: run scripts/setup.sh, or give DIR")?,
        };
        let config = vpdd_config::Config::preset(vpdd_config::DEFAULT_PRESET)?;
        println!("ingest of {} at {}×{} (median of {} runs)", dir.display(), self.size, self.size, self.repeats);
        println!("| decoders | videos | frames decoded | frames written | wall s | decoded frames/s | written frames/s |\n|---:|---:|---:|---:|---:|---:|---:|");
        for &jobs in &self.jobs {
            let mut runs = Vec::new();
            let mut last = None;
            for r in 0..self.repeats {
                let out = std::env::temp_dir().join(format!("vpdd-bench-ingest-{}-{jobs}-{r}", std::process::id()));
                let _ = std::fs::remove_dir_all(&out);
                let mut o = IngestOptions::from_config(&config, dir.clone(), out.clone());
                o.frame_size = self.size;
                o.jobs = jobs;
                let start = Instant::now();
                let s = ingest_videos(&o)?;
                runs.push(start.elapsed().as_secs_f64());
                std::fs::remove_dir_all(&out)?;
                last = Some(s);
            }
            let s = last.expect("one run");
            let wall = median(runs);
            println!(
                "| {jobs} | {} | {} | {} | {wall:.2} | {:.0} | {:.0} |",
                s.videos,
                s.frames_decoded,
                s.frames_written,
                s.frames_decoded as f64 / wall,
                s.frames_written as f64 / wall
            );
        }
        Ok(())
    }
}

#[derive(Args, Debug)]
pub struct EmbedBench {
    #[command(flatten)]
    encoder: crate::embed::EncoderArgs,
    /// Sentences per call, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,10,50")]
    batch: Vec<usize>,
    #[arg(long, default_value_t = 5)]
    repeats: usize,
}

impl EmbedBench {
    pub fn run(&self, threads: usize) -> Result<()> {
        ensure!(self.repeats >= 1 && self.batch.iter().all(|&b| b >= 1), "--repeats and --batch must be at least 1");
        let start = Instant::now();
        let encoder = self.encoder.load()?;
        println!("encoder {} ({} dims), loaded in {:.2} s, {threads} threads", encoder.id(), encoder.dim(), start.elapsed().as_secs_f64());
        // Meta-World's 50 instructions: the sentences this encoder meets.
        let pool: Vec<&str> = vpdd_sim::tasks::TASKS.iter().map(|t| t.1).collect();
        println!("| sentences per call | ms per call | sentences/s |\n|---:|---:|---:|");
        for &n in &self.batch {
            let texts: Vec<&str> = pool.iter().cycle().take(n).copied().collect();
            let secs = median(timed_after_warmup(self.repeats, || Ok(encoder.embed(&texts).map(drop)?))?) / 1e3;
            println!("| {n} | {:.1} | {:.0} |", secs * 1e3, n as f64 / secs);
        }
        Ok(())
    }
}
