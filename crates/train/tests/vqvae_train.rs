//! `train_vqvae` on a small synthetic clip dataset: the loss falls, the
//! checkpoint is written, and a resumed run continues the step count.

mod common;

use std::path::{Path, PathBuf};
use vpdd_config::{Config, HistoryFill};
use vpdd_data::{DatasetSpec, Episode, EpisodeWriter};
use vpdd_train::vqvae::{train_vqvae, VqVaeTrain};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vpdd-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Episodes of a square moving across a 16×16 frame.
fn square_dataset(dir: &Path, episodes: u32) {
    square_episodes(dir, episodes, 1)
}

/// The same episodes without actions, as ingested videos are.
fn actionless_dataset(dir: &Path, episodes: u32) {
    square_episodes(dir, episodes, 0)
}

/// A test dataset of 16×16 frames of one task.
fn spec_of(task: &str, action_dims: u32) -> DatasetSpec {
    DatasetSpec {
        producer: "test".into(),
        frame_size: 16,
        camera: "none".into(),
        cameras: vec![],
        tasks: vec![task.into()],
        action_dims,
        proprio_dims: 0,
        settings: serde_json::json!({}),
    }
}

fn square_episodes(dir: &Path, episodes: u32, action_dims: u32) {
    let mut w = EpisodeWriter::create_or_resume(dir, spec_of("square", action_dims)).unwrap();
    for e in 0..episodes {
        let steps = 12;
        let mut frames = vec![30u8; (steps + 1) * 16 * 16 * 3];
        for t in 0..=steps {
            let (x0, y0) = ((t + e as usize) % 11, (2 * e as usize + t / 2) % 11);
            for y in y0..y0 + 5 {
                for x in x0..x0 + 5 {
                    let p = ((t * 16 + y) * 16 + x) * 3;
                    frames[p..p + 3].copy_from_slice(&[220, 40 + 20 * e as u8, 90]);
                }
            }
        }
        w.push(Episode {
            task: "square".into(),
            slot: e,
            seed: e as u64,
            success: true,
            frames,
            actions: vec![0.0; steps * action_dims as usize],
            ..Default::default()
        })
        .unwrap();
    }
    w.finish().unwrap();
}

fn config(steps: u64) -> Config {
    let mut c = vpdd_models::testing::small_vqvae_config();
    c.vqvae.batch_size = 8;
    c.vqvae.lr = 1e-3;
    c.vqvae.steps = steps;
    c
}

