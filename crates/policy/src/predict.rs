//! `vpdd predict`: what p_θ1 imagines at one step of an episode, next to
//! what really came `future_gap` frames later.

use crate::{predict_future, Policy};
use anyhow::{ensure, Result};
use std::path::Path;
use vpdd_data::clips::{psnr, ssim};
use vpdd_data::tokens::clip_ending_at;
use vpdd_data::visual::{frames_to_images, grid, save_gif, upscale};
use vpdd_models::vqvae::{decode_codes, encode_clips};

/// The future clip (decoded frames) that `policy`'s p_θ1 predicts from the
/// history clip ending at frame `step` of `frames` (an episode's frames, back
/// to back), and the real clip `future_gap` frames later (clamped to the
/// episode's end).
pub fn predict_at_step(policy: &Policy, frames: &[u8], step: usize, instruction: &str) -> Result<(Vec<u8>, Vec<u8>, Vec<u8>)> {
    let c = &policy.config;
    let (fb, f) = (c.data.frame_bytes(), c.data.clip_frames as usize);
    let n = frames.len() / fb;
    ensure!(step < n, "step {step} is past the episode's {n} frames");
    let history = clip_ending_at(frames, fb, step, f, c.data.history_fill);
    let real = clip_ending_at(frames, fb, (step + c.data.future_gap as usize).min(n - 1), f, c.data.history_fill);
    let dev = policy.vqvae.vs.device();
    let codes = encode_clips(&policy.vqvae, &history)?;
    let codes = tch::Tensor::from_slice(&codes.iter().map(|&c| c as i64).collect::<Vec<_>>()).unsqueeze(0).to_device(dev);
    let language = policy.instructions.batch(&[instruction], dev)?;
    let future = tch::no_grad(|| predict_future(&policy.video, c, &codes, &language, policy.steps));
    let future: Vec<u16> = Vec::<i64>::try_from(future.flatten(0, -1).to_device(tch::Device::Cpu))?.into_iter().map(|c| c as u16).collect();
    Ok((history, decode_codes(&policy.vqvae, &future)?, real))
}

/// How close a predicted clip is to the real future, beside the trivial
/// prediction that copies the history clip.
#[derive(Debug, Clone, Copy)]
pub struct PredictionScores {
    pub psnr_predicted: f64,
    pub psnr_copy_history: f64,
    pub ssim_predicted: f64,
    pub ssim_copy_history: f64,
}

/// [`predict_at_step`] as a GIF at `path` ([`write_prediction_gif`]);
/// returns the prediction's scores.
pub fn save_prediction_gif(policy: &Policy, frames: &[u8], step: usize, instruction: &str, path: &Path) -> Result<PredictionScores> {
    let (history, predicted, real) = predict_at_step(policy, frames, step, instruction)?;
    let (size, views) = (policy.config.data.frame_size, policy.config.data.views());
    write_prediction_gif(&history, &predicted, &real, size, views, path)?;
    let s = size as usize;
    Ok(PredictionScores {
        psnr_predicted: psnr(&predicted, &real),
        psnr_copy_history: psnr(&history, &real),
        ssim_predicted: ssim(&predicted, &real, s),
        ssim_copy_history: ssim(&history, &real, s),
    })
}

/// A GIF at `path` of three clips of one length: the history's frames twice
/// side by side, then the predicted | real future frames, 3× upscaled.
pub fn write_prediction_gif(history: &[u8], predicted: &[u8], real: &[u8], size: u32, views: u32, path: &Path) -> Result<()> {
    let images_of = |frames: &[u8]| frames_to_images(frames, size, views);
    let (h, p, r) = (images_of(history), images_of(predicted), images_of(real));
    let mut images: Vec<_> = h.iter().map(|x| upscale(&grid(&[x.clone(), x.clone()], 2), 3)).collect();
    images.extend(p.iter().zip(&r).map(|(p, r)| upscale(&grid(&[p.clone(), r.clone()], 2), 3)));
    Ok(save_gif(&images, 4, path)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_history_and_real_clips_come_from_their_steps_and_the_prediction_has_a_clip_of_frames() {
        let mut c = vpdd_models::testing::small_diffusion_config();
        c.eval.sample_steps = 2;
        let policy = Policy::random(&c, &["reach the goal"]).unwrap();
        let (fb, f, gap) = (c.data.frame_bytes(), c.data.clip_frames as usize, c.data.future_gap as usize);
        // Frame t is filled with the value t, so a clip says which frames it holds.
        let n = gap + 6;
        let frames: Vec<u8> = (0..n).flat_map(|t| std::iter::repeat_n(t as u8, fb)).collect();
        let step = 4;
        let (history, predicted, real) = predict_at_step(&policy, &frames, step, "reach the goal").unwrap();
        assert_eq!(history, clip_ending_at(&frames, fb, step, f, c.data.history_fill));
        assert_eq!(history[history.len() - 1], step as u8, "the history ends at the step");
        assert_eq!(real[real.len() - 1], (step + gap) as u8, "the real future ends future_gap frames later");
        assert_eq!(predicted.len(), f * fb, "one decoded clip");
        // Near the end the real future is clamped to the last frame.
        let (_, _, last) = predict_at_step(&policy, &frames, n - 2, "reach the goal").unwrap();
        assert_eq!(last[last.len() - 1], (n - 1) as u8);
        let e = predict_at_step(&policy, &frames, n, "reach the goal").unwrap_err().to_string();
        assert!(e.contains("past the episode"), "{e}");
    }
}
