//! `vpdd vqvae encode`: an episode dataset → a token dataset (every clip as
//! VQ-VAE codes; robot actions as bins of a tokenizer fitted on the demos).
//! Episodes are read, encoded and written one at a time, so memory stays flat
//! whatever the dataset's size.

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use vpdd_config::{ActionConfig, HistoryFill};
use vpdd_data::clips::{shift_frames, shift_offset};
use vpdd_data::tokens::{clip_ending_at, ClipLayout, ShiftRecord, TokenDataset, TokenEpisodeData, TokenMeta, TokenWriter, TOKEN_SCHEMA};
use vpdd_data::{ActionTokenizer, EpisodeActions, EpisodeDataset};
use vpdd_models::vqvae::encode_clips;
use vpdd_models::vqvae::TrainedVqVae;

#[derive(Debug, Clone)]
pub struct EncodeOptions {
    pub source: PathBuf,
    pub out: PathBuf,
    /// Clip stride in frames: 1 for robot demos (a history clip at every step).
    pub stride: u32,
    /// Filled clips at the episode's start, as the policy sees them.
    pub pad_start: bool,
    /// What fills them (`data.history_fill`).
    pub fill: HistoryFill,
    /// Clips per encoder call.
    pub batch: usize,
    /// How actions are binned; an existing tokenizer to reuse instead of fitting one.
    pub actions: ActionConfig,
    pub action_tokenizer: Option<PathBuf>,
    /// Shifted copies of every episode to encode beside it (robot demos only).
    pub shift_augment: Option<ShiftRecord>,
    pub progress: bool,
}

/// The shifted copies that `config` asks of robot demos, drawn from its seed.
pub fn shift_record(config: &vpdd_config::Config) -> Option<ShiftRecord> {
    config.data.shift_augment.map(|a| ShiftRecord { copies: a.copies, pixels: a.pixels, seed: config.seed })
}

pub fn source_hash(source: &Path) -> Result<String> {
    let meta = source.join("meta.json");
    Ok(vpdd_config::hash_bytes(&std::fs::read(&meta).with_context(|| format!("{}: cannot read", meta.display()))?))
}

/// The episode dataset that token dataset `ds` was encoded from, when it is
/// still where the encoder read it (a path as given then, so relative to the
/// folder the encoder ran in) and unchanged since.
pub fn source_of(ds: &TokenDataset) -> Result<EpisodeDataset> {
    let source = Path::new(&ds.meta.source);
    let demos = EpisodeDataset::open(source)
        .with_context(|| format!("token dataset {} was encoded from {}, which cannot be opened", ds.dir.display(), source.display()))?;
    if source_hash(source)? != ds.meta.source_hash {
        bail!("{} changed since token dataset {} was encoded from it; encode it again", source.display(), ds.dir.display());
    }
    Ok(demos)
}

/// Frames of a token episode's source as its clips were cut from them: a
/// shifted copy's moved by its offset.
pub fn frames_as_encoded(frames: &[u8], shift: Option<[i32; 2]>, size: usize) -> std::borrow::Cow<'_, [u8]> {
    match shift {
        Some([dx, dy]) => shift_frames(frames, size, dx, dy).into(),
        None => frames.into(),
    }
}

/// The clip layout that `opts` encodes clips of `clip_frames` frames in.
fn layout_of(opts: &EncodeOptions, clip_frames: u32) -> ClipLayout {
    ClipLayout { clip_frames, stride: opts.stride, pad_start: opts.pad_start, fill: opts.fill }
}

/// Whether `out` already holds the tokens that `opts` would write with `vqvae`.
pub fn is_up_to_date(opts: &EncodeOptions, vqvae: &TrainedVqVae) -> bool {
    match (TokenDataset::open(&opts.out), source_hash(&opts.source)) {
        (Ok(ds), Ok(h)) => {
            ds.meta.vqvae_hash == vqvae.hash
                && ds.meta.source_hash == h
                && ds.meta.layout == layout_of(opts, vqvae.config.data.clip_frames)
                && ds.meta.shift_augment == opts.shift_augment
        }
        _ => false,
    }
}

fn fit_actions(opts: &EncodeOptions, ds: &EpisodeDataset) -> Result<Option<ActionTokenizer>> {
    let dims = ds.meta.spec.action_dims as usize;
    if dims == 0 {
        return Ok(None);
    }
    if let Some(path) = &opts.action_tokenizer {
        let t = ActionTokenizer::load(path)?;
        if t.dims.len() != dims {
            bail!("{}: action tokenizer of {} dims, dataset {} has {dims}", path.display(), t.dims.len(), ds.dir.display());
        }
        return Ok(Some(t));
    }
    if opts.actions.layout != vpdd_config::ActionLayout::Bins {
        bail!("only actions.layout = \"bins\" can be fitted on a dataset; give --action-tokenizer for other layouts");
    }
    // Actions only: the frames of a large dataset need not fit in memory.
    let actions: Vec<Vec<f32>> = (0..ds.len()).map(|i| ds.actions(i)).collect::<Result<_, _>>()?;
    let names: Vec<String> = ds.meta.episodes.iter().map(|r| format!("{} #{}", r.task, r.slot)).collect();
    let episodes: Vec<EpisodeActions> = actions.iter().zip(&names).map(|(a, n)| EpisodeActions { name: n, actions: a }).collect();
    let mut t = ActionTokenizer::fit(opts.actions.binning, opts.actions.bins as usize, dims, &episodes)?;
    t.fitted_on = ds.dir.display().to_string();
    Ok(Some(t))
}

