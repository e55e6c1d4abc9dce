//! The training loops, one per stage: each streams its data, logs JSONL
//! metrics, writes atomic checkpoints and resumes from the last one.

pub mod adam;
pub mod batches;
pub mod commit;
pub mod curves;
pub mod encode;
pub mod finetune;
pub mod pretrain;
pub mod stage;
pub mod vqvae;

/// Clips `frames × size × size × 3` u8, several back to back, as the
/// VQ-VAE's input `[B, 3, T, H, W]` in [-0.5, 0.5].
pub fn clips_to_tensor(bytes: &[u8], batch: i64, frames: i64, size: i64) -> tch::Tensor {
    tch::Tensor::from_slice(bytes).view([batch, frames, size, size, 3]).permute([0, 4, 1, 2, 3]).to_kind(tch::Kind::Float) / 255.0 - 0.5
}

/// The inverse of [`clips_to_tensor`]: `[B, 3, T, H, W]` in [-0.5, 0.5] to
/// `B × T × H × W × 3` u8 (clamped, rounded).
pub fn tensor_to_clips(x: &tch::Tensor) -> Vec<u8> {
    let u8s = ((x + 0.5) * 255.0).round().clamp(0.0, 255.0).to_kind(tch::Kind::Uint8).permute([0, 2, 3, 4, 1]).contiguous();
    Vec::<u8>::try_from(u8s.to_device(tch::Device::Cpu).flatten(0, -1)).expect("u8 tensor")
}
