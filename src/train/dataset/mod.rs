//! A reader for **LeRobot v3.0 and v2.1** datasets, with image- or video-backed cameras, RoboCOIN's subtask
//! annotations and this project's cached base-policy candidates.
//!
//! Layout read (paths relative to the dataset root; the version is `meta/info.json`'s `codebase_version`, see
//! [`Layout`]):
//! - `meta/info.json`: fps, features (dtype / shape / names / info), the `data_path` and `video_path` templates,
//!   `chunks_size`, totals;
//! - v2.0 / v2.1: `meta/episodes.jsonl` (`{episode_index, tasks: [..], length}` per line, and an optional
//!   `success`: false for a recorded rollout that failed), `meta/tasks.jsonl`
//!   (`{task_index, task}`), a parquet file per episode and an mp4 per episode and video camera;
//! - v3.0 (lerobot >= 0.4): `meta/episodes/chunk-*/file-*.parquet` (one row per episode: `length`, its data file's
//!   `data/chunk_index` / `data/file_index`, and per video key `videos/<key>/chunk_index`, `file_index` and
//!   `from_timestamp`), `meta/tasks.parquet`; several episodes share each parquet file (rows are selected by
//!   `episode_index`) and each mp4 (an episode starts at its `from_timestamp`);
//! - data rows: the state and action columns (float lists or shape-[1] scalars, assembled by a
//!   [`ColumnMapping`]), `timestamp`, `frame_index`, `episode_index`, `task_index`, and camera features of dtype
//!   `image` stored as structs `{bytes: binary, path: string}` (HF `datasets.Image`); cameras of dtype `video`
//!   are decoded with the ffmpeg CLI ([`video`]);
//! - `annotations/subtask_annotations.jsonl` (RoboCOIN): `{subtask_index, subtask}` per line, with a per-frame
//!   `subtask_annotation` column of subtask indices (a scalar, or a list padded with -1 or a `"null."` subtask);
//! - `candidates/episode_XXXXXX.safetensors` (this project): tensor `actions`, f32 `[frames, N, H, action_dim]`.
//!
//! Numeric columns are read eagerly at [`LeRobotDataset::open`]; images are read lazily, one parquet row group
//! or one episode of one video at a time, through bounded caches, so a dataset need not fit in memory.
//!
//! Episodes are addressed by their **position** in [`LeRobotDataset::episodes`] (sorted by `episode_index`),
//! not by `episode_index`; the two coincide for a complete dataset.

mod cache;
mod columns;
mod layout;
mod rows;
mod table;
pub mod video;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, bail, ensure, Context, Result};
use parquet::file::reader::FileReader;
use serde::{Deserialize, Serialize};

use crate::preprocess::ImageData;

use self::cache::LruCache;
pub use self::columns::{ColumnMapping, ColumnSlice};
pub use self::layout::{Layout, VideoSpan, EPISODES_V3_DIR, TASKS_V3_PATH};
pub use self::rows::{is_placeholder_subtask, parse_subtask_field};
use self::table::{column, image_bytes, missing_column, open_parquet, projection};
use self::video::{decode_clip, ClipRequest, INSTALL_HINT};
pub use self::video::{find_ffmpeg, DecodedClip};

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
/// Bytes of decoded video kept in memory by default: a few episodes of three 640x480 cameras.
pub const DEFAULT_VIDEO_CACHE_BYTES: usize = 2 << 30;

/// What to read and how the dataset's columns map to the critic's inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSpec {
    pub root: PathBuf,
    /// Absolute actions (default: the whole `action` column).
    pub action_column: ColumnMapping,
    /// Absolute states (default: the whole `observation.state` column).
    pub state_column: ColumnMapping,
    /// Per-frame subtask-index column (default `subtask_annotation`).
    pub subtask_column: String,
    /// Critic camera (e.g. `base_0_rgb`) -> dataset feature (e.g. `observation.images.cam_high`). Empty = auto:
    /// every image/video feature named `observation.images.<camera>` maps to `<camera>`.
    pub cameras: BTreeMap<String, String>,
    /// Row groups of decoded-from-parquet image bytes to keep (at least 1).
    pub image_cache_row_groups: usize,
    /// Bytes of decoded video frames to keep (the episode being read is kept whatever its size).
    pub video_cache_bytes: usize,
    /// The ffmpeg executable for video features; None = `ffmpeg` on PATH.
    pub ffmpeg: Option<PathBuf>,
}

