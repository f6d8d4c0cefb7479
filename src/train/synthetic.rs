//! A tiny but complete LeRobot v2.1 dataset, for tests and demos: smooth 14-D absolute end-effector
//! trajectories, small PNG cameras whose brightness encodes the episode's progress, tasks, RoboCOIN-style
//! subtask annotations and, optionally, cached candidates.
//!
//! The layout is what LeRobot v2.1 (`LeRobotDataset.save_episode`) writes for image (not video) features:
//! - `meta/info.json` (`codebase_version` "v2.1", `data_path`
//!   `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`, `video_path` null, features with
//!   dtype / shape / names), `meta/episodes.jsonl`, `meta/tasks.jsonl`, `meta/episodes_stats.jsonl`;
//! - one parquet file per episode, columns in feature order (`action`, `observation.state`, cameras, then
//!   `timestamp`, `frame_index`, `episode_index`, `index`, `task_index`); float vectors as parquet LISTs, images
//!   as HF `datasets.Image` structs `{bytes, path}` with the PNG embedded and `path` = `frame_XXXXXX.png`, row
//!   groups of 100 rows (HF `datasets`' size for image datasets), snappy compression (pyarrow's default), and the
//!   `huggingface` schema metadata `datasets` writes.
//!
//! RoboCOIN's additions: `annotations/subtask_annotations.jsonl` (`{subtask_index, subtask}`) and a per-frame
//! `subtask_annotation` column of shape [5] int32 indices (RoboCOIN's info.json declares that shape): slot 0 is the
//! active subtask and the unused slots point at a `"null."` placeholder subtask.
//!
//! Candidates (`candidates/episode_XXXXXX.safetensors`, tensor `actions` f32 [frames, N, H, 14]) are in the
//! chunk-wise delta representation of [`crate::train::chunks`]: candidate 0 is the recorded chunk, the others
//! are noisy variants of it; masked trailing steps are zero.

use std::collections::HashMap;
use std::f64::consts::TAU;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use anyhow::{ensure, Context, Result};
use parquet::basic::Compression;
use parquet::data_type::{ByteArray, ByteArrayType, FloatType, Int32Type, Int64Type};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

use super::chunks::{self, ACTION_DIM};
use super::dataset::{
    candidates_path, CAMERA_PREFIX, CANDIDATES_TENSOR, EPISODES_PATH, EPISODES_STATS_PATH, INFO_PATH, SUBTASKS_PATH,
    TASKS_PATH,
};

/// LeRobot's default data path template.
pub const DATA_PATH: &str = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
/// Slots of RoboCOIN's per-frame `subtask_annotation` list.
pub const SUBTASK_SLOTS: usize = 5;
/// The placeholder subtask that unused annotation slots point at.
pub const PLACEHOLDER_SUBTASK: &str = "null.";

/// Cached candidates to write beside the dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticCandidates {
    /// N per frame (candidate 0 is the recorded chunk).
    pub count: usize,
    /// H, the model's action horizon.
    pub horizon: usize,
    /// T in seconds: `round(fps * T)` leading steps are valid.
    pub chunk_seconds: f64,
    /// Scale of the noise added to candidates 1..N (grows with the candidate index).
    pub noise: f32,
}

/// What to write.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticSpec {
    /// Integer frames per second, as LeRobot stores it (30 and 50 are RoboCOIN's rates).
    pub fps: u32,
    /// Frames of each episode.
    pub episode_lengths: Vec<usize>,
    /// Critic camera names; each is written as the image feature `observation.images.<camera>`.
    pub cameras: Vec<String>,
    /// Side of the square PNG frames.
    pub image_size: u32,
    /// Episode e performs `tasks[e % tasks.len()]`.
    pub tasks: Vec<String>,
    /// Subtask pool; each episode walks through 2 or 3 consecutive ones.
    pub subtasks: Vec<String>,
    /// Episodes per `data/chunk-XXX` folder (LeRobot's default is 1000).
    pub chunks_size: usize,
    /// Rows per parquet row group.
    pub rows_per_group: usize,
    pub robot_type: String,
    pub seed: u64,
    pub candidates: Option<SyntheticCandidates>,
}

