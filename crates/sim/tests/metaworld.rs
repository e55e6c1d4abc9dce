//! Against the real simulator (Meta-World in the project's virtualenv).

use std::path::PathBuf;
use std::time::Duration;
use vpdd_config::ActionLabels;
use vpdd_data::EpisodeDataset;
use vpdd_sim::collect::{collect_demos, expert_episode, CollectOptions};
use vpdd_sim::{find_python, EnvSpec, MetaWorld, SimError, VisualShift};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vpdd-sim-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// The simulator of `task` through the corner2 camera, unshifted.
fn corner2(task: impl Into<String>, size: u32, crop: f64, max_steps: u32) -> EnvSpec {
    EnvSpec { task: task.into(), cameras: vec!["corner2".into()], size, crop, max_steps, shift: Default::default() }
}

fn options(out: PathBuf) -> CollectOptions {
    CollectOptions {
        out,
        tasks: vec!["button-press-v3".into(), "reach-v3".into()],
        demos_per_task: 2,
        frame_size: 32,
        cameras: vec!["corner2".into()],
        view_crop: 1.0,
        max_steps: 150,
        demo_length: None,
        demo_goals: vpdd_config::DemoGoals::Random,
        noise: 0.0,
        labels: ActionLabels::Executed,
        seed: 0,
        processes: 2,
        keep_failures: false,
        actionless: false,
        max_attempts: 4,
        python: find_python(),
        sim_env: vec![],
        timeout: Duration::from_secs(60),
        progress: false,
    }
}

#[test]
fn collects_successful_demos_that_reopen_and_replay() {
    let out = tmp("collect");
    let summary = collect_demos(&options(out.clone())).unwrap();
    assert_eq!(summary.len(), 2);
    assert!(summary.iter().all(|s| s.kept == 2 && s.successes >= 2));

    let ds = EpisodeDataset::open(&out).unwrap();
    assert_eq!(ds.len(), 4);
    assert_eq!(ds.meta.spec.frame_size, 32);
    for b in &ds.meta.action_bounds {
        assert!(b[0] >= -1.0 && b[1] <= 1.0, "action bounds {b:?}");
    }
    for i in 0..ds.len() {
        let ep = ds.episode(i).unwrap();
        let len = ep.record.length as usize;
        assert!(ep.record.success, "episode {i} kept without success");
        assert_eq!(ep.frames.len(), (len + 1) * 32 * 32 * 3);
        assert_eq!(ep.actions.len(), len * 4);
        assert!(ep.actions.iter().all(|a| (-1.0..=1.0).contains(a)));
        let first = &ep.frames[..32 * 32 * 3];
        let mean = first.iter().map(|&p| p as f64).sum::<f64>() / first.len() as f64;
        let var = first.iter().map(|&p| (p as f64 - mean).powi(2)).sum::<f64>() / first.len() as f64;
        assert!(var.sqrt() > 10.0, "episode {i}: first frame is nearly blank (std {})", var.sqrt());
        assert!(!ep.record.instruction.is_empty());
    }
    // The recorded seed replays the same episode.
    let ep = ds.episode(0).unwrap();
    let spec = corner2(ep.record.task.clone(), 32, 1.0, 150);
    let mut env = MetaWorld::new(spec, &find_python(), Duration::from_secs(60)).unwrap();
    let again = expert_episode(&mut env, ep.record.seed, 0.0, ActionLabels::Executed, None).unwrap();
    assert_eq!(again.actions, ep.actions);
    assert_eq!(again.frames, ep.frames);
    // A second run refuses the complete dataset.
    let e = collect_demos(&options(out.clone())).unwrap_err().to_string();
    assert!(e.contains("complete dataset"), "{e}");
    std::fs::remove_dir_all(out).unwrap();
}

#[test]
fn a_simulator_that_dies_mid_episode_is_a_clear_error_and_leaves_no_complete_dataset() {
    let out = tmp("crash");
    let mut opts = options(out.clone());
    opts.processes = 1;
    opts.tasks = vec!["reach-v3".into()];
    opts.sim_env = vec![("VPDD_SIM_DIE_AFTER_STEPS".into(), "30".into())];
    let e = collect_demos(&opts).unwrap_err().to_string();
    assert!(e.contains("simulator process exited"), "{e}");
    assert!(e.contains("fault injection"), "stderr tail missing: {e}");
    let e = EpisodeDataset::open(&out).err().expect("an incomplete dataset must not open").to_string();
    assert!(e.contains("incomplete"), "{e}");
    std::fs::remove_dir_all(out).unwrap();
}

