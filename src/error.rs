//! The project's one error type. Every failure a caller can act on has its own variant; the gRPC layer
//! maps them to status codes in one place.

use std::path::PathBuf;

/// A request that cannot be served as sent. The message names the field and the limit.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    #[error("task: must not be empty")]
    EmptyTask,
    #[error("task: {tokens} tokens, the limit is {max}")]
    TaskTooLong { tokens: usize, max: usize },
    #[error("subtask: {tokens} tokens, the limit is {max}")]
    SubtaskTooLong { tokens: usize, max: usize },
    #[error("images: unknown camera {camera:?}; this model's cameras are {known:?}")]
    UnknownCamera { camera: String, known: Vec<String> },
    #[error("images: camera {camera:?} is given twice")]
    DuplicateCamera { camera: String },
    #[error("images[{camera}]: {message}")]
    BadImage { camera: String, message: String },
    #[error(
        "embodiment: unknown embodiment {embodiment:?}; norm stats exist for {known:?} (or send normalized actions)"
    )]
    UnknownEmbodiment { embodiment: String, known: Vec<String> },
    #[error("candidates: count must be in 1..={max}, got {count}")]
    CandidateCount { count: usize, max: usize },
    #[error("candidates: dims must be {expected} (the model's action_dim), got {got}")]
    ActionDims { expected: usize, got: usize },
    #[error("candidates: steps must be in 1..={horizon} (the model's action_horizon), got {steps}")]
    ActionSteps { steps: usize, horizon: usize },
    #[error("candidates: values has {got} floats, expected count*steps*dims = {expected}")]
    ActionValues { expected: usize, got: usize },
    #[error("candidates: value at [{candidate}, {step}, {dim}] is {value}; actions must be finite")]
    NonFiniteAction { candidate: usize, step: usize, dim: usize, value: f32 },
    #[error("valid_steps: must be in 1..={steps} (the candidates' steps), got {valid_steps}")]
    ValidSteps { valid_steps: usize, steps: usize },
    #[error("{field}: {message}")]
    Malformed { field: String, message: String },
}

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Input(#[from] InputError),
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint { path: PathBuf, message: String },
    #[error("model: {0}")]
    Model(#[from] candle_core::Error),
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error("{context}: {source}")]
    Io { context: String, source: std::io::Error },
}

impl Error {
    pub fn checkpoint(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Checkpoint { path: path.into(), message: message.into() }
    }

    pub fn io(context: impl Into<String>, source: std::io::Error) -> Self {
        Self::Io { context: context.into(), source }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