/// Codes `[clips, t·h·w]` of every clip of one episode.
fn encode_episode(vqvae: &TrainedVqVae, frames: &[u8], layout: ClipLayout, batch: usize, bar: &ProgressBar) -> Result<Vec<u16>> {
    let c = &vqvae.config.data;
    let frame_bytes = c.frame_bytes();
    let ends: Vec<usize> = layout.clip_ends(frames.len() / frame_bytes).collect();
    let mut codes = Vec::new();
    for chunk in ends.chunks(batch.max(1)) {
        let clips: Vec<u8> =
            chunk.iter().flat_map(|&e| clip_ending_at(frames, frame_bytes, e, c.clip_frames as usize, layout.fill)).collect();
        codes.extend(encode_clips(vqvae, &clips)?);
        bar.inc(chunk.len() as u64);
    }
    Ok(codes)
}

/// The token dataset's record before any episode: what it was made from and how.
fn token_meta(
    opts: &EncodeOptions,
    vqvae: &TrainedVqVae,
    ds: &EpisodeDataset,
    layout: ClipLayout,
    tokenizer: Option<&ActionTokenizer>,
    proprio_dims: u32,
) -> Result<TokenMeta> {
    Ok(TokenMeta {
        schema: TOKEN_SCHEMA,
        vqvae_hash: vqvae.hash.clone(),
        source: opts.source.display().to_string(),
        source_hash: source_hash(&opts.source)?,
        grid: vqvae.config.token_grid(),
        codebook_size: vqvae.config.vqvae.codebook_size,
        layout,
        frame_size: vqvae.config.data.frame_size,
        action_dims: ds.meta.spec.action_dims,
        action_bins: tokenizer.map_or(0, |t| t.vocab_size() as u32),
        proprio_dims,
        shift_augment: opts.shift_augment,
        episodes: vec![],
        shards: 0,
    })
}

/// Encodes `opts.source` into `opts.out` and returns what it wrote.
pub fn encode_dataset(opts: &EncodeOptions, vqvae: &TrainedVqVae) -> Result<TokenMeta> {
    let ds = EpisodeDataset::open(&opts.source)?;
    let data = &vqvae.config.data;
    ds.require_frames(data).with_context(|| format!("the VQ-VAE in {} was trained on other frames", vqvae.weights.display()))?;
    if opts.stride == 0 {
        bail!("--stride must be at least 1");
    }
    let layout = layout_of(opts, data.clip_frames);
    let tokenizer = fit_actions(opts, &ds)?;
    if opts.shift_augment.is_some() && tokenizer.is_none() {
        bail!("{}: shifted copies (data.shift_augment) are made of robot demos only, and it has no actions", opts.source.display());
    }
    if let Some(a) = opts.shift_augment.filter(|a| a.pixels >= data.frame_size / 4) {
        bail!("a shift of {} px is not below a quarter of the {}-px frames", a.pixels, data.frame_size);
    }
    let copies = opts.shift_augment.map_or(0, |a| a.copies as u64);
    // Proprioception goes with the actions: the state at each step's frame.
    let proprio_dims = if tokenizer.is_some() { ds.meta.spec.proprio_dims } else { 0 };
    let meta = token_meta(opts, vqvae, &ds, layout, tokenizer.as_ref(), proprio_dims)?;
    let frame_bytes = data.frame_bytes();
    let total: u64 =
        (0..ds.len()).map(|i| layout.clip_ends(ds.meta.episodes[i].length as usize + 1).count() as u64).sum::<u64>() * (1 + copies);
    let bar = if opts.progress { ProgressBar::new(total) } else { ProgressBar::hidden() };
    bar.set_style(ProgressStyle::with_template("encode [{bar:30}] {pos}/{len} clips ({per_sec}, eta {eta})")?.progress_chars("=> "));
    let mut writer = TokenWriter::create(&opts.out, meta)?;
    for i in 0..ds.len() {
        let ep = ds.episode(i)?;
        debug_assert_eq!(ep.frames.len() % frame_bytes, 0);
        let actions = match &tokenizer {
            Some(t) => t.encode_episode(&EpisodeActions { name: &ep.record.task, actions: &ep.actions })?,
            None => Vec::new(),
        };
        // Frame s is what the robot saw before action s: a row per action step.
        let proprio = ep.proprio[..ep.record.length as usize * proprio_dims as usize].to_vec();
        // The episode itself, then its shifted copies: same actions and state, moved frames.
        for copy in 0..=copies {
            let shift = opts.shift_augment.filter(|_| copy > 0).map(|a| {
                let (dx, dy) = shift_offset(a.seed, i as u64, copy, a.pixels);
                [dx, dy]
            });
            let video = encode_episode(vqvae, &frames_as_encoded(&ep.frames, shift, data.frame_size as usize), layout, opts.batch, &bar)?;
            writer.push(TokenEpisodeData {
                task: ep.record.task.clone(),
                instruction: ep.record.instruction.clone(),
                source_episode: i as u32,
                video,
                actions: actions.clone(),
                proprio: proprio.clone(),
                shift,
            })?;
        }
    }
    bar.finish_and_clear();
    let extra = match &tokenizer {
        Some(t) => vec![("actions.json", serde_json::to_vec_pretty(t)?)],
        None => vec![],
    };
    Ok(writer.finish(&extra)?)
}