#[test]
fn a_killed_process_is_restarted_at_the_next_episode_and_bad_names_are_listed() {
    let spec = corner2("reach-v3", 32, 0.5, 50);
    let mut env = MetaWorld::new(spec.clone(), &find_python(), Duration::from_secs(60)).unwrap();
    env.reset(1).unwrap();
    env.step(&[0.1, 0.0, 0.0, 0.0]).unwrap();
    let pid = env.process().unwrap().id();
    std::process::Command::new("kill").arg("-9").arg(pid.to_string()).status().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let e = env.step(&[0.1, 0.0, 0.0, 0.0]).unwrap_err();
    assert!(matches!(e, SimError::Died { .. }), "{e}");
    let first = env.reset(1).unwrap();
    assert_eq!(first.frame.len(), 32 * 32 * 3);
    let s = env.step(&[0.0, 0.0, 0.0, 2.0]).unwrap();
    assert_eq!(s.action, vec![0.0, 0.0, 0.0, 1.0], "actions are clipped to [-1, 1]");

    let e = env.set_spec(EnvSpec { task: "reach-v9".into(), ..spec.clone() }).unwrap_err().to_string();
    assert!(e.contains("reach-v9") && e.contains("reach-v3"), "{e}");
    let e = env.set_spec(EnvSpec { cameras: vec!["nowhere".into()], ..spec }).unwrap_err().to_string();
    assert!(e.contains("corner2"), "{e}");
}

#[test]
fn a_process_whose_pipes_closed_is_replaced_even_before_it_exits() {
    // The simulated crash closes its pipes and lives on for 20 s, so the
    // reset after it cannot learn from the process table that it died.
    let spec = corner2("reach-v3", 32, 0.5, 50);
    let env_vars = vec![("VPDD_SIM_DIE_AFTER_STEPS".into(), "2".into()), ("VPDD_SIM_LINGER_SECONDS".into(), "20".into())];
    let mut env = MetaWorld::with_env(spec, &find_python(), Duration::from_secs(60), env_vars).unwrap();
    env.reset(1).unwrap();
    env.step(&[0.1, 0.0, 0.0, 0.0]).unwrap();
    let e = env.step(&[0.1, 0.0, 0.0, 0.0]).unwrap_err();
    assert!(matches!(e, SimError::Died { .. }), "{e}");
    // Talking to the lingering process again would be another `Died`.
    let first = env.reset(1).expect("a new process for the next episode");
    assert_eq!(first.frame.len(), 32 * 32 * 3);
    env.step(&[0.1, 0.0, 0.0, 0.0]).unwrap();
}

/// A two-camera frame is each camera's own frame of the same state, stacked
/// top to bottom in the order named, after a reset and after a step.
#[test]
fn a_multi_view_frame_is_each_cameras_frame_stacked() {
    let one = |camera: &str| EnvSpec {
        task: "button-press-v3".into(),
        cameras: vec![camera.into()],
        size: 32,
        crop: 0.5,
        max_steps: 20,
        shift: Default::default(),
    };
    let frames = |spec: EnvSpec| {
        let mut env = MetaWorld::new(spec, &find_python(), Duration::from_secs(60)).unwrap();
        let reset = env.reset(3).unwrap().frame;
        (reset, env.step(&[0.5, -0.2, 0.3, 1.0]).unwrap().frame)
    };
    let (a0, a1) = frames(one("corner2"));
    let (b0, b1) = frames(one("corner"));
    let (both0, both1) = frames(EnvSpec { cameras: vec!["corner2".into(), "corner".into()], ..one("corner2") });
    assert_eq!(both0.len(), 2 * 32 * 32 * 3);
    assert_eq!(both0, [a0.clone(), b0].concat(), "reset: corner2's view above corner's");
    assert_eq!(both1, [a1.clone(), b1].concat(), "step: the same");
    assert_ne!(a0, a1, "the step moved the arm");
}

/// A cropped view is the centre of the whole view rendered at the larger
/// size: `crop` 0.5 at 32 px renders at 64 and keeps [16, 48) of each axis.
#[test]
fn a_cropped_frame_is_the_centre_of_the_larger_render() {
    let whole = corner2("door-open-v3", 64, 1.0, 50);
    let mut env = MetaWorld::new(whole.clone(), &find_python(), Duration::from_secs(60)).unwrap();
    let big = env.reset(5).unwrap().frame;
    env.set_spec(EnvSpec { size: 32, crop: 0.5, ..whole }).unwrap();
    let small = env.reset(5).unwrap().frame;
    assert_eq!(small.len(), 32 * 32 * 3);
    let centre: Vec<u8> = (16..48).flat_map(|y| big[(y * 64 + 16) * 3..(y * 64 + 48) * 3].to_vec()).collect();
    assert_eq!(small, centre);
    let e = env.set_spec(corner2("reach-v3", 32, 0.0, 5)).unwrap_err().to_string();
    assert!(e.contains("crop"), "{e}");
}

