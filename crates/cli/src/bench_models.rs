//! Benchmarks of the networks: step times and throughput at each preset's sizes, on random inputs.

use crate::bench::{median, timed_after_warmup};
use anyhow::{ensure, Result};
use clap::Args;
use serde::Serialize;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};
use vpdd_config::{Config, Precision};
use vpdd_models::VqVae;

/// One measured figure: the median of `repeats` after a warm-up.
#[derive(Debug, Clone, Serialize)]
pub struct Figure {
    pub preset: String,
    pub what: String,
    /// What the matrix products ran in (`f32` or `bf16`).
    pub precision: String,
    pub batch: i64,
    pub median: f64,
    pub unit: &'static str,
    pub threads: usize,
    pub repeats: usize,
}

impl Figure {
    /// A figure of a network at `config`'s sizes and precision.
    fn of(config: &Config, what: String, batch: i64, median: f64, unit: &'static str, threads: usize, repeats: usize) -> Figure {
        Figure { preset: config.name.clone(), what, precision: precision_name(config.precision), batch, median, unit, threads, repeats }
    }
}

pub fn print_figures(title: &str, figures: &[Figure]) {
    println!("{title}");
    println!("| preset | what | precision | batch | median | unit | threads | repeats |");
    println!("|---|---|---|---:|---:|---|---:|---:|");
    for f in figures {
        println!(
            "| {} | {} | {} | {} | {:.1} | {} | {} | {} |",
            f.preset, f.what, f.precision, f.batch, f.median, f.unit, f.threads, f.repeats
        );
    }
}

pub fn write_json(path: &std::path::Path, figures: &[Figure]) -> Result<()> {
    Ok(vpdd_data::atomic::write(path, serde_json::to_string_pretty(figures)?.as_bytes())?)
}

fn precision_name(p: Precision) -> String {
    serde_json::to_value(p).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default()
}

/// `config` once per precision, in the order given.
fn in_each_precision(config: &Config, precisions: &[Precision]) -> Vec<Config> {
    precisions.iter().map(|&precision| Config { precision, ..config.clone() }).collect()
}

#[derive(Args, Debug)]
pub struct VqVaeBench {
    /// Presets (or config files) to measure.
    #[arg(long, value_delimiter = ',', default_value = "tiny,paper")]
    presets: Vec<String>,
    /// Training batches that replace a config's own, as NAME=BATCH by the
    /// config's name (the paper's batch does not fit a CPU's time).
    #[arg(long, value_delimiter = ',', default_value = "paper=1", value_parser = parse_batch)]
    batch: Vec<(String, i64)>,
    /// Clips per encoder call.
    #[arg(long, default_value_t = 16)]
    encode_batch: i64,
    /// Precisions of the matrix products, each measured in the same run.
    #[arg(long, value_delimiter = ',', default_value = "f32,bf16", value_parser = parse_precision)]
    precisions: Vec<Precision>,
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Also write the figures as JSON here.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
}

/// Train-step time (ms) and encode throughput (clips/s) of the VQ-VAE of `config`.
pub fn bench_vqvae(config: &Config, batch: i64, encode_batch: i64, repeats: usize, threads: usize) -> Result<Vec<Figure>> {
    ensure!(repeats >= 1 && batch >= 1 && encode_batch >= 1, "repeats and batches must be at least 1");
    let _precision = vpdd_models::precision::products_in(config.precision);
    let dev = vpdd_models::vqvae::device(config);
    let vs = nn::VarStore::new(dev);
    let mut model = VqVae::new(&vs.root(), config);
    let mut opt = nn::Adam::default().build(&vs, config.vqvae.lr)?;
    let (f, s) = (config.data.clip_frames as i64, config.data.frame_size as i64);
    let clips = |b: i64| Tensor::rand([b, 3, f, s, s], (Kind::Float, dev)) - 0.5;
    let x = clips(batch);
    let step = timed_after_warmup(repeats, || {
        let out = model.forward(&x, true)?;
        opt.backward_step(&out.loss);
        let _ = out.loss.double_value(&[]);
        Ok(())
    })?;
    let x = clips(encode_batch);
    let _guard = tch::no_grad_guard();
    let enc: Vec<f64> = timed_after_warmup(repeats, || {
        let _ = model.encode(&x)?.sum(Kind::Int64).int64_value(&[]);
        Ok(())
    })?
    .into_iter()
    .map(|ms| encode_batch as f64 / (ms / 1e3))
    .collect();
    let fig = |what: &str, batch, median, unit| Figure::of(config, what.into(), batch, median, unit, threads, repeats);
    Ok(vec![fig("vqvae train step", batch, self::median(step), "ms"), fig("vqvae encode", encode_batch, self::median(enc), "clips/s")])
}

