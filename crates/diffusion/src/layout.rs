//! Which positions of a sequence hold which modality.

use crate::{Diffusion, LOG_ZERO};
use tch::{Device, Kind, Tensor};

/// A sequence is `video` video-token positions followed by `action` action
/// positions (the future clip row-major in (t, h, w), then H steps × D dims,
/// step-major).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SeqLayout {
    pub video: usize,
    pub action: usize,
}

impl SeqLayout {
    pub fn new(video: usize, action: usize) -> Self {
        Self { video, action }
    }

    pub fn len(&self) -> usize {
        self.video + self.action
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether the `i`-th position of a batch of sequences, flattened
    /// row-major (`[B, L]` → `[B·L]`), holds a video token.
    pub fn is_video(&self, i: usize) -> bool {
        i % self.len() < self.video
    }

    /// `[L]` bool: true on the positions of the chosen modalities; the loss
    /// mask of a stage that trains only some of them.
    pub fn positions(&self, video: bool, action: bool, device: Device) -> Tensor {
        let v = Tensor::full([self.video as i64], video as i64, (Kind::Bool, device));
        let a = Tensor::full([self.action as i64], action as i64, (Kind::Bool, device));
        Tensor::cat(&[v, a], 0)
    }
}

impl Diffusion {
    /// `[L, N]`: 0 on the classes a position may take (its own modality and
    /// [MASK]), LOG_ZERO elsewhere. Added to log-probabilities, it restricts
    /// them to what the position can hold.
    pub fn allowed_classes(&self, layout: &SeqLayout, kind: Kind, device: Device) -> Tensor {
        let (j, ja, n) = (self.vocab.video as i64, self.vocab.action as i64, self.vocab.size() as i64);
        let open = |lo: i64, len: i64| {
            let row = Tensor::full([n], LOG_ZERO, (kind, device));
            let _ = row.narrow(0, lo, len).fill_(0.0);
            let _ = row.narrow(0, n - 1, 1).fill_(0.0);
            row
        };
        let video = open(0, j).unsqueeze(0).expand([layout.video as i64, n], false);
        let action = open(j, ja).unsqueeze(0).expand([layout.action as i64, n], false);
        Tensor::cat(&[video, action], 0)
    }

    /// log x̃0 `[B, L, N]` from per-modality logits: `video` `[B, L_v, J]` and
    /// `action` `[B, L_a, J*]`, each normalised over its own modality only, so
    /// no mass ever falls on another modality or on [MASK]. A modality given as
    /// `None` is absent: its positions are certainly [MASK].
    pub fn log_x0_from_logits(&self, layout: &SeqLayout, video: Option<&Tensor>, action: Option<&Tensor>) -> Tensor {
        let (j, ja, n) = (self.vocab.video as i64, self.vocab.action as i64, self.vocab.size() as i64);
        let any = video.or(action).expect("at least one modality's logits");
        let (b, kind, device) = (any.size()[0], any.kind(), any.device());
        let pad = |t: &Tensor, before: i64, after: i64| {
            let l = t.size()[1];
            let lo = Tensor::full([b, l, before], LOG_ZERO, (kind, device));
            let hi = Tensor::full([b, l, after], LOG_ZERO, (kind, device));
            Tensor::cat(&[lo, t.log_softmax(-1, kind), hi], -1)
        };
        let absent = |len: usize| self.log_onehot(&Tensor::full([b, len as i64], self.vocab.mask() as i64, (Kind::Int64, device)), kind);
        let v = match video {
            Some(t) => {
                assert_eq!(t.size(), [b, layout.video as i64, j], "video logits shape");
                pad(t, 0, n - j)
            }
            None => absent(layout.video),
        };
        let a = match action {
            Some(t) => {
                assert_eq!(t.size(), [b, layout.action as i64, ja], "action logits shape");
                pad(t, j, 1)
            }
            None => absent(layout.action),
        };
        Tensor::cat(&[v, a], 1)
    }
}
