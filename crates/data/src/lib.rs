//! Data on disk and the discretisation of actions.
//!
//! - [`atomic`]: files are written to a temporary name and renamed, so an
//!   interrupted writer never leaves a file that looks complete;
//! - [`actions`]: the per-dimension action tokenizer (quantile or uniform
//!   bins, or the RLBench layout);
//! - [`episodes`]: frames + actions; [`tokens`]: the same as VQ-VAE codes and action bins;
//! - [`synthetic`]: token datasets of random codes at any size, for measuring scale.

pub mod actions;
pub mod atomic;
pub mod clips;
pub mod damage;
pub mod episodes;
pub mod ingest;
pub mod locate;
pub mod synthetic;
pub mod tokens;
pub mod visual;

pub use actions::{ActionError, ActionTokenizer, DimBins, EpisodeActions};
pub use episodes::{DatasetError, DatasetSpec, Episode, EpisodeDataset, EpisodeRecord, EpisodeWriter, Meta, TaskStats};
