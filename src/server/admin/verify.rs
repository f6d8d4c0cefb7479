//! What a checkpoint must pass before it may serve in place of the serving model, in order, the first failure
//! answering the caller: its files and config.json, compatibility with the serving model (cameras, action_dim,
//! action_horizon, image size, architecture), every tensor of the serving model's manifest present in the
//! safetensors headers with its shape, a full load on the serving device and dtype, and a warm-up forward pass
//! with finite Q-values (all FAILED_PRECONDITION). Runs on a blocking thread.

use std::path::{Path, PathBuf};

use super::store::Staging;
use super::AdminConfig;
use crate::engine::ServedModel;
use crate::load::{CheckpointSource, LoadedCritic};
use crate::model::checkpoint::verify::{check_compatible, check_tensors};
use crate::model::CheckpointFiles;
use crate::push::UnpackError;
use crate::server::status::Failure;

fn failed(message: impl Into<String>) -> Failure {
    Failure::failed_precondition("verification_failed", message)
}

fn incompatible(message: impl Into<String>) -> Failure {
    Failure::failed_precondition("incompatible", message)
}

/// Unpacks a complete, checksummed upload into its staging directory; returns the checkpoint directory.
pub fn unpack_upload(staging: &Staging) -> Result<PathBuf, Failure> {
    let dir = staging.checkpoint();
    std::fs::create_dir_all(&dir).map_err(|e| Failure::internal(format!("creating the staging directory: {e}")))?;
    crate::push::unpack(&staging.payload(), &dir).map_err(unpack_failure)?;
    let _ = std::fs::remove_file(staging.payload());
    Ok(dir)
}

fn unpack_failure(error: UnpackError) -> Failure {
    match error {
        UnpackError::Invalid(m) => failed(m),
        // The server's disk, not the checkpoint: INTERNAL, which the trainer retries once space is freed.
        UnpackError::Io(m) => Failure::internal(format!("the server could not store the upload: {m}")),
    }
}

/// Loads the checkpoint at `dir` (or the hub id `spec`) for serving next to `serving`, with every check.
/// `label` replaces the checkpoint's location in messages, so that server paths never reach the caller.
pub fn load_verified(
    spec: &str,
    label: &str,
    serving: &ServedModel,
    version: &str,
    config: &AdminConfig,
) -> Result<ServedModel, Failure> {
    let tidy = |m: String| m.replace(spec, label);
    let files = CheckpointFiles::resolve(spec).map_err(|e| failed(tidy(e.to_string())))?;
    let source = CheckpointSource::from_files(files).map_err(|e| failed(tidy(e.to_string())))?;
    check_compatible(&serving.critic.config, &source.config).map_err(incompatible)?;
    check_tensors(&serving.critic.config, &source.files).map_err(incompatible)?;
    let device = serving.critic.network.device().clone();
    let started = std::time::Instant::now();
    let mut critic = LoadedCritic::from_source(source, &device, config.dtype)
        .map_err(|e| failed(format!("loading the checkpoint: {}", tidy(e.to_string()))))?;
    crate::server::metrics::record_model_load(started);
    critic.preprocessor = critic.preprocessor.with_limits(config.limits);
    let out = crate::server::warm_up(&critic).map_err(|e| failed(format!("warm-up forward pass failed: {e}")))?;
    let q = out.first().and_then(|o| o.q_values.clone()).unwrap_or_default();
    if q.is_empty() || q.iter().any(|v| !v.is_finite()) {
        return Err(failed(format!("warm-up forward pass gave non-finite Q-values {q:?}")));
    }
    Ok(ServedModel { critic, version: version.to_string() })
}

/// Points a verified model's file paths at the store directory its checkpoint was moved into (the weights stay
/// mapped across the rename).
pub fn rehome(model: &mut ServedModel, stored: &Path) -> Result<(), Failure> {
    model.critic.files = CheckpointFiles::from_dir(stored).map_err(|e| Failure::internal(e.to_string()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_disk_answers_internal_and_a_bad_archive_failed_precondition() {
        let disk = unpack_failure(UnpackError::Io("writing config.json: No space left on device".into()));
        assert_eq!(disk.status.code(), tonic::Code::Internal);
        let archive = unpack_failure(UnpackError::Invalid("the archive has no files".into()));
        assert_eq!(archive.status.code(), tonic::Code::FailedPrecondition);
    }
}
