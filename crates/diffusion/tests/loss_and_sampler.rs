//! The VLB terms, importance sampling of k and the reverse sampler.

use tch::{Device, Kind, Tensor};
use vpdd_diffusion::{step_schedule, Diffusion, Schedule, SeqLayout, TimestepSampler, Truncation, Vocab};

fn diffusion(j: usize, ja: usize, k: usize) -> Diffusion {
    Diffusion::new(Vocab::new(j, ja), Schedule::linear(k, [0.99999, 0.000009], [0.000009, 0.99999]))
}

/// Random tokens, video positions from the codebook, action positions from the bins.
fn random_x0(d: &Diffusion, layout: &SeqLayout, batch: i64) -> Tensor {
    let v = Tensor::randint(d.vocab.video as i64, [batch, layout.video as i64], (Kind::Int64, Device::Cpu));
    let a = Tensor::randint(d.vocab.action as i64, [batch, layout.action as i64], (Kind::Int64, Device::Cpu)) + d.vocab.video as i64;
    Tensor::cat(&[v, a], 1)
}

fn random_logits(d: &Diffusion, layout: &SeqLayout, batch: i64) -> (Tensor, Tensor) {
    (
        Tensor::randn([batch, layout.video as i64, d.vocab.video as i64], (Kind::Double, Device::Cpu)),
        Tensor::randn([batch, layout.action as i64, d.vocab.action as i64], (Kind::Double, Device::Cpu)),
    )
}

#[test]
fn kl_terms_are_non_negative_and_vanish_for_the_true_x0() {
    tch::manual_seed(0);
    let d = diffusion(7, 4, 20);
    let layout = SeqLayout::new(6, 4);
    let b = 8;
    let x0 = random_x0(&d, &layout, b);
    let mask = layout.positions(true, true, Device::Cpu);
    for k in 1..=20 {
        let ks = vec![k; b as usize];
        let x_k = d.q_sample(&x0, &ks);
        let (v, a) = random_logits(&d, &layout, b);
        let model = d.log_x0_from_logits(&layout, Some(&v), Some(&a));
        let loss = d.vlb_loss(&model, &x0, &x_k, &ks, &mask);
        let min = loss.min().double_value(&[]);
        assert!(min >= -1e-9, "k={k}: negative VLB term {min}");
        let truth = d.log_onehot(&x0, Kind::Double);
        let zero = d.vlb_loss(&truth, &x0, &x_k, &ks, &mask).abs().max().double_value(&[]);
        assert!(zero < 1e-8, "k={k}: term for the true x0 is {zero}");
    }
}

#[test]
fn masked_positions_do_not_count_and_gradients_stay_finite() {
    tch::manual_seed(1);
    let d = diffusion(9, 5, 10);
    let layout = SeqLayout::new(5, 3);
    let b = 4;
    // Pre-training: actions absent, i.e. [MASK] at every step.
    let x0 = random_x0(&d, &layout, b);
    let x0 = x0.narrow(1, 0, 5);
    let absent = Tensor::full([b, 3], d.vocab.mask() as i64, (Kind::Int64, Device::Cpu));
    let x0 = Tensor::cat(&[x0, absent], 1);
    let mask = layout.positions(true, false, Device::Cpu);
    let ks = vec![1, 2, 5, 10];
    let x_k = d.q_sample(&x0, &ks);
    let v = Tensor::randn([b, 5, 9], (Kind::Double, Device::Cpu)).set_requires_grad(true);
    let model = d.log_x0_from_logits(&layout, Some(&v), None);
    let loss = d.vlb_loss(&model, &x0, &x_k, &ks, &mask);
    assert!(bool::try_from(loss.isfinite().all()).unwrap());
    loss.sum(Kind::Double).backward();
    let g = v.grad();
    assert!(bool::try_from(g.isfinite().all()).unwrap(), "non-finite gradient");
    assert!(g.abs().sum(Kind::Double).double_value(&[]) > 0.0, "no gradient reached the logits");

    // Changing the model only on a position outside the mask changes nothing.
    let video_only = SeqLayout::new(5, 3);
    let a1 = Tensor::randn([b, 3, 5], (Kind::Double, Device::Cpu));
    let a2 = Tensor::randn([b, 3, 5], (Kind::Double, Device::Cpu));
    let v = v.detach();
    let l1 = d.vlb_loss(&d.log_x0_from_logits(&video_only, Some(&v), Some(&a1)), &x0, &x_k, &ks, &mask);
    let l2 = d.vlb_loss(&d.log_x0_from_logits(&video_only, Some(&v), Some(&a2)), &x0, &x_k, &ks, &mask);
    assert!(l1.allclose(&l2, 0.0, 0.0, false));
}

