//! LeRobot datasets: vpdd → LeRobot v3.0 → vpdd round trips, a v2.1 dataset
//! written here from its layout, and malformed datasets.

use arrow_array::ArrayRef;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use vpdd_data::{DatasetSpec, Episode, EpisodeDataset, EpisodeWriter};
use vpdd_lerobot::{export, import, video, ExportOptions, ImportOptions, VideoCodec};

const SIZE: u32 = 16;

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vpdd-lerobot-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Deterministic pseudo-random bytes (frames that no codec can smooth over).
fn noise(seed: u64, n: usize) -> Vec<u8> {
    let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect()
}

/// Frames like a camera's: smooth gradients that move from frame to frame.
fn smooth(seed: u64, frames: usize) -> Vec<u8> {
    let s = SIZE as usize;
    (0..frames * s * s * 3)
        .map(|i| {
            let (t, y, x, c) = (i / (s * s * 3), i / (s * 3) % s, i / 3 % s, i % 3);
            (20 + x * 6 + y * 4 + t * 3 + c * 20 + seed as usize * 5) as u8
        })
        .collect()
}

/// `frames` frames of noise.
fn noisy(seed: u64, frames: usize) -> Vec<u8> {
    noise(seed, frames * (SIZE * SIZE * 3) as usize)
}

fn episodes() -> Vec<Episode> {
    episodes_with(noisy)
}

fn episodes_with(pixels: fn(u64, usize) -> Vec<u8>) -> Vec<Episode> {
    [
        (5usize, "reach-v3", "reach the goal position"),
        (3, "button-press-v3", "press the button"),
        (4, "reach-v3", "reach the goal position"),
    ]
    .iter()
    .enumerate()
    .map(|(i, &(len, task, instruction))| Episode {
        task: task.into(),
        instruction: instruction.into(),
        slot: i as u32,
        seed: 100 + i as u64,
        success: i != 1,
        frames: pixels(i as u64, len + 1),
        actions: (0..len * 4).map(|k| ((k * 7 + i) % 13) as f32 / 6.5 - 1.0).collect(),
        proprio: (0..(len + 1) * 4).map(|k| (k + i) as f32 * 0.01).collect(),
    })
    .collect()
}

fn vpdd_dataset(dir: &Path, episodes: Vec<Episode>) -> EpisodeDataset {
    let spec = DatasetSpec {
        producer: "test".into(),
        frame_size: SIZE,
        camera: "corner2".into(),
        cameras: vec![],
        tasks: vec!["reach-v3".into(), "button-press-v3".into()],
        action_dims: 4,
        proprio_dims: 4,
        settings: serde_json::json!({}),
    };
    let mut w = EpisodeWriter::create_or_resume(dir, spec).unwrap();
    for e in episodes {
        w.push(e).unwrap();
    }
    w.finish().unwrap();
    EpisodeDataset::open(dir).unwrap()
}

fn import_options(state: bool) -> ImportOptions {
    ImportOptions {
        camera: None,
        action: "action".into(),
        state: state.then(|| "observation.state".into()),
        frame_size: SIZE,
        ffmpeg: "ffmpeg".into(),
        task_of: |i| if i == "press the button" { "button-press-v3".into() } else { "reach-v3".into() },
    }
}

fn export_options(codec: VideoCodec) -> ExportOptions {
    ExportOptions { fps: 80, codec, robot_type: "sawyer".into(), ffmpeg: "ffmpeg".into() }
}