impl VqVaeBench {
    pub fn run(&self, threads: usize) -> Result<()> {
        let figures = per_preset_and_precision(&self.presets, &self.precisions, |config| {
            bench_vqvae(config, batch_of(&self.batch, config, config.vqvae.batch_size), self.encode_batch, self.repeats, threads)
        })?;
        print_figures(&format!("VQ-VAE (random clips, device {:?})", Device::cuda_if_available()), &figures);
        if let Some(path) = &self.json {
            write_json(path, &figures)?;
        }
        Ok(())
    }
}

/// Median times (ms) on random batches of `batch`: p_θ1's train step, p_θ2's
/// train step, and of the latter the frozen p_θ1's forward and the whole loss
/// without its backward pass.
fn train_step_times(config: &Config, batch: i64, repeats: usize) -> Result<(f64, f64, f64, f64)> {
    use vpdd_train::finetune::action_loss;
    use vpdd_train::pretrain::{diffusion_of, video_loss};
    let _precision = vpdd_models::precision::products_in(config.precision);
    let dev = vpdd_models::vqvae::device(config);
    let (j, l) = (config.vqvae.codebook_size as i64, config.tokens_per_clip() as i64);
    let a = config.action_tokens() as i64;
    let codebook = Tensor::randn([j, config.vqvae.code_dim as i64], (Kind::Float, dev));
    let d = diffusion_of(config);
    let ids = |n: i64, hi: i64| Tensor::randint(hi, [batch, n], (Kind::Int64, dev));
    let (history, future, bins) = (ids(l, j), ids(l, j), ids(a, config.actions.bins as i64));
    let lang = Tensor::randn([batch, 8], (Kind::Float, dev));
    let mut video_vs = nn::VarStore::new(dev);
    let video = vpdd_models::VideoDenoiser::new(&video_vs.root(), config, &codebook, 8);
    let action_vs = nn::VarStore::new(dev);
    let proprio_dims = vpdd_policy::policy::meta_world_proprio_dims(config);
    let action = vpdd_models::ActionDenoiser::new(&action_vs.root(), config, video.width(), 8, proprio_dims);
    let robot = vpdd_train::batches::Batch {
        history: history.shallow_clone(),
        future: future.shallow_clone(),
        language: lang.shallow_clone(),
        actions: Some(bins.shallow_clone()),
        proprio: (proprio_dims > 0).then(|| Tensor::randn([batch, proprio_dims], (Kind::Float, dev))),
        frame: action.takes_frames().then(|| {
            let s = config.data.frame_size as i64;
            Tensor::rand([batch, 3, config.data.views() as i64 * s, s], (Kind::Float, dev))
        }),
        proprio_kept: None,
    };
    let k: Vec<usize> = (0..batch as usize).map(|i| 1 + (i * 37) % d.timesteps()).collect();
    let timed = |vs: &nn::VarStore, loss: &dyn Fn() -> Tensor| -> Result<f64> {
        let mut opt = nn::Adam::default().build(vs, 1e-4)?;
        let t = timed_after_warmup(repeats, || {
            let l = loss().mean(Kind::Float);
            opt.backward_step(&l);
            let _ = l.double_value(&[]);
            Ok(())
        })?;
        Ok(median(t))
    };
    let p1 = timed(&video_vs, &|| video_loss(&video, &d, &history, &future, &lang, &k).0.vlb)?;
    video_vs.freeze();
    let p2_loss = || action_loss(&video, &action, &d, &robot, &k).0.vlb;
    let p2 = timed(&action_vs, &p2_loss)?;
    // The fine-tuning loss's own call: p_θ1's hidden states on a noisy future, without gradients.
    let x_k = d.q_sample(&future, &k);
    let kt = vpdd_diffusion::steps_tensor(&k, dev);
    let frozen = timed_after_warmup(repeats, || {
        let (z, _) = tch::no_grad(|| video.hidden(&history, &x_k, &kt, &lang));
        let _ = z.sum(Kind::Float).double_value(&[]);
        Ok(())
    })?;
    let forward = timed_after_warmup(repeats, || {
        let _ = p2_loss().mean(Kind::Float).double_value(&[]);
        Ok(())
    })?;
    Ok((p1, p2, median(frozen), median(forward)))
}