#[test]
fn x0_cross_entropy_is_the_masked_mean_nll_times_the_adaptive_weight() {
    tch::manual_seed(2);
    let (kk, b) = (10usize, 3i64);
    let d = diffusion(7, 4, kk);
    let layout = SeqLayout::new(4, 3);
    let x0 = random_x0(&d, &layout, b);
    let (v, a) = random_logits(&d, &layout, b);
    let model = d.log_x0_from_logits(&layout, Some(&v), Some(&a));
    let ks = vec![1, 4, 10];
    // A ragged mask: row 0 all positions, row 1 the actions, row 2 one position.
    let mut m = vec![vec![true; 7], vec![false; 7], vec![false; 7]];
    m[1][4..].iter_mut().for_each(|x| *x = true);
    m[2][2] = true;
    let mask = Tensor::from_slice(&m.concat()).view([b, 7]);
    let got: Vec<f64> = d.x0_cross_entropy(&model, &x0, &ks, &mask).try_into().unwrap();
    let x0v: Vec<i64> = x0.view([-1]).try_into().unwrap();
    for (row, &k) in ks.iter().enumerate() {
        let (mut sum, mut n) = (0.0, 0.0);
        for pos in 0..7 {
            if m[row][pos] {
                let class = x0v[row * 7 + pos];
                // -log softmax of the class within its own modality.
                let (logits, c) =
                    if pos < 4 { (v.get(row as i64).get(pos as i64), class) } else { (a.get(row as i64).get(pos as i64 - 4), class - 7) };
                let lse = logits.exp().sum(Kind::Double).log().double_value(&[]);
                sum += lse - logits.double_value(&[c]);
                n += 1.0;
            }
        }
        let want = sum / n * (2.0 - (k - 1) as f64 / kk as f64);
        assert!((got[row] - want).abs() < 1e-9, "row {row}, k = {k}: {} against {want}", got[row]);
    }
    // The terms together: the VLB unchanged beside it.
    let x_k = d.q_sample(&x0, &ks);
    let terms = d.loss_terms(&model, &x0, &x_k, &ks, &mask);
    assert!(terms.vlb.allclose(&d.vlb_loss(&model, &x0, &x_k, &ks, &mask), 0.0, 0.0, false));
}

#[test]
fn the_plain_importance_weighting_records_nothing() {
    let mut s = TimestepSampler::new(4, 0);
    let before = s.clone();
    let terms = Tensor::from_slice(&[1.0f64, 2.0]);
    let pk = [0.5, 0.125];
    // 1 / (K q(k)) = 0.5 and 2: (0.5 * 1 + 2 * 2) / 2.
    assert!((s.weighted(&terms, &pk).double_value(&[]) - 2.25).abs() < 1e-12);
    assert_eq!(s, before);
    assert!((s.weighted_loss(&terms, &[1, 3], &pk).double_value(&[]) - 2.25).abs() < 1e-12);
    assert_eq!((s.counts[0], s.counts[2]), (1, 1), "the VLB's own weighting records its terms");
}

#[test]
fn sampler_with_an_oracle_reproduces_x0_at_any_number_of_steps() {
    let d = diffusion(11, 6, 100);
    let layout = SeqLayout::new(12, 8);
    for (seed, steps) in [(0, 1), (1, 2), (2, 3), (3, 7), (4, 10), (5, 33), (6, 100)] {
        tch::manual_seed(seed);
        let x0 = random_x0(&d, &layout, 3);
        let oracle = |x_k: &Tensor, _k: &[usize]| {
            assert_eq!(x_k.size(), x0.size());
            d.log_onehot(&x0, Kind::Float)
        };
        let got = d.sample(&layout, 3, steps, 0.88, Device::Cpu, oracle);
        assert!(got.equal(&x0), "steps={steps}: sampler did not reproduce x0");
    }
}

#[test]
fn sampled_tokens_stay_in_their_modality() {
    tch::manual_seed(3);
    let d = diffusion(13, 5, 50);
    let layout = SeqLayout::new(10, 6);
    let (v, a) = random_logits(&d, &layout, 4);
    let model = |_: &Tensor, _: &[usize]| d.log_x0_from_logits(&layout, Some(&v), Some(&a)).to_kind(Kind::Float);
    let x = d.sample(&layout, 4, 10, 0.88, Device::Cpu, model);
    let video = x.narrow(1, 0, 10);
    let action = x.narrow(1, 10, 6);
    assert!(bool::try_from(video.lt(13).all()).unwrap());
    assert!(bool::try_from(action.ge(13).logical_and(&action.lt(18)).all()).unwrap());
}

