//! p_θ1 and p_θ2 at tiny sizes: each overfits one batch, fine-tuning never
//! changes p_θ1, and both stages checkpoint and resume their step count.

mod common;

use std::path::{Path, PathBuf};
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};
use vpdd_config::Config;
use vpdd_data::tokens::{ClipLayout, TokenEpisodeData, TokenMeta, TokenWriter, TOKEN_SCHEMA};
use vpdd_data::ActionTokenizer;
use vpdd_models::testing::small_diffusion_config;
use vpdd_models::{ActionDenoiser, VideoDenoiser};
use vpdd_text::Instructions;
use vpdd_train::batches::Batch;
use vpdd_train::finetune::{action_loss, finetune, finetune_in, FinetuneOptions};
use vpdd_train::pretrain::{diffusion_of, pretrain_on, pretrain_on_ranks, video_loss, PretrainOptions};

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

/// Fine-tuning of p_θ2 on `tokens` over the p_θ1 in `video_model`, fresh (no resume).
fn finetune_options(tokens: &Path, video_model: &Path, out: &Path, config: &Config) -> FinetuneOptions {
    FinetuneOptions {
        tokens: vec![tokens.to_path_buf()],
        video_model: video_model.to_path_buf(),
        out: out.to_path_buf(),
        config: config.clone(),
        instructions: instructions(8),
        resume: false,
        progress: false,
    }
}