impl DatasetSpec {
    /// The defaults for a dataset at `root`.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self {
            root: root.into(),
            action_column: ColumnMapping::column("action"),
            state_column: ColumnMapping::column("observation.state"),
            subtask_column: "subtask_annotation".into(),
            cameras: BTreeMap::new(),
            image_cache_row_groups: DEFAULT_IMAGE_CACHE_ROW_GROUPS,
            video_cache_bytes: DEFAULT_VIDEO_CACHE_BYTES,
            ffmpeg: None,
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
    /// RoboCOIN: episodes listed in the episode metadata that were dropped in quality control; skipped.
    #[serde(default)]
    pub discarded_episode_indices: Vec<usize>,
}

/// One episode's numeric data, read eagerly. Images are read through [`LeRobotDataset::frame_images`].
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// `episode_index`.
    pub index: usize,
    /// The task of the episode's first frame (`task_index` -> the tasks file).
    pub task: String,
    pub fps: f64,
    /// Absolute actions, one `Vec` of the action mapping's width per frame.
    pub actions: Vec<Vec<f32>>,
    /// Absolute states, one per frame.
    pub states: Vec<Vec<f32>>,
    /// Active subtask index per frame (None: not annotated).
    pub subtask: Vec<Option<usize>>,
    /// `timestamp` per frame, in seconds from the episode start.
    pub timestamps: Vec<f64>,
    /// The parquet file holding the episode's rows (shared with other episodes in v3.0).
    pub data_file: PathBuf,
    /// Row of `data_file` that holds frame 0; the frames follow it.
    pub first_row: usize,
    /// First row of each parquet row group of `data_file`, ascending (images are read a row group at a time).
    pub row_group_starts: Arc<[usize]>,
    /// Video feature of each video camera -> where the episode is in its mp4.
    pub videos: BTreeMap<String, VideoSpan>,
    /// Whether the episode completed its task (false: the subtask active at its end was never finished, so
    /// reaching the end earns nothing).
    pub success: bool,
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
    /// mp4 files under `videos/` (from `video_path`), frames of `height` x `width` (from `meta/info.json`).
    Video { feature: String, height: u32, width: u32 },
}

impl CameraSource {
    pub fn feature(&self) -> &str {
        match self {
            Self::Image { feature } | Self::Video { feature, .. } => feature,
        }
    }

    pub fn is_video(&self) -> bool {
        matches!(self, Self::Video { .. })
    }
}

/// One camera's image at one frame.
#[derive(Debug, Clone)]
pub enum FrameImage {
    /// PNG/JPEG bytes, as stored in the parquet file.
    Encoded(Vec<u8>),
    /// Frame `frame` of a decoded video clip.
    Decoded { clip: Arc<DecodedClip>, frame: usize },
}

impl FrameImage {
    /// The image as the preprocessor takes it.
    pub fn image_data(&self) -> ImageData<'_> {
        match self {
            Self::Encoded(bytes) => ImageData::Encoded(bytes),
            Self::Decoded { clip, frame } => {
                ImageData::Raw { height: clip.height, width: clip.width, rgb8: clip.frame(*frame) }
            }
        }
    }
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

/// Image bytes of one parquet row group: [row in group][image camera, in `cameras` order].
type RowGroupImages = Vec<Vec<Option<Vec<u8>>>>;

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
    /// Width of the assembled action vector.
    pub action_dim: usize,
    /// Width of the assembled state vector.
    pub state_dim: usize,
    action_column: String,
    /// Set when a camera is video-backed.
    ffmpeg: Option<PathBuf>,
    /// (data file, row group) -> its images.
    image_cache: LruCache<(PathBuf, usize), RowGroupImages>,
    /// (episode position, feature) -> the decoded episode.
    video_cache: LruCache<(usize, String), DecodedClip>,
}

