//! LeRobot datasets in and out of vpdd episode datasets.
//!
//! LeRobot (huggingface/lerobot) keeps a dataset as `meta/info.json` (fps,
//! features, path templates), Parquet tables of per-frame values and tasks,
//! and one MP4 stream per camera. Two layouts are read:
//!
//! - **v3.0**: `data/chunk-XXX/file-YYY.parquet` with many episodes per file,
//!   `meta/episodes/chunk-XXX/file-YYY.parquet` (one row per episode: its
//!   data file, its row range, and per camera the video file and the time span
//!   inside it), `meta/tasks.parquet` (task strings as the pandas index), and
//!   `videos/<key>/chunk-XXX/file-YYY.mp4` holding episodes back to back;
//! - **v2.1**: one Parquet file and one MP4 per episode
//!   (`data/chunk-XXX/episode_NNNNNN.parquet`), `meta/episodes.jsonl`,
//!   `meta/tasks.jsonl`.
//!
//! v3.0 is written. A LeRobot row is one frame with the action taken there;
//! a vpdd episode has one frame more than actions. Export writes every frame
//! and repeats the last action on the last one; import drops each episode's
//! last action, so a vpdd → LeRobot → vpdd round trip gives the same frames
//! (exactly, with the lossless codec) and the same actions. vpdd's own
//! per-episode facts (task name, seed, success, slot) travel as extra
//! `vpdd/*` columns of the episodes table, which LeRobot ignores.

mod columns;
pub mod video;

use anyhow::{bail, ensure, Context, Result};
use arrow_array::{ArrayRef, RecordBatch};
use columns::*;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use vpdd_data::{DatasetSpec, Episode, EpisodeDataset, EpisodeWriter, Meta};

pub use video::VideoCodec;

/// The frames per second vpdd's Meta-World demos are stepped at (its control rate).
pub const META_WORLD_FPS: u32 = 80;

/// How `import` reads a LeRobot dataset.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// The camera feature (`observation.images.front`); default: the only one, or the first.
    pub camera: Option<String>,
    /// The action feature.
    pub action: String,
    /// A feature to keep as proprioception (`observation.state`), or none.
    pub state: Option<String>,
    /// Frames are scaled and centre-cropped to this square size.
    pub frame_size: u32,
    pub ffmpeg: PathBuf,
    /// The vpdd task name of an instruction (Meta-World's name where it is one of its instructions).
    pub task_of: fn(&str) -> String,
}

/// How `export` writes one.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    pub fps: u32,
    pub codec: VideoCodec,
    pub robot_type: String,
    pub ffmpeg: PathBuf,
}

const DATA_FILE: &str = "data/chunk-000/file-000.parquet";
const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";

fn camera_key(camera: &str) -> String {
    format!("observation.images.{camera}")
}

/// `dataset` written as a LeRobot v3.0 dataset in `out` (which must not hold one).
pub fn export(dataset: &EpisodeDataset, out: &Path, opts: &ExportOptions) -> Result<()> {
    ensure!(!out.join("meta/info.json").exists(), "{}: already holds a LeRobot dataset; give another --out", out.display());
    ensure!(!dataset.is_empty(), "{}: no episodes to export", dataset.dir.display());
    let spec = &dataset.meta.spec;
    let (s, dims, p) = (spec.frame_size, spec.action_dims as usize, spec.proprio_dims as usize);
    let key = camera_key(&spec.camera);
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

    let from_ts: Vec<f64> = episodes.iter().map(|(start, _, _)| *start as f64 / fps).collect();
    let v = |k: &str| format!("videos/{key}/{k}");
    let (chunk, file, from, to) = (v("chunk_index"), v("file_index"), v("from_timestamp"), v("to_timestamp"));
    let e_col = |f: &dyn Fn(&(usize, usize, vpdd_data::EpisodeRecord)) -> i64| int_column(episodes.iter().map(f));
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
    )?;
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
    )?;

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
        key.clone(),
        json!({"dtype": "video", "shape": [s, s, 3], "names": ["height", "width", "channels"],
               "info": {"video.height": s, "video.width": s, "video.codec": codec, "video.pix_fmt": pix_fmt,
                        "video.is_depth_map": false, "video.fps": opts.fps, "video.channels": 3, "has_audio": false}}),
    );
    features.insert("timestamp".into(), scalar("float32"));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        features.insert(k.into(), scalar("int64"));
    }
    let info = json!({
        "codebase_version": "v3.0",
        "robot_type": opts.robot_type,
        "total_episodes": episodes.len(),
        "total_frames": rows,
        "total_tasks": tasks.len(),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": opts.fps,
        "splits": {"train": format!("0:{}", episodes.len())},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    });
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