/// Pre-trains p_θ1 of `c` from scratch on `tokens` (made by VQ-VAE "vq1") into `out`.
fn pretrain_fresh(tokens: &Path, out: &Path, c: &Config) {
    let opts = PretrainOptions {
        tokens: vec![tokens.to_path_buf()],
        out: out.to_path_buf(),
        config: c.clone(),
        instructions: instructions(8),
        resume: false,
        progress: false,
    };
    pretrain_on(&opts, &codebook(c), "vq1", Path::new("vq")).unwrap();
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

/// Both shapes of p_θ1: vpdd's (heads splitting the width, GELU MLPs, a
/// read-out block) and the official code's (1 head narrower than the model, GEGLU, the
/// read-out's attention alone). In a process of its own: a fixed batch needs
/// torch's global generator to itself (a run shared with this binary's other
/// tests once fell 9.7× where 10× is asked).
#[test]
fn video_denoiser_overfits_one_batch() {
    common::run_child("video_overfit_child", &[]);
}

#[test]
#[ignore = "a child process of video_denoiser_overfits_one_batch"]
fn video_overfit_child() {
    let mut official = small_diffusion_config();
    official.video_model.heads = 1;
    official.video_model.head_dim = Some(16);
    official.video_model.feed_forward = vpdd_config::FeedForwardKind::Geglu;
    official.video_model.read_out = vpdd_config::ReadOut::Attention;
    // The official read-out has no feed-forward of its own, so on 16 latents
    // it needs more steps to fit a batch.
    for (c, steps) in [(small_diffusion_config(), 120), (official, 300)] {
        video_denoiser_overfits(&c, steps);
    }
}

fn video_denoiser_overfits(c: &Config, steps: usize) {
    tch::manual_seed(0);
    let c = c.clone();
    let l = c.tokens_per_clip() as i64;
    let vs = nn::VarStore::new(Device::Cpu);
    let model = VideoDenoiser::new(&vs.root(), &c, &codebook(&c), 8);
    let d = diffusion_of(&c);
    let j = c.vqvae.codebook_size as i64;
    let history = Tensor::randint(j, [4, l], (Kind::Int64, Device::Cpu));
    let future = Tensor::randint(j, [4, l], (Kind::Int64, Device::Cpu));
    let lang = Tensor::randn([4, 8], (Kind::Float, Device::Cpu));
    let k = [2usize, 30, 70, 100];
    let (first, last) = overfit(&vs, steps, || video_loss(&model, &d, &history, &future, &lang, &k).0.vlb);
    eprintln!("p_θ1 overfit: {first:.4} → {last:.4}");
    assert!(last < first / 10.0, "p_θ1 loss {first:.4} → {last:.4}: did not fall 10×");
}

/// Mixed precision: on the same batch, the same noise and the same weights,
/// a bf16 step's losses of both denoisers are within 1 % of the f32 step's,
/// and its gradients point the same way (cosine > 0.99). In a process of its
/// own: "the same noise" needs torch's global generator to itself, and the
/// other tests of this binary draw from it on other threads.
#[test]
fn bf16_losses_and_gradients_match_f32_on_the_same_batch() {
    common::run_child("bf16_comparison_child", &[]);
}

#[test]
#[ignore = "a child process of bf16_losses_and_gradients_match_f32_on_the_same_batch"]
fn bf16_comparison_child() {
    use vpdd_config::Precision;
    tch::manual_seed(2);
    let c = small_diffusion_config();
    let l = c.tokens_per_clip() as i64;
    let video_vs = nn::VarStore::new(Device::Cpu);
    let video = VideoDenoiser::new(&video_vs.root(), &c, &codebook(&c), 8);
    let action_vs = nn::VarStore::new(Device::Cpu);
    let action = ActionDenoiser::new(&action_vs.root(), &c, video.width(), 8, 0);
    let d = diffusion_of(&c);
    let (j, a) = (c.vqvae.codebook_size as i64, (c.actions.horizon * c.actions.dims) as i64);
    let batch = Batch {
        history: Tensor::randint(j, [8, l], (Kind::Int64, Device::Cpu)),
        future: Tensor::randint(j, [8, l], (Kind::Int64, Device::Cpu)),
        language: Tensor::randn([8, 8], (Kind::Float, Device::Cpu)),
        actions: Some(Tensor::randint(c.actions.bins as i64, [8, a], (Kind::Int64, Device::Cpu))),
        proprio: None,
        frame: None,
        proprio_kept: None,
    };
    let k = [1usize, 10, 25, 40, 55, 70, 85, 100];
    let step = |precision: Precision| {
        let _p = vpdd_models::precision::products_in(precision);
        tch::manual_seed(11);
        let lv = video_loss(&video, &d, &batch.history, &batch.future, &batch.language, &k).0.vlb.mean(Kind::Float);
        tch::manual_seed(11);
        let la = action_loss(&video, &action, &d, &batch, &k).0.vlb.mean(Kind::Float);
        for vs in [&video_vs, &action_vs] {
            for v in vs.trainable_variables() {
                let _ = v.grad().defined().then(|| v.grad().zero_());
            }
        }
        (&lv + &la).backward();
        let grads: Vec<Tensor> =
            [&video_vs, &action_vs].iter().flat_map(|vs| vs.trainable_variables()).map(|v| v.grad().flatten(0, -1).copy()).collect();
        (lv.double_value(&[]), la.double_value(&[]), Tensor::cat(&grads, 0))
    };
    let (v32, a32, g32) = step(Precision::F32);
    let (v16, a16, g16) = step(Precision::Bf16);
    eprintln!("p_θ1 loss f32 {v32:.5} bf16 {v16:.5}; p_θ2 loss f32 {a32:.5} bf16 {a16:.5}");
    assert!(v16 != v32, "bf16 ran in f32");
    assert!((v16 - v32).abs() < 0.01 * v32, "p_θ1: bf16 {v16} against f32 {v32}");
    assert!((a16 - a32).abs() < 0.01 * a32, "p_θ2: bf16 {a16} against f32 {a32}");
    let cosine = (&g32 * &g16).sum(Kind::Double).double_value(&[]) / (g32.norm().double_value(&[]) * g16.norm().double_value(&[]));
    assert!(cosine > 0.99, "gradient cosine {cosine}");
    for vs in [&video_vs, &action_vs] {
        assert!(vs.trainable_variables().iter().all(|v| v.kind() == Kind::Float), "weights stay f32");
    }
}

/// In a process of its own, as [`video_denoiser_overfits_one_batch`].
#[test]
fn action_denoiser_overfits_one_batch_and_never_changes_the_video_model() {
    common::run_child("action_overfit_child", &[]);
}

#[test]
#[ignore = "a child process of action_denoiser_overfits_one_batch_and_never_changes_the_video_model"]
fn action_overfit_child() {
    for (coordinates, cross) in [(false, false), (true, false), (false, true)] {
        tch::manual_seed(1);
        let mut c = small_diffusion_config();
        c.action_model.token_coordinates = coordinates;
        c.action_model.cross_attend_z = cross;
        overfits_one_batch_and_never_changes_the_video_model(&c);
    }
}

/// p_θ1's hidden states alone (what fine-tuning reads) are the full forward's,
/// with the same history code vectors.
#[test]
fn the_video_models_hidden_states_alone_are_the_full_forwards() {
    tch::manual_seed(6);
    let c = small_diffusion_config();
    let vs = nn::VarStore::new(Device::Cpu);
    let video = VideoDenoiser::new(&vs.root(), &c, &codebook(&c), 8);
    let (j, l) = (c.vqvae.codebook_size as i64, c.tokens_per_clip() as i64);
    let ids = |hi: i64| Tensor::randint(hi, [3, l], (Kind::Int64, Device::Cpu));
    let (history, x_k) = (ids(j), ids(j + 1));
    let (k, language) = (Tensor::from_slice(&[1i64, 40, 99]), Tensor::randn([3, 8], (Kind::Float, Device::Cpu)));
    let full = tch::no_grad(|| video.forward(&history, &x_k, &k, &language));
    let (hidden, codes) = tch::no_grad(|| video.hidden(&history, &x_k, &k, &language));
    assert_eq!(hidden.size(), full.hidden.size());
    assert!(hidden.equal(&full.hidden) && codes.equal(&full.history));
}

/// p_θ2's logits at action position i read z and the action tokens up to
/// i, and no later one: with z in its causal sequence (the paper's GPT2) and
/// with z read by cross-attention (`cross_attend_z`).
#[test]
fn action_logits_read_z_and_no_later_action_token() {
    let f = (Kind::Float, Device::Cpu);
    for cross in [false, true] {
        tch::manual_seed(5);
        let mut c = small_diffusion_config();
        c.action_model.cross_attend_z = cross;
        let vs = nn::VarStore::new(Device::Cpu);
        let (w, l, a) = (24, c.tokens_per_clip() as i64, (c.actions.horizon * c.actions.dims) as i64);
        let model = ActionDenoiser::new(&vs.root(), &c, w, 8, 0);
        let (first, bins) = (c.vocab().video as i64, c.actions.bins as i64);
        let z = Tensor::randn([1, l, w], f);
        let codes = Tensor::randn([1, l, c.vqvae.code_dim as i64], f);
        let x_k = Tensor::randint(bins, [1, a], (Kind::Int64, Device::Cpu)) + first;
        let (k, language) = (Tensor::from_slice(&[50i64]), Tensor::randn([1, 8], f));
        let logits = |z: &Tensor, x: &Tensor| tch::no_grad(|| model.forward(z, Some(&codes), x, &k, &language, None, None));
        let base = logits(&z, &x_k);
        // The largest change of each action position's logits `[A]`.
        let change = |other: &Tensor| Vec::<f64>::try_from((other - &base).abs().amax([2], false).squeeze_dim(0)).unwrap();
        let moved_z = change(&logits(&(&z + Tensor::randn_like(&z)), &x_k));
        assert!(moved_z.iter().all(|&d| d > 1e-4), "cross_attend_z = {cross}: a position ignores z: {moved_z:?}");
        let j = a / 2;
        let x_j = x_k.copy();
        let _ = x_j.get(0).get(j).fill_((x_k.int64_value(&[0, j]) - first + 1) % bins + first);
        let moved_j = change(&logits(&z, &x_j));
        for (i, d) in moved_j.iter().enumerate() {
            if (i as i64) < j {
                assert!(*d < 1e-6, "cross_attend_z = {cross}: position {i} reads the later action token {j} ({d})");
            } else {
                assert!(*d > 1e-6, "cross_attend_z = {cross}: position {i} ignores action token {j} at or before it ({d})");
            }
        }
    }
}

fn overfits_one_batch_and_never_changes_the_video_model(c: &Config) {
    let l = c.tokens_per_clip() as i64;
    let mut video_vs = nn::VarStore::new(Device::Cpu);
    let video = VideoDenoiser::new(&video_vs.root(), c, &codebook(c), 8);
    video_vs.freeze();
    let before: Vec<(String, Tensor)> =
        vpdd_models::checkpoint::named_variables(&video_vs).into_iter().map(|(n, t)| (n, t.copy())).collect();
    let vs = nn::VarStore::new(Device::Cpu);
    let action = ActionDenoiser::new(&vs.root(), c, video.width(), 8, 0);
    let d = diffusion_of(c);
    let j = c.vqvae.codebook_size as i64;
    let a = (c.actions.horizon * c.actions.dims) as i64;
    let history = Tensor::randint(j, [4, l], (Kind::Int64, Device::Cpu));
    let future = Tensor::randint(j, [4, l], (Kind::Int64, Device::Cpu));
    let bins = Tensor::randint(c.actions.bins as i64, [4, a], (Kind::Int64, Device::Cpu));
    let lang = Tensor::randn([4, 8], (Kind::Float, Device::Cpu));
    let k = [1usize, 25, 60, 100];
    let batch = Batch { history, future, language: lang, actions: Some(bins), proprio: None, frame: None, proprio_kept: None };
    // p_θ2 receives gradient; p_θ1 receives none.
    let probe = action_loss(&video, &action, &d, &batch, &k).0.vlb.mean(Kind::Float);
    probe.backward();
    let grad: f64 = vs.trainable_variables().iter().map(|v| v.grad().abs().sum(Kind::Double).double_value(&[])).sum();
    assert!(grad > 0.0, "p_θ2 got no gradient");
    for (n, t) in vpdd_models::checkpoint::named_variables(&video_vs) {
        assert!(!t.requires_grad() && !t.grad().defined(), "p_θ1 parameter {n} takes gradient");
    }
    for v in vs.trainable_variables() {
        let _ = v.grad().zero_();
    }
    let (first, last) = overfit(&vs, 80, || action_loss(&video, &action, &d, &batch, &k).0.vlb);
    eprintln!("p_θ2 overfit: {first:.4} → {last:.4}");
    assert!(last < first / 10.0, "p_θ2 loss {first:.4} → {last:.4}: did not fall 10×");
    for ((n, a), (_, b)) in before.iter().zip(vpdd_models::checkpoint::named_variables(&video_vs)) {
        assert!(a.equal(&b), "p_θ1 parameter {n} changed during fine-tuning");
    }
}

/// p_θ2's masked accuracy, after overfitting, on two sequences alike in
/// everything (clips, instruction, all-[MASK] actions at k = T) but the
/// robot's state `states` `[2, P]` or the current frame `frames` `[2, 3, S, S]`,
/// with different target actions: only a model that reads what differs can
/// get both right.
fn accuracy_on_two_told_apart_by(c: &Config, states: Option<&Tensor>, frames: Option<&Tensor>) -> f64 {
    tch::manual_seed(3);
    let l = c.tokens_per_clip() as i64;
    let mut video_vs = nn::VarStore::new(Device::Cpu);
    let video = VideoDenoiser::new(&video_vs.root(), c, &codebook(c), 8);
    video_vs.freeze();
    let d = diffusion_of(c);
    let a = (c.actions.horizon * c.actions.dims) as i64;
    let j = c.vqvae.codebook_size as i64;
    let one = |t: Tensor| t.repeat([2, 1]);
    let targets = Tensor::stack(&[Tensor::full([a], 1, (Kind::Int64, Device::Cpu)), Tensor::full([a], 6, (Kind::Int64, Device::Cpu))], 0);
    let k = [100usize, 100];
    let vs = nn::VarStore::new(Device::Cpu);
    let proprio_dims = states.map_or(0, |s| s.size()[1]);
    let action = ActionDenoiser::new(&vs.root(), c, video.width(), 8, proprio_dims);
    if let Some(s) = states {
        action.set_proprio_stats(&s.mean_dim(0, false, Kind::Float), &s.std_dim(0, false, false));
    }
    let batch = Batch {
        history: one(Tensor::randint(j, [1, l], (Kind::Int64, Device::Cpu))),
        future: one(Tensor::randint(j, [1, l], (Kind::Int64, Device::Cpu))),
        language: one(Tensor::randn([1, 8], (Kind::Float, Device::Cpu))),
        actions: Some(targets.shallow_clone()),
        proprio: states.map(Tensor::shallow_clone),
        frame: frames.filter(|_| action.takes_frames()).map(Tensor::shallow_clone),
        proprio_kept: None,
    };
    // 150 steps: at 60, the frame's two targets were learnt on one CPU and not on
    // another (an AVX-512 EPYC: masked accuracy 0.50), a margin too thin to test.
    let _ = overfit(&vs, 150, || action_loss(&video, &action, &d, &batch, &k).0.vlb);
    tch::manual_seed(7);
    action_loss(&video, &action, &d, &batch, &k).1
}

#[test]
fn action_denoiser_tells_apart_by_proprioception_alone() {
    let c = small_diffusion_config();
    // States far apart in raw units; the standardisation brings them to ±1.
    let states = Tensor::from_slice(&[0.1f32, 0.5, 0.2, 1.0, 0.3, 0.7, 0.05, 0.0]).view([2, 4]);
    let with = accuracy_on_two_told_apart_by(&c, Some(&states), None);
    let without = accuracy_on_two_told_apart_by(&c, None, None);
    eprintln!("masked accuracy with proprioception {with:.2}, without {without:.2}");
    assert!(with > 0.99, "with proprioception the two targets are learnable: accuracy {with:.2}");
    assert!(without < 0.75, "without it they are indistinguishable: accuracy {without:.2}");
}

/// Fine-tuning's proprioception dropout: a sequence whose `proprio_kept` is 0
/// gets the same condition whatever its state, one whose is 1 does not.
#[test]
fn proprioception_left_out_makes_no_difference_to_the_condition() {
    let mut c = small_diffusion_config();
    // No history at all (the read-out that `tiny` sets reads the history codes).
    c.action_model.history_input = false;
    c.action_model.history_readout = 0;
    tch::manual_seed(5);
    let vs = nn::VarStore::new(Device::Cpu);
    let action = ActionDenoiser::new(&vs.root(), &c, 16, 8, 4);
    let language = Tensor::randn([2, 8], (Kind::Float, Device::Cpu));
    let state = |x: f32| Tensor::from_slice(&[x, 0.5, 0.2, 1.0, x, 0.7, 0.05, 0.0]).view([2, 4]);
    let kept = Tensor::from_slice(&[1.0f32, 0.0]);
    let (a, b) = (state(0.1), state(0.9));
    let with_kept = |s: &Tensor| action.context(None, &language, Some(s), None, Some(&kept)).condition().shallow_clone();
    let (ca, cb) = (with_kept(&a), with_kept(&b));
    let diff = |x: &Tensor, y: &Tensor| f64::try_from((x - y).abs().max()).unwrap();
    assert!(diff(&ca.get(0), &cb.get(0)) > 1e-3, "kept: the state changes the condition");
    assert_eq!(diff(&ca.get(1), &cb.get(1)), 0.0, "left out: the state changes nothing");
    // kept everywhere is the context without a mask
    let all =
        action.context(None, &language, Some(&a), None, Some(&Tensor::ones([2], (Kind::Float, Device::Cpu)))).condition().shallow_clone();
    assert_eq!(diff(&all, action.context(None, &language, Some(&a), None, None).condition()), 0.0);
}

/// `action_model.history_readout`: a fresh read-out changes nothing (it
/// starts at zero), and once moved, it adds to the condition token exactly
/// W₂·flatten(codes·W₁ᵀ + b₁) + b₂, computed here place by place.
#[test]
fn the_history_readout_starts_at_zero_and_is_one_linear_map_of_every_place() {
    let mut c = small_diffusion_config();
    c.action_model.history_input = true;
    c.action_model.history_readout = 0;
    let (l, d, rank) = (c.tokens_per_clip() as i64, c.vqvae.code_dim as i64, 3i64);
    tch::manual_seed(5);
    let mut without_vs = nn::VarStore::new(Device::Cpu);
    let without = ActionDenoiser::new(&without_vs.root(), &c, 16, 8, 0);
    c.action_model.history_readout = rank as u32;
    let with_vs = nn::VarStore::new(Device::Cpu);
    let with = ActionDenoiser::new(&with_vs.root(), &c, 16, 8, 0);
    without_vs.copy(&with_vs).unwrap();
    let f = || Tensor::randn([2, l, d], (Kind::Float, Device::Cpu));
    let (codes, z) = (f(), Tensor::randn([2, l, 16], (Kind::Float, Device::Cpu)));
    let language = Tensor::randn([2, 8], (Kind::Float, Device::Cpu));
    let a = (c.actions.horizon * c.actions.dims) as i64;
    let x_k = Tensor::full([2, a], c.vocab().mask() as i64, (Kind::Int64, Device::Cpu));
    let k = Tensor::from_slice(&[100i64, 40]);
    let out = |m: &ActionDenoiser| m.forward(&z, Some(&codes), &x_k, &k, &language, None, None);
    assert!(out(&with).equal(&out(&without)), "a fresh read-out changes p_θ2's output");
    let vars = with_vs.variables();
    tch::no_grad(|| {
        for name in ["readout.readout.weight", "readout.readout.bias"] {
            let _ = vars[name].shallow_clone().copy_(&Tensor::randn(vars[name].size(), (Kind::Float, Device::Cpu)));
        }
    });
    let condition = |m: &ActionDenoiser| m.context(Some(&codes), &language, None, None, None).condition().squeeze_dim(1);
    let added = condition(&with) - condition(&without);
    let (w1, b1, w2, b2) =
        (&vars["readout.reduce.weight"], &vars["readout.reduce.bias"], &vars["readout.readout.weight"], &vars["readout.readout.bias"]);
    for b in 0..2 {
        let mut expected = b2.copy();
        for p in 0..l {
            let reduced = w1.matmul(&codes.get(b).get(p)) + b1;
            expected = expected + w2.narrow(1, p * rank, rank).matmul(&reduced);
        }
        let err = f64::try_from((added.get(b) - &expected).abs().max()).unwrap();
        assert!(err < 1e-4, "sequence {b}: the read-out's term is off by {err}");
    }
    assert!(f64::try_from(added.abs().max()).unwrap() > 1e-2, "a moved read-out changes the condition");
}

/// The same with frames that differ only by where one bright pixel is, two
/// pixels apart: a p_θ2 with frame keypoints tells them apart, one without
/// (which sees the same clip codes for both) cannot.
#[test]
fn action_denoiser_tells_apart_by_the_current_frame_alone() {
    let mut c = small_diffusion_config();
    let s = c.data.frame_size as i64;
    let frames = Tensor::zeros([2, 3, s, s], (Kind::Float, Device::Cpu));
    let _ = frames.get(0).narrow(1, 7, 1).narrow(2, 7, 1).fill_(1.0);
    let _ = frames.get(1).narrow(1, 7, 1).narrow(2, 9, 1).fill_(1.0);
    c.action_model.frame_keypoints = 8;
    let with = accuracy_on_two_told_apart_by(&c, None, Some(&frames));
    c.action_model.frame_keypoints = 0;
    let without = accuracy_on_two_told_apart_by(&c, None, Some(&frames));
    eprintln!("masked accuracy with frame keypoints {with:.2}, without {without:.2}");
    assert!(with > 0.99, "with the frame the two targets are learnable: accuracy {with:.2}");
    assert!(without < 0.75, "without it they are indistinguishable: accuracy {without:.2}");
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
        layout: ClipLayout { clip_frames: 4, stride: 1, pad_start: true, fill: vpdd_config::HistoryFill::Zeros },
        frame_size: c.data.frame_size,
        action_dims: 2,
        action_bins: 8,
        proprio_dims: 4,
        shift_augment: None,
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
            // tasks t, u, t; listed in the reverse order of the source demos
            task: if e == 1 { "u" } else { "t" }.into(),
            instruction: if e == 0 { "push the button" } else { "open the drawer" }.into(),
            source_episode: 2 - e as u32,
            video: (0..9 * l).map(|i| ((i / l) as u16 * 3 + e) % 32).collect(),
            actions: (0..16).map(|i| (i % 8) as u16).collect(),
            proprio: (0..8 * 4).map(|i| (i as f32 * 0.1 + e as f32).sin()).collect(),
            shift: None,
        })
        .unwrap();
    }
    w.finish(&[("actions.json", serde_json::to_vec(&tokenizer).unwrap())]).unwrap();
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
    assert_eq!(common::steps_logged(&pre), (1..=6).collect::<Vec<_>>(), "the resumed run continues at step 4");
    for f in ["model.safetensors", "ema.safetensors", "state.json", "curves.png"] {
        assert!(pre.join(f).is_file(), "{f} missing");
    }
    let e = pretrain_on(&opts, &cb, "vq2", Path::new("vq2.safetensors")).unwrap_err().to_string();
    assert!(e.contains("made by VQ-VAE checkpoint vq1, not by vq2"), "{e}");

    let p1_bytes = std::fs::read(pre.join("ema.safetensors")).unwrap();
    let fine = tmp("fine");
    c.finetune.steps = 4;
    let fopts = finetune_options(&tokens, &pre, &fine, &c);
    finetune(&fopts).unwrap();
    assert_eq!(common::steps_logged(&fine), (1..=4).collect::<Vec<_>>());
    assert_eq!(std::fs::read(pre.join("ema.safetensors")).unwrap(), p1_bytes, "fine-tuning rewrote p_θ1");
    assert!(fine.join("actions.json").is_file());
    let mut other = FinetuneOptions { instructions: Instructions { encoder: "another".into(), ..instructions(8) }, ..fopts };
    other.out = tmp("fine2");
    let e = finetune(&other).unwrap_err().to_string();
    assert!(e.contains("embedded by \"test-encoder\", not by another"), "{e}");
    // With proprioception: p_θ2 trains on the demos' states and loads back
    // with their standardisation.
    let fine_p = tmp("fine-proprio");
    let mut cp = c.clone();
    cp.action_model.proprio = true;
    let with_proprio = finetune_options(&tokens, &pre, &fine_p, &cp);
    finetune(&with_proprio).unwrap();
    let (_vs, model, _, inputs) =
        vpdd_models::gpt2::load_action_model(&fine_p, &cp, c.video_model.width as i64, Device::Cpu, true).unwrap();
    assert_eq!((model.proprio_dims(), inputs["proprio_dims"].as_i64()), (4, Some(4)));
    let e = vpdd_models::gpt2::load_action_model(&fine_p, &c, c.video_model.width as i64, Device::Cpu, true).unwrap_err().to_string();
    assert!(e.contains("another [action_model]"), "{e}");
    std::fs::remove_dir_all(fine_p).unwrap();
    // A history filled otherwise than the demos' tokens were cut is refused
    // before training, and a p_θ2 under a config that fills otherwise than
    // it was trained.
    let mut filled = c.clone();
    filled.data.history_fill = vpdd_config::HistoryFill::FirstFrame;
    let e = finetune(&finetune_options(&tokens, &pre, &tmp("fine-filled"), &filled)).unwrap_err().to_string();
    assert!(e.contains("history_fill = \"zeros\"") && e.contains("\"first_frame\"") && e.contains("encode the demos again"), "{e}");
    let e = vpdd_models::gpt2::load_action_model(&fine, &filled, c.video_model.width as i64, Device::Cpu, true).unwrap_err().to_string();
    assert!(e.contains("trained on histories filled with data.history_fill = \"zeros\""), "{e}");
    // 0 steps: the randomly initialised p_θ1 of the "without pre-training" baseline.
    let pre0 = tmp("pre0");
    let zero = PretrainOptions {
        out: pre0.clone(),
        resume: false,
        config: Config { pretrain: vpdd_config::TrainConfig { steps: 0, ..c.pretrain.clone() }, ..c.clone() },
        ..opts
    };
    pretrain_on(&zero, &cb, "vq1", Path::new("vq")).unwrap();
    assert_eq!(vpdd_models::checkpoint::read_state(&pre0).unwrap().step, 0);
    assert!(pre0.join("ema.safetensors").is_file());
    for d in [tokens, pre, fine, pre0] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

