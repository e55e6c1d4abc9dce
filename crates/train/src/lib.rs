//! The training loops, one per stage: each streams its data, logs JSONL
//! metrics, writes atomic checkpoints and resumes from the last one.

pub mod adam;
pub mod batches;
pub mod commit;
pub mod curves;
pub mod decode;
pub mod encode;
pub mod features;
pub mod finetune;
pub mod fused;
pub mod mtdt;
pub mod pretrain;
pub mod stage;
pub mod vqvae;
