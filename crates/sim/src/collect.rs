//! Scripted-expert demonstrations from Meta-World, collected by several
//! simulator processes in parallel into an episode dataset.

use crate::client::{EnvSpec, MetaWorld};
use crate::protocol::SimError;
use crate::tasks;
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::{HashMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Duration;
use vpdd_data::{DatasetSpec, Episode, EpisodeWriter};

/// Actionless robot video's goals are drawn from seeds offset by this from
/// the config's (the demos use the seed, evaluation +1 000 003, held-out
/// demos +2 000 029), so that its episodes are not the labelled demos'.
pub const ACTIONLESS_SEED_OFFSET: u64 = 3_000_017;

#[derive(Debug, Clone)]
pub struct CollectOptions {
    pub out: PathBuf,
    pub tasks: Vec<String>,
    pub demos_per_task: u32,
    pub frame_size: u32,
    /// The views of each frame, stacked top to bottom (config `data.cameras()`).
    pub cameras: Vec<String>,
    /// The centre fraction of the view kept (config `data.view_crop`).
    pub view_crop: f64,
    pub max_steps: u32,
    /// Record at least this many steps, past the first success (config
    /// `data.demo_length`); `None`: stop at the first success.
    pub demo_length: Option<u32>,
    /// Random goals per demo slot, or spread ones (config `data.demo_goals`).
    pub demo_goals: vpdd_config::DemoGoals,
    /// Std of the Gaussian noise added to the expert's actions (then clipped).
    pub noise: f64,
    /// Record the executed (noisy) action or the expert's clean one.
    pub labels: vpdd_config::ActionLabels,
    pub seed: u64,
    pub processes: usize,
    /// Keep failed episodes too (one attempt per demo); by default a demo is
    /// retried with new seeds until it succeeds.
    pub keep_failures: bool,
    /// Keep only the frames and instructions (actionless robot video, for
    /// pre-training p_θ1 beside human clips): no actions, no robot state.
    pub actionless: bool,
    /// Attempts per demo before giving up on it.
    pub max_attempts: u32,
    pub python: PathBuf,
    /// Extra environment of the simulator processes.
    pub sim_env: Vec<(String, String)>,
    pub timeout: Duration,
    pub progress: bool,
}

impl CollectOptions {
    /// The options a config's `[data]` section gives, writing to `out`.
    pub fn from_config(config: &vpdd_config::Config, out: PathBuf) -> Self {
        let d = &config.data;
        Self {
            out,
            tasks: d.tasks.clone(),
            demos_per_task: d.demos_per_task,
            frame_size: d.frame_size,
            cameras: d.cameras(),
            view_crop: d.view_crop,
            max_steps: d.max_episode_steps,
            demo_length: d.demo_length,
            demo_goals: d.demo_goals,
            noise: d.action_noise,
            labels: d.action_labels,
            seed: config.seed,
            processes: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            keep_failures: false,
            actionless: false,
            max_attempts: 5,
            python: crate::client::find_python(),
            sim_env: vec![],
            timeout: Duration::from_secs(60),
            progress: true,
        }
    }
}

impl CollectOptions {
    /// The spec of the dataset these options make (what a resumed or
    /// skipped collection must match).
    pub fn dataset_spec(&self) -> anyhow::Result<DatasetSpec> {
        let mut settings = serde_json::json!({
            "demos_per_task": self.demos_per_task, "max_steps": self.max_steps, "noise": self.noise,
            "seed": self.seed, "keep_failures": self.keep_failures, "view_crop": self.view_crop,
        });
        // Recorded only where it changes the data (datasets made before it existed stay valid).
        if self.labels != vpdd_config::ActionLabels::Executed {
            settings["labels"] = serde_json::json!(self.labels);
        }
        if self.actionless {
            settings["actionless"] = serde_json::json!(true);
        }
        if let Some(n) = self.demo_length {
            settings["demo_length"] = serde_json::json!(n);
        }
        if self.demo_goals != vpdd_config::DemoGoals::Random {
            settings["demo_goals"] = serde_json::json!(self.demo_goals);
        }
        Ok(DatasetSpec {
            producer: "vpdd collect metaworld".into(),
            frame_size: self.frame_size,
            camera: self.cameras.first().ok_or_else(|| anyhow::anyhow!("no camera to collect from"))?.clone(),
            cameras: if self.cameras.len() > 1 { self.cameras.clone() } else { vec![] },
            tasks: tasks::expand(&self.tasks).map_err(anyhow::Error::msg)?,
            action_dims: if self.actionless { 0 } else { 4 },
            proprio_dims: if self.actionless { 0 } else { crate::PROPRIO_DIMS as u32 },
            settings,
        })
    }
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct TaskSummary {
    pub task: String,
    pub kept: u32,
    pub attempts: u32,
    pub successes: u32,
    pub steps: u64,
}

impl TaskSummary {
    pub fn success_rate(&self) -> f64 {
        if self.attempts == 0 {
            f64::NAN
        } else {
            self.successes as f64 / self.attempts as f64
        }
    }
}

/// A reproducible seed per (task, demo, attempt).
pub fn episode_seed(base: u64, task: &str, slot: u32, attempt: u32) -> u64 {
    let mut h = base ^ 0x9e37_79b9_7f4a_7c15;
    for b in task.bytes().chain(slot.to_le_bytes()).chain(attempt.to_le_bytes()) {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    // splitmix64 finaliser; Meta-World seeds numpy, which takes 32 bits
    h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    (h ^ (h >> 31)) & 0xffff_ffff
}

/// One episode of the scripted expert from `seed`, with noise of std
/// `noise` on the executed actions, recording the executed action or the
/// expert's clean one (`labels`). It ends at the first success, or with
/// `demo_length` once that many steps are also done (or at the spec's
/// `max_steps`); `success` says whether any step succeeded.
pub fn expert_episode(
    env: &mut MetaWorld,
    seed: u64,
    noise: f64,
    labels: vpdd_config::ActionLabels,
    demo_length: Option<u32>,
) -> Result<Episode, SimError> {
    let first = env.reset(seed)?;
    let mut proprio = crate::proprio_of(&first.state)?;
    let mut frames = first.frame;
    let mut actions = Vec::new();
    let mut success = false;
    for t in 1..=env.spec.max_steps {
        let step = env.step_expert(noise)?;
        frames.extend_from_slice(&step.frame);
        proprio.extend(crate::proprio_of(&step.state)?);
        actions.extend_from_slice(match labels {
            vpdd_config::ActionLabels::Expert => &step.expert_action,
            vpdd_config::ActionLabels::Executed => &step.action,
        });
        success |= step.success;
        if success && demo_length.map_or(true, |n| t >= n) {
            break;
        }
        if step.truncated {
            break;
        }
    }
    let task = env.spec.task.clone();
    Ok(Episode { instruction: tasks::instruction(&task).unwrap_or("").to_string(), task, slot: 0, seed, success, frames, actions, proprio })
}

enum Report {
    Attempt { task: String, success: bool, steps: u64 },
    Kept(Episode),
    Failed(String),
}

/// One demo to collect: its slot in the dataset, and the slot whose seeds
/// give its goal (the same slot, unless the goals are spread).
struct Job {
    task: String,
    slot: u32,
    seed_slot: u32,
}

/// Candidate goals per demo with `demo_goals = "spread"`.
pub const SPREAD_CANDIDATES: u32 = 8;

/// For each task, the seed slot of each of its demo slots: the slot itself
/// for random goals; for spread ones, `SPREAD_CANDIDATES` × demos candidate
/// slots are reset in the simulator and their goal positions (privileged
/// state, used to choose demos, never shown to a policy) chosen by
/// [`farthest_point_selection`]. Deterministic, so a resumed collection
/// continues the same choice.
fn demo_seed_slots(opts: &CollectOptions, tasks: &[String]) -> anyhow::Result<HashMap<String, Vec<u32>>> {
    let n = opts.demos_per_task;
    if opts.demo_goals == vpdd_config::DemoGoals::Random {
        return Ok(tasks.iter().map(|t| (t.clone(), (0..n).collect())).collect());
    }
    let mut out = HashMap::new();
    let mut env: Option<MetaWorld> = None;
    for task in tasks {
        let spec = EnvSpec {
            task: task.clone(),
            cameras: opts.cameras[..1].to_vec(),
            size: 16,
            crop: 1.0,
            max_steps: opts.max_steps,
            shift: Default::default(),
        };
        match env.as_mut() {
            Some(e) => e.set_spec(spec)?,
            None => env = Some(MetaWorld::with_env(spec, &opts.python, opts.timeout, opts.sim_env.clone())?),
        }
        let env = env.as_mut().expect("env is ready");
        let candidates = n * SPREAD_CANDIDATES;
        let mut goals = Vec::with_capacity(candidates as usize);
        for slot in 0..candidates {
            let first = env.reset(episode_seed(opts.seed, task, slot, 0))?;
            let (_, goal) = crate::object_and_goal(&first.state)
                .ok_or_else(|| anyhow::anyhow!("{task}: a state of {} values, expected Meta-World's 39", first.state.len()))?;
            goals.push(goal);
        }
        out.insert(task.clone(), farthest_point_selection(&goals, n as usize).into_iter().map(|i| i as u32).collect());
    }
    Ok(out)
}

/// `n` of `points` spread over their range: each coordinate standardised
/// over the points (one that does not vary is left out), the point nearest
/// the mean first, then each time the point farthest from all chosen ones
/// (ties to the lower index). Returns their indices in that order.
pub fn farthest_point_selection(points: &[[f32; 3]], n: usize) -> Vec<usize> {
    let m = points.len();
    assert!(n <= m, "{n} of {m} points");
    let mut scaled = vec![[0f64; 3]; m];
    for d in 0..3 {
        let mean = points.iter().map(|p| p[d] as f64).sum::<f64>() / m as f64;
        let std = (points.iter().map(|p| (p[d] as f64 - mean).powi(2)).sum::<f64>() / m as f64).sqrt();
        if std > 1e-6 {
            for (s, p) in scaled.iter_mut().zip(points) {
                s[d] = (p[d] as f64 - mean) / std;
            }
        }
    }
    let dist = |a: &[f64; 3], b: &[f64; 3]| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
    let argmax = |score: &[f64]| (0..m).fold(0, |best, i| if score[i] > score[best] { i } else { best });
    // First the point nearest the mean (the standardised origin); then each
    // point's score is its distance to the nearest chosen one (−∞ once chosen).
    let mut score: Vec<f64> = scaled.iter().map(|s| -dist(s, &[0.0; 3])).collect();
    let mut chosen = Vec::with_capacity(n);
    while chosen.len() < n {
        let next = argmax(&score);
        for (sc, s) in score.iter_mut().zip(&scaled) {
            let d = dist(s, &scaled[next]);
            *sc = if chosen.is_empty() { d } else { sc.min(d) };
        }
        score[next] = f64::NEG_INFINITY;
        chosen.push(next);
    }
    chosen
}

/// One collecting thread: takes (task, demo slot) jobs off `queue` until it
/// is empty or `stop` is set, runs the expert on its own simulator (up to
/// `max_attempts` seeds per slot unless failures are kept), and reports each
/// attempt and kept episode on `tx`; a simulator error ends the thread.
fn collect_worker(opts: &CollectOptions, queue: &Mutex<VecDeque<Job>>, stop: &AtomicBool, tx: &mpsc::Sender<Report>) {
    let mut env: Option<MetaWorld> = None;
    while !stop.load(Ordering::Relaxed) {
        let Some(Job { task, slot, seed_slot }) = queue.lock().unwrap().pop_front() else { break };
        let spec = EnvSpec {
            task: task.clone(),
            cameras: opts.cameras.clone(),
            size: opts.frame_size,
            crop: opts.view_crop,
            max_steps: opts.max_steps,
            shift: Default::default(),
        };
        let ready = match env.as_mut() {
            Some(e) => e.set_spec(spec),
            None => MetaWorld::with_env(spec, &opts.python, opts.timeout, opts.sim_env.clone()).map(|e| env = Some(e)),
        };
        if let Err(e) = ready {
            let _ = tx.send(Report::Failed(format!("{task}: {e}")));
            return;
        }
        let env = env.as_mut().expect("env is ready");
        let attempts = if opts.keep_failures { 1 } else { opts.max_attempts };
        for attempt in 0..attempts {
            let seed = episode_seed(opts.seed, &task, seed_slot, attempt);
            match expert_episode(env, seed, opts.noise, opts.labels, opts.demo_length) {
                Ok(mut ep) => {
                    let steps = (ep.actions.len() / 4) as u64;
                    let _ = tx.send(Report::Attempt { task: task.clone(), success: ep.success, steps });
                    if ep.success || opts.keep_failures {
                        ep.slot = slot;
                        if opts.actionless {
                            ep.actions.clear();
                            ep.proprio.clear();
                        }
                        let _ = tx.send(Report::Kept(ep));
                        break;
                    }
                }
                Err(e) => {
                    let _ = tx.send(Report::Failed(format!("{task}, demo {slot}, seed {seed}: {e}")));
                    return;
                }
            }
        }
    }
}

/// Collects the demos into `opts.out`, resuming an unfinished collection
/// there. Returns the per-task summary.
/// Takes the workers' reports until they are all done: kept episodes are
/// written, attempts counted; the first failure (theirs or the writer's)
/// stops every worker and is returned.
fn write_reports(
    rx: mpsc::Receiver<Report>,
    writer: &mut EpisodeWriter,
    summary: &mut [TaskSummary],
    stop: &AtomicBool,
    bar: &ProgressBar,
) -> Option<String> {
    let mut failure = None;
    for report in rx {
        match report {
            Report::Attempt { task, success, steps } => {
                let s = summary.iter_mut().find(|s| s.task == task).expect("known task");
                s.attempts += 1;
                s.successes += success as u32;
                s.steps += steps;
            }
            Report::Kept(ep) => {
                let task = ep.task.clone();
                if let Err(e) = writer.push(ep) {
                    failure.get_or_insert_with(|| e.to_string());
                    stop.store(true, Ordering::Relaxed);
                }
                summary.iter_mut().find(|s| s.task == task).expect("known task").kept += 1;
                bar.set_message(task);
                bar.inc(1);
            }
            Report::Failed(msg) => {
                failure.get_or_insert(msg);
                stop.store(true, Ordering::Relaxed);
            }
        }
    }
    failure
}

pub fn collect_demos(opts: &CollectOptions) -> anyhow::Result<Vec<TaskSummary>> {
    let spec = opts.dataset_spec()?;
    let task_names = spec.tasks.clone();
    let mut writer = EpisodeWriter::create_or_resume(&opts.out, spec)?;
    let done: HashSet<(String, u32)> = writer.done().iter().map(|e| (e.task.clone(), e.slot)).collect();
    let mut summary: Vec<TaskSummary> = task_names.iter().map(|t| TaskSummary { task: t.clone(), ..Default::default() }).collect();
    for e in writer.done() {
        if let Some(s) = summary.iter_mut().find(|s| s.task == e.task) {
            s.kept += 1;
        }
    }
    let seed_slots = demo_seed_slots(opts, &task_names)?;
    let jobs: VecDeque<Job> = task_names
        .iter()
        .flat_map(|t| (0..opts.demos_per_task).map(|slot| Job { task: t.clone(), slot, seed_slot: seed_slots[t][slot as usize] }))
        .filter(|j| !done.contains(&(j.task.clone(), j.slot)))
        .collect();
    let total = jobs.len() as u64;
    let queue = Arc::new(Mutex::new(jobs));
    let stop = Arc::new(AtomicBool::new(false));
    let (tx, rx) = mpsc::channel::<Report>();
    let workers = opts.processes.clamp(1, total.max(1) as usize);

    let bar = if opts.progress { ProgressBar::new(total) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} demos {msg} ({elapsed}, eta {eta})")
            .expect("template")
            .progress_chars("=> "),
    );
    bar.set_prefix("collect");

    let mut handles = Vec::new();
    for _ in 0..workers {
        let (queue, stop, tx, opts) = (queue.clone(), stop.clone(), tx.clone(), opts.clone());
        handles.push(std::thread::spawn(move || collect_worker(&opts, &queue, &stop, &tx)));
    }
    drop(tx);

    let failure = write_reports(rx, &mut writer, &mut summary, &stop, &bar);
    for h in handles {
        let _ = h.join();
    }
    bar.finish_and_clear();
    // What was collected stays on disk either way, for a re-run to resume.
    writer.flush()?;
    if let Some(msg) = failure {
        anyhow::bail!(
            "collection stopped: {msg}\nthe episodes collected so far are kept in {}; re-run the same command to resume",
            opts.out.display()
        );
    }
    let missing: Vec<String> = summary
        .iter()
        .filter(|s| s.kept < opts.demos_per_task)
        .map(|s| format!("{} ({} of {})", s.task, s.kept, opts.demos_per_task))
        .collect();
    if !missing.is_empty() {
        anyhow::bail!(
            "the expert did not succeed often enough within {} attempts per demo for: {}; the dataset in {} stays unfinished",
            opts.max_attempts,
            missing.join(", "),
            opts.out.display()
        );
    }
    writer.finish()?;
    Ok(summary)
}

/// The summary as a Markdown table.
pub fn summary_table(summary: &[TaskSummary]) -> String {
    let mut s = String::from("| task | demos kept | expert episodes | expert success | mean length |\n|---|---:|---:|---:|---:|\n");
    for t in summary {
        let mean = if t.attempts > 0 { t.steps as f64 / t.attempts as f64 } else { f64::NAN };
        s += &format!("| {} | {} | {} | {:.0} % | {:.1} |\n", t.task, t.kept, t.attempts, 100.0 * t.success_rate(), mean);
    }
    s
}

/// Figures of `vpdd bench collect`, per number of processes.
#[derive(Debug, Clone)]
pub struct CollectBench {
    pub processes: usize,
    /// Render-only frames per second of all processes together (no physics,
    /// no protocol): the render-bound limit.
    pub render_fps: f64,
    /// Frames per second of expert collection, all processes together.
    pub collect_fps: f64,
}

/// For 1..=`max_processes` simulator processes in parallel: render-only
/// throughput and expert-collection throughput (reach-v3, `steps` expert
/// steps per process, noise 0.2).
pub fn bench_collect(
    python: &std::path::Path,
    size: u32,
    crop: f64,
    steps: u32,
    max_processes: usize,
) -> anyhow::Result<Vec<CollectBench>> {
    let spec =
        EnvSpec { task: "reach-v3".into(), cameras: vec!["corner2".into()], size, crop, max_steps: steps, shift: Default::default() };
    let mut envs: Vec<MetaWorld> =
        (0..max_processes).map(|_| MetaWorld::new(spec.clone(), python, Duration::from_secs(120))).collect::<Result<_, _>>()?;
    let mut out = Vec::new();
    for n in 1..=max_processes {
        // llvmpipe renders with several threads, so n processes do not render n times as fast.
        let render_ms = in_parallel(&mut envs[..n], |env| {
            env.reset(0)?;
            let reply = env.process().expect("live").request(&serde_json::json!({"cmd": "render_bench", "frames": 100}))?;
            Ok(reply.header["ms_per_frame"].as_f64().unwrap_or(f64::NAN))
        })?;
        let start = std::time::Instant::now();
        let frames = in_parallel(&mut envs[..n], |env| {
            env.reset(1)?;
            let mut frames = 1;
            while frames <= steps as u64 {
                let s = env.step_expert(0.2)?;
                frames += 1;
                if s.truncated {
                    env.reset(frames)?;
                    frames += 1;
                }
            }
            Ok(frames)
        })?;
        out.push(CollectBench {
            processes: n,
            render_fps: render_ms.iter().map(|ms| 1000.0 / ms).sum(),
            collect_fps: frames.iter().sum::<u64>() as f64 / start.elapsed().as_secs_f64(),
        });
    }
    Ok(out)
}

/// Runs `f` on every environment at once, one thread each.
fn in_parallel<T: Send>(envs: &mut [MetaWorld], f: impl Fn(&mut MetaWorld) -> Result<T, SimError> + Sync) -> Result<Vec<T>, SimError> {
    std::thread::scope(|scope| {
        let handles: Vec<_> = envs.iter_mut().map(|env| scope.spawn(|| f(env))).collect();
        handles.into_iter().map(|h| h.join().expect("bench thread")).collect()
    })
}

#[cfg(test)]
mod tests {
    use super::farthest_point_selection;

    fn line(scale: f32) -> Vec<[f32; 3]> {
        (0..=8).map(|i| [i as f32 * scale, 0.3, -1.0]).collect()
    }

    fn sorted(mut v: Vec<usize>) -> Vec<usize> {
        v.sort();
        v
    }

    /// On 9 evenly spaced points: the middle first, then both ends, then the
    /// middles of the two halves (within a step, equal distances tie).
    #[test]
    fn farthest_points_start_in_the_middle_and_fill_the_ends() {
        let order = farthest_point_selection(&line(1.0), 5);
        assert_eq!(order[0], 4);
        assert_eq!(sorted(order[1..3].to_vec()), vec![0, 8]);
        assert_eq!(sorted(order[3..5].to_vec()), vec![2, 6]);
        assert_eq!(farthest_point_selection(&line(1.0), 1), vec![4]);
    }

    /// Standardised coordinates: the units of an axis do not change the
    /// choice, and a constant axis does not count.
    #[test]
    fn farthest_points_do_not_depend_on_units_or_constant_axes() {
        assert_eq!(sorted(farthest_point_selection(&line(0.001), 5)), sorted(farthest_point_selection(&line(1000.0), 5)));
        assert_eq!(sorted(farthest_point_selection(&line(0.001), 5)), vec![0, 2, 4, 6, 8]);
        let square: Vec<[f32; 3]> = (0..9).map(|i| [(i % 3) as f32, 10.0 * (i / 3) as f32, 0.0]).collect();
        let first = farthest_point_selection(&square, 5);
        assert_eq!(first[0], 4, "the centre");
        let mut corners = first[1..].to_vec();
        corners.sort();
        assert_eq!(corners, vec![0, 2, 6, 8]);
    }
}
