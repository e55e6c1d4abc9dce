//! The configuration of a vpdd run: one TOML file with a section per stage.
//!
//! Presets ship in `configs/` and are embedded in the binary. Loading refuses
//! unknown keys, out-of-range values and sizes that do not fit together, each
//! with a single line naming the offending key.

mod error;
mod layers;
mod validate;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::Path;

pub use error::ConfigError;
pub use layers::Override;

/// The presets embedded in the binary, by name.
pub const PRESETS: &[(&str, &str)] = &[
    ("tiny", include_str!("../../../configs/tiny.toml")),
    ("paper", include_str!("../../../configs/paper.toml")),
    ("micro", include_str!("../../../configs/micro.toml")),
];

/// The preset that `vpdd run` uses when no config is given.
pub const DEFAULT_PRESET: &str = "tiny";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub name: String,
    pub seed: u64,
    pub device: Device,
    /// What the networks' matrix products run in: `f32`, or `bf16` (mixed
    /// precision: weights, optimizer, norms, softmax and losses stay f32).
    // Left out when f32, so that configs written before it existed keep their hash.
    #[serde(default, skip_serializing_if = "Precision::is_f32")]
    pub precision: Precision,
    pub data: DataConfig,
    pub actions: ActionConfig,
    pub vqvae: VqVaeConfig,
    pub diffusion: DiffusionConfig,
    pub video_model: VideoModelConfig,
    pub action_model: ActionModelConfig,
    pub pretrain: TrainConfig,
    pub finetune: TrainConfig,
    pub eval: EvalConfig,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Device {
    Auto,
    Cpu,
    Cuda,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Meta-World task names, or the suites `mt10` / `mt50`.
    pub tasks: Vec<String>,
    pub demos_per_task: u32,
    /// Frames are square, `frame_size` × `frame_size` RGB (each view of a
    /// multi-view frame).
    pub frame_size: u32,
    /// Frames per clip (the paper's I).
    pub clip_frames: u32,
    pub camera: String,
    /// Several views per step (the paper's multi-view RLBench setting; beyond
    /// it on Meta-World): the cameras in order, `camera` first. A step's frame
    /// is then their views stacked top to bottom (`views · frame_size` rows),
    /// each view tokenized by the VQ-VAE on its own and the views' token grids
    /// stacked the same way (`[t, views · h, w]`), so p_θ1 reads and predicts
    /// all of them. Empty: the one view `camera`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<String>,
    /// The centre fraction of the camera's view that a frame keeps (1 = all
    /// of it): the simulator renders at `frame_size / view_crop` and crops
    /// the centre, as the official code keeps [110:370] of a 480 render
    /// (0.54). At 64 px over the whole view the reach goal and the door and
    /// window handles are 1–2 px.
    #[serde(default = "whole_view")]
    pub view_crop: f64,
    /// Std of the Gaussian noise added to expert actions while collecting.
    pub action_noise: f64,
    /// Which action a noisy demo records: the one executed (expert + noise),
    /// or the expert's own at the state the noise led to (DART: the demos
    /// then show how to recover from the errors a policy makes).
    #[serde(default)]
    pub action_labels: ActionLabels,
    pub max_episode_steps: u32,
    /// Record each expert demo for at least this many steps, going on past
    /// its first success (the paper's demos are 150 steps each), so that the
    /// demos also show what to do at and near the goal. Absent: a demo stops
    /// at its first success.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demo_length: Option<u32>,
    /// Where the demos' goals come from: `random` (one random goal per demo
    /// slot, the paper) or `spread` (beyond the paper: the goals of
    /// 8 times as many random slots, chosen by farthest-point
    /// selection, so that the demos cover the ends of the goal range).
    #[serde(default, skip_serializing_if = "DemoGoals::is_random")]
    pub demo_goals: DemoGoals,
    /// The paper's h: the target clip starts this many steps after the history clip.
    pub future_gap: u32,
    /// What stands before an episode's first frame in the history clips of
    /// its first steps: `zeros` (black frames) or, beyond the paper,
    /// `first_frame` (the first frame repeated, so that the first clips show
    /// the scene as a still clip does, in the codes p_θ2 reads at every
    /// other step, instead of a vocabulary of their own).
    #[serde(default, skip_serializing_if = "HistoryFill::is_zeros")]
    pub history_fill: HistoryFill,
    /// Beyond the paper: random-shift augmentation of the demos, made when
    /// they are encoded (the tokens are fixed afterwards, so a shift cannot
    /// be drawn per batch). Off when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shift_augment: Option<ShiftAugment>,
}