/// Train-step times (ms) of p_θ1 and p_θ2, and per-action latency (ms) of the
/// policy at `latency_steps` reverse steps each, at `config`'s sizes; for
/// each of `decision_batches` above 1, the latency of one decision for that
/// many histories at once (as the evaluation batches its episodes), with
/// where its time went.
pub fn bench_denoisers(
    config: &Config,
    batch: i64,
    repeats: usize,
    latency_steps: &[usize],
    decision_batches: &[usize],
    threads: usize,
) -> Result<Vec<Figure>> {
    ensure!(repeats >= 1 && batch >= 1, "repeats and batch must be at least 1");
    ensure!(decision_batches.iter().all(|&b| b >= 1), "decision batches must be at least 1");
    let (p1, p2, frozen, forward) = train_step_times(config, batch, repeats)?;
    let fig = |what, batch, median, unit, repeats| Figure::of(config, what, batch, median, unit, threads, repeats);
    let mut figures = vec![
        fig("p_θ1 train step".into(), batch, p1, "ms", repeats),
        fig("p_θ2 train step".into(), batch, p2, "ms", repeats),
        fig("p_θ2 train step: frozen p_θ1's forward".into(), batch, frozen, "ms", repeats),
        fig("p_θ2 train step: the loss, before its backward pass".into(), batch, forward, "ms", repeats),
    ];
    let mut policy = vpdd_policy::Policy::random(config, &["bench"])?;
    let clip = config.data.clip_frames as usize * config.data.frame_bytes();
    let history = vec![vec![128u8; clip]];
    let state = vec![vec![0.0f32; policy.proprio_dims()]];
    for &steps in latency_steps {
        policy.steps = steps.min(config.diffusion.timesteps as usize);
        // The full sampler at the paper's sizes takes a minute per action: fewer repeats there.
        let reps = if steps >= 50 { repeats.min(2) } else { repeats };
        let t = timed_after_warmup(reps, || policy.act(&history, &state, &["bench"]).map(drop))?;
        figures.push(fig(format!("per-action latency, {} reverse steps", policy.steps), 1, median(t), "ms", reps));
        for &b in decision_batches.iter().filter(|&&b| b > 1) {
            let (histories, states) = (vec![history[0].clone(); b], vec![state[0].clone(); b]);
            let mut times = Vec::new();
            timed_after_warmup(reps, || {
                times.push(policy.act_timed(&histories, &states, &vec!["bench"; b])?.1);
                Ok(())
            })?;
            // The warm-up's times are dropped, as the total's are.
            let times = &times[1..];
            let part = |f: fn(&vpdd_policy::policy::DecisionTimes) -> f64| median(times.iter().map(f).collect());
            let what = |part: &str| format!("decision of {b}, {} reverse steps: {part}", policy.steps);
            for (name, value) in [
                ("total", part(|t| t.total_ms)),
                ("VQ-VAE encoding and inputs", part(|t| t.encode_ms)),
                ("shared embeddings, once", part(|t| t.shared_ms)),
                ("p_θ1 forwards", part(|t| t.video_ms)),
                ("p_θ2 forwards", part(|t| t.action_ms)),
                ("sampler bookkeeping", part(|t| t.bookkeeping_ms)),
            ] {
                figures.push(fig(what(name), b as i64, value, "ms", reps));
            }
        }
    }
    Ok(figures)
}

#[derive(Args, Debug)]
pub struct DenoiserBench {
    /// Presets (or config files) to measure.
    #[arg(long, value_delimiter = ',', default_value = "tiny,paper")]
    presets: Vec<String>,
    /// Training batches that replace a config's pre-training batch, as
    /// NAME=BATCH by the config's name.
    #[arg(long, value_delimiter = ',', default_value = "paper=1", value_parser = parse_batch)]
    batch: Vec<(String, i64)>,
    /// Reverse steps at which the per-action latency is measured (K is capped at the config's).
    #[arg(long, value_delimiter = ',', default_value = "100,10")]
    latency_steps: Vec<usize>,
    /// Histories per batched decision, beside the batch of 1 (the
    /// evaluation decides for all its parallel episodes at once), each with
    /// its time split into VQ-VAE encoding, shared embeddings, p_θ1, p_θ2 and
    /// the sampler's bookkeeping.
    #[arg(long, value_delimiter = ',', default_value = "20")]
    decision_batch: Vec<usize>,
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Precisions of the matrix products, each measured in the same run.
    #[arg(long, value_delimiter = ',', default_value = "f32,bf16", value_parser = parse_precision)]
    precisions: Vec<Precision>,
    #[arg(long)]
    json: Option<std::path::PathBuf>,
}