impl LeRobotDataset {
    /// Reads the metadata and every episode's numeric columns, and validates them (video files included: each
    /// must exist, and ffmpeg must be there to decode them).
    pub fn open(spec: &DatasetSpec) -> Result<Self> {
        let root = spec.root.clone();
        let info_path = root.join(INFO_PATH);
        let info: DatasetInfo = serde_json::from_str(&read_text(&info_path)?)
            .map_err(|e| anyhow!("{}: not a LeRobot info.json: {e}", info_path.display()))?;
        let layout = Layout::of(&info.codebase_version).with_context(|| root.display().to_string())?;
        ensure!(info.fps > 0.0, "{}: fps must be positive, got {}", info_path.display(), info.fps);
        let fps = info.fps;

        let action = spec.action_column.resolve(&info, "action_column", &info_path)?;
        let state = spec.state_column.resolve(&info, "state_column", &info_path)?;
        let cameras = resolve_cameras(&info, &spec.cameras, &info_path)?;
        let video_features: Vec<&str> = cameras.values().filter(|c| c.is_video()).map(CameraSource::feature).collect();
        let ffmpeg = if video_features.is_empty() {
            None
        } else {
            Some(locate_ffmpeg(spec.ffmpeg.as_deref(), &video_features)?)
        };

        let tasks = layout.read_tasks(&root)?;
        let mut metas = layout.read_episodes(&root, &info, &video_features)?;
        metas.retain(|e| !info.discarded_episode_indices.contains(&e.episode_index));
        metas.sort_by_key(|e| e.episode_index);
        if let Some(w) = metas.windows(2).find(|w| w[0].episode_index == w[1].episode_index) {
            bail!("{}: episode_index {} is listed twice", root.join(&w[0].listed_in).display(), w[0].episode_index);
        }
        for meta in &metas {
            for (feature, span) in &meta.videos {
                ensure!(
                    span.file.is_file(),
                    "video file {} (feature {feature:?}, episode {}) is missing",
                    span.file.display(),
                    meta.episode_index
                );
            }
        }

        let subtasks_path = root.join(SUBTASKS_PATH);
        let has_subtask_file = subtasks_path.exists();
        let subtasks: BTreeMap<usize, String> = if has_subtask_file {
            read_jsonl::<SubtaskLine>(&subtasks_path)?.into_iter().map(|s| (s.subtask_index, s.subtask)).collect()
        } else {
            BTreeMap::new()
        };
        let row_spec = rows::RowSpec {
            action: &action,
            state: &state,
            subtask_column: &spec.subtask_column,
            tasks: &tasks,
            subtasks: &subtasks,
            has_subtask_file,
            fps,
            skipped: &info.discarded_episode_indices,
        };
        let episodes = rows::read_episodes(&metas, &row_spec)?;

        Ok(Self {
            root,
            info,
            fps,
            episodes,
            tasks,
            subtasks,
            cameras,
            action_dim: action.dim,
            state_dim: state.dim,
            action_column: spec.action_column.to_string(),
            ffmpeg,
            image_cache: LruCache::new(spec.image_cache_row_groups.max(1)),
            video_cache: LruCache::new(spec.video_cache_bytes),
        })
    }

    /// Total frames over all episodes.
    pub fn num_frames(&self) -> usize {
        self.episodes.iter().map(Episode::len).sum()
    }

