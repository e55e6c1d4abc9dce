//! Captions: a JSON object from video (path relative to the videos folder,
//! file name, or stem) to its instruction.

use super::IngestError;
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Captions (video key → instruction) and the hash of the file.
pub(super) fn read_captions(path: &Path) -> Result<(HashMap<String, String>, String), IngestError> {
    let err = |reason: String| IngestError::Captions { path: path.display().to_string(), reason };
    let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
    let map: BTreeMap<String, String> =
        serde_json::from_slice(&bytes).map_err(|e| err(format!("not a JSON object of video → sentence: {e}")))?;
    if let Some((k, _)) = map.iter().find(|(_, v)| v.trim().is_empty()) {
        return Err(err(format!("the caption of `{k}` is empty")));
    }
    Ok((map.into_iter().collect(), sha256_hex(&bytes)))
}

/// The keys a caption may use for `video`: its path relative to the videos
/// folder (with `/`), its file name, its stem.
pub(super) fn caption_keys(root: &Path, video: &Path) -> [String; 3] {
    let rel = video.strip_prefix(root).unwrap_or(video);
    let rel = rel.components().map(|c| c.as_os_str().to_string_lossy()).collect::<Vec<_>>().join("/");
    let name = video.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let stem = video.file_stem().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    [rel, name, stem]
}

pub(super) fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}
