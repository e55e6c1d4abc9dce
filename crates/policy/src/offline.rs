//! `vpdd eval offline`: the policy on held-out demo steps, without the
//! simulator. It measures what closed-loop success depends on, in seconds:
//!
//! - the executed action: the first decoded action of a full reverse
//!   process from all-[MASK] against the expert's action at that step, in
//!   action units (mean absolute error per dimension);
//! - the imagined future: the decoded future clip against the real one
//!   (PSNR and SSIM), next to the trivial predictors that copy the history
//!   clip or its last frame, and to the VQ-VAE's own reconstruction of the
//!   real future (the ceiling of any prediction through its codes); with
//!   I3D weights (`eval.i3d`), also the Fréchet Video Distance of the
//!   predicted clips, and of the copied history clips, to the real ones.
//!
//! Token accuracy at a random diffusion step cannot show failure (most
//! tokens are unmasked at small k); these can.

use crate::policy::Policy;
use anyhow::{ensure, Context, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;
use tch::Tensor;
use vpdd_data::clips::{psnr, ssim};
use vpdd_data::tokens::clip_ending_at;
use vpdd_data::visual::{frames_to_images, grid, save_png, upscale};
use vpdd_data::EpisodeDataset;
use vpdd_models::i3d::{frechet_distance_of_features, I3d};

/// One held-out step: an episode of the dataset and the step its history clip ends at.
#[derive(Debug, Clone, Copy)]
struct Probe {
    episode: usize,
    step: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct OfflineTask {
    pub task: String,
    pub samples: usize,
    /// Mean |decoded first action − expert action| per action dimension.
    pub action_mae: Vec<f64>,
    /// The mean over the dimensions of `action_mae`.
    pub action_error: f64,
    /// `action_error` over the probes in the first [`EARLY`] of their
    /// episode (the reach from the start pose, which the scene alone
    /// decides: the robot starts in the same pose in every episode) and over
    /// the rest.
    pub action_error_early: f64,
    pub action_error_late: f64,
    /// The probes in the first [`EARLY`] of their episode.
    pub samples_early: usize,
    /// The [`SceneBlind`] reference's error on the same probes, early and
    /// later (when the training demos were given).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub blind_error_early: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub blind_error_late: Option<f64>,
    /// PSNR (dB) of the decoded predicted future clip against the real one.
    pub psnr_predicted: f64,
    /// PSNR of the history clip taken as the prediction.
    pub psnr_copy_clip: f64,
    /// PSNR of the history's last frame repeated over the clip.
    pub psnr_copy_last: f64,
    /// PSNR of the VQ-VAE's reconstruction of the real future.
    pub psnr_reconstruction: f64,
    /// Mean SSIM of the predicted future clip against the real one.
    pub ssim_predicted: f64,
    /// Mean SSIM of the history clip taken as the prediction.
    pub ssim_copy_clip: f64,
    /// The fraction of the predicted future clip's codes that equal the
    /// VQ-VAE's codes of the real future clip (every position is sampled from
    /// [MASK], so none is given away).
    pub token_accuracy_predicted: f64,
    /// The same fraction for the history clip's codes taken as the prediction.
    pub token_accuracy_copy_clip: f64,
    /// FVD of the predicted future clips to the real ones (with I3D weights).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fvd_predicted: Option<f64>,
    /// FVD of the history clips taken as the prediction.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fvd_copy_clip: Option<f64>,
    /// Every probe's step and actions, for splitting the error by step or
    /// by the scene (empty in the mean row).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub probes: Vec<ProbeAction>,
}

/// The part of an episode whose probes count as early.
pub const EARLY: f64 = 0.15;

/// The scene-blind reference of the action error: at each step, the median
/// (per dimension) of the training demos' actions at that step of an episode
/// of the same task. It knows how far into the episode a step is and never
/// where the objects are, so a policy whose error is not below its error has
/// not learnt to read the scene (the way copying the history clip is the
/// reference of the imagined future).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneBlind {
    /// Per task, per step, the median action.
    per_task: BTreeMap<String, Vec<Vec<f32>>>,
}

impl SceneBlind {
    /// From the demos of `ds`, the first `demos_per_task` of each task (all when None), as fine-tuning picks them.
    pub fn of_demos(ds: &EpisodeDataset, demos_per_task: Option<u32>) -> Result<Self> {
        let dims = ds.meta.spec.action_dims as usize;
        ensure!(dims > 0, "{}: the scene-blind reference needs demos with actions", ds.dir.display());
        let mut by_task: BTreeMap<String, Vec<Vec<f32>>> = BTreeMap::new();
        for (i, e) in ds.meta.episodes.iter().enumerate() {
            let demos = by_task.entry(e.task.clone()).or_default();
            if demos_per_task.is_none_or(|n| demos.len() < n as usize) {
                demos.push(ds.actions(i)?);
            }
        }
        let per_task = by_task
            .into_iter()
            .map(|(task, demos)| {
                let longest = demos.iter().map(|a| a.len() / dims).max().unwrap_or(0);
                let steps = (0..longest)
                    .map(|t| {
                        (0..dims).map(|d| median(demos.iter().filter(|a| a.len() / dims > t).map(|a| a[t * dims + d]).collect())).collect()
                    })
                    .collect();
                (task, steps)
            })
            .collect();
        Ok(Self { per_task })
    }

    /// The reference's action at `step` of an episode of `task`: beyond the
    /// longest demo, its last step's; None for a task without demos.
    pub fn action(&self, task: &str, step: usize) -> Option<&[f32]> {
        let steps = self.per_task.get(task)?;
        steps.get(step.min(steps.len().checked_sub(1)?)).map(Vec::as_slice)
    }
}

/// The median of `values` (the mean of the middle two for an even count).
fn median(mut values: Vec<f32>) -> f32 {
    values.sort_by(f32::total_cmp);
    let n = values.len();
    match n {
        0 => 0.0,
        _ if n % 2 == 1 => values[n / 2],
        _ => 0.5 * (values[n / 2 - 1] + values[n / 2]),
    }
}

/// What [`evaluate_offline`] measures beyond its defaults.
#[derive(Debug, Clone, Copy)]
pub struct OfflineOptions<'a> {
    /// Held-out steps per task, and how many are decided in one batch.
    pub samples: usize,
    pub batch: usize,
    /// The scene-blind reference of the policy's training demos, scored on the same probes.
    pub blind: Option<&'a SceneBlind>,
    /// Each probe's history clip replaced by its last frame repeated: the
    /// scene as it is, without the motion the clip shows, to measure how
    /// much the actions copy the motion so far rather than read the scene.
    pub still_history: bool,
}

