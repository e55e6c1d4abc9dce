//! The video VQ-VAE (VideoGPT, as the paper uses it): strided 3D convolutions
//! down to a (t, h, w) grid, residual blocks with axial attention, a codebook
//! learned by EMA with dead-code restart, and the mirror-image decoder with
//! transposed 3D convolutions.
//!
//! Clips are `[B, 3, T, H, W]` floats in [-0.5, 0.5]; codes are `[B, t, h, w]`
//! indices into the J × d codebook.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tch::nn::{self, ModuleT};
use tch::{Device, Kind, Tensor};
use thiserror::Error;
use vpdd_config::{Config, DataConfig, VqVaeConfig};

mod codebook;
use codebook::{random_rows, random_rows_with};
pub use codebook::{Codebook, PoolDraws};
use vpdd_dist::{gather_rows, Collective, Single};

#[derive(Debug, Error)]
pub enum VqVaeError {
    #[error("clip batch has shape {got:?}, the VQ-VAE takes [batch, 3, {frames}, {size}, {size}]")]
    Shape { got: Vec<i64>, frames: i64, size: i64 },
    #[error("codes have shape {got:?}, the VQ-VAE decodes [batch, {t}, {h}, {w}] in 0..{codes}")]
    Codes { got: Vec<i64>, t: i64, h: i64, w: i64, codes: i64 },
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::CheckpointError),
    #[error("data-parallel ranks: {0:#}")]
    Ranks(anyhow::Error),
}

/// VideoGPT scales the reconstruction MSE by the data variance of its clips.
const DATA_VARIANCE: f64 = 0.06;

/// A 3D convolution (or its transpose) with its own stride per axis.
#[derive(Debug)]
struct Conv3d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: [i64; 3],
    padding: [i64; 3],
    transposed: bool,
}

impl Conv3d {
    fn new(vs: nn::Path, cin: i64, cout: i64, kernel: [i64; 3], stride: [i64; 3], padding: [i64; 3], bias: bool, transposed: bool) -> Self {
        let [kt, kh, kw] = kernel;
        let shape = if transposed { [cin, cout, kt, kh, kw] } else { [cout, cin, kt, kh, kw] };
        let weight = vs.var("weight", &shape, nn::init::DEFAULT_KAIMING_UNIFORM);
        let bias = bias.then(|| vs.var("bias", &[cout], nn::Init::Const(0.0)));
        Self { weight, bias, stride, padding, transposed }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let mut operands = vec![x, &self.weight];
        operands.extend(self.bias.as_ref());
        crate::precision::in_product_precision(&operands, |t| {
            let bias = t.get(2);
            if self.transposed {
                t[0].conv_transpose3d(&t[1], bias, self.stride, self.padding, [0, 0, 0], 1, [1, 1, 1])
            } else {
                t[0].conv3d(&t[1], bias, self.stride, self.padding, [1, 1, 1], 1)
            }
        })
    }
}

/// BN → ReLU → conv 3³ (h → h/2) → BN → ReLU → conv 1³ (h/2 → h) → BN → ReLU → axial attention, plus the input.
#[derive(Debug)]
struct ResBlock {
    bn1: nn::BatchNorm,
    conv1: Conv3d,
    bn2: nn::BatchNorm,
    conv2: Conv3d,
    bn3: nn::BatchNorm,
    attn: crate::layers::AxialAttention,
}

impl ResBlock {
    fn new(vs: nn::Path, h: i64) -> Self {
        Self {
            bn1: nn::batch_norm3d(&vs / "bn1", h, Default::default()),
            conv1: Conv3d::new(&vs / "conv1", h, h / 2, [3, 3, 3], [1, 1, 1], [1, 1, 1], false, false),
            bn2: nn::batch_norm3d(&vs / "bn2", h / 2, Default::default()),
            conv2: Conv3d::new(&vs / "conv2", h / 2, h, [1, 1, 1], [1, 1, 1], [0, 0, 0], false, false),
            bn3: nn::batch_norm3d(&vs / "bn3", h, Default::default()),
            attn: crate::layers::AxialAttention::new(&vs / "attn", h, 2),
        }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let y = self.conv1.forward(&self.bn1.forward_t(x, train).relu());
        let y = self.conv2.forward(&self.bn2.forward_t(&y, train).relu());
        let y = self.attn.forward(&self.bn3.forward_t(&y, train).relu());
        x + y
    }
}

#[derive(Debug)]
struct ResStack {
    blocks: Vec<ResBlock>,
    bn: nn::BatchNorm,
}

