//! vpdd episode dataset → LeRobot v3.0.

use crate::columns::*;
use crate::{camera_key, video, ExportOptions, VideoCodec, DATA_FILE, EPISODES_FILE};
use anyhow::{ensure, Result};
use serde_json::{json, Value};
use std::path::Path;
use vpdd_data::{EpisodeDataset, EpisodeRecord};

/// `dataset` written as a LeRobot v3.0 dataset in `out` (which must not hold one).
pub fn export(dataset: &EpisodeDataset, out: &Path, opts: &ExportOptions) -> Result<()> {
    ensure!(!out.join("meta/info.json").exists(), "{}: already holds a LeRobot dataset; give another --out", out.display());
    ensure!(!dataset.is_empty(), "{}: no episodes to export", dataset.dir.display());
    let spec = &dataset.meta.spec;
    ensure!(
        spec.views() == 1,
        "{}: frames of {} views ({}); the LeRobot export writes one camera's video, so export a single-view dataset",
        dataset.dir.display(),
        spec.views(),
        spec.cameras().join(", ")
    );
    let (s, dims, p) = (spec.frame_size, spec.action_dims as usize, spec.proprio_dims as usize);
    let key = camera_key(&spec.camera);
    let Rows { tasks, actions, states, frames, ep_index, frame_index, task_index, episodes } = rows_of(dataset)?;
    let rows = ep_index.len();
    let fps = opts.fps as f64;
    let mut data = vec![
        ("action", vector_column(&actions, dims)),
        ("timestamp", float_column(frame_index.iter().map(|&i| (i as f64 / fps) as f32))),
        ("frame_index", int_column(frame_index.iter().copied())),
        ("episode_index", int_column(ep_index.iter().copied())),
        ("index", int_column(0..rows as i64)),
        ("task_index", int_column(task_index.iter().copied())),
    ];
    if p > 0 {
        data.insert(1, ("observation.state", vector_column(&states, p)));
    }
    write_parquet(&out.join(DATA_FILE), data, None)?;
    let video_rel = format!("videos/{key}/chunk-000/file-000.mp4");
    video::encode(&opts.ffmpeg, &frames, s, opts.fps, opts.codec, &out.join(&video_rel))?;

    write_episodes_table(out, &key, &episodes, fps)?;
    write_tasks_table(out, &tasks)?;
    let info = info_json(opts, &key, s, dims, p, episodes.len(), rows, tasks.len());
    let stats = json!({
        "action": vector_stats(&actions, dims),
        "observation.state": if p > 0 { vector_stats(&states, p) } else { Value::Null },
    });
    let stats: serde_json::Map<String, Value> =
        stats.as_object().expect("an object").iter().filter(|(_, v)| !v.is_null()).map(|(k, v)| (k.clone(), v.clone())).collect();
    vpdd_data::atomic::write(&out.join("meta/stats.json"), serde_json::to_string_pretty(&stats)?.as_bytes())?;
    // info.json last: a folder with it is a whole dataset.
    vpdd_data::atomic::write(&out.join("meta/info.json"), serde_json::to_string_pretty(&info)?.as_bytes())?;
    Ok(())
}

/// Every frame of a dataset as LeRobot rows, and each episode's first row,
/// row count and record.
struct Rows {
    /// Distinct instructions, in order of first appearance.
    tasks: Vec<String>,
    actions: Vec<f32>,
    states: Vec<f32>,
    frames: Vec<u8>,
    ep_index: Vec<i64>,
    frame_index: Vec<i64>,
    task_index: Vec<i64>,
    episodes: Vec<(usize, usize, EpisodeRecord)>,
}

fn rows_of(dataset: &EpisodeDataset) -> Result<Rows> {
    let dims = dataset.meta.spec.action_dims as usize;
    let mut tasks: Vec<String> = Vec::new();
    let (mut actions, mut states, mut frames) = (Vec::new(), Vec::new(), Vec::new());
    let (mut ep_index, mut frame_index, mut task_index) = (Vec::new(), Vec::new(), Vec::new());
    let mut episodes = Vec::new();
    for e in 0..dataset.len() {
        let view = dataset.episode(e)?;
        let r = view.record;
        let n = r.length as usize + 1;
        let t = match tasks.iter().position(|x| *x == r.instruction) {
            Some(t) => t,
            None => {
                tasks.push(r.instruction.clone());
                tasks.len() - 1
            }
        };
        let start = ep_index.len();
        actions.extend_from_slice(&view.actions);
        // The last frame's action: the last one taken (LeRobot rows pair every frame with an action).
        actions.extend_from_slice(&view.actions[view.actions.len().saturating_sub(dims)..]);
        states.extend_from_slice(&view.proprio);
        frames.extend_from_slice(&view.frames);
        ep_index.extend(std::iter::repeat_n(e as i64, n));
        frame_index.extend(0..n as i64);
        task_index.extend(std::iter::repeat_n(t as i64, n));
        episodes.push((start, n, r.clone()));
    }
    Ok(Rows { tasks, actions, states, frames, ep_index, frame_index, task_index, episodes })
}

