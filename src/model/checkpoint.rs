//! Finding and opening a checkpoint: a local directory or a hub repo id (resolved from the local HF cache
//! when offline, downloaded with hf-hub otherwise), its config, and memory-mapped safetensors weights.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarBuilder;

use super::config::CheckpointConfig;
use crate::error::{Error, Result};

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const WEIGHTS_INDEX_FILE: &str = "model.safetensors.index.json";
pub const TOKENIZER_FILE: &str = "tokenizer.json";
pub const NORM_STATS_FILE: &str = "norm_stats.json";

/// The files of one checkpoint, wherever they came from.
#[derive(Debug, Clone)]
pub struct CheckpointFiles {
    /// What the user passed (a directory or a hub id), for messages and the model version.
    pub source: String,
    pub config: PathBuf,
    pub weights: Vec<PathBuf>,
    pub tokenizer: PathBuf,
    pub norm_stats: PathBuf,
}

impl CheckpointFiles {
    /// Resolves `spec`: an existing directory, or else a hub repo id `owner/name[@revision]`.
    pub fn resolve(spec: &str) -> Result<Self> {
        let path = Path::new(spec);
        if path.is_dir() {
            return Self::from_dir(path);
        }
        if looks_like_hub_id(spec) {
            return Self::from_hub(spec);
        }
        Err(Error::checkpoint(path, "not a directory, and not a hub repo id of the form owner/name[@revision]"))
    }

    pub fn from_dir(dir: &Path) -> Result<Self> {
        let file = |name: &str| {
            let p = dir.join(name);
            if p.is_file() {
                Ok(p)
            } else {
                Err(Error::checkpoint(dir, format!("missing {name}")))
            }
        };
        let weights = if dir.join(WEIGHTS_INDEX_FILE).is_file() {
            shard_names(&dir.join(WEIGHTS_INDEX_FILE))?.iter().map(|s| file(s)).collect::<Result<_>>()?
        } else {
            vec![file(WEIGHTS_FILE)?]
        };
        Ok(Self {
            source: dir.display().to_string(),
            config: file(CONFIG_FILE)?,
            weights,
            tokenizer: file(TOKENIZER_FILE)?,
            norm_stats: file(NORM_STATS_FILE)?,
        })
    }

    /// A hub repo from the local cache (HF_HOME, or ~/.cache/huggingface), downloading what is missing
    /// unless HF_HUB_OFFLINE is set.
    fn from_hub(spec: &str) -> Result<Self> {
        let (repo_id, revision) = spec.split_once('@').unwrap_or((spec, "main"));
        let repo = hf_hub::Repo::with_revision(repo_id.to_string(), hf_hub::RepoType::Model, revision.to_string());
        let cache = hf_hub::Cache::from_env();
        let cached = cache.repo(repo.clone());
        let offline = std::env::var("HF_HUB_OFFLINE").is_ok_and(|v| !v.is_empty() && v != "0");
        let api = if offline {
            None
        } else {
            Some(
                hf_hub::api::sync::ApiBuilder::from_cache(cache.clone())
                    .build()
                    .map_err(|e| Error::checkpoint(spec, format!("hub client: {e}")))?,
            )
        };
        let get = |name: &str| -> Result<PathBuf> {
            if let Some(p) = cached.get(name) {
                return Ok(p);
            }
            match &api {
                Some(api) => api.repo(repo.clone()).get(name).map_err(|e| {
                    Error::checkpoint(
                        spec,
                        format!(
                            "{name} is not in the local cache ({}) and downloading it failed: {e}",
                            cache.path().display()
                        ),
                    )
                }),
                None => Err(Error::checkpoint(
                    spec,
                    format!("{name} is not in the local cache ({}) and HF_HUB_OFFLINE is set", cache.path().display()),
                )),
            }
        };
        let weights = match get(WEIGHTS_INDEX_FILE) {
            Ok(index) => shard_names(&index)?.iter().map(|s| get(s)).collect::<Result<_>>()?,
            Err(_) => vec![get(WEIGHTS_FILE)?],
        };
        Ok(Self {
            source: spec.to_string(),
            config: get(CONFIG_FILE)?,
            weights,
            tokenizer: get(TOKENIZER_FILE)?,
            norm_stats: get(NORM_STATS_FILE)?,
        })
    }

    pub fn read_config(&self) -> Result<CheckpointConfig> {
        let text = std::fs::read_to_string(&self.config)
            .map_err(|e| Error::io(format!("reading {}", self.config.display()), e))?;
        let cfg: CheckpointConfig =
            serde_json::from_str(&text).map_err(|e| Error::checkpoint(&self.config, format!("invalid config: {e}")))?;
        cfg.validate().map_err(|m| Error::checkpoint(&self.config, m))?;
        Ok(cfg)
    }

    /// Memory-maps every weight file once into a VarBuilder of `dtype` on `device`.
    pub fn var_builder(&self, dtype: DType, device: &Device) -> Result<VarBuilder<'static>> {
        // SAFETY: the files are opened read-only and must not be modified while mapped; checkpoints are
        // immutable once written (new versions go to new directories).
        unsafe { VarBuilder::from_mmaped_safetensors(&self.weights, dtype, device) }
            .map_err(|e| Error::checkpoint(&self.weights[0], format!("cannot map weights: {e}")))
    }
}

fn looks_like_hub_id(spec: &str) -> bool {
    let repo = spec.split('@').next().unwrap_or_default();
    let mut parts = repo.split('/');
    let ok = |s: Option<&str>| {
        s.is_some_and(|s| !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)))
    };
    ok(parts.next()) && ok(parts.next()) && parts.next().is_none()
}

/// Shard file names of a `model.safetensors.index.json`, in a stable order.
fn shard_names(index: &Path) -> Result<Vec<String>> {
    #[derive(serde::Deserialize)]
    struct Index {
        weight_map: BTreeMap<String, String>,
    }
    let text = std::fs::read_to_string(index).map_err(|e| Error::io(format!("reading {}", index.display()), e))?;
    let index_data: Index =
        serde_json::from_str(&text).map_err(|e| Error::checkpoint(index, format!("invalid index: {e}")))?;
    let mut names: Vec<String> = index_data.weight_map.into_values().collect();
    names.sort();
    names.dedup();
    if names.is_empty() {
        return Err(Error::checkpoint(index, "weight_map is empty"));
    }
    Ok(names)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hub_ids_are_told_apart_from_paths() {
        assert!(looks_like_hub_id("CMU-AIRe/SeeQ-3B"));
        assert!(looks_like_hub_id("CMU-AIRe/SeeQ-3B@v1.0"));
        assert!(!looks_like_hub_id("/tmp/ckpt"));
        assert!(!looks_like_hub_id("ckpt"));
        assert!(!looks_like_hub_id("a/b/c"));
    }
}
