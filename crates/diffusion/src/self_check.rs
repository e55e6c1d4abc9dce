//! A check of the diffusion core at a config's real sizes, run before a
//! pipeline spends hours on it: a sampler driven by an oracle must give the
//! data back exactly, and the VLB of the true x0 must be 0.

use crate::{Diffusion, SeqLayout, Vocab};
use tch::{Device, Kind, Tensor};
use vpdd_config::Config;

/// `batch` random sequences of `layout`: video codes then action bins (unified ids).
pub fn random_tokens(vocab: &Vocab, layout: &SeqLayout, batch: i64) -> Tensor {
    let video = Tensor::randint(vocab.video as i64, [batch, layout.video as i64], (Kind::Int64, Device::Cpu));
    let action = Tensor::randint(vocab.action as i64, [batch, layout.action as i64], (Kind::Int64, Device::Cpu)) + vocab.video as i64;
    Tensor::cat(&[video, action], 1)
}

/// What a passed check covered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SelfCheck {
    pub positions: usize,
    pub classes: usize,
    pub steps: usize,
}

/// Runs the check on `config`'s sequence layout, vocabulary, schedule and
/// sampler; the error says which half failed.
pub fn self_check(config: &Config) -> Result<SelfCheck, String> {
    let vocab = config.vocab();
    let d = Diffusion::from_config(vocab, &config.diffusion);
    let layout = SeqLayout::new(config.tokens_per_clip() as usize, config.action_tokens() as usize);
    tch::manual_seed(config.seed as i64);
    let x0 = random_tokens(&vocab, &layout, 2);
    let steps = config.diffusion.sample_steps as usize;
    let got = d.sample(&layout, 2, steps, crate::Truncation::of(&config.diffusion), Device::Cpu, |_, _| d.log_onehot(&x0, Kind::Float));
    if !got.equal(&x0) {
        return Err("diffusion self-check failed: the oracle sampler did not reproduce its data".into());
    }
    let k: Vec<usize> = vec![1, d.timesteps()];
    let x_k = d.q_sample(&x0, &k);
    let vlb = d.vlb_loss(&d.log_onehot(&x0, Kind::Float), &x0, &x_k, &k, &layout.positions(true, true, Device::Cpu));
    if vlb.abs().max().double_value(&[]) >= 1e-4 {
        return Err("diffusion self-check failed: VLB of the true x0 is not 0".into());
    }
    Ok(SelfCheck { positions: layout.len(), classes: vocab.size(), steps })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passes_on_the_presets_and_covers_their_whole_sequence() {
        for preset in ["micro", "tiny"] {
            let c = Config::preset(preset).unwrap();
            let got = self_check(&c).unwrap();
            assert_eq!(got.positions, (c.tokens_per_clip() + c.action_tokens()) as usize, "{preset}");
            assert_eq!(got.classes, c.vocab().size(), "{preset}");
        }
    }
}