impl ResStack {
    fn new(vs: nn::Path, h: i64, n: i64) -> Self {
        Self { blocks: (0..n).map(|i| ResBlock::new(&vs / i, h)).collect(), bn: nn::batch_norm3d(&vs / "bn", h, Default::default()) }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let y = self.blocks.iter().fold(x.shallow_clone(), |y, b| b.forward(&y, train));
        self.bn.forward_t(&y, train).relu()
    }
}

/// What one forward pass gives.
pub struct VqOutput {
    pub reconstruction: Tensor,
    pub codes: Tensor,
    /// Reconstruction MSE / data variance + commitment × ‖z - sg(e)‖².
    pub loss: Tensor,
    pub mse: Tensor,
    /// exp(entropy) of this batch's code usage.
    pub perplexity: f64,
    /// Fraction of the codebook used by this batch.
    pub used: f64,
}

/// What the VQ-VAE is built from: `[vqvae]` and the clips it reads, taken
/// from a [`Config`] in one place (`From<&Config>`).
#[derive(Debug, Clone, PartialEq)]
pub struct VqVaeModelConfig {
    pub vqvae: VqVaeConfig,
    pub clip_frames: i64,
    pub frame_size: i64,
    /// (t, h, w) of the codes of one view of a clip (the VQ-VAE sees each
    /// view of a multi-view clip on its own).
    pub grid: [i64; 3],
}

impl From<&Config> for VqVaeModelConfig {
    fn from(c: &Config) -> Self {
        Self {
            vqvae: c.vqvae.clone(),
            clip_frames: c.data.clip_frames as i64,
            frame_size: c.data.frame_size as i64,
            grid: {
                let [t, h, w] = c.token_grid().map(|x| x as i64);
                [t, h / c.data.views() as i64, w]
            },
        }
    }
}

#[derive(Debug)]
pub struct VqVae {
    encoder: Vec<Conv3d>,
    enc_last: Conv3d,
    enc_res: ResStack,
    pre_vq: Conv3d,
    pub codebook: Codebook,
    post_vq: Conv3d,
    dec_res: ResStack,
    decoder: Vec<Conv3d>,
    frames: i64,
    size: i64,
    grid: [i64; 3],
    commitment: f64,
}

impl VqVae {
    /// The model of `config` (a [`Config`] converts).
    pub fn new(vs: &nn::Path, config: impl Into<VqVaeModelConfig>) -> Self {
        let config = config.into();
        let v = &config.vqvae;
        let (h, d, j) = (v.hidden as i64, v.code_dim as i64, v.codebook_size as i64);
        let halvings: Vec<u32> = v.downsample.iter().map(|f| f.trailing_zeros()).collect();
        let layers = *halvings.iter().max().unwrap_or(&0) as usize;
        // Layer i halves an axis while that axis still has halvings left.
        let stride = |i: usize| -> [i64; 3] { std::array::from_fn(|a| if (i as u32) < halvings[a] { 2 } else { 1 }) };
        let kernel = |s: [i64; 3]| -> [i64; 3] { s.map(|s| if s == 2 { 4 } else { 3 }) };
        let enc = vs / "encoder";
        let dec = vs / "decoder";
        let encoder = (0..layers)
            .map(|i| Conv3d::new(&enc / i, if i == 0 { 3 } else { h }, h, kernel(stride(i)), stride(i), [1, 1, 1], true, false))
            .collect();
        let decoder = (0..layers)
            .map(|i| {
                let s = stride(layers - 1 - i);
                Conv3d::new(&dec / i, h, if i + 1 == layers { 3 } else { h }, kernel(s), s, [1, 1, 1], true, true)
            })
            .collect();
        let grid = config.grid;
        Self {
            encoder,
            enc_last: Conv3d::new(&enc / "last", h, h, [3, 3, 3], [1, 1, 1], [1, 1, 1], true, false),
            enc_res: ResStack::new(&enc / "res", h, v.res_blocks as i64),
            pre_vq: Conv3d::new(vs / "pre_vq", h, d, [1, 1, 1], [1, 1, 1], [0, 0, 0], true, false),
            codebook: Codebook::new(&(vs / "codebook"), j, d, v.ema_decay),
            post_vq: Conv3d::new(vs / "post_vq", d, h, [1, 1, 1], [1, 1, 1], [0, 0, 0], true, false),
            dec_res: ResStack::new(&dec / "res", h, v.res_blocks as i64),
            decoder,
            frames: config.clip_frames,
            size: config.frame_size,
            grid,
            commitment: v.commitment,
        }
    }

