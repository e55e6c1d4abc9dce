//! A trained policy behind HTTP + JSON, for a control loop in any language.
//!
//! Protocol (HTTP/1.1, JSON bodies, errors as `{"error": "…"}` with a 4xx status):
//!
//! - `GET /health` → `{"status": "ok", "frame_size", "clip_frames",
//!   "proprio_dims", "action_dims", "horizon", "execute", "steps",
//!   "instructions": […], "requests", "errors", "batches", "largest_batch"}`.
//! - `POST /act` with `{"instruction": "…", "frames": ["<base64>", …],
//!   "proprio": [x, y, z, gripper]}`: up to `clip_frames` frames, oldest
//!   first, each `frame_size² × 3` raw RGB bytes (row-major, top row first;
//!   with several `cameras`, their views stacked top to bottom, so
//!   `views · frame_size² × 3`), base64; fewer frames are filled in front (`data.history_fill`: black, or the oldest frame repeated) as at an episode's start.
//!   `proprio` only for a policy that takes it. Answer: `{"action": […],
//!   "plan": [[…], …], "batch": n, "latency_ms": {"queue", "policy", "total"}}`:
//!   the action to execute now, the H planned ones (a client executes
//!   `execute` of them before asking again), how many requests shared the
//!   reverse process, and where the time went.
//!
//! Requests that arrive while the policy works are answered together: one
//! worker thread owns the networks and runs one batched reverse process for
//! everything queued (up to `max_batch`, waiting at most `window` after the
//! first), so N clients cost about one decision each round, not N.

use anyhow::{Context, Result};
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use base64::Engine;
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};
use vpdd_config::HistoryFill;
use vpdd_policy::Policy;

pub mod load;

/// How the server listens and batches.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Where to listen; port 0 picks a free one ([`RunningServer::addr`] tells which).
    pub listen: SocketAddr,
    /// Most requests answered by one reverse process.
    pub max_batch: usize,
    /// How long the first queued request waits for others to join its batch
    /// (zero: a batch is what queued while the last one ran, and a lone
    /// client waits for nothing).
    pub window: Duration,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self { listen: SocketAddr::from(([127, 0, 0, 1], 8000)), max_batch: 16, window: Duration::ZERO }
    }
}

/// A request to `/act`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActRequest {
    pub instruction: String,
    /// Base64 of raw RGB frames, oldest first.
    pub frames: Vec<String>,
    #[serde(default)]
    pub proprio: Option<Vec<f32>>,
}

/// Where one answer's time went, in milliseconds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Latency {
    /// From the request's arrival to the start of its batch's reverse process.
    pub queue: f64,
    /// The batch's reverse process (the VQ-VAE encoding, both networks, decoding).
    pub policy: f64,
    /// From arrival to the answer being ready (parsing and checks included).
    pub total: f64,
}

/// The answer to `/act`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ActAnswer {
    pub action: Vec<f32>,
    pub plan: Vec<Vec<f32>>,
    pub batch: usize,
    pub latency_ms: Latency,
}

/// What requests must match: read off the policy once, before serving.
#[derive(Debug, Clone, Serialize)]
pub struct PolicySpec {
    pub frame_size: u32,
    pub clip_frames: u32,
    pub proprio_dims: usize,
    pub action_dims: u32,
    pub horizon: u32,
    pub execute: u32,
    pub steps: usize,
    pub instructions: Vec<String>,
    /// The config's Meta-World tasks and their instructions, for clients that drive them.
    pub tasks: std::collections::BTreeMap<String, String>,
    /// How frames must be rendered: the camera and the centre fraction kept.
    pub camera: String,
    /// Every camera of a frame, `camera` first; a frame is their views
    /// stacked top to bottom, `(views · frame_size) × frame_size × 3` bytes.
    pub cameras: Vec<String>,
    pub view_crop: f64,
    /// What stands before the first frame when a request gives fewer than
    /// `clip_frames` (at an episode's start): black frames or the oldest
    /// given frame repeated, as the policy was trained.
    pub history_fill: HistoryFill,
}

impl PolicySpec {
    pub fn of(p: &Policy) -> Self {
        let d = &p.config.data;
        Self {
            frame_size: d.frame_size,
            clip_frames: d.clip_frames,
            proprio_dims: p.proprio_dims(),
            action_dims: p.config.action_dims(),
            horizon: p.config.actions.horizon,
            execute: p.config.eval.execute,
            steps: p.steps,
            instructions: p.instructions.table.keys().cloned().collect(),
            tasks: vpdd_sim::tasks::expand(&d.tasks)
                .unwrap_or_default()
                .into_iter()
                .filter_map(|t| vpdd_sim::tasks::instruction(&t).map(|i| (t, i.to_string())))
                .filter(|(_, i)| p.instructions.table.contains_key(i))
                .collect(),
            camera: d.camera.clone(),
            cameras: d.cameras(),
            view_crop: d.view_crop,
            history_fill: d.history_fill,
        }
    }

