//! Token datasets at scale (issue 19): `vpdd dataset synth-tokens` writes a
//! synthetic one of any size, and `vpdd bench tokens` measures, for each
//! size, the resident memory of p_θ1's pre-training on it and how fast its
//! data path delivers clips against what a training step consumes.

use crate::bench::median;
use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;
use vpdd_config::Config;
use vpdd_data::synthetic::{write_synthetic_tokens, SyntheticTokens};
use vpdd_text::Instructions;
use vpdd_train::batches::{all_clips, draw, make_batch, open_tokens};

/// The hash a synthetic dataset's codes are tagged with when no VQ-VAE is named.
const SYNTHETIC_VQVAE: &str = "synthetic";
/// The language encoder's width the synthetic instructions stand in for (MiniLM's).
const SYNTHETIC_LANGUAGE_DIM: i64 = 384;

/// A synthetic dataset at `config`'s code grid and codebook, its episodes
/// cycling through the config's tasks and their instructions.
fn synthetic_spec(config: &Config, clips: u64, clips_per_episode: u32, vqvae_hash: &str, seed: u64) -> SyntheticTokens {
    let tasks =
        config.data.tasks.iter().map(|t| (t.clone(), vpdd_sim::tasks::instruction(t).map_or_else(|| t.clone(), str::to_string))).collect();
    SyntheticTokens {
        clips,
        clips_per_episode,
        grid: config.token_grid(),
        codebook_size: config.vqvae.codebook_size,
        frame_size: config.data.frame_size,
        clip_frames: config.data.clip_frames,
        tasks,
        vqvae_hash: vqvae_hash.into(),
        seed,
    }
}

#[derive(Args, Debug)]
pub struct SynthTokensArgs {
    /// Clips to write.
    #[arg(long)]
    clips: u64,
    /// Clips per episode (the last episode takes the rest).
    #[arg(long, default_value_t = 64)]
    clips_per_episode: u32,
    /// The config whose code grid, codebook and tasks the clips follow.
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Tag the codes as made by this VQ-VAE checkpoint, so that `vpdd pretrain
    /// --vqvae CKPT --actionless OUT` takes them (default: tagged `synthetic`).
    #[arg(long)]
    vqvae: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    out: PathBuf,
}

impl SynthTokensArgs {
    pub fn run(&self) -> Result<()> {
        ensure!(self.clips >= 1 && self.clips_per_episode >= 1, "--clips and --clips-per-episode must be at least 1");
        let config = crate::commands::load_config(&self.config)?;
        let hash = match &self.vqvae {
            Some(dir) => {
                let v = vpdd_models::vqvae::load_vqvae(dir, tch::Device::Cpu)?;
                if v.config.token_grid() != config.token_grid() || v.config.vqvae.codebook_size != config.vqvae.codebook_size {
                    bail!("the VQ-VAE in {} makes another code grid or codebook than config `{}`", dir.display(), self.config);
                }
                v.hash
            }
            None => SYNTHETIC_VQVAE.to_string(),
        };
        let start = Instant::now();
        let meta = write_synthetic_tokens(&self.out, &synthetic_spec(&config, self.clips, self.clips_per_episode, &hash, self.seed))?;
        println!(
            "wrote {} clips in {} episodes and {} shards to {} in {:.1} s",
            self.clips,
            meta.episodes.len(),
            meta.shards,
            self.out.display(),
            start.elapsed().as_secs_f64()
        );
        Ok(())
    }
}

#[derive(Args, Debug)]
pub struct TokensBench {
    /// Dataset sizes in clips, comma-separated; each is measured in a process of its own.
    #[arg(long, value_delimiter = ',', default_value = "10000,1000000")]
    clips: Vec<u64>,
    #[arg(long, default_value_t = 64)]
    clips_per_episode: u32,
    /// Pre-training steps run on each size.
    #[arg(long, default_value_t = 100)]
    steps: u64,
    /// Batches drawn to time the data path alone.
    #[arg(long, default_value_t = 200)]
    batches: usize,
    /// The config whose code grid, model and `[pretrain]` batch are measured.
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Where the synthetic datasets are written (default: a folder in the system's temp dir, removed afterwards).
    #[arg(long)]
    dir: Option<PathBuf>,
    #[arg(long)]
    json: Option<PathBuf>,
    /// One size, measured in this process on the dataset here (the parent runs one child per size).
    #[arg(long, hide = true)]
    child: Option<PathBuf>,
}

/// What one child process measured on one dataset.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct ScaleFigures {
    clips: u64,
    episodes: usize,
    /// The dataset on disk.
    bytes: u64,
    write_s: f64,
    open_s: f64,
    /// Clips per second through draw + batch assembly alone.
    data_clips_per_s: f64,
    /// Seconds per pre-training step, and the clips per second that consumes.
    step_s: f64,
    train_clips_per_s: f64,
    /// Resident memory after the training steps and its peak, MiB.
    rss_mib: f64,
    peak_rss_mib: f64,
}

