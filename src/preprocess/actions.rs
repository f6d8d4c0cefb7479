//! Action candidates -> the model's normalized action space (SPEC §3): per-dimension quantile
//! normalization with the embodiment's q01/q99, then a clip.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, InputError};

/// A quantile per action dimension, or per step and dimension (openpi's `action_diff` statistics are
/// per step of the chunk, [steps][action_dim]).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum QuantileTable {
    PerDim(Vec<f32>),
    PerStep(Vec<Vec<f32>>),
}

impl QuantileTable {
    fn at(&self, step: usize, dim: usize) -> f32 {
        match self {
            QuantileTable::PerDim(v) => v[dim],
            QuantileTable::PerStep(rows) => rows[step][dim],
        }
    }

    /// (steps, dims); steps is None for a per-dimension table.
    fn shape(&self) -> (Option<usize>, Option<usize>) {
        match self {
            QuantileTable::PerDim(v) => (None, Some(v.len())),
            QuantileTable::PerStep(rows) => {
                let dims = rows.first().map(Vec::len).filter(|d| rows.iter().all(|r| r.len() == *d));
                (Some(rows.len()), dims)
            }
        }
    }

    fn values(&self) -> Box<dyn Iterator<Item = &f32> + '_> {
        match self {
            QuantileTable::PerDim(v) => Box::new(v.iter()),
            QuantileTable::PerStep(rows) => Box::new(rows.iter().flatten()),
        }
    }
}

/// The 1st and 99th percentiles of the actions of one embodiment.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Quantiles {
    pub q01: QuantileTable,
    pub q99: QuantileTable,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EmbodimentStats {
    pub actions: Quantiles,
}

/// `norm_stats.json`: embodiment name -> statistics.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(transparent)]
pub struct NormStats(pub BTreeMap<String, EmbodimentStats>);

impl NormStats {
    /// Reads `norm_stats.json` and checks every table against the model: `action_dim` values per row, and
    /// at least `action_horizon` rows for per-step tables.
    pub fn load(path: &Path, action_dim: usize, action_horizon: usize) -> Result<Self, Error> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(format!("reading {}", path.display()), e))?;
        let stats: NormStats =
            serde_json::from_str(&text).map_err(|e| Error::checkpoint(path, format!("invalid norm stats: {e}")))?;
        for (name, s) in &stats.0 {
            let q = &s.actions;
            let shape = q.q01.shape();
            if shape != q.q99.shape() {
                return Err(Error::checkpoint(path, format!("{name}: q01 and q99 have different shapes")));
            }
            if shape.1 != Some(action_dim) {
                return Err(Error::checkpoint(
                    path,
                    format!("{name}: q01/q99 must have action_dim = {action_dim} values per row"),
                ));
            }
            if let Some(steps) = shape.0.filter(|&steps| steps < action_horizon) {
                return Err(Error::checkpoint(
                    path,
                    format!(
                        "{name}: per-step q01/q99 have {steps} steps, the model's action_horizon is {action_horizon}"
                    ),
                ));
            }
            if q.q01.values().chain(q.q99.values()).any(|v| !v.is_finite()) {
                return Err(Error::checkpoint(path, format!("{name}: q01/q99 must be finite")));
            }
        }
        Ok(stats)
    }

    pub fn embodiments(&self) -> Vec<String> {
        self.0.keys().cloned().collect()
    }

    pub fn get(&self, embodiment: &str) -> Result<&Quantiles, InputError> {
        self.0.get(embodiment).map(|s| &s.actions).ok_or_else(|| InputError::UnknownEmbodiment {
            embodiment: embodiment.to_string(),
            known: self.embodiments(),
        })
    }
}

/// `x' = (x - q01) / (q99 - q01 + 1e-6) * 2 - 1`, clipped to [-clip, clip], over row-major
/// [candidates, steps, dims] `values` (the quantiles of step s apply to step s when they are per step).
pub fn normalize(values: &mut [f32], q: &Quantiles, steps: usize, dims: usize, clip: f32) {
    for (i, v) in values.iter_mut().enumerate() {
        let (step, dim) = ((i / dims) % steps, i % dims);
        let (lo, hi) = (q.q01.at(step, dim), q.q99.at(step, dim));
        *v = ((*v - lo) / (hi - lo + 1e-6) * 2.0 - 1.0).clamp(-clip, clip);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_map_to_the_unit_range_and_clip() {
        let q = Quantiles { q01: QuantileTable::PerDim(vec![0.0, -2.0]), q99: QuantileTable::PerDim(vec![1.0, 2.0]) };
        let mut v = vec![0.0, -2.0, 1.0, 2.0, 0.5, 0.0, 10.0, -10.0];
        normalize(&mut v, &q, 4, 2, 1.25);
        let expect = [-1.0, -1.0, 1.0, 1.0, 0.0, 0.0, 1.25, -1.25];
        for (a, b) in v.iter().zip(expect) {
            assert!((a - b).abs() < 1e-5, "{v:?}");
        }
    }

    #[test]
    fn per_step_quantiles_apply_step_by_step_in_every_candidate() {
        // Two steps of one dim: step 0 spans [0, 1], step 1 spans [0, 10].
        let q = Quantiles {
            q01: QuantileTable::PerStep(vec![vec![0.0], vec![0.0]]),
            q99: QuantileTable::PerStep(vec![vec![1.0], vec![10.0]]),
        };
        // Two candidates x two steps.
        let mut v = vec![0.5, 5.0, 1.0, 10.0];
        normalize(&mut v, &q, 2, 1, 1.25);
        for (a, b) in v.iter().zip([0.0, 0.0, 1.0, 1.0]) {
            assert!((a - b).abs() < 1e-5, "{v:?}");
        }
    }

    #[test]
    fn norm_stats_files_are_checked_against_the_model() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("norm_stats.json");
        let check = |json: &str| {
            std::fs::write(&path, json).unwrap();
            NormStats::load(&path, 2, 3).map(|_| ()).map_err(|e| e.to_string())
        };
        assert!(check(r#"{"a": {"actions": {"q01": [0, 0], "q99": [1, 1]}}}"#).is_ok());
        assert!(
            check(r#"{"a": {"actions": {"q01": [[0, 0], [0, 0], [0, 0]], "q99": [[1, 1], [1, 1], [1, 1]]}}}"#).is_ok()
        );
        let err = check(r#"{"a": {"actions": {"q01": [[0, 0]], "q99": [[1, 1]]}}}"#).unwrap_err();
        assert!(err.contains("1 steps, the model's action_horizon is 3"), "{err}");
        let err = check(r#"{"a": {"actions": {"q01": [0, 0, 0], "q99": [1, 1, 1]}}}"#).unwrap_err();
        assert!(err.contains("action_dim = 2"), "{err}");
        let err = check(r#"{"a": {"actions": {"q01": [0, 0], "q99": [[1, 1], [1, 1], [1, 1]]}}}"#).unwrap_err();
        assert!(err.contains("different shapes"), "{err}");
    }
}