/// Data-parallel training (issue 19) of both diffusion stages: N ranks take
/// the steps that one process takes on the same global batch
/// ([`common::assert_ranks_take_the_steps_of_one_process`]). In a process of its
/// own, as the other tests here draw from torch's one generator.
#[test]
fn data_parallel_ranks_take_the_steps_of_one_process() {
    common::run_child("data_parallel_child", &[]);
}

#[test]
#[ignore = "a child process of data_parallel_ranks_take_the_steps_of_one_process"]
fn data_parallel_child() {
    let mut c = small_diffusion_config();
    c.action_model.proprio = true;
    for t in [&mut c.pretrain, &mut c.finetune] {
        t.batch_size = 4;
        t.checkpoint_every = 2;
        // A constant rate: a schedule over the run's steps (tiny's cosine and
        // warm-up) differs between a run of 2 steps resumed to 4 and a run of 4.
        t.lr_schedule = vpdd_config::LrSchedule::Constant;
        t.warmup_steps = 0;
    }
    let tokens = tmp("dp-tokens");
    token_dataset(&tokens, &c, "vq1");
    tch::manual_seed(11);
    let cb = codebook(&c);
    let pretrain_options = |out: &Path, steps: u64, resume: bool| {
        let mut config = c.clone();
        config.pretrain.steps = steps;
        PretrainOptions { tokens: vec![tokens.clone()], out: out.into(), config, instructions: instructions(8), resume, progress: false }
    };
    // A tensor is not shared between threads: each rank makes its own codebook from these values.
    let (cb_values, cb_size) = (Vec::<f32>::try_from(cb.flatten(0, -1)).unwrap(), cb.size());
    common::assert_ranks_take_the_steps_of_one_process(
        &tmp("dp-pretrain"),
        "model.safetensors",
        c.pretrain.lr,
        |out, world, steps, resume| {
            let opts = pretrain_options(out, steps, resume);
            common::on_ranks(world, |rank| {
                let cb = Tensor::from_slice(&cb_values).view(cb_size.as_slice());
                pretrain_on_ranks(&opts, &cb, "vq1", Path::new("vq"), rank)
            })
        },
    );
    // p_θ2 on a p_θ1 of 4 steps, with proprioception (its statistics are every rank's own)
    let video_model = tmp("dp-video-model");
    pretrain_on(&pretrain_options(&video_model, 4, false), &cb, "vq1", Path::new("vq")).unwrap();
    common::assert_ranks_take_the_steps_of_one_process(
        &tmp("dp-finetune"),
        "model.safetensors",
        c.finetune.lr,
        |out, world, steps, resume| {
            let mut config = c.clone();
            config.finetune.steps = steps;
            let opts = FinetuneOptions { resume, ..finetune_options(&tokens, &video_model, out, &config) };
            common::on_ranks(world, |rank| finetune_in(&opts, rank, Device::Cpu))
        },
    );
    for d in [tokens, video_model] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

/// The stage run that [`a_killed_and_resumed_stage_equals_one_run_bit_for_bit`]
/// kills: started by it in a child process of this test binary (with
/// `VPDD_RESUME_CHILD` naming its folder), never on its own.
#[test]
#[ignore = "a child process of a_killed_and_resumed_stage_equals_one_run_bit_for_bit"]
fn killed_stage_child() {
    let dir = PathBuf::from(std::env::var("VPDD_RESUME_CHILD").expect("run by its parent test"));
    let (stage, run) = (std::env::var("VPDD_RESUME_STAGE").unwrap(), std::env::var("VPDD_RESUME_RUN").unwrap());
    // the resumed run continues in the killed run's folder
    let folder = if run == "straight" { "straight" } else { "killed" };
    run_resume_stage(&dir, &stage, &dir.join(format!("{stage}-{folder}")), run == "resumed");
}

const RESUME_STEPS: u64 = 60;

/// Trains `stage` of the resume test in `out` on the folder's tokens (and, for
/// fine-tuning, its reference p_θ1), one thread, a checkpoint every 4 steps.
fn run_resume_stage(dir: &Path, stage: &str, out: &Path, resume: bool) {
    tch::set_num_threads(1);
    let mut c = small_diffusion_config();
    c.action_model.proprio = true;
    for t in [&mut c.pretrain, &mut c.finetune] {
        t.steps = RESUME_STEPS;
        t.checkpoint_every = 4;
        t.lr_schedule = vpdd_config::LrSchedule::Cosine;
        t.warmup_steps = 5;
    }
    let tokens = vec![dir.join("tokens")];
    if stage == "pretrain" {
        let cb = Tensor::read_safetensors(dir.join("codebook.safetensors")).unwrap().remove(0).1;
        let opts = PretrainOptions { tokens, out: out.into(), config: c, instructions: instructions(8), resume, progress: false };
        pretrain_on(&opts, &cb, "vq1", Path::new("vq")).unwrap();
    } else {
        finetune(&FinetuneOptions { resume, ..finetune_options(&tokens[0], &dir.join("pretrain-straight"), out, &c) }).unwrap();
    }
}

/// Both diffusion stages: a run SIGKILLed part way and resumed from its last
/// checkpoint ends with the weights, EMA and Adam moments of a run that was
/// never interrupted, bit for bit, and logs each step once.
#[test]
fn a_killed_and_resumed_stage_equals_one_run_bit_for_bit() {
    let dir = tmp("resume");
    let c = small_diffusion_config();
    std::fs::create_dir_all(&dir).unwrap();
    token_dataset(&dir.join("tokens"), &c, "vq1");
    tch::manual_seed(3);
    Tensor::write_safetensors(&[("codebook", codebook(&c))], dir.join("codebook.safetensors")).unwrap();
    for stage in ["pretrain", "finetune"] {
        let env = |run: &'static str| {
            [("VPDD_RESUME_CHILD", dir.as_path()), ("VPDD_RESUME_STAGE", Path::new(stage)), ("VPDD_RESUME_RUN", Path::new(run))]
        };
        common::run_child("killed_stage_child", &env("straight"));
        let (straight, killed) = (dir.join(format!("{stage}-straight")), dir.join(format!("{stage}-killed")));
        let at_kill = common::kill_child_run("killed_stage_child", &env("killed"), 8, RESUME_STEPS, || {
            vpdd_models::checkpoint::read_state(&killed).ok().map(|s| s.step)
        });
        common::run_child("killed_stage_child", &env("resumed"));
        common::assert_same_tensors(&straight, &killed, &["model.safetensors", "ema.safetensors", "optimizer.safetensors"], stage);
        assert_eq!(common::steps_logged(&killed), (1..=RESUME_STEPS).collect::<Vec<_>>(), "{stage}: each step logged once");
        common::assert_no_leftovers(&killed);
        eprintln!("{stage}: killed at step {at_kill} of {RESUME_STEPS}, resumed bit for bit");
    }
    std::fs::remove_dir_all(dir).unwrap();
}

