//! Writing a checkpoint directory in the project's format, all files at once and durably (a crash leaves the
//! previous directory or the complete new one). The demo, the benchmark presets and the trainer all write
//! through here.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::Tensor;

use super::{CONFIG_FILE, NORM_STATS_FILE, TOKENIZER_FILE, WEIGHTS_FILE};
use crate::error::{Error, Result};
use crate::model::CheckpointConfig;

/// Everything a checkpoint directory holds.
pub struct CheckpointContents<'a> {
    pub config: &'a CheckpointConfig,
    /// Every tensor by its checkpoint name.
    pub tensors: &'a HashMap<String, Tensor>,
    /// `tokenizer.json`, as bytes (the model layer does not know the tokenizer).
    pub tokenizer_json: &'a [u8],
    /// `norm_stats.json`, as bytes.
    pub norm_stats_json: &'a [u8],
}

/// Writes `contents` as the checkpoint directory `dir`, replacing it if it exists.
pub fn write_checkpoint(dir: &Path, contents: &CheckpointContents<'_>) -> Result<()> {
    crate::durable::write_dir(dir, |staging| write_files(staging, contents))
        .map_err(|e| Error::checkpoint(dir, format!("writing the checkpoint: {e:#}")))
}

/// Writes the checkpoint's files into the existing, empty directory `dir` (callers make that durable).
pub fn write_files(dir: &Path, contents: &CheckpointContents<'_>) -> anyhow::Result<()> {
    let mut config = serde_json::to_string_pretty(contents.config)?;
    config.push('\n');
    std::fs::write(dir.join(CONFIG_FILE), config)?;
    // transformers reads safetensors only with a "format" entry in the metadata.
    let metadata = HashMap::from([("format".to_string(), "pt".to_string())]);
    let ordered: BTreeMap<&String, &Tensor> = contents.tensors.iter().collect();
    let weights = dir.join(WEIGHTS_FILE);
    safetensors::serialize_to_file(ordered, Some(metadata), &weights)?;
    // safetensors writes through a private (0600) temporary file: give the weights the mode every other file
    // gets from the umask, so a server running as another user can read them.
    std::fs::set_permissions(&weights, std::fs::metadata(dir.join(CONFIG_FILE))?.permissions())?;
    std::fs::write(dir.join(TOKENIZER_FILE), contents.tokenizer_json)?;
    std::fs::write(dir.join(NORM_STATS_FILE), contents.norm_stats_json)?;
    Ok(())
}
