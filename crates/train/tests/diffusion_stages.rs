//! p_θ1 and p_θ2 at tiny sizes: each overfits one batch, fine-tuning never
//! changes p_θ1, and both stages checkpoint and resume their step count.

use std::path::{Path, PathBuf};
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};
use vpdd_config::Config;
use vpdd_data::tokens::{ClipLayout, TokenEpisodeData, TokenMeta, TokenWriter, TOKEN_SCHEMA};
use vpdd_data::ActionTokenizer;
use vpdd_models::testing::small_diffusion_config;
use vpdd_models::{ActionDenoiser, VideoDenoiser};
use vpdd_train::batches::Instructions;
use vpdd_train::finetune::{action_loss, finetune, FinetuneOptions};
use vpdd_train::pretrain::{diffusion_of, pretrain_on, video_loss, PretrainOptions};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vpdd-stages-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn codebook(c: &Config) -> Tensor {
    Tensor::randn([c.vqvae.codebook_size as i64, c.vqvae.code_dim as i64], (Kind::Float, Device::Cpu))
}

fn instructions(dim: i64) -> Instructions {
    let table = ["push the button", "open the drawer"]
        .iter()
        .enumerate()
        .map(|(i, s)| (s.to_string(), (0..dim).map(|j| ((i as i64 * 7 + j) as f32).sin()).collect()))
        .collect();
    Instructions { encoder: "test-encoder".into(), dim, table }
}

/// `(per-sequence loss, accuracy)` of a fixed batch at fixed k with fixed noise.
fn overfit(vs: &nn::VarStore, steps: usize, mut loss: impl FnMut() -> Tensor) -> (f64, f64) {
    let mut opt = nn::Adam::default().build(vs, 3e-3).unwrap();
    let mut first = 0.0;
    let mut last = 0.0;
    for i in 0..steps {
        tch::manual_seed(7); // the same x_k every step
        let l = loss().mean(Kind::Float);
        if i == 0 {
            first = l.double_value(&[]);
        }
        last = l.double_value(&[]);
        opt.backward_step(&l);
    }
    (first, last)
}

#[test]
fn video_denoiser_overfits_one_batch() {
    tch::manual_seed(0);
    let c = small_diffusion_config();
    let l = c.tokens_per_clip() as i64;
    let vs = nn::VarStore::new(Device::Cpu);
    let model = VideoDenoiser::new(&vs.root(), &c, &codebook(&c), 8);
    let d = diffusion_of(&c);
    let j = c.vqvae.codebook_size as i64;
    let history = Tensor::randint(j, [4, l], (Kind::Int64, Device::Cpu));
    let future = Tensor::randint(j, [4, l], (Kind::Int64, Device::Cpu));
    let lang = Tensor::randn([4, 8], (Kind::Float, Device::Cpu));
    let k = [2usize, 30, 70, 100];
    let (first, last) = overfit(&vs, 120, || video_loss(&model, &d, &history, &future, &lang, &k).0);
    eprintln!("p_θ1 overfit: {first:.4} → {last:.4}");
    assert!(last < first / 10.0, "p_θ1 loss {first:.4} → {last:.4}: did not fall 10×");
}

#[test]
fn action_denoiser_overfits_one_batch_and_never_changes_the_video_model() {
    tch::manual_seed(1);
    let c = small_diffusion_config();
    let l = c.tokens_per_clip() as i64;
    let mut video_vs = nn::VarStore::new(Device::Cpu);
    let video = VideoDenoiser::new(&video_vs.root(), &c, &codebook(&c), 8);
    video_vs.freeze();
    let before: Vec<(String, Tensor)> =
        vpdd_models::checkpoint::named_variables(&video_vs).into_iter().map(|(n, t)| (n, t.copy())).collect();
    let vs = nn::VarStore::new(Device::Cpu);
    let action = ActionDenoiser::new(&vs.root(), &c, video.width(), 8);
    let d = diffusion_of(&c);
    let j = c.vqvae.codebook_size as i64;
    let a = (c.actions.horizon * c.actions.dims) as i64;
    let history = Tensor::randint(j, [4, l], (Kind::Int64, Device::Cpu));
    let future = Tensor::randint(j, [4, l], (Kind::Int64, Device::Cpu));
    let bins = Tensor::randint(c.actions.bins as i64, [4, a], (Kind::Int64, Device::Cpu));
    let lang = Tensor::randn([4, 8], (Kind::Float, Device::Cpu));
    let k = [1usize, 25, 60, 100];
    // p_θ2 receives gradient; p_θ1 receives none.
    let probe = action_loss(&video, &action, &d, &history, &future, &bins, &lang, &k).0.mean(Kind::Float);
    probe.backward();
    let grad: f64 = vs.trainable_variables().iter().map(|v| v.grad().abs().sum(Kind::Double).double_value(&[])).sum();
    assert!(grad > 0.0, "p_θ2 got no gradient");
    for (n, t) in vpdd_models::checkpoint::named_variables(&video_vs) {
        assert!(!t.requires_grad() && !t.grad().defined(), "p_θ1 parameter {n} takes gradient");
    }
    for v in vs.trainable_variables() {
        let _ = v.grad().zero_();
    }
    let (first, last) = overfit(&vs, 80, || action_loss(&video, &action, &d, &history, &future, &bins, &lang, &k).0);
    eprintln!("p_θ2 overfit: {first:.4} → {last:.4}");
    assert!(last < first / 10.0, "p_θ2 loss {first:.4} → {last:.4}: did not fall 10×");
    for ((n, a), (_, b)) in before.iter().zip(vpdd_models::checkpoint::named_variables(&video_vs)) {
        assert!(a.equal(&b), "p_θ1 parameter {n} changed during fine-tuning");
    }
}

