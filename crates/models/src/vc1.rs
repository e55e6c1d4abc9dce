//! VC-1's visual encoder (Majumdar et al. 2023, facebookresearch/eai-vc),
//! frozen, for the VC-1-Diffusion baseline: an MAE-trained ViT in timm's
//! layout — 16×16 patches, a CLS token, learned positions, pre-norm blocks
//! (LayerNorm eps 1e-6, 64-wide heads, exact GELU) — whose feature is the
//! final-normed CLS token (1024 values for ViT-L, 768 for ViT-B). VC-1's
//! forward adds the positions to the patches and the CLS token separately
//! and has no dropout at inference. Its frames are prepared as R3M's
//! ([`crate::released::imagenet_input`]): eai-vc's own `vit_transforms`
//! could not be read here, so that preparation is assumed, not checked.
//! Weights: the released `vc1_vitl.pth`
//! (or `vc1_vitb.pth`) converted by `python/convert_encoders.py vc1`; the
//! width, depth and patch size are read from the file.

use crate::layers::attend;
use crate::precision::linear;
use crate::released::{FrameFeatures, ReleasedWeights, INPUT_SIZE};
use anyhow::{bail, Result};
use std::path::Path;
use tch::{Device, Tensor};

const LN_EPS: f64 = 1e-6;
/// timm's ViTs have heads of this width (ViT-B 12 × 64, ViT-L 16 × 64).
const HEAD_WIDTH: i64 = 64;

struct Dense {
    weight: Tensor,
    bias: Tensor,
}

impl Dense {
    fn take(w: &mut ReleasedWeights, name: &str, input: i64, output: i64) -> Result<Self> {
        Ok(Self { weight: w.take(&format!("{name}.weight"), &[output, input])?, bias: w.take(&format!("{name}.bias"), &[output])? })
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        linear(x, &self.weight, Some(&self.bias))
    }
}

struct Norm {
    weight: Tensor,
    bias: Tensor,
}

impl Norm {
    fn take(w: &mut ReleasedWeights, name: &str, width: i64) -> Result<Self> {
        Ok(Self { weight: w.take(&format!("{name}.weight"), &[width])?, bias: w.take(&format!("{name}.bias"), &[width])? })
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let width = self.weight.size()[0];
        x.layer_norm([width], Some(&self.weight), Some(&self.bias), LN_EPS, false)
    }
}

struct Block {
    norm1: Norm,
    qkv: Dense,
    proj: Dense,
    norm2: Norm,
    fc1: Dense,
    fc2: Dense,
}

impl Block {
    fn forward(&self, x: &Tensor) -> Tensor {
        let (b, n, d) = x.size3().expect("[b, n, d]");
        let heads = d / HEAD_WIDTH;
        let qkv = self.qkv.forward(&self.norm1.forward(x)).view([b, n, 3, heads, HEAD_WIDTH]).permute([2, 0, 3, 1, 4]);
        let x = x + self.proj.forward(&attend(&qkv.get(0), &qkv.get(1), &qkv.get(2), false));
        let h = self.fc1.forward(&self.norm2.forward(&x)).gelu("none");
        &x + self.fc2.forward(&h)
    }
}

/// The ViT of a released VC-1 checkpoint.
pub struct Vc1 {
    patch: (Tensor, Tensor),
    patch_size: i64,
    cls_token: Tensor,
    positions: Tensor,
    blocks: Vec<Block>,
    norm: Norm,
    width: i64,
    device: Device,
}

impl Vc1 {
    /// The converted weights at `path`.
    pub fn load(path: &Path, device: Device) -> Result<Self> {
        let mut w = ReleasedWeights::open(path, "VC-1's ViT", device)?;
        let Some(&[width, 3, patch_size, _]) = w.shape("patch_embed.proj.weight").as_deref() else {
            bail!("{}: not VC-1's ViT converted by python/convert_encoders.py (no 3-channel patch_embed.proj.weight)", path.display());
        };
        if width % HEAD_WIDTH != 0 || INPUT_SIZE % patch_size != 0 {
            bail!("{}: a ViT of width {width} and {patch_size}-px patches is not VC-1's (64-wide heads, 224-px input)", path.display());
        }
        let tokens = 1 + (INPUT_SIZE / patch_size).pow(2);
        let patch = (w.take("patch_embed.proj.weight", &[width, 3, patch_size, patch_size])?, w.take("patch_embed.proj.bias", &[width])?);
        let cls_token = w.take("cls_token", &[1, 1, width])?;
        let positions = w.take("pos_embed", &[1, tokens, width])?;
        let blocks = (0..w.count("blocks."))
            .map(|i| {
                let p = format!("blocks.{i}");
                Ok(Block {
                    norm1: Norm::take(&mut w, &format!("{p}.norm1"), width)?,
                    qkv: Dense::take(&mut w, &format!("{p}.attn.qkv"), width, 3 * width)?,
                    proj: Dense::take(&mut w, &format!("{p}.attn.proj"), width, width)?,
                    norm2: Norm::take(&mut w, &format!("{p}.norm2"), width)?,
                    fc1: Dense::take(&mut w, &format!("{p}.mlp.fc1"), width, 4 * width)?,
                    fc2: Dense::take(&mut w, &format!("{p}.mlp.fc2"), 4 * width, width)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let norm = Norm::take(&mut w, "norm", width)?;
        w.finish()?;
        Ok(Self { patch, patch_size, cls_token, positions, blocks, norm, width, device })
    }

    /// Its blocks (24 for ViT-L).
    pub fn depth(&self) -> usize {
        self.blocks.len()
    }
}

impl FrameFeatures for Vc1 {
    fn features(&self, x: &Tensor) -> Tensor {
        let b = x.size()[0];
        let p = self.patch_size;
        let patches = crate::precision::in_product_precision(&[x, &self.patch.0, &self.patch.1], |t| {
            t[0].conv2d(&t[1], Some(&t[2]), [p, p], [0, 0], [1, 1], 1)
        });
        let patches = patches.flatten(2, -1).transpose(1, 2) + self.positions.narrow(1, 1, self.positions.size()[1] - 1);
        let cls = (&self.cls_token + self.positions.narrow(1, 0, 1)).expand([b, 1, self.width], false);
        let mut h = Tensor::cat(&[cls, patches], 1);
        for block in &self.blocks {
            h = block.forward(&h);
        }
        self.norm.forward(&h).select(1, 0)
    }

    fn dim(&self) -> i64 {
        self.width
    }

    fn device(&self) -> Device {
        self.device
    }
}
