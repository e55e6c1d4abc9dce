//! The networks, one file per model (candle-transformers' style).
//!
//! - [`vqvae`]: the VideoGPT-style video VQ-VAE that maps 4-frame clips to a
//!   grid of codebook indices and back;
//! - [`perceiver`]: p_θ1, the Perceiver video denoiser;
//! - [`gpt2`]: p_θ2, the GPT2 action denoiser fed p_θ1's hidden states;
//! - [`frame`]: the current frame as keypoints, an input of p_θ2 beyond the paper;
//! - [`i3d`]: the I3D video network and the Fréchet distance of its features (FVD);
//! - [`mtdt`]: Video-MTDT, the paper's Decision Transformer baseline;
//! - [`soda`]: the SODA baseline, a bottleneck diffusion encoder whose z feeds p_θ2;
//! - [`r3m`], [`vc1`]: the frozen R3M ResNet and VC-1 ViT of the feature
//!   baselines, read from their released weights ([`released`]), and the
//!   action head those baselines put on them ([`feature_head`]);
//! - [`checkpoint`]: weights on disk and the files of a trained stage, read
//!   by every user of a trained model (training writes them);
//! - [`layers`]: pieces several models share (attention, blocks, embeddings);
//! - [`precision`]: bf16 matrix products with f32 weights (mixed precision).

pub mod checkpoint;
pub mod feature_head;
pub mod frame;
pub mod gpt2;
pub mod i3d;
pub mod layers;
pub mod mobilenet;
pub mod mtdt;
pub mod perceiver;
pub mod precision;
pub mod r3m;
pub mod released;
pub mod soda;
pub mod vc1;
pub mod vqvae;

pub use gpt2::{ActionContext, ActionDenoiser};
pub use perceiver::{VideoContext, VideoDenoiser, VideoPrediction};
pub use vqvae::{VqVae, VqVaeError};

/// Small configs that tests of this and later crates share.
#[doc(hidden)]
pub mod testing {
    use vpdd_config::Config;

    /// The `tiny` preset shrunk to 16×16 clips and a 2×8×8 code grid of a
    /// 32-code VQ-VAE, on the CPU: trains in seconds.
    pub fn small_vqvae_config() -> Config {
        let mut c = Config::preset("tiny").expect("tiny preset");
        c.device = vpdd_config::Device::Cpu;
        c.data.frame_size = 16;
        // Off whatever `tiny` sets (its 4-px shifts are a quarter of these frames).
        c.data.shift_augment = None;
        c.vqvae.downsample = [2, 2, 2];
        c.vqvae.hidden = 32;
        c.vqvae.res_blocks = 1;
        c.vqvae.codebook_size = 32;
        c.vqvae.code_dim = 16;
        // Off whatever `tiny` sets: its first-frame fill is tested where a
        // test names it (fixtures cut their clips zero-filled), and its read-out
        // of 32 values per code vector is more than these 16.
        c.data.history_fill = vpdd_config::HistoryFill::Zeros;
        c.action_model.history_readout = 8;
        c
    }

    /// A VQ-VAE of random weights at `config`'s sizes, named by `hash` (the
    /// VQ-VAE that token datasets made "by" `hash` belong to).
    pub fn random_vqvae(config: &Config, hash: &str) -> crate::vqvae::TrainedVqVae {
        let vs = tch::nn::VarStore::new(crate::vqvae::device(config));
        let model = crate::VqVae::new(&vs.root(), config);
        crate::vqvae::TrainedVqVae {
            model,
            vs,
            meta: crate::vqvae::VqVaeCheckpoint {
                step: 0,
                data: config.data.clone(),
                vqvae: config.vqvae.clone(),
                inputs: serde_json::Value::Null,
            },
            config: config.clone(),
            hash: hash.into(),
            weights: "(random)".into(),
        }
    }

    /// I3D with random weights that keep its activations in a sane range
    /// (He-scaled convolutions, batch-norm statistics near 1), saved at `path`
    /// as `python/convert_i3d.py` saves the released ones.
    pub fn save_random_i3d(path: &std::path::Path, seed: i64) {
        tch::manual_seed(seed);
        let net = crate::i3d::I3d::new(Default::default(), tch::Device::Cpu);
        tch::no_grad(|| {
            for (name, mut t) in net.vs.variables() {
                let v = if name.ends_with("conv3d.weight") {
                    let fan_in = t.size()[1..].iter().product::<i64>() as f64;
                    t.randn_like() * (2.0 / fan_in).sqrt()
                } else if name.ends_with("running_var") || name.ends_with("bn.weight") {
                    t.rand_like() * 0.4 + 0.8
                } else {
                    t.randn_like() * 0.1
                };
                t.copy_(&v);
            }
        });
        crate::checkpoint::save(&net.vs, path).expect("random I3D weights written");
    }

    /// [`small_vqvae_config`] with small denoisers: a 2×8×8 grid of 32 codes,
    /// 2 action dims of 8 bins over a horizon of 2, 16 latents of width 32.
    pub fn small_diffusion_config() -> Config {
        let mut c = small_vqvae_config();
        c.actions.dims = 2;
        c.actions.bins = 8;
        c.actions.horizon = 2;
        c.video_model.latents = 16;
        c.video_model.width = 32;
        c.video_model.blocks = 1;
        c.video_model.heads = 2;
        c.action_model.layers = 2;
        c.action_model.width = 32;
        c.action_model.heads = 2;
        c.action_model.inner = 64;
        c.data.future_gap = 3;
        // Off whatever `tiny` sets: the tests that need proprioception, or p_θ2
        // reading z by cross-attention, turn them on.
        c.action_model.proprio = false;
        c.action_model.cross_attend_z = false;
        for t in [&mut c.pretrain, &mut c.finetune] {
            t.batch_size = 4;
            t.lr = 1e-3;
            t.steps = 6;
            t.checkpoint_every = 3;
        }
        c
    }
}
