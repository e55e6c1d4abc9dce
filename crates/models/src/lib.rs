//! The networks, one file per model (candle-transformers' style).
//!
//! - [`vqvae`]: the VideoGPT-style video VQ-VAE that maps 4-frame clips to a
//!   grid of codebook indices and back;
//! - [`layers`]: pieces several models share (multi-head and axial attention).

pub mod layers;
pub mod vqvae;

pub use vqvae::{VqVae, VqVaeError};