    /// (t, h, w) of the code grid.
    pub fn grid(&self) -> [i64; 3] {
        self.grid
    }

    fn check_clips(&self, x: &Tensor) -> Result<(), VqVaeError> {
        let s = x.size();
        if s.len() != 5 || s[1] != 3 || s[2] != self.frames || s[3] != self.size || s[4] != self.size {
            return Err(VqVaeError::Shape { got: s, frames: self.frames, size: self.size });
        }
        Ok(())
    }

    /// Encoder output before quantisation, `[B, d, t, h, w]`.
    pub fn encode_continuous(&self, x: &Tensor, train: bool) -> Result<Tensor, VqVaeError> {
        self.check_clips(x)?;
        let n = self.encoder.len();
        let mut y = x.shallow_clone();
        for (i, c) in self.encoder.iter().enumerate() {
            y = c.forward(&y);
            if i + 1 < n {
                y = y.relu();
            }
        }
        let y = self.enc_res.forward(&self.enc_last.forward(&y), train);
        Ok(self.pre_vq.forward(&y))
    }

    /// Codes `[B, t, h, w]` of clips `[B, 3, T, H, W]` (no codebook update).
    pub fn encode(&self, x: &Tensor) -> Result<Tensor, VqVaeError> {
        let z = self.encode_continuous(x, false)?;
        let (b, d, t, h, w) = z.size5().expect("5-d");
        let flat = z.permute([0, 2, 3, 4, 1]).reshape([-1, d]);
        Ok(self.codebook.nearest(&flat).view([b, t, h, w]))
    }

    fn decode_embeddings(&self, e: &Tensor, train: bool) -> Tensor {
        let mut y = self.dec_res.forward(&self.post_vq.forward(e), train);
        let n = self.decoder.len();
        for (i, c) in self.decoder.iter().enumerate() {
            y = c.forward(&y);
            if i + 1 < n {
                y = y.relu();
            }
        }
        y
    }

    /// Clips `[B, 3, T, H, W]` from codes `[B, t, h, w]`.
    pub fn decode(&self, codes: &Tensor) -> Result<Tensor, VqVaeError> {
        let s = codes.size();
        let [t, h, w] = self.grid;
        let j = self.codebook.size();
        let in_range = s.len() == 4
            && s[1..] == [t, h, w]
            && codes.numel() > 0
            && codes.min().int64_value(&[]) >= 0
            && codes.max().int64_value(&[]) < j;
        if !in_range {
            return Err(VqVaeError::Codes { got: s, t, h, w, codes: j });
        }
        let e = self.codebook.embeddings.index_select(0, &codes.flatten(0, -1)).view([s[0], t, h, w, -1]).permute([0, 4, 1, 2, 3]);
        Ok(self.decode_embeddings(&e, false))
    }

    /// A training (or evaluation) pass: quantise with the straight-through
    /// estimator, update the codebook by EMA when `train`.
    pub fn forward(&mut self, x: &Tensor, train: bool) -> Result<VqOutput, VqVaeError> {
        self.forward_in(x, train, &Single, None)
    }