/// `VmRSS` and `VmHWM` of this process, MiB.
fn resident_memory_mib() -> Result<(f64, f64)> {
    let status = std::fs::read_to_string("/proc/self/status").context("reading /proc/self/status")?;
    let field = |name: &str| -> Result<f64> {
        let line = status.lines().find(|l| l.starts_with(name)).with_context(|| format!("/proc/self/status has no {name}"))?;
        let kib: f64 = line.split_whitespace().nth(1).and_then(|v| v.parse().ok()).with_context(|| format!("unreadable {line}"))?;
        Ok(kib / 1024.0)
    };
    Ok((field("VmRSS:")?, field("VmHWM:")?))
}

fn folder_bytes(dir: &Path) -> Result<u64> {
    let mut total = 0;
    for e in std::fs::read_dir(dir).with_context(|| format!("{}: cannot list", dir.display()))? {
        total += e?.metadata()?.len();
    }
    Ok(total)
}

/// Random sentence embeddings for the instructions of `ds`'s episodes: the
/// language encoder is not what is measured, so it is left out of the process.
fn synthetic_instructions(ds: &vpdd_data::tokens::TokenDataset) -> Result<Instructions> {
    let mut table = BTreeMap::new();
    tch::manual_seed(0);
    for e in &ds.meta.episodes {
        if !table.contains_key(&e.instruction) {
            let row = Vec::<f32>::try_from(tch::Tensor::randn([SYNTHETIC_LANGUAGE_DIM], (tch::Kind::Float, tch::Device::Cpu)))?;
            table.insert(e.instruction.clone(), row);
        }
    }
    Ok(Instructions { encoder: "synthetic".into(), dim: SYNTHETIC_LANGUAGE_DIM, table })
}

impl TokensBench {
    pub fn run(&self, threads: usize) -> Result<()> {
        ensure!(self.steps >= 1 && self.batches >= 1, "--steps and --batches must be at least 1");
        let config = crate::commands::load_config(&self.config)?;
        if let Some(dir) = &self.child {
            let figures = self.measure(&config, dir)?;
            println!("{}", serde_json::to_string(&figures)?);
            return Ok(());
        }
        ensure!(!self.clips.is_empty() && self.clips.iter().all(|&n| n >= 1), "--clips must name sizes of at least 1 clip");
        let (root, remove) = match &self.dir {
            Some(d) => (d.clone(), false),
            None => (std::env::temp_dir().join(format!("vpdd-bench-tokens-{}", std::process::id())), true),
        };
        std::fs::create_dir_all(&root).with_context(|| format!("{}: cannot create", root.display()))?;
        println!(
            "p_θ1 pre-training of `{}` (batch {}) on synthetic clips of {} codes, {} steps and {} data-path batches a size, {threads} thread(s)",
            config.name,
            config.pretrain.batch_size,
            config.token_grid().iter().product::<u32>(),
            self.steps,
            self.batches
        );
        println!("| clips | episodes | on disk | write s | open s | data path clips/s | step s | clips/s a step consumes | data / train | RSS after | peak RSS |");
        println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
        let mut rows = Vec::new();
        for &clips in &self.clips {
            let dir = root.join(format!("tokens-{clips}"));
            let start = Instant::now();
            write_synthetic_tokens(&dir, &synthetic_spec(&config, clips, self.clips_per_episode, SYNTHETIC_VQVAE, 0))?;
            let write_s = start.elapsed().as_secs_f64();
            let mut f = self.child_measure(threads, &dir)?;
            f.write_s = write_s;
            println!(
                "| {} | {} | {:.0} MiB | {:.1} | {:.2} | {:.0} | {:.2} | {:.1} | {:.0}× | {:.0} MiB | {:.0} MiB |",
                f.clips,
                f.episodes,
                f.bytes as f64 / (1 << 20) as f64,
                f.write_s,
                f.open_s,
                f.data_clips_per_s,
                f.step_s,
                f.train_clips_per_s,
                f.data_clips_per_s / f.train_clips_per_s,
                f.rss_mib,
                f.peak_rss_mib
            );
            std::fs::remove_dir_all(&dir).with_context(|| format!("{}: cannot remove", dir.display()))?;
            rows.push(f);
        }
        if let (Some(first), Some(last)) = (rows.first(), rows.last()) {
            if rows.len() > 1 {
                println!(
                    "peak RSS on {} clips is {:.3}× that on {} clips (after the steps: {:.3}×)",
                    last.clips,
                    last.peak_rss_mib / first.peak_rss_mib,
                    first.clips,
                    last.rss_mib / first.rss_mib
                );
            }
        }
        if remove {
            let _ = std::fs::remove_dir_all(&root);
        }
        if let Some(path) = &self.json {
            let json = serde_json::json!({ "config": config.name, "threads": threads, "steps": self.steps, "rows": rows });
            vpdd_data::atomic::write(path, serde_json::to_string_pretty(&json)?.as_bytes())?;
        }
        Ok(())
    }