impl SyntheticSpec {
    /// Three 32x32 cameras named as the critic's, two tasks, four subtasks, no candidates.
    pub fn new(fps: u32, episode_lengths: Vec<usize>) -> Self {
        Self {
            fps,
            episode_lengths,
            cameras: ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"].map(String::from).to_vec(),
            image_size: 32,
            tasks: vec!["fold the towel".into(), "put the cup in the bin".into()],
            subtasks: vec![
                "reach for the object".into(),
                "grasp the object".into(),
                "move it to the target".into(),
                "release and retract".into(),
            ],
            chunks_size: 1000,
            rows_per_group: 100,
            robot_type: "synthetic_bimanual_eef".into(),
            seed: 0,
            candidates: None,
        }
    }

    pub fn with_candidates(mut self, count: usize, horizon: usize, chunk_seconds: f64) -> Self {
        self.candidates = Some(SyntheticCandidates { count, horizon, chunk_seconds, noise: 0.02 });
        self
    }

    /// Number of subtasks episode `e` walks through.
    pub fn subtasks_in_episode(&self, e: usize) -> usize {
        (2 + e % 2).min(self.subtasks.len()).min(self.episode_lengths[e])
    }

    /// The subtask index active at `frame` of episode `e` (indices into [`Self::subtasks`]).
    pub fn subtask_at(&self, e: usize, frame: usize) -> usize {
        let m = self.subtasks_in_episode(e);
        let segment = frame * m / self.episode_lengths[e];
        (e + segment) % self.subtasks.len()
    }

    /// The task index of episode `e`.
    pub fn task_of(&self, e: usize) -> usize {
        e % self.tasks.len()
    }
}

impl Default for SyntheticSpec {
    fn default() -> Self {
        Self::new(30, vec![90, 75])
    }
}

/// One episode's recorded signals, in the dataset's own (absolute) representation.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeData {
    /// Index into [`SyntheticSpec::tasks`].
    pub task: usize,
    /// Absolute 14-D EEF states per frame.
    pub states: Vec<Vec<f32>>,
    /// Absolute 14-D EEF actions per frame.
    pub actions: Vec<Vec<f32>>,
    /// Active subtask per frame (index into [`SyntheticSpec::subtasks`]).
    pub subtask: Vec<usize>,
    /// Camera frames, `[camera][frame]` -> RGB8 pixels (`image_size`² x 3); None: synthetic frames that encode
    /// the episode's progress.
    pub images: Option<Vec<Vec<Vec<u8>>>>,
    /// Cached candidates, chunk-wise deltas `[frame][candidate][step][dim]` flattened (N and H as in
    /// `spec.candidates`); None: noisy variants of the recorded chunk.
    pub candidates: Option<Vec<f32>>,
    /// Whether the episode completed its task; false: its last subtask was still active when it ended, and it
    /// earns no reward there. Written to `meta/episodes.jsonl` as `success`.
    pub success: bool,
}

impl EpisodeData {
    /// A successful episode with synthetic frames and candidates.
    pub fn new(task: usize, states: Vec<Vec<f32>>, actions: Vec<Vec<f32>>, subtask: Vec<usize>) -> Self {
        Self { task, states, actions, subtask, images: None, candidates: None, success: true }
    }

    fn pixels(&self, size: u32, camera: usize, frame: usize) -> std::borrow::Cow<'_, [u8]> {
        match &self.images {
            Some(images) => std::borrow::Cow::Borrowed(&images[camera][frame]),
            None => std::borrow::Cow::Owned(frame_pixels(size, camera, frame, self.states.len())),
        }
    }
}

