//! A reader for **LeRobot v2.1** datasets, with RoboCOIN's subtask annotations and this project's cached
//! base-policy candidates.
//!
//! Layout read (paths relative to the dataset root):
//! - `meta/info.json`: fps, features (dtype / shape / names), the `data_path` and `video_path` templates,
//!   `chunks_size`, totals;
//! - `meta/episodes.jsonl`: `{episode_index, tasks: [..], length}` per line;
//! - `meta/tasks.jsonl`: `{task_index, task}` per line;
//! - `data/chunk-XXX/episode_XXXXXX.parquet` (from `data_path`): one row per frame with the action and state
//!   columns (float lists), `timestamp`, `frame_index`, `episode_index`, `index`, `task_index`, and camera
//!   features of dtype `image` stored as structs `{bytes: binary, path: string}` (HF `datasets.Image`);
//! - `annotations/subtask_annotations.jsonl` (RoboCOIN): `{subtask_index, subtask}` per line, with a per-frame
//!   `subtask_annotation` column of subtask indices;
//! - `candidates/episode_XXXXXX.safetensors` (this project): tensor `actions`, f32 `[frames, N, H, action_dim]`.
//!
//! Numeric columns are read eagerly at [`LeRobotDataset::open`]; images are read lazily, one parquet row group
//! at a time, through a small cache, so a dataset need not fit in memory.
//!
//! Episodes are addressed by their **position** in [`LeRobotDataset::episodes`] (sorted by `episode_index`),
//! not by `episode_index`; the two coincide for a complete dataset.

use std::collections::{BTreeMap, VecDeque};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::{anyhow, bail, ensure, Context, Result};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::{Field, Row};
use parquet::schema::types::Type as SchemaType;
use serde::{Deserialize, Serialize};

pub const INFO_PATH: &str = "meta/info.json";
pub const EPISODES_PATH: &str = "meta/episodes.jsonl";
pub const TASKS_PATH: &str = "meta/tasks.jsonl";
pub const EPISODES_STATS_PATH: &str = "meta/episodes_stats.jsonl";
pub const SUBTASKS_PATH: &str = "annotations/subtask_annotations.jsonl";
pub const CANDIDATES_DIR: &str = "candidates";
/// Name of the candidates tensor in a candidates file.
pub const CANDIDATES_TENSOR: &str = "actions";
/// LeRobot's feature-key prefix for cameras: `observation.images.<camera>`.
pub const CAMERA_PREFIX: &str = "observation.images.";
/// Row groups of images kept in memory by default (HF `datasets` writes 100 rows per row group for image
/// datasets, so this is a few hundred frames).
pub const DEFAULT_IMAGE_CACHE_ROW_GROUPS: usize = 8;

/// What to read and how the dataset's columns map to the critic's inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSpec {
    pub root: PathBuf,
    /// Float-list column of absolute actions (default `action`).
    pub action_column: String,
    /// Float-list column of absolute states (default `observation.state`).
    pub state_column: String,
    /// Per-frame subtask-index column (default `subtask_annotation`).
    pub subtask_column: String,
    /// Critic camera (e.g. `base_0_rgb`) -> dataset feature (e.g. `observation.images.cam_high`). Empty = auto:
    /// every image/video feature named `observation.images.<camera>` maps to `<camera>`.
    pub cameras: BTreeMap<String, String>,
    /// Row groups of decoded-from-parquet image bytes to keep (at least 1).
    pub image_cache_row_groups: usize,
}

impl DatasetSpec {
    /// The defaults for a dataset at `root`.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self {
            root: root.into(),
            action_column: "action".into(),
            state_column: "observation.state".into(),
            subtask_column: "subtask_annotation".into(),
            cameras: BTreeMap::new(),
            image_cache_row_groups: DEFAULT_IMAGE_CACHE_ROW_GROUPS,
        }
    }

    /// Adds a camera mapping (critic camera <- dataset feature).
    pub fn with_camera(mut self, camera: impl Into<String>, feature: impl Into<String>) -> Self {
        self.cameras.insert(camera.into(), feature.into());
        self
    }
}

/// One feature of `meta/info.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureInfo {
    pub dtype: String,
    #[serde(default)]
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: serde_json::Value,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<serde_json::Value>,
}

/// `meta/info.json` (the fields this reader uses; others are ignored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetInfo {
    #[serde(default)]
    pub codebase_version: String,
    #[serde(default)]
    pub robot_type: Option<String>,
    #[serde(default)]
    pub total_episodes: usize,
    #[serde(default)]
    pub total_frames: usize,
    #[serde(default)]
    pub total_tasks: usize,
    #[serde(default)]
    pub chunks_size: usize,
    pub fps: f64,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    pub features: BTreeMap<String, FeatureInfo>,
    /// RoboCOIN: episodes listed in `meta/episodes.jsonl` that were dropped in quality control; skipped.
    #[serde(default)]
    pub discarded_episode_indices: Vec<usize>,
}

