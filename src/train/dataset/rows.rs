//! Episodes' numeric columns, read out of the data files: one episode per file in v2.x, many sharing a file in
//! v3.0, where rows are selected by `episode_index` (v3.0's `dataset_from_index` is a global `index`, not a row
//! of the file).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

use anyhow::{anyhow, bail, ensure, Context, Result};
use parquet::file::reader::FileReader;
use parquet::record::Field;

use super::columns::ResolvedMapping;
use super::layout::EpisodeMeta;
use super::table::{column, field_f64, field_i64, has_column, index_column, int_column, open_parquet, projection};
use super::{Episode, SUBTASKS_PATH, TASKS_PATH};

/// How to read the data rows.
pub(super) struct RowSpec<'a> {
    pub action: &'a ResolvedMapping,
    pub state: &'a ResolvedMapping,
    pub subtask_column: &'a str,
    pub tasks: &'a BTreeMap<usize, String>,
    /// Empty without `annotations/subtask_annotations.jsonl`.
    pub subtasks: &'a BTreeMap<usize, String>,
    pub has_subtask_file: bool,
    pub fps: f64,
    /// Episodes whose rows are skipped (RoboCOIN's discarded episodes, which may share a v3.0 file).
    pub skipped: &'a [usize],
}

/// The episodes of `metas`, in the same order; each data file is read once.
pub(super) fn read_episodes(metas: &[EpisodeMeta], spec: &RowSpec<'_>) -> Result<Vec<Episode>> {
    let mut by_file: BTreeMap<&Path, Vec<usize>> = BTreeMap::new();
    for (i, meta) in metas.iter().enumerate() {
        by_file.entry(&meta.data_file).or_default().push(i);
    }
    let mut read = Vec::with_capacity(metas.len());
    for (file, positions) in by_file {
        let wanted: Vec<&EpisodeMeta> = positions.iter().map(|&i| &metas[i]).collect();
        read.extend(positions.into_iter().zip(read_data_file(file, &wanted, spec)?));
    }
    read.sort_by_key(|(position, _)| *position);
    Ok(read.into_iter().map(|(_, episode)| episode).collect())
}

/// One episode's rows, as they are read.
#[derive(Default)]
struct EpisodeRows {
    first_row: Option<usize>,
    actions: Vec<Vec<f32>>,
    states: Vec<Vec<f32>>,
    subtask: Vec<Option<usize>>,
    timestamps: Vec<f64>,
    first_task: Option<i64>,
}