    /// [`Self::forward`] on one rank of the data-parallel world `c`, whose
    /// `x` is its rows of the global batch: the codebook learns from the
    /// whole batch as one process's would (its EMA counts and sums summed
    /// over the ranks; its initialisation and restart pool drawn by `draws`
    /// from every rank's encoder outputs, the same on every rank). Batch
    /// norm normalises by the rank's own rows, as PyTorch DDP does without
    /// SyncBatchNorm. `draws` are [`PoolDraws`] of the global batch's
    /// encoder outputs, needed when `train` with several ranks; without
    /// them the pool is drawn here.
    pub fn forward_in(&mut self, x: &Tensor, train: bool, c: &dyn Collective, draws: Option<&PoolDraws>) -> Result<VqOutput, VqVaeError> {
        let z = self.encode_continuous(x, train)?;
        let (b, d, t, h, w) = z.size5().expect("5-d");
        let flat = z.permute([0, 2, 3, 4, 1]).reshape([-1, d]);
        let j = self.codebook.size();
        // One draw of encoder outputs per step serves both the first-batch
        // initialisation and the dead-code restarts.
        let pool = match (train, draws) {
            (false, _) => None,
            (true, Some(draws)) => Some(random_rows_with(&gather_rows(c, &flat.detach()).map_err(VqVaeError::Ranks)?, j, draws)),
            (true, None) if c.world() == 1 => Some(random_rows(&flat.detach(), j)),
            (true, None) => panic!("a data-parallel training pass is given the pool's draws of the global batch"),
        };
        if let Some(pool) = &pool {
            if !self.codebook.is_initialised() {
                self.codebook.initialise_from(pool);
            }
        }
        let codes = self.codebook.nearest(&flat.detach());
        let e = self.codebook.embeddings.index_select(0, &codes).detach();
        let commitment = (&flat - &e).pow_tensor_scalar(2).mean(Kind::Float) * self.commitment;
        if let Some(pool) = &pool {
            self.codebook.ema_update_in(&flat.detach(), &codes, pool, c).map_err(VqVaeError::Ranks)?;
        }
        // Straight-through: the decoder sees the code, the encoder gets its gradient.
        let quantised = &flat + (&e - &flat).detach();
        let quantised = quantised.view([b, t, h, w, d]).permute([0, 4, 1, 2, 3]);
        let reconstruction = self.decode_embeddings(&quantised, train);
        let mse = (&reconstruction - x).pow_tensor_scalar(2).mean(Kind::Float);
        let loss = &mse / DATA_VARIANCE + commitment;
        let counts = codes.bincount::<Tensor>(None, j).to_kind(Kind::Double);
        let p = &counts / counts.sum(Kind::Double);
        let entropy = -(&p * (&p + 1e-12).log()).sum(Kind::Double).double_value(&[]);
        let used = counts.gt(0.0).to_kind(Kind::Double).mean(Kind::Double).double_value(&[]);
        Ok(VqOutput { reconstruction, codes: codes.view([b, t, h, w]), loss, mse, perplexity: entropy.exp(), used })
    }
}

pub use crate::checkpoint::{load as load_checkpoint, save as save_checkpoint};

/// The device a config asks for.
pub fn device(config: &Config) -> Device {
    match config.device {
        vpdd_config::Device::Cpu => Device::Cpu,
        vpdd_config::Device::Cuda => Device::Cuda(0),
        vpdd_config::Device::Auto => Device::cuda_if_available(),
    }
}

// A trained VQ-VAE on disk (`vpdd vqvae train --out DIR`): `vqvae.json` (its
// step and the config it was trained with) and `vqvae.safetensors`.

/// What a checkpoint's JSON says about it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VqVaeCheckpoint {
    pub step: u64,
    pub data: DataConfig,
    pub vqvae: VqVaeConfig,
    /// What the weights depend on ([`vqvae_inputs`]); null in checkpoints of
    /// an older vpdd, which are then never taken as up to date.
    #[serde(default)]
    pub inputs: serde_json::Value,
}

pub const WEIGHTS_FILE: &str = "vqvae.safetensors";
/// The checkpoint's record: its step and the config it was trained with.
pub const META_FILE: &str = "vqvae.json";

/// The committed weights of the checkpoint in `out`.
pub fn weights_path(out: &Path) -> PathBuf {
    crate::checkpoint::committed_file(out, read_meta(out).map_or(0, |m| m.step), WEIGHTS_FILE)
}

pub fn meta_path(out: &Path) -> PathBuf {
    out.join(META_FILE)
}

/// A trained VQ-VAE loaded for encoding and decoding, with the hash of its weights file.
pub struct TrainedVqVae {
    pub vs: nn::VarStore,
    pub model: VqVae,
    pub meta: VqVaeCheckpoint,
    /// The config the model was built from: `data` and `vqvae` from the checkpoint.
    pub config: Config,
    pub hash: String,
    pub weights: PathBuf,
}

/// The VQ-VAE in checkpoint folder `dir` (as `vpdd vqvae train --out` wrote it).
pub fn load_vqvae(dir: &Path, device: tch::Device) -> Result<TrainedVqVae> {
    let meta_file = meta_path(dir);
    let text = std::fs::read_to_string(&meta_file)
        .with_context(|| format!("{}: no VQ-VAE checkpoint there (train one with `vpdd vqvae train`)", meta_file.display()))?;
    let meta: VqVaeCheckpoint =
        serde_json::from_str(&text).with_context(|| format!("{}: not a VQ-VAE checkpoint description", meta_file.display()))?;
    let mut config = Config::load(vpdd_config::DEFAULT_PRESET)?;
    config.data = meta.data.clone();
    config.vqvae = meta.vqvae.clone();
    let weights = crate::checkpoint::committed_file(dir, meta.step, WEIGHTS_FILE);
    let bytes = std::fs::read(&weights).with_context(|| format!("{}: cannot read the VQ-VAE weights", weights.display()))?;
    let hash = vpdd_config::hash_bytes(&bytes);
    drop(bytes);
    let mut vs = nn::VarStore::new(device);
    let model = VqVae::new(&vs.root(), &config);
    load_checkpoint(&mut vs, &weights)?;
    Ok(TrainedVqVae { vs, model, meta, config, hash, weights })
}