#[derive(Debug, Deserialize)]
struct EpisodeLine {
    episode_index: usize,
    #[serde(default)]
    tasks: Vec<String>,
    length: usize,
}

#[derive(Debug, Deserialize)]
struct TaskLine {
    task_index: usize,
    task: String,
}

#[derive(Debug, Deserialize)]
struct SubtaskLine {
    subtask_index: usize,
    subtask: String,
}

/// One episode's numeric data, read eagerly. Images are read through [`LeRobotDataset::frame_images`].
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// `episode_index`.
    pub index: usize,
    /// The task of the episode's first frame (`task_index` -> `meta/tasks.jsonl`).
    pub task: String,
    pub fps: f64,
    /// Absolute actions, one `Vec` of the action column's width per frame.
    pub actions: Vec<Vec<f32>>,
    /// Absolute states, one per frame.
    pub states: Vec<Vec<f32>>,
    /// Active subtask index per frame (None: not annotated).
    pub subtask: Vec<Option<usize>>,
    /// `timestamp` per frame, in seconds from the episode start.
    pub timestamps: Vec<f64>,
    /// The episode's parquet file.
    pub data_file: PathBuf,
    /// First row of each parquet row group of `data_file`, ascending (images are read a row group at a time).
    pub row_group_starts: Vec<usize>,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// The subtask text active at `frame`, if annotated.
    pub fn subtask_text<'a>(&self, subtasks: &'a BTreeMap<usize, String>, frame: usize) -> Option<&'a str> {
        self.subtask.get(frame).copied().flatten().and_then(|i| subtasks.get(&i)).map(String::as_str)
    }
}

/// How a critic camera is stored.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraSource {
    /// A parquet struct column `{bytes, path}` named after the feature.
    Image { feature: String },
    /// An mp4 per episode under `videos/`.
    Video { feature: String },
}

/// Cached base-policy candidates of one episode: `[frames, N, H, action_dim]`, row-major, in the chunk-wise
/// delta representation of [`crate::train::chunks`].
#[derive(Debug, Clone, PartialEq)]
pub struct CachedCandidates {
    pub path: PathBuf,
    pub num_frames: usize,
    pub num_candidates: usize,
    pub horizon: usize,
    pub action_dim: usize,
    pub actions: Vec<f32>,
}

impl CachedCandidates {
    /// All N candidates at `frame`: `[N, H, action_dim]`.
    pub fn frame(&self, frame: usize) -> &[f32] {
        let n = self.num_candidates * self.horizon * self.action_dim;
        &self.actions[frame * n..(frame + 1) * n]
    }

    /// Candidate `k` at `frame`: `[H, action_dim]`.
    pub fn candidate(&self, frame: usize, k: usize) -> &[f32] {
        let n = self.horizon * self.action_dim;
        &self.frame(frame)[k * n..(k + 1) * n]
    }

    /// Fails unless the candidates have the model's horizon.
    pub fn expect_horizon(&self, horizon: usize) -> Result<()> {
        ensure!(
            self.horizon == horizon,
            "{}: candidates have horizon {} but the model's action_horizon is {horizon}",
            self.path.display(),
            self.horizon
        );
        Ok(())
    }
}

type RowGroupImages = Arc<Vec<Vec<Option<Vec<u8>>>>>;

/// An opened dataset.
#[derive(Debug)]
pub struct LeRobotDataset {
    pub root: PathBuf,
    pub info: DatasetInfo,
    pub fps: f64,
    /// Sorted by `episode_index`.
    pub episodes: Vec<Episode>,
    /// `task_index` -> task.
    pub tasks: BTreeMap<usize, String>,
    /// `subtask_index` -> subtask (empty when the dataset has no subtask annotations).
    pub subtasks: BTreeMap<usize, String>,
    /// Critic camera -> where its frames are, in the critic camera's order.
    pub cameras: BTreeMap<String, CameraSource>,
    /// Width of the action column.
    pub action_dim: usize,
    /// Width of the state column.
    pub state_dim: usize,
    action_column: String,
    cache_capacity: usize,
    /// (episode position, row group) -> [row in group][camera in `cameras` order].
    image_cache: Mutex<VecDeque<((usize, usize), RowGroupImages)>>,
}

