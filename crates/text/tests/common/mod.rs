//! Shared by the text crate's tests: a tiny random CLIP text encoder in
//! OpenAI's layout, with a word-level tokenizer.json, written to a folder.
#![allow(dead_code)] // each test binary uses its own part

use std::path::{Path, PathBuf};
use tch::{Kind, Tensor};

/// Words of the tiny CLIP's vocabulary; end-of-text is the highest id, as in CLIP's BPE.
pub const WORDS: &[&str] = &[
    "<unk>",
    "open",
    "the",
    "door",
    "pull",
    "close",
    "drawer",
    "pick",
    "up",
    "red",
    "cup",
    ",",
    "please",
    "<|startoftext|>",
    "<|endoftext|>",
];
pub const WIDTH: i64 = 128;
pub const LAYERS: i64 = 2;
pub const CONTEXT: i64 = 16;
pub const EMBED: i64 = 32;

pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vpdd-text-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Writes `clip.safetensors` and `tokenizer.json` into `dir`; returns the weights' path.
pub fn write_tiny_clip(dir: &Path, seed: i64) -> PathBuf {
    tch::manual_seed(seed);
    let r = |shape: &[i64], scale: f64| Tensor::randn(shape, (Kind::Float, tch::Device::Cpu)) * scale;
    let v = WORDS.len() as i64;
    let mut t: Vec<(String, Tensor)> = vec![
        ("token_embedding.weight".into(), r(&[v, WIDTH], 0.5)),
        ("positional_embedding".into(), r(&[CONTEXT, WIDTH], 0.1)),
        ("ln_final.weight".into(), r(&[WIDTH], 0.1) + 1.0),
        ("ln_final.bias".into(), r(&[WIDTH], 0.1)),
        ("text_projection".into(), r(&[WIDTH, EMBED], 0.1)),
        // a whole CLIP checkpoint also holds the image tower: ignored
        ("visual.proj".into(), r(&[4, 4], 1.0)),
    ];
    for i in 0..LAYERS {
        let p = format!("transformer.resblocks.{i}");
        for (name, shape, scale, shift) in [
            ("ln_1.weight", vec![WIDTH], 0.1, 1.0),
            ("ln_1.bias", vec![WIDTH], 0.1, 0.0),
            ("attn.in_proj_weight", vec![3 * WIDTH, WIDTH], 0.09, 0.0),
            ("attn.in_proj_bias", vec![3 * WIDTH], 0.02, 0.0),
            ("attn.out_proj.weight", vec![WIDTH, WIDTH], 0.09, 0.0),
            ("attn.out_proj.bias", vec![WIDTH], 0.02, 0.0),
            ("ln_2.weight", vec![WIDTH], 0.1, 1.0),
            ("ln_2.bias", vec![WIDTH], 0.1, 0.0),
            ("mlp.c_fc.weight", vec![4 * WIDTH, WIDTH], 0.09, 0.0),
            ("mlp.c_fc.bias", vec![4 * WIDTH], 0.02, 0.0),
            ("mlp.c_proj.weight", vec![WIDTH, 4 * WIDTH], 0.045, 0.0),
            ("mlp.c_proj.bias", vec![WIDTH], 0.02, 0.0),
        ] {
            t.push((format!("{p}.{name}"), r(&shape, scale) + shift));
        }
    }
    let weights = dir.join("clip.safetensors");
    Tensor::write_safetensors(&t, &weights).unwrap();
    std::fs::write(dir.join("tokenizer.json"), tokenizer_json().to_string()).unwrap();
    weights
}

fn tokenizer_json() -> serde_json::Value {
    let vocab: serde_json::Map<String, serde_json::Value> = WORDS.iter().enumerate().map(|(i, w)| (w.to_string(), i.into())).collect();
    let special = |w: &str| serde_json::json!({ "id": w, "ids": [WORDS.iter().position(|x| *x == w).unwrap()], "tokens": [w] });
    let sot = serde_json::json!({ "SpecialToken": { "id": "<|startoftext|>", "type_id": 0 } });
    let eot = serde_json::json!({ "SpecialToken": { "id": "<|endoftext|>", "type_id": 0 } });
    serde_json::json!({
        "version": "1.0",
        "truncation": null,
        // asks for padding, which the encoder must turn off (it masks instead)
        "padding": { "strategy": { "Fixed": 16 }, "direction": "Right", "pad_to_multiple_of": null, "pad_id": 0, "pad_type_id": 0, "pad_token": "<unk>" },
        "added_tokens": [],
        "normalizer": null,
        "pre_tokenizer": { "type": "Whitespace" },
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [sot, { "Sequence": { "id": "A", "type_id": 0 } }, eot],
            "pair": [sot, { "Sequence": { "id": "A", "type_id": 0 } }, eot, { "Sequence": { "id": "B", "type_id": 0 } }, eot],
            "special_tokens": { "<|startoftext|>": special("<|startoftext|>"), "<|endoftext|>": special("<|endoftext|>") }
        },
        "decoder": null,
        "model": { "type": "WordLevel", "vocab": vocab, "unk_token": "<unk>" }
    })
}

/// The project virtualenv's Python (scripts/setup.sh makes it).
pub fn python() -> PathBuf {
    vpdd_data::locate::in_project_venv("bin/python").expect("no .venv/bin/python: run scripts/setup.sh")
}

/// Embeddings from the numpy reference (`tests/reference.py`).
pub fn reference(args: &[&str]) -> Vec<Vec<f32>> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/reference.py");
    let out = std::process::Command::new(python()).arg(script).args(args).output().unwrap();
    assert!(out.status.success(), "reference.py: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

pub fn max_abs_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    assert_eq!((a.len(), a[0].len()), (b.len(), b[0].len()));
    a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}
