//! R3M's visual encoder (Nair et al. 2022, facebookresearch/r3m), frozen, for
//! the R3M-Diffusion baseline: a torchvision ResNet (18, 34 or 50 — the
//! paper's baseline is 50) whose classifier is the identity, so a frame's
//! feature is its last stage average-pooled (2048 values for ResNet-50).
//! R3M feeds it `[0, 255]` frames scaled by 1/255 and normalised by
//! ImageNet's statistics ([`crate::released::imagenet_input`]). Batch norm
//! runs on its running statistics (inference). Weights: the released
//! `model.pt` converted by `python/convert_encoders.py r3m`.

use crate::released::{conv_branch, ConvBn, FrameFeatures, ReleasedWeights};
use anyhow::{bail, Result};
use std::path::Path;
use tch::{Device, Tensor};

/// Stage widths of torchvision's ResNets.
const WIDTHS: [i64; 4] = [64, 128, 256, 512];

/// torchvision's BasicBlock (two 3×3) or Bottleneck (1×1, 3×3 at the
/// stride, 1×1 to four times the width), with its projection shortcut.
struct Block {
    convs: Vec<ConvBn>,
    shortcut: Option<ConvBn>,
}

impl Block {
    fn forward(&self, x: &Tensor) -> Tensor {
        let y = conv_branch(&self.convs, x, |y| y.relu());
        (y + self.shortcut.as_ref().map_or_else(|| x.shallow_clone(), |s| s.forward(x))).relu()
    }
}

/// The ResNet of a released R3M checkpoint.
pub struct R3m {
    stem: ConvBn,
    stages: Vec<Vec<Block>>,
    dim: i64,
    /// 18, 34 or 50.
    pub depth: usize,
    device: Device,
}

/// Blocks per stage of each depth, and whether its blocks are bottlenecks.
const DEPTHS: [(usize, [usize; 4], bool); 3] = [(18, [2, 2, 2, 2], false), (34, [3, 4, 6, 3], false), (50, [3, 4, 6, 3], true)];

impl R3m {
    /// The converted weights at `path`; the depth is read from the file.
    pub fn load(path: &Path, device: Device) -> Result<Self> {
        let mut w = ReleasedWeights::open(path, "R3M's ResNet", device)?;
        let counts = [1, 2, 3, 4].map(|s| w.count(&format!("convnet.layer{s}.")));
        let bottleneck = w.shape("convnet.layer1.0.conv3.weight").is_some();
        let Some(&(depth, _, _)) = DEPTHS.iter().find(|(_, c, b)| *c == counts && *b == bottleneck) else {
            bail!("{}: not R3M's ResNet-18/34/50 converted by python/convert_encoders.py ({counts:?} blocks per stage)", path.display());
        };
        let stem = ConvBn::take(&mut w, "convnet.conv1", "convnet.bn1", [3, 64, 7], 2, 1)?;
        let expansion = if bottleneck { 4 } else { 1 };
        let mut cin = 64;
        let mut stages = Vec::new();
        for (s, (&width, &count)) in WIDTHS.iter().zip(&counts).enumerate() {
            let mut blocks = Vec::new();
            for i in 0..count {
                let stride = if i == 0 && s > 0 { 2 } else { 1 };
                let p = format!("convnet.layer{}.{i}", s + 1);
                let shapes: Vec<([i64; 3], i64)> = if bottleneck {
                    vec![([cin, width, 1], 1), ([width, width, 3], stride), ([width, 4 * width, 1], 1)]
                } else {
                    vec![([cin, width, 3], stride), ([width, width, 3], 1)]
                };
                let convs = shapes
                    .into_iter()
                    .enumerate()
                    .map(|(j, (shape, st))| ConvBn::take(&mut w, &format!("{p}.conv{}", j + 1), &format!("{p}.bn{}", j + 1), shape, st, 1))
                    .collect::<Result<Vec<_>>>()?;
                let cout = width * expansion;
                let shortcut = if stride != 1 || cin != cout {
                    Some(ConvBn::take(&mut w, &format!("{p}.downsample.0"), &format!("{p}.downsample.1"), [cin, cout, 1], stride, 1)?)
                } else {
                    None
                };
                blocks.push(Block { convs, shortcut });
                cin = cout;
            }
            stages.push(blocks);
        }
        w.finish()?;
        Ok(Self { stem, stages, dim: cin, depth, device })
    }
}

impl FrameFeatures for R3m {
    fn features(&self, x: &Tensor) -> Tensor {
        let mut h = self.stem.forward(x).relu().max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        for block in self.stages.iter().flatten() {
            h = block.forward(&h);
        }
        h.mean_dim([2i64, 3].as_slice(), false, tch::Kind::Float)
    }

    fn dim(&self) -> i64 {
        self.dim
    }

    fn device(&self) -> Device {
        self.device
    }
}