/// The smooth random episodes `spec` describes.
pub fn synthetic_episodes(spec: &SyntheticSpec) -> Vec<EpisodeData> {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let fps = spec.fps as f64;
    spec.episode_lengths
        .iter()
        .enumerate()
        .map(|(e, &n)| {
            let motion = Motion::random(&mut rng);
            EpisodeData::new(
                spec.task_of(e),
                (0..n).map(|i| motion.pose(i as f64 / fps, i as f64 / n as f64)).collect(),
                (0..n).map(|i| motion.pose((i + 1) as f64 / fps, (i + 1) as f64 / n as f64)).collect(),
                (0..n).map(|i| spec.subtask_at(e, i)).collect(),
            )
        })
        .collect()
}

/// Writes the dataset described by `spec` into `root` (created if needed).
pub fn write_synthetic_dataset(root: &Path, spec: &SyntheticSpec) -> Result<()> {
    ensure!(spec.episode_lengths.iter().all(|n| *n > 0), "episodes need at least one frame");
    ensure!(spec.subtasks.len() >= 2, "at least two subtasks are needed");
    write_episodes(root, spec, &synthetic_episodes(spec))
}

/// Writes `episodes` as a LeRobot v2.1 dataset into `root`, with `spec`'s frame rate, cameras (images
/// encode each frame's progress through its episode), tasks, subtasks, layout and candidates.
/// `spec.episode_lengths` is not used: the episodes carry their own lengths.
pub fn write_episodes(root: &Path, spec: &SyntheticSpec, episodes: &[EpisodeData]) -> Result<()> {
    ensure!(spec.fps > 0, "fps must be positive");
    ensure!(!episodes.is_empty(), "at least one episode is needed");
    ensure!(!spec.tasks.is_empty(), "at least one task is needed");
    ensure!(!spec.subtasks.is_empty(), "at least one subtask is needed");
    ensure!(spec.chunks_size > 0 && spec.rows_per_group > 0, "chunks_size and rows_per_group must be positive");
    ensure!(spec.image_size > 0, "image_size must be positive");
    let placeholder = spec.subtasks.len();
    let fps = spec.fps as f64;

    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed.wrapping_add(1));
    let mut global_index = 0i64;
    let mut episodes_lines = Vec::new();
    let mut stats_lines = Vec::new();
    for (e, episode) in episodes.iter().enumerate() {
        let n = episode.states.len();
        ensure!(
            n > 0 && episode.actions.len() == n && episode.subtask.len() == n,
            "episode {e}: states, actions and subtasks need the same non-zero length"
        );
        ensure!(episode.task < spec.tasks.len(), "episode {e}: task {} is not in spec.tasks", episode.task);
        ensure!(episode.subtask.iter().all(|&s| s < spec.subtasks.len()), "episode {e}: subtask index out of range");
        let (states, actions) = (&episode.states, &episode.actions);
        let subtask: Vec<Vec<i32>> = episode
            .subtask
            .iter()
            .map(|&i| {
                let mut slots = vec![placeholder as i32; SUBTASK_SLOTS];
                slots[0] = i as i32;
                slots
            })
            .collect();
        let pixel_len = (spec.image_size as usize).pow(2) * 3;
        ensure!(
            episode.images.as_ref().is_none_or(|cams| cams.len() == spec.cameras.len()
                && cams.iter().all(|frames| frames.len() == n && frames.iter().all(|px| px.len() == pixel_len))),
            "episode {e}: images need one {0}x{0} RGB8 frame per camera and frame",
            spec.image_size
        );
        let images: Vec<Vec<Vec<u8>>> = (0..spec.cameras.len())
            .map(|c| (0..n).map(|i| png(spec.image_size, &episode.pixels(spec.image_size, c, i))).collect())
            .collect::<Result<_>>()?;
        let pixel_stats: Vec<Value> = (0..spec.cameras.len())
            .map(|c| image_stats((0..n).map(|i| episode.pixels(spec.image_size, c, i))))
            .collect();
        let timestamps: Vec<f32> = (0..n).map(|i| (i as f64 / fps) as f32).collect();
        let frames: Vec<i64> = (0..n as i64).collect();
        let index: Vec<i64> = (global_index..global_index + n as i64).collect();
        let task = episode.task as i64;
        global_index += n as i64;

        let chunk = e / spec.chunks_size;
        let file = root.join(format!("data/chunk-{chunk:03}/episode_{e:06}.parquet"));
        let columns = EpisodeColumns {
            actions,
            states,
            images: &images,
            subtask: &subtask,
            timestamps: &timestamps,
            frames: &frames,
            episode: e as i64,
            index: &index,
            task,
        };
        write_episode_parquet(&file, spec, &columns)?;

        episodes_lines.push(
            json!({"episode_index": e, "tasks": [spec.tasks[episode.task]], "length": n, "success": episode.success}),
        );
        let mut stats = serde_json::Map::new();
        stats.insert("action".into(), vector_stats(actions));
        stats.insert("observation.state".into(), vector_stats(states));
        for (camera, s) in spec.cameras.iter().zip(pixel_stats) {
            stats.insert(format!("{CAMERA_PREFIX}{camera}"), s);
        }
        let to_f32 = |v: &[i32]| v.iter().map(|x| *x as f32).collect::<Vec<f32>>();
        stats.insert("subtask_annotation".into(), vector_stats(&subtask.iter().map(|s| to_f32(s)).collect::<Vec<_>>()));
        let scalar = |v: &[f64]| vector_stats(&v.iter().map(|x| vec![*x as f32]).collect::<Vec<_>>());
        stats.insert("timestamp".into(), scalar(&timestamps.iter().map(|x| *x as f64).collect::<Vec<_>>()));
        stats.insert("frame_index".into(), scalar(&frames.iter().map(|x| *x as f64).collect::<Vec<_>>()));
        stats.insert("episode_index".into(), scalar(&vec![e as f64; n]));
        stats.insert("index".into(), scalar(&index.iter().map(|x| *x as f64).collect::<Vec<_>>()));
        stats.insert("task_index".into(), scalar(&vec![task as f64; n]));
        stats_lines.push(json!({"episode_index": e, "stats": stats}));

        if let Some(c) = &spec.candidates {
            let data = match &episode.candidates {
                Some(given) => {
                    ensure!(
                        given.len() == n * c.count * c.horizon * ACTION_DIM,
                        "episode {e}: candidates need {n} x {} x {} x {ACTION_DIM} values",
                        c.count,
                        c.horizon
                    );
                    given.clone()
                }
                None => noisy_candidates(actions, states, fps, c, &mut rng)?,
            };
            write_candidates(root, e, n, fps, c, &data)?;
        }
    }

    let mut subtask_lines: Vec<Value> =
        spec.subtasks.iter().enumerate().map(|(i, s)| json!({"subtask_index": i, "subtask": s})).collect();
    subtask_lines.push(json!({"subtask_index": placeholder, "subtask": PLACEHOLDER_SUBTASK}));
    let task_lines: Vec<Value> =
        spec.tasks.iter().enumerate().map(|(i, t)| json!({"task_index": i, "task": t})).collect();

    write_json(&root.join(INFO_PATH), &info_json(spec, episodes.len(), global_index as usize))?;
    write_jsonl(&root.join(EPISODES_PATH), &episodes_lines)?;
    write_jsonl(&root.join(TASKS_PATH), &task_lines)?;
    write_jsonl(&root.join(EPISODES_STATS_PATH), &stats_lines)?;
    write_jsonl(&root.join(SUBTASKS_PATH), &subtask_lines)?;
    Ok(())
}