/// One episode as a LeRobot dataset lists it.
struct EpisodeEntry {
    index: i64,
    task: String,
    length: usize,
    data_file: PathBuf,
    /// The video file and the time span of the episode in it (v2.1: the whole file).
    video: Option<(PathBuf, f64)>,
    /// vpdd's facts, where the dataset came from vpdd.
    vpdd: Option<(String, u64, u32, bool)>,
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: missing or unreadable", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))
}

fn format_template(template: &str, values: &[(&str, i64)], key: Option<&str>) -> String {
    let mut s = template.to_string();
    if let Some(k) = key {
        s = s.replace("{video_key}", k);
    }
    for (name, v) in values {
        for width in [3usize, 6] {
            s = s.replace(&format!("{{{name}:0{width}d}}"), &format!("{v:0width$}"));
        }
        s = s.replace(&format!("{{{name}}}"), &v.to_string());
    }
    s
}

/// The episodes of a v3.0 dataset, from its episodes tables.
fn v3_episodes(dir: &Path, info: &Value, camera: Option<&str>) -> Result<Vec<EpisodeEntry>> {
    let mut files: Vec<PathBuf> = Vec::new();
    let meta = dir.join("meta/episodes");
    for chunk in
        std::fs::read_dir(&meta).with_context(|| format!("{}: missing (a v3.0 dataset lists its episodes there)", meta.display()))?
    {
        let chunk = chunk?.path();
        if chunk.is_dir() {
            files.extend(
                std::fs::read_dir(&chunk)?
                    .filter_map(|f| f.ok().map(|f| f.path()))
                    .filter(|p| p.extension().is_some_and(|x| x == "parquet")),
            );
        }
    }
    files.sort();
    ensure!(!files.is_empty(), "{}: no episodes table (chunk-*/file-*.parquet)", meta.display());
    let data_t = info["data_path"].as_str().context("meta/info.json: no data_path")?;
    let video_t = info["video_path"].as_str();
    let mut out = Vec::new();
    for f in &files {
        let b = read_parquet(f)?;
        let get_ints = |name: &str| -> Result<Vec<i64>> { ints(column(&b, name, f)?, &format!("{}: {name}", f.display())) };
        let index = get_ints("episode_index")?;
        let length = get_ints("length")?;
        let tasks = first_strings(column(&b, "tasks", f)?, &format!("{}: tasks", f.display()))?;
        let (dc, df) = (get_ints("data/chunk_index")?, get_ints("data/file_index")?);
        let video = match (camera, video_t) {
            (Some(k), Some(t)) => {
                let (vc, vf) = (get_ints(&format!("videos/{k}/chunk_index"))?, get_ints(&format!("videos/{k}/file_index"))?);
                let from = floats(column(&b, &format!("videos/{k}/from_timestamp"), f)?, "from_timestamp")?;
                Some(
                    (0..index.len())
                        .map(|i| (dir.join(format_template(t, &[("chunk_index", vc[i]), ("file_index", vf[i])], Some(k))), from[i]))
                        .collect::<Vec<_>>(),
                )
            }
            _ => None,
        };
        let vpdd = match (
            b.column_by_name("vpdd/task"),
            b.column_by_name("vpdd/seed"),
            b.column_by_name("vpdd/slot"),
            b.column_by_name("vpdd/success"),
        ) {
            (Some(t), Some(s), Some(l), Some(ok)) => {
                let ok = arrow_cast::cast(ok, &arrow_schema::DataType::Boolean)?;
                let ok: Vec<bool> = arrow_array::cast::AsArray::as_boolean(&ok).iter().map(|v| v.unwrap_or(true)).collect();
                Some((strings(t, "vpdd/task")?, ints(s, "vpdd/seed")?, ints(l, "vpdd/slot")?, ok))
            }
            _ => None,
        };
        for i in 0..index.len() {
            out.push(EpisodeEntry {
                index: index[i],
                task: tasks[i].clone(),
                length: length[i] as usize,
                data_file: dir.join(format_template(data_t, &[("chunk_index", dc[i]), ("file_index", df[i])], None)),
                video: video.as_ref().map(|v| v[i].clone()),
                vpdd: vpdd.as_ref().map(|(t, s, l, ok)| (t[i].clone(), s[i] as u64, l[i] as u32, ok[i])),
            });
        }
    }
    out.sort_by_key(|e| e.index);
    Ok(out)
}

