//! Column mappings: how the critic's state and action vectors are assembled from dataset columns.
//!
//! A mapping is one column (`action`: the whole column) or slices of several joined by `+`, e.g.
//! `eef_sim_pose_state[0:6]+observation.state[6:7]+eef_sim_pose_state[6:12]+observation.state[13:14]` or
//! `left_eef_pose_state+left_gripper_state+right_eef_pose_state+right_gripper_state`. `[start:end]` is a
//! half-open element range; a scalar (shape `[1]`) column is one value wide.

use std::fmt;
use std::path::Path;
use std::str::FromStr;

use anyhow::{anyhow, bail, ensure, Result};
use parquet::record::Row;

use super::table::{column, field_vector, missing_column};
use super::DatasetInfo;

const SYNTAX: &str = "expected COLUMN or COLUMN[START:END] slices joined by '+', e.g. \
                      \"eef_sim_pose_state[0:6]+observation.state[6:7]\"";

/// One piece of a [`ColumnMapping`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ColumnSlice {
    pub column: String,
    /// Half-open element range; None = the whole column.
    pub range: Option<(usize, usize)>,
}

/// A vector assembled by concatenating [`ColumnSlice`]s, in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ColumnMapping {
    slices: Vec<ColumnSlice>,
}

impl ColumnMapping {
    /// The whole of one column.
    pub fn column(name: impl Into<String>) -> Self {
        Self { slices: vec![ColumnSlice { column: name.into(), range: None }] }
    }

    /// Parses `column`, `column[start:end]`, and such terms joined by `+`.
    pub fn parse(text: &str) -> Result<Self> {
        let slices = text
            .split('+')
            .map(|term| parse_slice(term.trim()).map_err(|e| anyhow!("column mapping {text:?}: {e}; {SYNTAX}")))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { slices })
    }

    pub fn slices(&self) -> &[ColumnSlice] {
        &self.slices
    }

    /// Checks the mapping against the dataset's features: every column exists, is a float vector or scalar, and
    /// every slice lies inside it. `key` names the setting in messages (e.g. `action_column`).
    pub(super) fn resolve(&self, info: &DatasetInfo, key: &str, info_path: &Path) -> Result<ResolvedMapping> {
        let mut parts = Vec::with_capacity(self.slices.len());
        for slice in &self.slices {
            let name = &slice.column;
            let f = info.features.get(name).ok_or_else(|| {
                anyhow!(
                    "{}: {key} {:?}: no feature {name:?}; the dataset's features are {:?}",
                    info_path.display(),
                    self.to_string(),
                    info.features.keys().collect::<Vec<_>>()
                )
            })?;
            ensure!(
                matches!(f.dtype.as_str(), "float32" | "float64"),
                "{}: {key} {:?}: feature {name:?} has dtype {:?}, expected float32",
                info_path.display(),
                self.to_string(),
                f.dtype
            );
            ensure!(
                f.shape.len() == 1 && f.shape[0] > 0,
                "{}: {key} {:?}: feature {name:?} has shape {:?}, expected [dim]",
                info_path.display(),
                self.to_string(),
                f.shape
            );
            let width = f.shape[0];
            let (start, end) = slice.range.unwrap_or((0, width));
            ensure!(
                end <= width,
                "{}: {key} {:?}: {name}[{start}:{end}] is out of range: {name:?} has {width} values",
                info_path.display(),
                self.to_string()
            );
            parts.push(ResolvedSlice { column: name.clone(), width, start, end });
        }
        Ok(ResolvedMapping { dim: parts.iter().map(|p| p.end - p.start).sum(), parts })
    }
}

impl FromStr for ColumnMapping {
    type Err = anyhow::Error;

    fn from_str(text: &str) -> Result<Self> {
        Self::parse(text)
    }
}

