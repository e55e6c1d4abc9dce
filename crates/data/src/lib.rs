//! Data on disk and the discretisation of actions.
//!
//! - [`atomic`]: files are written to a temporary name and renamed, so an
//!   interrupted writer never leaves a file that looks complete;
//! - [`actions`]: the per-dimension action tokenizer (quantile or uniform
//!   bins, or the RLBench layout).

pub mod actions;
pub mod atomic;
pub mod clips;
pub mod episodes;
pub mod visual;

pub use actions::{ActionError, ActionTokenizer, DimBins, EpisodeActions};
pub use episodes::{DatasetError, DatasetSpec, Episode, EpisodeDataset, EpisodeRecord, EpisodeWriter, Meta, TaskStats};
