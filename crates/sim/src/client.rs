//! The simulator process and the environment on top of it.

use crate::protocol::{read_reply, Reply, SimError};
use serde_json::{json, Value};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

const STDERR_LINES: usize = 30;

/// A running `metaworld_server.py`.
pub struct SimProcess {
    child: Child,
    stdin: ChildStdin,
    replies: Receiver<Result<Reply, SimError>>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    /// Deadline for each reply.
    pub timeout: Duration,
}

/// The Python of the project's virtualenv: `$VPDD_PYTHON`, else `.venv/bin/python`
/// in the current folder or one above it, or above the executable; else `python3`.
pub fn find_python() -> PathBuf {
    if let Some(p) = std::env::var_os("VPDD_PYTHON") {
        return PathBuf::from(p);
    }
    vpdd_data::locate::in_project_venv("bin/python").unwrap_or_else(|| PathBuf::from("python3"))
}

impl SimProcess {
    /// Starts the server with `python`; `env` adds variables to its
    /// environment (e.g. `MUJOCO_GL=osmesa`).
    pub fn spawn(python: &Path, timeout: Duration, env: &[(String, String)]) -> Result<Self, SimError> {
        let mut child = Command::new(python)
            .envs(env.iter().map(|(k, v)| (k, v)))
            .arg("-u")
            .arg("-c")
            .arg(crate::SERVER_SCRIPT)
            .env("MUJOCO_GL", std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".into()))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| SimError::Spawn { program: python.display().to_string(), reason: e.to_string() })?;
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = child.stdout.take().expect("piped stdout");
        let stderr_pipe = child.stderr.take().expect("piped stderr");
        let (tx, replies) = mpsc::channel();
        std::thread::spawn(move || {
            let mut r = BufReader::with_capacity(1 << 16, stdout);
            loop {
                let reply = read_reply(&mut r);
                let stop = reply.is_err();
                if tx.send(reply).is_err() || stop {
                    break;
                }
            }
        });
        let stderr = Arc::new(Mutex::new(VecDeque::new()));
        let tail = stderr.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr_pipe).lines().map_while(Result::ok) {
                let mut t = tail.lock().unwrap();
                if t.len() == STDERR_LINES {
                    t.pop_front();
                }
                t.push_back(line);
            }
        });
        Ok(Self { child, stdin, replies, stderr, timeout })
    }

    pub fn stderr_tail(&self) -> String {
        self.stderr.lock().unwrap().iter().map(|l| format!("  {l}\n")).collect()
    }

    pub fn is_alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// The process's pid (for tests that kill it).
    pub fn id(&self) -> u32 {
        self.child.id()
    }

    fn died(&mut self) -> SimError {
        // give the stderr reader a moment to drain the traceback
        std::thread::sleep(Duration::from_millis(200));
        let status = self.child.try_wait().ok().flatten().map(|s| s.to_string());
        SimError::Died { status, stderr: self.stderr_tail() }
    }

    /// Sends one request and waits for its reply; `"ok": false` is
    /// [`SimError::Refused`].
    pub fn request(&mut self, req: &Value) -> Result<Reply, SimError> {
        let cmd = req["cmd"].as_str().unwrap_or("?").to_string();
        let mut line = serde_json::to_vec(req).expect("requests serialise");
        line.push(b'\n');
        if self.stdin.write_all(&line).and_then(|_| self.stdin.flush()).is_err() {
            return Err(self.died());
        }
        let reply = match self.replies.recv_timeout(self.timeout) {
            Ok(Ok(r)) => r,
            Ok(Err(SimError::Died { .. })) | Err(RecvTimeoutError::Disconnected) => return Err(self.died()),
            Ok(Err(e)) => return Err(e.with_stderr(self.stderr_tail())),
            Err(RecvTimeoutError::Timeout) => {
                let _ = self.child.kill();
                return Err(SimError::Timeout { cmd, seconds: self.timeout.as_secs_f64(), stderr: self.stderr_tail() });
            }
        };
        if reply.header["ok"] == false {
            let error = reply.header["error"].as_str().unwrap_or("no reason given").to_string();
            return Err(SimError::Refused { cmd, error });
        }
        Ok(reply)
    }
}