/// Every damaged copy of a checkpoint file (weights, EMA, state, the action
/// tokenizer), and a weights file of another model, is refused by the loader
/// with one line naming the file, and left as it was.
#[test]
fn every_damaged_checkpoint_file_is_a_one_line_error_naming_it() {
    use vpdd_data::damage::{damaged_copies, safetensors_header_len};
    let mut c = small_diffusion_config();
    c.pretrain.steps = 2;
    c.finetune.steps = 2;
    let dir = tmp("damaged");
    token_dataset(&dir.join("tokens"), &c, "vq1");
    let (pre, fine) = (dir.join("pre"), dir.join("fine"));
    pretrain_fresh(&dir.join("tokens"), &pre, &c);
    finetune(&finetune_options(&dir.join("tokens"), &pre, &fine, &c)).unwrap();
    let width = c.video_model.width as i64;
    let load_pre = || vpdd_models::perceiver::load_video_model(&pre, &c, Device::Cpu, true).map(|_| ());
    let load_fine = || vpdd_models::gpt2::load_action_model(&fine, &c, width, Device::Cpu, true).map(|_| ());
    load_pre().unwrap();
    load_fine().unwrap();
    let damage = |path: &Path| {
        let bytes = std::fs::read(path).unwrap();
        let header = if path.extension().is_some_and(|e| e == "safetensors") { safetensors_header_len(&bytes) } else { 0 };
        (bytes.clone(), damaged_copies(&bytes, header))
    };
    let mut tried = 0;
    for (file, load) in [
        (pre.join("ema.safetensors"), &load_pre as &dyn Fn() -> anyhow::Result<()>),
        (pre.join("state.json"), &load_pre),
        (fine.join("ema.safetensors"), &load_fine),
        (fine.join("state.json"), &load_fine),
        (fine.join("actions.json"), &load_fine),
    ] {
        let name = file.file_name().unwrap().to_string_lossy().into_owned();
        let (good, copies) = damage(&file);
        for (what, bad) in copies {
            std::fs::write(&file, &bad).unwrap();
            let e = load().err().unwrap_or_else(|| panic!("{} {what} was loaded", file.display())).to_string();
            assert!(e.contains(&name) && e.lines().count() == 1, "{} {what}: {e}", file.display());
            assert_eq!(std::fs::read(&file).unwrap(), bad, "loading {name} changed it");
            tried += 1;
        }
        std::fs::write(&file, good).unwrap();
    }
    // p_θ1's weights where p_θ2's belong: a file of another model
    let own = std::fs::read(fine.join("ema.safetensors")).unwrap();
    std::fs::copy(pre.join("ema.safetensors"), fine.join("ema.safetensors")).unwrap();
    let e = load_fine().unwrap_err().to_string();
    assert!(e.contains("ema.safetensors") && e.contains("another model"), "{e}");
    std::fs::write(fine.join("ema.safetensors"), own).unwrap();
    tried += 1;
    load_fine().unwrap();
    eprintln!("{tried} damaged checkpoint files, each a one-line error naming the file");
    std::fs::remove_dir_all(dir).unwrap();
}

