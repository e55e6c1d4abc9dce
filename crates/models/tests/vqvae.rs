//! The VQ-VAE: shapes, gradients, the EMA codebook, overfitting, checkpoints.

use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};
use vpdd_config::Config;
use vpdd_models::vqvae::{load_checkpoint, save_checkpoint, Codebook};
use vpdd_models::VqVae;

fn small_config() -> Config {
    vpdd_models::testing::small_vqvae_config()
}

/// Clips of a bright square moving across a dark background, in [-0.5, 0.5].
fn moving_squares(n: i64, size: i64) -> Tensor {
    let clips = Tensor::full([n, 3, 4, size, size], -0.4, (Kind::Float, Device::Cpu));
    for i in 0..n {
        for t in 0..4 {
            let (x, y) = ((i * 3 + t * 2) % (size - 5), (i * 5 + t) % (size - 5));
            let _ = clips.get(i).narrow(1, t, 1).narrow(2, y, 5).narrow(3, x, 5).fill_(0.4 - 0.1 * i as f64);
        }
    }
    clips
}

#[test]
fn shapes_for_both_presets_and_clear_errors() {
    tch::manual_seed(0);
    for (preset, b, size, grid) in [("tiny", 2, 64, [1, 16, 16]), ("paper", 1, 96, [1, 24, 24])] {
        let c = Config::preset(preset).unwrap();
        let vs = nn::VarStore::new(Device::Cpu);
        let mut m = VqVae::new(&vs.root(), &c);
        let x = Tensor::rand([b, 3, 4, size, size], (Kind::Float, Device::Cpu)) - 0.5;
        let out = tch::no_grad(|| m.forward(&x, false)).unwrap();
        assert_eq!(out.codes.size(), [b, grid[0], grid[1], grid[2]], "{preset}");
        assert_eq!(out.reconstruction.size(), x.size(), "{preset}");
        assert_eq!(m.grid(), grid);
        let codes = tch::no_grad(|| m.encode(&x)).unwrap();
        assert_eq!(tch::no_grad(|| m.decode(&codes)).unwrap().size(), x.size());
        let e = m.encode(&Tensor::zeros([1, 3, 4, 32, 32], (Kind::Float, Device::Cpu))).unwrap_err().to_string();
        assert!(e.contains(&format!("[batch, 3, 4, {size}, {size}]")) && e.contains("32"), "{e}");
        let e = m.encode(&Tensor::zeros([1, 1, 4, size, size], (Kind::Float, Device::Cpu))).unwrap_err().to_string();
        assert!(e.contains("[1, 1, 4"), "{e}");
        let bad = Tensor::full([1, grid[0], grid[1], grid[2]], c.vqvae.codebook_size as i64, (Kind::Int64, Device::Cpu));
        assert!(m.decode(&bad).is_err());
    }
}

/// The small model, seeded.
fn small_model(seed: i64) -> (nn::VarStore, VqVae, Config) {
    tch::manual_seed(seed);
    let c = small_config();
    let vs = nn::VarStore::new(Device::Cpu);
    let m = VqVae::new(&vs.root(), &c);
    (vs, m, c)
}

fn train(vs: &nn::VarStore, m: &mut VqVae, clips: &Tensor, steps: usize) {
    let mut opt = nn::Adam::default().build(vs, 1e-3).unwrap();
    for _ in 0..steps {
        let out = m.forward(clips, true).unwrap();
        opt.backward_step(&out.loss);
    }
}

#[test]
fn straight_through_gradient_reaches_the_encoder() {
    let (vs, mut m, _) = small_model(1);
    let out = m.forward(&moving_squares(2, 16), true).unwrap();
    out.loss.backward();
    let vars = vs.variables();
    let g = vars["encoder.0.weight"].grad();
    assert!(g.defined(), "no gradient on the first encoder layer");
    let norm = g.norm().double_value(&[]);
    assert!(norm.is_finite() && norm > 0.0, "encoder gradient norm {norm}");
    assert!(!vars["codebook.embeddings"].requires_grad(), "the codebook is learned by EMA, not by gradients");
}

fn set(t: &Tensor, values: &[f32], shape: &[i64]) {
    tch::no_grad(|| t.shallow_clone().copy_(&Tensor::from_slice(values).view(shape)));
}

fn values(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()
}