/// A robot token dataset: 3 episodes of 8 steps (9 clips), 2 action dims.
fn token_dataset(dir: &Path, c: &Config, hash: &str) {
    let l = c.tokens_per_clip();
    let meta = TokenMeta {
        schema: TOKEN_SCHEMA,
        vqvae_hash: hash.into(),
        source: "none".into(),
        source_hash: "none".into(),
        grid: c.token_grid(),
        codebook_size: c.vqvae.codebook_size,
        layout: ClipLayout { clip_frames: 4, stride: 1, pad_start: true },
        frame_size: c.data.frame_size,
        action_dims: 2,
        action_bins: 8,
        episodes: vec![],
        shards: 0,
    };
    let tokenizer = ActionTokenizer::fit(
        vpdd_config::Binning::Uniform,
        8,
        2,
        &[vpdd_data::EpisodeActions { name: "e", actions: &[-1.0, -1.0, 1.0, 1.0] }],
    )
    .unwrap();
    let mut w = TokenWriter::create(dir, meta).unwrap();
    for e in 0..3u16 {
        w.push(TokenEpisodeData {
            task: "t".into(),
            instruction: if e == 0 { "push the button" } else { "open the drawer" }.into(),
            source_episode: e as u32,
            video: (0..9 * l).map(|i| ((i / l) as u16 * 3 + e) % 32).collect(),
            actions: (0..16).map(|i| (i % 8) as u16).collect(),
        })
        .unwrap();
    }
    w.finish(&[("actions.json", serde_json::to_vec(&tokenizer).unwrap())]).unwrap();
}

fn steps_logged(dir: &Path) -> Vec<u64> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap())
        .collect()
}

#[test]
fn stages_checkpoint_resume_their_step_count_and_refuse_other_inputs() {
    tch::manual_seed(2);
    let mut c = small_diffusion_config();
    let tokens = tmp("tokens");
    token_dataset(&tokens, &c, "vq1");
    let cb = codebook(&c);
    let pre = tmp("pre");
    c.pretrain.steps = 3;
    let mut opts = PretrainOptions {
        tokens: vec![tokens.clone()],
        out: pre.clone(),
        config: c.clone(),
        instructions: instructions(8),
        resume: false,
        progress: false,
    };
    pretrain_on(&opts, &cb, "vq1", Path::new("vq")).unwrap();
    let e = pretrain_on(&opts, &cb, "vq1", Path::new("vq")).unwrap_err().to_string();
    assert!(e.contains("--resume"), "{e}");
    opts.resume = true;
    opts.config.pretrain.steps = 6;
    pretrain_on(&opts, &cb, "vq1", Path::new("vq")).unwrap();
    assert_eq!(steps_logged(&pre), (1..=6).collect::<Vec<_>>(), "the resumed run continues at step 4");
    for f in ["model.safetensors", "ema.safetensors", "state.json", "curves.png"] {
        assert!(pre.join(f).is_file(), "{f} missing");
    }
    let e = pretrain_on(&opts, &cb, "vq2", Path::new("vq2.safetensors")).unwrap_err().to_string();
    assert!(e.contains("made by VQ-VAE checkpoint vq1, not by vq2"), "{e}");

    let p1_bytes = std::fs::read(pre.join("ema.safetensors")).unwrap();
    let fine = tmp("fine");
    c.finetune.steps = 4;
    let fopts = FinetuneOptions {
        tokens: vec![tokens.clone()],
        video_model: pre.clone(),
        out: fine.clone(),
        config: c.clone(),
        instructions: instructions(8),
        resume: false,
        progress: false,
    };
    finetune(&fopts).unwrap();
    assert_eq!(steps_logged(&fine), (1..=4).collect::<Vec<_>>());
    assert_eq!(std::fs::read(pre.join("ema.safetensors")).unwrap(), p1_bytes, "fine-tuning rewrote p_θ1");
    assert!(fine.join("actions.json").is_file());
    let mut other = FinetuneOptions { instructions: Instructions { encoder: "another".into(), ..instructions(8) }, ..fopts };
    other.out = tmp("fine2");
    let e = finetune(&other).unwrap_err().to_string();
    assert!(e.contains("embedded by \"test-encoder\", not by another"), "{e}");
    // 0 steps: the randomly initialised p_θ1 of the "without pre-training" baseline.
    let pre0 = tmp("pre0");
    let zero = PretrainOptions {
        out: pre0.clone(),
        resume: false,
        config: Config { pretrain: vpdd_config::TrainConfig { steps: 0, ..c.pretrain.clone() }, ..c.clone() },
        ..opts
    };
    pretrain_on(&zero, &cb, "vq1", Path::new("vq")).unwrap();
    assert_eq!(vpdd_train::stage::read_state(&pre0).unwrap().step, 0);
    assert!(pre0.join("ema.safetensors").is_file());
    for d in [tokens, pre, fine, pre0] {
        std::fs::remove_dir_all(d).unwrap();
    }
}