/// `demos_per_task`: the first n demos of each task by their index in the
/// demo dataset, whatever order the token dataset lists them in.
#[test]
fn demos_per_task_takes_the_first_demos_of_each_task() {
    use vpdd_train::batches::{acting_clips, used_episodes};
    let c = small_diffusion_config();
    let dir = tmp("demos-per-task");
    token_dataset(&dir, &c, "vq1");
    let ds = vpdd_data::tokens::TokenDataset::open(&dir).unwrap();
    assert_eq!(used_episodes(&ds, None).unwrap(), vec![0, 1, 2]);
    // task t: episodes 0 (demo 2) and 2 (demo 0); task u: episode 1 (demo 1)
    assert_eq!(used_episodes(&ds, Some(1)).unwrap(), vec![1, 2]);
    let e = used_episodes(&ds, Some(2)).unwrap_err().to_string();
    assert!(e.contains("holds 1 demos of u, fewer than the 2 per task"), "{e}");
    let items = acting_clips(std::slice::from_ref(&ds), Some(1)).unwrap();
    assert_eq!(items.len(), 2 * 8, "8 acting clips of each of the two demos");
    assert!(items.iter().all(|i| i.episode != 0));
    std::fs::remove_dir_all(dir).unwrap();
}

/// Video-MTDT learns its demos by behaviour cloning (its loss falls), logs
/// and checkpoints like the diffusion stages, resumes its step count and
/// refuses tokens of another VQ-VAE.
#[test]
fn video_mtdt_learns_its_demos_and_resumes() {
    use vpdd_train::mtdt::{train_mtdt, MtdtOptions};
    tch::manual_seed(4);
    let mut c = small_diffusion_config();
    c.action_model.proprio = true;
    c.finetune.steps = 80;
    c.finetune.checkpoint_every = 40;
    c.finetune.warmup_steps = 0;
    let tokens = tmp("mtdt-tokens");
    token_dataset(&tokens, &c, "vq1");
    let vqvae = vpdd_models::testing::random_vqvae(&c, "vq1");
    let out = tmp("mtdt");
    let mut opts = MtdtOptions {
        tokens: vec![tokens.clone()],
        vqvae: &vqvae,
        out: out.clone(),
        config: c.clone(),
        instructions: instructions(8),
        resume: false,
        progress: false,
    };
    train_mtdt(&opts).unwrap();
    let losses: Vec<f64> = std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"].as_f64().unwrap())
        .collect();
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
    let (first, last) = (mean(&losses[..10]), mean(&losses[70..]));
    assert!(last < 0.5 * first, "behaviour cloning did not fit the demos: {first:.3} → {last:.3}");
    for f in ["model.safetensors", "ema.safetensors", "state.json", "actions.json", "curves.png"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let state = vpdd_models::checkpoint::read_state(&out).unwrap();
    assert_eq!((state.stage.as_str(), state.inputs["proprio_dims"].as_u64()), ("mtdt", Some(4)));
    opts.resume = true;
    opts.config.finetune.steps = 90;
    train_mtdt(&opts).unwrap();
    assert_eq!(common::steps_logged(&out), (1..=90).collect::<Vec<_>>(), "the resumed run continues at step 81");
    let other = vpdd_models::testing::random_vqvae(&c, "vq2");
    let e = train_mtdt(&MtdtOptions { vqvae: &other, out: tmp("mtdt2"), resume: false, ..opts }).unwrap_err().to_string();
    assert!(e.contains("not by vq2"), "{e}");
    for d in [tokens, out] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

/// A feature baseline's head (R3M-/VC-1-Diffusion) learns from z alone: two
/// sequences alike in everything but their frames' features `[2, T, F]`,
/// with different target actions, are told apart when the features differ
/// and not when they are equal; its loss falls as it fits them.
#[test]
fn feature_head_tells_apart_by_the_frame_features_alone() {
    use vpdd_models::feature_head::feature_head_config;
    use vpdd_train::features::feature_action_loss;
    let c = small_diffusion_config();
    let (t, f) = (c.data.clip_frames as i64, 32i64);
    let d = diffusion_of(&c);
    let a = (c.actions.horizon * c.actions.dims) as i64;
    let targets = Tensor::stack(&[Tensor::full([a], 1, (Kind::Int64, Device::Cpu)), Tensor::full([a], 6, (Kind::Int64, Device::Cpu))], 0);
    let accuracy_with = |z: &Tensor| {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let head = ActionDenoiser::new(&vs.root(), feature_head_config(&c), f, 8, 0);
        let none = Tensor::zeros([2, 1], (Kind::Int64, Device::Cpu));
        let batch = Batch {
            history: none.shallow_clone(),
            future: none,
            language: Tensor::randn([1, 8], (Kind::Float, Device::Cpu)).repeat([2, 1]),
            actions: Some(targets.shallow_clone()),
            proprio: None,
            frame: None,
            proprio_kept: None,
        };
        let k = [100usize, 100];
        let (first, last) = overfit(&vs, 60, || feature_action_loss(&head, &d, &batch, z, &k).0.vlb);
        tch::manual_seed(7);
        (first, last, feature_action_loss(&head, &d, &batch, z, &k).1)
    };
    tch::manual_seed(5);
    let distinct = Tensor::randn([2, t, f], (Kind::Float, Device::Cpu));
    let (first, last, with) = accuracy_with(&distinct);
    let (.., without) = accuracy_with(&distinct.get(0).unsqueeze(0).repeat([2, 1, 1]));
    eprintln!("feature head: loss {first:.3} → {last:.3}; accuracy with distinct features {with:.2}, equal {without:.2}");
    assert!(last < first / 4.0, "the head's loss {first:.3} → {last:.3} did not fall");
    assert!(with > 0.99, "distinct features make the two targets learnable: accuracy {with:.2}");
    assert!(without < 0.75, "equal features leave them indistinguishable: accuracy {without:.2}");
}

/// `finetune.aux_loss_weight`: the stage's loss is the VLB plus w times x̃0's
/// cross-entropy (exactly, at step 1, where k is still drawn uniformly so
/// every weight is 1) and the VLB alone without it, both terms are logged, and the weight is one of the
/// stage's inputs, so a resume with another weight is refused.
#[test]
fn the_auxiliary_cross_entropy_adds_to_the_vlb_and_is_a_stage_input() {
    tch::manual_seed(4);
    let mut c = small_diffusion_config();
    let tokens = tmp("aux-tokens");
    token_dataset(&tokens, &c, "vq1");
    let pre = tmp("aux-pre");
    c.pretrain.steps = 2;
    pretrain_fresh(&tokens, &pre, &c);
    c.finetune.steps = 40;
    let first_row = |dir: &Path| -> serde_json::Value {
        serde_json::from_str(std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap().lines().next().unwrap()).unwrap()
    };
    let plain = tmp("aux-plain");
    finetune(&finetune_options(&tokens, &pre, &plain, &c)).unwrap();
    let with = tmp("aux-with");
    let w = 0.25;
    let mut ca = c.clone();
    ca.finetune.aux_loss_weight = w;
    finetune(&finetune_options(&tokens, &pre, &with, &ca)).unwrap();
    let (p, a) = (first_row(&plain), first_row(&with));
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or_else(|| panic!("{k} not logged"));
    // Each run is checked against its own logged terms: tests of this binary
    // run on threads that share torch's generator, so two runs need not draw
    // the same batch.
    assert!((f(&p, "loss") - f(&p, "vlb")).abs() < 1e-5 * f(&p, "vlb"), "without the weight the loss is the VLB: {p}");
    assert!(f(&a, "x0_ce") > 0.0);
    let want = f(&a, "vlb") + w * f(&a, "x0_ce");
    assert!((f(&a, "loss") - want).abs() < 1e-5 * want, "loss {} against VLB + w CE = {want}", f(&a, "loss"));
    // Training on the sum lowers x̃0's cross-entropy on the same data.
    let rows: Vec<serde_json::Value> =
        std::fs::read_to_string(with.join("metrics.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let mean = |r: &[serde_json::Value]| r.iter().map(|v| f(v, "x0_ce")).sum::<f64>() / r.len() as f64;
    let (early, late) = (mean(&rows[..10]), mean(&rows[30..]));
    assert!(late < early, "x0_ce {early:.3} over the first 10 steps, {late:.3} over the last 10");
    // Resuming with another weight is resuming another stage.
    let mut other = finetune_options(&tokens, &pre, &with, &c);
    other.resume = true;
    other.config.finetune.steps = 41;
    let e = finetune(&other).unwrap_err().to_string();
    assert!(e.contains("aux_loss_weight"), "{e}");
    for d in [tokens, pre, plain, with] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

/// SODA's denoiser sees the history only through the bottleneck z: two
/// sequences of one instruction and one noisy future (all [MASK], k = K)
/// whose histories differ, with different futures, are told apart once it
/// has fitted them, and not when their histories are equal; its loss falls.
#[test]
fn soda_tells_futures_apart_through_its_bottleneck_alone() {
    use vpdd_models::soda::Soda;
    use vpdd_train::pretrain::future_clip_loss;
    let c = small_diffusion_config();
    let (l, j) = (c.tokens_per_clip() as i64, c.vqvae.codebook_size as i64);
    let d = diffusion_of(&c);
    tch::manual_seed(5);
    let cb = codebook(&c);
    let futures = Tensor::stack(&[Tensor::full([l], 1, (Kind::Int64, Device::Cpu)), Tensor::full([l], 6, (Kind::Int64, Device::Cpu))], 0);
    let language = Tensor::randn([1, 8], (Kind::Float, Device::Cpu)).repeat([2, 1]);
    let k = [100usize, 100];
    let fit = |history: &Tensor| {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let soda = Soda::new(&vs.root(), &c, &cb, 8);
        let loss = || future_clip_loss(&d, &futures, &k, |x_k, kt| soda.forward(history, x_k, kt, &language));
        let (first, last) = overfit(&vs, 60, || loss().0.vlb);
        tch::manual_seed(7);
        (first, last, loss().1)
    };
    let distinct = Tensor::randint(j, [2, l], (Kind::Int64, Device::Cpu));
    let (first, last, with) = fit(&distinct);
    let (.., without) = fit(&distinct.get(0).unsqueeze(0).repeat([2, 1]));
    eprintln!("SODA: loss {first:.3} → {last:.3}; accuracy with distinct histories {with:.2}, equal {without:.2}");
    assert!(last < first / 4.0, "SODA's loss {first:.3} → {last:.3} did not fall");
    assert!(with > 0.99, "distinct histories make the two futures learnable through z: accuracy {with:.2}");
    assert!(without < 0.75, "equal histories leave them indistinguishable: accuracy {without:.2}");
}

/// SODA pre-trains as a stage of its own on p_θ1's clips (a folder that
/// p_θ1's loader refuses, and SODA's loader p_θ1's), and p_θ2's head
/// trains on its frozen z, recording which SODA; demos of another VQ-VAE
/// than SODA's are refused.
#[test]
fn soda_pretrains_as_a_stage_and_a_head_trains_on_its_z() {
    use vpdd_models::soda::{load_soda, HEAD_STAGE, PRETRAIN_STAGE};
    use vpdd_train::features::{train_feature_head, FeatureOptions, HeadInput};
    use vpdd_train::pretrain::pretrain_soda;
    tch::manual_seed(2);
    let mut c = small_diffusion_config();
    c.pretrain.steps = 4;
    c.finetune.steps = 4;
    c.action_model.proprio = true;
    let tokens = tmp("soda-tokens");
    token_dataset(&tokens, &c, "vq1");
    let vqvae = vpdd_models::testing::random_vqvae(&c, "vq1");
    let (soda_dir, head_dir) = (tmp("soda"), tmp("soda-head"));
    let opts = PretrainOptions {
        tokens: vec![tokens.clone()],
        out: soda_dir.clone(),
        config: c.clone(),
        instructions: instructions(8),
        resume: false,
        progress: false,
    };
    pretrain_soda(&opts, &vqvae).unwrap();
    assert_eq!(vpdd_models::checkpoint::read_state(&soda_dir).unwrap().stage, PRETRAIN_STAGE);
    let e = vpdd_models::perceiver::load_video_model(&soda_dir, &c, Device::Cpu, true).unwrap_err().to_string();
    assert!(e.contains("not p_θ1's (pretrain)"), "{e}");
    let pre = tmp("soda-p1");
    pretrain_fresh(&tokens, &pre, &c);
    let e = load_soda(&pre, &c, Device::Cpu, true).unwrap_err().to_string();
    assert!(e.contains("not SODA's (soda-pretrain)"), "{e}");

    let (_vs, soda, soda_inputs) = load_soda(&soda_dir, &c, Device::Cpu, true).unwrap();
    let head = |tokens: &Path, out: &Path| FeatureOptions {
        tokens: vec![tokens.to_path_buf()],
        input: HeadInput::Soda { model: &soda, inputs: soda_inputs.clone() },
        out: out.to_path_buf(),
        config: c.clone(),
        instructions: instructions(8),
        resume: false,
        progress: false,
    };
    train_feature_head(&head(&tokens, &head_dir)).unwrap();
    let state = vpdd_models::checkpoint::read_state(&head_dir).unwrap();
    assert_eq!((state.stage.as_str(), state.step), (HEAD_STAGE, 4));
    assert_eq!((&state.inputs["soda_inputs"], state.inputs["baseline"].as_str()), (&soda_inputs, Some("soda")));
    assert_eq!(common::steps_logged(&head_dir), vec![1, 2, 3, 4]);
    let other = tmp("soda-tokens-vq2");
    token_dataset(&other, &c, "vq2");
    let e = train_feature_head(&head(&other, &tmp("soda-head-bad"))).unwrap_err().to_string();
    assert!(e.contains("VQ-VAE \"vq1\"") && e.contains("are of vq2"), "{e}");
    for d in [tokens, other, soda_dir, head_dir, pre] {
        std::fs::remove_dir_all(d).unwrap();
    }
}
