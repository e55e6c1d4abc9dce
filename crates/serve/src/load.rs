//! A client of the server over a real socket: single calls, and the load
//! test of `vpdd bench serve` (N concurrent clients, M requests each).

use crate::{ActAnswer, ActRequest};
use anyhow::{Context, Result};
use serde::Serialize;
use std::net::SocketAddr;
use std::time::Instant;

fn agent() -> ureq::Agent {
    // 4xx answers are answers here: the caller reads their status and body.
    ureq::Agent::config_builder().http_status_as_error(false).build().into()
}

/// Status and JSON body of `GET /health`.
pub fn health(addr: SocketAddr) -> Result<(u16, serde_json::Value)> {
    let mut r = agent().get(&format!("http://{addr}/health")).call().with_context(|| format!("GET http://{addr}/health"))?;
    let status = r.status().as_u16();
    Ok((status, serde_json::from_str(&r.body_mut().read_to_string()?).context("/health: not JSON")?))
}

/// Status and JSON body of `POST /act` with `body` sent as it is.
pub fn post_raw(addr: SocketAddr, path: &str, body: &str) -> Result<(u16, serde_json::Value)> {
    let mut r = agent()
        .post(&format!("http://{addr}{path}"))
        .header("Content-Type", "application/json")
        .send(body)
        .with_context(|| format!("POST http://{addr}{path}"))?;
    let status = r.status().as_u16();
    let text = r.body_mut().read_to_string()?;
    Ok((status, serde_json::from_str(&text).with_context(|| format!("{path}: the answer is not JSON: {text}"))?))
}

/// The answer to one `/act` request, an error for any other status.
pub fn act(addr: SocketAddr, request: &ActRequest) -> Result<ActAnswer> {
    let (status, body) = post_raw(addr, "/act", &serde_json::to_string(request)?)?;
    anyhow::ensure!(status == 200, "/act answered {status}: {body}");
    Ok(serde_json::from_value(body)?)
}

/// Percentiles of a set of latencies, in milliseconds.
#[derive(Debug, Clone, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
}

impl Percentiles {
    /// Nearest-rank percentiles of `v` (not empty).
    pub fn of(v: &[f64]) -> Self {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let at = |q: f64| s[((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
        Self { p50: at(0.5), p90: at(0.9), p99: at(0.99), max: *s.last().expect("not empty") }
    }
}

/// What N clients × M requests measured.
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    pub clients: usize,
    pub requests_per_client: usize,
    /// Seen by the clients: request sent to answer parsed.
    pub client_ms: Percentiles,
    /// The reverse process of the answer's batch (the server's `latency_ms.policy`).
    pub policy_ms: Percentiles,
    /// Waiting for the batch to start (the previous batch, the window).
    pub queue_ms: Percentiles,
    /// Client time beyond the queue wait and the batch's reverse process:
    /// HTTP, JSON, base64 and the checks.
    pub overhead_ms: Percentiles,
    pub mean_batch: f64,
    pub answers_per_second: f64,
    /// Every answer with its client time.
    #[serde(skip)]
    pub answers: Vec<(f64, ActAnswer)>,
}

/// `clients` threads each send `requests` copies of `request` one after
/// another; every answer must be 200.
pub fn load_test(addr: SocketAddr, clients: usize, requests: usize, request: &ActRequest) -> Result<LoadReport> {
    let body = serde_json::to_string(request)?;
    let start = Instant::now();
    let per_client: Vec<Result<Vec<(f64, ActAnswer)>>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..clients)
            .map(|_| {
                s.spawn(|| {
                    (0..requests)
                        .map(|_| {
                            let t = Instant::now();
                            let (status, v) = post_raw(addr, "/act", &body)?;
                            let ms = t.elapsed().as_secs_f64() * 1e3;
                            anyhow::ensure!(status == 200, "/act answered {status}: {v}");
                            Ok((ms, serde_json::from_value(v)?))
                        })
                        .collect()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("a client thread panicked")).collect()
    });
    let seconds = start.elapsed().as_secs_f64();
    let all: Vec<(f64, ActAnswer)> = per_client.into_iter().collect::<Result<Vec<_>>>()?.into_iter().flatten().collect();
    Ok(LoadReport::of(clients, requests, all, seconds))
}

impl LoadReport {
    /// The figures of `answers` (each with its client time in ms), `seconds` of wall time in all.
    fn of(clients: usize, requests: usize, answers: Vec<(f64, ActAnswer)>, seconds: f64) -> Self {
        let of = |f: &dyn Fn(&(f64, ActAnswer)) -> f64| Percentiles::of(&answers.iter().map(f).collect::<Vec<_>>());
        LoadReport {
            clients,
            requests_per_client: requests,
            client_ms: of(&|(ms, _)| *ms),
            policy_ms: of(&|(_, a)| a.latency_ms.policy),
            queue_ms: of(&|(_, a)| a.latency_ms.queue),
            overhead_ms: of(&|(ms, a)| ms - a.latency_ms.queue - a.latency_ms.policy),
            mean_batch: answers.iter().map(|(_, a)| a.batch as f64).sum::<f64>() / answers.len() as f64,
            answers_per_second: answers.len() as f64 / seconds,
            answers,
        }
    }

    /// One report of single-client runs made one after another (interleaved with other work).
    pub fn merged(runs: &[LoadReport]) -> Self {
        let answers: Vec<(f64, ActAnswer)> = runs.iter().flat_map(|r| r.answers.clone()).collect();
        let seconds = runs.iter().map(|r| r.answers.len() as f64 / r.answers_per_second).sum();
        Self::of(1, answers.len(), answers, seconds)
    }
}
