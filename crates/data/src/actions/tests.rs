use super::*;

/// A deterministic pseudo-random stream in [-1, 1].
fn noise(n: usize, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s as f64 / u32::MAX as f64 * 2.0 - 1.0) as f32
        })
        .collect()
}

fn demos() -> Vec<Vec<f32>> {
    (0..5u32)
        .map(|e| {
            let mut a = noise(4 * 50, e);
            // a gripper dim that sits at -1 or 1, as Meta-World's experts do
            for t in 0..50 {
                a[t * 4 + 3] = if (t + e as usize) % 3 == 0 { 1.0 } else { -1.0 };
                a[t * 4] *= 0.3;
            }
            a
        })
        .collect()
}

fn episodes(d: &[Vec<f32>]) -> Vec<EpisodeActions<'_>> {
    d.iter().map(|a| EpisodeActions { name: "demo", actions: a }).collect()
}

#[test]
fn round_trip_is_within_a_bin_for_both_binnings() {
    let d = demos();
    for binning in [Binning::Quantile, Binning::Uniform] {
        let tok = ActionTokenizer::fit(binning, 48, 4, &episodes(&d)).unwrap();
        assert_eq!(tok.vocab_size(), 48);
        for a in &d {
            for step in a.chunks(4) {
                let bins = tok.encode(step).unwrap();
                let back = tok.decode(&bins).unwrap();
                for dim in 0..4 {
                    // a bin decodes to the mean of its values, somewhere inside it
                    let width = tok.dims[dim].width(bins[dim]);
                    assert!(
                        (back[dim] - step[dim]).abs() <= width + 1e-6,
                        "{binning:?} dim {dim}: {} -> bin {} -> {}",
                        step[dim],
                        bins[dim],
                        back[dim]
                    );
                }
            }
        }
        // the gripper's two values come back exactly in both binnings: each
        // sits in a bin that holds only it, and a bin decodes to its mean
        // (a midpoint decoder fails this)
        for g in [-1.0f32, 1.0] {
            let back = tok.decode(&tok.encode(&[0.0, 0.0, 0.0, g]).unwrap()).unwrap()[3];
            assert_eq!(back, g, "{binning:?}: gripper {g}");
        }
    }
}

#[test]
fn quantile_bins_hold_equal_mass() {
    let a = noise(4800, 9);
    let tok = ActionTokenizer::fit(Binning::Quantile, 48, 1, &[EpisodeActions { name: "e", actions: &a }]).unwrap();
    let mut counts = vec![0usize; 48];
    for &x in &a {
        counts[tok.encode(&[x]).unwrap()[0] as usize] += 1;
    }
    for c in counts {
        assert!((90..=110).contains(&c), "bin holds {c} of 4800 values, expected ~100");
    }
}

#[test]
fn values_outside_the_fitted_range_clamp() {
    let d = demos();
    let tok = ActionTokenizer::fit(Binning::Uniform, 48, 4, &episodes(&d)).unwrap();
    let [lo, hi] = tok.bounds()[1];
    assert_eq!(tok.encode(&[0.0, hi + 5.0, 0.0, 0.0]).unwrap()[1], 47);
    assert_eq!(tok.encode(&[0.0, lo - 5.0, 0.0, 0.0]).unwrap()[1], 0);
}

#[test]
fn non_finite_action_names_episode_and_step() {
    let mut d = demos();
    d[2][4 * 7 + 1] = f32::NAN;
    let eps: Vec<EpisodeActions> =
        d.iter().enumerate().map(|(i, a)| EpisodeActions { name: ["a", "b", "c", "d", "e"][i], actions: a }).collect();
    let e = ActionTokenizer::fit(Binning::Quantile, 48, 4, &eps).unwrap_err().to_string();
    assert!(e.contains("episode c") && e.contains("step 7") && e.contains("dim 1"), "{e}");
    d[2][4 * 7 + 1] = f32::INFINITY;
    let tok = ActionTokenizer::fit(Binning::Quantile, 48, 4, &episodes(&demos())).unwrap();
    let e = tok.encode_episode(&EpisodeActions { name: "x", actions: &d[2] }).unwrap_err().to_string();
    assert!(e.contains("step 7") && e.contains("inf"), "{e}");
}

