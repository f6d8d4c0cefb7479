//! `seeq train` configuration: every key of `config/train.toml` is also a flag and an env var
//! (CLI > env > file > default).

use std::path::PathBuf;

use anyhow::Context;

use crate::config::layered_config;
use crate::load::DeviceSpec;

use super::dataset::ColumnMapping;
use super::objective::Objective;

/// Which weights the optimiser updates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Trainable {
    /// Everything (the paper's setting).
    #[default]
    Full,
    /// Everything but the SigLIP vision tower.
    FreezeVision,
    /// Only the SeeQ heads (action projection, value token, Q head): CPU-sized runs.
    Heads,
}

/// What a failed final push does to `seeq train`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PushFailure {
    /// Exit non-zero: the checkpoint the run was for never reached the fleet.
    #[default]
    Fail,
    /// Log it and exit 0 (the checkpoints are on disk; push them later with the admin service).
    Warn,
}

layered_config! { TrainArgs => TrainConfig {
    /// Output directory: checkpoints/step-NNNNNN/ (pushed as version <run>-step-NNNNNN, <run> = this
    /// directory's name and a random suffix drawn when the run starts) and resume/.
    out: PathBuf = PathBuf::from("runs/seeq"), "SEEQ_TRAIN_OUT";
    /// Optimiser steps.
    steps: usize = 1000, "SEEQ_TRAIN_STEPS";
    /// seeq-td-bon, subtask-sarsa, task-mc, task-td-bon, ntp-no-conditioning or neither.
    objective: Objective = Objective::SeeqTdBon, "SEEQ_TRAIN_OBJECTIVE";
    /// Transitions per step (the paper finetunes with 128).
    batch_size: usize = 8, "SEEQ_TRAIN_BATCH_SIZE";
    /// Transitions per forward/backward pass; gradients of the micro-batches add up to the batch's (0 = the
    /// whole batch at once). Bounds activation memory for large models.
    micro_batch_size: usize = 0, "SEEQ_TRAIN_MICRO_BATCH_SIZE";
    /// Peak learning rate (finetuning: 5e-6).
    lr: f64 = 5e-6, "SEEQ_TRAIN_LR";
    /// Final learning rate of the cosine schedule (finetuning: 5e-7).
    lr_end: f64 = 5e-7, "SEEQ_TRAIN_LR_END";
    /// Linear warm-up steps (finetuning: 0; pretraining: 1000).
    warmup_steps: usize = 0, "SEEQ_TRAIN_WARMUP_STEPS";
    /// AdamW decoupled weight decay.
    weight_decay: f64 = 1e-6, "SEEQ_TRAIN_WEIGHT_DECAY";
    /// Global gradient-norm clip.
    grad_clip: f64 = 1.0, "SEEQ_TRAIN_GRAD_CLIP";
    /// EMA rate of the target network.
    ema_tau: f64 = 0.005, "SEEQ_TRAIN_EMA_TAU";
    /// Weight of the next-token loss, for objectives that use it (lambda).
    ntp_weight: f64 = 0.1, "SEEQ_TRAIN_NTP_WEIGHT";
    /// Discounts are defined at this rate (Hz), whatever the dataset's fps.
    reference_hz: f64 = 150.0, "SEEQ_TRAIN_REFERENCE_HZ";
    /// full, freeze-vision or heads.
    trainable: Trainable = Trainable::Full, "SEEQ_TRAIN_TRAINABLE";
    /// Dataset column of absolute EEF actions, or slices of several joined by `+`, concatenated in order:
    /// `COLUMN` (all of it) or `COLUMN[START:END]` (a half-open range; a shape-[1] column is 1 wide), e.g.
    /// `eef_sim_pose_action[0:6]+action[6:7]+eef_sim_pose_action[6:12]+action[13:14]` or
    /// `left_eef_pose_action+left_gripper_action+right_eef_pose_action+right_gripper_action`. The total width
    /// must be the critic's action dim (14).
    action_column: String = "action".into(), "SEEQ_TRAIN_ACTION_COLUMN";
    /// Dataset column of the current EEF state, or slices of several joined by `+` (the syntax of
    /// `action_column`), as wide as the actions.
    state_column: String = "observation.state".into(), "SEEQ_TRAIN_STATE_COLUMN";
    /// Per-frame subtask annotation column.
    subtask_column: String = "subtask_annotation".into(), "SEEQ_TRAIN_SUBTASK_COLUMN";
    /// Push (and save) every this many steps; 0 = only at the end.
    push_every: usize = 0, "SEEQ_TRAIN_PUSH_EVERY";
    /// Also save a checkpoint (out/checkpoints/step-NNNNNN, with `last` pointing at the newest) every this many
    /// steps; 0 = only at pushes and at the end.
    save_every: usize = 0, "SEEQ_TRAIN_SAVE_EVERY";
    /// Keep the newest this many saved checkpoints, deleting older ones (never one still being pushed); 0 =
    /// keep all.
    keep: usize = 0, "SEEQ_TRAIN_KEEP";
    /// Serve each pushed checkpoint as soon as the server has verified it; false (the default): pushes only
    /// stage them (listed by `seeq checkpoints list`, activated by hand with `seeq checkpoints activate`).
    #[arg(num_args = 0..=1, default_missing_value = "true")]
    activate: bool = false, "SEEQ_TRAIN_ACTIVATE";
    /// With `activate`: a pushed checkpoint is served only if its evaluation on the held-out episodes has a
    /// TD error (mean squared) at most this...
    gate_max_td_error: f64 = 0.05, "SEEQ_TRAIN_GATE_MAX_TD_ERROR";
    /// ...a correlation of Q with the discounted Monte-Carlo return at least this...
    gate_min_return_correlation: f64 = 0.5, "SEEQ_TRAIN_GATE_MIN_RETURN_CORRELATION";
    /// ...and a subtask exact-match rate at least this (0: subtasks are not decoded for the gate).
    gate_min_subtask_exact_match: f64 = 0.0, "SEEQ_TRAIN_GATE_MIN_SUBTASK_EXACT_MATCH";
    /// Evaluate every this many frames of the held-out episodes.
    eval_stride: usize = 1, "SEEQ_TRAIN_EVAL_STRIDE";
    /// fail: exit non-zero when the final push fails (after its retries); warn: log it and exit 0.
    /// Intermediate pushes that fail are logged and never stop training.
    push_failure: PushFailure = PushFailure::Fail, "SEEQ_TRAIN_PUSH_FAILURE";
    /// Log every this many steps.
    log_every: usize = 10, "SEEQ_TRAIN_LOG_EVERY";
    /// Seed of the sampler.
    seed: u64 = 0, "SEEQ_TRAIN_SEED";
    /// cpu, cuda or cuda:N.
    device: DeviceSpec = DeviceSpec::Cpu, "SEEQ_TRAIN_DEVICE";
} optional {
    /// LeRobot dataset directory (required).
    dataset: PathBuf, "SEEQ_TRAIN_DATASET";
    /// Checkpoint to start from (directory or hub id); unset = the built-in demo model.
    init: String, "SEEQ_TRAIN_INIT";
    /// Norm-stats embodiment of the dataset's actions; unset = the checkpoint's only embodiment.
    embodiment: String, "SEEQ_TRAIN_EMBODIMENT";
    /// Camera mapping `critic_camera=dataset_feature,...` (image or video features; video is decoded with
    /// ffmpeg); unset = features named observation.images.<camera>.
    cameras: String, "SEEQ_TRAIN_CAMERAS";
    /// Held-out episodes (`episode_index` values: `3,7`, `8..10`), left out of training and evaluated before every
    /// push with `activate`; unset with `activate`: the last tenth of the episodes (at least one).
    eval_episodes: String, "SEEQ_TRAIN_EVAL_EPISODES";
    /// Server to push checkpoints to (host:port, or https://host:port for TLS); unset = no pushes.
    push: String, "SEEQ_TRAIN_PUSH";
    /// File holding the server's admin token.
    admin_token_file: PathBuf, "SEEQ_TRAIN_ADMIN_TOKEN_FILE";
    /// PEM file of the CA to trust for the push server's certificate (turns TLS on); unset = the Mozilla roots
    /// for https:// targets.
    push_ca_file: PathBuf, "SEEQ_TRAIN_PUSH_CA_FILE";
    /// Name the push server's certificate must carry, when not the target's host.
    push_tls_name: String, "SEEQ_TRAIN_PUSH_TLS_NAME";
}}