    /// Bytes of one frame (all its views).
    pub fn frame_bytes(&self) -> usize {
        self.cameras.len().max(1) * (self.frame_size * self.frame_size * 3) as usize
    }

    /// The history clip (filled in front by `history_fill`) and
    /// proprioception of a request, or why it cannot be answered.
    pub fn check(&self, r: &ActRequest) -> Result<(Vec<u8>, Vec<f32>), String> {
        if !self.instructions.contains(&r.instruction) {
            return Err(format!("unknown instruction \"{}\"; this policy knows: {}", r.instruction, self.instructions.join(" | ")));
        }
        let f = self.clip_frames as usize;
        if r.frames.is_empty() || r.frames.len() > f {
            return Err(format!("frames: give 1 to {f} frames (oldest first), got {}", r.frames.len()));
        }
        let n = self.frame_bytes();
        let mut given = Vec::with_capacity(n * r.frames.len());
        for (i, b64) in r.frames.iter().enumerate() {
            let raw = base64::engine::general_purpose::STANDARD.decode(b64).map_err(|e| format!("frames[{i}]: not base64 ({e})"))?;
            if raw.len() != n {
                let (s, v) = (self.frame_size, self.cameras.len().max(1));
                return Err(format!("frames[{i}]: {} bytes, a frame is {v} view(s) of {s}×{s}×3 = {n} raw RGB bytes", raw.len()));
            }
            given.extend(raw);
        }
        let clip = vpdd_data::tokens::fill_front(&given, n, f - r.frames.len(), self.history_fill);
        let proprio = match (&r.proprio, self.proprio_dims) {
            (None, 0) => Vec::new(),
            (Some(p), d) if p.len() == d && d > 0 => {
                if let Some(i) = p.iter().position(|x| !x.is_finite()) {
                    return Err(format!("proprio[{i}] is not a finite number"));
                }
                p.clone()
            }
            (Some(_), 0) => return Err("proprio: this policy takes no proprioception".into()),
            (got, d) => {
                return Err(format!(
                    "proprio: this policy takes {d} values (end-effector x, y, z and gripper opening), got {}",
                    got.as_ref().map_or(0, Vec::len)
                ))
            }
        };
        Ok((clip, proprio))
    }
}

/// Counters that `/health` reports.
#[derive(Default)]
struct Stats {
    requests: AtomicU64,
    errors: AtomicU64,
    batches: AtomicU64,
    largest_batch: AtomicU64,
}

/// One checked request waiting for its batch.
struct Job {
    clip: Vec<u8>,
    proprio: Vec<f32>,
    instruction: String,
    arrived: Instant,
    reply: tokio::sync::oneshot::Sender<Result<ActAnswer, String>>,
}

struct App {
    spec: PolicySpec,
    jobs: mpsc::Sender<Job>,
    stats: Arc<Stats>,
}

/// A server running in background threads; dropping it (or [`RunningServer::stop`]) shuts it down.
pub struct RunningServer {
    addr: SocketAddr,
    spec: PolicySpec,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    http: Option<std::thread::JoinHandle<Result<()>>>,
}

impl RunningServer {
    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    /// Stops accepting, finishes the requests in flight, and returns.
    pub fn stop(mut self) -> Result<()> {
        self.stop_inner()
    }

    /// Serves until the process is stopped.
    pub fn wait(mut self) -> Result<()> {
        match self.http.take() {
            Some(h) => h.join().map_err(|_| anyhow::anyhow!("the HTTP thread panicked"))?,
            None => Ok(()),
        }
    }

    fn stop_inner(&mut self) -> Result<()> {
        if let Some(s) = self.shutdown.take() {
            let _ = s.send(());
        }
        match self.http.take() {
            Some(h) => h.join().map_err(|_| anyhow::anyhow!("the HTTP thread panicked"))?,
            None => Ok(()),
        }
    }
}

impl Drop for RunningServer {
    fn drop(&mut self) {
        let _ = self.stop_inner();
    }
}