/// Each robot demo is also encoded `copies` more times, every frame of a
/// copy shifted by one offset drawn in [-pixels, pixels]² (edges repeated),
/// as image policies are trained on random crops. Fine-tuning trains on the
/// originals and their copies; pre-training on the originals only.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShiftAugment {
    pub copies: u32,
    pub pixels: u32,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionLabels {
    #[default]
    Executed,
    Expert,
}

/// `data.demo_goals`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DemoGoals {
    #[default]
    Random,
    Spread,
}

impl DemoGoals {
    fn is_random(&self) -> bool {
        *self == DemoGoals::Random
    }
}

/// `data.history_fill`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HistoryFill {
    #[default]
    Zeros,
    FirstFrame,
}

impl HistoryFill {
    pub fn is_zeros(&self) -> bool {
        *self == HistoryFill::Zeros
    }

    /// The name a config gives it.
    pub fn name(&self) -> &'static str {
        match self {
            HistoryFill::Zeros => "zeros",
            HistoryFill::FirstFrame => "first_frame",
        }
    }
}

/// The cameras of a frame given its first `camera` and the multi-view list
/// `cameras` (empty: that one view), as configs and datasets record them.
pub fn cameras_of(camera: &str, cameras: &[String]) -> Vec<String> {
    if cameras.is_empty() {
        vec![camera.to_string()]
    } else {
        cameras.to_vec()
    }
}

impl DataConfig {
    /// The cameras a step records, in the order their views are stacked.
    pub fn cameras(&self) -> Vec<String> {
        cameras_of(&self.camera, &self.cameras)
    }

    /// Views per frame.
    pub fn views(&self) -> u32 {
        self.cameras().len() as u32
    }