/// The names of the 14 action / state dimensions.
pub fn eef_names() -> Vec<String> {
    let mut names = Vec::with_capacity(ACTION_DIM);
    for arm in ["left", "right"] {
        for d in ["x", "y", "z", "roll", "pitch", "yaw", "gripper"] {
            names.push(format!("{arm}_{d}"));
        }
    }
    names
}

fn info_json(spec: &SyntheticSpec, episodes: usize, total_frames: usize) -> Value {
    let vector = |shape: usize, names: Value| json!({"dtype": "float32", "shape": [shape], "names": names});
    let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
    let mut features = serde_json::Map::new();
    features.insert("action".into(), vector(ACTION_DIM, json!(eef_names())));
    features.insert("observation.state".into(), vector(ACTION_DIM, json!(eef_names())));
    for camera in &spec.cameras {
        features.insert(
            format!("{CAMERA_PREFIX}{camera}"),
            json!({"dtype": "image", "shape": [spec.image_size, spec.image_size, 3],
                   "names": ["height", "width", "channel"]}),
        );
    }
    features.insert("subtask_annotation".into(), json!({"dtype": "int32", "shape": [SUBTASK_SLOTS], "names": null}));
    features.insert("timestamp".into(), scalar("float32"));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        features.insert(k.into(), scalar("int64"));
    }
    json!({
        "codebase_version": "v2.1",
        "robot_type": spec.robot_type,
        "total_episodes": episodes,
        "total_frames": total_frames,
        "total_tasks": spec.tasks.len(),
        "total_videos": 0,
        "total_chunks": episodes.div_ceil(spec.chunks_size),
        "chunks_size": spec.chunks_size,
        "fps": spec.fps,
        "splits": {"train": format!("0:{episodes}")},
        "data_path": DATA_PATH,
        "video_path": null,
        "features": features,
    })
}