/// The checkpoint record in `dir`, if it holds one.
pub fn read_meta(dir: &Path) -> Option<VqVaeCheckpoint> {
    serde_json::from_str(&std::fs::read_to_string(meta_path(dir)).ok()?).ok()
}

/// Clips `frames × (views · size) × size × 3` u8 (each frame its views
/// stacked top to bottom), several back to back, as the VQ-VAE's input
/// `[B · views, 3, T, S, S]` in [-0.5, 0.5]: every view a clip of its own,
/// the views of one clip consecutive.
pub fn clips_to_tensor(bytes: &[u8], batch: i64, frames: i64, size: i64, views: i64) -> tch::Tensor {
    let x = tch::Tensor::from_slice(bytes).view([batch, frames, views, size, size, 3]).permute([0, 2, 5, 1, 3, 4]);
    x.reshape([batch * views, 3, frames, size, size]).to_kind(tch::Kind::Float) / 255.0 - 0.5
}

/// The inverse of [`clips_to_tensor`]: `[B · views, 3, T, S, S]` in
/// [-0.5, 0.5] to `B × T × (views · S) × S × 3` u8 (clamped, rounded).
pub fn tensor_to_clips(x: &tch::Tensor, views: i64) -> Vec<u8> {
    let (bv, c, t, h, w) = x.size5().expect("clips [B·V, 3, T, S, S]");
    let u8s = ((x + 0.5) * 255.0).round().clamp(0.0, 255.0).to_kind(tch::Kind::Uint8);
    let u8s = u8s.view([bv / views, views, c, t, h, w]).permute([0, 3, 1, 4, 5, 2]).contiguous();
    Vec::<u8>::try_from(u8s.to_device(tch::Device::Cpu).flatten(0, -1)).expect("u8 tensor")
}

/// Frames `n × T × (views · S) × S × 3` (u8) of the clips whose codes are
/// `codes` (`n × t · (views · h) · w`: each view's grid, stacked along h).
pub fn decode_codes(vqvae: &TrainedVqVae, codes: &[u16]) -> Result<Vec<u8>> {
    let [t, h, w] = vqvae.model.grid();
    let views = vqvae.config.data.views() as i64;
    let l = (t * views * h * w) as usize;
    if codes.is_empty() || codes.len() % l != 0 {
        bail!("{} codes are not whole clips of {t}×{}×{w}", codes.len(), views * h);
    }
    let _guard = tch::no_grad_guard();
    // Always f32: the codes of a clip must not depend on the precision of the stage that asks.
    let _f32 = crate::precision::products_in(vpdd_config::Precision::F32);
    let ids: Vec<i64> = codes.iter().map(|&c| c as i64).collect();
    let codes = Tensor::from_slice(&ids).view([-1, t, views, h, w]).to_device(vqvae.vs.device());
    let mut frames = Vec::with_capacity(codes.size()[0] as usize * l);
    for chunk in codes.split(32, 0) {
        let per_view = chunk.permute([0, 2, 1, 3, 4]).reshape([-1, t, h, w]);
        frames.extend(tensor_to_clips(&vqvae.model.decode(&per_view)?, views));
    }
    Ok(frames)
}

/// Codes (`n × t · (views · h) · w`) of clips given as frames
/// `n × T × (views · S) × S × 3` (u8): each view encoded on its own, the
/// views' grids stacked along h as the frames stack the views.
pub fn encode_clips(vqvae: &TrainedVqVae, clips: &[u8]) -> Result<Vec<u16>> {
    let d = &vqvae.config.data;
    let (f, s) = (d.clip_frames as i64, d.frame_size as i64);
    let views = d.views() as i64;
    let n = clips.len() as i64 / (f * d.frame_bytes() as i64);
    let _guard = tch::no_grad_guard();
    let _f32 = crate::precision::products_in(vpdd_config::Precision::F32);
    let x = clips_to_tensor(clips, n, f, s, views).to_device(vqvae.vs.device());
    let [t, h, w] = vqvae.model.grid();
    let codes = vqvae.model.encode(&x)?.view([n, views, t, h, w]).permute([0, 2, 1, 3, 4]);
    let z = codes.contiguous().flatten(0, -1).to_device(tch::Device::Cpu);
    Ok(Vec::<i64>::try_from(&z)?.into_iter().map(|v| v as u16).collect())
}
