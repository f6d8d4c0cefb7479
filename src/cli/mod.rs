//! The `seeq` command line.

pub mod bench;
pub mod checkpoints;
pub mod eval;
pub mod score;
pub mod sim;

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

use crate::demo::Preset;
use crate::load::{DeviceSpec, Precision};

#[derive(Debug, Parser)]
#[command(name = "seeq", version, about = "Serve, score with and train SeeQ critics for robot fleets")]
pub struct Cli {
    /// Log format on stderr: text, or json (one JSON object a line: timestamp, level, target, fields).
    #[arg(long, global = true, env = "SEEQ_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    #[command(subcommand)]
    pub command: Command,
}

/// How log events are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

impl LogFormat {
    /// Installs the process's log subscriber: events on stderr in this format, filtered by RUST_LOG (default
    /// info). Call once, first thing in main.
    pub fn init(self) {
        let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
        let builder = tracing_subscriber::fmt().with_writer(std::io::stderr).with_env_filter(filter);
        match self {
            LogFormat::Text => builder.with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())).init(),
            LogFormat::Json => builder.json().with_ansi(false).with_current_span(false).with_span_list(false).init(),
        }
    }
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Write a deterministic random checkpoint (the built-in DEMO model by default; not SeeQ-3B).
    DemoCheckpoint {
        /// Directory to write config.json, model.safetensors, tokenizer.json and norm_stats.json into.
        #[arg(long)]
        out: PathBuf,
        /// Model size. `medium` and `seeq3b` (about 12 GB in f32) are for benchmarks.
        #[arg(long, value_enum, default_value = "demo")]
        preset: Preset,
        #[arg(long, default_value_t = crate::demo::DEMO_SEED)]
        seed: u64,
    },
    /// Serve the critic over gRPC (the built-in DEMO model unless --checkpoint is given).
    Serve {
        /// TOML config file (see config/seeq.toml); CLI flags and env vars override it.
        #[arg(long, env = "SEEQ_CONFIG")]
        config: Option<PathBuf>,
        #[command(flatten)]
        args: crate::config::ServeArgs,
    },
    /// Fleet load generator: K robots replanning at R Hz against a server (or, with no --target, an
    /// in-process server with and without batching, side by side).
    Bench(bench::BenchArgs),
    /// Finetune a critic on a LeRobot v3.0 or v2.1 dataset (TD-BoN + next-token loss by default) and push its
    /// checkpoints to a running server.
    Train {
        /// TOML config file (see config/train.toml); CLI flags and env vars override it.
        #[arg(long, env = "SEEQ_TRAIN_CONFIG")]
        config: Option<PathBuf>,
        #[command(flatten)]
        args: crate::train::config::TrainArgs,
    },
    /// Write a small synthetic LeRobot v2.1 dataset (with subtask annotations and cached candidates for the
    /// demo model's 60-step chunks), to try `seeq train` on.
    DemoDataset {
        #[arg(long)]
        out: PathBuf,
        /// Frames per second (RoboCOIN uses 30 and 50).
        #[arg(long, default_value_t = 30)]
        fps: u32,
        #[arg(long, default_value_t = 4)]
        episodes: usize,
        /// Cached candidates per frame.
        #[arg(long, default_value_t = 8)]
        candidates: usize,
    },
    /// Evaluate a checkpoint on episodes of a LeRobot dataset: TD error, Q against the Monte-Carlo return,
    /// subtask decoding, the demonstration against cached candidates; eval.json and value-curve plots.
    Eval(eval::EvalArgs),
    /// List, activate or roll back the checkpoint versions of a running server (its admin service).
    Checkpoints {
        #[command(subcommand)]
        command: checkpoints::CheckpointsCommand,
    },
    /// The simulated bimanual task: record datasets for `seeq train`, and evaluate the base policy against
    /// steering through running critics.
    Sim {
        #[command(subcommand)]
        command: sim::SimCommand,
    },
    /// Decode the subtask (if not given) and score the candidates of one request file; prints JSON.
    Score {
        #[command(flatten)]
        model: ModelArgs,
        /// Request JSON (see README); image paths are relative to it.
        #[arg(long)]
        request: PathBuf,
    },
}

/// Which checkpoint to load and where.
#[derive(Debug, Clone, Args)]
pub struct ModelArgs {
    /// Checkpoint directory or hub repo id (owner/name[@revision]). Default: the built-in demo model.
    #[arg(long, env = "SEEQ_CHECKPOINT")]
    pub checkpoint: Option<String>,
    /// cpu, cuda or cuda:N.
    #[arg(long, env = "SEEQ_DEVICE", default_value = "cpu")]
    pub device: DeviceSpec,
    /// Weight precision: f32, f16, or bf16 (CUDA only).
    #[arg(long, env = "SEEQ_DTYPE", value_enum, default_value = "f32")]
    pub dtype: Precision,
}

impl ModelArgs {
    pub fn load(&self) -> crate::Result<crate::load::LoadedCritic> {
        crate::load::LoadedCritic::load(self.checkpoint.as_deref(), &self.device.open()?, self.dtype)
    }
}