impl Drop for SimProcess {
    fn drop(&mut self) {
        let _ = self.stdin.write_all(b"{\"cmd\":\"close\"}\n");
        let _ = self.stdin.flush();
        for _ in 0..20 {
            if !self.is_alive() {
                return;
            }
            std::thread::sleep(Duration::from_millis(25));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// What to simulate and how to render it.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpec {
    pub task: String,
    /// The views of a frame, stacked top to bottom in this order.
    pub cameras: Vec<String>,
    /// Each view is `size` × `size` RGB.
    pub size: u32,
    /// The centre fraction of the camera's view kept (1 = the whole view):
    /// rendered at `size / crop`, cropped to `size`.
    pub crop: f64,
    pub max_steps: u32,
    /// A visual shift to evaluate under (none by default).
    pub shift: VisualShift,
}

/// The paper's visual shifts (its "shifted camera" and texture figures):
/// every camera orbited about the table's vertical axis, and the table's
/// wood swapped for the scene's metal texture. Only the rendering changes.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VisualShift {
    /// Degrees the cameras orbit (positive: anticlockwise seen from above); 0: none.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub camera_degrees: f64,
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub texture: bool,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl VisualShift {
    pub fn is_none(&self) -> bool {
        *self == Self::default()
    }

    /// `none`, `camera` (an orbit of `degrees`) or `texture`, as
    /// `vpdd eval metaworld --shift` names them.
    pub fn named(name: &str, degrees: f64) -> Result<Self, String> {
        match name {
            "none" => Ok(Self::default()),
            "camera" if degrees != 0.0 && degrees.abs() <= 90.0 => Ok(Self { camera_degrees: degrees, texture: false }),
            "camera" => Err(format!("a camera shift of {degrees}° is none or past 90°; give --shift-degrees in [-90, 90], not 0")),
            "texture" => Ok(Self { camera_degrees: 0.0, texture: true }),
            other => Err(format!("unknown shift `{other}`: none, camera or texture")),
        }
    }
}

/// One observation: after a reset (no action) or after a step.
#[derive(Debug, Clone)]
pub struct Step {
    /// `(views · size) × size × 3` u8, row-major, top row first: the
    /// cameras' views stacked top to bottom.
    pub frame: Vec<u8>,
    /// Meta-World's 39-dim state vector.
    pub state: Vec<f64>,
    /// The action the simulator applied (clipped to [-1, 1]); empty after reset.
    pub action: Vec<f32>,
    /// On an expert step, the expert's action before the noise (clipped); else empty.
    pub expert_action: Vec<f32>,
    pub success: bool,
    pub truncated: bool,
}

/// A Meta-World environment. A process that died is restarted at the next
/// [`MetaWorld::reset`], so a long collection or evaluation survives it.
pub struct MetaWorld {
    pub spec: EnvSpec,
    /// Extra environment of the simulator process.
    pub env: Vec<(String, String)>,
    python: PathBuf,
    process: Option<SimProcess>,
    timeout: Duration,
}

/// Importing MuJoCo and building a model takes seconds, more on a loaded machine.
const STARTUP_TIMEOUT: Duration = Duration::from_secs(300);

impl MetaWorld {
    pub fn new(spec: EnvSpec, python: &Path, timeout: Duration) -> Result<Self, SimError> {
        Self::with_env(spec, python, timeout, vec![])
    }

    pub fn with_env(spec: EnvSpec, python: &Path, timeout: Duration, env: Vec<(String, String)>) -> Result<Self, SimError> {
        let mut env = Self { spec, env, python: python.to_path_buf(), process: None, timeout };
        env.start()?;
        Ok(env)
    }

    fn start(&mut self) -> Result<(), SimError> {
        self.process = None;
        let mut p = SimProcess::spawn(&self.python, STARTUP_TIMEOUT, &self.env)?;
        Self::make(&mut p, &self.spec)?;
        p.timeout = self.timeout;
        self.process = Some(p);
        Ok(())
    }

    fn make(p: &mut SimProcess, spec: &EnvSpec) -> Result<(), SimError> {
        let timeout = std::mem::replace(&mut p.timeout, STARTUP_TIMEOUT);
        let made = p.request(&json!({
            "cmd": "make", "task": spec.task, "cameras": spec.cameras,
            "size": spec.size, "crop": spec.crop, "max_steps": spec.max_steps, "shift": spec.shift,
        }));
        p.timeout = timeout;
        made.map(|_| ())
    }

    /// Switches to another task (or camera, size) in the same process.
    pub fn set_spec(&mut self, spec: EnvSpec) -> Result<(), SimError> {
        if spec == self.spec && self.process.is_some() {
            return Ok(());
        }
        self.spec = spec;
        if !self.process.as_mut().is_some_and(SimProcess::is_alive) {
            return self.start();
        }
        let spec = self.spec.clone();
        let made = Self::make(self.live()?, &spec);
        if matches!(made, Err(SimError::Died { .. } | SimError::Timeout { .. })) {
            self.process = None;
        }
        made
    }

    pub fn process(&mut self) -> Option<&mut SimProcess> {
        self.process.as_mut()
    }

    fn live(&mut self) -> Result<&mut SimProcess, SimError> {
        self.process.as_mut().ok_or(SimError::Died { status: None, stderr: String::new() })
    }

    fn parse(&self, reply: Reply) -> Result<Step, SimError> {
        let garbage = |reason: String| SimError::Protocol { reason, stderr: String::new() };
        let h = &reply.header;
        let frame = reply.frame.ok_or_else(|| garbage("reply without a frame".into()))?;
        let (views, size) = (self.spec.cameras.len(), self.spec.size as usize);
        let want = views * size * size * 3;
        if frame.len() != want {
            return Err(garbage(format!("frame of {} bytes, expected {want} ({views} × {size}×{size}×3)", frame.len())));
        }
        let floats =
            |key: &str| -> Vec<f64> { h[key].as_array().map(|a| a.iter().filter_map(Value::as_f64).collect()).unwrap_or_default() };
        Ok(Step {
            frame,
            state: floats("obs"),
            action: floats("action").into_iter().map(|x| x as f32).collect(),
            expert_action: floats("expert_action").into_iter().map(|x| x as f32).collect(),
            success: h["success"].as_bool().unwrap_or(false),
            truncated: h["truncated"].as_bool().unwrap_or(false),
        })
    }

    /// Starts an episode whose random goal is drawn from `seed`.
    pub fn reset(&mut self, seed: u64) -> Result<Step, SimError> {
        if !self.process.as_mut().is_some_and(SimProcess::is_alive) {
            self.start()?;
        }
        let reply = self.request(&json!({"cmd": "reset", "seed": seed}))?;
        self.parse(reply)
    }

    pub fn step(&mut self, action: &[f32]) -> Result<Step, SimError> {
        let reply = self.request(&json!({"cmd": "step", "action": action}))?;
        self.parse(reply)
    }

    /// One request to the live process. A process that died, or hung and was
    /// killed, is let go here: its pipes close before the kernel reports its
    /// exit, and on a loaded machine `try_wait` can still call it running at
    /// the next reset, which would then talk to the dying process again.
    fn request(&mut self, req: &Value) -> Result<Reply, SimError> {
        let reply = self.live()?.request(req);
        if matches!(reply, Err(SimError::Died { .. } | SimError::Timeout { .. })) {
            self.process = None;
        }
        reply
    }

    /// A step of Meta-World's scripted expert, with Gaussian noise of std
    /// `noise` added to its action (then clipped to [-1, 1]).
    pub fn step_expert(&mut self, noise: f64) -> Result<Step, SimError> {
        let reply = self.request(&json!({"cmd": "step", "expert": true, "noise": noise}))?;
        self.parse(reply)
    }
}
