//! The networks, one file per model (candle-transformers' style).
//!
//! - [`vqvae`]: the VideoGPT-style video VQ-VAE that maps 4-frame clips to a
//!   grid of codebook indices and back;
//! - [`layers`]: pieces several models share (multi-head and axial attention).

pub mod layers;
pub mod vqvae;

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
        c.vqvae.downsample = [2, 2, 2];
        c.vqvae.hidden = 32;
        c.vqvae.res_blocks = 1;
        c.vqvae.codebook_size = 32;
        c.vqvae.code_dim = 16;
        c
    }
}
