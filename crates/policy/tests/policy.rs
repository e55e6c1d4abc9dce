//! The policy with small random networks: decisions hold valid tokens and
//! actions inside the tokenizer's bounds, and an evaluation runs through the
//! real simulator and writes its report; the scripted expert runs through the
//! same loop.

use vpdd_config::Config;
use vpdd_policy::offline::{evaluate_offline, markdown, OfflineOptions};
use vpdd_policy::{evaluate, Actor, EvalOptions, Policy};

const TASK: &str = "reach-v3";

fn random_policy() -> Policy {
    tch::manual_seed(0);
    let mut c: Config = vpdd_models::testing::small_diffusion_config();
    c.actions.dims = 4; // Meta-World's action
    c.eval.sample_steps = 4;
    // The evaluation loop then feeds the simulator's robot state to p_θ2.
    c.action_model.proprio = true;
    Policy::random(&c, &[vpdd_sim::tasks::instruction(TASK).unwrap()]).unwrap()
}

/// `episodes` of reach-v3 side by side, at most `max_steps` each, one GIF.
fn eval_options(out: &std::path::Path, episodes: u32, max_steps: u32) -> EvalOptions {
    EvalOptions {
        tasks: vec![TASK.into()],
        episodes,
        max_steps,
        parallel: episodes as usize,
        seed: 5,
        out: out.to_path_buf(),
        gifs: 1,
        python: vpdd_sim::find_python(),
        timeout: std::time::Duration::from_secs(120),
        progress: false,
        shift: Default::default(),
    }
}

#[test]
fn decisions_hold_valid_tokens_and_actions_within_bounds() {
    let policy = random_policy();
    let c = &policy.config;
    let clip = (c.data.clip_frames * c.data.frame_size * c.data.frame_size * 3) as usize;
    let histories: Vec<Vec<u8>> = (0..3).map(|i| (0..clip).map(|p| ((p * (i + 3)) % 251) as u8).collect()).collect();
    let instruction = vpdd_sim::tasks::instruction(TASK).unwrap();
    let state = vec![vec![0.0f32, 0.6, 0.2, 1.0]; 3];
    let decisions = policy.act(&histories, &state, &[instruction; 3]).unwrap();
    assert_eq!(decisions.len(), 3);
    let bounds = policy.tokenizer.bounds();
    for d in &decisions {
        assert_eq!(d.imagined.len(), c.tokens_per_clip() as usize);
        assert!(d.imagined.iter().all(|&v| (v as u32) < c.vqvae.codebook_size), "imagined ids are video codes");
        assert_eq!(d.plan.len(), c.actions.horizon as usize);
        assert_eq!(d.action, d.plan[0]);
        for a in &d.plan {
            assert_eq!(a.len(), 4);
            for (x, [lo, hi]) in a.iter().zip(&bounds) {
                assert!(x >= lo && x <= hi, "action {x} outside [{lo}, {hi}]");
            }
        }
    }
    let e = policy.act(&histories, &state, &["an instruction never embedded"; 3]).unwrap_err().to_string();
    assert!(e.contains("no embedding"), "{e}");
    let e = policy.act(&histories, &[], &[instruction; 3]).unwrap_err().to_string();
    assert!(e.contains("takes 4 proprioceptive values per decision"), "{e}");
}

