//! Configs made of layers: a file that starts from a `base` (a preset or
//! another file) and gives only what differs, and `--set section.key=value`
//! edits on top. Layers are merged as TOML tables before the one typed parse,
//! so a merged config is validated exactly like a whole file.

use crate::{Config, ConfigError, PRESETS};
use std::path::Path;
use toml::{Table, Value};

/// How many `base` links a config may follow; more is taken for a cycle.
const MAX_BASE_DEPTH: usize = 8;

/// One `--set section.key=value` edit.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    /// The dotted key, `finetune.steps`.
    pub key: String,
    pub value: Value,
}

impl std::str::FromStr for Override {
    type Err = String;

    /// `section.key=value`; the value is read as TOML (`3`, `1e-4`, `true`,
    /// `"x"`, `[1, 2]`), and a bare word that is not TOML as a string.
    fn from_str(s: &str) -> Result<Self, String> {
        let (key, raw) = s.split_once('=').ok_or_else(|| format!("`{s}`: expected section.key=value"))?;
        let key = key.trim();
        if key.is_empty() || key.split('.').any(|part| part.trim().is_empty()) {
            return Err(format!("`{s}`: the key must be section.key (non-empty parts joined by dots)"));
        }
        let raw = raw.trim();
        let value = match toml::from_str::<Table>(&format!("v = {raw}")) {
            Ok(mut t) => t.remove("v").expect("parsed `v = …`"),
            Err(_) => Value::String(raw.to_string()),
        };
        Ok(Override { key: key.to_string(), value })
    }
}

impl std::fmt::Display for Override {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}={}", self.key, self.value)
    }
}

/// `over` laid on `into`: tables merge key by key, anything else replaces.
fn merge(into: &mut Table, over: Table) {
    for (k, v) in over {
        match (into.get_mut(&k), v) {
            (Some(Value::Table(a)), Value::Table(b)) => merge(a, b),
            (_, v) => {
                into.insert(k, v);
            }
        }
    }
}

/// Sets `o.key` in `table`, creating sections on the way (an unknown one is
/// then refused by the typed parse, naming it).
fn apply(table: &mut Table, o: &Override, origin: &str) -> Result<(), ConfigError> {
    let parts: Vec<&str> = o.key.split('.').map(str::trim).collect();
    let (last, sections) = parts.split_last().expect("a key has at least one part");
    let mut at = table;
    for (i, s) in sections.iter().enumerate() {
        let entry = at.entry(s.to_string()).or_insert_with(|| Value::Table(Table::new()));
        at = match entry {
            Value::Table(t) => t,
            _ => {
                return Err(ConfigError::Invalid {
                    origin: origin.to_string(),
                    key: parts[..=i].join("."),
                    reason: format!("is a value, not a section, so `--set {o}` cannot set a key inside it"),
                })
            }
        };
    }
    at.insert(last.to_string(), o.value.clone());
    Ok(())
}

fn parse_table(text: &str, origin: &str) -> Result<Table, ConfigError> {
    text.parse::<Table>().map_err(|e| ConfigError::from_toml(origin, text, &e, None))
}

/// The table of `text` with its `base` chain resolved: a name is a file
/// beside `dir` when one exists, else a preset.
fn resolved(text: &str, origin: &str, dir: &Path, depth: usize) -> Result<Table, ConfigError> {
    let mut table = parse_table(text, origin)?;
    let Some(base) = table.remove("base") else { return Ok(table) };
    let invalid = |reason: String| ConfigError::Invalid { origin: origin.to_string(), key: "base".into(), reason };
    let Value::String(name) = base else { return Err(invalid(format!("must be a preset name or a file, not {base}"))) };
    if depth >= MAX_BASE_DEPTH {
        return Err(invalid(format!("`{name}`: more than {MAX_BASE_DEPTH} bases in a chain (a config that is its own base?)")));
    }
    let beside = dir.join(&name);
    let mut under = if beside.is_file() {
        let text = std::fs::read_to_string(&beside)
            .map_err(|e| ConfigError::Io { origin: beside.display().to_string(), reason: e.to_string() })?;
        resolved(&text, &beside.display().to_string(), beside.parent().unwrap_or(Path::new(".")), depth + 1)?
    } else if let Some((_, text)) = PRESETS.iter().find(|(n, _)| *n == name) {
        resolved(text, &format!("preset {name}"), Path::new("."), depth + 1)?
    } else {
        let known: Vec<&str> = PRESETS.iter().map(|(n, _)| *n).collect();
        return Err(invalid(format!("`{name}` is neither a file beside this one nor a preset ({})", known.join(", "))));
    };
    merge(&mut under, table);
    Ok(under)
}

/// Whether `text` is a layered config (it names a `base`), judged by its top-level keys.
pub(crate) fn has_base(text: &str) -> bool {
    text.parse::<Table>().map(|t| t.contains_key("base")).unwrap_or(false)
}

impl Config {
    /// `text` (from `origin`, whose relative `base` names resolve in `dir`)
    /// with its bases merged under it and `sets` applied over it, parsed and validated.
    pub fn from_layers(text: &str, origin: &str, dir: &Path, sets: &[Override]) -> Result<Self, ConfigError> {
        let mut table = resolved(text, origin, dir, 0)?;
        for o in sets {
            apply(&mut table, o, origin)?;
        }
        let merged = toml::to_string(&table).expect("a TOML table serialises");
        // Line numbers of the merged text would point nowhere in the user's
        // files: errors keep the key and the reason.
        Self::from_toml_str(&merged, origin).map_err(|e| match e {
            ConfigError::Parse { origin, key, reason, .. } => ConfigError::Invalid { origin, key, reason },
            other => other,
        })
    }

    /// [`Config::load`] with `sets` applied over the file or preset.
    pub fn load_with(path_or_preset: &str, sets: &[Override]) -> Result<Self, ConfigError> {
        if sets.is_empty() {
            return Self::load(path_or_preset);
        }
        let (text, dir) = Self::text_of(path_or_preset)?;
        let origin = format!("{path_or_preset} with --set {}", sets.iter().map(|s| s.key.as_str()).collect::<Vec<_>>().join(", "));
        Self::from_layers(&text, &origin, &dir, sets)
    }

    /// This config with `sets` applied, validated again.
    pub fn with_overrides(self, sets: &[Override]) -> Result<Self, ConfigError> {
        if sets.is_empty() {
            return Ok(self);
        }
        let origin = format!("`{}` with --set {}", self.name, sets.iter().map(|s| s.key.as_str()).collect::<Vec<_>>().join(", "));
        Self::from_layers(&self.to_toml(), &origin, Path::new("."), sets)
    }
}
