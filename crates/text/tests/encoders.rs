//! The language encoders against independent numpy forwards of the same
//! weights, and their errors.

mod common;

use common::*;
use std::path::Path;
use vpdd_text::{cosine_similarities, default_minilm_dir, EncoderChoice, TextEncoder};

const SENTENCES: &[&str] = &["open the door", "pull the door open", "close the drawer", "Pick up the red cup, please!"];

fn rows(t: &tch::Tensor) -> Vec<Vec<f32>> {
    Vec::<Vec<f32>>::try_from(t).unwrap()
}

fn minilm() -> TextEncoder {
    TextEncoder::from_config_or_default(&EncoderChoice::default()).expect("the embedded MiniLM (scripts/setup.sh unpacks it)")
}

#[test]
fn minilm_matches_a_numpy_forward_and_ranks_paraphrases_closer() {
    let enc = minilm();
    assert_eq!(enc.dim(), 384);
    assert!(enc.id().starts_with("minilm-l6-v2:"), "{}", enc.id());
    let got = rows(&enc.embed(SENTENCES).unwrap());
    let dir = default_minilm_dir().unwrap();
    let mut args = vec!["minilm", dir.to_str().unwrap()];
    args.extend(SENTENCES);
    let want = reference(&args);
    let diff = max_abs_diff(&got, &want);
    eprintln!("MiniLM: max |rust - numpy| = {diff:.2e}");
    assert!(diff <= 1e-4, "max |rust - numpy| = {diff}");
    for r in &got {
        let norm = r.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "norm {norm}");
    }
    let sim = rows(&cosine_similarities(&enc.embed(SENTENCES).unwrap()));
    assert!(sim[0][1] > sim[0][2] + 0.2, "open the door ~ pull the door open {} vs close the drawer {}", sim[0][1], sim[0][2]);
}

#[test]
fn a_batch_embeds_each_sentence_as_it_would_alone() {
    let enc = minilm();
    let batch = rows(&enc.embed(SENTENCES).unwrap());
    for (i, s) in SENTENCES.iter().enumerate() {
        let alone = rows(&enc.embed(&[s]).unwrap());
        let diff = max_abs_diff(&alone, &batch[i..i + 1]);
        assert!(diff < 1e-5, "{s:?}: padding changed the embedding by {diff}");
    }
    assert_eq!(enc.embed(&[]).unwrap().size(), [0, 384]);
}

#[test]
fn clip_text_matches_a_numpy_forward_on_a_random_checkpoint() {
    let dir = tmp("clip");
    let weights = write_tiny_clip(&dir, 7);
    let enc = TextEncoder::from_config_or_default(&EncoderChoice { clip_weights: Some(weights.clone()), ..Default::default() }).unwrap();
    assert_eq!(enc.dim(), EMBED as usize);
    assert!(enc.id().starts_with("clip-text:"), "{}", enc.id());
    // "mug" is not in the vocabulary: <unk>
    let texts = ["open the door", "pull the door open , please", "pick up the red mug"];
    let got = rows(&enc.embed(&texts).unwrap());
    let tokenizer = dir.join("tokenizer.json");
    let mut args = vec!["clip", weights.to_str().unwrap(), tokenizer.to_str().unwrap()];
    args.extend(texts);
    let diff = max_abs_diff(&got, &reference(&args));
    eprintln!("CLIP: max |rust - numpy| = {diff:.2e}");
    assert!(diff <= 1e-4, "max |rust - numpy| = {diff}");
    let other = write_tiny_clip(&tmp("clip-other"), 8);
    let enc2 = TextEncoder::from_config_or_default(&EncoderChoice { clip_weights: Some(other), ..Default::default() }).unwrap();
    assert_ne!(enc.id(), enc2.id(), "the id follows the weights");
    std::fs::remove_dir_all(dir).unwrap();
}

fn load_error(choice: EncoderChoice) -> String {
    match TextEncoder::from_config_or_default(&choice) {
        Ok(_) => panic!("{choice:?} loaded"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn missing_or_wrong_weights_are_clear_errors_naming_the_file() {
    let dir = tmp("errors");
    let minilm = |d: &Path| EncoderChoice { minilm_dir: Some(d.to_path_buf()), ..Default::default() };
    let e = load_error(minilm(&dir.join("nowhere")));
    assert!(e.contains("nowhere/config.json"), "{e}");
    std::fs::copy(default_minilm_dir().unwrap().join("config.json"), dir.join("config.json")).unwrap();
    let e = load_error(minilm(&dir));
    assert!(e.contains("model.safetensors") && e.contains("cannot read weights"), "{e}");
    std::fs::write(dir.join("model.safetensors"), "these are not weights").unwrap();
    let e = load_error(minilm(&dir));
    assert!(e.contains("model.safetensors") && e.contains("not a safetensors file"), "{e}");

    // MiniLM's config over CLIP weights: wrong tensors
    let weights = write_tiny_clip(&dir, 1);
    std::fs::rename(&weights, dir.join("model.safetensors")).unwrap();
    let e = load_error(minilm(&dir));
    assert!(e.contains("model.safetensors") && e.contains("embeddings.word_embeddings.weight"), "{e}");

    let clip = |w: &Path, t: Option<&Path>| EncoderChoice {
        clip_weights: Some(w.to_path_buf()),
        clip_tokenizer: t.map(Path::to_path_buf),
        ..Default::default()
    };
    let e = load_error(clip(&default_minilm_dir().unwrap().join("model.safetensors"), None));
    assert!(e.contains("model.safetensors") && e.contains("token_embedding.weight"), "{e}");
    let weights = write_tiny_clip(&dir, 1);
    let e = load_error(clip(&weights, Some(&dir.join("no-tokenizer.json"))));
    assert!(e.contains("no-tokenizer.json"), "{e}");
    let e = load_error(clip(&dir.join("absent.safetensors"), None));
    assert!(e.contains("absent.safetensors"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}
