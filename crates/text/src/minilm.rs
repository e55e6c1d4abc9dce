//! The MiniLM sentence encoder (all-MiniLM-L6-v2): a 6-layer BERT, mean
//! pooling over the real tokens, L2 normalisation, as its model card does.
//!
//! Files (a folder): `model.safetensors` (HuggingFace `BertModel` names
//! without a `bert.` prefix), `tokenizer.json`, `config.json`.

use crate::{attention, encoder_id, file_error, hash_file, LayerNorm, Linear, TextError, Tokenizer, Tokens, Weights};
use sha2::{Digest, Sha256};
use std::path::Path;
use tch::{Kind, Tensor};

pub const NAME: &str = "minilm-l6-v2";

pub struct MiniLm {
    pub(crate) tokenizer: Tokenizer,
    pub(crate) id: String,
    word: Tensor,
    position: Tensor,
    token_type: Tensor,
    embed_norm: LayerNorm,
    layers: Vec<BertLayer>,
    heads: i64,
    hidden: i64,
}

struct BertLayer {
    query: Linear,
    key: Linear,
    value: Linear,
    attn_out: Linear,
    attn_norm: LayerNorm,
    intermediate: Linear,
    output: Linear,
    out_norm: LayerNorm,
}

/// The fields of a HuggingFace BERT config.json that the forward needs.
#[derive(serde::Deserialize)]
struct BertConfig {
    hidden_size: i64,
    num_attention_heads: i64,
    num_hidden_layers: usize,
    intermediate_size: i64,
    layer_norm_eps: f64,
    max_position_embeddings: i64,
    hidden_act: String,
}

impl MiniLm {
    pub fn load(dir: &Path) -> Result<Self, TextError> {
        let config_path = dir.join("config.json");
        let text =
            std::fs::read_to_string(&config_path).map_err(|e| file_error(&config_path, format!("cannot read the MiniLM config: {e}")))?;
        let c: BertConfig = serde_json::from_str(&text).map_err(|e| file_error(&config_path, format!("not a BERT config.json: {e}")))?;
        if c.hidden_act != "gelu" || c.hidden_size % c.num_attention_heads != 0 {
            return Err(file_error(
                &config_path,
                format!("unsupported BERT ({} activation, {} wide, {} heads)", c.hidden_act, c.hidden_size, c.num_attention_heads),
            ));
        }
        let mut hash = Sha256::new();
        let w = Weights::load(&dir.join("model.safetensors"), &mut hash)?;
        let tokenizer_path = dir.join("tokenizer.json");
        hash_file(&tokenizer_path, &mut hash)?;
        let tokenizer = Tokenizer::load(&tokenizer_path, c.max_position_embeddings as usize)?;
        let (d, eps) = (c.hidden_size, c.layer_norm_eps);
        let vocab = w.shape("embeddings.word_embeddings.weight")?[0];
        let layers = (0..c.num_hidden_layers)
            .map(|i| {
                let p = format!("encoder.layer.{i}");
                Ok(BertLayer {
                    query: w.linear(&format!("{p}.attention.self.query"), d, d)?,
                    key: w.linear(&format!("{p}.attention.self.key"), d, d)?,
                    value: w.linear(&format!("{p}.attention.self.value"), d, d)?,
                    attn_out: w.linear(&format!("{p}.attention.output.dense"), d, d)?,
                    attn_norm: w.layer_norm(&format!("{p}.attention.output.LayerNorm"), d, eps)?,
                    intermediate: w.linear(&format!("{p}.intermediate.dense"), c.intermediate_size, d)?,
                    output: w.linear(&format!("{p}.output.dense"), d, c.intermediate_size)?,
                    out_norm: w.layer_norm(&format!("{p}.output.LayerNorm"), d, eps)?,
                })
            })
            .collect::<Result<Vec<_>, TextError>>()?;
        Ok(Self {
            tokenizer,
            id: encoder_id(NAME, hash),
            word: w.get("embeddings.word_embeddings.weight", &[vocab, d])?,
            position: w.get("embeddings.position_embeddings.weight", &[c.max_position_embeddings, d])?,
            token_type: w.get("embeddings.token_type_embeddings.weight", &[w.shape("embeddings.token_type_embeddings.weight")?[0], d])?,
            embed_norm: w.layer_norm("embeddings.LayerNorm", d, eps)?,
            layers,
            heads: c.num_attention_heads,
            hidden: d,
        })
    }

    pub fn dim(&self) -> usize {
        self.hidden as usize
    }

    /// Unit-length sentence embeddings `[n, hidden]`.
    pub(crate) fn forward(&self, t: &Tokens) -> Tensor {
        let len = t.ids.size()[1];
        // Single-sentence inputs: every token has type 0.
        let x = Tensor::embedding(&self.word, &t.ids, -1, false, false) + self.position.narrow(0, 0, len) + self.token_type.get(0);
        let mut x = self.embed_norm.forward(&x);
        // Padding positions get -1e9 before the softmax, i.e. weight 0.
        let bias = ((&t.mask - 1.0) * 1e9).view([-1, 1, 1, len]);
        for l in &self.layers {
            let ctx = attention(&l.query.forward(&x), &l.key.forward(&x), &l.value.forward(&x), self.heads, &bias);
            x = l.attn_norm.forward(&(&x + l.attn_out.forward(&ctx)));
            let h = l.intermediate.forward(&x).gelu("none");
            x = l.out_norm.forward(&(&x + l.output.forward(&h)));
        }
        let mask = t.mask.unsqueeze(-1);
        let pooled = (x * &mask).sum_dim_intlist([1i64].as_slice(), false, Kind::Float)
            / mask.sum_dim_intlist([1i64].as_slice(), false, Kind::Float).clamp_min(1e-9);
        &pooled / pooled.norm_scalaropt_dim(2, [1], true).clamp_min(1e-12)
    }
}