/// Each modality keeps its own top mass: x̃0 puts 0.6 on its modality's
/// first class and 0.4 on the second at every position, so r = 0.5 keeps
/// the first class alone and r = 1 draws the second about 0.4 of the time.
#[test]
fn each_modality_samples_at_its_own_truncation() {
    tch::manual_seed(5);
    let d = diffusion(11, 6, 100);
    let layout = SeqLayout::new(12, 8);
    let b = 100;
    let two_classes = |positions: usize, classes: usize| {
        let mut logits = vec![-50.0f64; positions * classes];
        for row in logits.chunks_mut(classes) {
            (row[0], row[1]) = (0.6f64.ln(), 0.4f64.ln());
        }
        Tensor::from_slice(&logits).view([1, positions as i64, classes as i64]).repeat([b, 1, 1])
    };
    let log_x0 = d.log_x0_from_logits(&layout, Some(&two_classes(12, 11)), Some(&two_classes(8, 6)));
    // The share of each modality's positions that hold its second class.
    let second_shares = |r: Truncation| {
        let x = d.sample(&layout, b as usize, 10, r, Device::Cpu, |_, _| log_x0.shallow_clone());
        let share = |t: Tensor| f64::try_from(t.to_kind(Kind::Double).mean(Kind::Double)).unwrap();
        (share(x.narrow(1, 0, 12).eq(1)), share(x.narrow(1, 12, 8).eq(11 + 1)))
    };
    let (video, action) = second_shares(Truncation { video: 0.5, action: 1.0 });
    assert!(video < 0.02 && (0.33..0.47).contains(&action), "video at 0.5, actions at 1: {video}, {action}");
    let (video, action) = second_shares(Truncation { video: 1.0, action: 0.5 });
    assert!((0.33..0.47).contains(&video) && action < 0.02, "video at 1, actions at 0.5: {video}, {action}");
    let (video, action) = second_shares(0.5.into());
    assert!(video < 0.02 && action < 0.02, "both at 0.5: {video}, {action}");
}

#[test]
fn step_schedules_start_at_k_and_end_at_zero() {
    assert_eq!(step_schedule(100, 100), (0..=100).rev().collect::<Vec<_>>());
    assert_eq!(step_schedule(100, 1), vec![100, 0]);
    assert_eq!(step_schedule(100, 4), vec![100, 75, 50, 25, 0]);
    let s = step_schedule(100, 7);
    assert_eq!(s.len(), 8);
    assert!(s.windows(2).all(|w| w[0] > w[1]));
}

#[test]
fn truncation_keeps_the_top_r_mass() {
    let p = Tensor::from_slice(&[0.5f64, 0.3, 0.15, 0.05]).log().view([1, 1, 4]);
    let t = vpdd_diffusion::truncate_top_r(&p, 0.88).exp();
    let t: Vec<f64> = t.view([-1]).try_into().unwrap();
    // 0.5 + 0.3 < 0.88, so the third class is needed; the fourth is not.
    let z = 0.95;
    assert!((t[0] - 0.5 / z).abs() < 1e-12 && (t[1] - 0.3 / z).abs() < 1e-12 && (t[2] - 0.15 / z).abs() < 1e-12);
    assert_eq!(t[3], 0.0);
}

#[test]
fn truncation_keeps_the_same_set_as_sorting_by_probability() {
    tch::manual_seed(3);
    let logits = Tensor::randn([2, 25, 40], (tch::Kind::Double, tch::Device::Cpu)) * 3.0;
    let log_p = logits.log_softmax(-1, tch::Kind::Double);
    let kept: Vec<f64> = vpdd_diffusion::truncate_top_r(&log_p, 0.88).exp().view([-1]).try_into().unwrap();
    let p: Vec<f64> = log_p.exp().view([-1]).try_into().unwrap();
    for (row, (p, kept)) in p.chunks(40).zip(kept.chunks(40)).enumerate() {
        let mut order: Vec<usize> = (0..40).collect();
        order.sort_by(|&a, &b| p[b].total_cmp(&p[a]));
        let (mut before, mut want) = (0.0, vec![false; 40]);
        for &i in &order {
            if before < 0.88 {
                want[i] = true;
            }
            before += p[i];
        }
        let mass: f64 = (0..40).filter(|&i| want[i]).map(|i| p[i]).sum();
        for i in 0..40 {
            assert_eq!(kept[i] > 0.0, want[i], "row {row} class {i}");
            if want[i] {
                assert!((kept[i] - p[i] / mass).abs() < 1e-9, "row {row}: renormalised");
            }
        }
    }
}