/// Starts the server: `make_policy` runs on the worker thread that then owns
/// the networks (libtorch state stays on one thread); returns once it listens.
pub fn spawn(make_policy: impl FnOnce() -> Result<Policy> + Send + 'static, opts: &ServeOptions) -> Result<RunningServer> {
    anyhow::ensure!(opts.max_batch >= 1, "the largest batch must be at least 1");
    let listener = std::net::TcpListener::bind(opts.listen)
        .with_context(|| format!("cannot listen on {} (in use, or not this machine's?)", opts.listen))?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    let (jobs_tx, jobs_rx) = mpsc::channel::<Job>();
    let (spec_tx, spec_rx) = mpsc::channel::<Result<PolicySpec>>();
    let stats = Arc::new(Stats::default());
    let worker_stats = stats.clone();
    let (max_batch, window) = (opts.max_batch, opts.window);
    std::thread::Builder::new().name("vpdd-policy".into()).spawn(move || {
        let policy = match make_policy() {
            Ok(p) => p,
            Err(e) => {
                let _ = spec_tx.send(Err(e));
                return;
            }
        };
        let _ = spec_tx.send(Ok(PolicySpec::of(&policy)));
        answer_in_batches(&policy, &jobs_rx, &worker_stats, max_batch, window);
    })?;
    let spec = spec_rx.recv().context("the policy thread ended before loading the policy")??;
    let app = Arc::new(App { spec: spec.clone(), jobs: jobs_tx, stats });
    let (shutdown_tx, shutdown_rx) = tokio::sync::oneshot::channel::<()>();
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let http = std::thread::Builder::new().name("vpdd-http".into()).spawn(move || {
        runtime.block_on(async move {
            let listener = tokio::net::TcpListener::from_std(listener)?;
            axum::serve(listener, router(app))
                .with_graceful_shutdown(async {
                    let _ = shutdown_rx.await;
                })
                .await
                .context("the HTTP server stopped")
        })
    })?;
    Ok(RunningServer { addr, spec, shutdown: Some(shutdown_tx), http: Some(http) })
}

fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/health", get(health))
        .route("/act", post(act))
        .fallback(|| async { error(StatusCode::NOT_FOUND, "no such endpoint: GET /health or POST /act".into()) })
        .method_not_allowed_fallback(|| async { error(StatusCode::METHOD_NOT_ALLOWED, "GET /health or POST /act".into()) })
        .layer(DefaultBodyLimit::max(64 << 20))
        .with_state(app)
}

fn error(status: StatusCode, message: String) -> Response {
    (status, Json(json!({ "error": message }))).into_response()
}

async fn health(State(app): State<Arc<App>>) -> Response {
    let s = &app.stats;
    let mut body = serde_json::to_value(&app.spec).expect("the spec serialises");
    let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
    body["status"] = json!("ok");
    body["requests"] = json!(get(&s.requests));
    body["errors"] = json!(get(&s.errors));
    body["batches"] = json!(get(&s.batches));
    body["largest_batch"] = json!(get(&s.largest_batch));
    Json(body).into_response()
}

async fn act(State(app): State<Arc<App>>, body: Bytes) -> Response {
    let arrived = Instant::now();
    app.stats.requests.fetch_add(1, Ordering::Relaxed);
    let refuse = |status, message: String| {
        app.stats.errors.fetch_add(1, Ordering::Relaxed);
        error(status, message)
    };
    let request: ActRequest = match serde_json::from_slice(&body) {
        Ok(r) => r,
        Err(e) => return refuse(StatusCode::BAD_REQUEST, format!("the body is not an /act request: {e}")),
    };
    let (clip, proprio) = match app.spec.check(&request) {
        Ok(checked) => checked,
        Err(e) => return refuse(StatusCode::BAD_REQUEST, e),
    };
    let (tx, rx) = tokio::sync::oneshot::channel();
    let job = Job { clip, proprio, instruction: request.instruction, arrived, reply: tx };
    if app.jobs.send(job).is_err() {
        return refuse(StatusCode::SERVICE_UNAVAILABLE, "the policy thread has stopped".into());
    }
    match rx.await {
        Ok(Ok(answer)) => Json(answer).into_response(),
        Ok(Err(e)) => refuse(StatusCode::INTERNAL_SERVER_ERROR, e),
        Err(_) => refuse(StatusCode::SERVICE_UNAVAILABLE, "the policy thread stopped before answering".into()),
    }
}

