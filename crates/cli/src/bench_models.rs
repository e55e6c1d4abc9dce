//! Benchmarks of the networks: step times and throughput at each preset's sizes, on random inputs.

use crate::bench::{median, time_ms};
use anyhow::{ensure, Result};
use clap::Args;
use serde::Serialize;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};
use vpdd_config::Config;
use vpdd_models::VqVae;

/// One measured figure: the median of `repeats` after a warm-up.
#[derive(Debug, Clone, Serialize)]
pub struct Figure {
    pub preset: String,
    pub what: String,
    pub batch: i64,
    pub median: f64,
    pub unit: &'static str,
    pub threads: usize,
    pub repeats: usize,
}

pub fn print_figures(title: &str, figures: &[Figure]) {
    println!("{title}");
    println!("| preset | what | batch | median | unit | threads | repeats |");
    println!("|---|---|---:|---:|---|---:|---:|");
    for f in figures {
        println!("| {} | {} | {} | {:.1} | {} | {} | {} |", f.preset, f.what, f.batch, f.median, f.unit, f.threads, f.repeats);
    }
}

pub fn write_json(path: &std::path::Path, figures: &[Figure]) -> Result<()> {
    Ok(vpdd_data::atomic::write(path, serde_json::to_string_pretty(figures)?.as_bytes())?)
}

#[derive(Args, Debug)]
pub struct VqVaeBench {
    /// Presets (or config files) to measure.
    #[arg(long, value_delimiter = ',', default_value = "tiny,paper")]
    presets: Vec<String>,
    /// Training batch of the paper preset (tiny uses its config's batch).
    #[arg(long, default_value_t = 1)]
    paper_batch: i64,
    /// Clips per encoder call.
    #[arg(long, default_value_t = 16)]
    encode_batch: i64,
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Also write the figures as JSON here.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
}

/// Train-step time (ms) and encode throughput (clips/s) of the VQ-VAE of `config`.
pub fn bench_vqvae(config: &Config, batch: i64, encode_batch: i64, repeats: usize, threads: usize) -> Result<Vec<Figure>> {
    ensure!(repeats >= 1 && batch >= 1 && encode_batch >= 1, "repeats and batches must be at least 1");
    let dev = vpdd_models::vqvae::device(config);
    let vs = nn::VarStore::new(dev);
    let mut model = VqVae::new(&vs.root(), config);
    let mut opt = nn::Adam::default().build(&vs, config.vqvae.lr)?;
    let (f, s) = (config.data.clip_frames as i64, config.data.frame_size as i64);
    let clips = |b: i64| Tensor::rand([b, 3, f, s, s], (Kind::Float, dev)) - 0.5;
    let x = clips(batch);
    let mut step = Vec::new();
    for rep in 0..=repeats {
        let ms = time_ms(|| {
            let out = model.forward(&x, true).expect("clip shape");
            opt.backward_step(&out.loss);
            let _ = out.loss.double_value(&[]);
        });
        if rep > 0 {
            step.push(ms);
        }
    }
    let x = clips(encode_batch);
    let mut enc = Vec::new();
    let _guard = tch::no_grad_guard();
    for rep in 0..=repeats {
        let ms = time_ms(|| {
            let _ = model.encode(&x).expect("clip shape").sum(Kind::Int64).int64_value(&[]);
        });
        if rep > 0 {
            enc.push(encode_batch as f64 / (ms / 1e3));
        }
    }
    let fig = |what: &str, batch: i64, median: f64, unit| Figure {
        preset: config.name.clone(),
        what: what.into(),
        batch,
        median,
        unit,
        threads,
        repeats,
    };
    Ok(vec![fig("vqvae train step", batch, self::median(step), "ms"), fig("vqvae encode", encode_batch, self::median(enc), "clips/s")])
}

impl VqVaeBench {
    pub fn run(&self, threads: usize) -> Result<()> {
        let mut figures = Vec::new();
        for p in &self.presets {
            let config = Config::load(p)?;
            let batch = if config.name == "paper" { self.paper_batch } else { config.vqvae.batch_size as i64 };
            figures.extend(bench_vqvae(&config, batch, self.encode_batch, self.repeats, threads)?);
        }
        print_figures(&format!("VQ-VAE (random clips, device {:?})", Device::cuda_if_available()), &figures);
        if let Some(path) = &self.json {
            write_json(path, &figures)?;
        }
        Ok(())
    }
}
