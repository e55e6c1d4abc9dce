//! Damaged copies of a file, for the bad-input tests of every format vpdd
//! reads (datasets here, checkpoints in the training crate): a reader must
//! answer each with one clear error, and leave the file as it found it.

/// `(what, bytes)`: `bytes` truncated at several offsets, and with one byte
/// flipped at several places in its first `header` bytes (where a format
/// keeps its structure; a flip in a tensor's payload cannot be told from data).
pub fn damaged_copies(bytes: &[u8], header: usize) -> Vec<(String, Vec<u8>)> {
    let n = bytes.len();
    let mut out: Vec<(String, Vec<u8>)> = Vec::new();
    for cut in [0, 1, 7, 8, n / 4, n / 2, n.saturating_sub(1)] {
        if cut < n && !out.iter().any(|(_, b)| b.len() == cut) {
            out.push((format!("truncated to {cut} of {n} bytes"), bytes[..cut].to_vec()));
        }
    }
    let header = header.min(n);
    let mut flipped = Vec::new();
    for at in [0, 3, 8, 9, header / 2, header.saturating_sub(2)] {
        if at < header && !flipped.contains(&at) {
            flipped.push(at);
            let mut b = bytes.to_vec();
            b[at] ^= 0x5a;
            out.push((format!("byte {at} of the header flipped"), b));
        }
    }
    out
}

/// The length of a safetensors file's header: its 8-byte size and the JSON.
pub fn safetensors_header_len(bytes: &[u8]) -> usize {
    8 + u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize
}
