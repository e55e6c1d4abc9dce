//! `train_vqvae` on a small synthetic clip dataset: the loss falls, the
//! checkpoint is written, and a resumed run continues the step count.

use std::path::{Path, PathBuf};
use vpdd_config::Config;
use vpdd_data::{DatasetSpec, Episode, EpisodeWriter};
use vpdd_train::vqvae::{train_vqvae, VqVaeTrain};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vpdd-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Episodes of a square moving across a 16×16 frame.
fn square_dataset(dir: &Path, episodes: u32) {
    let spec = DatasetSpec {
        producer: "test".into(),
        frame_size: 16,
        camera: "none".into(),
        tasks: vec!["square".into()],
        action_dims: 1,
        settings: serde_json::json!({}),
    };
    let mut w = EpisodeWriter::create_or_resume(dir, spec).unwrap();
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
            actions: vec![0.0; steps],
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