impl LeRobotDataset {
    /// Reads the metadata and every episode's numeric columns, and validates them.
    pub fn open(spec: &DatasetSpec) -> Result<Self> {
        let root = spec.root.clone();
        let info_path = root.join(INFO_PATH);
        let info: DatasetInfo = serde_json::from_str(&read_text(&info_path)?)
            .map_err(|e| anyhow!("{}: not a LeRobot info.json: {e}", info_path.display()))?;
        if !info.codebase_version.is_empty() && !info.codebase_version.starts_with("v2.") {
            bail!(
                "{}: codebase_version {:?}; this reader reads LeRobot v2.x datasets (per-episode parquet files)",
                info_path.display(),
                info.codebase_version
            );
        }
        ensure!(info.fps > 0.0, "{}: fps must be positive, got {}", info_path.display(), info.fps);
        let fps = info.fps;
        let chunks_size = if info.chunks_size == 0 { 1000 } else { info.chunks_size };

        let action_dim = vector_feature_dim(&info, &spec.action_column, &info_path)?;
        let state_dim = vector_feature_dim(&info, &spec.state_column, &info_path)?;
        let cameras = resolve_cameras(&info, &spec.cameras, &info_path)?;
        check_video_cameras(&root, &info, &cameras)?;

        let tasks: BTreeMap<usize, String> =
            read_jsonl::<TaskLine>(&root.join(TASKS_PATH))?.into_iter().map(|t| (t.task_index, t.task)).collect();
        let mut lines = read_jsonl::<EpisodeLine>(&root.join(EPISODES_PATH))?;
        lines.retain(|e| !info.discarded_episode_indices.contains(&e.episode_index));
        lines.sort_by_key(|e| e.episode_index);
        if let Some(w) = lines.windows(2).find(|w| w[0].episode_index == w[1].episode_index) {
            bail!("{}: episode_index {} is listed twice", root.join(EPISODES_PATH).display(), w[0].episode_index);
        }

        let subtasks_path = root.join(SUBTASKS_PATH);
        let subtasks: BTreeMap<usize, String> = if subtasks_path.exists() {
            read_jsonl::<SubtaskLine>(&subtasks_path)?.into_iter().map(|s| (s.subtask_index, s.subtask)).collect()
        } else {
            BTreeMap::new()
        };

        let columns = Columns {
            action: &spec.action_column,
            state: &spec.state_column,
            subtask: &spec.subtask_column,
            action_dim,
            state_dim,
        };
        let mut episodes = Vec::with_capacity(lines.len());
        for line in &lines {
            let rel = format_template(
                &info.data_path,
                &[
                    ("episode_chunk", TemplateValue::Int(line.episode_index / chunks_size)),
                    ("chunk_index", TemplateValue::Int(line.episode_index / chunks_size)),
                    ("episode_index", TemplateValue::Int(line.episode_index)),
                ],
            )
            .map_err(|e| anyhow!("{}: data_path {:?}: {e}", info_path.display(), info.data_path))?;
            let file = root.join(rel);
            let episode = read_episode(&file, line, fps, &columns, &tasks, &subtasks, subtasks_path.exists())?;
            episodes.push(episode);
        }

        Ok(Self {
            root,
            info,
            fps,
            episodes,
            tasks,
            subtasks,
            cameras,
            action_dim,
            state_dim,
            action_column: spec.action_column.clone(),
            cache_capacity: spec.image_cache_row_groups.max(1),
            image_cache: Mutex::new(VecDeque::new()),
        })
    }

    /// Total frames over all episodes.
    pub fn num_frames(&self) -> usize {
        self.episodes.iter().map(Episode::len).sum()
    }

    /// The encoded (PNG/JPEG, as stored) image of every camera at `frame` of episode `episode` (a position in
    /// [`Self::episodes`]), in the critic cameras' order. A camera whose value is null at this frame is left out
    /// (the critic masks a missing camera).
    pub fn frame_images(&self, episode: usize, frame: usize) -> Result<Vec<(String, Vec<u8>)>> {
        let ep = self.episode(episode)?;
        ensure!(frame < ep.len(), "episode {} has {} frames, frame {frame} asked for", ep.index, ep.len());
        if self.cameras.is_empty() {
            return Ok(Vec::new());
        }
        let group = ep.row_group_starts.partition_point(|start| *start <= frame) - 1;
        let images = self.row_group_images(episode, group)?;
        let row = &images[frame - ep.row_group_starts[group]];
        Ok(self.cameras.keys().zip(row).filter_map(|(cam, bytes)| Some((cam.clone(), bytes.clone()?))).collect())
    }