#[test]
fn importance_sampling_is_uniform_until_warm_then_follows_sqrt_mean_square() {
    tch::manual_seed(0);
    let mut s = TimestepSampler::new(4, 10);
    assert_eq!(s.probabilities(), vec![0.25; 4]);
    for _ in 0..9 {
        s.update(&[1, 2, 3, 4], &[1.0, 2.0, 4.0, 8.0]);
    }
    assert!(!s.is_warm());
    assert_eq!(s.probabilities(), vec![0.25; 4]);
    s.update(&[1, 2, 3, 4], &[1.0, 2.0, 4.0, 8.0]);
    assert!(s.is_warm());
    let p = s.probabilities();
    // sqrt(E[L²]) = |L| for constant losses; k=1 takes k=2's weight.
    let w = [2.0 + 1e-4, 2.0 + 1e-4, 4.0 + 1e-4, 8.0 + 1e-4];
    let z: f64 = w.iter().sum();
    for i in 0..4 {
        assert!((p[i] - w[i] / z).abs() < 1e-6, "{p:?}");
    }
    let (k, pk) = s.sample(20000);
    let frac4 = k.iter().filter(|&&k| k == 4).count() as f64 / 20000.0;
    assert!((frac4 - p[3]).abs() < 0.02, "k=4 drawn {frac4}, expected {}", p[3]);
    let weights = s.weights(&pk);
    for (w, p) in weights.iter().zip(&pk) {
        assert!((w * 4.0 * p - 1.0).abs() < 1e-12);
    }
}

#[test]
fn q_sample_follows_the_closed_form_marginals() {
    tch::manual_seed(5);
    let d = diffusion(4, 3, 10);
    let n = 40000;
    // one video token (1), one action token (J+2), one absent token ([MASK])
    let x0 = Tensor::from_slice(&[1i64, 6, 7]).view([1, 3]).expand([n, 3], false).contiguous();
    for k in [1usize, 4, 10] {
        let ks = vec![k; n as usize];
        let x_k = d.q_sample(&x0, &ks);
        let want = d.q_xk_given_x0(&d.log_onehot(&x0.narrow(0, 0, 1), Kind::Double), &[k]).exp().squeeze_dim(0);
        for pos in 0..3 {
            let got = x_k.select(1, pos).bincount::<Tensor>(None, 8).to_kind(Kind::Double) / n as f64;
            let diff = (got - want.get(pos)).abs().max().double_value(&[]);
            assert!(diff < 0.01, "k={k} position {pos}: empirical frequencies off by {diff}");
        }
    }
}

/// KL(q(x_{k-1} | x_k, x0) ‖ p) computed densely from the posterior, the
/// reference for the loss's sparse KL.
fn dense_kl(d: &Diffusion, x0: &Tensor, x_k: &Tensor, k: &[usize], log_p: &Tensor) -> Tensor {
    let s: Vec<usize> = k.iter().map(|k| k - 1).collect();
    let log_q = d.q_posterior(&d.log_onehot(x0, Kind::Double), x_k, k, &s);
    (log_q.exp() * (&log_q - log_p)).sum_dim_intlist(-1, false, Kind::Double)
}

#[test]
fn sparse_kl_equals_the_dense_kl() {
    for (a, g) in [([0.99999, 0.000009], [0.000009, 0.99999]), ([0.9, 0.01], [0.02, 0.6])] {
        let d = Diffusion::new(Vocab::new(7, 4), Schedule::linear(12, a, g));
        let layout = SeqLayout::new(9, 5);
        for k in 2..=12 {
            tch::manual_seed(k as i64);
            let b = 6;
            let x0 = random_x0(&d, &layout, b);
            let _ = x0.narrow(1, 12, 2).fill_(d.vocab.mask() as i64); // absent actions
            let ks = vec![k; b as usize];
            let x_k = d.q_sample(&x0, &ks);
            // make sure x_k = x0, x_k = another token and x_k = [MASK] all occur
            let _ = x_k.narrow(1, 0, 1).copy_(&x0.narrow(1, 0, 1));
            let _ = x_k.narrow(1, 1, 1).fill_(d.vocab.mask() as i64);
            let _ = x_k.narrow(1, 2, 1).copy_(&((x0.narrow(1, 2, 1) + 1).remainder(7)));
            let (v, a) = random_logits(&d, &layout, b);
            let log_p = d.q_posterior(&d.log_x0_from_logits(&layout, Some(&v), Some(&a)), &x_k, &ks, &vec![k - 1; b as usize]);
            let got = d.kl_true_posterior(&x0, &x_k, &ks, &vec![k - 1; b as usize], &log_p);
            let want = dense_kl(&d, &x0, &x_k, &ks, &log_p);
            let err = (&got - &want).abs().max().double_value(&[]);
            assert!(err < 1e-9, "k={k}: sparse KL differs from the dense one by {err}");
        }
    }
}