impl OfflineOptions<'_> {
    pub fn new(samples: usize, batch: usize) -> Self {
        Self { samples, batch, blind: None, still_history: false }
    }
}

/// One held-out step's executed action against the expert's.
#[derive(Debug, Clone, Serialize)]
pub struct ProbeAction {
    /// The episode's index in the dataset and its seed (which fixes the scene).
    pub episode: usize,
    pub seed: u64,
    pub step: usize,
    /// `step` over the episode's length.
    pub fraction: f64,
    pub expert: Vec<f32>,
    pub executed: Vec<f32>,
}

#[derive(Debug, Clone, Serialize)]
pub struct OfflineReport {
    pub tasks: Vec<OfflineTask>,
    pub mean: OfflineTask,
    pub sample_steps: usize,
    pub strips: Vec<String>,
    /// One GIF per task of its probe [`GIF_PROBE`]: the history, then the imagined | real future.
    pub gifs: Vec<String>,
}

/// The probe of each task whose imagined future the offline diagnostic
/// shows as a GIF.
pub const GIF_PROBE: usize = 1;

/// The file name of `task`'s GIF of an imagined future, in the diagnostic's folder.
pub fn gif_name(task: &str) -> String {
    format!("predict-{task}.gif")
}

/// `n` probes spread over the episodes of `episodes` (indices into the
/// dataset): episode i % E, at evenly spaced fractions of its length, so
/// that early (reaching) and late (manipulating) steps both appear.
fn probes(ds: &EpisodeDataset, episodes: &[usize], n: usize) -> Vec<Probe> {
    (0..n)
        .map(|i| {
            let episode = episodes[i % episodes.len()];
            let len = ds.meta.episodes[episode].length as usize;
            // the golden-ratio sequence covers [0, 1) evenly for any n
            let frac = (i as f64 * 0.618_033_988_75).fract();
            Probe { episode, step: ((frac * len as f64) as usize).min(len.saturating_sub(1)) }
        })
        .collect()
}