    /// The cached candidates of episode `episode` (a position in [`Self::episodes`]) from
    /// `candidates/episode_XXXXXX.safetensors`, or None when there is no such file.
    pub fn candidates(&self, episode: usize) -> Result<Option<CachedCandidates>> {
        let ep = self.episode(episode)?;
        let path = self.candidates_path(ep.index);
        if !path.exists() {
            return Ok(None);
        }
        let bytes = std::fs::read(&path).map_err(|e| anyhow!("reading {}: {e}", path.display()))?;
        let tensors = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| anyhow!("{}: not a safetensors file: {e}", path.display()))?;
        let view = tensors.tensor(CANDIDATES_TENSOR).map_err(|_| {
            anyhow!("{}: no tensor {CANDIDATES_TENSOR:?} (expected f32 [frames, N, H, action_dim])", path.display())
        })?;
        ensure!(
            view.dtype() == safetensors::Dtype::F32,
            "{}: tensor {CANDIDATES_TENSOR:?} is {:?}, expected F32",
            path.display(),
            view.dtype()
        );
        let shape = view.shape().to_vec();
        ensure!(
            shape.len() == 4,
            "{}: tensor {CANDIDATES_TENSOR:?} has shape {shape:?}, expected [frames, N, H, action_dim]",
            path.display()
        );
        ensure!(
            shape[0] == ep.len(),
            "{}: tensor {CANDIDATES_TENSOR:?} has shape {shape:?}: {} frames, but episode {} has {} frames",
            path.display(),
            shape[0],
            ep.index,
            ep.len()
        );
        ensure!(
            shape[3] == self.action_dim,
            "{}: tensor {CANDIDATES_TENSOR:?} has shape {shape:?}: action_dim {}, but the dataset's {:?} is {}-D",
            path.display(),
            shape[3],
            self.action_column,
            self.action_dim
        );
        ensure!(
            shape[1] > 0 && shape[2] > 0,
            "{}: tensor {CANDIDATES_TENSOR:?} has shape {shape:?}: N and H must be at least 1",
            path.display()
        );
        let actions: Vec<f32> =
            view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        if let Some(i) = actions.iter().position(|v| !v.is_finite()) {
            bail!("{}: candidate value #{i} is {}; candidates must be finite", path.display(), actions[i]);
        }
        Ok(Some(CachedCandidates {
            path,
            num_frames: shape[0],
            num_candidates: shape[1],
            horizon: shape[2],
            action_dim: shape[3],
            actions,
        }))
    }

    /// Where the candidates of the episode with `episode_index` live.
    pub fn candidates_path(&self, episode_index: usize) -> PathBuf {
        candidates_path(&self.root, episode_index)
    }

    fn episode(&self, episode: usize) -> Result<&Episode> {
        self.episodes
            .get(episode)
            .ok_or_else(|| anyhow!("episode position {episode} out of range: the dataset has {}", self.episodes.len()))
    }

    fn row_group_images(&self, episode: usize, group: usize) -> Result<RowGroupImages> {
        let key = (episode, group);
        {
            let mut cache = self.image_cache.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(pos) = cache.iter().position(|(k, _)| *k == key) {
                let hit = cache.remove(pos).expect("position is in range");
                let images = hit.1.clone();
                cache.push_back(hit);
                return Ok(images);
            }
        }
        // Read without holding the lock, so loader threads can read different row groups at once.
        let images = Arc::new(self.read_row_group_images(&self.episodes[episode], group)?);
        let mut cache = self.image_cache.lock().unwrap_or_else(|e| e.into_inner());
        if !cache.iter().any(|(k, _)| *k == key) {
            if cache.len() >= self.cache_capacity {
                cache.pop_front();
            }
            cache.push_back((key, images.clone()));
        }
        Ok(images)
    }

    fn read_row_group_images(&self, ep: &Episode, group: usize) -> Result<Vec<Vec<Option<Vec<u8>>>>> {
        let file = &ep.data_file;
        let features: Vec<&str> = self
            .cameras
            .values()
            .map(|c| match c {
                CameraSource::Image { feature } => Ok(feature.as_str()),
                CameraSource::Video { feature } => Err(video_unsupported(feature)),
            })
            .collect::<Result<_>>()?;
        let reader = open_parquet(file)?;
        let projection = projection(&reader, &features, file)?;
        let row_group =
            reader.get_row_group(group).with_context(|| format!("{}: reading row group {group}", file.display()))?;
        let rows = row_group
            .get_row_iter(Some(projection))
            .with_context(|| format!("{}: reading row group {group}", file.display()))?;
        let first = ep.row_group_starts[group];
        let mut out = Vec::new();
        for (i, row) in rows.enumerate() {
            let row = row.with_context(|| format!("{}: reading row {}", file.display(), first + i))?;
            let mut cams = Vec::with_capacity(features.len());
            for feature in &features {
                let field = column(&row, feature).ok_or_else(|| missing_column(file, feature))?;
                let image = image_bytes(field, &self.root, file.parent())
                    .map_err(|e| anyhow!("{}: column {feature:?}, frame {}: {e:#}", file.display(), first + i))?;
                cams.push(image);
            }
            out.push(cams);
        }
        Ok(out)
    }
}