#[test]
fn ema_update_and_dead_code_restart_match_hand_computation() {
    let vs = nn::VarStore::new(Device::Cpu);
    let mut cb = Codebook::new(&vs.root(), 2, 1, 0.5);
    set(&cb.embeddings, &[0.0, 10.0], &[2, 1]);
    set(&cb.ema_count, &[2.0, 1.5], &[2]);
    set(&cb.ema_sum, &[0.0, 15.0], &[2, 1]);
    let z = Tensor::from_slice(&[1.0f32, 3.0, 11.0]).view([3, 1]);
    assert_eq!(Vec::<i64>::try_from(cb.nearest(&z)).unwrap(), vec![0, 0, 1]);
    let pool = Tensor::from_slice(&[7.0f32, 8.0]).view([2, 1]);
    cb.ema_update(&z, &cb.nearest(&z), &pool);
    // counts 0.5·[2, 1.5] + 0.5·[2, 1] = [2, 1.25]; sums 0.5·[0, 15] + 0.5·[4, 11] = [2, 13]
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
    assert!(close(&values(&cb.ema_count), &[2.0, 1.25]), "{:?}", values(&cb.ema_count));
    assert!(close(&values(&cb.ema_sum), &[2.0, 13.0]));
    assert!(close(&values(&cb.embeddings), &[1.0, 10.4]), "{:?}", values(&cb.embeddings));

    // Code 1 gets nothing: its count decays to 0.625 < 1, so it restarts at an encoder output.
    let z = Tensor::from_slice(&[1.0f32, 2.0]).view([2, 1]);
    cb.ema_update(&z, &Tensor::from_slice(&[0i64, 0]), &pool);
    assert!(close(&values(&cb.ema_count), &[2.0, 0.625]));
    assert!(close(&values(&cb.embeddings), &[2.5 / 2.0, 8.0]), "{:?}", values(&cb.embeddings));
}

/// Data-parallel training (issue 19): two ranks holding z's rows 0..2 and
/// 2..3 take the EMA step that one process takes on all three (the numbers
/// of the hand computation above), and end with the same codebook.
#[test]
fn ema_update_over_ranks_is_the_update_of_the_whole_batch() {
    let codebooks: Vec<[Vec<f32>; 3]> = std::thread::scope(|s| {
        let handles: Vec<_> = vpdd_dist::threads::thread_ranks(2)
            .into_iter()
            .map(|rank| {
                s.spawn(move || {
                    let vs = nn::VarStore::new(Device::Cpu);
                    let mut cb = Codebook::new(&vs.root(), 2, 1, 0.5);
                    set(&cb.embeddings, &[0.0, 10.0], &[2, 1]);
                    set(&cb.ema_count, &[2.0, 1.5], &[2]);
                    set(&cb.ema_sum, &[0.0, 15.0], &[2, 1]);
                    let rows: &[f32] = if vpdd_dist::Collective::rank(&rank) == 0 { &[1.0, 3.0] } else { &[11.0] };
                    let z = Tensor::from_slice(rows).view([rows.len() as i64, 1]);
                    let pool = Tensor::from_slice(&[7.0f32, 8.0]).view([2, 1]);
                    cb.ema_update_in(&z, &cb.nearest(&z), &pool, &rank).unwrap();
                    [values(&cb.ema_count), values(&cb.ema_sum), values(&cb.embeddings)]
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
    for [count, sum, embeddings] in &codebooks {
        assert!(
            close(count, &[2.0, 1.25]) && close(sum, &[2.0, 13.0]) && close(embeddings, &[1.0, 10.4]),
            "{count:?} {sum:?} {embeddings:?}"
        );
    }
    assert_eq!(codebooks[0], codebooks[1], "both ranks hold the same codebook");
}

#[test]
fn overfits_a_handful_of_clips() {
    let (vs, mut m, _) = small_model(2);
    let clips = moving_squares(4, 16);
    let mse = |m: &mut VqVae| tch::no_grad(|| m.forward(&clips, false).unwrap().mse.double_value(&[]));
    let before = mse(&mut m);
    train(&vs, &mut m, &clips, 300);
    let after = mse(&mut m);
    assert!(after * 10.0 <= before, "reconstruction MSE {before:.5} → {after:.5}, less than 10× lower");
}

#[test]
fn checkpoint_round_trip_gives_identical_codes_and_truncation_is_an_error() {
    let (vs, mut m, c) = small_model(3);
    let clips = moving_squares(3, 16);
    train(&vs, &mut m, &clips, 3);
    let dir = std::env::temp_dir().join(format!("vpdd-vq-{}", std::process::id()));
    let path = dir.join("vqvae.safetensors");
    save_checkpoint(&vs, &path).unwrap();
    let mut vs2 = nn::VarStore::new(Device::Cpu);
    let m2 = VqVae::new(&vs2.root(), &c);
    load_checkpoint(&mut vs2, &path).unwrap();
    let a = tch::no_grad(|| m.encode(&clips)).unwrap();
    let b = tch::no_grad(|| m2.encode(&clips)).unwrap();
    assert!(a.equal(&b), "codes differ after a save/load round trip");
    let ra = tch::no_grad(|| m.decode(&a)).unwrap();
    let rb = tch::no_grad(|| m2.decode(&b)).unwrap();
    assert!(ra.equal(&rb));

    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 3]).unwrap();
    let e = load_checkpoint(&mut vs2, &path).unwrap_err().to_string();
    assert!(e.contains("vqvae.safetensors"), "{e}");
    let e = load_checkpoint(&mut vs2, &dir.join("missing.safetensors")).unwrap_err().to_string();
    assert!(e.contains("no such file"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}
