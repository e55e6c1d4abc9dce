use super::*;

fn spec() -> DatasetSpec {
    DatasetSpec {
        producer: "test".into(),
        frame_size: 4,
        camera: "corner2".into(),
        cameras: vec![],
        tasks: vec!["a".into(), "b".into()],
        action_dims: 2,
        proprio_dims: 3,
        settings: serde_json::json!({"noise": 0.0}),
    }
}

fn episode(task: &str, slot: u32, len: usize) -> Episode {
    Episode {
        task: task.into(),
        instruction: format!("do {task}"),
        slot,
        seed: 100 + slot as u64,
        success: true,
        frames: (0..(len + 1) * 4 * 4 * 3).map(|i| (i as u32 * 7 + slot) as u8).collect(),
        actions: (0..len * 2).map(|i| i as f32 * 0.1 - slot as f32).collect(),
        proprio: (0..(len + 1) * 3).map(|i| i as f32 * 0.01 + slot as f32).collect(),
    }
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vpdd-ds-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn round_trip_across_shards() {
    let dir = tmp("rt");
    let mut w = EpisodeWriter::create_or_resume(&dir, spec()).unwrap();
    w.shard_episodes = 2;
    let eps: Vec<Episode> = (0..5).map(|i| episode(if i % 2 == 0 { "a" } else { "b" }, i, 3 + i as usize)).collect();
    for e in &eps {
        w.push(e.clone()).unwrap();
    }
    let meta = w.finish().unwrap();
    assert_eq!(meta.shards, 3);
    let ds = EpisodeDataset::open(&dir).unwrap();
    assert_eq!(ds.len(), 5);
    for (i, e) in eps.iter().enumerate() {
        let v = ds.episode(i).unwrap();
        assert_eq!(v.frames, e.frames, "episode {i} frames");
        assert_eq!(v.actions, e.actions, "episode {i} actions");
        assert_eq!(v.proprio, e.proprio, "episode {i} proprioception, one row per frame");
        assert_eq!(v.record.task, e.task);
        assert_eq!(v.record.seed, e.seed);
    }
    let lo = eps.iter().flat_map(|e| e.actions.iter().step_by(2)).cloned().fold(f32::INFINITY, f32::min);
    assert_eq!(ds.meta.action_bounds[0][0], lo);
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn interrupted_writer_leaves_an_incomplete_dataset_that_resumes() {
    let dir = tmp("resume");
    let mut w = EpisodeWriter::create_or_resume(&dir, spec()).unwrap();
    w.shard_episodes = 1;
    w.push(episode("a", 0, 3)).unwrap();
    w.push(episode("a", 1, 3)).unwrap(); // flushed too
    drop(w); // "killed" before finish
    let e = EpisodeDataset::open(&dir).err().unwrap().to_string();
    assert!(e.contains("incomplete"), "{e}");

    let mut other = spec();
    other.frame_size = 8;
    let e = EpisodeWriter::create_or_resume(&dir, other).err().unwrap().to_string();
    assert!(e.contains("other settings"), "{e}");

    let mut w = EpisodeWriter::create_or_resume(&dir, spec()).unwrap();
    assert_eq!(w.done().len(), 2);
    w.push(episode("b", 0, 2)).unwrap();
    w.finish().unwrap();
    let ds = EpisodeDataset::open(&dir).unwrap();
    assert_eq!(ds.len(), 3);
    assert_eq!(ds.episode(2).unwrap().actions, episode("b", 0, 2).actions);
    let e = EpisodeWriter::create_or_resume(&dir, spec()).err().unwrap().to_string();
    assert!(e.contains("complete dataset"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_spec_without_proprioception_reads_and_writes_as_before_it_existed() {
    let mut s = spec();
    s.proprio_dims = 0;
    let json = serde_json::to_value(&s).unwrap();
    assert!(json.get("proprio_dims").is_none(), "{json}");
    let back: DatasetSpec = serde_json::from_value(json).unwrap();
    assert_eq!(back, s);
}

#[test]
fn bad_folders_and_files_are_clear_errors() {
    let e = EpisodeDataset::open(Path::new("/no/such/dataset")).err().unwrap().to_string();
    assert!(e.contains("/no/such/dataset") && e.contains("no such folder"), "{e}");
    let dir = tmp("bad");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("notes.txt"), "x").unwrap();
    let e = EpisodeWriter::create_or_resume(&dir, spec()).err().unwrap().to_string();
    assert!(e.contains("not empty"), "{e}");
    std::fs::write(dir.join("meta.json"), "{\"schema\": 1, \"oops\": true}").unwrap();
    let e = EpisodeDataset::open(&dir).err().unwrap().to_string();
    assert!(e.contains("not a vpdd dataset meta.json"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();

    // a truncated shard
    let mut w = EpisodeWriter::create_or_resume(&dir, spec()).unwrap();
    w.push(episode("a", 0, 3)).unwrap();
    w.finish().unwrap();
    let shard = dir.join("shard-00000.safetensors");
    let bytes = std::fs::read(&shard).unwrap();
    std::fs::write(&shard, &bytes[..bytes.len() / 2]).unwrap();
    let ds = EpisodeDataset::open(&dir).unwrap();
    let e = ds.episode(0).err().unwrap().to_string();
    assert!(e.contains("shard-00000.safetensors"), "{e}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn episode_that_does_not_fit_the_spec_is_refused() {
    let dir = tmp("fit");
    let mut w = EpisodeWriter::create_or_resume(&dir, spec()).unwrap();
    let mut e = episode("a", 0, 3);
    e.frames.pop();
    assert!(w.push(e).is_err());
    let mut e = episode("a", 0, 3);
    e.proprio.pop();
    let err = w.push(e).unwrap_err().to_string();
    assert!(err.contains("3 proprioceptive dims"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn actionless_episodes_round_trip_and_read_frame_ranges() {
    let dir = tmp("actionless");
    let mut s = spec();
    s.action_dims = 0;
    s.proprio_dims = 0;
    let mut w = EpisodeWriter::create_or_resume(&dir, s).unwrap();
    w.shard_episodes = usize::MAX;
    w.shard_bytes = 2 * 6 * 48; // two 6-frame episodes per shard
                                // frame f of episode e is filled with 10·e + f
    let eps: Vec<Episode> = (0..5u32)
        .map(|e| Episode {
            task: "human".into(),
            slot: e,
            frames: (0..6).flat_map(|f| vec![(10 * e + f) as u8; 48]).collect(),
            ..Default::default()
        })
        .collect();
    for e in &eps {
        w.push(e.clone()).unwrap();
    }
    let mut bad = eps[0].clone();
    bad.frames.truncate(47);
    assert!(w.push(bad).is_err(), "a partial frame is refused");
    assert!(w.push(Episode { actions: vec![1.0], ..eps[0].clone() }).is_err(), "actions in an actionless dataset are refused");
    let meta = w.finish().unwrap();
    assert_eq!(meta.shards, 3);
    assert!(meta.action_bounds.is_empty());
    let ds = EpisodeDataset::open(&dir).unwrap();
    for (i, e) in eps.iter().enumerate() {
        let v = ds.episode(i).unwrap();
        assert_eq!(v.record.length, 5);
        assert_eq!(v.frames, e.frames, "episode {i}");
        assert!(v.actions.is_empty());
        assert_eq!(ds.frames(i, 2, 3).unwrap(), e.frames[2 * 48..5 * 48]);
    }
    let err = ds.frames(1, 4, 3).unwrap_err().to_string();
    assert!(err.contains("has 6 frames"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}

/// Every damaged copy of a shard or of meta.json is refused with one line
/// naming the file, and reading leaves the file as it was.
#[test]
fn every_damaged_dataset_file_is_a_one_line_error_naming_it() {
    use crate::damage::{damaged_copies, safetensors_header_len};
    let dir = tmp("damaged");
    let mut w = EpisodeWriter::create_or_resume(&dir, spec()).unwrap();
    w.push(episode("a", 0, 3)).unwrap();
    w.push(episode("b", 1, 5)).unwrap();
    w.finish().unwrap();
    let read_all = |dir: &Path| -> Result<(), DatasetError> {
        let ds = EpisodeDataset::open(dir)?;
        (0..ds.len()).try_for_each(|i| ds.episode(i).map(|_| ()))
    };
    read_all(&dir).unwrap();
    let shard = dir.join("shard-00000.safetensors");
    let meta = dir.join("meta.json");
    let (shard_bytes, meta_bytes) = (std::fs::read(&shard).unwrap(), std::fs::read(&meta).unwrap());
    // A JSON record is damaged by truncation; a flip inside one of its strings would be a valid other file.
    let cases = [
        (&shard, &shard_bytes, damaged_copies(&shard_bytes, safetensors_header_len(&shard_bytes))),
        (&meta, &meta_bytes, damaged_copies(&meta_bytes, 0)),
    ];
    let mut tried = 0;
    for (file, good, copies) in cases {
        let name = file.file_name().unwrap().to_string_lossy().into_owned();
        for (what, bad) in copies {
            std::fs::write(file, &bad).unwrap();
            let e = read_all(&dir).expect_err(&format!("{name} {what} was read as whole")).to_string();
            assert!(e.contains(&name) && e.lines().count() == 1, "{name} {what}: {e}");
            assert_eq!(std::fs::read(file).unwrap(), bad, "reading {name} changed it");
            tried += 1;
        }
        std::fs::write(file, good).unwrap();
    }
    // a shard of the right layout whose frames have another dtype
    let st = safetensors::SafeTensors::deserialize(&shard_bytes).unwrap();
    let tensors: Vec<(String, safetensors::tensor::TensorView)> = st.tensors();
    let frames = st.tensor("frames").unwrap();
    let as_f32: Vec<u8> = frames.data().iter().flat_map(|&b| (b as f32).to_le_bytes()).collect();
    let mut swapped: Vec<(String, safetensors::tensor::TensorView)> = tensors.into_iter().filter(|(n, _)| n != "frames").collect();
    swapped
        .push(("frames".into(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, frames.shape().to_vec(), &as_f32).unwrap()));
    std::fs::write(&shard, safetensors::serialize(swapped, &None).unwrap()).unwrap();
    let e = read_all(&dir).unwrap_err().to_string();
    assert!(e.contains("shard-00000.safetensors") && e.contains("u8 `frames`"), "{e}");
    tried += 1;
    // a meta.json of another dataset (longer episodes than its shard holds)
    std::fs::write(&shard, &shard_bytes).unwrap();
    let mut m: serde_json::Value = serde_json::from_slice(&meta_bytes).unwrap();
    m["episodes"][1]["length"] = 50.into();
    std::fs::write(&meta, serde_json::to_vec(&m).unwrap()).unwrap();
    let e = read_all(&dir).unwrap_err().to_string();
    assert!(e.contains("shard-00000.safetensors") && e.contains("shorter than meta.json says"), "{e}");
    tried += 1;
    eprintln!("{tried} damaged dataset files, each a one-line error naming the file");
    std::fs::remove_dir_all(dir).unwrap();
}

/// A two-view dataset stores frames of both views stacked (twice the bytes
/// a step), reads them back whole, and is refused by a config of another
/// camera list: by name for simulator data, by count for other producers.
#[test]
fn two_view_frames_round_trip_and_other_cameras_are_refused() {
    let dir = tmp("views");
    let two = DatasetSpec { producer: "vpdd collect metaworld".into(), cameras: vec!["corner2".into(), "corner".into()], ..spec() };
    let mut w = EpisodeWriter::create_or_resume(&dir, two).unwrap();
    let mut e = episode("a", 0, 3);
    let one_view = e.frames.clone();
    assert!(w.push(e.clone()).is_err(), "one view's bytes are not a two-view episode");
    e.frames = one_view.chunks(4 * 4 * 3).flat_map(|f| [f, f].concat()).collect();
    w.push(e.clone()).unwrap();
    w.finish().unwrap();
    let ds = EpisodeDataset::open(&dir).unwrap();
    assert_eq!((ds.meta.spec.views(), ds.meta.spec.frame_bytes()), (2, 2 * 4 * 4 * 3));
    assert_eq!(ds.episode(0).unwrap().frames, e.frames);
    assert_eq!(ds.frames(0, 2, 1).unwrap(), e.frames[2 * 96..3 * 96]);
    let mut data = vpdd_config::Config::preset("tiny").unwrap().data;
    data.frame_size = 4;
    data.view_crop = 1.0;
    data.cameras = vec!["corner2".into(), "corner".into()];
    ds.require_frames(&data).unwrap();
    data.cameras = vec!["corner2".into(), "topview".into()];
    let e = ds.require_frames(&data).unwrap_err().to_string();
    assert!(e.contains("corner2 + corner") && e.contains("corner2 + topview"), "{e}");
    data.cameras.clear();
    assert!(ds.require_frames(&data).unwrap_err().to_string().contains("1 (corner2)"));
    std::fs::remove_dir_all(dir).unwrap();
}