/// `bench` on every preset (or config file) of `presets`, once per precision.
fn per_preset_and_precision(
    presets: &[String],
    precisions: &[Precision],
    bench: impl Fn(&Config) -> Result<Vec<Figure>>,
) -> Result<Vec<Figure>> {
    let mut figures = Vec::new();
    for p in presets {
        for config in in_each_precision(&crate::commands::load_config(p)?, precisions) {
            figures.extend(bench(&config)?);
        }
    }
    Ok(figures)
}

/// `NAME=BATCH`, a training batch for the config named NAME.
fn parse_batch(s: &str) -> Result<(String, i64), String> {
    let (name, batch) = s.split_once('=').ok_or_else(|| format!("`{s}` is not NAME=BATCH"))?;
    match batch.parse::<i64>() {
        Ok(b) if b >= 1 => Ok((name.to_string(), b)),
        _ => Err(format!("`{batch}` in `{s}` is not a batch of at least 1")),
    }
}

/// The batch `overrides` give `config`, else its own `batch`.
fn batch_of(overrides: &[(String, i64)], config: &Config, batch: u32) -> i64 {
    overrides.iter().find(|(name, _)| *name == config.name).map_or(batch as i64, |o| o.1)
}

fn parse_precision(s: &str) -> Result<Precision, String> {
    serde_json::from_value(serde_json::Value::String(s.into())).map_err(|_| format!("`{s}` is not a precision (f32 or bf16)"))
}

impl DenoiserBench {
    pub fn run(&self, threads: usize) -> Result<()> {
        let figures = per_preset_and_precision(&self.presets, &self.precisions, |config| {
            bench_denoisers(
                config,
                batch_of(&self.batch, config, config.pretrain.batch_size),
                self.repeats,
                &self.latency_steps,
                &self.decision_batch,
                threads,
            )
        })?;
        print_figures("p_θ1 / p_θ2 and the policy (random weights)", &figures);
        if let Some(path) = &self.json {
            write_json(path, &figures)?;
        }
        Ok(())
    }
}

#[derive(Args, Debug)]
pub struct SuiteBench {
    /// Presets (or config files) to measure.
    #[arg(long, value_delimiter = ',', default_value = "tiny,paper")]
    presets: Vec<String>,
    /// Training batches that replace a config's own (VQ-VAE and pre-training
    /// alike), as NAME=BATCH by the config's name.
    #[arg(long, value_delimiter = ',', default_value = "paper=1", value_parser = parse_batch)]
    batch: Vec<(String, i64)>,
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Where the figures go as JSON.
    #[arg(long, default_value = "bench.json")]
    json: std::path::PathBuf,
}

impl SuiteBench {
    pub fn run(&self, threads: usize) -> Result<()> {
        let mut figures = Vec::new();
        for p in &self.presets {
            let config = crate::commands::load_config(p)?;
            let vq_batch = batch_of(&self.batch, &config, config.vqvae.batch_size);
            let batch = batch_of(&self.batch, &config, config.pretrain.batch_size);
            for config in in_each_precision(&config, &[Precision::F32, Precision::Bf16]) {
                figures.extend(bench_vqvae(&config, vq_batch, 16, self.repeats, threads)?);
                figures.extend(bench_denoisers(&config, batch, self.repeats, &[config.diffusion.timesteps as usize, 10], &[], threads)?);
            }
            eprintln!("bench: {} done", config.name);
        }
        let data = crate::commands::load_config(&self.presets[0])?.data;
        let size = data.frame_size;
        for r in vpdd_sim::collect::bench_collect(&vpdd_sim::find_python(), size, data.view_crop, 200, 1)? {
            figures.push(Figure {
                preset: format!("{size}×{size}"),
                what: format!("simulator frames/s, {} process (expert collection)", r.processes),
                precision: "-".into(),
                batch: 1,
                median: r.collect_fps,
                unit: "frames/s",
                threads,
                repeats: 1,
            });
        }
        print_figures("vpdd bench suite", &figures);
        write_json(&self.json, &figures)?;
        println!("wrote {}", self.json.display());
        Ok(())
    }
}