#[test]
fn rlbench_layout() {
    let tok = ActionTokenizer::rlbench([[-0.3, 0.7], [-0.5, 0.5], [0.6, 1.6]]);
    assert_eq!(tok.dims.len(), 7);
    assert_eq!(tok.vocab_size(), 360);
    let a = [0.2, 0.1, 1.0, 45.3, -179.5, 0.2, 1.0];
    let bins = tok.encode(&a).unwrap();
    assert_eq!(bins[3], 225); // 45.3° is in [45°, 46°)
    assert_eq!(bins[6], 1);
    let back = tok.decode(&bins).unwrap();
    assert!((back[3] - 45.5).abs() < 1e-4);
    assert_eq!(back[6], 1.0);
    for d in 0..3 {
        assert!((back[d] - a[d]).abs() <= 1.0 / 360.0 / 2.0 + 1e-6);
    }
}

#[test]
fn save_load_round_trip_and_bad_files() {
    let dir = std::env::temp_dir().join(format!("vpdd-tok-{}", std::process::id()));
    let mut tok = ActionTokenizer::fit(Binning::Quantile, 48, 4, &episodes(&demos())).unwrap();
    tok.fitted_on = "dataset-abc".into();
    let p = dir.join("action_tokenizer.json");
    tok.save(&p).unwrap();
    assert_eq!(ActionTokenizer::load(&p).unwrap(), tok);
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let e = ActionTokenizer::load(&p).unwrap_err().to_string();
    assert!(e.contains("action_tokenizer.json") && e.contains("not an action tokenizer"), "{e}");
    let e = ActionTokenizer::load(&dir.join("missing.json")).unwrap_err().to_string();
    assert!(e.contains("missing.json"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}

/// Actions shaped like Meta-World's experts: xyz saturate at ±1 a fifth of
/// the time (more at +1 than at -1), the gripper sits at -1 or +1, and zero
/// is frequent.
fn saturated_demos() -> Vec<f32> {
    let n = 4000;
    let u = noise(4 * n, 77);
    let mut a = Vec::with_capacity(4 * n);
    for t in 0..n {
        for dim in 0..3 {
            let r = u[4 * t + dim];
            a.push(match r {
                r if r > 0.7 => 1.0,
                r if r < -0.85 => -1.0,
                r if r.abs() < 0.08 => 0.0,
                r => r * 1.1,
            });
        }
        a.push(if u[4 * t + 3] > 0.2 { 1.0 } else { -1.0 });
    }
    a
}

/// Every demo action encodes and decodes back: values repeated in the data
/// (±1 on each axis, the gripper's two states, 0) exactly, every other value
/// within the width of its bin. A midpoint decode fails this at +1 (the
/// issue that brought it in: +1 on z came back as 0.69, a closed gripper as 0.5).
#[test]
fn demo_actions_round_trip_with_saturated_ends_exact() {
    let a = saturated_demos();
    let tok = ActionTokenizer::fit(Binning::Quantile, 48, 4, &[EpisodeActions { name: "demos", actions: &a }]).unwrap();
    let mut exact = 0;
    for step in a.chunks(4) {
        let bins = tok.encode(step).unwrap();
        let back = tok.decode(&bins).unwrap();
        for dim in 0..4 {
            let (x, y) = (step[dim], back[dim]);
            if x == 1.0 || x == -1.0 || x == 0.0 {
                assert_eq!(y, x, "dim {dim}: {x} must round-trip exactly (bin {})", bins[dim]);
                exact += 1;
            } else {
                let width = tok.dims[dim].width(bins[dim]);
                assert!(width > 0.0 && (y - x).abs() <= width, "dim {dim}: {x} -> bin {} -> {y}, width {width}", bins[dim]);
            }
        }
    }
    assert!(exact > 4000, "the data holds many repeated values: {exact}");
    // the extremes of every dim, on their own
    for dim in 0..4 {
        for x in [-1.0f32, 1.0] {
            let mut step = [0.5f32; 4];
            step[dim] = x;
            assert_eq!(tok.decode(&tok.encode(&step).unwrap()).unwrap()[dim], x, "dim {dim} at {x}");
        }
    }
    // and the means survive a save and load
    let dir = std::env::temp_dir().join(format!("vpdd-tok-means-{}", std::process::id()));
    let p = dir.join("actions.json");
    tok.save(&p).unwrap();
    assert_eq!(ActionTokenizer::load(&p).unwrap(), tok);
    std::fs::remove_dir_all(dir).unwrap();
}

/// A tokenizer saved before bins had means still loads, and decodes to midpoints.
#[test]
fn a_tokenizer_without_means_decodes_to_midpoints() {
    let json = r#"{"dims":[{"kind":"edges","edges":[-1.0,0.0,1.0]}],"fitted_on":""}"#;
    let tok: ActionTokenizer = serde_json::from_str(json).unwrap();
    assert_eq!(tok.decode(&[0]).unwrap(), vec![-0.5]);
    assert_eq!(tok.decode(&[1]).unwrap(), vec![0.5]);
}
