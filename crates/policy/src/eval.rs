//! `vpdd eval metaworld`: the policy in closed loop. The episodes of a task
//! run in lockstep, one simulator process each, so that every environment
//! step is one batched reverse process for all of them; success is Meta-World's
//! `info.success` at any step.

use crate::features::FeaturePolicy;
use crate::mtdt::MtdtPolicy;
use crate::policy::{Decision, DecisionTimes, Policy};
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use vpdd_data::tokens::clip_ending_at;
use vpdd_data::visual::{frames_to_images, grid, save_gif, save_mp4, upscale};
use vpdd_models::vqvae::TrainedVqVae;
use vpdd_sim::{EnvSpec, MetaWorld, VisualShift};

/// Who chooses the actions: the trained policy, a baseline (Video-MTDT),
/// or Meta-World's scripted expert on the same goals (the upper reference of
/// every table). All run through the same loop.
pub enum Actor<'a> {
    Policy(&'a Policy),
    Mtdt(&'a MtdtPolicy),
    /// R3M- or VC-1-Diffusion: p_θ2's head on a frozen encoder's features.
    Features(&'a FeaturePolicy),
    Expert(&'a vpdd_config::Config),
}

impl Actor<'_> {
    fn config(&self) -> &vpdd_config::Config {
        match self {
            Actor::Policy(p) => &p.config,
            Actor::Mtdt(p) => &p.config,
            Actor::Features(p) => &p.config,
            Actor::Expert(c) => c,
        }
    }

    /// Its batched decisions; the expert has none (the simulator acts for it).
    fn decider(&self) -> Option<Box<Decide<'_>>> {
        match *self {
            Actor::Policy(p) => {
                Some(Box::new(move |h: &[Vec<u8>], s: &[Vec<f32>], i: &[&str]| p.act_timed(h, s, i).map(|(d, t)| (d, Some(t)))))
            }
            Actor::Mtdt(p) => Some(Box::new(move |h: &[Vec<u8>], s: &[Vec<f32>], i: &[&str]| Ok((p.act(h, s, i)?, None)))),
            Actor::Features(p) => Some(Box::new(move |h: &[Vec<u8>], s: &[Vec<f32>], i: &[&str]| Ok((p.act(h, s, i)?, None)))),
            Actor::Expert(_) => None,
        }
    }

    /// The name reports give it.
    pub fn name(&self) -> &'static str {
        match self {
            Actor::Policy(_) => "vpdd",
            Actor::Mtdt(_) => "video-mtdt",
            Actor::Features(p) => p.representation.baseline(),
            Actor::Expert(_) => "expert",
        }
    }
}

/// One batched decision: histories, robot states, instructions → decisions,
/// with where their time went where the actor reports it.
type Decide<'a> = dyn Fn(&[Vec<u8>], &[Vec<f32>], &[&str]) -> Result<(Vec<Decision>, Option<DecisionTimes>)> + 'a;