/// The `huggingface` parquet metadata `datasets` writes: the HF features of the columns.
fn hf_features_json(spec: &SyntheticSpec) -> Value {
    let value = |dtype: &str| json!({"dtype": dtype, "_type": "Value"});
    let sequence = |dtype: &str, n: usize| json!({"feature": value(dtype), "length": n, "_type": "Sequence"});
    let mut f = serde_json::Map::new();
    f.insert("action".into(), sequence("float32", ACTION_DIM));
    f.insert("observation.state".into(), sequence("float32", ACTION_DIM));
    for camera in &spec.cameras {
        f.insert(format!("{CAMERA_PREFIX}{camera}"), json!({"_type": "Image"}));
    }
    f.insert("subtask_annotation".into(), sequence("int32", SUBTASK_SLOTS));
    f.insert("timestamp".into(), value("float32"));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        f.insert(k.into(), value("int64"));
    }
    json!({"info": {"features": f}})
}

/// Smooth per-episode motion: both arms sway around a base pose, grippers open and close once.
struct Motion {
    phase: [f64; 2],
    speed: f64,
    base_yaw: [f64; 2],
}

impl Motion {
    fn random(rng: &mut ChaCha8Rng) -> Self {
        Self {
            phase: [rng.random_range(0.0..TAU), rng.random_range(0.0..TAU)],
            speed: rng.random_range(0.3..0.8),
            base_yaw: [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)],
        }
    }

    /// The absolute 14-D pose at `time` seconds and `progress` in [0, 1] through the episode.
    fn pose(&self, time: f64, progress: f64) -> Vec<f32> {
        let mut out = Vec::with_capacity(ACTION_DIM);
        for arm in 0..2 {
            let side = if arm == 0 { 1.0 } else { -1.0 };
            let w = TAU * self.speed * time + self.phase[arm];
            out.extend([
                0.35 + 0.05 * w.sin(),
                side * 0.25 + 0.04 * w.cos(),
                0.20 + 0.03 * (2.0 * w).sin(),
                0.30 * w.sin(),
                0.20 * (0.5 * w).cos(),
                self.base_yaw[arm] + 0.40 * w.sin(),
                0.5 - 0.5 * (TAU * progress + arm as f64).cos(),
            ]);
        }
        out.into_iter().map(|v| v as f32).collect()
    }
}