#[test]
fn a_lossless_round_trip_gives_back_every_frame_action_and_record() {
    let d = scratch("round");
    let original = vpdd_dataset(&d.join("vpdd"), episodes());
    export(&original, &d.join("lerobot"), &export_options(VideoCodec::Lossless)).unwrap();
    // The layout and the bookkeeping LeRobot reads.
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("lerobot/meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["total_frames"], 6 + 4 + 5, "every frame is a row");
    assert_eq!(info["features"]["observation.images.corner2"]["shape"], serde_json::json!([16, 16, 3]));
    assert!(d.join("lerobot/videos/observation.images.corner2/chunk-000/file-000.mp4").is_file());
    assert!(d.join("lerobot/meta/tasks.parquet").is_file() && d.join("lerobot/meta/stats.json").is_file());

    let back = import(&d.join("lerobot"), &d.join("back"), &import_options(true)).unwrap();
    assert_eq!(back.episodes.len(), 3);
    let back = EpisodeDataset::open(&d.join("back")).unwrap();
    for (i, want) in episodes().iter().enumerate() {
        let got = back.episode(i).unwrap();
        assert_eq!(got.frames, want.frames, "episode {i}: frames");
        assert_eq!(got.actions, want.actions, "episode {i}: actions");
        assert_eq!(got.proprio, want.proprio, "episode {i}: proprioception");
        let r = got.record;
        assert_eq!(
            (&r.task, &r.instruction, r.seed, r.slot, r.success),
            (&want.task, &want.instruction, want.seed, want.slot, want.success)
        );
    }
    // A second export to the same folder is refused rather than mixed in.
    let e = export(&original, &d.join("lerobot"), &export_options(VideoCodec::Lossless)).unwrap_err();
    assert!(format!("{e:#}").contains("already holds"), "{e:#}");
    std::fs::remove_dir_all(d).unwrap();
}

#[test]
fn an_h264_round_trip_keeps_actions_exactly_and_frames_up_to_the_codec() {
    let d = scratch("h264");
    let original = vpdd_dataset(&d.join("vpdd"), episodes_with(smooth));
    export(&original, &d.join("lerobot"), &export_options(VideoCodec::H264)).unwrap();
    import(&d.join("lerobot"), &d.join("back"), &import_options(false)).unwrap();
    let back = EpisodeDataset::open(&d.join("back")).unwrap();
    assert_eq!(back.meta.spec.proprio_dims, 0, "no state asked for");
    for (i, want) in episodes_with(smooth).iter().enumerate() {
        let got = back.episode(i).unwrap();
        assert_eq!(got.actions, want.actions);
        assert_eq!(got.frames.len(), want.frames.len());
        let err = got.frames.iter().zip(&want.frames).map(|(a, b)| (*a as f64 - *b as f64).abs()).sum::<f64>() / want.frames.len() as f64;
        assert!(err < 3.0, "episode {i}: mean error {err:.1} of 255");
    }
    std::fs::remove_dir_all(d).unwrap();
}

/// A LeRobot v2.1 dataset of the test's own making: one Parquet file and one
/// MP4 per episode, episodes.jsonl and tasks.jsonl.
fn write_v21(dir: &Path) {
    let frame = (SIZE * SIZE * 3) as usize;
    let key = "observation.images.top";
    let mut episodes_jsonl = String::new();
    let mut global = 0i64;
    for (e, ep) in episodes().iter().enumerate() {
        let n = ep.frames.len() / frame;
        let mut actions = ep.actions.clone();
        actions.extend_from_slice(&ep.actions[ep.actions.len() - 4..]);
        let columns: Vec<(&str, ArrayRef)> = vec![
            ("action", Arc::new(fixed_list(&actions, 4))),
            ("timestamp", Arc::new(arrow_array::Float32Array::from_iter_values((0..n).map(|i| i as f32 / 10.0)))),
            ("frame_index", Arc::new(arrow_array::Int64Array::from_iter_values(0..n as i64))),
            ("episode_index", Arc::new(arrow_array::Int64Array::from_iter_values(std::iter::repeat_n(e as i64, n)))),
            ("index", Arc::new(arrow_array::Int64Array::from_iter_values(global..global + n as i64))),
            ("task_index", Arc::new(arrow_array::Int64Array::from_iter_values(std::iter::repeat_n(0, n)))),
        ];
        global += n as i64;
        let batch = arrow_array::RecordBatch::try_from_iter(columns).unwrap();
        let path = dir.join(format!("data/chunk-000/episode_{e:06}.parquet"));
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        let mut w = parquet::arrow::ArrowWriter::try_new(std::fs::File::create(&path).unwrap(), batch.schema(), None).unwrap();
        w.write(&batch).unwrap();
        w.close().unwrap();
        video::encode(
            Path::new("ffmpeg"),
            &ep.frames,
            SIZE,
            10,
            VideoCodec::Lossless,
            &dir.join(format!("videos/chunk-000/{key}/episode_{e:06}.mp4")),
        )
        .unwrap();
        episodes_jsonl += &format!("{{\"episode_index\": {e}, \"tasks\": [\"{}\"], \"length\": {n}}}\n", ep.instruction);
    }
    std::fs::write(dir.join("meta/episodes.jsonl"), episodes_jsonl).unwrap();
    std::fs::write(dir.join("meta/tasks.jsonl"), "{\"task_index\": 0, \"task\": \"reach the goal position\"}\n").unwrap();
    let info = serde_json::json!({
        "codebase_version": "v2.1", "robot_type": "test", "total_episodes": 3, "total_frames": global, "total_tasks": 2,
        "total_videos": 3, "total_chunks": 1, "chunks_size": 1000, "fps": 10, "splits": {"train": "0:3"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {
            "action": {"dtype": "float32", "shape": [4], "names": ["x", "y", "z", "g"]},
            key: {"dtype": "video", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channel"], "info": {"video.fps": 10}},
            "timestamp": {"dtype": "float32", "shape": [1], "names": null},
            "frame_index": {"dtype": "int64", "shape": [1], "names": null},
            "episode_index": {"dtype": "int64", "shape": [1], "names": null},
            "index": {"dtype": "int64", "shape": [1], "names": null},
            "task_index": {"dtype": "int64", "shape": [1], "names": null}
        }
    });
    std::fs::write(dir.join("meta/info.json"), serde_json::to_string_pretty(&info).unwrap()).unwrap();
}

fn fixed_list(flat: &[f32], dims: i32) -> arrow_array::FixedSizeListArray {
    let field = Arc::new(arrow_schema::Field::new("item", arrow_schema::DataType::Float32, true));
    arrow_array::FixedSizeListArray::new(field, dims, Arc::new(arrow_array::Float32Array::from(flat.to_vec())), None)
}

#[test]
fn a_v21_dataset_imports_with_its_frames_actions_and_tasks() {
    let d = scratch("v21");
    let src = d.join("lerobot");
    std::fs::create_dir_all(src.join("meta")).unwrap();
    write_v21(&src);
    let meta = import(&src, &d.join("vpdd"), &import_options(false)).unwrap();
    assert_eq!(meta.spec.camera, "observation.images.top");
    let back = EpisodeDataset::open(&d.join("vpdd")).unwrap();
    for (i, want) in episodes().iter().enumerate() {
        let got = back.episode(i).unwrap();
        assert_eq!(got.frames, want.frames, "episode {i}");
        assert_eq!(got.actions, want.actions, "episode {i}");
        assert_eq!((got.record.task.as_str(), got.record.instruction.as_str()), (want.task.as_str(), want.instruction.as_str()));
        assert!(got.record.success, "LeRobot demos are taken as successful");
    }
    std::fs::remove_dir_all(d).unwrap();
}

#[test]
fn malformed_datasets_end_in_one_line_errors() {
    let d = scratch("bad");
    let src = d.join("lerobot");
    std::fs::create_dir_all(src.join("meta")).unwrap();
    write_v21(&src);
    let fail = |name: &str| -> String {
        let e = import(&src, &d.join(name), &import_options(false)).unwrap_err();
        let s = format!("{e:#}");
        assert_eq!(s.lines().count(), 1, "{s}");
        s
    };
    let info = std::fs::read_to_string(src.join("meta/info.json")).unwrap();
    // An unknown codebase version.
    std::fs::write(src.join("meta/info.json"), info.replace("\"v2.1\"", "\"v1.6\"")).unwrap();
    assert!(fail("a").contains("codebase_version v1.6"));
    // No camera of the name asked for, no such action feature.
    std::fs::write(src.join("meta/info.json"), &info).unwrap();
    let e =
        import(&src, &d.join("b"), &ImportOptions { camera: Some("observation.images.side".into()), ..import_options(false) }).unwrap_err();
    assert!(format!("{e:#}").contains("observation.images.top"), "{e:#}");
    let e = import(&src, &d.join("c"), &ImportOptions { action: "actions".into(), ..import_options(false) }).unwrap_err();
    assert!(format!("{e:#}").contains("no feature `actions`"), "{e:#}");
    // Mismatched frame counts: episodes.jsonl says 7 frames where the data has 6.
    let episodes = std::fs::read_to_string(src.join("meta/episodes.jsonl")).unwrap();
    std::fs::write(src.join("meta/episodes.jsonl"), episodes.replacen("\"length\": 6", "\"length\": 7", 1)).unwrap();
    assert!(fail("d").contains("mismatched frame counts"));
    std::fs::write(src.join("meta/episodes.jsonl"), &episodes).unwrap();
    // A missing video file.
    std::fs::remove_file(src.join("videos/chunk-000/observation.images.top/episode_000001.mp4")).unwrap();
    let e = fail("e");
    assert!(e.contains("episode_000001.mp4") && e.contains("missing"), "{e}");
    // No meta/info.json at all.
    std::fs::remove_file(src.join("meta/info.json")).unwrap();
    assert!(fail("f").contains("no meta/info.json"));
    std::fs::remove_dir_all(d).unwrap();
}

/// Frames stored in the data table as PNG (LeRobot's `image` dtype), wider
/// than the config's square: the centre square comes back exactly.
#[test]
fn frames_from_an_image_column_are_centre_cropped_to_the_square() {
    let d = scratch("images");
    let src = d.join("lerobot");
    std::fs::create_dir_all(src.join("meta")).unwrap();
    write_v21(&src);
    let key = "observation.images.top";
    let frame = (SIZE * SIZE * 3) as usize;
    for (e, ep) in episodes().iter().enumerate() {
        let path = src.join(format!("data/chunk-000/episode_{e:06}.parquet"));
        let batch = vpdd_lerobot_test_read(&path);
        // Each frame 2 columns wider on each side, the extra columns a colour of their own.
        let mut images = arrow_array::builder::StructBuilder::from_fields(
            vec![
                arrow_schema::Field::new("bytes", arrow_schema::DataType::Binary, true),
                arrow_schema::Field::new("path", arrow_schema::DataType::Utf8, true),
            ],
            ep.frames.len() / frame,
        );
        for (i, f) in ep.frames.chunks(frame).enumerate() {
            let inner = image::RgbImage::from_raw(SIZE, SIZE, f.to_vec()).unwrap();
            let mut wide = image::RgbImage::from_pixel(SIZE + 4, SIZE, image::Rgb([255, 0, 255]));
            image::imageops::replace(&mut wide, &inner, 2, 0);
            let mut png = std::io::Cursor::new(Vec::new());
            wide.write_to(&mut png, image::ImageFormat::Png).unwrap();
            images.field_builder::<arrow_array::builder::BinaryBuilder>(0).unwrap().append_value(png.get_ref());
            images.field_builder::<arrow_array::builder::StringBuilder>(1).unwrap().append_value(format!("frame-{i:06}.png"));
            images.append(true);
        }
        let mut columns: Vec<(String, ArrayRef)> =
            batch.schema().fields().iter().map(|f| f.name().clone()).zip(batch.columns().iter().cloned()).collect();
        columns.push((key.to_string(), Arc::new(images.finish())));
        let batch = arrow_array::RecordBatch::try_from_iter(columns).unwrap();
        let mut w = parquet::arrow::ArrowWriter::try_new(std::fs::File::create(&path).unwrap(), batch.schema(), None).unwrap();
        w.write(&batch).unwrap();
        w.close().unwrap();
    }
    std::fs::remove_dir_all(src.join("videos")).unwrap();
    let mut info: serde_json::Value = serde_json::from_slice(&std::fs::read(src.join("meta/info.json")).unwrap()).unwrap();
    info["features"][key]["dtype"] = "image".into();
    info["features"][key]["shape"] = serde_json::json!([SIZE, SIZE + 4, 3]);
    let info = serde_json::to_string(&info).unwrap();
    std::fs::write(src.join("meta/info.json"), info).unwrap();
    import(&src, &d.join("vpdd"), &import_options(false)).unwrap();
    let back = EpisodeDataset::open(&d.join("vpdd")).unwrap();
    for (i, want) in episodes().iter().enumerate() {
        assert_eq!(back.episode(i).unwrap().frames, want.frames, "episode {i}");
    }
    std::fs::remove_dir_all(d).unwrap();
}

fn vpdd_lerobot_test_read(path: &Path) -> arrow_array::RecordBatch {
    let file = std::fs::File::open(path).unwrap();
    let mut reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
    reader.next().unwrap().unwrap()
}