/// Where the candidates of the episode with `episode_index` of the dataset at `root` live.
pub fn candidates_path(root: &Path, episode_index: usize) -> PathBuf {
    root.join(CANDIDATES_DIR).join(format!("episode_{episode_index:06}.safetensors"))
}

// ---------------------------------------------------------------------------------------------------------
// Metadata.

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path)
        .map_err(|e| anyhow!("reading {}: {e} (is this a LeRobot v2.1 dataset?)", path.display()))
}

fn read_jsonl<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let text = read_text(path)?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| anyhow!("{} line {}: {e}", path.display(), i + 1)))
        .collect()
}

fn vector_feature_dim(info: &DatasetInfo, column: &str, info_path: &Path) -> Result<usize> {
    let f = info.features.get(column).ok_or_else(|| {
        anyhow!(
            "{}: no feature {column:?}; the dataset's features are {:?}",
            info_path.display(),
            info.features.keys().collect::<Vec<_>>()
        )
    })?;
    ensure!(
        matches!(f.dtype.as_str(), "float32" | "float64"),
        "{}: feature {column:?} has dtype {:?}, expected float32",
        info_path.display(),
        f.dtype
    );
    ensure!(
        f.shape.len() == 1 && f.shape[0] > 0,
        "{}: feature {column:?} has shape {:?}, expected [dim]",
        info_path.display(),
        f.shape
    );
    Ok(f.shape[0])
}

fn is_camera_dtype(dtype: &str) -> bool {
    matches!(dtype, "image" | "video")
}

fn resolve_cameras(
    info: &DatasetInfo,
    wanted: &BTreeMap<String, String>,
    info_path: &Path,
) -> Result<BTreeMap<String, CameraSource>> {
    let source = |feature: &str, f: &FeatureInfo| match f.dtype.as_str() {
        "video" => CameraSource::Video { feature: feature.to_string() },
        _ => CameraSource::Image { feature: feature.to_string() },
    };
    if wanted.is_empty() {
        return Ok(info
            .features
            .iter()
            .filter(|(_, f)| is_camera_dtype(&f.dtype))
            .filter_map(|(k, f)| Some((k.strip_prefix(CAMERA_PREFIX)?.to_string(), source(k, f))))
            .collect());
    }
    let available: Vec<&String> =
        info.features.iter().filter(|(_, f)| is_camera_dtype(&f.dtype)).map(|(k, _)| k).collect();
    wanted
        .iter()
        .map(|(camera, feature)| {
            let f = info.features.get(feature).ok_or_else(|| {
                anyhow!(
                    "{}: camera {camera:?} maps to feature {feature:?}, which does not exist; image/video features: \
                     {available:?}",
                    info_path.display()
                )
            })?;
            ensure!(
                is_camera_dtype(&f.dtype),
                "{}: camera {camera:?} maps to feature {feature:?} of dtype {:?}, expected image or video",
                info_path.display(),
                f.dtype
            );
            Ok((camera.clone(), source(feature, f)))
        })
        .collect()
}

/// Looks `ffmpeg` up on PATH.
pub fn find_ffmpeg() -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|d| d.join("ffmpeg")).find(|p| p.is_file())
}

fn video_unsupported(feature: &str) -> anyhow::Error {
    match find_ffmpeg() {
        None => anyhow!(
            "camera feature {feature:?} is video-backed (dtype \"video\", mp4 under videos/); decoding it needs \
             ffmpeg, which is not on PATH: install ffmpeg (e.g. `apt-get install ffmpeg`), or map only image \
             features in DatasetSpec::cameras"
        ),
        Some(ffmpeg) => anyhow!(
            "camera feature {feature:?} is video-backed (dtype \"video\"); ffmpeg is at {} but decoding video \
             features is not implemented yet: re-export the dataset with image features, or map only image \
             features in DatasetSpec::cameras",
            ffmpeg.display()
        ),
    }
}

fn check_video_cameras(root: &Path, info: &DatasetInfo, cameras: &BTreeMap<String, CameraSource>) -> Result<()> {
    for (camera, source) in cameras {
        let CameraSource::Video { feature } = source else { continue };
        let example = info.video_path.as_deref().and_then(|t| {
            let values = [
                ("episode_chunk", TemplateValue::Int(0)),
                ("chunk_index", TemplateValue::Int(0)),
                ("episode_index", TemplateValue::Int(0)),
                ("video_key", TemplateValue::Str(feature)),
            ];
            format_template(t, &values).ok()
        });
        let example = example.map(|e| format!(" (e.g. {})", root.join(e).display())).unwrap_or_default();
        bail!("{}: camera {camera:?}: {}{example}", root.display(), video_unsupported(feature));
    }
    Ok(())
}

#[derive(Debug, Clone, Copy)]
enum TemplateValue<'a> {
    Int(usize),
    Str(&'a str),
}