/// A clip of `frames` frames of `frame_bytes` each, made of `clip`'s last
/// frame repeated: the trivial predictor of the future, and the still
/// history of `--still-history`.
fn last_frame_repeated(clip: &[u8], frame_bytes: usize, frames: usize) -> Vec<u8> {
    clip[(frames - 1) * frame_bytes..].repeat(frames)
}

/// I3D features of the real, predicted and copied future clips of one task.
struct TaskFeatures {
    real: Tensor,
    predicted: Tensor,
    copied: Tensor,
}

/// Clips of `frames` multi-view frames (each its `views` images of `image`
/// bytes in turn) as single-view clips, each view's frames together.
fn views_as_clips(clips: &[u8], frames: usize, views: usize, image: usize) -> Vec<u8> {
    if views == 1 {
        return clips.to_vec();
    }
    let mut out = Vec::with_capacity(clips.len());
    for clip in clips.chunks_exact(frames * views * image) {
        for v in 0..views {
            for t in 0..frames {
                let at = (t * views + v) * image;
                out.extend_from_slice(&clip[at..at + image]);
            }
        }
    }
    out
}

/// FVD of the predicted and the copied clips to the real ones.
fn fvd_of(f: &TaskFeatures) -> Result<(f64, f64)> {
    Ok((frechet_distance_of_features(&f.real, &f.predicted)?, frechet_distance_of_features(&f.real, &f.copied)?))
}

