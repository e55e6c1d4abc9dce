//! The networks, one file per model (candle-transformers' style).
//!
//! - [`vqvae`]: the VideoGPT-style video VQ-VAE that maps 4-frame clips to a
//!   grid of codebook indices and back;
//! - [`perceiver`]: p_θ1, the Perceiver video denoiser;
//! - [`gpt2`]: p_θ2, the GPT2 action denoiser fed p_θ1's hidden states;
//! - [`frame`]: the current frame as keypoints, an input of p_θ2 beyond the paper;
//! - [`checkpoint`]: weights on disk and the files of a trained stage, read
//!   by every user of a trained model (training writes them);
//! - [`layers`]: pieces several models share (attention, blocks, embeddings);
//! - [`precision`]: bf16 matrix products with f32 weights (mixed precision).

pub mod checkpoint;
pub mod frame;
pub mod gpt2;
pub mod layers;
pub mod perceiver;
pub mod precision;
pub mod vqvae;

pub use gpt2::ActionDenoiser;
pub use perceiver::{VideoDenoiser, VideoPrediction};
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
        c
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
        // Off whatever `tiny` sets: the tests that need proprioception turn it on.
        c.action_model.proprio = false;
        for t in [&mut c.pretrain, &mut c.finetune] {
            t.batch_size = 4;
            t.lr = 1e-3;
            t.steps = 6;
            t.checkpoint_every = 3;
        }
        c
    }
}
