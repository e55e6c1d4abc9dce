//! Benchmarks and self-checks run from the command line.

use anyhow::{ensure, Result};
use clap::Args;
use std::time::Instant;
use tch::{Device, Kind, Tensor};
use vpdd_config::{Config, Vocab};
use vpdd_diffusion::{Diffusion, SeqLayout, TimestepSampler};

#[derive(Args, Debug)]
pub struct DiffusionBench {
    /// Sequences per batch.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Video tokens per sequence (paper: 1×24×24).
    #[arg(long, default_value_t = 576)]
    video_tokens: usize,
    /// Action tokens per sequence (paper: H=4 steps × 4 dims).
    #[arg(long, default_value_t = 16)]
    action_tokens: usize,
    /// J, the video codebook size.
    #[arg(long, default_value_t = 2048)]
    codes: usize,
    /// J*, the action bins.
    #[arg(long, default_value_t = 48)]
    bins: usize,
    /// K.
    #[arg(long, default_value_t = 100)]
    timesteps: usize,
    #[arg(long, default_value_t = 10)]
    repeats: usize,
    /// The random logits' scale: 1 gives flat x̃0 rows, where the top-r
    /// truncation keeps many classes; a trained model's rows are peaked (try 8).
    #[arg(long, default_value_t = 1.0)]
    logit_scale: f64,
    /// Also write the figures as JSON here.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
}

/// `batch` sequences of `layout` with uniformly random codes and action bins.
pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

pub(crate) fn time_ms(f: impl FnOnce()) -> f64 {
    let t = Instant::now();
    f();
    t.elapsed().as_secs_f64() * 1e3
}

/// Milliseconds of each of `repeats` calls of `f`, after one call that is
/// not timed (the warm-up: allocations, libtorch's first-call set-up).
pub(crate) fn timed_after_warmup(repeats: usize, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    f()?;
    (0..repeats)
        .map(|_| {
            let t = Instant::now();
            f().map(|()| t.elapsed().as_secs_f64() * 1e3)
        })
        .collect()
}