/// With noise and `ActionLabels::Expert`, a demo goes where the noisy actions
/// take it (the same frames as with executed labels, same seed) but records
/// the expert's clean action there; replaying the executed actions
/// reproduces the frames.
#[test]
fn noisy_demos_can_record_the_experts_clean_actions() {
    let spec = corner2("reach-v3", 32, 1.0, 40);
    let mut env = MetaWorld::new(spec, &find_python(), Duration::from_secs(60)).unwrap();
    let executed = expert_episode(&mut env, 11, 0.3, ActionLabels::Executed, None).unwrap();
    let clean = expert_episode(&mut env, 11, 0.3, ActionLabels::Expert, None).unwrap();
    assert_eq!(executed.frames, clean.frames, "the same noisy rollout");
    assert_eq!(executed.actions.len(), clean.actions.len());
    let diff = executed.actions.iter().zip(&clean.actions).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(diff > 0.1, "labels differ by the noise: {diff}");
    assert!(clean.actions.iter().all(|a| (-1.0..=1.0).contains(a)));
    let mut frames = env.reset(11).unwrap().frame;
    for a in executed.actions.chunks(4) {
        frames.extend(env.step(a).unwrap().frame);
    }
    assert_eq!(frames, executed.frames, "the executed actions replay the rollout");
}

/// `--actionless`: the expert's successful episodes with frames and
/// instructions only, on other goals than the labelled demos' of the same seed.
#[test]
fn actionless_robot_video_keeps_frames_and_instructions_only() {
    let out = tmp("actionless");
    let mut opts = options(out.clone());
    opts.tasks = vec!["reach-v3".into()];
    opts.demos_per_task = 1;
    opts.actionless = true;
    opts.seed = vpdd_sim::collect::ACTIONLESS_SEED_OFFSET;
    collect_demos(&opts).unwrap();
    let ds = EpisodeDataset::open(&out).unwrap();
    assert_eq!((ds.meta.spec.action_dims, ds.meta.spec.proprio_dims, ds.len()), (0, 0, 1));
    assert_eq!(ds.meta.spec.settings["actionless"], true);
    let ep = ds.episode(0).unwrap();
    assert!(ep.record.success && ep.record.length > 5, "a successful expert episode of {} steps", ep.record.length);
    assert!(ep.actions.is_empty() && ep.proprio.is_empty());
    assert_eq!(ep.frames.len(), (ep.record.length as usize + 1) * 32 * 32 * 3);
    assert_eq!(ep.record.instruction, vpdd_sim::tasks::instruction("reach-v3").unwrap());
    // the same episode as the expert plays it from that seed, frame for frame
    let spec = corner2("reach-v3", 32, 1.0, 150);
    let mut env = MetaWorld::new(spec, &find_python(), Duration::from_secs(60)).unwrap();
    let played = expert_episode(&mut env, ep.record.seed, 0.0, ActionLabels::Executed, None).unwrap();
    assert_eq!(played.frames, ep.frames);
    // a labelled demo from the config's own seed starts elsewhere
    let demo = expert_episode(&mut env, vpdd_sim::collect::episode_seed(0, "reach-v3", 0, 0), 0.0, ActionLabels::Executed, None).unwrap();
    assert_ne!(demo.frames, ep.frames, "the actionless episode replays the demo of the same slot");
    std::fs::remove_dir_all(out).unwrap();
}

/// With `demo_length` the expert plays on past its first success: the same
/// steps as the demo that stops there, then more, to exactly that length.
#[test]
fn a_fixed_length_demo_goes_on_past_the_first_success() {
    let spec = corner2("reach-v3", 32, 1.0, 150);
    let mut env = MetaWorld::new(spec, &find_python(), Duration::from_secs(60)).unwrap();
    let seed = vpdd_sim::collect::episode_seed(0, "reach-v3", 0, 0);
    let short = expert_episode(&mut env, seed, 0.0, ActionLabels::Executed, None).unwrap();
    let steps = short.actions.len() / 4;
    assert!(short.success && steps < 100, "the expert reaches in {steps} steps");
    let long = expert_episode(&mut env, seed, 0.0, ActionLabels::Executed, Some(120)).unwrap();
    assert!(long.success);
    assert_eq!(long.actions.len(), 120 * 4);
    assert_eq!(long.proprio.len(), 121 * vpdd_sim::PROPRIO_DIMS, "one state per frame");
    assert_eq!(long.frames.len(), 121 * 32 * 32 * 3);
    assert_eq!(&long.actions[..steps * 4], &short.actions[..], "the same expert until the first success");
    // Past it the expert holds the goal: its moves are small.
    let after: f32 = long.actions[steps * 4..].chunks(4).map(|a| a[..3].iter().map(|x| x.abs()).sum::<f32>()).sum::<f32>();
    assert!(after / ((120 - steps) as f32) < 0.5, "mean |xyz| move after success {}", after / (120 - steps) as f32);
}

