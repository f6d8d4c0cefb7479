//! `seeq sim record` and `seeq sim eval`.

use std::path::PathBuf;

use clap::{Args, Subcommand};

use crate::sim::eval::{CriticArm, EvalOptions};
use crate::sim::record::{record, RecordOptions};

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Record base-policy rollouts of the simulated task as a LeRobot v2.1 dataset (subtask annotations,
    /// per-episode success, cached candidates) that `seeq train` reads.
    Record(RecordArgs),
    /// Closed-loop success on seeded episodes: the base policy alone, and best-of-N steering through each
    /// --critic (a running `seeq serve`); a table, or one JSON object with --json; PNG plots in --plots.
    Eval(EvalArgs),
}

#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    #[arg(long, default_value_t = 200)]
    pub episodes: usize,
    /// Scene seed of the first episode (episode i is scene seed + i); every arm runs the same scenes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A critic to steer with, HOST:PORT or NAME=HOST:PORT (repeatable, one arm each; the first unnamed one is
    /// `steered`, later ones `steered-2`, ...).
    #[arg(long)]
    pub critic: Vec<String>,
    /// Candidates the base policy proposes at each replan (N of best-of-N).
    #[arg(long, default_value_t = 8)]
    pub num_candidates: usize,
    /// Decode the subtask every this many replans and reuse it between (the paper's cadence: 4).
    #[arg(long, default_value_t = 4)]
    pub decode_every: usize,
    /// Episodes run at once per steered arm (robots sharing each server).
    #[arg(long, default_value_t = 8)]
    pub robots: usize,
    /// Directory for success.png and value-curve.png.
    #[arg(long, default_value = "sim-eval")]
    pub plots: PathBuf,
    /// Print one JSON object `{"arms": {NAME: {episodes, successes, success_rate, ci95, ...}}}` instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Args)]
pub struct RecordArgs {
    /// Episodes to record.
    #[arg(long, default_value_t = 200)]
    pub episodes: usize,
    /// A new (or empty) dataset directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Scene seed of the first episode (episode i is scene seed + i). Keep evaluation seeds apart from these.
    #[arg(long, default_value_t = 1_000_000)]
    pub seed: u64,
    /// Base-policy candidates cached per frame for the best-of-N backup.
    #[arg(long, default_value_t = 8)]
    pub num_candidates: usize,
}

pub fn run(command: &SimCommand) -> anyhow::Result<()> {
    match command {
        SimCommand::Record(args) => {
            let opts = RecordOptions { episodes: args.episodes, seed: args.seed, num_candidates: args.num_candidates };
            let summary = record(&args.out, &opts)?;
            tracing::info!(dir = %args.out.display(), episodes = summary.episodes, successes = summary.successes,
                frames = summary.frames, tasks = summary.tasks, subtasks = summary.subtasks, "recorded the sim dataset");
        }
        SimCommand::Eval(args) => {
            let critics = args
                .critic
                .iter()
                .enumerate()
                .map(|(i, spec)| {
                    let default = if i == 0 { "steered".to_string() } else { format!("steered-{}", i + 1) };
                    CriticArm::parse(spec, &default)
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            let opts = EvalOptions {
                episodes: args.episodes,
                seed: args.seed,
                critics,
                num_candidates: args.num_candidates,
                decode_every: args.decode_every,
                robots: args.robots,
                plots: args.plots.clone(),
            };
            let evaluation = tokio::runtime::Runtime::new()?.block_on(crate::sim::eval::run(&opts))?;
            if args.json {
                println!("{}", serde_json::to_string(&evaluation.report)?);
            } else {
                crate::sim::eval::print(&evaluation);
            }
        }
    }
    Ok(())
}
