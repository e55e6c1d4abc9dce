//! LeRobot v3.0 / v2.1 → vpdd episode dataset.

use crate::columns::*;
use crate::{video, ImportOptions};
use anyhow::{bail, ensure, Context, Result};
use arrow_array::{ArrayRef, RecordBatch};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use vpdd_data::{DatasetSpec, Episode, EpisodeWriter, Meta};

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

/// The camera feature to take frames from: `requested`, which must be a
/// video or image feature, or else the first such feature.
fn choose_camera(features: &serde_json::Map<String, Value>, requested: Option<&str>, info_path: &Path) -> Result<String> {
    let is_camera = |f: &Value| matches!(f["dtype"].as_str(), Some("video" | "image"));
    let cameras: Vec<&String> = features.iter().filter(|(_, f)| is_camera(f)).map(|(k, _)| k).collect();
    match requested {
        Some(c) if features.get(c).is_some_and(is_camera) => Ok(c.to_string()),
        Some(c) => bail!(
            "{}: no camera `{c}` (its cameras: {})",
            info_path.display(),
            cameras.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
        ),
        None => cameras
            .first()
            .map(|s| s.to_string())
            .with_context(|| format!("{}: no video or image feature to take frames from", info_path.display())),
    }
}

/// Encoded images (PNG, JPEG) as `size`×`size` RGB frames back to back:
/// centre-cropped to their square, and resized only when that square is
/// not already `size`.
fn frames_from_images(images: &[Vec<u8>], size: u32) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(images.len() * (size * size * 3) as usize);
    for bytes in images {
        let img = image::load_from_memory(bytes).context("an image that does not decode")?.to_rgb8();
        let img = if img.dimensions() == (size, size) {
            img
        } else {
            let (w, h) = img.dimensions();
            let side = w.min(h);
            let square = image::imageops::crop_imm(&img, (w - side) / 2, (h - side) / 2, side, side).to_image();
            if side == size {
                square
            } else {
                image::imageops::resize(&square, size, size, image::imageops::FilterType::Triangle)
            }
        };
        out.extend_from_slice(img.as_raw());
    }
    Ok(out)
}

/// What `meta/info.json` says of a LeRobot dataset, checked against the options.
struct Source {
    version: String,
    v3: bool,
    camera: String,
    width: u32,
    height: u32,
    /// Action and state values per row.
    dims: usize,
    state_dims: usize,
    fps: f64,
    episodes: Vec<EpisodeEntry>,
}

fn read_source(dir: &Path, opts: &ImportOptions) -> Result<Source> {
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
    let camera = choose_camera(features, opts.camera.as_deref(), &info_path)?;
    let is_video = features[&camera]["dtype"] == "video";
    let shape: Vec<u32> =
        features[&camera]["shape"].as_array().map(|a| a.iter().filter_map(|x| x.as_u64()).map(|x| x as u32).collect()).unwrap_or_default();
    ensure!(shape.len() == 3, "{}: camera `{camera}` has shape {shape:?}, not [height, width, channels]", info_path.display());
    let dims = vector_feature(&info, &opts.action)?;
    let state_dims = opts.state.as_deref().map(|s| vector_feature(&info, s)).transpose()?.unwrap_or(0);
    let fps = info["fps"].as_f64().with_context(|| format!("{}: no fps", info_path.display()))?;
    let video_key = is_video.then_some(camera.as_str());
    let episodes = if v3 { v3_episodes(dir, &info, video_key)? } else { v21_episodes(dir, &info, video_key)? };
    ensure!(!episodes.is_empty(), "{}: lists no episodes", dir.display());
    Ok(Source { version, v3, width: shape[1], height: shape[0], camera, dims, state_dims, fps, episodes })
}

/// The episode dataset's spec: vpdd's task names of the episodes in order of
/// first appearance, and the import's settings.
fn import_spec(dir: &Path, source: &Source, opts: &ImportOptions) -> DatasetSpec {
    let mut names: Vec<String> = Vec::new();
    for e in &source.episodes {
        let name = e.vpdd.as_ref().map(|v| v.0.clone()).unwrap_or_else(|| (opts.task_of)(&e.task));
        if !names.contains(&name) {
            names.push(name);
        }
    }
    DatasetSpec {
        producer: "vpdd dataset import lerobot".into(),
        frame_size: opts.frame_size,
        camera: source.camera.clone(),
        cameras: vec![],
        tasks: names,
        action_dims: source.dims as u32,
        proprio_dims: source.state_dims as u32,
        settings: json!({"source": dir.display().to_string(), "codebase_version": source.version, "fps": source.fps,
                         "action": opts.action, "state": opts.state}),
    }
}

/// Frames `from·fps ..` of `n` of an episode's video, the decoded video kept
/// in `videos` (one at a time: v3.0 videos hold many episodes, in order).
fn frames_from_video(
    opts: &ImportOptions,
    source: &Source,
    e: &EpisodeEntry,
    (path, from): (&Path, f64),
    n: usize,
    videos: &mut BTreeMap<PathBuf, Vec<u8>>,
) -> Result<Vec<u8>> {
    let frame = (opts.frame_size * opts.frame_size * 3) as usize;
    if !videos.contains_key(path) {
        videos.clear();
        ensure!(path.is_file(), "episode {}: its video {} is missing", e.index, path.display());
        videos.insert(path.to_path_buf(), video::decode(&opts.ffmpeg, path, source.width, source.height, opts.frame_size)?);
    }
    let all = &videos[path];
    let start = (from * source.fps).round() as usize;
    let have = all.len() / frame;
    ensure!(
        start + n <= have,
        "episode {}: {} has {have} frames, the episode needs frames {start}..{} (mismatched frame counts)",
        e.index,
        path.display(),
        start + n
    );
    Ok(all[start * frame..(start + n) * frame].to_vec())
}

/// A LeRobot dataset (v3.0 or v2.1) in `dir` written as a vpdd episode dataset in `out`.
pub fn import(dir: &Path, out: &Path, opts: &ImportOptions) -> Result<Meta> {
    let source = read_source(dir, opts)?;
    let (dims, state_dims) = (source.dims, source.state_dims);
    let mut writer = EpisodeWriter::create_or_resume(out, import_spec(dir, &source, opts))?;
    let done = writer.done().len();
    // Each data table with its episode_index column, read once.
    let mut tables: BTreeMap<PathBuf, (RecordBatch, Vec<i64>)> = BTreeMap::new();
    let mut videos: BTreeMap<PathBuf, Vec<u8>> = BTreeMap::new();
    for (i, e) in source.episodes.iter().enumerate().skip(done) {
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
            if source.v3 { "meta/episodes" } else { "meta/episodes.jsonl" },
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
        let frames = match &e.video {
            Some((path, from)) => frames_from_video(opts, &source, e, (path, *from), n, &mut videos)?,
            None => {
                let pngs = image_bytes(&take(column(b, &source.camera, f)?), &source.camera)?;
                frames_from_images(&pngs, opts.frame_size).with_context(|| format!("episode {}", e.index))?
            }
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