/// RGB pixels of `camera` at `frame` of an `n`-frame episode: brightness is the progress, a bar marks the
/// camera, and one row marks the frame.
fn frame_pixels(size: u32, camera: usize, frame: usize, n: usize) -> Vec<u8> {
    let progress = if n > 1 { frame as f64 / (n - 1) as f64 } else { 0.0 };
    let level = (progress * 255.0).round() as u8;
    let size = size as usize;
    let mut px = Vec::with_capacity(size * size * 3);
    for y in 0..size {
        for x in 0..size {
            let v = if y == frame % size {
                255 - level
            } else if x / 4 == camera % (size / 4).max(1) {
                255
            } else {
                level
            };
            px.extend([v, v, v / 2 + 64 * (camera as u8 % 3)]);
        }
    }
    px
}

fn png(size: u32, pixels: &[u8]) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(pixels, size, size, image::ExtendedColorType::Rgb8)
        .context("encoding a PNG frame")?;
    Ok(out)
}

/// LeRobot's per-episode image stats of one camera's frames: per channel, in [0, 1], shaped [3, 1, 1].
fn image_stats<P: AsRef<[u8]>>(frames: impl Iterator<Item = P>) -> Value {
    let mut min = [f64::MAX; 3];
    let mut max = [f64::MIN; 3];
    let mut sum = [0f64; 3];
    let mut sq = [0f64; 3];
    let mut count = 0f64;
    let mut frames_seen = 0usize;
    for frame in frames {
        frames_seen += 1;
        for p in frame.as_ref().chunks_exact(3) {
            for c in 0..3 {
                let v = p[c] as f64 / 255.0;
                min[c] = min[c].min(v);
                max[c] = max[c].max(v);
                sum[c] += v;
                sq[c] += v * v;
            }
            count += 1.0;
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / count).collect();
    let std: Vec<f64> = sq.iter().zip(&mean).map(|(q, m)| (q / count - m * m).max(0.0).sqrt()).collect();
    let nest = |v: &[f64]| json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>());
    json!({"min": nest(&min), "max": nest(&max), "mean": nest(&mean), "std": nest(&std), "count": [frames_seen]})
}

/// Per-dimension min / max / mean / std / count, as LeRobot's `get_feature_stats` (axis 0).
fn vector_stats(rows: &[Vec<f32>]) -> Value {
    let d = rows[0].len();
    let n = rows.len() as f64;
    let col = |j: usize| rows.iter().map(move |r| r[j] as f64);
    let mean: Vec<f64> = (0..d).map(|j| col(j).sum::<f64>() / n).collect();
    let std: Vec<f64> = (0..d).map(|j| (col(j).map(|v| (v - mean[j]).powi(2)).sum::<f64>() / n).sqrt()).collect();
    let min: Vec<f64> = (0..d).map(|j| col(j).fold(f64::MAX, f64::min)).collect();
    let max: Vec<f64> = (0..d).map(|j| col(j).fold(f64::MIN, f64::max)).collect();
    json!({"min": min, "max": max, "mean": mean, "std": std, "count": [rows.len()]})
}

struct EpisodeColumns<'a> {
    actions: &'a [Vec<f32>],
    states: &'a [Vec<f32>],
    /// [camera][frame] -> PNG.
    images: &'a [Vec<Vec<u8>>],
    subtask: &'a [Vec<i32>],
    timestamps: &'a [f32],
    frames: &'a [i64],
    episode: i64,
    index: &'a [i64],
    task: i64,
}

fn list_group(name: &str, leaf: &str) -> String {
    format!("  optional group {name} (LIST) {{ repeated group list {{ optional {leaf} element; }} }}\n")
}

/// The parquet schema pyarrow writes for these HF features (3-level LISTs, nullable everything).
fn parquet_schema(spec: &SyntheticSpec) -> String {
    let mut s = String::from("message schema {\n");
    s += &list_group("action", "float");
    s += &list_group("observation.state", "float");
    for camera in &spec.cameras {
        s += &format!(
            "  optional group {CAMERA_PREFIX}{camera} {{ optional binary bytes; optional binary path (STRING); }}\n"
        );
    }
    s += &list_group("subtask_annotation", "int32");
    s += "  optional float timestamp;\n";
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        s += &format!("  optional int64 {k};\n");
    }
    s + "}\n"
}