fn read_data_file(file: &Path, wanted: &[&EpisodeMeta], spec: &RowSpec<'_>) -> Result<Vec<Episode>> {
    let reader = open_parquet(file)?;
    let subtask_column = spec.subtask_column;
    let has_subtask_column = has_column(&reader, subtask_column);
    match (has_subtask_column, spec.has_subtask_file) {
        (true, false) => bail!(
            "{}: has a {subtask_column:?} column but {SUBTASKS_PATH} (the subtask names) is missing",
            file.display()
        ),
        (false, true) => bail!(
            "{}: missing column {subtask_column:?}, which {SUBTASKS_PATH} implies (set DatasetSpec::subtask_column \
             if it is named differently)",
            file.display()
        ),
        _ => {}
    }
    let has_task_column = has_column(&reader, "task_index");
    let mut names: Vec<&str> = spec.action.columns().chain(spec.state.columns()).collect();
    names.extend(["frame_index", "episode_index", "timestamp"]);
    names.extend(has_task_column.then_some("task_index"));
    names.extend(has_subtask_column.then_some(subtask_column));
    let mut unique = Vec::with_capacity(names.len());
    for name in names {
        if !unique.contains(&name) {
            unique.push(name);
        }
    }
    let projection = projection(&reader, &unique, file)?;

    let mut starts = Vec::with_capacity(reader.num_row_groups());
    let mut total = 0usize;
    for g in reader.metadata().row_groups() {
        starts.push(total);
        total += usize::try_from(g.num_rows()).unwrap_or(0);
    }
    let row_group_starts: Arc<[usize]> = starts.into();

    let position: HashMap<usize, usize> = wanted.iter().enumerate().map(|(k, m)| (m.episode_index, k)).collect();
    let mut episodes: Vec<EpisodeRows> = wanted.iter().map(|_| EpisodeRows::default()).collect();
    let rows = reader.get_row_iter(Some(projection)).with_context(|| format!("{}: reading rows", file.display()))?;
    for (r, row) in rows.enumerate() {
        let row = row.with_context(|| format!("{}: reading row {r}", file.display()))?;
        let episode_index = index_column(&row, "episode_index", file, r)?;
        let Some(&k) = position.get(&episode_index) else {
            ensure!(
                spec.skipped.contains(&episode_index),
                "{}: row {r} has episode_index {episode_index}, which {} does not place in this file",
                file.display(),
                wanted[0].listed_in
            );
            continue;
        };
        let ep = &mut episodes[k];
        let frame = ep.actions.len();
        let first_row = *ep.first_row.get_or_insert(r);
        ensure!(
            r == first_row + frame,
            "{}: the rows of episode {episode_index} are not contiguous (row {r} follows {frame} rows from row \
             {first_row})",
            file.display()
        );
        let frame_index = int_column(&row, "frame_index", file, r)?;
        ensure!(
            frame_index == frame as i64,
            "{}: row {r} has frame_index {frame_index}, expected {frame}: an episode's frames must be stored in \
             order 0, 1, 2, ...",
            file.display()
        );
        ep.actions.push(spec.action.assemble(&row, file, r)?);
        ep.states.push(spec.state.assemble(&row, file, r)?);
        let timestamp = column(&row, "timestamp").and_then(field_f64);
        ep.timestamps.push(
            timestamp.ok_or_else(|| anyhow!("{}: column \"timestamp\", row {r}: expected a number", file.display()))?,
        );
        let subtask = if has_subtask_column {
            parse_subtask_field(column(&row, subtask_column).unwrap_or(&Field::Null), spec.subtasks)
        } else {
            None
        };
        if let Some(ix) = subtask {
            ensure!(
                spec.subtasks.contains_key(&ix),
                "{}: column {subtask_column:?}, row {r}: subtask index {ix} is not in {SUBTASKS_PATH}",
                file.display()
            );
        }
        ep.subtask.push(subtask);
        if frame == 0 && has_task_column {
            ep.first_task = Some(int_column(&row, "task_index", file, r)?);
        }
    }

    wanted
        .iter()
        .zip(episodes)
        .map(|(meta, rows)| {
            let n = rows.actions.len();
            ensure!(
                n == meta.length,
                "{}: {n} rows for episode {}, but {} says its length is {}",
                file.display(),
                meta.episode_index,
                meta.listed_in,
                meta.length
            );
            ensure!(n > 0, "{}: episode {} has no frames", file.display(), meta.episode_index);
            let task = match rows.first_task {
                Some(t) => usize::try_from(t)
                    .ok()
                    .and_then(|t| spec.tasks.get(&t))
                    .cloned()
                    .ok_or_else(|| anyhow!("{}: task_index {t} is not in {TASKS_PATH}", file.display()))?,
                None => meta.tasks.first().cloned().ok_or_else(|| {
                    anyhow!(
                        "{}: no task_index column and {} lists no task for episode {}",
                        file.display(),
                        meta.listed_in,
                        meta.episode_index
                    )
                })?,
            };
            Ok(Episode {
                index: meta.episode_index,
                task,
                fps: spec.fps,
                actions: rows.actions,
                states: rows.states,
                subtask: rows.subtask,
                timestamps: rows.timestamps,
                data_file: file.to_path_buf(),
                first_row: rows.first_row.unwrap_or(0),
                row_group_starts: row_group_starts.clone(),
                videos: meta.videos.clone(),
                success: meta.success,
            })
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

#[cfg(test)]
mod tests {
    use super::*;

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
