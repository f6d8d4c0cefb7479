//! Where a dataset's episodes, tasks and files are: LeRobot v2.x (a file per episode, JSON-lines metadata) or
//! v3.0 (lerobot >= 0.4: episodes packed into shared parquet and mp4 files, parquet metadata).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, ensure, Result};
use parquet::record::Field;
use serde::Deserialize;

use super::table::{column, field_f64, index_column, read_table};
use super::{read_jsonl, DatasetInfo, EPISODES_PATH, INFO_PATH, TASKS_PATH};

/// v3.0's per-episode metadata: `meta/episodes/chunk-XXX/file-XXX.parquet`.
pub const EPISODES_V3_DIR: &str = "meta/episodes";
/// v3.0's tasks: `task_index`, `task`.
pub const TASKS_V3_PATH: &str = "meta/tasks.parquet";

/// The on-disk layout, from `codebase_version`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// v2.0 / v2.1: `meta/episodes.jsonl`, `meta/tasks.jsonl`, a parquet file per episode, an mp4 per episode
    /// and video camera.
    PerEpisodeFiles,
    /// v3.0: `meta/episodes/*/*.parquet`, `meta/tasks.parquet`, shared parquet and mp4 files.
    SharedFiles,
}

impl Layout {
    pub fn of(codebase_version: &str) -> Result<Self> {
        match codebase_version {
            "v2.0" | "v2.1" => Ok(Self::PerEpisodeFiles),
            "v3.0" => Ok(Self::SharedFiles),
            other => bail!(
                "{INFO_PATH}: codebase_version {other:?} is not supported; this reader reads LeRobot v2.0 / v2.1 \
                 (a parquet file per episode) and v3.0 (lerobot >= 0.4, shared files)"
            ),
        }
    }

    /// `task_index` -> task.
    pub(super) fn read_tasks(self, root: &Path) -> Result<BTreeMap<usize, String>> {
        match self {
            Self::PerEpisodeFiles => {
                #[derive(Deserialize)]
                struct TaskLine {
                    task_index: usize,
                    task: String,
                }
                let lines = read_jsonl::<TaskLine>(&root.join(TASKS_PATH))?;
                Ok(lines.into_iter().map(|t| (t.task_index, t.task)).collect())
            }
            Self::SharedFiles => {
                let file = root.join(TASKS_V3_PATH);
                let rows = read_table(&file, &["task_index", "task"], &[])?;
                rows.iter()
                    .enumerate()
                    .map(|(i, row)| {
                        let index = index_column(row, "task_index", &file, i)?;
                        match column(row, "task") {
                            Some(Field::Str(task)) => Ok((index, task.clone())),
                            other => {
                                bail!("{}: column \"task\", row {i}: expected a string, got {other:?}", file.display())
                            }
                        }
                    })
                    .collect()
            }
        }
    }

    /// Every episode the metadata lists, in the order listed, with its files. `video_features` are the video
    /// cameras to locate.
    pub(super) fn read_episodes(
        self,
        root: &Path,
        info: &DatasetInfo,
        video_features: &[&str],
    ) -> Result<Vec<EpisodeMeta>> {
        match self {
            Self::PerEpisodeFiles => read_v2_episodes(root, info, video_features),
            Self::SharedFiles => read_v3_episodes(root, info, video_features),
        }
    }
}

/// An episode's place in a video file.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSpan {
    pub file: PathBuf,
    /// Where the episode's frame 0 is, in seconds from the start of `file` (0 in v2.x).
    pub from_timestamp: f64,
}

/// One episode as the metadata lists it.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct EpisodeMeta {
    pub episode_index: usize,
    pub length: usize,
    pub tasks: Vec<String>,
    pub data_file: PathBuf,
    /// Video feature -> span.
    pub videos: BTreeMap<String, VideoSpan>,
    /// The metadata file that lists the episode (for messages).
    pub listed_in: String,
    /// An optional per-episode `success` (recorded rollouts, e.g. `seeq sim record`); absent: a demonstration,
    /// which completes its task.
    pub success: bool,
}

#[derive(Debug, Clone, Copy)]
pub(super) enum TemplateValue<'a> {
    Int(usize),
    Str(&'a str),
}