impl TrainConfig {
    /// The camera mapping as the dataset reader takes it.
    pub fn camera_map(&self) -> anyhow::Result<Vec<(String, String)>> {
        self.cameras
            .as_deref()
            .unwrap_or_default()
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|pair| {
                pair.split_once('=')
                    .map(|(c, f)| (c.trim().to_string(), f.trim().to_string()))
                    .ok_or_else(|| anyhow::anyhow!("cameras: expected critic_camera=dataset_feature, got {pair:?}"))
            })
            .collect()
    }

    /// `action_column`, parsed.
    pub fn action_mapping(&self) -> anyhow::Result<ColumnMapping> {
        ColumnMapping::parse(&self.action_column).context("action_column")
    }

    /// `state_column`, parsed.
    pub fn state_mapping(&self) -> anyhow::Result<ColumnMapping> {
        ColumnMapping::parse(&self.state_column).context("state_column")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::load_layered;

    #[test]
    fn the_shipped_train_config_documents_the_defaults() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/train.toml");
        let cfg = load_layered(TrainArgs::default(), Some(&path)).unwrap();
        assert_eq!(cfg, TrainConfig::default());
    }

    #[test]
    fn camera_pairs_parse() {
        let cfg = TrainConfig {
            cameras: Some("base_0_rgb=observation.images.top, left_wrist_0_rgb=observation.images.left".into()),
            ..Default::default()
        };
        assert_eq!(cfg.camera_map().unwrap()[1], ("left_wrist_0_rgb".into(), "observation.images.left".into()));
        let bad = TrainConfig { cameras: Some("oops".into()), ..Default::default() };
        assert!(bad.camera_map().is_err());
    }

    #[test]
    fn column_mappings_parse_with_the_key_named() {
        let cfg = TrainConfig { state_column: "left_state+right_state[0:7]".into(), ..Default::default() };
        assert_eq!(cfg.state_mapping().unwrap().to_string(), "left_state+right_state[0:7]");
        assert_eq!(cfg.action_mapping().unwrap(), ColumnMapping::column("action"));
        let bad = TrainConfig { action_column: "action[0:".into(), ..Default::default() };
        let err = format!("{:#}", bad.action_mapping().unwrap_err());
        assert!(err.starts_with("action_column: ") && err.contains("\"action[0:\""), "{err}");
    }
}