    /// The image of every camera at `frame` of episode `episode` (a position in [`Self::episodes`]), in the
    /// critic cameras' order: encoded bytes (PNG/JPEG, as stored) for image features, decoded RGB for video
    /// features (the episode is decoded once and cached). An image camera whose value is null at this frame is
    /// left out (the critic masks a missing camera).
    pub fn frame_images(&self, episode: usize, frame: usize) -> Result<Vec<(String, FrameImage)>> {
        let ep = self.episode(episode)?;
        ensure!(frame < ep.len(), "episode {} has {} frames, frame {frame} asked for", ep.index, ep.len());
        let mut images = self.image_row(ep, frame)?.into_iter();
        let mut out = Vec::with_capacity(self.cameras.len());
        for (camera, source) in &self.cameras {
            let image = match source {
                CameraSource::Image { .. } => match images.next().flatten() {
                    Some(bytes) => FrameImage::Encoded(bytes),
                    None => continue,
                },
                CameraSource::Video { feature, height, width } => {
                    let clip = self.video_cache.get_or_load(
                        &(episode, feature.clone()),
                        || self.decode_episode(ep, feature, *height, *width),
                        |clip| clip.rgb8.len(),
                    )?;
                    FrameImage::Decoded { clip, frame }
                }
            };
            out.push((camera.clone(), image));
        }
        Ok(out)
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

    /// The images of the image cameras (in `cameras` order) at `frame` of `ep`, through the row-group cache.
    fn image_row(&self, ep: &Episode, frame: usize) -> Result<Vec<Option<Vec<u8>>>> {
        if self.cameras.values().all(CameraSource::is_video) {
            return Ok(Vec::new());
        }
        let row = ep.first_row + frame;
        let group = ep.row_group_starts.partition_point(|start| *start <= row) - 1;
        let first = ep.row_group_starts[group];
        let images = self.image_cache.get_or_load(
            &(ep.data_file.clone(), group),
            || self.read_row_group_images(&ep.data_file, group, first),
            |_| 1,
        )?;
        Ok(images[row - first].clone())
    }

    fn read_row_group_images(&self, file: &Path, group: usize, first: usize) -> Result<RowGroupImages> {
        let features: Vec<&str> = self.cameras.values().filter(|c| !c.is_video()).map(CameraSource::feature).collect();
        let reader = open_parquet(file)?;
        let projection = projection(&reader, &features, file)?;
        let row_group =
            reader.get_row_group(group).with_context(|| format!("{}: reading row group {group}", file.display()))?;
        let rows = row_group
            .get_row_iter(Some(projection))
            .with_context(|| format!("{}: reading row group {group}", file.display()))?;
        let mut out = Vec::new();
        for (i, row) in rows.enumerate() {
            let row = row.with_context(|| format!("{}: reading row {}", file.display(), first + i))?;
            let mut cams = Vec::with_capacity(features.len());
            for feature in &features {
                let field = column(&row, feature).ok_or_else(|| missing_column(file, feature))?;
                let image = image_bytes(field, &self.root, file.parent())
                    .map_err(|e| anyhow!("{}: column {feature:?}, row {}: {e:#}", file.display(), first + i))?;
                cams.push(image);
            }
            out.push(cams);
        }
        Ok(out)
    }

    /// Every frame of `ep` of video `feature`, in one ffmpeg call.
    fn decode_episode(&self, ep: &Episode, feature: &str, height: u32, width: u32) -> Result<DecodedClip> {
        let span = ep.videos.get(feature).ok_or_else(|| anyhow!("episode {} has no {feature:?} video", ep.index))?;
        let ffmpeg = self.ffmpeg.as_deref().ok_or_else(|| anyhow!("no ffmpeg was located for {feature:?}"))?;
        decode_clip(&ClipRequest {
            ffmpeg,
            file: &span.file,
            feature,
            from_timestamp: span.from_timestamp,
            fps: self.fps,
            frames: ep.len(),
            height,
            width,
        })
        .with_context(|| format!("episode {}", ep.index))
    }
}

/// Where the candidates of the episode with `episode_index` of the dataset at `root` live.
pub fn candidates_path(root: &Path, episode_index: usize) -> PathBuf {
    root.join(CANDIDATES_DIR).join(format!("episode_{episode_index:06}.safetensors"))
}

// ---------------------------------------------------------------------------------------------------------
// Metadata.

#[derive(Debug, Deserialize)]
struct SubtaskLine {
    subtask_index: usize,
    subtask: String,
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| anyhow!("reading {}: {e} (is this a LeRobot dataset?)", path.display()))
}