/// `meta/episodes/…parquet`: one row per episode with its rows and its time
/// span in the one video file, and vpdd's own facts as `vpdd/*` columns.
fn write_episodes_table(out: &Path, key: &str, episodes: &[(usize, usize, EpisodeRecord)], fps: f64) -> Result<()> {
    let from_ts: Vec<f64> = episodes.iter().map(|(start, _, _)| *start as f64 / fps).collect();
    let v = |k: &str| format!("videos/{key}/{k}");
    let (chunk, file, from, to) = (v("chunk_index"), v("file_index"), v("from_timestamp"), v("to_timestamp"));
    let e_col = |f: &dyn Fn(&(usize, usize, EpisodeRecord)) -> i64| int_column(episodes.iter().map(f));
    write_parquet(
        &out.join(EPISODES_FILE),
        vec![
            ("episode_index", int_column(0..episodes.len() as i64)),
            ("tasks", string_list_column(episodes.iter().map(|(_, _, r)| r.instruction.as_str()))),
            ("length", e_col(&|(_, n, _)| *n as i64)),
            ("data/chunk_index", e_col(&|_| 0)),
            ("data/file_index", e_col(&|_| 0)),
            ("dataset_from_index", e_col(&|(start, _, _)| *start as i64)),
            ("dataset_to_index", e_col(&|(start, n, _)| (*start + *n) as i64)),
            (chunk.as_str(), e_col(&|_| 0)),
            (file.as_str(), e_col(&|_| 0)),
            (from.as_str(), double_column(from_ts.iter().copied())),
            (to.as_str(), double_column(episodes.iter().map(|(start, n, _)| (*start + *n) as f64 / fps))),
            ("meta/episodes/chunk_index", e_col(&|_| 0)),
            ("meta/episodes/file_index", e_col(&|_| 0)),
            ("vpdd/task", string_column(episodes.iter().map(|(_, _, r)| r.task.as_str()))),
            ("vpdd/seed", e_col(&|(_, _, r)| r.seed as i64)),
            ("vpdd/slot", e_col(&|(_, _, r)| r.slot as i64)),
            ("vpdd/success", bool_column(episodes.iter().map(|(_, _, r)| r.success))),
        ],
        None,
    )
}

/// `meta/tasks.parquet`: the task strings as the pandas index, as LeRobot reads them.
fn write_tasks_table(out: &Path, tasks: &[String]) -> Result<()> {
    // pandas' description of a string index, so that `pd.read_parquet` (and
    // LeRobot, which reads the task as the index) gets the task strings back.
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "vpdd", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    });
    write_parquet(
        &out.join("meta/tasks.parquet"),
        vec![("task_index", int_column(0..tasks.len() as i64)), ("__index_level_0__", string_column(tasks.iter().map(String::as_str)))],
        Some(("pandas", pandas.to_string())),
    )
}

/// `meta/info.json`: the features, the path templates, the totals.
#[allow(clippy::too_many_arguments)]
fn info_json(opts: &ExportOptions, key: &str, s: u32, dims: usize, p: usize, episodes: usize, rows: usize, tasks: usize) -> Value {
    let vector = |n: usize, names: Value| json!({"dtype": "float32", "shape": [n], "names": names});
    let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
    let mut features = serde_json::Map::new();
    features.insert("action".into(), vector(dims, json!((0..dims).map(|i| format!("a{i}")).collect::<Vec<_>>())));
    if p > 0 {
        features.insert("observation.state".into(), vector(p, json!((0..p).map(|i| format!("s{i}")).collect::<Vec<_>>())));
    }
    let (codec, pix_fmt) = match opts.codec {
        VideoCodec::H264 => ("h264", "yuv420p"),
        VideoCodec::Lossless => ("h264", "gbrp"),
    };
    features.insert(
        key.to_string(),
        json!({"dtype": "video", "shape": [s, s, 3], "names": ["height", "width", "channels"],
               "info": {"video.height": s, "video.width": s, "video.codec": codec, "video.pix_fmt": pix_fmt,
                        "video.is_depth_map": false, "video.fps": opts.fps, "video.channels": 3, "has_audio": false}}),
    );
    features.insert("timestamp".into(), scalar("float32"));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        features.insert(k.into(), scalar("int64"));
    }
    json!({
        "codebase_version": "v3.0",
        "robot_type": opts.robot_type,
        "total_episodes": episodes,
        "total_frames": rows,
        "total_tasks": tasks,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": opts.fps,
        "splits": {"train": format!("0:{episodes}")},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    })
}

/// LeRobot's per-feature statistics of `flat` rows of `dims` values.
fn vector_stats(flat: &[f32], dims: usize) -> Value {
    let n = (flat.len() / dims.max(1)).max(1);
    let col = |d: usize| flat.iter().skip(d).step_by(dims).map(|&x| x as f64);
    let mean: Vec<f64> = (0..dims).map(|d| col(d).sum::<f64>() / n as f64).collect();
    let std: Vec<f64> = (0..dims).map(|d| (col(d).map(|x| (x - mean[d]).powi(2)).sum::<f64>() / n as f64).sqrt()).collect();
    let min: Vec<f64> = (0..dims).map(|d| col(d).fold(f64::INFINITY, f64::min)).collect();
    let max: Vec<f64> = (0..dims).map(|d| col(d).fold(f64::NEG_INFINITY, f64::max)).collect();
    json!({"min": min, "max": max, "mean": mean, "std": std, "count": [flat.len() / dims.max(1)]})
}
