//! `vpdd serve` (a trained policy behind HTTP + JSON) and `vpdd bench serve`
//! (its latency through a real socket, beside the policy's own).

use crate::bench::{median, time_ms};
use crate::stages::PolicyArgs;
use anyhow::{ensure, Context, Result};
use clap::Args;
use serde::Serialize;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;
use vpdd_policy::Policy;
use vpdd_serve::{frame_base64, load, ActRequest, ServeOptions};

#[derive(Args, Debug)]
pub struct ServeArgs {
    #[command(flatten)]
    policy: PolicyArgs,
    /// Where to listen. Localhost by default; another address opens the policy to the network.
    #[arg(long, default_value = "127.0.0.1:8000")]
    listen: SocketAddr,
    #[command(flatten)]
    batching: BatchingArgs,
}

#[derive(Args, Debug, Clone)]
struct BatchingArgs {
    /// Most requests answered by one reverse process.
    #[arg(long, default_value_t = 16)]
    max_batch: usize,
    /// Milliseconds the first queued request waits for others to join its batch (0: a batch is
    /// what queued while the last one ran).
    #[arg(long, default_value_t = 0)]
    window_ms: u64,
}

impl BatchingArgs {
    fn options(&self, listen: SocketAddr) -> ServeOptions {
        ServeOptions { listen, max_batch: self.max_batch, window: Duration::from_millis(self.window_ms) }
    }
}

/// The instructions of the config's tasks: what the served policy answers.
fn task_instructions(config: &vpdd_config::Config) -> Result<Vec<&'static str>> {
    vpdd_sim::tasks::expand(&config.data.tasks)
        .map_err(anyhow::Error::msg)?
        .iter()
        .map(|t| vpdd_sim::tasks::instruction(t).with_context(|| format!("no instruction for {t}")))
        .collect()
}

impl ServeArgs {
    pub fn run(self) -> Result<()> {
        let config = crate::commands::load_config(self.policy.config_name())?;
        let texts = task_instructions(&config)?;
        let policy = self.policy.clone();
        let server = vpdd_serve::spawn(move || policy.load(&texts), &self.batching.options(self.listen))?;
        let s = server.spec();
        eprintln!(
            "vpdd serve: listening on http://{} (GET /health, POST /act): {}×{} frames of {}, {} per clip, {} reverse steps, tasks {}",
            server.addr(),
            s.frame_size,
            s.frame_size,
            s.cameras.join(" + "),
            s.clip_frames,
            s.steps,
            s.tasks.keys().cloned().collect::<Vec<_>>().join(", ")
        );
        server.wait()
    }
}

#[derive(Args, Debug)]
pub struct ServeBench {
    /// A config file or preset: the networks' sizes (random weights; latency does not depend on them).
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Concurrent clients of the load test.
    #[arg(long, default_value_t = 8)]
    clients: usize,
    /// Requests each client sends, one after another.
    #[arg(long, default_value_t = 10)]
    requests: usize,
    #[command(flatten)]
    batching: BatchingArgs,
    /// Also write the figures as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Serialize)]
struct ServeFigures {
    config: String,
    threads: usize,
    /// Policy::act on one history in this process, median of the same number of calls.
    direct_ms: f64,
    /// One client, one request at a time.
    single: load::LoadReport,
    /// `clients` at once.
    concurrent: load::LoadReport,
}

impl ServeBench {
    pub fn run(&self, threads: usize) -> Result<()> {
        ensure!(self.clients >= 1 && self.requests >= 1, "--clients and --requests must be at least 1");
        let config = crate::commands::load_config(&self.config)?;
        let texts = task_instructions(&config)?;
        let c = config.clone();
        let server_texts = texts.clone();
        let server =
            vpdd_serve::spawn(move || Policy::random(&c, &server_texts), &self.batching.options(SocketAddr::from(([127, 0, 0, 1], 0))))?;
        let s = server.spec().clone();
        let frame = vec![128u8; s.frame_bytes()];
        let request = ActRequest {
            instruction: texts[0].into(),
            frames: vec![frame_base64(&frame); s.clip_frames as usize],
            proprio: (s.proprio_dims > 0).then(|| vec![0.0; s.proprio_dims]),
        };
        // The policy's own latency in this process, interleaved with single
        // requests through the server so that both see the same machine.
        let direct = Policy::random(&config, &texts)?;
        let clip = vec![128u8; frame.len() * s.clip_frames as usize];
        let proprio = vec![vec![0.0f32; s.proprio_dims]];
        direct.act(std::slice::from_ref(&clip), &proprio, &texts[..1])?;
        load::act(server.addr(), &request)?; // warm-up
        let rounds = self.requests.max(3);
        let mut direct_times = Vec::with_capacity(rounds);
        let mut singles = Vec::with_capacity(rounds);
        for _ in 0..rounds {
            direct_times.push(time_ms(|| drop(direct.act(std::slice::from_ref(&clip), &proprio, &texts[..1]))));
            singles.push(load::load_test(server.addr(), 1, 1, &request)?);
        }
        drop(direct);
        let direct_ms = median(direct_times);
        let single = load::LoadReport::merged(&singles);
        let concurrent = load::load_test(server.addr(), self.clients, self.requests, &request)?;
        server.stop()?;
        let f = ServeFigures { config: config.name.clone(), threads, direct_ms, single, concurrent };
        println!("`vpdd bench serve`, config `{}`, {threads} threads, random weights, through 127.0.0.1", f.config);
        println!(
            "policy alone (Policy::act, one history, median): {:.1} ms; one client through the server adds {:.1} ms at p50",
            f.direct_ms,
            f.single.client_ms.p50 - f.direct_ms
        );
        println!("| clients | requests | client p50 | p90 | p99 | policy p50 | queue p50 | overhead p50 | overhead p99 | mean batch | answers/s |");
        println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
        for r in [&f.single, &f.concurrent] {
            println!(
                "| {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} | {:.2} | {:.2} | {:.1} |",
                r.clients,
                r.clients * r.requests_per_client,
                r.client_ms.p50,
                r.client_ms.p90,
                r.client_ms.p99,
                r.policy_ms.p50,
                r.queue_ms.p50,
                r.overhead_ms.p50,
                r.overhead_ms.p99,
                r.mean_batch,
                r.answers_per_second
            );
        }
        if let Some(path) = &self.json {
            vpdd_data::atomic::write(path, serde_json::to_string_pretty(&f)?.as_bytes())?;
        }
        Ok(())
    }
}