/// Python `str.format` for the `{name}` / `{name:03d}` fields LeRobot's path templates use.
fn format_template(template: &str, values: &[(&str, TemplateValue<'_>)]) -> Result<String> {
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..].find('}').ok_or_else(|| anyhow!("unclosed '{{' in {template:?}"))? + open;
        let field = &rest[open + 1..close];
        let (name, format) = field.split_once(':').unwrap_or((field, ""));
        let value = values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
            .ok_or_else(|| anyhow!("unknown field {{{name}}} in {template:?}"))?;
        match value {
            TemplateValue::Str(s) => out.push_str(s),
            TemplateValue::Int(v) => {
                let spec = format.strip_suffix('d').unwrap_or(format);
                if spec.is_empty() {
                    out.push_str(&v.to_string());
                } else {
                    let width: usize = spec.trim_start_matches('0').parse().unwrap_or(0);
                    if spec.starts_with('0') {
                        out.push_str(&format!("{v:0width$}"));
                    } else {
                        out.push_str(&format!("{v:width$}"));
                    }
                }
            }
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

// ---------------------------------------------------------------------------------------------------------
// Parquet.

struct Columns<'a> {
    action: &'a str,
    state: &'a str,
    subtask: &'a str,
    action_dim: usize,
    state_dim: usize,
}

fn open_parquet(path: &Path) -> Result<SerializedFileReader<File>> {
    let file = File::open(path).map_err(|e| anyhow!("opening {}: {e}", path.display()))?;
    SerializedFileReader::new(file).map_err(|e| anyhow!("{}: not a parquet file: {e}", path.display()))
}

fn has_column(reader: &SerializedFileReader<File>, name: &str) -> bool {
    reader.metadata().file_metadata().schema().get_fields().iter().any(|f| f.name() == name)
}

fn missing_column(file: &Path, name: &str) -> anyhow::Error {
    anyhow!("{}: missing column {name:?}", file.display())
}

/// A projection of the file schema onto the top-level `columns` (each must exist).
fn projection(reader: &SerializedFileReader<File>, columns: &[&str], file: &Path) -> Result<SchemaType> {
    let schema = reader.metadata().file_metadata().schema();
    let fields = columns
        .iter()
        .map(|name| {
            schema.get_fields().iter().find(|f| f.name() == *name).cloned().ok_or_else(|| {
                let have: Vec<&str> = schema.get_fields().iter().map(|f| f.name()).collect();
                anyhow!("{}: missing column {name:?}; its columns are {have:?}", file.display())
            })
        })
        .collect::<Result<Vec<_>>>()?;
    SchemaType::group_type_builder(schema.name())
        .with_fields(fields)
        .build()
        .with_context(|| format!("{}: building a column projection", file.display()))
}

fn column<'r>(row: &'r Row, name: &str) -> Option<&'r Field> {
    row.get_column_iter().find(|(n, _)| n.as_str() == name).map(|(_, f)| f)
}

fn field_f64(field: &Field) -> Option<f64> {
    Some(match field {
        Field::Float(v) => *v as f64,
        Field::Double(v) => *v,
        Field::Float16(v) => v.to_f64(),
        Field::ListInternal(l) if l.len() == 1 => return field_f64(&l.elements()[0]),
        other => return field_i64(other).map(|v| v as f64),
    })
}

fn field_i64(field: &Field) -> Option<i64> {
    Some(match field {
        Field::Byte(v) => *v as i64,
        Field::Short(v) => *v as i64,
        Field::Int(v) => *v as i64,
        Field::Long(v) => *v,
        Field::UByte(v) => *v as i64,
        Field::UShort(v) => *v as i64,
        Field::UInt(v) => *v as i64,
        Field::ULong(v) => i64::try_from(*v).ok()?,
        Field::ListInternal(l) if l.len() == 1 => return field_i64(&l.elements()[0]),
        _ => return None,
    })
}

fn field_vector(field: &Field, dim: usize) -> std::result::Result<Vec<f32>, String> {
    let Field::ListInternal(list) = field else {
        return Err(format!("expected a list of {dim} floats, got {field}"));
    };
    if list.len() != dim {
        return Err(format!("expected {dim} values, got {}", list.len()));
    }
    list.elements()
        .iter()
        .map(|v| match v {
            Field::Float(x) => Ok(*x),
            Field::Double(x) => Ok(*x as f32),
            Field::Float16(x) => Ok(x.to_f32()),
            other => Err(format!("expected float values, got {other}")),
        })
        .collect()
}

/// Subtask names RoboCOIN uses for "no subtask here"; frames pointing at them count as unannotated.
pub fn is_placeholder_subtask(name: &str) -> bool {
    let n = name.trim().trim_end_matches('.').trim().to_ascii_lowercase();
    n.is_empty() || matches!(n.as_str(), "null" | "none" | "nan")
}