    /// Runs this bench on `dir` in a child process, so that its resident memory is that dataset's alone.
    fn child_measure(&self, threads: usize, dir: &Path) -> Result<ScaleFigures> {
        let exe = std::env::current_exe().context("locating the vpdd binary")?;
        let mut cmd = std::process::Command::new(exe);
        cmd.args(["--threads", &threads.to_string()]);
        for s in crate::commands::sets() {
            cmd.args(["--set", &s.to_string()]);
        }
        cmd.args(["bench", "tokens", "--config", &self.config, "--steps", &self.steps.to_string()]);
        cmd.args(["--batches", &self.batches.to_string(), "--child"]).arg(dir);
        let out = cmd.stderr(std::process::Stdio::inherit()).output().context("running the measuring child")?;
        if !out.status.success() {
            bail!("the measuring child on {} failed ({})", dir.display(), out.status);
        }
        let text = String::from_utf8_lossy(&out.stdout);
        let line = text.lines().last().context("the measuring child printed nothing")?;
        serde_json::from_str(line).with_context(|| format!("the measuring child printed {line:?}"))
    }

    /// The child's work: open `dir`, time the data path, pre-train, read its own memory.
    fn measure(&self, config: &Config, dir: &Path) -> Result<ScaleFigures> {
        let start = Instant::now();
        let datasets = open_tokens(&[dir.to_path_buf()], None)?;
        let items = all_clips(&datasets, None)?;
        let open_s = start.elapsed().as_secs_f64();
        let instructions = synthetic_instructions(&datasets[0])?;
        let b = config.pretrain.batch_size as usize;
        let gap = config.data.future_gap as usize;
        let mut times = Vec::new();
        for _ in 0..self.batches {
            let t = Instant::now();
            make_batch(&datasets, &draw(&items, b), &instructions, gap, 0, &[], None, tch::Device::Cpu)?;
            times.push(t.elapsed().as_secs_f64());
        }
        let data_clips_per_s = b as f64 / median(times);
        let (clips, episodes) = (items.len() as u64, datasets[0].len());
        drop((datasets, items));

        let mut c = config.clone();
        c.device = vpdd_config::Device::Cpu;
        c.pretrain.steps = self.steps;
        c.pretrain.checkpoint_every = self.steps;
        let out = dir.with_extension("pretrain");
        let _ = std::fs::remove_dir_all(&out);
        let opts = vpdd_train::pretrain::PretrainOptions {
            tokens: vec![dir.to_path_buf()],
            out: out.clone(),
            config: c.clone(),
            instructions,
            resume: false,
            progress: false,
        };
        tch::manual_seed(0);
        let codebook = tch::Tensor::randn([c.vqvae.codebook_size as i64, c.vqvae.code_dim as i64], (tch::Kind::Float, tch::Device::Cpu));
        let start = Instant::now();
        vpdd_train::pretrain::pretrain_on(&opts, &codebook, SYNTHETIC_VQVAE, Path::new(SYNTHETIC_VQVAE))?;
        let step_s = start.elapsed().as_secs_f64() / self.steps as f64;
        let (rss_mib, peak_rss_mib) = resident_memory_mib()?;
        std::fs::remove_dir_all(&out).with_context(|| format!("{}: cannot remove", out.display()))?;
        Ok(ScaleFigures {
            clips,
            episodes,
            bytes: folder_bytes(dir)?,
            write_s: 0.0,
            open_s,
            data_clips_per_s,
            step_s,
            train_clips_per_s: b as f64 / step_s,
            rss_mib,
            peak_rss_mib,
        })
    }
}
