//! CLIP's text encoder (Radford et al. 2021), the one the paper conditions on,
//! read from a state dict in OpenAI's layout saved as safetensors (a whole
//! CLIP checkpoint works too: the `visual.*` tensors are ignored).
//!
//! Tensors: `token_embedding.weight [vocab, width]`, `positional_embedding
//! [context, width]`, `transformer.resblocks.N.{ln_1, attn.in_proj_weight,
//! attn.in_proj_bias, attn.out_proj, ln_2, mlp.c_fc, mlp.c_proj}`,
//! `ln_final`, `text_projection [width, embed]`. As in OpenAI's code: heads =
//! width / 64, causal attention, QuickGELU, LayerNorm eps 1e-5, and the
//! embedding is the final state at the end-of-text token (the highest id in
//! the sequence) times the projection, not normalised.
//!
//! The tokenizer is a HuggingFace tokenizer.json (CLIP's BPE, e.g. the one
//! published with `openai/clip-vit-base-patch32`), which must add the
//! start- and end-of-text tokens itself.

use crate::{attention, encoder_id, file_error, hash_file, LayerNorm, Linear, TextError, Tokenizer, Tokens, Weights};
use sha2::{Digest, Sha256};
use std::path::Path;
use tch::{Kind, Tensor};

pub const NAME: &str = "clip-text";
const HEAD_WIDTH: i64 = 64;
const EPS: f64 = 1e-5;

pub struct ClipText {
    pub(crate) tokenizer: Tokenizer,
    pub(crate) id: String,
    token: Tensor,
    position: Tensor,
    blocks: Vec<Block>,
    final_norm: LayerNorm,
    projection: Tensor,
    heads: i64,
}

struct Block {
    norm1: LayerNorm,
    in_proj: Linear,
    out_proj: Linear,
    norm2: LayerNorm,
    fc: Linear,
    proj: Linear,
}

impl ClipText {
    pub fn load(weights: &Path, tokenizer: &Path) -> Result<Self, TextError> {
        let mut hash = Sha256::new();
        let w = Weights::load(weights, &mut hash)?;
        hash_file(tokenizer, &mut hash).map_err(|_| file_error(tokenizer, "no CLIP tokenizer here (give one with --clip-tokenizer)"))?;
        let [vocab, width] = w.shape("token_embedding.weight")?[..] else {
            return Err(file_error(weights, "`token_embedding.weight` is not a matrix"));
        };
        let context = w.shape("positional_embedding")?[0];
        let embed = w.shape("text_projection")?.get(1).copied().ok_or_else(|| file_error(weights, "`text_projection` is not a matrix"))?;
        if width % HEAD_WIDTH != 0 {
            return Err(file_error(weights, format!("width {width} is not a multiple of CLIP's head width {HEAD_WIDTH}")));
        }
        let layers = (0..).take_while(|i| w.has(&format!("transformer.resblocks.{i}.ln_1.weight"))).count();
        if layers == 0 {
            return Err(file_error(weights, "has no `transformer.resblocks.0.*`: not a CLIP text encoder in OpenAI's layout"));
        }
        let blocks = (0..layers)
            .map(|i| {
                let p = format!("transformer.resblocks.{i}");
                Ok(Block {
                    norm1: w.layer_norm(&format!("{p}.ln_1"), width, EPS)?,
                    in_proj: Linear {
                        weight: w.get(&format!("{p}.attn.in_proj_weight"), &[3 * width, width])?,
                        bias: w.get(&format!("{p}.attn.in_proj_bias"), &[3 * width])?,
                    },
                    out_proj: w.linear(&format!("{p}.attn.out_proj"), width, width)?,
                    norm2: w.layer_norm(&format!("{p}.ln_2"), width, EPS)?,
                    fc: w.linear(&format!("{p}.mlp.c_fc"), 4 * width, width)?,
                    proj: w.linear(&format!("{p}.mlp.c_proj"), width, 4 * width)?,
                })
            })
            .collect::<Result<Vec<_>, TextError>>()?;
        Ok(Self {
            tokenizer: Tokenizer::load(tokenizer, context as usize)?,
            id: encoder_id(NAME, hash),
            token: w.get("token_embedding.weight", &[vocab, width])?,
            position: w.get("positional_embedding", &[context, width])?,
            blocks,
            final_norm: w.layer_norm("ln_final", width, EPS)?,
            projection: w.get("text_projection", &[width, embed])?,
            heads: width / HEAD_WIDTH,
        })
    }

    pub fn dim(&self) -> usize {
        self.projection.size()[1] as usize
    }

    /// `[n, embed]`.
    pub(crate) fn forward(&self, t: &Tokens) -> Tensor {
        let len = t.ids.size()[1];
        let mut x = Tensor::embedding(&self.token, &t.ids, -1, false, false) + self.position.narrow(0, 0, len);
        // Causal: a position sees itself and earlier ones, so the padding
        // after a text's end-of-text token never reaches it.
        let causal = Tensor::full([len, len], f64::NEG_INFINITY, (Kind::Float, tch::Device::Cpu)).triu(1).view([1, 1, len, len]);
        for b in &self.blocks {
            let qkv = b.in_proj.forward(&b.norm1.forward(&x)).chunk(3, -1);
            x = &x + b.out_proj.forward(&attention(&qkv[0], &qkv[1], &qkv[2], self.heads, &causal));
            let h = b.fc.forward(&b.norm2.forward(&x));
            x = &x + b.proj.forward(&(&h * (&h * 1.702).sigmoid()));
        }
        let x = self.final_norm.forward(&x);
        let eot: Vec<i64> = (0..t.lengths.len() as i64)
            .map(|i| {
                let real = t.ids.get(i).narrow(0, 0, t.lengths[i as usize] as i64);
                real.argmax(0, false).int64_value(&[])
            })
            .collect();
        let rows = Tensor::arange(eot.len() as i64, (Kind::Int64, tch::Device::Cpu));
        x.index(&[Some(rows), Some(Tensor::from_slice(&eot))]).matmul(&self.projection)
    }
}