/// One `subtask_annotation` value -> the active subtask index: an int, or a list of ints of which the first
/// that is neither negative nor a placeholder name counts; null, empty, -1 and placeholders mean "none".
pub fn parse_subtask_field(field: &Field, subtasks: &BTreeMap<usize, String>) -> Option<usize> {
    match field {
        Field::ListInternal(list) => first_subtask(list.elements().iter().filter_map(field_i64), subtasks),
        other => first_subtask(field_i64(other), subtasks),
    }
}

/// The first of `values` that is neither negative nor a placeholder subtask.
fn first_subtask(values: impl IntoIterator<Item = i64>, subtasks: &BTreeMap<usize, String>) -> Option<usize> {
    values.into_iter().filter_map(|i| usize::try_from(i).ok()).find(|i| match subtasks.get(i) {
        Some(name) => !is_placeholder_subtask(name),
        None => true,
    })
}

fn image_bytes(field: &Field, root: &Path, parquet_dir: Option<&Path>) -> Result<Option<Vec<u8>>> {
    match field {
        Field::Null => Ok(None),
        Field::Bytes(b) => Ok(Some(b.data().to_vec())),
        Field::Group(row) => {
            let mut path = None;
            for (name, value) in row.get_column_iter() {
                match (name.as_str(), value) {
                    ("bytes", Field::Bytes(b)) if !b.data().is_empty() => return Ok(Some(b.data().to_vec())),
                    ("path", Field::Str(p)) if !p.is_empty() => path = Some(p.clone()),
                    _ => {}
                }
            }
            // Not embedded: `path` points at a file (relative to the dataset root or the parquet file).
            let Some(path) = path else { return Ok(None) };
            let candidates = [Some(PathBuf::from(&path)), Some(root.join(&path)), parquet_dir.map(|d| d.join(&path))];
            for c in candidates.into_iter().flatten() {
                if c.is_file() {
                    return std::fs::read(&c).map(Some).with_context(|| format!("reading {}", c.display()));
                }
            }
            bail!("image has no bytes and its path {path:?} does not exist")
        }
        other => bail!("expected an image struct {{bytes, path}}, got {}", short(other)),
    }
}

fn short(field: &Field) -> String {
    let s = field.to_string();
    if s.len() > 80 {
        format!("{}...", &s[..s.char_indices().nth(77).map_or(s.len(), |(i, _)| i)])
    } else {
        s
    }
}