/// With spread goals the demos are the farthest-point choice among the
/// goals of 8× as many candidate seeds (reset here independently), and they
/// lie farther apart than the random slots' goals.
#[test]
fn spread_demo_goals_are_the_farthest_point_choice_of_the_candidates() {
    let out = tmp("spread");
    let mut o = options(out.clone());
    o.tasks = vec!["reach-v3".into()];
    o.demos_per_task = 3;
    o.demo_goals = vpdd_config::DemoGoals::Spread;
    collect_demos(&o).unwrap();
    let ds = EpisodeDataset::open(&out).unwrap();
    assert_eq!(ds.meta.spec.settings["demo_goals"], "spread");
    let spec = corner2("reach-v3", 16, 1.0, 150);
    let mut env = MetaWorld::new(spec, &find_python(), Duration::from_secs(60)).unwrap();
    let seeds: Vec<u64> = (0..24).map(|slot| vpdd_sim::collect::episode_seed(0, "reach-v3", slot, 0)).collect();
    let goals: Vec<[f32; 3]> = seeds.iter().map(|&s| vpdd_sim::object_and_goal(&env.reset(s).unwrap().state).unwrap().1).collect();
    let chosen = vpdd_sim::collect::farthest_point_selection(&goals, 3);
    let mut kept: Vec<(u32, u64)> = ds.meta.episodes.iter().map(|e| (e.slot, e.seed)).collect();
    kept.sort();
    assert_eq!(kept, chosen.iter().enumerate().map(|(slot, &c)| (slot as u32, seeds[c])).collect::<Vec<_>>());
    let closest = |idx: &[usize]| {
        let mut m = f32::INFINITY;
        for (i, &a) in idx.iter().enumerate() {
            for &b in &idx[i + 1..] {
                m = m.min(goals[a].iter().zip(&goals[b]).map(|(x, y)| (x - y).powi(2)).sum::<f32>().sqrt());
            }
        }
        m
    };
    assert!(closest(&chosen) > closest(&[0, 1, 2]), "spread {} m apart at least, random slots {} m", closest(&chosen), closest(&[0, 1, 2]));
    std::fs::remove_dir_all(out).unwrap();
}

/// The visual shifts change the rendering and nothing else: the same seed
/// gives the same state and, after the same action, the same next state,
/// while every shifted frame differs from the unshifted one; a shift does
/// not outlive its `make` (back to none, the frames are the original ones).
#[test]
fn visual_shifts_change_the_frames_and_not_the_physics() {
    let base = corner2("button-press-v3", 32, 0.5, 20);
    let mut env = MetaWorld::new(base.clone(), &find_python(), Duration::from_secs(60)).unwrap();
    let mut observe = |shift: VisualShift| {
        env.set_spec(EnvSpec { shift, ..base.clone() }).unwrap();
        let first = env.reset(3).unwrap();
        let next = env.step(&[0.5, -0.2, 0.3, 1.0]).unwrap();
        (first.frame, first.state, next.state)
    };
    let (frame, state, next) = observe(VisualShift::default());
    let shifts = [
        VisualShift::named("camera", 15.0).unwrap(),
        VisualShift::named("camera", -15.0).unwrap(),
        VisualShift::named("texture", 15.0).unwrap(),
    ];
    let mut shifted = Vec::new();
    for shift in shifts {
        let (f, s, n) = observe(shift);
        assert_eq!((&s, &n), (&state, &next), "{shift:?} changed the physics");
        let changed = f.iter().zip(&frame).filter(|(a, b)| a != b).count();
        assert!(changed > frame.len() / 10, "{shift:?} changed only {changed} of {} bytes", frame.len());
        shifted.push(f);
    }
    assert_ne!(shifted[0], shifted[1], "the orbit's direction matters");
    assert_eq!(observe(VisualShift::default()).0, frame, "no shift left behind");

    assert!(VisualShift::named("camera", 0.0).unwrap_err().contains("--shift-degrees"));
    assert!(VisualShift::named("fog", 15.0).unwrap_err().contains("none, camera or texture"));
    let e = env.set_spec(EnvSpec { shift: VisualShift { camera_degrees: 120.0, texture: false }, ..base }).unwrap_err().to_string();
    assert!(e.contains("camera_degrees"), "{e}");
}