    /// Bytes of one step's frame: its views, each `frame_size`² RGB.
    pub fn frame_bytes(&self) -> usize {
        self.views() as usize * (self.frame_size as usize).pow(2) * 3
    }
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// serde's `skip_serializing_if` for a number at its default (zero).
fn is_zero<T: Default + PartialEq>(n: &T) -> bool {
    *n == T::default()
}

fn whole_view() -> f64 {
    1.0
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionLayout {
    /// `dims` continuous dimensions, `bins` bins each (Meta-World).
    Bins,
    /// 3 position dims of 360 bins, 3 Euler angles in 1° bins, a binary gripper.
    Rlbench,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Binning {
    /// Equal-mass bins fitted on the demos (the official code).
    Quantile,
    /// Equal-width bins over the demos' range (the paper's text).
    Uniform,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionConfig {
    pub layout: ActionLayout,
    pub dims: u32,
    pub bins: u32,
    pub binning: Binning,
    /// The paper's H: actions predicted per step.
    pub horizon: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VqVaeConfig {
    /// J, the number of video codes.
    pub codebook_size: u32,
    pub code_dim: u32,
    pub hidden: u32,
    pub res_blocks: u32,
    /// Downsampling factors over (t, h, w).
    pub downsample: [u32; 3],
    pub ema_decay: f64,
    pub commitment: f64,
    pub batch_size: u32,
    pub lr: f64,
    pub steps: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffusionConfig {
    /// K, the number of diffusion steps.
    pub timesteps: u32,
    /// Cumulative ᾱ at k = 1 and k = K, linear in between.
    pub alpha_bar: [f64; 2],
    /// Cumulative γ̄ (mass on [MASK]) at k = 1 and k = K, linear in between.
    pub gamma_bar: [f64; 2],
    /// r: sampling keeps the top-r mass of x̃0.
    pub truncation: f64,
    /// r at the action positions alone, where it differs from the video's
    /// (beyond the paper); absent: `truncation` at every position.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_truncation: Option<f64>,
    /// Every k is sampled uniformly until it has been seen this many times.
    pub importance_warmup: u32,
    /// Default number of reverse steps when sampling (≤ timesteps).
    pub sample_steps: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VideoModelConfig {
    pub latents: u32,
    pub width: u32,
    pub blocks: u32,
    pub heads: u32,
    /// Each future position is also given the history token at the same
    /// place (beyond the paper): most of the future clip equals the history,
    /// so the network has to learn only what changes.
    #[serde(default, skip_serializing_if = "is_false")]
    pub history_skip: bool,
    /// Width of each attention head; absent: `width / heads`, the heads
    /// together as wide as the model. The official p_θ1 has 1 head of 32 at
    /// width 256 (`paper`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub head_dim: Option<u32>,
    /// The blocks' feed-forward (hidden width 4 × width): `gelu` (Linear,
    /// GELU, Linear) or `geglu` (the official p_θ1's).
    #[serde(default, skip_serializing_if = "FeedForwardKind::is_gelu")]
    pub feed_forward: FeedForwardKind,
    /// How z is read out of the latents at the future positions: `block` (a
    /// cross-attention block with residual and feed-forward) or `attention`
    /// (the official p_θ1's: the cross-attention's output alone).
    #[serde(default, skip_serializing_if = "ReadOut::is_block")]
    pub read_out: ReadOut,
}

/// `video_model.feed_forward`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FeedForwardKind {
    #[default]
    Gelu,
    Geglu,
}

impl FeedForwardKind {
    fn is_gelu(&self) -> bool {
        *self == FeedForwardKind::Gelu
    }
}

/// `video_model.read_out`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ReadOut {
    #[default]
    Block,
    Attention,
}

impl ReadOut {
    fn is_block(&self) -> bool {
        *self == ReadOut::Block
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionModelConfig {
    pub layers: u32,
    pub width: u32,
    pub heads: u32,
    pub inner: u32,
    /// Beyond the paper: each z position also gets the history clip's code
    /// at that place, so that p_θ2 sees the present directly and not only
    /// through p_θ1's prediction of the future.
    // Left out of the serialised config when off, so that checkpoints made
    // before the switch existed still match a config without it.
    #[serde(default, skip_serializing_if = "is_false")]
    pub history_input: bool,
    /// Beyond the paper: p_θ2 also sees the robot's own state (Meta-World:
    /// end-effector position and gripper opening) at the decision's frame.
    /// Needs demos collected with proprioception.
    #[serde(default, skip_serializing_if = "is_false")]
    pub proprio: bool,
    /// Beyond the paper: during fine-tuning, each sequence's proprioception
    /// is left out of p_θ2's condition with this probability (0: never), so
    /// that the hand's place, and the objects', must also be read from the
    /// scene: with it always given, p_θ2 acts no better than the scene-blind
    /// reference of the offline diagnostic. Evaluation always gives it.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub proprio_dropout: f64,
    /// Beyond the paper: p_θ2 also sees the decision's current frame at full
    /// resolution, through a small CNN whose spatial softmax gives this many
    /// keypoints (0: off). The video tokens place a goal only to their 4×4-px
    /// cell; the keypoints' expected coordinates are sub-pixel.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub frame_keypoints: u32,
    /// Beyond the paper: each z position also gets Fourier features of its
    /// (frame, row, column) in the token grid. Learned position embeddings
    /// are independent per cell, so a goal at a cell the demos seldom put it
    /// in maps to an untrained vector; coordinates make place a smooth input.
    #[serde(default, skip_serializing_if = "is_false")]
    pub token_coordinates: bool,
    /// Beyond the paper: a linear read-out of the whole history clip into
    /// p_θ2's condition token, of this rank per token place (0: off; needs
    /// `history_input`). Each code vector is cut to this many values by one
    /// map shared by every place, and all of them together by one linear map
    /// (starting at zero) to p_θ2's width. On `tiny`'s demos a ridge map of
    /// exactly these inputs, fitted on 19 demos of a task, predicts a left-out
    /// demo's first actions (button-press x: correlation 0.97), which p_θ2's
    /// attention over the same codes does not learn: it acts no better than
    /// the scene-blind reference at an episode's start.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub history_readout: u32,
    /// Beyond the paper: p_θ2's own sequence holds only [timestep, condition,
    /// action tokens], and every layer reads z by cross-attention (a
    /// transformer decoder, as Diffusion Policy's reads its condition), where
    /// the paper's GPT2 holds z's positions in its causal sequence. z is one
    /// clip's tokens (256 on `tiny`) against 2 + H·D = 18 positions of p_θ2's
    /// own, and the layers' cost is per position: on `tiny` a fine-tuning step
    /// is bound by p_θ2's layers over z, and success by the steps the hour allows.
    #[serde(default, skip_serializing_if = "is_false")]
    pub cross_attend_z: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub batch_size: u32,
    pub lr: f64,
    pub steps: u64,
    pub ema: f64,
    pub grad_clip: f64,
    pub checkpoint_every: u64,
    /// How the learning rate moves over the steps (constant: the paper).
    #[serde(default, skip_serializing_if = "LrSchedule::is_constant")]
    pub lr_schedule: LrSchedule,
    /// Steps over which the learning rate rises linearly from lr/warmup to lr.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub warmup_steps: u64,
    /// Labelled demos per task this stage trains on, the first n of each
    /// task's (by their index in the demo dataset, so that smaller sets nest
    /// in larger ones); all when absent. Clips without actions (human or
    /// actionless robot video) are always all used.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demos_per_task: Option<u32>,
    /// Diffusion stages: weight of the auxiliary loss, the cross-entropy of
    /// x̃0 against x0 at every k, scaled by 2 - (k-1)/K and importance-weighted
    /// like the VLB (VQ-Diffusion's; the official VPDD code adds it with
    /// 5e-4; the paper's text names only the VLB). The VLB reaches x̃0 at a
    /// masked position only through the chance that it is unmasked at this
    /// step, about 1/k, so the nearly all-[MASK] inputs from which the
    /// sampler decides get little of the signal; this term gives every k a
    /// direct one. 0: the VLB alone.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub aux_loss_weight: f64,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    #[default]
    Constant,
    /// Half a cosine from lr down to 0 at the last step: the large early
    /// steps explore, the small late ones settle (what EMA alone only smooths).
    Cosine,
}

impl LrSchedule {
    pub fn is_constant(&self) -> bool {
        *self == LrSchedule::Constant
    }
}

impl TrainConfig {
    /// The learning rate of optimiser step `step` (0-based) of `steps`.
    pub fn lr_at(&self, step: u64) -> f64 {
        let warm = if self.warmup_steps > 0 { ((step + 1) as f64 / self.warmup_steps as f64).min(1.0) } else { 1.0 };
        let shape = match self.lr_schedule {
            LrSchedule::Constant => 1.0,
            LrSchedule::Cosine => 0.5 * (1.0 + (std::f64::consts::PI * step.min(self.steps) as f64 / self.steps.max(1) as f64).cos()),
        };
        self.lr * warm * shape
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    pub episodes_per_task: u32,
    pub max_steps: u32,
    pub processes: u32,
    pub sample_steps: u32,
    /// How the executed actions are read from the reverse process.
    #[serde(default)]
    pub action_decoding: ActionDecoding,
    /// Planned actions executed per decision before replanning (1 = the
    /// paper's receding horizon; up to `actions.horizon`: action chunking).
    #[serde(default = "one_action")]
    pub execute: u32,
    /// I3D weights (safetensors, from `python/convert_i3d.py`): when given,
    /// the offline diagnostic also reports FVD of the imagined future clips.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub i3d: Option<std::path::PathBuf>,
}

fn one_action() -> u32 {
    1
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    /// Matrix products and convolutions in bfloat16 (the CPU's AMX units
    /// and tensor cores do them several times faster), results back in f32.
    Bf16,
}

impl Precision {
    pub fn is_f32(&self) -> bool {
        *self == Precision::F32
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionDecoding {
    /// The action tokens the sampler drew (the paper): each is committed at
    /// whichever reverse step unmasked it, from the top-r mass of x̃0.
    #[default]
    Sample,
    /// The argmax of p_θ2's x̃0 at the last reverse step, when the future
    /// clip and the other actions are in place.
    Argmax,
    /// The median bin of p_θ2's x̃0 at the last reverse step, per action
    /// dimension: the bin that minimises the expected distance (in bins) to
    /// the model's distribution, where a drawn bin scatters around it and the
    /// argmax can sit at one end of a wide mode.
    Median,
}

/// The unified token vocabulary: ids `0..J` are video codes, `J..J+J*` action
/// bins, `J+J*` is [MASK].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Vocab {
    pub video: usize,
    pub action: usize,
}

impl Vocab {
    pub fn new(video: usize, action: usize) -> Self {
        Self { video, action }
    }
    pub fn mask(&self) -> usize {
        self.video + self.action
    }
    /// J + J* + 1.
    pub fn size(&self) -> usize {
        self.video + self.action + 1
    }
    pub fn action_id(&self, bin: usize) -> usize {
        self.video + bin
    }
}

impl Config {
    /// One of the embedded presets, by name.
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        let (_, text) = PRESETS.iter().find(|(n, _)| *n == name).ok_or_else(|| {
            let names: Vec<&str> = PRESETS.iter().map(|(n, _)| *n).collect();
            ConfigError::UnknownPreset { name: name.to_string(), known: names.join(", ") }
        })?;
        Self::from_toml_str(text, &format!("preset {name}"))
    }

    /// A config file, or a preset name when no such file exists. A file may
    /// start from `base = "tiny"` (a preset, or a file beside it) and give
    /// only what differs.
    pub fn load(path_or_preset: &str) -> Result<Self, ConfigError> {
        let (text, dir) = Self::text_of(path_or_preset)?;
        if layers::has_base(&text) {
            Self::from_layers(&text, path_or_preset, &dir, &[])
        } else {
            Self::from_toml_str(&text, path_or_preset)
        }
    }

    /// The text of a config file or preset, and the folder its relative `base` names resolve in.
    fn text_of(path_or_preset: &str) -> Result<(String, std::path::PathBuf), ConfigError> {
        let path = Path::new(path_or_preset);
        if path.exists() {
            let text =
                std::fs::read_to_string(path).map_err(|e| ConfigError::Io { origin: path_or_preset.to_string(), reason: e.to_string() })?;
            Ok((text, path.parent().unwrap_or(Path::new(".")).to_path_buf()))
        } else if let Some((_, text)) = PRESETS.iter().find(|(n, _)| *n == path_or_preset) {
            Ok((text.to_string(), ".".into()))
        } else {
            let known: Vec<&str> = PRESETS.iter().map(|(n, _)| *n).collect();
            Err(ConfigError::Io {
                origin: path_or_preset.to_string(),
                reason: format!("no such file (and not a preset name: {})", known.join(", ")),
            })
        }
    }

    /// Parses and validates `text`, a whole config; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let de = toml::Deserializer::parse(text).map_err(|e| ConfigError::from_toml(origin, text, &e, None))?;
        let config: Config = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            ConfigError::from_toml(origin, text, e.inner(), Some(path))
        })?;
        config.validate().map_err(|(key, reason)| ConfigError::Invalid { origin: origin.to_string(), key, reason })?;
        Ok(config)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a config always serialises")
    }

    pub fn vocab(&self) -> Vocab {
        Vocab::new(self.vqvae.codebook_size as usize, self.action_bins() as usize)
    }

    /// J*, the number of action tokens (shared by all action dimensions).
    pub fn action_bins(&self) -> u32 {
        match self.actions.layout {
            ActionLayout::Bins => self.actions.bins,
            ActionLayout::Rlbench => 360,
        }
    }

    pub fn action_dims(&self) -> u32 {
        match self.actions.layout {
            ActionLayout::Bins => self.actions.dims,
            ActionLayout::Rlbench => 7,
        }
    }

    /// (t, h, w) of the token grid of one clip; a multi-view clip's views
    /// are stacked along h, as its frames stack them.
    pub fn token_grid(&self) -> [u32; 3] {
        let [dt, dh, dw] = self.vqvae.downsample;
        [self.data.clip_frames / dt, self.data.views() * (self.data.frame_size / dh), self.data.frame_size / dw]
    }

    pub fn tokens_per_clip(&self) -> u32 {
        self.token_grid().iter().product()
    }

    /// H × D: the action tokens of one sequence.
    pub fn action_tokens(&self) -> u32 {
        self.actions.horizon * self.action_dims()
    }

    /// A short stable hash of any serialisable part of a config, used to tell
    /// whether a stage's output was made from the same inputs.
    pub fn hash_of<T: Serialize>(part: &T) -> String {
        hash_bytes(&serde_json::to_vec(part).expect("config parts serialise"))
    }
}

/// The id of a stage's input or output: the first 64 bits of its SHA-256, in hex.
pub fn hash_bytes(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().take(8).map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests;