/// Python `str.format` for the `{name}` / `{name:03d}` fields LeRobot's path templates use.
pub(super) fn format_template(template: &str, values: &[(&str, TemplateValue<'_>)]) -> Result<String> {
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

/// `root` joined with `template` filled in; `key` names the template in errors.
fn template_path(root: &Path, key: &str, template: &str, values: &[(&str, TemplateValue<'_>)]) -> Result<PathBuf> {
    let rel = format_template(template, values).map_err(|e| anyhow!("{INFO_PATH}: {key} {template:?}: {e}"))?;
    Ok(root.join(rel))
}

fn video_template<'a>(info: &'a DatasetInfo, video_features: &[&str]) -> Result<&'a str> {
    info.video_path.as_deref().ok_or_else(|| {
        anyhow!("{INFO_PATH}: features {video_features:?} are videos, but video_path (the mp4 file template) is null")
    })
}

fn read_v2_episodes(root: &Path, info: &DatasetInfo, video_features: &[&str]) -> Result<Vec<EpisodeMeta>> {
    #[derive(Deserialize)]
    struct EpisodeLine {
        episode_index: usize,
        #[serde(default)]
        tasks: Vec<String>,
        length: usize,
        #[serde(default)]
        success: Option<bool>,
    }
    let chunks_size = if info.chunks_size == 0 { 1000 } else { info.chunks_size };
    read_jsonl::<EpisodeLine>(&root.join(EPISODES_PATH))?
        .into_iter()
        .map(|line| {
            let chunk = TemplateValue::Int(line.episode_index / chunks_size);
            let index = TemplateValue::Int(line.episode_index);
            let episode = [("episode_chunk", chunk), ("chunk_index", chunk), ("episode_index", index)];
            let data_file = template_path(root, "data_path", &info.data_path, &episode)?;
            let mut videos = BTreeMap::new();
            for feature in video_features {
                let values = [episode[0], episode[1], episode[2], ("video_key", TemplateValue::Str(feature))];
                let file = template_path(root, "video_path", video_template(info, video_features)?, &values)?;
                videos.insert(feature.to_string(), VideoSpan { file, from_timestamp: 0.0 });
            }
            Ok(EpisodeMeta {
                episode_index: line.episode_index,
                length: line.length,
                tasks: line.tasks,
                data_file,
                videos,
                listed_in: EPISODES_PATH.to_string(),
                success: line.success.unwrap_or(true),
            })
        })
        .collect()
}

/// `meta/episodes/chunk-*/file-*.parquet`, in order.
fn v3_episode_files(root: &Path) -> Result<Vec<PathBuf>> {
    let dir = root.join(EPISODES_V3_DIR);
    let sorted_entries = |dir: &Path, prefix: &str, suffix: &str| -> Result<Vec<PathBuf>> {
        let entries = std::fs::read_dir(dir).map_err(|e| anyhow!("reading {}: {e}", dir.display()))?;
        let mut paths = Vec::new();
        for entry in entries {
            let path = entry.map_err(|e| anyhow!("reading {}: {e}", dir.display()))?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            if name.starts_with(prefix) && name.ends_with(suffix) {
                paths.push(path);
            }
        }
        paths.sort();
        Ok(paths)
    };
    let mut files = Vec::new();
    for chunk in sorted_entries(&dir, "chunk-", "")? {
        files.extend(sorted_entries(&chunk, "file-", ".parquet")?);
    }
    ensure!(!files.is_empty(), "{}: no chunk-*/file-*.parquet episode metadata", dir.display());
    Ok(files)
}

fn read_v3_episodes(root: &Path, info: &DatasetInfo, video_features: &[&str]) -> Result<Vec<EpisodeMeta>> {
    let video_columns: Vec<[String; 3]> = video_features
        .iter()
        .map(|f| ["chunk_index", "file_index", "from_timestamp"].map(|c| format!("videos/{f}/{c}")))
        .collect();
    let mut required = vec!["episode_index", "length", "data/chunk_index", "data/file_index"];
    required.extend(video_columns.iter().flatten().map(String::as_str));
    let mut episodes = Vec::new();
    for file in v3_episode_files(root)? {
        let listed_in = file.strip_prefix(root).unwrap_or(&file).display().to_string();
        for (i, row) in read_table(&file, &required, &["tasks", "success"])?.iter().enumerate() {
            let int = |name: &str| index_column(row, name, &file, i);
            let data = [
                ("chunk_index", TemplateValue::Int(int("data/chunk_index")?)),
                ("file_index", TemplateValue::Int(int("data/file_index")?)),
            ];
            let mut videos = BTreeMap::new();
            for (feature, [chunk, file_index, from]) in video_features.iter().zip(&video_columns) {
                let values = [
                    ("chunk_index", TemplateValue::Int(int(chunk)?)),
                    ("file_index", TemplateValue::Int(int(file_index)?)),
                    ("video_key", TemplateValue::Str(feature)),
                ];
                let template = video_template(info, video_features)?;
                let from_timestamp = column(row, from).and_then(field_f64).ok_or_else(|| {
                    anyhow!("{}: column {from:?}, row {i}: expected a number of seconds", file.display())
                })?;
                let span = VideoSpan { file: template_path(root, "video_path", template, &values)?, from_timestamp };
                videos.insert(feature.to_string(), span);
            }
            let tasks = match column(row, "tasks") {
                Some(Field::ListInternal(list)) => list
                    .elements()
                    .iter()
                    .filter_map(|t| match t {
                        Field::Str(s) => Some(s.clone()),
                        _ => None,
                    })
                    .collect(),
                _ => Vec::new(),
            };
            episodes.push(EpisodeMeta {
                episode_index: int("episode_index")?,
                length: int("length")?,
                tasks,
                data_file: template_path(root, "data_path", &info.data_path, &data)?,
                videos,
                listed_in: listed_in.clone(),
                success: !matches!(column(row, "success"), Some(Field::Bool(false))),
            });
        }
    }
    Ok(episodes)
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
    fn versions() {
        assert_eq!(Layout::of("v2.1").unwrap(), Layout::PerEpisodeFiles);
        assert_eq!(Layout::of("v3.0").unwrap(), Layout::SharedFiles);
        for v in ["v1.6", "", "v3.1"] {
            let err = Layout::of(v).unwrap_err().to_string();
            assert!(err.contains(&format!("{v:?}")) && err.contains("v2.1") && err.contains("v3.0"), "{err}");
        }
    }
}
