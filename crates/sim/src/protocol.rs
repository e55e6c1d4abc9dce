//! Framing of the replies: a JSON header line, then `frame_bytes` raw bytes.

use serde_json::Value;
use std::io::BufRead;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum SimError {
    #[error("simulator: could not start `{program}`: {reason}")]
    Spawn { program: String, reason: String },
    #[error("simulator process exited{}{}", .status.as_ref().map(|s| format!(" ({s})")).unwrap_or_default(), stderr_tail(.stderr))]
    Died { status: Option<String>, stderr: String },
    #[error("simulator gave no reply within {seconds} s to `{cmd}`{}", stderr_tail(.stderr))]
    Timeout { cmd: String, seconds: f64, stderr: String },
    #[error("simulator spoke garbage: {reason}{}", stderr_tail(.stderr))]
    Protocol { reason: String, stderr: String },
    #[error("simulator refused `{cmd}`: {error}")]
    Refused { cmd: String, error: String },
}

fn stderr_tail(s: &str) -> String {
    if s.trim().is_empty() {
        String::new()
    } else {
        format!("; its stderr ended with:\n{}", s.trim_end())
    }
}

impl SimError {
    /// The same error with the process's stderr attached.
    pub fn with_stderr(self, tail: String) -> Self {
        match self {
            SimError::Protocol { reason, .. } => SimError::Protocol { reason, stderr: tail },
            SimError::Died { status, .. } => SimError::Died { status, stderr: tail },
            SimError::Timeout { cmd, seconds, .. } => SimError::Timeout { cmd, seconds, stderr: tail },
            e => e,
        }
    }
}

/// One reply: its header and, when the header announced one, the frame.
#[derive(Debug, Clone)]
pub struct Reply {
    pub header: Value,
    pub frame: Option<Vec<u8>>,
}

fn garbage(reason: impl Into<String>) -> SimError {
    SimError::Protocol { reason: reason.into(), stderr: String::new() }
}

/// Reads one reply. End of stream before a header is [`SimError::Died`];
/// a malformed header or a short payload is [`SimError::Protocol`].
pub fn read_reply(r: &mut impl BufRead) -> Result<Reply, SimError> {
    let mut line = Vec::new();
    let n = r.read_until(b'\n', &mut line).map_err(|e| garbage(format!("reading a header: {e}")))?;
    if n == 0 {
        return Err(SimError::Died { status: None, stderr: String::new() });
    }
    if line.last() != Some(&b'\n') {
        return Err(garbage(format!("header cut short after {n} bytes")));
    }
    let header: Value = serde_json::from_slice(&line).map_err(|e| {
        let shown: String = String::from_utf8_lossy(&line).chars().take(120).collect();
        garbage(format!("header is not JSON ({e}): {:?}", shown.trim_end()))
    })?;
    if !header.is_object() || !header.get("ok").is_some_and(Value::is_boolean) {
        return Err(garbage(format!("header has no boolean `ok`: {header}")));
    }
    let frame = match header.get("frame_bytes") {
        None => None,
        Some(v) => {
            let len = v.as_u64().ok_or_else(|| garbage(format!("frame_bytes is not a size: {v}")))? as usize;
            let mut buf = vec![0u8; len];
            let mut got = 0;
            while got < len {
                match r.read(&mut buf[got..]) {
                    Ok(0) => return Err(garbage(format!("frame cut short: {got} of {len} bytes"))),
                    Ok(k) => got += k,
                    Err(e) => return Err(garbage(format!("reading a frame: {e}"))),
                }
            }
            Some(buf)
        }
    };
    Ok(Reply { header, frame })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    #[test]
    fn reads_header_and_frame() {
        let data = b"{\"ok\":true,\"frame_bytes\":3}\nabc{\"ok\":true}\n".to_vec();
        let mut c = Cursor::new(data);
        let r = read_reply(&mut c).unwrap();
        assert_eq!(r.frame.as_deref(), Some(&b"abc"[..]));
        let r = read_reply(&mut c).unwrap();
        assert!(r.frame.is_none() && r.header["ok"] == true);
        assert!(matches!(read_reply(&mut c), Err(SimError::Died { .. })));
    }

    #[test]
    fn short_payload_is_a_protocol_error() {
        let mut c = Cursor::new(b"{\"ok\":true,\"frame_bytes\":10}\nabc".to_vec());
        let e = read_reply(&mut c).unwrap_err().to_string();
        assert!(e.contains("frame cut short: 3 of 10"), "{e}");
    }

    #[test]
    fn bad_json_and_bad_headers_are_protocol_errors() {
        for (input, want) in [
            (&b"hello from a library\n"[..], "not JSON"),
            (b"{\"ok\":true", "cut short"),
            (b"[1,2]\n", "no boolean `ok`"),
            (b"{\"ok\":true,\"frame_bytes\":-1}\n", "not a size"),
        ] {
            let e = read_reply(&mut Cursor::new(input.to_vec())).unwrap_err();
            assert!(matches!(e, SimError::Protocol { .. }), "{e}");
            assert!(e.to_string().contains(want), "{e}");
        }
    }
}
