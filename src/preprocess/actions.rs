//! Action candidates -> the model's normalized action space (SPEC §3): per-dimension quantile
//! normalization with the embodiment's q01/q99, then a clip.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, InputError};

/// The 1st and 99th percentiles of each action dimension for one embodiment.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Quantiles {
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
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
    pub fn load(path: &Path, action_dim: usize) -> Result<Self, Error> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(format!("reading {}", path.display()), e))?;
        let stats: NormStats =
            serde_json::from_str(&text).map_err(|e| Error::checkpoint(path, format!("invalid norm stats: {e}")))?;
        for (name, s) in &stats.0 {
            let q = &s.actions;
            if q.q01.len() != action_dim || q.q99.len() != action_dim {
                return Err(Error::checkpoint(
                    path,
                    format!("{name}: q01/q99 must have action_dim = {action_dim} entries"),
                ));
            }
            if q.q01.iter().chain(&q.q99).any(|v| !v.is_finite()) {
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

/// `x' = (x - q01) / (q99 - q01 + 1e-6) * 2 - 1`, clipped to [-clip, clip], over rows of `q.q01.len()` values.
pub fn normalize(values: &mut [f32], q: &Quantiles, clip: f32) {
    let dims = q.q01.len();
    for (i, v) in values.iter_mut().enumerate() {
        let (lo, hi) = (q.q01[i % dims], q.q99[i % dims]);
        *v = ((*v - lo) / (hi - lo + 1e-6) * 2.0 - 1.0).clamp(-clip, clip);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_map_to_the_unit_range_and_clip() {
        let q = Quantiles { q01: vec![0.0, -2.0], q99: vec![1.0, 2.0] };
        let mut v = vec![0.0, -2.0, 1.0, 2.0, 0.5, 0.0, 10.0, -10.0];
        normalize(&mut v, &q, 1.25);
        let expect = [-1.0, -1.0, 1.0, 1.0, 0.0, 0.0, 1.25, -1.25];
        for (a, b) in v.iter().zip(expect) {
            assert!((a - b).abs() < 1e-5, "{v:?}");
        }
    }
}