fn read_metrics(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("metrics.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn loss_falls_and_training_resumes_from_the_checkpoint() {
    tch::manual_seed(0);
    let data = tmp("data");
    square_dataset(&data, 6);
    let out = tmp("out");
    let mut opts = VqVaeTrain {
        datasets: vec![data.clone()],
        out: out.clone(),
        config: config(40),
        resume: false,
        held_out: 0.2,
        eval_every: 20,
        checkpoint_every: 20,
        progress: false,
    };
    let first = train_vqvae(&opts).unwrap();
    assert_eq!(first.step, 40);
    assert!(out.join("vqvae.safetensors").exists() && out.join("vqvae.json").exists());
    let e = train_vqvae(&opts).unwrap_err().to_string();
    assert!(e.contains("--resume"), "{e}");

    opts.resume = true;
    opts.config = config(80);
    let last = train_vqvae(&opts).unwrap();
    assert_eq!(last.step, 80);
    let m = read_metrics(&out);
    let steps: Vec<u64> = m.iter().map(|l| l["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, (1..=80).collect::<Vec<_>>(), "the resumed run continues the step count");
    let mean = |r: std::ops::Range<usize>| r.clone().map(|i| m[i]["loss"].as_f64().unwrap()).sum::<f64>() / r.len() as f64;
    let (early, late) = (mean(0..5), mean(75..80));
    assert!(late < early / 3.0, "loss {early:.4} → {late:.4} did not fall enough");
    assert!(m[79]["held_out_psnr"].as_f64().unwrap() > m[19]["held_out_psnr"].as_f64().unwrap());

    let mut other = config(90);
    other.vqvae.codebook_size = 64;
    opts.config = other;
    let e = train_vqvae(&opts).unwrap_err().to_string();
    assert!(e.contains("another [vqvae]"), "{e}");
    std::fs::remove_dir_all(data).unwrap();
    std::fs::remove_dir_all(out).unwrap();
}

#[test]
fn encode_writes_every_clip_decode_inverts_it_and_stale_tokens_are_refused() {
    use vpdd_data::tokens::{clip_ending_at, TokenDataset};
    use vpdd_models::vqvae::load_vqvae;
    use vpdd_models::vqvae::{decode_codes, encode_clips};
    use vpdd_train::encode::{encode_dataset, is_up_to_date, EncodeOptions};
    tch::manual_seed(1);
    let data = tmp("enc-data");
    square_dataset(&data, 3);
    let ckpt = tmp("enc-ckpt");
    let mut train = VqVaeTrain {
        datasets: vec![data.clone()],
        out: ckpt.clone(),
        config: config(20),
        resume: false,
        held_out: 0.0,
        eval_every: 10,
        checkpoint_every: 10,
        progress: false,
    };
    train_vqvae(&train).unwrap();
    assert!(ckpt.join("curves.png").is_file(), "training draws its curves");
    let vq = load_vqvae(&ckpt, tch::Device::Cpu).unwrap();
    let tokens = tmp("enc-tokens");
    let mut opts = EncodeOptions {
        source: data.clone(),
        out: tokens.clone(),
        stride: 1,
        pad_start: true,
        fill: HistoryFill::Zeros,
        batch: 5,
        actions: vpdd_config::Config::preset("micro").unwrap().actions,
        action_tokenizer: None,
        shift_augment: None,
        progress: false,
    };
    opts.actions.dims = 1;
    encode_dataset(&opts, &vq).unwrap();
    assert!(is_up_to_date(&opts, &vq));
    let ds = TokenDataset::open(&tokens).unwrap();
    ds.require_vqvae(&vq.hash, &vq.weights).unwrap();
    assert_eq!(ds.len(), 3);
    let source = vpdd_data::EpisodeDataset::open(&data).unwrap();
    let l = ds.meta.tokens_per_clip();
    let frame_bytes = 16 * 16 * 3;
    for e in 0..3 {
        let ep = ds.episode(e).unwrap();
        assert_eq!(ep.record.clips, 13, "a clip ending at each of the 13 frames");
        assert_eq!(ep.video.len(), 13 * l);
        assert_eq!(ep.actions.len(), 12, "one bin per action step and dim");
        // The stored codes are those of the clips, cut with zero-filled history.
        let frames = source.episode(e).unwrap().frames;
        for c in [0usize, 2, 12] {
            let clip = clip_ending_at(&frames, frame_bytes, c, 4, HistoryFill::Zeros);
            assert_eq!(encode_clips(&vq, &clip).unwrap(), ep.video[c * l..(c + 1) * l], "episode {e} clip {c}");
        }
        let decoded = decode_codes(&vq, &ep.video[..l]).unwrap();
        assert_eq!(decoded.len(), 4 * frame_bytes);
        let x = vpdd_models::vqvae::clips_to_tensor(&decoded, 1, 4, 16, 1);
        assert_eq!(vpdd_models::vqvae::tensor_to_clips(&x, 1), decoded, "u8 → tensor → u8 is exact");
    }
    assert!(tokens.join("actions.json").is_file());

    // Filled with the first frame (data.history_fill): another dataset, whose
    // first clips are the first frame repeated and whose later clips are the
    // zero-filled dataset's.
    let first = tmp("enc-first-frame");
    let first_opts = EncodeOptions { out: first.clone(), fill: HistoryFill::FirstFrame, ..opts.clone() };
    assert!(!is_up_to_date(&EncodeOptions { out: tokens.clone(), ..first_opts.clone() }, &vq), "the zero-filled dataset is another");
    encode_dataset(&first_opts, &vq).unwrap();
    assert!(is_up_to_date(&first_opts, &vq));
    let filled = TokenDataset::open(&first).unwrap();
    assert_eq!(filled.meta.layout.fill, HistoryFill::FirstFrame);
    let (ep, zero_filled) = (filled.episode(0).unwrap(), ds.episode(0).unwrap());
    let frames = source.episode(0).unwrap().frames;
    let still: Vec<u8> = frames[..frame_bytes].repeat(4);
    assert_eq!(encode_clips(&vq, &still).unwrap(), ep.video[..l], "clip 0 is the first frame four times");
    assert_ne!(ep.video[..l], zero_filled.video[..l]);
    assert_eq!(ep.video[3 * l..], zero_filled.video[3 * l..], "from clip 3 on no frame is filled");
    std::fs::remove_dir_all(first).unwrap();

    // Shifted copies: each demo, then 2 copies whose codes are those of its
    // frames moved by the recorded offset, with the demo's own actions.
    // Pre-training leaves the copies out; fine-tuning and demos_per_task keep
    // them with their demo.
    let shifted = tmp("enc-shifted");
    let mut with_copies = EncodeOptions { out: shifted.clone(), ..opts.clone() };
    with_copies.shift_augment = Some(vpdd_data::tokens::ShiftRecord { copies: 2, pixels: 2, seed: 9 });
    let plain_with_copies = EncodeOptions { out: tokens.clone(), ..with_copies.clone() };
    assert!(is_up_to_date(&opts, &vq) && !is_up_to_date(&plain_with_copies, &vq), "the plain dataset is not the augmented one");
    let m = encode_dataset(&with_copies, &vq).unwrap();
    assert!(is_up_to_date(&with_copies, &vq));
    let aug = TokenDataset::open(&shifted).unwrap();
    assert_eq!((aug.len(), m.shift_augment), (9, with_copies.shift_augment));
    for e in 0..3 {
        let frames = source.episode(e).unwrap().frames;
        let original = ds.episode(e).unwrap();
        let own = aug.episode(3 * e).unwrap();
        assert_eq!((own.record.shift, &own.video), (None, &original.video), "demo {e} itself comes first, unshifted");
        for copy in 1..=2 {
            let ep = aug.episode(3 * e + copy).unwrap();
            let (dx, dy) = vpdd_data::clips::shift_offset(9, e as u64, copy as u64, 2);
            assert_eq!(ep.record.shift, Some([dx, dy]));
            assert_eq!((ep.record.source_episode, &ep.actions, &ep.record.task), (e as u32, &original.actions, &original.record.task));
            let moved = vpdd_data::clips::shift_frames(&frames, 16, dx, dy);
            for c in [0usize, 7] {
                let clip = clip_ending_at(&moved, frame_bytes, c, 4, HistoryFill::Zeros);
                assert_eq!(encode_clips(&vq, &clip).unwrap(), ep.video[c * l..(c + 1) * l], "demo {e} copy {copy} clip {c}");
            }
        }
    }
    let sets = std::slice::from_ref(&aug);
    use vpdd_train::batches::{acting_clips, all_clips, used_episodes};
    assert_eq!(all_clips(sets, None).unwrap().len(), 3 * 13, "pre-training sees the demos only");
    assert_eq!(acting_clips(sets, None).unwrap().len(), 9 * 12, "fine-tuning sees the demos and their copies");
    assert_eq!(used_episodes(&aug, Some(1)).unwrap(), vec![0, 1, 2], "the first demo with its two copies");
    // A p_θ2 that sees the current frame gets, at acting clip c, frame c of
    // the source demo, moved as that copy's clips were.
    let frames = vpdd_train::batches::DemoFrames::load(sets).unwrap();
    for (e, c) in [(0usize, 0usize), (4, 5), (8, 11)] {
        let record = &aug.meta.episodes[e];
        let source_frames = source.episode(record.source_episode as usize).unwrap().frames;
        let moved = match record.shift {
            Some([dx, dy]) => vpdd_data::clips::shift_frames(&source_frames, 16, dx, dy),
            None => source_frames,
        };
        assert_eq!(frames.frame(0, record, c).unwrap(), moved[c * frame_bytes..(c + 1) * frame_bytes], "episode {e} step {c}");
    }
    assert!(frames.frame(0, &aug.meta.episodes[0], 13).is_err(), "a step past the episode's 13 frames");
    let mut foreign = with_copies.clone();
    foreign.source = tmp("enc-no-actions");
    actionless_dataset(&foreign.source, 1);
    let e = encode_dataset(&foreign, &vq).unwrap_err().to_string();
    assert!(e.contains("robot demos only"), "{e}");
    std::fs::remove_dir_all(&foreign.source).unwrap();
    std::fs::remove_dir_all(shifted).unwrap();

    // The reconstruction view: from the tokens (beside their source's frames)
    // and from the frames themselves, the same codes and the same PSNR, which
    // is the PSNR of the decoded clips against the clips they were cut from.
    use vpdd_train::decode::{codes_of_episode, codes_of_token_episode, save_reconstruction};
    let from_tokens = codes_of_token_episode(&vq, &tokens, 1).unwrap();
    let from_frames = codes_of_episode(&vq, &data, 1).unwrap();
    assert_eq!(from_tokens.codes, from_frames.codes);
    assert_eq!(from_tokens.original.as_ref(), Some(&source.episode(1).unwrap().frames), "the source frames are found");
    let view = tmp("enc-view");
    std::fs::create_dir_all(&view).unwrap();
    let r = save_reconstruction(&vq, &from_tokens, 4, 2, &view.join("episode1")).unwrap();
    assert!(r.png.is_file() && r.gif.is_file());
    let frames = source.episode(1).unwrap().frames;
    let originals: Vec<u8> = (0..13).flat_map(|c| clip_ending_at(&frames, frame_bytes, c, 4, HistoryFill::Zeros)).collect();
    let expected = vpdd_data::clips::psnr(&originals, &decode_codes(&vq, &from_tokens.codes).unwrap());
    assert_eq!(r.clips, 13);
    assert_eq!(r.psnr, Some(expected));
    assert_eq!(save_reconstruction(&vq, &from_frames, 4, 2, &view.join("frames")).unwrap().psnr, Some(expected));
    std::fs::remove_dir_all(view).unwrap();

    // Another checkpoint: its hash differs, and the old tokens are refused by name.
    train.resume = true;
    train.config = config(30);
    train_vqvae(&train).unwrap();
    let newer = load_vqvae(&ckpt, tch::Device::Cpu).unwrap();
    assert_ne!(newer.hash, vq.hash);
    assert!(!is_up_to_date(&opts, &newer));
    let e = ds.require_vqvae(&newer.hash, &newer.weights).unwrap_err().to_string();
    assert!(e.contains(&vq.hash) && e.contains(&newer.hash) && e.contains("vpdd vqvae encode"), "{e}");
    opts.stride = 0;
    assert!(encode_dataset(&opts, &newer).unwrap_err().to_string().contains("--stride"));
    for d in [data, ckpt, tokens] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

const RESUME_STEPS: u64 = 80;

fn resume_options(data: &Path, out: &Path, resume: bool) -> VqVaeTrain {
    VqVaeTrain {
        datasets: vec![data.to_path_buf()],
        out: out.to_path_buf(),
        config: config(RESUME_STEPS),
        resume,
        held_out: 0.2,
        eval_every: 10,
        checkpoint_every: 4,
        progress: false,
    }
}

/// The run that [`a_killed_and_resumed_vqvae_equals_one_run_bit_for_bit`]
/// kills, in a child process of this test binary; never on its own.
#[test]
#[ignore = "a child process of a_killed_and_resumed_vqvae_equals_one_run_bit_for_bit"]
fn killed_vqvae_child() {
    let dir = PathBuf::from(std::env::var("VPDD_RESUME_CHILD").expect("run by its parent test"));
    let run = std::env::var("VPDD_RESUME_RUN").unwrap();
    tch::set_num_threads(1);
    // the resumed run continues in the killed run's folder
    let folder = if run == "straight" { "straight" } else { "killed" };
    train_vqvae(&resume_options(&dir.join("data"), &dir.join(folder), run == "resumed")).unwrap();
}

fn committed_step(out: &Path) -> Option<u64> {
    let meta: vpdd_models::vqvae::VqVaeCheckpoint = serde_json::from_str(&std::fs::read_to_string(out.join("vqvae.json")).ok()?).ok()?;
    Some(meta.step)
}

/// A VQ-VAE run SIGKILLed part way and resumed ends with the weights (codebook
/// EMA included) and Adam moments of one uninterrupted run, bit for bit.
#[test]
fn a_killed_and_resumed_vqvae_equals_one_run_bit_for_bit() {
    let dir = tmp("resume");
    square_dataset(&dir.join("data"), 6);
    let env = |run: &'static str| [("VPDD_RESUME_CHILD", dir.as_path()), ("VPDD_RESUME_RUN", Path::new(run))];
    common::run_child("killed_vqvae_child", &env("straight"));
    let (straight, killed) = (dir.join("straight"), dir.join("killed"));
    let at = common::kill_child_run("killed_vqvae_child", &env("killed"), 8, RESUME_STEPS, || committed_step(&killed));
    common::run_child("killed_vqvae_child", &env("resumed"));
    common::assert_same_tensors(&straight, &killed, &["vqvae.safetensors", "optimizer.safetensors"], "vqvae");
    let steps: Vec<u64> = read_metrics(&killed).iter().map(|l| l["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, (1..=RESUME_STEPS).collect::<Vec<_>>(), "each step logged once");
    common::assert_no_leftovers(&killed);
    eprintln!("vqvae: killed at step {at} of {RESUME_STEPS}, resumed bit for bit");
    std::fs::remove_dir_all(dir).unwrap();
}

/// Every damaged copy of the VQ-VAE's weights or record is refused by
/// `load_vqvae` with one line naming the file, and left as it was.
#[test]
fn every_damaged_vqvae_file_is_a_one_line_error_naming_it() {
    use vpdd_data::damage::{damaged_copies, safetensors_header_len};
    let dir = tmp("damaged");
    square_dataset(&dir.join("data"), 3);
    let out = dir.join("vq");
    let mut opts = resume_options(&dir.join("data"), &out, false);
    opts.config = config(2);
    train_vqvae(&opts).unwrap();
    let load = || vpdd_models::vqvae::load_vqvae(&out, tch::Device::Cpu).map(|_| ());
    load().unwrap();
    let mut tried = 0;
    for file in ["vqvae.safetensors", "vqvae.json"] {
        let path = out.join(file);
        let good = std::fs::read(&path).unwrap();
        let header = if file.ends_with(".safetensors") { safetensors_header_len(&good) } else { 0 };
        for (what, bad) in damaged_copies(&good, header) {
            std::fs::write(&path, &bad).unwrap();
            let e = load().err().unwrap_or_else(|| panic!("{file} {what} was loaded")).to_string();
            assert!(e.contains(file) && e.lines().count() == 1, "{file} {what}: {e}");
            assert_eq!(std::fs::read(&path).unwrap(), bad, "loading {file} changed it");
            tried += 1;
        }
        std::fs::write(&path, good).unwrap();
    }
    load().unwrap();
    eprintln!("{tried} damaged VQ-VAE files, each a one-line error naming the file");
    std::fs::remove_dir_all(dir).unwrap();
}

/// Two views a frame (a multi-view dataset as `data.cameras` collects it):
/// view 0 is the square of [`square_episodes`], view 1 another square moving
/// the other way, stacked below it; 7-dim RLBench actions (position, Euler
/// angles in degrees, gripper) within `RLBENCH_BOUNDS`.
fn two_view_dataset(dir: &Path, episodes: u32) {
    let spec = DatasetSpec { camera: "front".into(), cameras: vec!["front".into(), "side".into()], ..spec_of("square", 7) };
    let mut w = EpisodeWriter::create_or_resume(dir, spec).unwrap();
    let view_bytes = 16 * 16 * 3;
    for e in 0..episodes as usize {
        let steps = 12;
        let mut frames = vec![30u8; (steps + 1) * 2 * view_bytes];
        for t in 0..=steps {
            for (view, (x0, y0), colour) in
                [(0, ((t + e) % 11, (2 * e + t / 2) % 11), [220, 40, 90]), (1, ((11 - (t + e) % 11), (e + t) % 11), [40, 90, 230])]
            {
                for y in y0..y0 + 5 {
                    for x in x0..x0 + 5 {
                        let p = (t * 2 + view) * view_bytes + (y * 16 + x) * 3;
                        frames[p..p + 3].copy_from_slice(&colour);
                    }
                }
            }
        }
        let actions: Vec<f32> = (0..steps)
            .flat_map(|s| {
                let u = (s + e) as f32 / 20.0;
                [-0.3 + u, -0.5 + u, 0.6 + u, -170.0 + 30.0 * u, 90.0 * u, 170.0 - 40.0 * u, (s % 2) as f32]
            })
            .collect();
        w.push(Episode {
            task: "square".into(),
            instruction: "push the square".into(),
            slot: e as u32,
            seed: e as u64,
            success: true,
            frames,
            actions,
            ..Default::default()
        })
        .unwrap();
    }
    w.finish().unwrap();
}

const RLBENCH_BOUNDS: [[f32; 2]; 3] = [[-0.3, 0.7], [-0.5, 0.5], [0.6, 1.6]];

/// Pixels equal but for the convolutions' rounding: one decode of a batch and
/// one per view or clip may sum in another order, which moves a value that
/// sits at a half level by one (seen: 1 byte of 6144). A wrong layout moves
/// most pixels by far more.
fn within_rounding(got: &[u8], want: &[u8], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let off: Vec<(usize, u8, u8)> = got.iter().zip(want).enumerate().filter(|(_, (a, b))| a != b).map(|(i, (a, b))| (i, *a, *b)).collect();
    assert!(
        off.iter().all(|(_, a, b)| a.abs_diff(*b) <= 1) && off.len() * 100 <= got.len(),
        "{what}: {} of {} bytes differ: {:?}",
        off.len(),
        got.len(),
        &off[..off.len().min(8)]
    );
}

/// Multi-view clips: the VQ-VAE trains on each view as a clip of its own;
/// a two-view clip's codes are each view's own codes (the same weights read
/// as a one-view VQ-VAE), their grids stacked along h, and decoding them
/// gives each view's own decoding stacked as the frames stack the views.
/// The tokens of such a dataset, with the RLBench action layout, pre-train
/// p_θ1 and fine-tune p_θ2.
#[test]
fn multi_view_clips_are_each_views_codes_stacked_and_train_both_denoisers_with_rlbench_actions() {
    use vpdd_data::tokens::{clip_ending_at, TokenDataset};
    use vpdd_models::vqvae::{decode_codes, encode_clips, load_vqvae};
    use vpdd_train::encode::{encode_dataset, EncodeOptions};
    tch::manual_seed(3);
    let data = tmp("mv-data");
    two_view_dataset(&data, 3);
    let mut c = vpdd_models::testing::small_diffusion_config();
    c.data.camera = "front".into();
    c.data.cameras = vec!["front".into(), "side".into()];
    c.vqvae.batch_size = 4;
    c.vqvae.steps = 12;
    c.actions.layout = vpdd_config::ActionLayout::Rlbench;
    c.finetune.warmup_steps = 0; // tiny's warm-up is longer than these few steps
    vpdd_config::Config::from_toml_str(&c.to_toml(), "test").unwrap();
    assert_eq!(c.token_grid(), [2, 16, 8], "two 8×8 view grids stacked along h");
    let ckpt = tmp("mv-ckpt");
    let train = VqVaeTrain {
        datasets: vec![data.clone()],
        out: ckpt.clone(),
        config: c.clone(),
        resume: false,
        held_out: 0.0,
        eval_every: 6,
        checkpoint_every: 6,
        progress: false,
    };
    train_vqvae(&train).unwrap();
    let two = load_vqvae(&ckpt, tch::Device::Cpu).unwrap();
    let mut one = load_vqvae(&ckpt, tch::Device::Cpu).unwrap();
    one.config.data.cameras.clear();

    let frames = vpdd_data::EpisodeDataset::open(&data).unwrap().episode(1).unwrap().frames;
    let (view_bytes, frame_bytes) = (16 * 16 * 3, 2 * 16 * 16 * 3);
    let clip = clip_ending_at(&frames, frame_bytes, 7, 4, HistoryFill::Zeros);
    let view = |v: usize| -> Vec<u8> { clip.chunks(frame_bytes).flat_map(|f| f[v * view_bytes..(v + 1) * view_bytes].to_vec()).collect() };
    let (codes0, codes1) = (encode_clips(&one, &view(0)).unwrap(), encode_clips(&one, &view(1)).unwrap());
    assert_ne!(codes0, codes1, "the views differ");
    let stacked: Vec<u16> = (0..2).flat_map(|t| [&codes0[t * 64..(t + 1) * 64], &codes1[t * 64..(t + 1) * 64]].concat()).collect();
    let codes = encode_clips(&two, &clip).unwrap();
    assert_eq!(codes, stacked, "per time step: view 0's 8×8 codes, then view 1's");
    let (decoded0, decoded1) = (decode_codes(&one, &codes0).unwrap(), decode_codes(&one, &codes1).unwrap());
    let restacked: Vec<u8> = (0..4)
        .flat_map(|f| [&decoded0[f * view_bytes..(f + 1) * view_bytes], &decoded1[f * view_bytes..(f + 1) * view_bytes]].concat())
        .collect();
    within_rounding(&decode_codes(&two, &codes).unwrap(), &restacked, "each frame: view 0's decoding above view 1's");
    let other = encode_clips(&two, &clip_ending_at(&frames, frame_bytes, 3, 4, HistoryFill::Zeros)).unwrap();
    let both = [codes.clone(), other.clone()].concat();
    let one_by_one = [decode_codes(&two, &codes).unwrap(), decode_codes(&two, &other).unwrap()].concat();
    within_rounding(&decode_codes(&two, &both).unwrap(), &one_by_one, "clips decoded together keep their order and views");
    // RLBench's layout from a saved tokenizer, the tokens on the stacked grid.
    let tokenizer = tmp("mv-tokenizer");
    std::fs::create_dir_all(&tokenizer).unwrap();
    let rlbench = vpdd_data::ActionTokenizer::rlbench(RLBENCH_BOUNDS);
    rlbench.save(&tokenizer.join("actions.json")).unwrap();
    let tokens = tmp("mv-tokens");
    let opts = EncodeOptions {
        source: data.clone(),
        out: tokens.clone(),
        stride: 1,
        pad_start: true,
        fill: HistoryFill::Zeros,
        batch: 8,
        actions: c.actions.clone(),
        action_tokenizer: Some(tokenizer.join("actions.json")),
        shift_augment: None,
        progress: false,
    };
    let e = encode_dataset(&EncodeOptions { out: tmp("mv-refused"), ..opts.clone() }, &one).unwrap_err();
    assert!(format!("{e:#}").contains("2 view(s)"), "a one-view VQ-VAE refuses two-view frames: {e:#}");
    encode_dataset(&opts, &two).unwrap();
    let ds = TokenDataset::open(&tokens).unwrap();
    assert_eq!((ds.meta.grid, ds.meta.tokens_per_clip(), ds.meta.action_dims, ds.meta.action_bins), ([2, 16, 8], 256, 7, 360));
    let ep = ds.episode(1).unwrap();
    assert_eq!(ep.video[7 * 256..8 * 256], codes[..], "the stored clip is the two-view clip's codes");
    let actions = vpdd_data::EpisodeDataset::open(&data).unwrap().actions(1).unwrap();
    assert_eq!(ep.actions[..7], rlbench.encode(&actions[..7]).unwrap()[..], "RLBench bins of the first action");
    // p_θ2's current frame (frame keypoints) is the whole stacked frame.
    let demo_frames = vpdd_train::batches::DemoFrames::load(std::slice::from_ref(&ds)).unwrap();
    assert_eq!(demo_frames.frame(0, &ds.meta.episodes[1], 5).unwrap(), frames[5 * frame_bytes..6 * frame_bytes]);

    let dim = 8;
    let table = [("push the square".to_string(), (0..dim).map(|j| (j as f32).sin()).collect())].into_iter().collect();
    let instructions = vpdd_text::Instructions { encoder: "test-encoder".into(), dim, table };
    let pre = tmp("mv-pre");
    c.pretrain.steps = 3;
    let popts = vpdd_train::pretrain::PretrainOptions {
        tokens: vec![tokens.clone()],
        out: pre.clone(),
        config: c.clone(),
        instructions: instructions.clone(),
        resume: false,
        progress: false,
    };
    vpdd_train::pretrain::pretrain(&popts, &two).unwrap();
    let fine = tmp("mv-fine");
    c.finetune.steps = 3;
    let fopts = vpdd_train::finetune::FinetuneOptions {
        tokens: vec![tokens.clone()],
        video_model: pre.clone(),
        out: fine.clone(),
        config: c.clone(),
        instructions,
        resume: false,
        progress: false,
    };
    vpdd_train::finetune::finetune(&fopts).unwrap();
    let losses: Vec<f64> = read_metrics(&fine).iter().map(|m| m["loss"].as_f64().unwrap()).collect();
    assert!(losses.len() == 3 && losses.iter().all(|l| l.is_finite()), "{losses:?}");
    let (_vs, _model, saved, _) =
        vpdd_models::gpt2::load_action_model(&fine, &c, c.video_model.width as i64, tch::Device::Cpu, true).unwrap();
    assert_eq!(saved.dims.len(), 7, "p_θ2 keeps the RLBench tokenizer");
    for d in [data, ckpt, tokenizer, tokens, pre, fine] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

/// One episode whose frames are all one picture, so that every clip is
/// alike; the picture is noise, so that no two places give the encoder the
/// same input (codes tied between equal code vectors would flip on float
/// rounding).
fn still_dataset(dir: &Path) {
    let mut w = EpisodeWriter::create_or_resume(dir, spec_of("still", 0)).unwrap();
    let steps = 8;
    let frame: Vec<u8> = (0..16 * 16 * 3u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8).collect();
    w.push(Episode { task: "still".into(), frames: frame.repeat(steps + 1), ..Default::default() }).unwrap();
    w.finish().unwrap();
}

/// Data-parallel VQ-VAE training (issue 19). Batch norm normalises by each
/// rank's rows (PyTorch DDP's default), so on varied clips N ranks are not
/// one process; on clips that are all alike every rank's rows are what one
/// process's batch is, and then N ranks must take one process's steps: the
/// gradients averaged, the codebook's EMA and restart pool taken over the
/// whole batch, batch norm's running statistics averaged, rank 0 alone
/// writing, a resume with another world size. On varied clips, 2 ranks
/// train as one process does. In a process of its own (torch's generator).
#[test]
fn data_parallel_vqvae_ranks_take_the_steps_of_one_process() {
    common::run_child("data_parallel_vqvae_child", &[]);
}

#[test]
#[ignore = "a child process of data_parallel_vqvae_ranks_take_the_steps_of_one_process"]
fn data_parallel_vqvae_child() {
    use vpdd_train::vqvae::train_vqvae_in;
    let options = |data: &Path, out: &Path, steps: u64, resume: bool, held_out: f64| VqVaeTrain {
        datasets: vec![data.to_path_buf()],
        out: out.to_path_buf(),
        config: config(steps),
        resume,
        held_out,
        eval_every: 20,
        checkpoint_every: 2,
        progress: false,
    };
    let still = tmp("dp-still");
    still_dataset(&still);
    let lr = config(1).vqvae.lr;
    common::assert_ranks_take_the_steps_of_one_process(&tmp("dp-vqvae"), "vqvae.safetensors", lr, |out, world, steps, resume| {
        let opts = options(&still, out, steps, resume, 0.0);
        common::on_ranks(world, |rank| match train_vqvae_in(&opts, rank, tch::Device::Cpu) {
            // 0 steps leaves the initial weights, and says that nothing was trained
            Err(e) if steps == 0 && e.to_string().contains("already at step 0") => Ok(()),
            r => r.map(|_| ()),
        })
    });
    // varied clips: 2 ranks' loss falls as one process's does, and rank 0 alone evaluates
    let data = tmp("dp-squares");
    square_dataset(&data, 6);
    let out = tmp("dp-squares-2");
    let opts = options(&data, &out, 80, false, 0.2);
    let ends = common::on_ranks(2, |rank| train_vqvae_in(&opts, rank, tch::Device::Cpu).unwrap());
    assert!(ends[0].held_out_psnr.is_some() && ends[1].held_out_psnr.is_none(), "rank 0 alone evaluates");
    assert_eq!(ends[0].loss, ends[1].loss, "the logged loss is the ranks' mean");
    let m = read_metrics(&out);
    assert_eq!(m.len(), 80, "each step logged once");
    let mean = |r: std::ops::Range<usize>| r.clone().map(|i| m[i]["loss"].as_f64().unwrap()).sum::<f64>() / r.len() as f64;
    let (early, late) = (mean(0..5), mean(75..80));
    assert!(late < early / 3.0, "2 ranks: loss {early:.4} → {late:.4} did not fall enough");
    for d in [still, data, out] {
        std::fs::remove_dir_all(d).unwrap();
    }
}