/// Definition / repetition levels of a column of non-null lists of non-null values (max def 3, max rep 1).
fn list_levels(lengths: impl Iterator<Item = usize>) -> (Vec<i16>, Vec<i16>) {
    let (mut def, mut rep) = (Vec::new(), Vec::new());
    for n in lengths {
        for i in 0..n {
            def.push(3);
            rep.push(i16::from(i > 0));
        }
    }
    (def, rep)
}

fn write_episode_parquet(path: &Path, spec: &SyntheticSpec, cols: &EpisodeColumns<'_>) -> Result<()> {
    let ctx = || format!("writing {}", path.display());
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let schema = Arc::new(parse_message_type(&parquet_schema(spec)).context("synthetic parquet schema")?);
    let hf = KeyValue::new("huggingface".to_string(), hf_features_json(spec).to_string());
    let props =
        WriterProperties::builder().set_compression(Compression::SNAPPY).set_key_value_metadata(Some(vec![hf])).build();
    let file = File::create(path).with_context(ctx)?;
    let mut writer = SerializedFileWriter::new(file, schema, Arc::new(props)).with_context(ctx)?;
    let n = cols.actions.len();
    let mut start = 0;
    while start < n {
        let end = (start + spec.rows_per_group).min(n);
        let rows = start..end;
        let mut group = writer.next_row_group().with_context(ctx)?;
        let mut leaf = 0usize;
        while let Some(mut col) = group.next_column().with_context(ctx)? {
            // Leaves in schema order: action, state, (bytes, path) per camera, subtask, then the scalars.
            let cams = spec.cameras.len();
            match leaf {
                0 | 1 => {
                    let data = if leaf == 0 { cols.actions } else { cols.states };
                    let values: Vec<f32> = data[rows.clone()].iter().flatten().copied().collect();
                    let (def, rep) = list_levels(data[rows.clone()].iter().map(Vec::len));
                    col.typed::<FloatType>().write_batch(&values, Some(&def), Some(&rep))
                }
                l if l < 2 + 2 * cams => {
                    let (camera, is_path) = ((l - 2) / 2, (l - 2) % 2 == 1);
                    let values: Vec<ByteArray> = rows
                        .clone()
                        .map(|i| match is_path {
                            true => ByteArray::from(format!("frame_{i:06}.png").as_str()),
                            false => ByteArray::from(cols.images[camera][i].clone()),
                        })
                        .collect();
                    col.typed::<ByteArrayType>().write_batch(&values, Some(&vec![2; values.len()]), None)
                }
                l if l == 2 + 2 * cams => {
                    let values: Vec<i32> = cols.subtask[rows.clone()].iter().flatten().copied().collect();
                    let (def, rep) = list_levels(cols.subtask[rows.clone()].iter().map(Vec::len));
                    col.typed::<Int32Type>().write_batch(&values, Some(&def), Some(&rep))
                }
                l if l == 3 + 2 * cams => {
                    let values = &cols.timestamps[rows.clone()];
                    col.typed::<FloatType>().write_batch(values, Some(&vec![1; values.len()]), None)
                }
                l => {
                    let values: Vec<i64> = match l - (4 + 2 * cams) {
                        0 => cols.frames[rows.clone()].to_vec(),
                        1 => vec![cols.episode; rows.len()],
                        2 => cols.index[rows.clone()].to_vec(),
                        _ => vec![cols.task; rows.len()],
                    };
                    col.typed::<Int64Type>().write_batch(&values, Some(&vec![1; values.len()]), None)
                }
            }
            .with_context(ctx)?;
            col.close().with_context(ctx)?;
            leaf += 1;
        }
        group.close().with_context(ctx)?;
        start = end;
    }
    writer.close().with_context(ctx)?;
    Ok(())
}