pub struct EvalOptions {
    pub tasks: Vec<String>,
    pub episodes: u32,
    pub max_steps: u32,
    /// Episodes run side by side (simulator processes).
    pub parallel: usize,
    /// Goals come from seeds disjoint from the demos' (`collect` uses the config seed).
    pub seed: u64,
    pub out: PathBuf,
    /// Rollouts per task saved as GIFs beside the imagined futures.
    pub gifs: usize,
    pub python: PathBuf,
    pub timeout: Duration,
    pub progress: bool,
    /// The visual shift every episode is rendered under (none by default).
    pub shift: VisualShift,
}

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct EpisodeResult {
    pub task: String,
    pub seed: u64,
    pub success: bool,
    /// Steps until success (or the step limit).
    pub steps: u32,
    /// Where the task's object and the goal were at the start (privileged
    /// simulator state, for [`placement_table`]; absent in older files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object: Option<[f32; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal: Option<[f32; 3]>,
}

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct TaskResult {
    pub task: String,
    pub episodes: u32,
    pub successes: u32,
    pub rate: f64,
    /// Wilson score interval at 95 %.
    pub ci95: [f64; 2],
    pub mean_steps: f64,
}

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct EvalReport {
    /// Who acted: `vpdd`, `video-mtdt` or `expert` (reports older than the field: empty).
    #[serde(default)]
    pub actor: String,
    pub tasks: Vec<TaskResult>,
    pub mean: TaskResult,
    /// Reverse steps per decision; none for the scripted expert.
    pub sample_steps: Option<usize>,
    /// Mean wall time of one batched decision, and per action (÷ episodes in the batch).
    pub ms_per_decision: f64,
    /// Where a mean decision's time went (a VPDD policy; absent in older reports).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decision_parts: Option<DecisionTimes>,
    pub ms_per_action: f64,
    /// Planned actions executed per decision (`eval.execute`); 1 for the expert.
    pub execute: usize,
    /// Batched decisions made (0 for the expert).
    pub decisions: usize,
    /// The evaluation's wall time, and episodes per minute of it.
    pub wall_s: f64,
    pub episodes_per_minute: f64,
    /// CPU seconds of the evaluation, its simulators' included, and episodes
    /// per minute of them (where the OS reports it: Linux).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes_per_cpu_minute: Option<f64>,
    pub episodes: Vec<EpisodeResult>,
    pub gifs: Vec<String>,
    /// The same rollouts as MP4 (H.264), where ffmpeg could write them.
    #[serde(default)]
    pub videos: Vec<String>,
    /// The visual shift the episodes were rendered under; absent: none.
    #[serde(default, skip_serializing_if = "VisualShift::is_none")]
    pub shift: VisualShift,
}

/// The Wilson score interval of `k` successes in `n` trials at 95 %.
pub fn wilson95(k: u32, n: u32) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (z, n, p) = (1.96f64, n as f64, k as f64 / n as f64);
    let centre = (p + z * z / (2.0 * n)) / (1.0 + z * z / n);
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / (1.0 + z * z / n);
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

fn summarise(task: &str, eps: &[&EpisodeResult]) -> TaskResult {
    let n = eps.len() as u32;
    let k = eps.iter().filter(|e| e.success).count() as u32;
    TaskResult {
        task: task.into(),
        episodes: n,
        successes: k,
        rate: if n == 0 { 0.0 } else { k as f64 / n as f64 },
        ci95: wilson95(k, n),
        mean_steps: eps.iter().map(|e| e.steps as f64).sum::<f64>() / n.max(1) as f64,
    }
}

/// One running episode: its simulator, the frames so far, and what to record.
struct Running {
    env: MetaWorld,
    seed: u64,
    frames: Vec<u8>,
    /// The robot's state at the last frame.
    proprio: Vec<f32>,
    /// The object's and the goal's place at the start.
    placement: Option<([f32; 3], [f32; 3])>,
    done: Option<EpisodeResult>,
    record: bool,
    /// The imagined future clip behind each executed action.
    imagined: Vec<Vec<u16>>,
    /// Planned actions still to execute before the next decision (`eval.execute` > 1).
    queued: std::collections::VecDeque<Vec<f32>>,
    last_imagined: Vec<u16>,
}