/// The episodes of a v2.1 dataset, from `meta/episodes.jsonl`.
fn v21_episodes(dir: &Path, info: &Value, camera: Option<&str>) -> Result<Vec<EpisodeEntry>> {
    let path = dir.join("meta/episodes.jsonl");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("{}: missing (a v2.1 dataset lists its episodes there)", path.display()))?;
    let chunks = info["chunks_size"].as_i64().unwrap_or(1000).max(1);
    let data_t = info["data_path"].as_str().context("meta/info.json: no data_path")?;
    let video_t = info["video_path"].as_str();
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(n, line)| {
            let v: Value = serde_json::from_str(line).with_context(|| format!("{}: line {}: not JSON", path.display(), n + 1))?;
            let index = v["episode_index"].as_i64().with_context(|| format!("{}: line {}: no episode_index", path.display(), n + 1))?;
            let values = [("episode_chunk", index / chunks), ("episode_index", index)];
            Ok(EpisodeEntry {
                index,
                task: v["tasks"][0].as_str().with_context(|| format!("{}: line {}: no tasks", path.display(), n + 1))?.to_string(),
                length: v["length"].as_u64().with_context(|| format!("{}: line {}: no length", path.display(), n + 1))? as usize,
                data_file: dir.join(format_template(data_t, &values, None)),
                video: match (camera, video_t) {
                    (Some(k), Some(t)) => Some((dir.join(format_template(t, &values, Some(k))), 0.0)),
                    _ => None,
                },
                vpdd: None,
            })
        })
        .collect()
}

/// The float32 vector feature `name` of info.json, with its length.
fn vector_feature(info: &Value, name: &str) -> Result<usize> {
    let f = &info["features"][name];
    ensure!(!f.is_null(), "meta/info.json: no feature `{name}` (it has {})", feature_names(info).join(", "));
    let shape = f["shape"].as_array().with_context(|| format!("meta/info.json: feature `{name}` has no shape"))?;
    ensure!(shape.len() == 1, "meta/info.json: feature `{name}` has shape {shape:?}, not a vector");
    Ok(shape[0].as_u64().context("a shape of numbers")? as usize)
}

fn feature_names(info: &Value) -> Vec<String> {
    info["features"].as_object().map(|m| m.keys().cloned().collect()).unwrap_or_default()
}