fn read_episode(
    file: &Path,
    line: &EpisodeLine,
    fps: f64,
    cols: &Columns<'_>,
    tasks: &BTreeMap<usize, String>,
    subtasks: &BTreeMap<usize, String>,
    has_subtask_file: bool,
) -> Result<Episode> {
    let reader = open_parquet(file)?;
    let has_subtask_column = has_column(&reader, cols.subtask);
    match (has_subtask_column, has_subtask_file) {
        (true, false) => bail!(
            "{}: has a {:?} column but {SUBTASKS_PATH} (the subtask names) is missing",
            file.display(),
            cols.subtask
        ),
        (false, true) => bail!(
            "{}: missing column {:?}, which {SUBTASKS_PATH} implies (set DatasetSpec::subtask_column if it is named \
             differently)",
            file.display(),
            cols.subtask
        ),
        _ => {}
    }
    let has_task_column = has_column(&reader, "task_index");
    let mut names = vec![cols.action, cols.state, "frame_index", "episode_index", "timestamp"];
    if has_task_column {
        names.push("task_index");
    }
    if has_subtask_column {
        names.push(cols.subtask);
    }
    let projection = projection(&reader, &names, file)?;

    let mut row_group_starts = Vec::with_capacity(reader.num_row_groups());
    let mut total = 0usize;
    for g in reader.metadata().row_groups() {
        row_group_starts.push(total);
        total += usize::try_from(g.num_rows()).unwrap_or(0);
    }
    ensure!(
        total == line.length,
        "{}: {total} rows, but {EPISODES_PATH} says episode {} has length {}",
        file.display(),
        line.episode_index,
        line.length
    );
    ensure!(total > 0, "{}: episode {} has no frames", file.display(), line.episode_index);

    let mut actions = Vec::with_capacity(total);
    let mut states = Vec::with_capacity(total);
    let mut subtask = Vec::with_capacity(total);
    let mut timestamps = Vec::with_capacity(total);
    let mut first_task = None;
    let rows = reader.get_row_iter(Some(projection)).with_context(|| format!("{}: reading rows", file.display()))?;
    for (i, row) in rows.enumerate() {
        let row = row.with_context(|| format!("{}: reading row {i}", file.display()))?;
        let get = |name: &str| column(&row, name).ok_or_else(|| missing_column(file, name));
        let bad = |name: &str, msg: String| anyhow!("{}: column {name:?}, row {i}: {msg}", file.display());

        let frame = field_i64(get("frame_index")?).ok_or_else(|| bad("frame_index", "expected an integer".into()))?;
        ensure!(
            frame == i as i64,
            "{}: row {i} has frame_index {frame}; frames must be stored in order 0, 1, 2, ...",
            file.display()
        );
        let ep = field_i64(get("episode_index")?).ok_or_else(|| bad("episode_index", "expected an integer".into()))?;
        ensure!(
            ep == line.episode_index as i64,
            "{}: row {i} has episode_index {ep}, expected {}",
            file.display(),
            line.episode_index
        );
        actions.push(field_vector(get(cols.action)?, cols.action_dim).map_err(|m| bad(cols.action, m))?);
        states.push(field_vector(get(cols.state)?, cols.state_dim).map_err(|m| bad(cols.state, m))?);
        timestamps.push(field_f64(get("timestamp")?).ok_or_else(|| bad("timestamp", "expected a number".into()))?);
        if has_subtask_column {
            let field = get(cols.subtask)?;
            let index = parse_subtask_field(field, subtasks);
            if let Some(ix) = index {
                ensure!(
                    subtasks.contains_key(&ix),
                    "{}: column {:?}, row {i}: subtask index {ix} is not in {SUBTASKS_PATH}",
                    file.display(),
                    cols.subtask
                );
            }
            subtask.push(index);
        } else {
            subtask.push(None);
        }
        if i == 0 && has_task_column {
            let t = field_i64(get("task_index")?).ok_or_else(|| bad("task_index", "expected an integer".into()))?;
            first_task = Some(t);
        }
    }
    ensure!(actions.len() == total, "{}: read {} rows of {total}", file.display(), actions.len());

    let task = match first_task {
        Some(t) => usize::try_from(t)
            .ok()
            .and_then(|t| tasks.get(&t))
            .cloned()
            .ok_or_else(|| anyhow!("{}: task_index {t} is not in {TASKS_PATH}", file.display()))?,
        None => line.tasks.first().cloned().ok_or_else(|| {
            anyhow!(
                "{}: no task_index column and {EPISODES_PATH} lists no task for episode {}",
                file.display(),
                line.episode_index
            )
        })?,
    };

    Ok(Episode {
        index: line.episode_index,
        task,
        fps,
        actions,
        states,
        subtask,
        timestamps,
        data_file: file.to_path_buf(),
        row_group_starts,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_format_like_python() {
        let v = [("episode_chunk", TemplateValue::Int(1)), ("episode_index", TemplateValue::Int(1234))];
        assert_eq!(
            format_template("data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet", &v).unwrap(),
            "data/chunk-001/episode_001234.parquet"
        );
        let v = [("video_key", TemplateValue::Str("observation.images.top")), ("episode_index", TemplateValue::Int(7))];
        assert_eq!(
            format_template("videos/{video_key}/ep{episode_index}.mp4", &v).unwrap(),
            "videos/observation.images.top/ep7.mp4"
        );
        assert!(format_template("{nope}", &v).is_err());
        assert!(format_template("{episode_index", &v).is_err());
    }

    #[test]
    fn subtask_values_in_every_form() {
        let names: BTreeMap<usize, String> =
            [(0, "grasp".to_string()), (1, "place".to_string()), (2, "null.".to_string())].into();
        assert_eq!(parse_subtask_field(&Field::Int(1), &names), Some(1));
        assert_eq!(parse_subtask_field(&Field::Long(0), &names), Some(0));
        assert_eq!(parse_subtask_field(&Field::Int(-1), &names), None);
        assert_eq!(parse_subtask_field(&Field::Null, &names), None);
        assert_eq!(parse_subtask_field(&Field::Int(2), &names), None, "a placeholder name is no annotation");
        // Lists (RoboCOIN's shape-[5] column): the first usable entry.
        assert_eq!(first_subtask([1, 0], &names), Some(1));
        assert_eq!(first_subtask([], &names), None);
        assert_eq!(first_subtask([-1, -1], &names), None);
        assert_eq!(first_subtask([2, 0], &names), Some(0));
        assert_eq!(first_subtask([2, 2, 2], &names), None);
        // An index missing from the names is returned, and rejected by the reader with the file named.
        assert_eq!(parse_subtask_field(&Field::Int(9), &names), Some(9));
    }

    #[test]
    fn placeholders() {
        for p in ["null", "null.", "NULL", " None ", "", "nan"] {
            assert!(is_placeholder_subtask(p), "{p:?}");
        }
        assert!(!is_placeholder_subtask("End"));
        assert!(!is_placeholder_subtask("grasp the cup"));
    }
}
