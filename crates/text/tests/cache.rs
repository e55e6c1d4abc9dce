//! Instruction embeddings cached in a dataset folder, per encoder.

mod common;

use common::*;
use vpdd_data::{DatasetSpec, Episode, EpisodeWriter};
use vpdd_text::cache::{CACHE_FILE, CACHE_INFO};
use vpdd_text::{embed_instructions, embed_instructions_with_status, CacheUse, EncoderChoice, TextEncoder};

fn clip(dir: &std::path::Path, seed: i64) -> TextEncoder {
    let weights = write_tiny_clip(dir, seed);
    TextEncoder::from_config_or_default(&EncoderChoice { clip_weights: Some(weights), ..Default::default() }).unwrap()
}

#[test]
fn embeddings_are_cached_per_encoder_and_recomputed_for_another() {
    let root = tmp("cache");
    let ds = root.join("ds");
    let spec = DatasetSpec {
        producer: "t".into(),
        frame_size: 2,
        camera: "c".into(),
        cameras: vec![],
        tasks: vec!["a".into()],
        action_dims: 0,
        proprio_dims: 0,
        settings: serde_json::json!({}),
    };
    let mut w = EpisodeWriter::create_or_resume(&ds, spec).unwrap();
    for instruction in ["open the door", "close the drawer", "open the door"] {
        w.push(Episode { task: "a".into(), instruction: instruction.into(), frames: vec![0; 12 * 2], ..Default::default() }).unwrap();
    }
    w.finish().unwrap();

    let (a, b) = (root.join("a"), root.join("b"));
    std::fs::create_dir_all(&a).unwrap();
    std::fs::create_dir_all(&b).unwrap();
    let enc = clip(&a, 1);
    let (map, used) = embed_instructions_with_status(&ds, &enc).unwrap();
    assert_eq!(used, CacheUse::Written { replaced: None });
    assert_eq!(map.keys().collect::<Vec<_>>(), ["close the drawer", "open the door"]);
    let direct = Vec::<Vec<f32>>::try_from(&enc.embed(&["close the drawer"]).unwrap()).unwrap();
    let diff = max_abs_diff(&direct, &[map["close the drawer"].clone()]);
    assert!(diff < 1e-5, "{diff}");
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(ds.join(CACHE_INFO)).unwrap()).unwrap();
    assert_eq!(info["encoder"], enc.id());

    let (again, used) = embed_instructions_with_status(&ds, &enc).unwrap();
    assert_eq!(used, CacheUse::Reused);
    assert_eq!(again, map);

    let other = clip(&b, 2);
    let (theirs, used) = embed_instructions_with_status(&ds, &other).unwrap();
    match used {
        CacheUse::Written { replaced: Some(why) } => assert!(why.contains(enc.id()) && why.contains(other.id()), "{why}"),
        u => panic!("a cache by another encoder was not replaced: {u:?}"),
    }
    assert_ne!(theirs, map);
    assert_eq!(embed_instructions(&ds, &other).unwrap(), theirs);

    std::fs::write(ds.join(CACHE_FILE), "garbage").unwrap();
    let (_, used) = embed_instructions_with_status(&ds, &other).unwrap();
    assert!(matches!(used, CacheUse::Written { replaced: Some(_) }), "{used:?}");
    let e = embed_instructions(&root.join("nothing"), &other).unwrap_err().to_string();
    assert!(e.contains("nothing"), "{e}");
    std::fs::remove_dir_all(root).unwrap();
}
