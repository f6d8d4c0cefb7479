//! `seeq eval`: a checkpoint on held-out episodes of a LeRobot dataset (the metrics of `train::eval`), with
//! the same dataset-mapping flags as `seeq train`. Writes `OUT/eval.json` (the summary), `OUT/frames.jsonl`
//! (every evaluated frame) and `OUT/plots/`; prints a summary, or the JSON with `--json`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use crate::load::DeviceSpec;
use crate::train::config::{TrainConfig, Trainable};
use crate::train::eval::{evaluate, select_episodes, EvalOptions, EvalReport};
use crate::train::objective::Objective;
use crate::train::trainer::Trainer;

#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// Checkpoint to evaluate (directory or hub id).
    #[arg(long)]
    pub checkpoint: String,
    /// LeRobot v3.0 or v2.1 dataset directory.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Episodes to evaluate (`episode_index` values: `3,7`, `8..10`); default: all.
    #[arg(long)]
    pub episodes: Option<String>,
    /// Where eval.json and the plots are written.
    #[arg(long, default_value = "runs/eval")]
    pub out: PathBuf,
    /// Print the summary as JSON on stdout (for scripts and gates).
    #[arg(long)]
    pub json: bool,
    /// Camera mapping `critic_camera=dataset_feature,...` (as `seeq train --cameras`).
    #[arg(long)]
    pub cameras: Option<String>,
    /// The action mapping (as `seeq train --action-column`).
    #[arg(long, default_value = "action")]
    pub action_column: String,
    /// The state mapping (as `seeq train --state-column`).
    #[arg(long, default_value = "observation.state")]
    pub state_column: String,
    /// The per-frame subtask annotation column.
    #[arg(long, default_value = "subtask_annotation")]
    pub subtask_column: String,
    /// Norm-stats embodiment of the dataset's actions; default: the checkpoint's only one.
    #[arg(long)]
    pub embodiment: Option<String>,
    /// The objective whose TD target the TD error is measured against; default: the one the checkpoint was
    /// trained with (seeq-td-bon when it does not say).
    #[arg(long, value_enum)]
    pub objective: Option<Objective>,
    /// Evaluate every this many frames.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Skip subtask decoding (faster; no subtask scores).
    #[arg(long)]
    pub no_decode: bool,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: DeviceSpec,
}

/// The objective a checkpoint was trained with, from its lineage.
fn trained_objective(checkpoint: &str) -> anyhow::Result<Option<Objective>> {
    let config = crate::load::CheckpointSource::open(Some(checkpoint))?.config;
    Ok(config.seeq.trained.and_then(|t| serde_json::from_value(serde_json::Value::String(t.objective)).ok()))
}

pub fn run(args: &EvalArgs) -> anyhow::Result<EvalReport> {
    let objective = match args.objective {
        Some(o) => o,
        None => trained_objective(&args.checkpoint)?.unwrap_or_default(),
    };
    // The trainer's view of the data and its target network (the checkpoint's weights). Its `out` is a path
    // that does not exist (the trainer only writes there when it trains), so no training state is picked up.
    let nowhere = std::env::temp_dir().join(format!("seeq-eval-{}-{:08x}", std::process::id(), rand::random::<u32>()));
    let cfg = TrainConfig {
        dataset: Some(args.dataset.clone()),
        init: Some(args.checkpoint.clone()),
        out: nowhere,
        embodiment: args.embodiment.clone(),
        cameras: args.cameras.clone(),
        action_column: args.action_column.clone(),
        state_column: args.state_column.clone(),
        subtask_column: args.subtask_column.clone(),
        objective,
        trainable: Trainable::Heads,
        device: args.device,
        ..TrainConfig::default()
    };
    let trainer = Trainer::new(cfg).context("opening the checkpoint and the dataset")?;
    let episodes = match &args.episodes {
        Some(spec) => select_episodes(trainer.dataset(), spec)?,
        None => (0..trainer.dataset().episodes.len()).collect(),
    };
    let options = EvalOptions { episodes, stride: args.stride, decode: !args.no_decode };
    let evaluation = evaluate(&trainer, &options)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let summary = serde_json::to_string_pretty(&evaluation.report)?;
    crate::durable::write_file(&args.out.join("eval.json"), summary.as_bytes())?;
    evaluation.write_frames(&args.out.join("frames.jsonl"))?;
    let plots = evaluation.write_plots(&args.out.join("plots"))?;
    tracing::info!(out = %args.out.display(), plots = plots.len(), "wrote eval.json and the plots");
    Ok(evaluation.report)
}

/// The summary in a few lines.
pub fn print(report: &EvalReport) {
    println!("episodes {:?}: {} frames", report.episodes, report.frames);
    println!("TD error (mean squared): {:.5}", report.td_mse);
    match report.q_return_correlation {
        Some(r) => println!("Q vs discounted return: Pearson r = {r:.3}"),
        None => println!("Q vs discounted return: undefined (constant series)"),
    }
    println!(
        "Q: mean {:.4}, std {:.4}{}",
        report.q_mean,
        report.q_std,
        if report.q_finite { "" } else { " (NON-FINITE)" }
    );
    if let Some(s) = &report.subtask {
        println!(
            "subtask decoding: exact match {:.3}, token accuracy {:.3} ({} frames)",
            s.exact_match, s.token_accuracy, s.frames
        );
    }
    if let Some(c) = &report.candidates {
        println!(
            "demonstrated chunk vs {} cached candidates: beats all {:.3}, beats on average {:.3} of them ({} frames)",
            c.candidates, c.demo_beats_all, c.demo_beats_fraction, c.frames
        );
    }
}