/// Candidate 0 the recorded chunk, the others noisy variants of it (noise growing with the index).
fn noisy_candidates(
    actions: &[Vec<f32>],
    states: &[Vec<f32>],
    fps: f64,
    c: &SyntheticCandidates,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<f32>> {
    let n = actions.len();
    let mut data = Vec::with_capacity(n * c.count * c.horizon * ACTION_DIM);
    for t in 0..n {
        let chunk = chunks::chunk_from(actions, states, fps, t, c.horizon, c.chunk_seconds)?;
        for k in 0..c.count {
            let scale = c.noise * k as f32 / c.count as f32;
            for step in 0..c.horizon {
                for (d, v) in chunk.step(step).iter().enumerate() {
                    let value = if step >= chunk.valid_steps || k == 0 {
                        *v
                    } else if d == 6 || d == 13 {
                        (v + scale * rng.random_range(-1.0..1.0)).clamp(0.0, 1.0)
                    } else {
                        v + scale * rng.random_range(-1.0..1.0)
                    };
                    data.push(value);
                }
            }
        }
    }
    Ok(data)
}

/// `data`: `[n][count][horizon][14]` chunk-wise deltas.
fn write_candidates(
    root: &Path,
    episode: usize,
    n: usize,
    fps: f64,
    c: &SyntheticCandidates,
    data: &[f32],
) -> Result<()> {
    ensure!(c.count > 0 && c.horizon > 0, "candidates need N >= 1 and H >= 1");
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    let view =
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![n, c.count, c.horizon, ACTION_DIM], &bytes)
            .context("candidates tensor")?;
    let metadata = HashMap::from([
        ("format".to_string(), "pt".to_string()),
        ("representation".to_string(), "chunk-wise delta".to_string()),
        ("fps".to_string(), fps.to_string()),
        ("chunk_seconds".to_string(), c.chunk_seconds.to_string()),
    ]);
    let path = candidates_path(root, episode);
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    safetensors::serialize_to_file([(CANDIDATES_TENSOR, view)], Some(metadata), &path)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn write_json(path: &Path, value: &Value) -> Result<()> {
    use serde::Serialize;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    // Four-space indentation, as LeRobot's `json.dump(..., indent=4)`.
    let mut out = Vec::new();
    let mut ser =
        serde_json::Serializer::with_formatter(&mut out, serde_json::ser::PrettyFormatter::with_indent(b"    "));
    value.serialize(&mut ser)?;
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}

fn write_jsonl(path: &Path, lines: &[Value]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let text: String = lines.iter().map(|l| format!("{l}\n")).collect();
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subtasks_walk_two_or_three_segments() {
        let spec = SyntheticSpec::new(30, vec![90, 75, 10]);
        assert_eq!(spec.subtasks_in_episode(0), 2);
        assert_eq!(spec.subtasks_in_episode(1), 3);
        let seq: Vec<usize> = (0..90).map(|i| spec.subtask_at(0, i)).collect();
        assert_eq!(seq[0], 0);
        assert_eq!(seq[44], 0);
        assert_eq!(seq[45], 1);
        assert_eq!(seq[89], 1);
        let seq: Vec<usize> = (0..75).map(|i| spec.subtask_at(1, i)).collect();
        assert_eq!((seq[0], seq[25], seq[50], seq[74]), (1, 2, 3, 3));
    }

    #[test]
    fn poses_are_smooth_and_grippers_bounded() {
        let m = Motion { phase: [0.3, 1.0], speed: 0.5, base_yaw: [0.2, -0.4] };
        let mut prev = m.pose(0.0, 0.0);
        for i in 1..=60 {
            let p = m.pose(i as f64 / 30.0, i as f64 / 60.0);
            assert!(p.iter().zip(&prev).all(|(a, b)| (a - b).abs() < 0.2), "jump at {i}");
            assert!((0.0..=1.0).contains(&p[6]) && (0.0..=1.0).contains(&p[13]));
            prev = p;
        }
    }

    #[test]
    fn frames_differ() {
        assert_ne!(frame_pixels(32, 0, 0, 10), frame_pixels(32, 0, 1, 10));
        assert_ne!(frame_pixels(32, 0, 3, 10), frame_pixels(32, 1, 3, 10));
    }
}