impl DiffusionBench {
    pub fn run(&self, threads: usize) -> Result<()> {
        ensure!(self.repeats >= 1, "--repeats must be at least 1");
        ensure!(
            self.logit_scale.is_finite() && self.logit_scale > 0.0,
            "--logit-scale must be a positive number, got {}",
            self.logit_scale
        );
        let config = Config::preset("paper")?;
        let mut dcfg = config.diffusion.clone();
        dcfg.timesteps = self.timesteps as u32;
        let d = Diffusion::from_config(Vocab::new(self.codes, self.bins), &dcfg);
        let layout = SeqLayout::new(self.video_tokens, self.action_tokens);
        let b = self.batch as i64;
        let x0 = vpdd_diffusion::self_check::random_tokens(&d.vocab, &layout, b);
        let video_logits = Tensor::randn([b, self.video_tokens as i64, self.codes as i64], (Kind::Float, Device::Cpu)) * self.logit_scale;
        let action_logits = Tensor::randn([b, self.action_tokens as i64, self.bins as i64], (Kind::Float, Device::Cpu)) * self.logit_scale;
        let allowed = d.allowed_classes(&layout, Kind::Float, Device::Cpu);
        let mask = layout.positions(true, true, Device::Cpu);
        let sampler = TimestepSampler::new(self.timesteps, 10);
        let _no_grad = tch::no_grad_guard();

        let (mut q_sample, mut loss, mut posterior, mut total) = (vec![], vec![], vec![], vec![]);
        // One reverse step's bookkeeping beside the denoisers: x̃0 from the
        // logits, its top-r truncation, the posterior, the draw.
        let (mut from_logits, mut truncation, mut draw, mut step) = (vec![], vec![], vec![], vec![]);
        // The same step as the CPU sampler takes it: row by row.
        let mut rows_step = vec![];
        for rep in 0..=self.repeats {
            let (k, _) = sampler.sample(self.batch);
            let s: Vec<usize> = k.iter().map(|k| k - 1).collect();
            let mut x_k = Tensor::new();
            let t_q = time_ms(|| x_k = d.q_sample(&x0, &k));
            let model = d.log_x0_from_logits(&layout, Some(&video_logits), Some(&action_logits));
            let t_l = time_ms(|| {
                let _ = d.vlb_loss(&model, &x0, &x_k, &k, &mask).sum(Kind::Float).double_value(&[]);
            });
            let t_p = time_ms(|| {
                let _ = d.q_posterior(&model, &x_k, &k, &s).sum(Kind::Float).double_value(&[]);
            });
            let (mut log_x0, mut truncated) = (Tensor::new(), Tensor::new());
            let t_x0 = time_ms(|| log_x0 = d.log_x0_from_logits(&layout, Some(&video_logits), Some(&action_logits)));
            let t_tr = time_ms(|| truncated = vpdd_diffusion::truncate_top_r(&log_x0, 0.88));
            let post = d.q_posterior(&truncated, &x_k, &k, &s);
            let t_draw = time_ms(|| {
                let _ = vpdd_diffusion::sample_categorical(&(post + &allowed)).sum(Kind::Int64).int64_value(&[]);
            });
            let t_rows = time_ms(|| {
                let _ = d.reverse_step(&layout, &log_x0, &x_k, &k, &s, 0.88, &allowed).sum(Kind::Int64).int64_value(&[]);
            });
            if rep > 0 {
                // the first repeat warms the allocator and is dropped
                q_sample.push(t_q);
                loss.push(t_l);
                posterior.push(t_p);
                total.push(t_q + t_l + t_p);
                from_logits.push(t_x0);
                truncation.push(t_tr);
                draw.push(t_draw);
                step.push(t_x0 + t_tr + t_p + t_draw);
                rows_step.push(t_x0 + t_rows);
            }
        }
        let posterior = median(posterior);
        let rows = [
            ("q_sample", median(q_sample)),
            ("vlb_loss", median(loss)),
            ("q_posterior", posterior),
            ("total", median(total)),
            ("reverse step: x̃0 from logits", median(from_logits)),
            ("reverse step: top-r truncation", median(truncation)),
            ("reverse step: q_posterior", posterior),
            ("reverse step: draw", median(draw)),
            ("reverse step: all, tensor ops (a GPU's path)", median(step)),
            ("reverse step: all, row by row (the CPU's path)", median(rows_step)),
        ];
        println!(
            "diffusion core: batch {} × ({} video + {} action) tokens, J={}, J*={}, K={}, {} threads, median of {}",
            self.batch, self.video_tokens, self.action_tokens, self.codes, self.bins, self.timesteps, threads, self.repeats
        );
        println!("| part | ms |");
        println!("|---|---:|");
        for (name, ms) in rows {
            println!("| {name} | {ms:.1} |");
        }
        if let Some(path) = &self.json {
            let json = serde_json::json!({
                "bench": "diffusion", "batch": self.batch, "video_tokens": self.video_tokens,
                "action_tokens": self.action_tokens, "codes": self.codes, "bins": self.bins,
                "timesteps": self.timesteps, "threads": threads, "repeats": self.repeats,
                "median_ms": rows.iter().map(|(n, v)| (n.to_string(), serde_json::json!(v))).collect::<serde_json::Map<_, _>>(),
            });
            vpdd_data::atomic::write(path, serde_json::to_string_pretty(&json)?.as_bytes())?;
        }
        Ok(())
    }
}

/// The diffusion core's self-check ([`vpdd_diffusion::self_check`]), reported as a stage line.
pub fn diffusion_self_check(config: &Config) -> Result<()> {
    let start = Instant::now();
    let c = vpdd_diffusion::self_check::self_check(config).map_err(anyhow::Error::msg)?;
    eprintln!(
        "  stage diffusion core         ok: {} positions × {} classes, oracle sampling in {} steps reproduced the data ({:.2} s)",
        c.positions,
        c.classes,
        c.steps,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

#[derive(Args, Debug)]
pub struct CollectBenchArgs {
    /// Frame size.
    #[arg(long, default_value_t = 64)]
    size: u32,
    /// The centre fraction of the view kept (rendered at size / crop).
    #[arg(long, default_value_t = 0.5417)]
    crop: f64,
    /// Expert steps per process and measurement.
    #[arg(long, default_value_t = 300)]
    steps: u32,
    /// Up to this many processes in parallel.
    #[arg(long, default_value_t = 2)]
    processes: usize,
}

impl CollectBenchArgs {
    pub fn run(&self) -> Result<()> {
        ensure!(self.processes >= 1 && self.steps >= 1, "--processes and --steps must be at least 1");
        let rows = vpdd_sim::collect::bench_collect(&vpdd_sim::find_python(), self.size, self.crop, self.steps, self.processes)?;
        println!("collection at {}×{} (reach-v3, scripted expert, noise 0.2), {} cores", self.size, self.size, num_cores());
        println!("| processes | collect frames/s | render-only frames/s (limit) | render ms/frame | ratio |");
        println!("|---:|---:|---:|---:|---:|");
        for r in &rows {
            println!(
                "| {} | {:.0} | {:.0} | {:.1} | {:.2}× |",
                r.processes,
                r.collect_fps,
                r.render_fps,
                1000.0 * r.processes as f64 / r.render_fps,
                r.render_fps / r.collect_fps
            );
        }
        Ok(())
    }
}

fn num_cores() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}