pub fn evaluate(actor: &Actor, opts: &EvalOptions) -> Result<EvalReport> {
    anyhow::ensure!(
        opts.parallel >= 1 && opts.episodes >= 1 && opts.max_steps >= 1,
        "--parallel, --episodes and --max-steps must be at least 1"
    );
    let started = Instant::now();
    let cpu_before = cpu_seconds();
    let c = actor.config();
    std::fs::create_dir_all(&opts.out).with_context(|| format!("{}: cannot create", opts.out.display()))?;
    let total = opts.tasks.len() as u64 * opts.episodes as u64;
    let bar = if opts.progress { ProgressBar::new(total) } else { ProgressBar::hidden() };
    bar.set_style(ProgressStyle::with_template("eval [{bar:30}] {pos}/{len} episodes {msg} ({elapsed}, eta {eta})")?.progress_chars("=> "));
    let mut envs: Vec<MetaWorld> = Vec::new();
    let (mut results, mut gifs, mut videos) = (Vec::new(), Vec::new(), Vec::new());
    let mut timing = DecisionTiming::default();
    for task in &opts.tasks {
        let instruction = vpdd_sim::tasks::instruction(task).with_context(|| format!("no instruction for task {task}"))?;
        let spec = EnvSpec { shift: opts.shift, ..env_spec(c, task, opts.max_steps) };
        let mut slot = 0u32;
        while slot < opts.episodes {
            let n = (opts.episodes - slot).min(opts.parallel as u32) as usize;
            while envs.len() < n {
                envs.push(MetaWorld::new(spec.clone(), &opts.python, opts.timeout)?);
            }
            let seeds = (slot..slot + n as u32).map(|e| vpdd_sim::collect::episode_seed(opts.seed, task, e, 0));
            let recorded = |i: usize| (slot as usize + i) < opts.gifs;
            let mut running =
                start_episodes(envs.drain(..n).zip(seeds).enumerate().map(|(i, (env, seed))| (env, seed, recorded(i))), &spec)?;
            run_to_end(actor, &mut running, task, instruction, opts.max_steps, &mut timing, &bar)?;
            match actor {
                Actor::Policy(p) => save_rollouts(c, Some(&p.vqvae), &running, task, slot as usize, &opts.out, &mut gifs, &mut videos)?,
                Actor::Mtdt(_) | Actor::Features(_) => {
                    save_rollouts(c, None, &running, task, slot as usize, &opts.out, &mut gifs, &mut videos)?
                }
                Actor::Expert(_) => {}
            }
            let successes = running.iter().filter(|r| r.done.as_ref().is_some_and(|d| d.success)).count();
            bar.set_message(format!("{task}: {successes}/{n} in this batch"));
            results.extend(running.iter_mut().map(|r| r.done.take().expect("every episode ends")));
            envs.extend(running.into_iter().map(|r| r.env));
            slot += n as u32;
        }
    }
    bar.finish_and_clear();
    // The simulators' processes end here, so that their CPU time is counted.
    drop(envs);
    let cpu_s = cpu_before.zip(cpu_seconds()).map(|(a, b)| b - a);
    let per_task: Vec<TaskResult> =
        opts.tasks.iter().map(|t| summarise(t, &results.iter().filter(|e| &e.task == t).collect::<Vec<_>>())).collect();
    let wall_s = started.elapsed().as_secs_f64();
    let report = EvalReport {
        mean: summarise("mean", &results.iter().collect::<Vec<_>>()),
        tasks: per_task,
        actor: actor.name().into(),
        sample_steps: match actor {
            Actor::Policy(p) => Some(p.steps),
            Actor::Features(p) => Some(p.steps),
            Actor::Mtdt(_) | Actor::Expert(_) => None,
        },
        ms_per_decision: timing.ms / timing.decisions.max(1) as f64,
        decision_parts: timing.parts.map(|p| p.scaled(1.0 / timing.decisions.max(1) as f64)),
        ms_per_action: timing.ms / timing.actions.max(1) as f64,
        execute: match actor {
            Actor::Policy(_) | Actor::Mtdt(_) | Actor::Features(_) => c.eval.execute as usize,
            Actor::Expert(_) => 1,
        },
        decisions: timing.decisions,
        wall_s,
        episodes_per_minute: results.len() as f64 / (wall_s / 60.0).max(1e-9),
        cpu_s,
        episodes_per_cpu_minute: cpu_s.map(|s| results.len() as f64 / (s / 60.0).max(1e-9)),
        episodes: results,
        gifs,
        videos,
        shift: opts.shift,
    };
    vpdd_data::atomic::write(&opts.out.join("eval.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
    vpdd_data::atomic::write(&opts.out.join("eval.md"), markdown(&report).as_bytes())?;
    Ok(report)
}

/// The simulator of `task` as `c` renders it (cameras, frame size, crop).
pub fn env_spec(c: &vpdd_config::Config, task: &str, max_steps: u32) -> EnvSpec {
    EnvSpec {
        task: task.into(),
        cameras: c.data.cameras(),
        size: c.data.frame_size,
        crop: c.data.view_crop,
        max_steps,
        shift: Default::default(),
    }
}

/// Episodes reset on their simulators (`(env, seed, recorded)` each), all at once.
fn start_episodes(episodes: impl Iterator<Item = (MetaWorld, u64, bool)>, spec: &EnvSpec) -> Result<Vec<Running>> {
    let mut running: Vec<Running> = episodes
        .map(|(env, seed, record)| Running {
            env,
            seed,
            frames: Vec::new(),
            proprio: Vec::new(),
            placement: None,
            done: None,
            record,
            imagined: Vec::new(),
            queued: Default::default(),
            last_imagined: Vec::new(),
        })
        .collect();
    in_parallel(&mut running, |r| {
        r.env.set_spec(spec.clone())?;
        let first = r.env.reset(r.seed)?;
        r.proprio = vpdd_sim::proprio_of(&first.state)?;
        r.placement = vpdd_sim::object_and_goal(&first.state);
        r.frames = first.frame;
        Ok(())
    })?;
    Ok(running)
}

/// Steps every episode of `running` until it succeeds or reaches `max_steps`.
fn run_to_end(
    actor: &Actor,
    running: &mut [Running],
    task: &str,
    instruction: &str,
    max_steps: u32,
    timing: &mut DecisionTiming,
    bar: &ProgressBar,
) -> Result<()> {
    for t in 0..max_steps {
        let active: Vec<usize> = (0..running.len()).filter(|&i| running[i].done.is_none()).collect();
        if active.is_empty() {
            break;
        }
        let chosen: Vec<(usize, Option<Vec<f32>>)> = match actor.decider() {
            Some(decide) => next_actions(actor.config(), &*decide, running, &active, instruction, timing)?,
            None => active.iter().map(|&i| (i, None)).collect(),
        };
        for (i, success) in step_all(running, &chosen)? {
            let r = &mut running[i];
            if success || t + 1 == max_steps {
                let (object, goal) = (r.placement.map(|p| p.0), r.placement.map(|p| p.1));
                r.done = Some(EpisodeResult { task: task.to_string(), seed: r.seed, success, steps: t + 1, object, goal });
                bar.inc(1);
            }
        }
    }
    Ok(())
}

/// CPU seconds this process and its ended (waited-for) children have used,
/// from /proc/self/stat (Linux; None elsewhere). Its times are in USER_HZ,
/// 100 a second on every Linux.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // The command name may hold spaces; the fields after it are plain numbers.
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    // utime, stime, cutime, cstime: fields 14–17 of the whole line, 12–15 after the name.
    let ticks: Option<Vec<f64>> = fields.get(11..15)?.iter().map(|f| f.parse::<f64>().ok()).collect();
    Some(ticks?.iter().sum::<f64>() / 100.0)
}

/// Batched decisions, their wall time, and the actions executed.
#[derive(Default)]
struct DecisionTiming {
    decisions: usize,
    ms: f64,
    actions: usize,
    /// Summed over the decisions, for a VPDD policy.
    parts: Option<DecisionTimes>,
}

/// The action each of the `active` episodes executes next: the episodes
/// whose queue of planned actions ran out decide again, in one batch, and
/// queue the first `eval.execute` actions of their plan.
fn next_actions(
    c: &vpdd_config::Config,
    decide: &Decide<'_>,
    running: &mut [Running],
    active: &[usize],
    instruction: &str,
    timing: &mut DecisionTiming,
) -> Result<Vec<(usize, Option<Vec<f32>>)>> {
    let frame_bytes = c.data.frame_bytes();
    let f = c.data.clip_frames as usize;
    let deciding: Vec<usize> = active.iter().copied().filter(|&i| running[i].queued.is_empty()).collect();
    if !deciding.is_empty() {
        let histories: Vec<Vec<u8>> = deciding
            .iter()
            .map(|&i| clip_ending_at(&running[i].frames, frame_bytes, running[i].frames.len() / frame_bytes - 1, f, c.data.history_fill))
            .collect();
        let proprio: Vec<Vec<f32>> = deciding.iter().map(|&i| running[i].proprio.clone()).collect();
        let start = Instant::now();
        let (plan, parts) = decide(&histories, &proprio, &vec![instruction; deciding.len()])?;
        if let Some(parts) = parts {
            timing.parts.get_or_insert_with(DecisionTimes::default).add(&parts);
        }
        timing.ms += start.elapsed().as_secs_f64() * 1e3;
        timing.decisions += 1;
        let execute = (c.eval.execute as usize).max(1);
        for (&i, d) in deciding.iter().zip(plan) {
            running[i].queued.extend(d.plan.into_iter().take(execute));
            if running[i].record {
                running[i].last_imagined = d.imagined;
            }
        }
    }
    timing.actions += active.len();
    Ok(active
        .iter()
        .map(|&i| {
            let r = &mut running[i];
            if r.record {
                r.imagined.push(r.last_imagined.clone());
            }
            (i, Some(r.queued.pop_front().expect("a decision queued actions")))
        })
        .collect())
}

/// The GIF and MP4 of each recorded episode of a batch that started at
/// episode `slot` of `task`, beside the futures imagined where a `vqvae`
/// decodes them; their file names are added to `gifs` and `videos`.
#[allow(clippy::too_many_arguments)]
fn save_rollouts(
    c: &vpdd_config::Config,
    vqvae: Option<&TrainedVqVae>,
    running: &[Running],
    task: &str,
    slot: usize,
    out: &Path,
    gifs: &mut Vec<String>,
    videos: &mut Vec<String>,
) -> Result<()> {
    for (i, r) in running.iter().enumerate().filter(|(_, r)| r.record) {
        let path = out.join(format!("rollout-{task}-{}.gif", slot + i));
        let images = rollout_images(c, vqvae, &r.frames, &r.imagined)?;
        save_gif(&images, 10, &path)?;
        gifs.push(path.file_name().unwrap().to_string_lossy().into_owned());
        let mp4 = path.with_extension("mp4");
        // A missing or failing ffmpeg costs the videos, not the evaluation.
        match save_mp4(&images, 10, &mp4) {
            Ok(()) => videos.push(mp4.file_name().unwrap().to_string_lossy().into_owned()),
            Err(e) => eprintln!("warning: no mp4 of the rollout: {e}"),
        }
    }
    Ok(())
}

/// Runs `f` on every episode at once (the simulators are separate processes).
fn in_parallel(running: &mut [Running], f: impl Fn(&mut Running) -> Result<()> + Sync) -> Result<()> {
    std::thread::scope(|s| {
        let handles: Vec<_> = running.iter_mut().map(|r| s.spawn(|| f(r))).collect();
        handles.into_iter().map(|h| h.join().expect("simulator thread")).collect::<Result<Vec<()>>>()
    })?;
    Ok(())
}

/// Steps the chosen episodes with their action, or the scripted expert's where
/// none is given, appending their frames; returns (episode, success).
fn step_all(running: &mut [Running], chosen: &[(usize, Option<Vec<f32>>)]) -> Result<Vec<(usize, bool)>> {
    std::thread::scope(|s| {
        let mut handles = Vec::new();
        for (i, r) in running.iter_mut().enumerate() {
            if let Some((_, a)) = chosen.iter().find(|(j, _)| *j == i) {
                handles.push(s.spawn(move || -> Result<(usize, bool)> {
                    let step = match a {
                        Some(a) => r.env.step(a)?,
                        None => r.env.step_expert(0.0)?,
                    };
                    r.frames.extend_from_slice(&step.frame);
                    r.proprio = vpdd_sim::proprio_of(&step.state)?;
                    Ok((i, step.success))
                }));
            }
        }
        handles.into_iter().map(|h| h.join().expect("simulator thread")).collect()
    })
}

/// The frames of a rollout's GIF and MP4: at each step the frame the robot
/// saw beside the last frame of the future clip the policy imagined there
/// (the frames alone for a policy that imagines none, `vqvae` none).
fn rollout_images(
    c: &vpdd_config::Config,
    vqvae: Option<&TrainedVqVae>,
    frames: &[u8],
    imagined: &[Vec<u16>],
) -> Result<Vec<image::RgbImage>> {
    let (size, views) = (c.data.frame_size, c.data.views());
    let clip_bytes = c.data.frame_bytes() * c.data.clip_frames as usize;
    let real = frames_to_images(frames, size, views);
    let Some(vqvae) = vqvae else {
        return Ok(real.iter().map(|r| upscale(r, 3)).collect());
    };
    let mut dreams = Vec::new();
    for chunk in imagined.chunks(32) {
        let decoded = vpdd_models::vqvae::decode_codes(vqvae, &chunk.concat())?;
        dreams.extend(decoded.chunks(clip_bytes).map(|clip| frames_to_images(clip, size, views).pop().expect("a frame")));
    }
    Ok(real.iter().zip(&dreams).map(|(r, d)| upscale(&grid(&[r.clone(), d.clone()], 2), 3)).collect())
}

pub fn markdown(r: &EvalReport) -> String {
    let row = |t: &TaskResult| {
        format!(
            "| {} | {}/{} | {:.0} % | [{:.0}, {:.0}] % | {:.1} |\n",
            t.task,
            t.successes,
            t.episodes,
            100.0 * t.rate,
            100.0 * t.ci95[0],
            100.0 * t.ci95[1],
            t.mean_steps
        )
    };
    let mut s = String::from("| task | successes | rate | 95 % CI (Wilson) | mean steps |\n|---|---:|---:|---:|---:|\n");
    for t in &r.tasks {
        s += &row(t);
    }
    s += &row(&r.mean);
    s += &match r.sample_steps {
        None if r.actor == "video-mtdt" => format!(
            "\nVideo-MTDT (greedy decoding), {} planned action(s) executed per decision; {:.0} ms per batched decision, \
             {:.0} ms of decision per action; {:.1} episodes per minute\n",
            r.execute, r.ms_per_decision, r.ms_per_action, r.episodes_per_minute
        ),
        None => "\nMeta-World's scripted expert (no sampling)\n".to_string(),
        Some(k) => format!(
            "\n{}{k} reverse steps per decision, {} planned action(s) executed per decision; {:.0} ms per batched decision, \
             {:.0} ms of decision per action; {:.1} episodes per minute\n",
            if r.actor == "vpdd" { String::new() } else { format!("{}: ", r.actor) },
            r.execute,
            r.ms_per_decision,
            r.ms_per_action,
            r.episodes_per_minute
        ),
    };
    if let (Some(cpu), Some(per)) = (r.cpu_s, r.episodes_per_cpu_minute) {
        s += &format!("{:.0} CPU seconds, the simulators' included: {per:.2} episodes per CPU-minute.\n", cpu);
    }
    if let Some(p) = &r.decision_parts {
        s += &format!(
            "A mean decision: VQ-VAE encoding and inputs {:.0} ms, shared embeddings {:.0} ms, p_θ1 {:.0} ms, p_θ2 {:.0} ms, \
             sampler bookkeeping {:.0} ms ({:.0} % of the reverse steps).\n",
            p.encode_ms,
            p.shared_ms,
            p.video_ms,
            p.action_ms,
            p.bookkeeping_ms,
            100.0 * p.bookkeeping_share()
        );
    }
    if r.shift.camera_degrees != 0.0 {
        s += &format!("Under a visual shift: every camera orbited {}° about the table's vertical axis.\n", r.shift.camera_degrees);
    }
    if r.shift.texture {
        s += "Under a visual shift: the table's wood texture swapped for the scene's metal.\n";
    }
    s + &crate::placement::placement_table(&r.episodes)
}

#[cfg(test)]
mod tests {
    use super::cpu_seconds;

    /// CPU time counts this process's work and an ended child's.
    #[test]
    fn cpu_seconds_count_own_work_and_ended_children() {
        let before = cpu_seconds().expect("Linux reports CPU time");
        // Spin until the counter shows 0.2 s of work; on a machine that
        // counted none, give up after a minute of wall time.
        let start = std::time::Instant::now();
        let mut x = 0u64;
        while cpu_seconds().unwrap() - before < 0.2 && start.elapsed().as_secs() < 60 {
            for _ in 0..100_000 {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(std::hint::black_box(1));
            }
        }
        std::hint::black_box(x);
        let own = cpu_seconds().unwrap() - before;
        assert!(own >= 0.2, "a minute of spinning counted as {own} s");
        let child = std::process::Command::new("sh").arg("-c").arg("i=0; while [ $i -lt 300000 ]; do i=$((i+1)); done").status().unwrap();
        assert!(child.success());
        let with_child = cpu_seconds().unwrap() - before - own;
        assert!(with_child >= 0.05, "the child's work counted as {with_child} s");
    }
}