/// Evaluates `policy` on `samples` held-out steps per task of `ds` (demos
/// the policy was not trained on), in batches of `batch`; writes a strip per
/// task to `out` (4 rows: history's last frame | real future | predicted |
/// reconstruction, the last frame of each clip).
pub fn evaluate_offline(policy: &Policy, ds: &EpisodeDataset, opts: &OfflineOptions, out: &Path) -> Result<OfflineReport> {
    let OfflineOptions { samples, batch, blind, still_history } = *opts;
    ensure!(samples >= 1 && batch >= 1, "samples and batch must be at least 1");
    let c = &policy.config;
    ds.require_frames(&c.data)?;
    let i3d = match &c.eval.i3d {
        Some(path) => {
            ensure!(samples >= 2, "FVD (eval.i3d) needs at least 2 samples per task");
            Some(I3d::load(path, policy.vqvae.vs.device())?)
        }
        None => None,
    };
    std::fs::create_dir_all(out)?;
    // The futures and actions are sampled: seeding makes a rerun of the
    // diagnostic on the same weights give the same figures.
    tch::manual_seed(c.seed as i64);
    let (size, views) = (c.data.frame_size, c.data.views());
    let (fb, f, fill) = (c.data.frame_bytes(), c.data.clip_frames as usize, c.data.history_fill);
    let gap = c.data.future_gap as usize;
    let dims = c.action_dims() as usize;
    let p_dims = policy.proprio_dims();
    let mut tasks = Vec::new();
    let (mut strips, mut gifs) = (Vec::new(), Vec::new());
    let mut features: Vec<TaskFeatures> = Vec::new();
    for task in ds.task_stats().iter().map(|s| &s.task) {
        let episodes: Vec<usize> = (0..ds.len()).filter(|&i| &ds.meta.episodes[i].task == task).collect();
        let instruction = ds.meta.episodes[episodes[0]].instruction.clone();
        let probes = probes(ds, &episodes, samples);
        let mut acc = Sums::new(dims);
        let mut probe_actions = Vec::new();
        let mut strip_rows = Vec::new();
        // every clip of the task, for FVD: real, predicted, copied history
        let mut clips: [Vec<u8>; 3] = Default::default();
        for (first, chunk) in probes.chunks(batch).enumerate().map(|(k, c)| (k * batch, c)) {
            let (mut histories, mut futures, mut experts, mut proprio) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for p in chunk {
                let ep = ds.episode(p.episode)?;
                let n = ep.frames.len() / fb;
                let history = clip_ending_at(&ep.frames, fb, p.step, f, fill);
                histories.push(if still_history { last_frame_repeated(&history, fb, f) } else { history });
                futures.push(clip_ending_at(&ep.frames, fb, (p.step + gap).min(n - 1), f, fill));
                experts.push(ep.actions[p.step * dims..(p.step + 1) * dims].to_vec());
                if p_dims > 0 {
                    ensure!(
                        ep.proprio.len() >= (p.step + 1) * p_dims,
                        "the policy takes proprioception and the held-out demos in {} hold none; collect them again",
                        ds.dir.display()
                    );
                    proprio.push(ep.proprio[p.step * p_dims..(p.step + 1) * p_dims].to_vec());
                }
            }
            let decisions = policy.act(&histories, &proprio, &vec![instruction.as_str(); chunk.len()])?;
            let imagined: Vec<u16> = decisions.iter().flat_map(|d| d.imagined.iter().copied()).collect();
            let predicted = vpdd_models::vqvae::decode_codes(&policy.vqvae, &imagined)?;
            let real_codes = vpdd_models::vqvae::encode_clips(&policy.vqvae, &futures.concat())?;
            let reconstructed = vpdd_models::vqvae::decode_codes(&policy.vqvae, &real_codes)?;
            let history_codes = vpdd_models::vqvae::encode_clips(&policy.vqvae, &histories.concat())?;
            let codes = real_codes.len() / chunk.len();
            let clip = f * fb;
            for (i, d) in decisions.iter().enumerate() {
                let (h, real) = (&histories[i], &futures[i]);
                let (pred, rec) = (&predicted[i * clip..(i + 1) * clip], &reconstructed[i * clip..(i + 1) * clip]);
                let last = last_frame_repeated(h, fb, f);
                let s = size as usize;
                let real_code = &real_codes[i * codes..(i + 1) * codes];
                let scores = [
                    psnr(pred, real),
                    psnr(h, real),
                    psnr(&last, real),
                    psnr(rec, real),
                    ssim(pred, real, s),
                    ssim(h, real, s),
                    token_agreement(&d.imagined, real_code),
                    token_agreement(&history_codes[i * codes..(i + 1) * codes], real_code),
                ];
                let episode = chunk[i].episode;
                let fraction = chunk[i].step as f64 / ds.meta.episodes[episode].length as f64;
                let reference = match blind {
                    Some(b) => Some(b.action(task, chunk[i].step).with_context(|| {
                        format!("the scene-blind reference has no demos of {task}; give the demos the policy was trained on")
                    })?),
                    None => None,
                };
                acc.add(&d.action, &experts[i], fraction < EARLY, reference, scores);
                probe_actions.push(ProbeAction {
                    episode,
                    seed: ds.meta.episodes[episode].seed,
                    step: chunk[i].step,
                    fraction,
                    expert: experts[i].clone(),
                    executed: d.action.clone(),
                });
                if i3d.is_some() {
                    for (all, clip) in clips.iter_mut().zip([real, pred, h]) {
                        all.extend_from_slice(clip);
                    }
                }
                // The task's second probe, where there is one: the first is
                // its episode's start, whose history clip is the first frame.
                if first + i == GIF_PROBE.min(probes.len() - 1) {
                    let name = gif_name(task);
                    crate::predict::write_prediction_gif(h, pred, real, size, views, &out.join(&name))?;
                    gifs.push(name);
                }
                if strip_rows.len() < 4 * 4 {
                    let frame = |x: &[u8]| frames_to_images(&x[(f - 1) * fb..], size, views).remove(0);
                    strip_rows.extend([frame(h), frame(real), frame(pred), frame(rec)]);
                }
            }
        }
        let name = format!("offline-{task}.png");
        save_png(&upscale(&grid(&strip_rows, 4), 2), &out.join(&name))?;
        strips.push(name);
        let mut result = acc.result(task);
        result.probes = probe_actions;
        if let Some(net) = &i3d {
            // each view of a multi-view frame is a video of its own
            let image = fb / views as usize;
            let [real, predicted, copied] =
                clips.map(|x| net.clip_features(&views_as_clips(&x, f, views as usize, image), f, size as usize, 8));
            let f = TaskFeatures { real: real?, predicted: predicted?, copied: copied? };
            let (p, h) = fvd_of(&f)?;
            (result.fvd_predicted, result.fvd_copy_clip) = (Some(p), Some(h));
            features.push(f);
        }
        tasks.push(result);
    }
    let mut total = Sums::new(dims);
    for t in &tasks {
        total.merge(t);
    }
    let mut mean = total.result("mean");
    if !features.is_empty() {
        // over every task's clips together, not the mean of the tasks' FVDs
        let cat = |pick: fn(&TaskFeatures) -> &Tensor| Tensor::cat(&features.iter().map(pick).collect::<Vec<_>>(), 0);
        let all = TaskFeatures { real: cat(|f| &f.real), predicted: cat(|f| &f.predicted), copied: cat(|f| &f.copied) };
        let (p, h) = fvd_of(&all)?;
        (mean.fvd_predicted, mean.fvd_copy_clip) = (Some(p), Some(h));
    }
    let report = OfflineReport { mean, tasks, sample_steps: policy.steps, strips, gifs };
    vpdd_data::atomic::write(&out.join("offline.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
    vpdd_data::atomic::write(&out.join("offline.md"), markdown(&report).as_bytes())?;
    Ok(report)
}

impl OfflineTask {
    /// The task's mean scores, in the order of [`Sums::scores`].
    fn scores(&self) -> [f64; SCORES] {
        [
            self.psnr_predicted,
            self.psnr_copy_clip,
            self.psnr_copy_last,
            self.psnr_reconstruction,
            self.ssim_predicted,
            self.ssim_copy_clip,
            self.token_accuracy_predicted,
            self.token_accuracy_copy_clip,
        ]
    }
}

/// The per-sample scores, in the order of [`Sums::scores`]: PSNR predicted,
/// copied clip, copied last frame, reconstruction; SSIM predicted, copied
/// clip; token accuracy predicted, copied clip.
const SCORES: usize = 8;

/// The fraction of positions where two code sequences of one length agree.
fn token_agreement(a: &[u16], b: &[u16]) -> f64 {
    assert_eq!(a.len(), b.len(), "code sequences of different lengths");
    a.iter().zip(b).filter(|(x, y)| x == y).count() as f64 / a.len().max(1) as f64
}

/// Running sums of one task's figures.
struct Sums {
    n: usize,
    abs: Vec<f64>,
    /// Probes early in their episode, and their error summed over the dimensions.
    n_early: usize,
    early: f64,
    /// The scene-blind reference's error summed over the dimensions, early
    /// and later, when it is scored.
    blind: Option<[f64; 2]>,
    scores: [f64; SCORES],
}

impl Sums {
    fn new(dims: usize) -> Self {
        Self { n: 0, abs: vec![0.0; dims], n_early: 0, early: 0.0, blind: None, scores: [0.0; SCORES] }
    }

    fn add(&mut self, action: &[f32], expert: &[f32], early: bool, blind: Option<&[f32]>, scores: [f64; SCORES]) {
        self.n += 1;
        let mut error = 0.0;
        for (s, (&a, &e)) in self.abs.iter_mut().zip(action.iter().zip(expert)) {
            let off = (a as f64 - e as f64).abs();
            *s += off;
            error += off;
        }
        if early {
            self.n_early += 1;
            self.early += error;
        }
        if let Some(b) = blind {
            let sums = self.blind.get_or_insert([0.0; 2]);
            sums[usize::from(!early)] += b.iter().zip(expert).map(|(&b, &e)| (b as f64 - e as f64).abs()).sum::<f64>();
        }
        for (s, p) in self.scores.iter_mut().zip(scores) {
            *s += p;
        }
    }

    /// Adds a finished task's means back as sums (the mean over all samples).
    fn merge(&mut self, t: &OfflineTask) {
        let n = t.samples as f64;
        self.n += t.samples;
        self.n_early += t.samples_early;
        let dims = t.action_mae.len() as f64;
        self.early += t.action_error_early * t.samples_early as f64 * dims;
        if let (Some(e), Some(l)) = (t.blind_error_early, t.blind_error_late) {
            let sums = self.blind.get_or_insert([0.0; 2]);
            sums[0] += e * t.samples_early as f64 * dims;
            sums[1] += l * (t.samples - t.samples_early) as f64 * dims;
        }
        for (s, m) in self.abs.iter_mut().zip(&t.action_mae) {
            *s += m * n;
        }
        for (s, m) in self.scores.iter_mut().zip(t.scores()) {
            *s += m * n;
        }
    }

    fn result(&self, task: &str) -> OfflineTask {
        let n = self.n.max(1) as f64;
        let action_mae: Vec<f64> = self.abs.iter().map(|s| s / n).collect();
        let dims = action_mae.len().max(1) as f64;
        let total: f64 = self.abs.iter().sum();
        let n_late = self.n - self.n_early;
        OfflineTask {
            task: task.to_string(),
            samples: self.n,
            action_error: action_mae.iter().sum::<f64>() / dims,
            action_error_early: self.early / (self.n_early.max(1) as f64 * dims),
            action_error_late: (total - self.early) / (n_late.max(1) as f64 * dims),
            samples_early: self.n_early,
            blind_error_early: self.blind.map(|b| b[0] / (self.n_early.max(1) as f64 * dims)),
            blind_error_late: self.blind.map(|b| b[1] / (n_late.max(1) as f64 * dims)),
            action_mae,
            psnr_predicted: self.scores[0] / n,
            psnr_copy_clip: self.scores[1] / n,
            psnr_copy_last: self.scores[2] / n,
            psnr_reconstruction: self.scores[3] / n,
            ssim_predicted: self.scores[4] / n,
            ssim_copy_clip: self.scores[5] / n,
            token_accuracy_predicted: self.scores[6] / n,
            token_accuracy_copy_clip: self.scores[7] / n,
            fvd_predicted: None,
            fvd_copy_clip: None,
            probes: Vec::new(),
        }
    }
}

pub fn markdown(r: &OfflineReport) -> String {
    let fvd = r.mean.fvd_predicted.is_some();
    let blind = r.mean.blind_error_early.is_some();
    let mut s = String::from("| task | samples | action error (mean abs, x y z grip) | early / later in the episode |");
    s += if blind { " scene-blind reference, early / later |" } else { "" };
    s += " predicted future PSNR | copy history clip | copy last frame | VQ-VAE ceiling | predicted SSIM | copy history SSIM | predicted tokens right | copy history tokens right |";
    s += if fvd { " predicted FVD | copy history FVD |\n" } else { "\n" };
    s += "|---|---:|---|---:|";
    s += if blind { "---:|" } else { "" };
    s += "---:|---:|---:|---:|---:|---:|---:|---:|";
    s += if fvd { "---:|---:|\n" } else { "\n" };
    for t in r.tasks.iter().chain([&r.mean]) {
        let dims: Vec<String> = t.action_mae.iter().map(|v| format!("{v:.3}")).collect();
        s += &format!(
            "| {} | {} | {:.3} ({}) | {:.3} / {:.3} |",
            t.task,
            t.samples,
            t.action_error,
            dims.join(" "),
            t.action_error_early,
            t.action_error_late
        );
        if let (Some(e), Some(l)) = (t.blind_error_early, t.blind_error_late) {
            s += &format!(" {e:.3} / {l:.3} |");
        }
        let [p, h, last, rec, sp, sh, tp, th] = t.scores();
        s += &format!(
            " {p:.2} dB | {h:.2} dB | {last:.2} dB | {rec:.2} dB | {sp:.3} | {sh:.3} | {:.1} % | {:.1} % |",
            100.0 * tp,
            100.0 * th
        );
        if let (Some(p), Some(h)) = (t.fvd_predicted, t.fvd_copy_clip) {
            s += &format!(" {p:.1} | {h:.1} |");
        }
        s += "\n";
    }
    s += &format!(
        "\nFull reverse sampling from all-[MASK], {} steps. Early: the probes in the first {:.0} % of their episode, \
         where the robot leaves the start pose that every episode shares, so that the scene alone decides the action. Strips (last frame of each clip): history | real future | predicted | VQ-VAE reconstruction; \
         GIFs (`predict-TASK.gif`, each task's second probe): the history clip, then the predicted | real future.\n",
        r.sample_steps,
        EARLY * 100.0
    );
    if blind {
        s += "The scene-blind reference acts, at each step, the median of the training demos' actions at that step of their \
              episodes: it never sees the scene, so a policy not below it does not read where the objects are.\n";
    }
    if fvd {
        s += "FVD: Fréchet distance of I3D logits (eval.i3d), each task over its samples, the mean row over all of them; \
              with fewer samples than the logits' 400 dimensions the covariances are rank-deficient, so compare rows of one \
              table, not these figures with published FVD.\n";
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_view_of_multi_view_clips_becomes_a_clip_of_its_own() {
        // 2 clips × 3 frames × 2 views, an image of 2 bytes tagged (clip, frame, view)
        let tag = |c: u8, t: u8, v: u8| [100 * c + 10 * t + v; 2];
        let clips: Vec<u8> = (0..2).flat_map(|c| (0..3).flat_map(move |t| (0..2).flat_map(move |v| tag(c, t, v)))).collect();
        let want: Vec<u8> = (0..2).flat_map(|c| (0..2).flat_map(move |v| (0..3).flat_map(move |t| tag(c, t, v)))).collect();
        assert_eq!(views_as_clips(&clips, 3, 2, 2), want);
        assert_eq!(views_as_clips(&clips, 6, 1, 2), clips, "one view: unchanged");
    }

    #[test]
    fn early_and_late_errors_are_the_means_of_their_probes_in_a_task_and_over_tasks() {
        let scores = [0.0; SCORES];
        // task a: an early probe off by (0.4, 0.2), a late one by (0.1, 0.1)
        let mut a = Sums::new(2);
        a.add(&[0.4, -0.2], &[0.0, 0.0], true, None, scores);
        a.add(&[1.0, 0.1], &[0.9, 0.0], false, None, scores);
        let ra = a.result("a");
        assert_eq!((ra.samples, ra.samples_early), (2, 1));
        assert!((ra.action_error_early - 0.3).abs() < 1e-6, "{}", ra.action_error_early);
        assert!((ra.action_error_late - 0.1).abs() < 1e-6, "{}", ra.action_error_late);
        assert!((ra.action_error - 0.2).abs() < 1e-6, "the overall error is the mean of both");
        // task b: two late probes off by 0.5 in every dimension
        let mut b = Sums::new(2);
        b.add(&[0.5, 0.5], &[0.0, 0.0], false, None, scores);
        b.add(&[0.0, 0.0], &[0.5, -0.5], false, None, scores);
        let rb = b.result("b");
        assert_eq!(rb.samples_early, 0);
        assert_eq!(rb.action_error_early, 0.0, "no early probe: 0, not NaN");
        // the mean row over both tasks is the mean over all four probes
        let mut all = Sums::new(2);
        all.merge(&ra);
        all.merge(&rb);
        let m = all.result("mean");
        assert_eq!((m.samples, m.samples_early), (4, 1));
        assert!((m.action_error_early - 0.3).abs() < 1e-6, "{}", m.action_error_early);
        assert!((m.action_error_late - (0.1 + 0.5 + 0.5) / 3.0).abs() < 1e-6, "{}", m.action_error_late);
        assert!(m.blind_error_early.is_none() && !markdown_has_blind(&m));
    }

    #[test]
    fn token_accuracy_is_the_fraction_of_agreeing_codes_and_merges_as_a_mean_over_samples() {
        assert_eq!(token_agreement(&[1, 2, 3, 4], &[1, 0, 3, 0]), 0.5);
        assert_eq!(token_agreement(&[7; 5], &[7; 5]), 1.0);
        assert_eq!(token_agreement(&[1, 2], &[2, 1]), 0.0);
        let with = |p: f64, h: f64| {
            let mut s = [0.0; SCORES];
            (s[6], s[7]) = (p, h);
            s
        };
        let mut a = Sums::new(1);
        a.add(&[0.0], &[0.0], false, None, with(0.2, 0.6));
        let mut b = Sums::new(1);
        b.add(&[0.0], &[0.0], false, None, with(0.5, 0.9));
        b.add(&[0.0], &[0.0], false, None, with(0.8, 0.3));
        let (ra, rb) = (a.result("a"), b.result("b"));
        assert!((rb.token_accuracy_predicted - 0.65).abs() < 1e-12 && (rb.token_accuracy_copy_clip - 0.6).abs() < 1e-12);
        let mut all = Sums::new(1);
        all.merge(&ra);
        all.merge(&rb);
        let m = all.result("mean");
        assert!((m.token_accuracy_predicted - 0.5).abs() < 1e-12, "the mean of three samples, not of two tasks");
        assert!((m.token_accuracy_copy_clip - 0.6).abs() < 1e-12);
        let r = OfflineReport { tasks: vec![ra, rb], mean: m, sample_steps: 1, strips: vec![], gifs: vec![] };
        assert!(markdown(&r).contains("| 50.0 % | 60.0 % |"), "{}", markdown(&r));
    }

    fn markdown_has_blind(t: &OfflineTask) -> bool {
        let r = OfflineReport { tasks: vec![t.clone()], mean: t.clone(), sample_steps: 1, strips: vec![], gifs: vec![] };
        markdown(&r).contains("scene-blind")
    }

    #[test]
    fn the_scene_blind_reference_is_scored_beside_the_policy_and_merged_over_tasks() {
        let scores = [0.0; SCORES];
        let mut a = Sums::new(2);
        // early: the reference off by (0.5, 0.5); later by (0.2, 0.0), twice
        a.add(&[0.0, 0.0], &[0.0, 0.0], true, Some(&[0.5, -0.5]), scores);
        a.add(&[0.0, 0.0], &[0.0, 0.0], false, Some(&[0.2, 0.0]), scores);
        a.add(&[0.0, 0.0], &[1.0, 1.0], false, Some(&[0.8, 1.0]), scores);
        let ra = a.result("a");
        assert!((ra.blind_error_early.unwrap() - 0.5).abs() < 1e-6, "{ra:?}");
        assert!((ra.blind_error_late.unwrap() - 0.1).abs() < 1e-6, "{ra:?}");
        assert!(markdown_has_blind(&ra));
        let mut b = Sums::new(2);
        b.add(&[0.0, 0.0], &[0.0, 0.0], false, Some(&[0.4, 0.4]), scores);
        let mut all = Sums::new(2);
        all.merge(&ra);
        all.merge(&b.result("b"));
        let m = all.result("mean");
        assert!((m.blind_error_early.unwrap() - 0.5).abs() < 1e-6, "{m:?}");
        assert!((m.blind_error_late.unwrap() - (0.1 + 0.1 + 0.4) / 3.0).abs() < 1e-6, "{m:?}");
    }

    /// A dataset of 1-dimensional demos: (task, actions) each, 2×2-px frames.
    fn demos(dir: &Path, episodes: &[(&str, &[f32])]) -> EpisodeDataset {
        use vpdd_data::episodes::{DatasetSpec, Episode, EpisodeWriter};
        let spec = DatasetSpec {
            producer: "test".into(),
            frame_size: 2,
            camera: "corner2".into(),
            cameras: vec![],
            tasks: vec!["a".into(), "b".into()],
            action_dims: 1,
            proprio_dims: 0,
            settings: serde_json::json!({}),
        };
        let mut w = EpisodeWriter::create_or_resume(dir, spec).unwrap();
        for (slot, (task, actions)) in episodes.iter().enumerate() {
            let frames = vec![0u8; (actions.len() + 1) * 2 * 2 * 3];
            let e = Episode {
                task: task.to_string(),
                slot: slot as u32,
                success: true,
                frames,
                actions: actions.to_vec(),
                ..Default::default()
            };
            w.push(e).unwrap();
        }
        w.finish().unwrap();
        EpisodeDataset::open(dir).unwrap()
    }

    #[test]
    fn the_scene_blind_reference_is_each_steps_median_over_the_demos_that_reach_it() {
        let dir = std::env::temp_dir().join(format!("vpdd-blind-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let ds = demos(&dir, &[("a", &[1.0, 1.0, 0.5]), ("a", &[-1.0, 0.0]), ("b", &[0.25]), ("a", &[0.0, 0.6, -0.5, 0.2])]);
        let all = SceneBlind::of_demos(&ds, None).unwrap();
        // step 0: median of 1, -1, 0; step 1 of 1, 0, 0.6; step 2 of the two demos that reach it; step 3 of one
        assert_eq!(all.action("a", 0), Some(&[0.0][..]));
        assert_eq!(all.action("a", 1), Some(&[0.6][..]));
        assert_eq!(all.action("a", 2), Some(&[0.0][..]));
        assert_eq!(all.action("a", 3), Some(&[0.2][..]));
        assert_eq!(all.action("a", 99), Some(&[0.2][..]), "beyond the longest demo: its last step");
        assert_eq!(all.action("b", 5), Some(&[0.25][..]));
        assert_eq!(all.action("c", 0), None);
        // the first 2 demos of each task, as fine-tuning picks them
        let two = SceneBlind::of_demos(&ds, Some(2)).unwrap();
        assert_eq!(two.action("a", 0), Some(&[0.0][..]), "median of 1 and -1");
        assert_eq!(two.action("a", 1), Some(&[0.5][..]));
        assert_eq!(two.action("a", 7), Some(&[0.5][..]), "the longer of the two has 3 steps");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn median_takes_the_middle_value_or_the_mean_of_the_middle_two() {
        assert_eq!(median(vec![3.0, -1.0, 2.0]), 2.0);
        assert_eq!(median(vec![1.0, 0.0, -1.0, 1.0]), 0.5);
        assert_eq!(median(vec![-1.0]), -1.0);
    }
}
