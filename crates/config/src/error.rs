use thiserror::Error;

/// Every variant renders as one line that names the file and the key.
#[derive(Debug, Error, PartialEq)]
pub enum ConfigError {
    #[error("config {origin}: {reason}")]
    Io { origin: String, reason: String },
    #[error("unknown preset `{name}` (known: {known})")]
    UnknownPreset { name: String, known: String },
    #[error("config {origin}: line {line}: {key}: {reason}")]
    Parse { origin: String, line: usize, key: String, reason: String },
    #[error("config {origin}: {key}: {reason}")]
    Invalid { origin: String, key: String, reason: String },
}

impl ConfigError {
    pub(crate) fn from_toml(origin: &str, text: &str, err: &toml::de::Error, path: Option<String>) -> Self {
        let line = err.span().map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1).unwrap_or(0);
        let reason = err.message().lines().next().unwrap_or("").trim().to_string();
        let key = match path {
            Some(p) if p != "." && !p.is_empty() => p,
            _ => err.span().map(|s| key_at(text, s.start)).unwrap_or_else(|| "?".into()),
        };
        ConfigError::Parse { origin: origin.to_string(), line, key, reason }
    }
}

/// The `section.key` whose line holds byte `offset`, for errors the TOML
/// parser reports before any key is known.
fn key_at(text: &str, offset: usize) -> String {
    let mut section = String::new();
    let mut key = String::new();
    let mut pos = 0;
    for line in text.split_inclusive('\n') {
        let trimmed = line.trim();
        if trimmed.starts_with('[') {
            section = trimmed.trim_matches(|c| c == '[' || c == ']').to_string();
        }
        if pos + line.len() > offset {
            key = trimmed.split('=').next().unwrap_or("").trim().to_string();
            break;
        }
        pos += line.len();
    }
    if section.is_empty() {
        key
    } else {
        format!("{section}.{key}")
    }
}
