//! What the tests against PyTorch references (python/*_reference.py) share:
//! scratch folders, the project's Python, and comparisons of raw f32 outputs.
#![allow(dead_code)] // each test binary uses its own subset

use std::path::{Path, PathBuf};
use std::process::Command;

pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vpdd-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn python() -> PathBuf {
    vpdd_data::locate::in_project_venv("bin/python").expect("the project's .venv (bash scripts/setup.sh)")
}

pub fn script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../python").join(name)
}

pub fn run(args: &[&str]) -> std::process::Output {
    Command::new(python()).args(args).output().unwrap()
}

pub fn arg(p: &Path) -> &str {
    p.to_str().unwrap()
}

pub fn run_ok(args: &[&str]) {
    let out = run(args);
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

pub fn read_f32(path: &Path) -> Vec<f32> {
    std::fs::read(path).unwrap().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect()
}

/// Max |a − b| relative to max |b|.
pub fn relative_error(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}