fn read_jsonl<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let text = read_text(path)?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| anyhow!("{} line {}: {e}", path.display(), i + 1)))
        .collect()
}

fn is_camera_dtype(dtype: &str) -> bool {
    matches!(dtype, "image" | "video")
}

fn resolve_cameras(
    info: &DatasetInfo,
    wanted: &BTreeMap<String, String>,
    info_path: &Path,
) -> Result<BTreeMap<String, CameraSource>> {
    let source = |feature: &str, f: &FeatureInfo| -> Result<CameraSource> {
        Ok(match f.dtype.as_str() {
            "video" => {
                let (height, width) = video_frame_size(feature, f)
                    .map_err(|e| anyhow!("{}: video feature {feature:?}: {e}", info_path.display()))?;
                if let Some(video_fps) = f.info.as_ref().and_then(|i| i.get("video.fps")).and_then(|v| v.as_f64()) {
                    ensure!(
                        (video_fps - info.fps).abs() < 1e-6,
                        "{}: video feature {feature:?} is at {video_fps} fps, the dataset at {} fps",
                        info_path.display(),
                        info.fps
                    );
                }
                CameraSource::Video { feature: feature.to_string(), height, width }
            }
            _ => CameraSource::Image { feature: feature.to_string() },
        })
    };
    if wanted.is_empty() {
        return info
            .features
            .iter()
            .filter(|(_, f)| is_camera_dtype(&f.dtype))
            .filter_map(|(k, f)| Some((k.strip_prefix(CAMERA_PREFIX)?.to_string(), k, f)))
            .map(|(camera, k, f)| Ok((camera, source(k, f)?)))
            .collect();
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
            Ok((camera.clone(), source(feature, f)?))
        })
        .collect()
}

/// (height, width) of a video feature's frames: its `shape` (`[height, width, 3]`, or channels first when its
/// `names` say so), which must agree with `info`'s `video.height` / `video.width` where given.
fn video_frame_size(feature: &str, f: &FeatureInfo) -> Result<(u32, u32)> {
    let names: Vec<&str> =
        f.names.as_array().map(|a| a.iter().filter_map(|n| n.as_str()).collect()).unwrap_or_default();
    let (height, width, channels) = match (f.shape.as_slice(), names.as_slice()) {
        ([c, h, w], ["channels", "height", "width"]) => (*h, *w, *c),
        ([h, w, c], _) => (*h, *w, *c),
        (shape, _) => bail!("shape {shape:?}, expected [height, width, 3]"),
    };
    ensure!(channels == 3, "shape {:?} has {channels} channels; only RGB (3) video is supported", f.shape);
    let side = |v: usize| u32::try_from(v).ok().filter(|v| *v > 0).ok_or_else(|| anyhow!("bad frame side {v}"));
    let (height, width) = (side(height)?, side(width)?);
    let stated = |key: &str| f.info.as_ref().and_then(|i| i.get(key)).and_then(|v| v.as_u64());
    for (key, value) in [("video.height", height), ("video.width", width)] {
        if let Some(stated) = stated(key) {
            ensure!(
                stated == u64::from(value),
                "shape {:?} says {value} but info's {key} is {stated} (feature {feature:?})",
                f.shape
            );
        }
    }
    Ok((height, width))
}

/// The ffmpeg to decode `video_features` with: `configured`, or `ffmpeg` on PATH.
fn locate_ffmpeg(configured: Option<&Path>, video_features: &[&str]) -> Result<PathBuf> {
    let needs =
        format!("camera features {video_features:?} are video-backed (mp4 under videos/); decoding them needs ffmpeg");
    match configured {
        Some(path) if path.is_file() => Ok(path.to_path_buf()),
        Some(path) => bail!("{needs}, which is not at {}: {INSTALL_HINT}, or map only image features", path.display()),
        None => find_ffmpeg().ok_or_else(|| {
            anyhow!("{needs}, which is not on PATH: {INSTALL_HINT}, or map only image features in `cameras`")
        }),
    }
}
