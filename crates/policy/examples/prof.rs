use std::time::Instant;
use tch::{Device, Kind, Tensor};
fn t(name: &str, n: usize, mut f: impl FnMut()) {
    f();
    let s = Instant::now();
    for _ in 0..n {
        f();
    }
    eprintln!("{name}: {:.1} ms", s.elapsed().as_secs_f64() * 1e3 / n as f64);
}
fn main() {
    tch::set_num_threads(1);
    let c = vpdd_config::Config::load(&std::env::args().nth(1).unwrap_or("tiny".into())).unwrap();
    let p = vpdd_policy::Policy::random(&c, &["x"]).unwrap();
    let _g = tch::no_grad_guard();
    for b in [1i64, 16] {
        let l = c.tokens_per_clip() as i64;
        let hist = Tensor::randint(512, [b, l], (Kind::Int64, Device::Cpu));
        let k = Tensor::full([b], 50, (Kind::Int64, Device::Cpu));
        let lang = Tensor::randn([b, 8], (Kind::Float, Device::Cpu));
        t(&format!("p1 fwd b{b}"), 5, || {
            let _ = p.video.forward(&hist, &hist, &k, &lang).logits.sum(Kind::Float).double_value(&[]);
        });
        let z = p.video.forward(&hist, &hist, &k, &lang).hidden;
        let xa = Tensor::full([b, 16], 560, (Kind::Int64, Device::Cpu));
        t(&format!("p2 fwd b{b}"), 5, || {
            let _ = p.action.forward(&z, &xa, &k, &lang).sum(Kind::Float).double_value(&[]);
        });
        let clip = (4 * 64 * 64 * 3) as usize;
        let h: Vec<u8> = vec![100; clip * b as usize];
        t(&format!("vq encode b{b}"), 5, || {
            let _ = vpdd_train::encode::encode_clips(&p.vqvae, &h).unwrap();
        });
    }
    let d = vpdd_diffusion::Diffusion::from_config(c.vocab(), &c.diffusion);
    let layout = vpdd_diffusion::SeqLayout::new(256, 16);
    let x = Tensor::full([1, 272], 560, (Kind::Int64, Device::Cpu));
    let vl = Tensor::randn([1, 256, 512], (Kind::Float, Device::Cpu));
    let al = Tensor::randn([1, 16, 48], (Kind::Float, Device::Cpu));
    t("log_x0_from_logits", 5, || {
        let _ = d.log_x0_from_logits(&layout, Some(&vl), Some(&al)).sum(Kind::Float).double_value(&[]);
    });
    let lx = d.log_x0_from_logits(&layout, Some(&vl), Some(&al));
    t("truncate", 5, || {
        let _ = vpdd_diffusion::truncate_top_r(&lx, 0.88).sum(Kind::Float).double_value(&[]);
    });
    t("posterior", 5, || {
        let _ = d.q_posterior(&lx, &x, &[100], &[90]).sum(Kind::Float).double_value(&[]);
    });
    t("allowed", 5, || {
        let _ = d.allowed_classes(&layout, Kind::Float, Device::Cpu).sum(Kind::Float).double_value(&[]);
    });
    let hist = vec![vec![100u8; 4 * 64 * 64 * 3]];
    t("act 10 steps b1", 3, || {
        let _ = p.act(&hist, &["x"]).unwrap();
    });
}
