//! Language encoders for task instructions.
//!
//! The paper conditions on CLIP's text encoder; its weights cannot be fetched
//! at run time here, so the embedded default is the MiniLM sentence encoder
//! (all-MiniLM-L6-v2, whose weights scripts/setup.sh unpacks from a PyPI
//! wheel into `.venv/share/vpdd/minilm/`), and CLIP's text transformer is
//! used when the user gives its weights (OpenAI layout, safetensors).
//!
//! Both run on the CPU: instructions are few, and [`embed_instructions`]
//! caches them per dataset.

pub mod cache;
pub mod clip;
pub mod instructions;
pub mod minilm;

pub use cache::{embed_instructions, embed_instructions_with_status, CacheUse};
pub use instructions::Instructions;

use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{Kind, Tensor};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum TextError {
    #[error("{path}: {reason}")]
    File { path: String, reason: String },
    #[error("{0}")]
    Encoder(String),
}

pub(crate) fn file_error(path: &Path, reason: impl Into<String>) -> TextError {
    TextError::File { path: path.display().to_string(), reason: reason.into() }
}

/// Sentences per forward pass, so that embedding a long list keeps memory bounded.
const BATCH: usize = 64;

pub enum TextEncoder {
    MiniLm(minilm::MiniLm),
    Clip(clip::ClipText),
}

/// Which encoder to load; with nothing given, the embedded MiniLM.
#[derive(Debug, Clone, Default)]
pub struct EncoderChoice {
    /// CLIP text-encoder weights (OpenAI layout, safetensors): selects CLIP.
    pub clip_weights: Option<PathBuf>,
    /// CLIP's tokenizer.json (default: `tokenizer.json` beside the weights).
    pub clip_tokenizer: Option<PathBuf>,
    /// A folder with MiniLM's model.safetensors, tokenizer.json and config.json
    /// (default: [`default_minilm_dir`]).
    pub minilm_dir: Option<PathBuf>,
}

/// Where the MiniLM files are: `$VPDD_MINILM_DIR`, else `.venv/share/vpdd/minilm`
/// above the current folder or the binary.
pub fn default_minilm_dir() -> Result<PathBuf, TextError> {
    if let Some(dir) = std::env::var_os("VPDD_MINILM_DIR") {
        return Ok(PathBuf::from(dir));
    }
    vpdd_data::locate::in_project_venv("share/vpdd/minilm").ok_or_else(|| {
        TextError::Encoder(
            "the MiniLM sentence encoder was not found: looked for .venv/share/vpdd/minilm above the current folder and the binary; \
             run scripts/setup.sh, or set VPDD_MINILM_DIR"
                .into(),
        )
    })
}

impl TextEncoder {
    pub fn from_config_or_default(choice: &EncoderChoice) -> Result<Self, TextError> {
        if let Some(weights) = &choice.clip_weights {
            let tokenizer = choice.clip_tokenizer.clone().unwrap_or_else(|| weights.with_file_name("tokenizer.json"));
            return Ok(Self::Clip(clip::ClipText::load(weights, &tokenizer)?));
        }
        let dir = match &choice.minilm_dir {
            Some(d) => d.clone(),
            None => default_minilm_dir()?,
        };
        Ok(Self::MiniLm(minilm::MiniLm::load(&dir)?))
    }

    /// One row per text, `[n, dim]` f32 on the CPU.
    pub fn embed(&self, texts: &[&str]) -> Result<Tensor, TextError> {
        if texts.is_empty() {
            return Ok(Tensor::zeros([0, self.dim() as i64], (Kind::Float, tch::Device::Cpu)));
        }
        let parts = texts
            .chunks(BATCH)
            .map(|chunk| {
                let tokens = self.tokenizer().encode(chunk)?;
                Ok(tch::no_grad(|| match self {
                    Self::MiniLm(m) => m.forward(&tokens),
                    Self::Clip(c) => c.forward(&tokens),
                }))
            })
            .collect::<Result<Vec<_>, TextError>>()?;
        Ok(Tensor::cat(&parts, 0))
    }

