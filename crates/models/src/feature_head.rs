//! The feature baselines of the paper's comparison (R3M-Diffusion and
//! VC-1-Diffusion, and an ImageNet MobileNetV2 standing in for their encoders
//! where their weights cannot be had): p_θ2's action denoiser ([`crate::gpt2`]) whose z is not
//! p_θ1's hidden states but a frozen image encoder's features of the history
//! clip's frames, one z position a frame. Everything else of p_θ2 is the
//! config's (sizes, proprioception, the current frame's keypoints), so the
//! comparison is of the representation alone. z carries no history code and
//! no token-grid coordinates (those belong to the video tokens).

use crate::gpt2::ActionDenoiserConfig;
use crate::mobilenet::MobileNetV2;
use crate::r3m::R3m;
use crate::released::features_of_frames;
use crate::released::FrameFeatures;
use crate::vc1::Vc1;
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::{Device, Tensor};
use vpdd_config::Config;

/// The stage name in a trained head's `state.json`.
pub const STAGE: &str = "feature-diffusion";

/// Which released encoder gives the features.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderKind {
    /// R3M's ResNet (Nair et al. 2022): the R3M-Diffusion baseline.
    R3m,
    /// VC-1's ViT (Majumdar et al. 2023): the VC-1-Diffusion baseline.
    Vc1,
    /// An ImageNet-supervised MobileNetV2 ([`crate::mobilenet`]): the stand-in
    /// for R3M's and VC-1's encoders, named as such in reports.
    Mobilenet,
}

impl EncoderKind {
    /// The baseline's name in reports.
    pub fn baseline(self) -> &'static str {
        match self {
            EncoderKind::R3m => "r3m-diffusion",
            EncoderKind::Vc1 => "vc1-diffusion",
            EncoderKind::Mobilenet => "imagenet-mobilenet-diffusion",
        }
    }

    /// The encoder of the converted weights at `path`.
    pub fn load(self, path: &Path, device: Device) -> Result<Box<dyn FrameFeatures>> {
        Ok(match self {
            EncoderKind::R3m => Box::new(R3m::load(path, device)?),
            EncoderKind::Vc1 => Box::new(Vc1::load(path, device)?),
            EncoderKind::Mobilenet => Box::new(MobileNetV2::load(path, device)?),
        })
    }
}

/// p_θ2's config under `c` with z of one position per history frame.
pub fn feature_head_config(c: &Config) -> ActionDenoiserConfig {
    head_config_over(c, c.data.clip_frames as i64)
}

/// p_θ2's config under `c` with z of `positions` positions that have no
/// place in the token grid, so carry no history code, no grid coordinates
/// and no read-out of the history's codes.
pub fn head_config_over(c: &Config, positions: i64) -> ActionDenoiserConfig {
    let mut head = ActionDenoiserConfig::from(c);
    head.video_tokens = positions;
    head.model.history_input = false;
    head.model.token_coordinates = false;
    head.model.history_readout = 0;
    head
}

/// Frames encoded a batch at a time.
pub const FEATURE_BATCH: i64 = 16;

/// The features `[B, T, F]` of history clips given as raw frames (what a
/// policy sees): `T` frames of `size`² RGB each.
pub fn features_of_histories(encoder: &dyn FrameFeatures, histories: &[Vec<u8>], clip_frames: usize, size: usize) -> Result<Tensor> {
    let bytes = clip_frames * size * size * 3;
    if let Some(h) = histories.iter().find(|h| h.len() != bytes) {
        bail!("a history of {} bytes, not {clip_frames} frames of {size}×{size} RGB", h.len());
    }
    let all: Vec<u8> = histories.concat();
    let x = Tensor::from_slice(&all).view([(histories.len() * clip_frames) as i64, size as i64, size as i64, 3]);
    Ok(features_of_frames(encoder, &x, FEATURE_BATCH).view([histories.len() as i64, clip_frames as i64, -1]))
}