/// A LeRobot dataset (v3.0 or v2.1) in `dir` written as a vpdd episode dataset in `out`.
pub fn import(dir: &Path, out: &Path, opts: &ImportOptions) -> Result<Meta> {
    let info_path = dir.join("meta/info.json");
    ensure!(info_path.is_file(), "{}: no meta/info.json, so not a LeRobot dataset", dir.display());
    let info = read_json(&info_path)?;
    let version = info["codebase_version"].as_str().unwrap_or("(none)").to_string();
    let v3 = match version.as_str() {
        "v3.0" => true,
        "v2.1" | "v2.0" => false,
        other => bail!("{}: codebase_version {other}; vpdd reads LeRobot v3.0 and v2.1", info_path.display()),
    };
    let features = info["features"].as_object().with_context(|| format!("{}: no features", info_path.display()))?;
    let cameras: Vec<&String> =
        features.iter().filter(|(_, f)| matches!(f["dtype"].as_str(), Some("video" | "image"))).map(|(k, _)| k).collect();
    let camera = match &opts.camera {
        Some(c) if features.get(c).is_some_and(|f| matches!(f["dtype"].as_str(), Some("video" | "image"))) => c.clone(),
        Some(c) => bail!(
            "{}: no camera `{c}` (its cameras: {})",
            info_path.display(),
            cameras.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
        ),
        None => cameras
            .first()
            .map(|s| s.to_string())
            .with_context(|| format!("{}: no video or image feature to take frames from", info_path.display()))?,
    };
    let is_video = features[&camera]["dtype"] == "video";
    let shape: Vec<u32> =
        features[&camera]["shape"].as_array().map(|a| a.iter().filter_map(|x| x.as_u64()).map(|x| x as u32).collect()).unwrap_or_default();
    ensure!(shape.len() == 3, "{}: camera `{camera}` has shape {shape:?}, not [height, width, channels]", info_path.display());
    let (height, width) = (shape[0], shape[1]);
    let dims = vector_feature(&info, &opts.action)?;
    let state_dims = opts.state.as_deref().map(|s| vector_feature(&info, s)).transpose()?.unwrap_or(0);
    let fps = info["fps"].as_f64().with_context(|| format!("{}: no fps", info_path.display()))?;
    let video_key = is_video.then_some(camera.as_str());
    let episodes = if v3 { v3_episodes(dir, &info, video_key)? } else { v21_episodes(dir, &info, video_key)? };
    ensure!(!episodes.is_empty(), "{}: lists no episodes", dir.display());

    let mut names: Vec<String> = Vec::new();
    for e in &episodes {
        let name = e.vpdd.as_ref().map(|v| v.0.clone()).unwrap_or_else(|| (opts.task_of)(&e.task));
        if !names.contains(&name) {
            names.push(name);
        }
    }
    let spec = DatasetSpec {
        producer: "vpdd dataset import lerobot".into(),
        frame_size: opts.frame_size,
        camera: camera.clone(),
        tasks: names,
        action_dims: dims as u32,
        proprio_dims: state_dims as u32,
        settings: json!({"source": dir.display().to_string(), "codebase_version": version, "fps": fps,
                         "action": opts.action, "state": opts.state}),
    };
    let mut writer = EpisodeWriter::create_or_resume(out, spec)?;
    let done = writer.done().len();
    // Each data table with its episode_index column, read once.
    let mut tables: BTreeMap<PathBuf, (RecordBatch, Vec<i64>)> = BTreeMap::new();
    let mut videos: BTreeMap<PathBuf, Vec<u8>> = BTreeMap::new();
    let frame = (opts.frame_size * opts.frame_size * 3) as usize;
    for (i, e) in episodes.iter().enumerate().skip(done) {
        if !tables.contains_key(&e.data_file) {
            // One data file at a time: v3.0 files hold many episodes, in order.
            tables.clear();
            ensure!(e.data_file.is_file(), "episode {}: its data file {} is missing", e.index, e.data_file.display());
            let b = read_parquet(&e.data_file)?;
            let episode_of_row = ints(column(&b, "episode_index", &e.data_file)?, "episode_index")?;
            tables.insert(e.data_file.clone(), (b, episode_of_row));
        }
        let (b, episode_of_row) = &tables[&e.data_file];
        let f = &e.data_file;
        let rows: Vec<usize> = episode_of_row.iter().enumerate().filter(|(_, &x)| x == e.index).map(|(r, _)| r).collect();
        ensure!(
            rows.len() == e.length,
            "episode {}: {} lists {} frames, {} holds {} rows of it (mismatched frame counts)",
            e.index,
            if v3 { "meta/episodes" } else { "meta/episodes.jsonl" },
            e.length,
            f.display(),
            rows.len()
        );
        ensure!(e.length >= 2, "episode {}: {} frame(s); an episode needs at least 2", e.index, e.length);
        let (first, n) = (rows[0], rows.len());
        let take = |a: &ArrayRef| a.slice(first, n);
        let actions = vectors(&take(column(b, &opts.action, f)?), dims, &opts.action)?;
        let proprio = match &opts.state {
            Some(s) => vectors(&take(column(b, s, f)?), state_dims, s)?,
            None => Vec::new(),
        };
        let frames = if let Some((path, from)) = &e.video {
            if !videos.contains_key(path) {
                videos.clear();
                ensure!(path.is_file(), "episode {}: its video {} is missing", e.index, path.display());
                videos.insert(path.clone(), video::decode(&opts.ffmpeg, path, width, height, opts.frame_size)?);
            }
            let all = &videos[path];
            let start = (from * fps).round() as usize;
            let have = all.len() / frame;
            ensure!(
                start + n <= have,
                "episode {}: {} has {have} frames, the episode needs frames {start}..{} (mismatched frame counts)",
                e.index,
                path.display(),
                start + n
            );
            all[start * frame..(start + n) * frame].to_vec()
        } else {
            let pngs = image_bytes(&take(column(b, &camera, f)?), &camera)?;
            let mut out = Vec::with_capacity(n * frame);
            for png in pngs {
                let img =
                    image::load_from_memory(&png).with_context(|| format!("episode {}: an image that does not decode", e.index))?.to_rgb8();
                let img = if img.dimensions() == (opts.frame_size, opts.frame_size) {
                    img
                } else {
                    let s = opts.frame_size;
                    let (w, h) = img.dimensions();
                    let side = w.min(h);
                    let square = image::imageops::crop_imm(&img, (w - side) / 2, (h - side) / 2, side, side).to_image();
                    if side == s {
                        square
                    } else {
                        image::imageops::resize(&square, s, s, image::imageops::FilterType::Triangle)
                    }
                };
                out.extend_from_slice(img.as_raw());
            }
            out
        };
        let (task, seed, slot, success) = e.vpdd.clone().unwrap_or_else(|| ((opts.task_of)(&e.task), e.index as u64, i as u32, true));
        writer.push(Episode {
            task,
            instruction: e.task.clone(),
            slot,
            seed,
            success,
            frames,
            actions: actions[..(n - 1) * dims].to_vec(),
            proprio,
        })?;
    }
    Ok(writer.finish()?)
}