    pub fn dim(&self) -> usize {
        match self {
            Self::MiniLm(m) => m.dim(),
            Self::Clip(c) => c.dim(),
        }
    }

    /// The encoder and a hash of its weights and tokenizer, e.g.
    /// `minilm-l6-v2:3b1f…`: what a cache of embeddings records.
    pub fn id(&self) -> &str {
        match self {
            Self::MiniLm(m) => &m.id,
            Self::Clip(c) => &c.id,
        }
    }

    fn tokenizer(&self) -> &Tokenizer {
        match self {
            Self::MiniLm(m) => &m.tokenizer,
            Self::Clip(c) => &c.tokenizer,
        }
    }
}

/// Cosine similarity of every pair of rows of `[n, d]` embeddings, `[n, n]`.
pub fn cosine_similarities(embeddings: &Tensor) -> Tensor {
    let unit = embeddings / embeddings.norm_scalaropt_dim(2, [1], true).clamp_min(1e-12);
    unit.matmul(&unit.tr())
}

/// A batch of tokenised texts: `ids` `[n, len]` i64 padded with `pad`,
/// `mask` `[n, len]` f32 (1 for real tokens), and each text's token count.
pub(crate) struct Tokens {
    pub ids: Tensor,
    pub mask: Tensor,
    pub lengths: Vec<usize>,
}

/// A HuggingFace tokenizer.json with its own padding turned off: a batch is
/// padded to its longest text and masked, whatever the file asks for.
pub(crate) struct Tokenizer {
    inner: tokenizers::Tokenizer,
    /// Longest sequence the model takes (the last token is kept when cutting).
    max_len: usize,
}

impl Tokenizer {
    pub fn load(path: &Path, max_len: usize) -> Result<Self, TextError> {
        if !path.is_file() {
            return Err(file_error(path, "no such tokenizer file"));
        }
        let mut inner = tokenizers::Tokenizer::from_file(path).map_err(|e| file_error(path, format!("not a tokenizer.json: {e}")))?;
        inner.with_padding(None);
        Ok(Self { inner, max_len })
    }

    pub fn encode(&self, texts: &[&str]) -> Result<Tokens, TextError> {
        let mut rows: Vec<Vec<i64>> = Vec::with_capacity(texts.len());
        for text in texts {
            let enc = self.inner.encode(*text, true).map_err(|e| TextError::Encoder(format!("cannot tokenise {text:?}: {e}")))?;
            let mut ids: Vec<i64> = enc.get_ids().iter().map(|&i| i as i64).collect();
            if ids.len() > self.max_len {
                let last = *ids.last().expect("non-empty");
                ids.truncate(self.max_len);
                ids[self.max_len - 1] = last;
            }
            rows.push(ids);
        }
        let len = rows.iter().map(Vec::len).max().unwrap_or(0).max(1);
        let lengths: Vec<usize> = rows.iter().map(Vec::len).collect();
        let mut ids = Vec::with_capacity(rows.len() * len);
        let mut mask = Vec::with_capacity(rows.len() * len);
        for row in &rows {
            ids.extend(row.iter().copied().chain(std::iter::repeat(0).take(len - row.len())));
            mask.extend((0..len).map(|i| if i < row.len() { 1f32 } else { 0.0 }));
        }
        let n = rows.len() as i64;
        Ok(Tokens { ids: Tensor::from_slice(&ids).view([n, len as i64]), mask: Tensor::from_slice(&mask).view([n, len as i64]), lengths })
    }
}

/// The tensors of a safetensors file, as f32, with the file's hash; lookups
/// check shapes and name the file and the tensor when one is missing or wrong.
pub(crate) struct Weights {
    path: PathBuf,
    tensors: HashMap<String, Tensor>,
}