/// The worker loop: takes the first queued job, lets up to `max_batch`
/// gather within `window`, answers them with one reverse process.
fn answer_in_batches(policy: &Policy, jobs: &mpsc::Receiver<Job>, stats: &Stats, max_batch: usize, window: Duration) {
    while let Ok(first) = jobs.recv() {
        let deadline = Instant::now() + window;
        let mut batch = vec![first];
        while batch.len() < max_batch {
            // Whatever queued while the last batch ran joins at once; then wait out the window.
            match jobs.try_recv() {
                Ok(j) => batch.push(j),
                Err(mpsc::TryRecvError::Disconnected) => break,
                Err(mpsc::TryRecvError::Empty) => match jobs.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                    Ok(j) => batch.push(j),
                    Err(_) => break,
                },
            }
        }
        let started = Instant::now();
        let clips: Vec<Vec<u8>> = batch.iter_mut().map(|j| std::mem::take(&mut j.clip)).collect();
        let proprio: Vec<Vec<f32>> = batch.iter().map(|j| j.proprio.clone()).collect();
        let texts: Vec<&str> = batch.iter().map(|j| j.instruction.as_str()).collect();
        let decided = policy.act(&clips, &proprio, &texts);
        let policy_ms = started.elapsed().as_secs_f64() * 1e3;
        let n = batch.len();
        stats.batches.fetch_add(1, Ordering::Relaxed);
        stats.largest_batch.fetch_max(n as u64, Ordering::Relaxed);
        match decided {
            Ok(decisions) => {
                for (job, d) in batch.into_iter().zip(decisions) {
                    let latency_ms = Latency {
                        queue: started.duration_since(job.arrived).as_secs_f64() * 1e3,
                        policy: policy_ms,
                        total: job.arrived.elapsed().as_secs_f64() * 1e3,
                    };
                    let _ = job.reply.send(Ok(ActAnswer { action: d.action, plan: d.plan, batch: n, latency_ms }));
                }
            }
            Err(e) => {
                for job in batch {
                    let _ = job.reply.send(Err(format!("the policy failed: {e:#}")));
                }
            }
        }
    }
}

/// The base64 text of one raw frame, as `/act` takes it.
pub fn frame_base64(raw: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(raw)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(proprio_dims: usize) -> PolicySpec {
        PolicySpec {
            frame_size: 2,
            clip_frames: 3,
            proprio_dims,
            action_dims: 4,
            horizon: 4,
            execute: 2,
            steps: 10,
            instructions: vec!["reach the goal".into()],
            tasks: Default::default(),
            camera: "corner2".into(),
            cameras: vec!["corner2".into()],
            view_crop: 1.0,
            history_fill: HistoryFill::Zeros,
        }
    }

    fn request(frames: &[Vec<u8>], proprio: Option<Vec<f32>>) -> ActRequest {
        ActRequest { instruction: "reach the goal".into(), frames: frames.iter().map(|f| frame_base64(f)).collect(), proprio }
    }

    /// Frames come back byte for byte, oldest first, filled in front when
    /// fewer than a clip's are given (as at an episode's start).
    #[test]
    fn a_request_decodes_to_the_filled_history_clip() {
        let a: Vec<u8> = (0..12).collect();
        let b: Vec<u8> = (100..112).collect();
        let (clip, proprio) = spec(0).check(&request(&[a.clone(), b.clone()], None)).unwrap();
        assert_eq!(clip, [vec![0u8; 12], a.clone(), b.clone()].concat());
        assert!(proprio.is_empty());
        let first_frame = PolicySpec { history_fill: HistoryFill::FirstFrame, ..spec(0) };
        let (clip, _) = first_frame.check(&request(&[a.clone(), b.clone()], None)).unwrap();
        assert_eq!(clip, [a.clone(), a.clone(), b.clone()].concat(), "the oldest given frame repeated");
        let (clip, proprio) = spec(4).check(&request(&[b.clone(), a.clone(), b.clone()], Some(vec![0.1, 0.2, 0.3, 1.0]))).unwrap();
        assert_eq!(clip, [b.clone(), a, b].concat());
        assert_eq!(proprio, vec![0.1, 0.2, 0.3, 1.0]);
    }

    #[test]
    fn requests_that_cannot_be_answered_say_why() {
        let f = vec![7u8; 12];
        let cases: Vec<(PolicySpec, ActRequest, &str)> = vec![
            (spec(0), request(&[], None), "1 to 3 frames"),
            (spec(0), request(&[f.clone(), f.clone(), f.clone(), f.clone()], None), "1 to 3 frames"),
            (spec(0), request(&[vec![1u8; 11]], None), "2×2×3 = 12"),
            (spec(0), ActRequest { frames: vec!["%%".into()], ..request(&[], None) }, "not base64"),
            (spec(0), ActRequest { instruction: "fly".into(), ..request(&[f.clone()], None) }, "reach the goal"),
            (spec(4), request(&[f.clone()], None), "takes 4 values"),
            (spec(4), request(&[f.clone()], Some(vec![0.0; 3])), "got 3"),
            (spec(4), request(&[f.clone()], Some(vec![0.0, f32::NAN, 0.0, 0.0])), "proprio[1]"),
            (spec(0), request(&[f], Some(vec![0.0; 4])), "no proprioception"),
        ];
        for (s, r, says) in cases {
            let e = s.check(&r).unwrap_err();
            assert!(e.contains(says), "{r:?}: {e}");
        }
    }

    #[test]
    fn percentiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        let p = load::Percentiles::of(&v);
        assert_eq!((p.p50, p.p90, p.p99, p.max), (50.0, 90.0, 99.0, 100.0));
        assert_eq!(load::Percentiles::of(&[3.0]).p50, 3.0);
    }
}
