//! Instruction embeddings cached inside a dataset folder.
//!
//! - `instructions.safetensors`: `embeddings` f32 `[n, dim]`, row i the i-th
//!   distinct instruction in sorted order; its metadata names the encoder and
//!   lists the instructions, so the file alone is self-consistent;
//! - `instructions.json`: the same encoder id, dim and instruction list, for
//!   people and tools.
//!
//! Both are written atomically (safetensors first). A cache made by another
//! encoder, or for other instructions, is never used: it is recomputed and
//! replaced.

use crate::{file_error, TextEncoder, TextError};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;
use vpdd_data::{atomic, EpisodeDataset};

pub const CACHE_FILE: &str = "instructions.safetensors";
pub const CACHE_INFO: &str = "instructions.json";

/// What [`embed_instructions_with_status`] did with the cache.
#[derive(Debug, Clone, PartialEq)]
pub enum CacheUse {
    /// Read: it was made by this encoder for these instructions.
    Reused,
    /// Computed and written; `replaced` says why an existing cache was not used.
    Written { replaced: Option<String> },
}

/// Every distinct instruction of the dataset in `dataset_dir`, embedded by
/// `encoder`, through the dataset's cache.
pub fn embed_instructions(dataset_dir: &Path, encoder: &TextEncoder) -> Result<BTreeMap<String, Vec<f32>>, TextError> {
    Ok(embed_instructions_with_status(dataset_dir, encoder)?.0)
}

pub fn embed_instructions_with_status(
    dataset_dir: &Path,
    encoder: &TextEncoder,
) -> Result<(BTreeMap<String, Vec<f32>>, CacheUse), TextError> {
    let ds = EpisodeDataset::open(dataset_dir).map_err(|e| TextError::Encoder(e.to_string()))?;
    let instructions: Vec<String> = ds.meta.episodes.iter().map(|e| e.instruction.clone()).collect::<BTreeSet<_>>().into_iter().collect();
    let path = dataset_dir.join(CACHE_FILE);
    let replaced = match read_cache(&path, encoder.id()) {
        Ok(Some((cached, rows))) if cached == instructions => {
            return Ok((cached.into_iter().zip(rows).collect(), CacheUse::Reused));
        }
        Ok(Some(_)) => Some("it holds other instructions".to_string()),
        Ok(None) => None,
        Err(why) => Some(why),
    };
    let texts: Vec<&str> = instructions.iter().map(String::as_str).collect();
    let embeddings = encoder.embed(&texts)?;
    let dim = encoder.dim();
    let flat = Vec::<f32>::try_from(embeddings.flatten(0, -1)).map_err(|e| TextError::Encoder(e.to_string()))?;
    write_cache(dataset_dir, encoder.id(), dim, &instructions, &flat)?;
    let rows = flat.chunks(dim.max(1)).map(<[f32]>::to_vec);
    Ok((instructions.into_iter().zip(rows).collect(), CacheUse::Written { replaced }))
}

/// The cached instructions and their rows, if `path` exists; an error string
/// says why a cache that exists cannot be used.
fn read_cache(path: &Path, encoder: &str) -> Result<Option<(Vec<String>, Vec<Vec<f32>>)>, String> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e.to_string()),
    };
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| format!("unreadable ({e:?})"))?;
    let meta: HashMap<String, String> = header.metadata().clone().unwrap_or_default();
    let made_by = meta.get("encoder").map(String::as_str).unwrap_or("an unknown encoder");
    if made_by != encoder {
        return Err(format!("it was made by {made_by}, not {encoder}"));
    }
    let instructions: Vec<String> = serde_json::from_str(meta.get("instructions").map(String::as_str).unwrap_or(""))
        .map_err(|e| format!("its instruction list is unreadable ({e})"))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| format!("unreadable ({e:?})"))?;
    let t = st.tensor("embeddings").map_err(|e| format!("no embeddings ({e:?})"))?;
    let &[n, dim] = t.shape() else { return Err("embeddings are not a matrix".into()) };
    if t.dtype() != Dtype::F32 || n != instructions.len() {
        return Err(format!("{n} f32 rows for {} instructions", instructions.len()));
    }
    let values: Vec<f32> = t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    Ok(Some((instructions, values.chunks(dim.max(1)).map(<[f32]>::to_vec).collect())))
}

fn write_cache(dir: &Path, encoder: &str, dim: usize, instructions: &[String], flat: &[f32]) -> Result<(), TextError> {
    let list = serde_json::to_string(instructions).expect("strings serialise");
    let metadata = HashMap::from([("encoder".to_string(), encoder.to_string()), ("instructions".to_string(), list)]);
    let bytes: Vec<u8> = flat.iter().flat_map(|v| v.to_le_bytes()).collect();
    let view = TensorView::new(Dtype::F32, vec![instructions.len(), dim], &bytes).expect("embedding shape");
    let path = dir.join(CACHE_FILE);
    let st = safetensors::tensor::serialize([("embeddings", view)], &Some(metadata)).map_err(|e| file_error(&path, format!("{e:?}")))?;
    atomic::write(&path, &st).map_err(|e| file_error(&path, e.to_string()))?;
    let info = dir.join(CACHE_INFO);
    let json = serde_json::json!({ "encoder": encoder, "dim": dim, "instructions": instructions, "embeddings": CACHE_FILE });
    atomic::write(&info, &serde_json::to_vec_pretty(&json).expect("json")).map_err(|e| file_error(&info, e.to_string()))
}