impl Weights {
    /// Loads `path`, feeding its bytes to `hash`.
    pub fn load(path: &Path, hash: &mut Sha256) -> Result<Self, TextError> {
        let bytes = std::fs::read(path).map_err(|e| file_error(path, format!("cannot read weights: {e}")))?;
        hash.update(&bytes);
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| file_error(path, format!("not a safetensors file: {e:?}")))?;
        let mut tensors = HashMap::new();
        for (name, view) in st.tensors() {
            let kind = match view.dtype() {
                safetensors::Dtype::F32 => Kind::Float,
                safetensors::Dtype::F16 => Kind::Half,
                safetensors::Dtype::BF16 => Kind::BFloat16,
                safetensors::Dtype::I64 => Kind::Int64,
                // Other dtypes are never weights of these models.
                _ => continue,
            };
            let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
            let t = Tensor::f_from_data_size(view.data(), &shape, kind).map_err(|e| file_error(path, format!("tensor `{name}`: {e}")))?;
            tensors.insert(name, if kind == Kind::Int64 { t } else { t.to_kind(Kind::Float) });
        }
        Ok(Self { path: path.to_path_buf(), tensors })
    }

    pub fn has(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    pub fn shape(&self, name: &str) -> Result<Vec<i64>, TextError> {
        Ok(self.any(name)?.size())
    }

    fn any(&self, name: &str) -> Result<&Tensor, TextError> {
        self.tensors
            .get(name)
            .ok_or_else(|| file_error(&self.path, format!("has no tensor `{name}`: not the weights this encoder expects")))
    }

    /// Tensor `name`, which must have `shape`.
    pub fn get(&self, name: &str, shape: &[i64]) -> Result<Tensor, TextError> {
        let t = self.any(name)?;
        if t.size() != shape {
            return Err(file_error(&self.path, format!("tensor `{name}` has shape {:?}, expected {shape:?}", t.size())));
        }
        Ok(t.shallow_clone())
    }

    pub fn linear(&self, prefix: &str, outputs: i64, inputs: i64) -> Result<Linear, TextError> {
        Ok(Linear {
            weight: self.get(&format!("{prefix}.weight"), &[outputs, inputs])?,
            bias: self.get(&format!("{prefix}.bias"), &[outputs])?,
        })
    }

    pub fn layer_norm(&self, prefix: &str, width: i64, eps: f64) -> Result<LayerNorm, TextError> {
        Ok(LayerNorm {
            weight: self.get(&format!("{prefix}.weight"), &[width])?,
            bias: self.get(&format!("{prefix}.bias"), &[width])?,
            eps,
        })
    }
}

/// The hash of a model's files, shortened, prefixed with the model's name.
pub(crate) fn encoder_id(name: &str, hash: Sha256) -> String {
    let hex: String = hash.finalize().iter().take(8).map(|b| format!("{b:02x}")).collect();
    format!("{name}:{hex}")
}

pub(crate) fn hash_file(path: &Path, hash: &mut Sha256) -> Result<(), TextError> {
    hash.update(std::fs::read(path).map_err(|e| file_error(path, e.to_string()))?);
    Ok(())
}

pub(crate) struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.linear(&self.weight, Some(&self.bias))
    }
}

pub(crate) struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.layer_norm([self.weight.size()[0]], Some(&self.weight), Some(&self.bias), self.eps, false)
    }
}

/// Multi-head scaled dot-product attention over `[n, len, width]` inputs
/// already projected to q, k, v; `bias` is added to the scores (`[n or 1, 1,
/// len or 1, len]`: padding or causal masks).
pub(crate) fn attention(q: &Tensor, k: &Tensor, v: &Tensor, heads: i64, bias: &Tensor) -> Tensor {
    let (n, len, width) = q.size3().expect("[n, len, width]");
    let split = |t: &Tensor| t.view([n, len, heads, width / heads]).transpose(1, 2);
    let (q, k, v) = (split(q), split(k), split(v));
    let scores = q.matmul(&k.transpose(-1, -2)) / ((width / heads) as f64).sqrt() + bias;
    scores.softmax(-1, Kind::Float).matmul(&v).transpose(1, 2).reshape([n, len, width])
}
