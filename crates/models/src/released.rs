//! Frozen image encoders whose weights another project released (R3M, VC-1,
//! the stand-in MobileNetV2): their tensors read by name from the safetensors
//! file that `python/convert_encoders.py` writes, the image preparation R3M's
//! and VC-1's releases share, and the interface the feature baselines call.

use anyhow::{ensure, Context, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

/// A frozen encoder of single frames: `[n, 3, 224, 224]` as
/// [`FrameFeatures::prepare`] prepares them → `[n, dim]`.
pub trait FrameFeatures {
    /// u8 RGB frames `[n, h, w, 3]` as this encoder's release prepares its
    /// input; R3M's and VC-1's: [`imagenet_input`].
    fn prepare(&self, frames: &Tensor) -> Tensor {
        imagenet_input(frames)
    }
    fn features(&self, x: &Tensor) -> Tensor;
    fn dim(&self) -> i64;
    fn device(&self) -> Device;
}

/// The side both releases take: the shorter side resized to this, then the
/// centre [`INPUT_SIZE`] square.
pub const RESIZE: i64 = 256;
pub const INPUT_SIZE: i64 = 224;
const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// u8 RGB frames `[n, h, w, 3]` as R3M's and VC-1's released transforms
/// prepare them: scaled to [0, 1], the shorter side resized to [`RESIZE`]
/// (bilinear, antialiased, as torchvision's `Resize` on tensors), the centre
/// [`INPUT_SIZE`] crop (torchvision's rounding), ImageNet's mean and std.
/// `[n, 3, 224, 224]` in f32 on the frames' device.
pub fn imagenet_input(frames: &Tensor) -> Tensor {
    let (_, h, w, _) = frames.size4().expect("frames [n, h, w, 3]");
    let size = if h <= w {
        [RESIZE, (w as f64 * RESIZE as f64 / h as f64).round() as i64]
    } else {
        [(h as f64 * RESIZE as f64 / w as f64).round() as i64, RESIZE]
    };
    let x = frames.permute([0, 3, 1, 2]).to_kind(Kind::Float) / 255.0;
    let x = x.internal_upsample_bilinear2d_aa(size, false, None::<f64>, None::<f64>);
    let top = ((size[0] - INPUT_SIZE) as f64 / 2.0).round() as i64;
    let left = ((size[1] - INPUT_SIZE) as f64 / 2.0).round() as i64;
    imagenet_normalised(&x.narrow(2, top, INPUT_SIZE).narrow(3, left, INPUT_SIZE))
}

/// `[n, 3, h, w]` in [0, 1] normalised by ImageNet's mean and std.
pub fn imagenet_normalised(x: &Tensor) -> Tensor {
    let dev = x.device();
    let mean = Tensor::from_slice(&IMAGENET_MEAN).to_device(dev).view([1, 3, 1, 1]);
    let std = Tensor::from_slice(&IMAGENET_STD).to_device(dev).view([1, 3, 1, 1]);
    (x - mean) / std
}

/// The features `[n, dim]` of u8 frames `[n, h, w, 3]`, `batch` at a time,
/// without gradients.
pub fn features_of_frames(encoder: &dyn FrameFeatures, frames: &Tensor, batch: i64) -> Tensor {
    let n = frames.size()[0];
    let parts: Vec<Tensor> = (0..n)
        .step_by(batch.max(1) as usize)
        .map(|start| {
            let x = encoder.prepare(&frames.narrow(0, start, batch.max(1).min(n - start)).to_device(encoder.device()));
            tch::no_grad(|| encoder.features(&x))
        })
        .collect();
    if parts.is_empty() {
        Tensor::zeros([0, encoder.dim()], (Kind::Float, encoder.device()))
    } else {
        Tensor::cat(&parts, 0)
    }
}

/// The tensors of a converted release, taken by name as a network is built;
/// what is left over when it is built means the file is of another network.
pub struct ReleasedWeights {
    path: PathBuf,
    what: &'static str,
    tensors: HashMap<String, Tensor>,
}

impl ReleasedWeights {
    /// The file at `path`, which should hold `what` (named in every error,
    /// with the converter that makes such files).
    pub fn open(path: &Path, what: &'static str, device: Device) -> Result<Self> {
        let context = || format!("{}: {what} converted by python/convert_encoders.py", path.display());
        ensure!(path.is_file(), "{}: no such file ({what} converted by python/convert_encoders.py)", path.display());
        let tensors = Tensor::read_safetensors(path)
            .map_err(|e| anyhow::anyhow!("not a safetensors file ({})", e.to_string().lines().next().unwrap_or("")))
            .with_context(context)?;
        let tensors = tensors.into_iter().map(|(k, t)| (k, t.to_kind(Kind::Float).to_device(device))).collect();
        Ok(Self { path: path.to_path_buf(), what, tensors })
    }

    /// The error for a file that is not the network `what` names.
    pub(crate) fn refuse(&self, reason: String) -> anyhow::Error {
        anyhow::anyhow!("{}: not {} converted by python/convert_encoders.py ({reason})", self.path.display(), self.what)
    }

    /// The shape of `name`, if the file has it.
    pub fn shape(&self, name: &str) -> Option<Vec<i64>> {
        self.tensors.get(name).map(Tensor::size)
    }

    /// How many consecutive indices `i` have some tensor under `{prefix}{i}.`.
    pub fn count(&self, prefix: &str) -> usize {
        (0..).take_while(|i| self.tensors.keys().any(|k| k.starts_with(&format!("{prefix}{i}.")))).count()
    }

    /// Takes `name`, which must have `shape`.
    pub fn take(&mut self, name: &str, shape: &[i64]) -> Result<Tensor> {
        let Some(t) = self.tensors.remove(name) else { return Err(self.refuse(format!("it has no {name}"))) };
        if t.size() != shape {
            return Err(self.refuse(format!("{name} is {:?}, the network's is {shape:?}", t.size())));
        }
        Ok(t)
    }

    /// Ends the build: every tensor of the file must have been taken.
    pub fn finish(self) -> Result<()> {
        let mut left: Vec<&String> = self.tensors.keys().collect();
        if left.is_empty() {
            return Ok(());
        }
        left.sort();
        Err(self.refuse(format!("{} tensors the network does not have, e.g. {}", left.len(), left[0])))
    }
}

/// torchvision's batch norm epsilon, which R3M's ResNet and the MobileNetV2 keep.
const BN_EPS: f64 = 1e-5;

/// A bias-free k×k convolution (grouped for a depthwise one), padded by k/2,
/// and the batch norm after it on its running statistics: the unit both
/// released CNNs are built of.
pub(crate) struct ConvBn {
    weight: Tensor,
    /// weight, bias, running mean, running variance
    norm: [Tensor; 4],
    stride: i64,
    groups: i64,
}

impl ConvBn {
    /// `{conv}.weight` (`[cout, cin / groups, k, k]`) and the norm's four
    /// tensors under `{bn}.`.
    pub(crate) fn take(w: &mut ReleasedWeights, conv: &str, bn: &str, [cin, cout, k]: [i64; 3], stride: i64, groups: i64) -> Result<Self> {
        let weight = w.take(&format!("{conv}.weight"), &[cout, cin / groups, k, k])?;
        let mut part = |n: &str| w.take(&format!("{bn}.{n}"), &[cout]);
        let norm = [part("weight")?, part("bias")?, part("running_mean")?, part("running_var")?];
        Ok(Self { weight, norm, stride, groups })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Tensor {
        let [w, b, mean, var] = &self.norm;
        let padding = self.weight.size()[2] / 2;
        let y = crate::precision::in_product_precision(&[x, &self.weight], |t| {
            t[0].conv2d(&t[1], None::<&Tensor>, [self.stride; 2], [padding; 2], [1, 1], self.groups)
        });
        y.batch_norm(Some(w), Some(b), Some(mean), Some(var), false, 0.0, BN_EPS, false)
    }
}

/// `convs` applied in order with `between` after each but the last: a
/// residual branch, whose last norm the shortcut is added to (R3M's ResNet
/// blocks, the MobileNetV2's inverted residuals).
pub(crate) fn conv_branch(convs: &[ConvBn], x: &Tensor, between: impl Fn(Tensor) -> Tensor) -> Tensor {
    let (last, rest) = convs.split_last().expect("a branch of at least one convolution");
    last.forward(&rest.iter().fold(x.shallow_clone(), |y, c| between(c.forward(&y))))
}