#[test]
fn an_evaluation_runs_in_the_simulator_and_writes_its_report() {
    let policy = random_policy();
    let out = std::env::temp_dir().join(format!("vpdd-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let opts = eval_options(&out, 1, 3);
    let report = evaluate(&Actor::Policy(&policy), &opts).unwrap();
    assert_eq!(report.episodes.len(), 1);
    assert!(report.episodes[0].steps <= 3);
    assert_eq!(report.tasks[0].episodes, 1);
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap();
    assert_eq!(json["tasks"][0]["task"], TASK);
    let md = std::fs::read_to_string(out.join("eval.md")).unwrap();
    assert!(md.contains(TASK) && md.contains("| mean |"), "{md}");
    let gif = image::open(out.join(&report.gifs[0])).unwrap();
    assert_eq!(gif.width(), 3 * (2 * 16 + 6), "real | imagined, upscaled 3×");
    std::fs::remove_dir_all(out).unwrap();
}

/// With two cameras (`data.cameras`) the simulator's frames are both views
/// stacked, the policy imagines both (twice the tokens of one), p_θ2's
/// frame keypoints read the stacked frame, and the rollout GIF shows both
/// views of the real and the imagined frames.
/// A small random policy on two views (corner2 above corner).
fn two_view_policy() -> Policy {
    tch::manual_seed(0);
    let mut c: Config = vpdd_models::testing::small_diffusion_config();
    c.actions.dims = 4;
    c.eval.sample_steps = 2;
    c.action_model.proprio = true;
    c.action_model.frame_keypoints = 4;
    c.data.cameras = vec![c.data.camera.clone(), "corner".into()];
    c.finetune.warmup_steps = 0; // tiny's warm-up is longer than these few steps
    Config::from_toml_str(&c.to_toml(), "test").unwrap();
    Policy::random(&c, &[vpdd_sim::tasks::instruction(TASK).unwrap()]).unwrap()
}

#[test]
fn a_two_view_policy_runs_in_the_simulator() {
    let policy = two_view_policy();
    let c = &policy.config;
    assert_eq!(c.tokens_per_clip(), 2 * 2 * 8 * 8);
    let out = std::env::temp_dir().join(format!("vpdd-eval-views-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let report = evaluate(&Actor::Policy(&policy), &eval_options(&out, 1, 3)).unwrap();
    assert_eq!(report.episodes.len(), 1);
    let gif = image::open(out.join(&report.gifs[0])).unwrap();
    assert_eq!((gif.width(), gif.height()), (3 * (2 * 16 + 6), 3 * (2 * 16 + 4)), "real | imagined, each two views high");
    std::fs::remove_dir_all(out).unwrap();
}

/// With `eval.execute = 2` an episode decides at every other step: 5 steps
/// take 3 decisions (steps 0, 2, 4), and each executed action is one of the
/// plan's (inside the tokenizer's bounds).
#[test]
fn action_chunks_execute_several_planned_actions_per_decision() {
    let mut policy = random_policy();
    policy.config.eval.execute = 2;
    let out = std::env::temp_dir().join(format!("vpdd-eval-chunks-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let report = evaluate(&Actor::Policy(&policy), &eval_options(&out, 1, 5)).unwrap();
    let steps = report.episodes[0].steps as usize;
    assert_eq!(report.decisions, steps.div_ceil(2), "{steps} steps");
    assert_eq!(report.execute, 2);
    policy.config.eval.execute = 1;
    let report = evaluate(&Actor::Policy(&policy), &eval_options(&out, 1, 5)).unwrap();
    assert_eq!(report.decisions, report.episodes[0].steps as usize);
    std::fs::remove_dir_all(out).unwrap();
}

#[test]
fn the_scripted_expert_succeeds_on_the_evaluation_goals() {
    let c = random_policy().config;
    let out = std::env::temp_dir().join(format!("vpdd-eval-expert-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let opts = eval_options(&out, 2, 150);
    let report = evaluate(&Actor::Expert(&c), &opts).unwrap();
    assert_eq!(report.mean.successes, 2, "{:?}", report.episodes);
    assert!(report.episodes.iter().all(|e| e.steps < 150), "success ends an episode early: {:?}", report.episodes);
    assert!(report.gifs.is_empty(), "the expert imagines nothing to show");
    assert!(std::fs::read_to_string(out.join("eval.md")).unwrap().contains("scripted expert"));
    std::fs::remove_dir_all(out).unwrap();
}

#[test]
fn the_wilson_interval_matches_its_formula() {
    let [lo, hi] = vpdd_policy::eval::wilson95(10, 20);
    assert!((lo - 0.2993).abs() < 1e-3 && (hi - 0.7007).abs() < 1e-3, "[{lo}, {hi}]");
    let [lo, hi] = vpdd_policy::eval::wilson95(0, 20);
    assert!(lo == 0.0 && (hi - 0.1611).abs() < 1e-3, "[{lo}, {hi}]");
}

/// The GIF at `path` of episode 0's history clip ending at `step` and its
/// future: the history's frames twice side by side, then the future's, the
/// real one on the right (palette colours: within 25 dB of the demo's frames).
fn assert_prediction_gif_shows_the_real_future(policy: &Policy, ds: &vpdd_data::EpisodeDataset, step: usize, path: &std::path::Path) {
    use image::AnimationDecoder;
    let c = &policy.config;
    let (fb, f, size, views) = (c.data.frame_bytes(), c.data.clip_frames as usize, c.data.frame_size, c.data.views());
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let frames: Vec<_> = image::codecs::gif::GifDecoder::new(file).unwrap().into_frames().map(|x| x.unwrap().into_buffer()).collect();
    assert_eq!(frames.len(), 2 * f, "the history's frames, then the future's");
    // 3× upscaled, two images of size × views·size with 2-pixel gutters
    assert_eq!(frames[0].dimensions(), (3 * (2 * size + 6), 3 * (views * size + 4)));
    let ep = ds.episode(0).unwrap();
    let n = ep.frames.len() / fb;
    let real = vpdd_data::tokens::clip_ending_at(&ep.frames, fb, (step + c.data.future_gap as usize).min(n - 1), f, c.data.history_fill);
    // one pixel per 3×3 block of the image at left `x0` of a GIF frame
    let half = |frame: &image::RgbaImage, x0: u32| -> Vec<u8> {
        let mut out = Vec::new();
        for y in 0..views * size {
            for x in 0..size {
                out.extend_from_slice(&frame.get_pixel(3 * (x0 + x) + 1, 3 * (2 + y) + 1).0[..3]);
            }
        }
        out
    };
    let (left, right) = (2, size + 4);
    assert_eq!(half(&frames[0], left), half(&frames[0], right), "the history is shown on both sides");
    for t in 0..f {
        let psnr = vpdd_data::clips::psnr(&half(&frames[f + t], right), &real[t * fb..(t + 1) * fb]);
        assert!(psnr > 25.0, "future frame {t}: the right half is the real future ({psnr:.1} dB)");
    }
}

/// The offline diagnostic on a real held-out demo: SSIM of every sample
/// beside PSNR, and, given I3D weights (random here), FVD of the predicted
/// and of the copied clips, each view a video of its own.
#[test]
fn the_offline_diagnostic_scores_ssim_and_with_i3d_weights_fvd() {
    let mut policy = two_view_policy();
    let dir = std::env::temp_dir().join(format!("vpdd-offline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut opts = vpdd_sim::CollectOptions::from_config(&policy.config, dir.join("heldout"));
    (opts.tasks, opts.demos_per_task, opts.processes, opts.progress) = (vec![TASK.into()], 1, 1, false);
    opts.python = vpdd_sim::find_python();
    vpdd_sim::collect_demos(&opts).unwrap();
    let ds = vpdd_data::EpisodeDataset::open(&dir.join("heldout")).unwrap();

    let r = evaluate_offline(&policy, &ds, &OfflineOptions::new(3, 2), &dir.join("plain")).unwrap();
    let t = &r.tasks[0];
    assert_eq!(t.samples, 3);
    // seeded by the config: a rerun on the same weights gives the same figures
    let again = evaluate_offline(&policy, &ds, &OfflineOptions::new(3, 2), &dir.join("again")).unwrap();
    assert_eq!(serde_json::to_string(&again).unwrap(), serde_json::to_string(&r).unwrap(), "a rerun is the same");
    // each probe's record: the demo's own expert action at its step, the seed that fixes its scene
    let (ep, dims) = (ds.episode(0).unwrap(), ds.meta.spec.action_dims as usize);
    assert_eq!(t.probes.len(), 3);
    for p in &t.probes {
        assert_eq!(p.expert, ep.actions[p.step * dims..(p.step + 1) * dims], "{p:?}");
        assert_eq!((p.episode, p.seed, p.executed.len()), (0, ds.meta.episodes[0].seed, dims), "{p:?}");
    }
    assert_eq!(t.samples_early, t.probes.iter().filter(|p| p.fraction < vpdd_policy::offline::EARLY).count());
    assert_prediction_gif_shows_the_real_future(
        &policy,
        &ds,
        t.probes[vpdd_policy::offline::GIF_PROBE].step,
        &dir.join("plain").join(&r.gifs[0]),
    );
    assert_eq!(r.gifs, ["predict-reach-v3.gif"]);
    assert!(r.mean.probes.is_empty(), "the mean row holds no probes of its own");
    assert!(t.blind_error_early.is_none() && !markdown(&r).contains("scene-blind"));
    // the scene-blind reference of the held-out demo itself: its median is that demo's own action
    let blind = vpdd_policy::offline::SceneBlind::of_demos(&ds, None).unwrap();
    let r =
        evaluate_offline(&policy, &ds, &OfflineOptions { blind: Some(&blind), ..OfflineOptions::new(3, 1) }, &dir.join("blind")).unwrap();
    // one probe a batch: the GIF's probe is found across batches
    assert!(r.gifs.len() == 1 && dir.join("blind").join(&r.gifs[0]).is_file(), "{:?}", r.gifs);
    let t = &r.tasks[0];
    assert_eq!((t.blind_error_early, t.blind_error_late), (Some(0.0), Some(0.0)), "{t:?}");
    assert!(markdown(&r).contains("scene-blind reference, early / later"), "{}", markdown(&r));
    assert!(t.ssim_predicted > -1.0 && t.ssim_predicted < 1.0, "{t:?}");
    assert!(t.ssim_copy_clip > 0.0 && t.ssim_copy_clip <= 1.0, "consecutive frames of one scene are alike: {t:?}");
    assert!((0.0..=1.0).contains(&t.token_accuracy_predicted), "{t:?}");
    assert!(t.token_accuracy_copy_clip > 0.2 && t.token_accuracy_copy_clip <= 1.0, "the still background keeps its codes: {t:?}");
    assert!(t.fvd_predicted.is_none() && !markdown(&r).contains("FVD"));

    let weights = dir.join("i3d.safetensors");
    vpdd_models::testing::save_random_i3d(&weights, 1);
    policy.config.eval.i3d = Some(weights);
    let r = evaluate_offline(&policy, &ds, &OfflineOptions::new(3, 2), &dir.join("fvd")).unwrap();
    for t in r.tasks.iter().chain([&r.mean]) {
        let (p, h) = (t.fvd_predicted.unwrap(), t.fvd_copy_clip.unwrap());
        assert!(p.is_finite() && h.is_finite() && p > -1e-6 && h > -1e-6, "{t:?}");
    }
    assert!(r.tasks[0].fvd_predicted.unwrap() > 0.0, "random predictions are not the real clips");
    assert!(markdown(&r).contains("predicted FVD"), "{}", markdown(&r));
    let json = std::fs::read_to_string(dir.join("fvd/offline.json")).unwrap();
    assert!(json.contains("fvd_predicted"), "{json}");
    policy.config.eval.i3d = Some(dir.join("absent.safetensors"));
    let e = format!("{:#}", evaluate_offline(&policy, &ds, &OfflineOptions::new(3, 2), &dir.join("x")).err().unwrap());
    assert!(e.contains("absent.safetensors"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}

/// A baseline's decisions on two constant history clips: H planned actions
/// each, inside the tokenizer's bounds, and no imagined future.
fn plans_within_bounds_without_a_future(
    c: &Config,
    act: impl Fn(&[Vec<u8>], &[Vec<f32>], &[&str]) -> anyhow::Result<Vec<vpdd_policy::Decision>>,
) {
    let clip = c.data.clip_frames as usize * c.data.frame_bytes();
    let instruction = vpdd_sim::tasks::instruction(TASK).unwrap();
    let decisions = act(&[vec![90u8; clip], vec![10u8; clip]], &vec![vec![0.0, 0.6, 0.2, 1.0]; 2], &[instruction; 2]).unwrap();
    for d in &decisions {
        assert_eq!(d.plan.len(), c.actions.horizon as usize);
        assert!(d.plan.iter().flatten().all(|x| (-1.0..=1.0).contains(x)) && d.imagined.is_empty(), "{d:?}");
    }
}

/// Video-MTDT decides through the same evaluation loop as VPDD: H planned
/// actions inside the tokenizer's bounds, no imagined future, and rollouts
/// of the real frames alone.
#[test]
fn video_mtdt_runs_through_the_same_evaluation_loop() {
    let policy = vpdd_policy::mtdt::MtdtPolicy::random_beside(random_policy());
    let c = &policy.config;
    let clip = c.data.clip_frames as usize * c.data.frame_bytes();
    let instruction = vpdd_sim::tasks::instruction(TASK).unwrap();
    plans_within_bounds_without_a_future(c, |h, s, i| policy.act(h, s, i));
    let e = policy.act(&[vec![0u8; clip]], &[], &[instruction]).unwrap_err().to_string();
    assert!(e.contains("proprioceptive"), "{e}");
    let out = std::env::temp_dir().join(format!("vpdd-eval-mtdt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let report = evaluate(&Actor::Mtdt(&policy), &eval_options(&out, 1, 3)).unwrap();
    assert_eq!((report.actor.as_str(), report.episodes.len(), report.sample_steps), ("video-mtdt", 1, None));
    let gif = image::open(out.join(&report.gifs[0])).unwrap();
    assert_eq!((gif.width(), gif.height()), (3 * 16, 3 * 16), "the real frames alone");
    assert!(vpdd_policy::eval::markdown(&report).contains("Video-MTDT"));
    std::fs::remove_dir_all(out).unwrap();
}

/// The SODA baseline decides through the same loop: H planned actions
/// inside the tokenizer's bounds from the VQ-VAE's tokens of the history
/// clip, no imagined future, and its reports name it.
#[test]
fn soda_runs_through_the_same_evaluation_loop() {
    let policy = vpdd_policy::features::FeaturePolicy::random_soda_beside(random_policy());
    let c = &policy.config;
    plans_within_bounds_without_a_future(c, |h, s, i| policy.act(h, s, i));
    let out = std::env::temp_dir().join(format!("vpdd-eval-soda-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let report = evaluate(&Actor::Features(&policy), &eval_options(&out, 1, 3)).unwrap();
    assert_eq!((report.actor.as_str(), report.episodes.len(), report.sample_steps), ("soda", 1, Some(c.eval.sample_steps as usize)));
    assert!(vpdd_policy::eval::markdown(&report).contains("soda: "));
    std::fs::remove_dir_all(out).unwrap();
}