impl fmt::Display for ColumnMapping {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, slice) in self.slices.iter().enumerate() {
            if i > 0 {
                f.write_str("+")?;
            }
            f.write_str(&slice.column)?;
            if let Some((start, end)) = slice.range {
                write!(f, "[{start}:{end}]")?;
            }
        }
        Ok(())
    }
}

fn parse_slice(term: &str) -> Result<ColumnSlice> {
    let (column, range) = match term.strip_suffix(']') {
        Some(head) => {
            let (column, range) = head.rsplit_once('[').ok_or_else(|| anyhow!("unmatched ']' in {term:?}"))?;
            let (start, end) =
                range.split_once(':').ok_or_else(|| anyhow!("{term:?}: a slice is [START:END], got [{range}]"))?;
            let bound = |s: &str| {
                s.trim()
                    .parse::<usize>()
                    .map_err(|_| anyhow!("{term:?}: slice bound {s:?} is not a non-negative integer"))
            };
            let (start, end) = (bound(start)?, bound(end)?);
            ensure!(start < end, "{term:?}: the slice [{start}:{end}] is empty");
            (column.trim(), Some((start, end)))
        }
        None => (term, None),
    };
    if column.is_empty() {
        bail!("a term has no column name");
    }
    if column.contains(['[', ']']) {
        bail!("{term:?} is not COLUMN or COLUMN[START:END]");
    }
    Ok(ColumnSlice { column: column.to_string(), range })
}

#[derive(Debug, Clone, PartialEq)]
struct ResolvedSlice {
    column: String,
    /// The column's width (its feature's shape).
    width: usize,
    start: usize,
    end: usize,
}

/// A [`ColumnMapping`] checked against the dataset's features.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct ResolvedMapping {
    parts: Vec<ResolvedSlice>,
    /// Width of the assembled vector.
    pub dim: usize,
}

impl ResolvedMapping {
    /// The columns read, in order of first use.
    pub fn columns(&self) -> impl Iterator<Item = &str> {
        self.parts
            .iter()
            .enumerate()
            .filter_map(|(i, p)| (!self.parts[..i].iter().any(|q| q.column == p.column)).then_some(p.column.as_str()))
    }

    /// The assembled vector of one data row (`index` and `file` for messages).
    pub fn assemble(&self, row: &Row, file: &Path, index: usize) -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(self.dim);
        for p in &self.parts {
            let field = column(row, &p.column).ok_or_else(|| missing_column(file, &p.column))?;
            let values = field_vector(field, p.width)
                .map_err(|m| anyhow!("{}: column {:?}, row {index}: {m}", file.display(), p.column))?;
            out.extend_from_slice(&values[p.start..p.end]);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mappings_parse_and_print_back() {
        let text = "eef_sim_pose_state[0:6]+observation.state[6:7]+eef_sim_pose_state[6:12]+observation.state[13:14]";
        let m = ColumnMapping::parse(text).unwrap();
        assert_eq!(m.slices().len(), 4);
        assert_eq!(m.slices()[1], ColumnSlice { column: "observation.state".into(), range: Some((6, 7)) });
        assert_eq!(m.to_string(), text);
        let m: ColumnMapping = " left_eef_pose_state + left_gripper_state ".parse().unwrap();
        assert_eq!(m.to_string(), "left_eef_pose_state+left_gripper_state");
        assert_eq!(ColumnMapping::parse("action").unwrap(), ColumnMapping::column("action"));
    }

    #[test]
    fn bad_mappings_say_what_is_wrong() {
        for (text, says) in [
            ("", "no column name"),
            ("a+", "no column name"),
            ("a[0:6", "is not COLUMN"),
            ("a[6:2]", "is empty"),
            ("a[0-6]", "got [0-6]"),
            ("a[x:6]", "\"x\" is not a non-negative integer"),
            ("a]", "unmatched"),
        ] {
            let err = format!("{:#}", ColumnMapping::parse(text).unwrap_err());
            assert!(err.contains(says) && err.contains("COLUMN[START:END]"), "{text:?}: {err}");
        }
    }
}
