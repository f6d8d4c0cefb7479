//! The serving engine: a bounded queue of preprocessed requests, a batcher that turns the requests of many
//! robots into few large batches, and a backend thread that owns the model and runs them (TEI's router shape).
//!
//! The engine does not own a model: each job carries the [`ServedModel`] it was preprocessed for, so a
//! checkpoint swap never runs a request on a model whose tokenizer or norm stats it was not prepared with,
//! and jobs already queued finish on the model they started with.

mod backend;
mod queue;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::checkpoint::LoadedCritic;
use crate::model::{CriticInput, CriticOutput};

/// A loaded critic and the version it is served under.
pub struct ServedModel {
    pub critic: LoadedCritic,
    pub version: String,
}

/// Batching limits.
#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// Most requests in one forward pass.
    pub max_batch_size: usize,
    /// Most tokens (prefix + suffix, padded) in one forward pass.
    pub max_batch_tokens: usize,
    /// How long the first request of a batch waits for others to join.
    pub max_batch_delay: Duration,
    /// Requests waiting beyond this are refused at once.
    pub max_queue: usize,
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self { max_batch_size: 16, max_batch_tokens: 32768, max_batch_delay: Duration::from_millis(5), max_queue: 256 }
    }
}

/// Why the engine did not answer a job.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EngineError {
    #[error("the server's queue is full ({0} requests waiting); retry with backoff")]
    QueueFull(usize),
    #[error("the deadline passed before the request could be answered")]
    DeadlineExceeded,
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error("inference failed: {0}")]
    Internal(String),
}

/// What a job is for (metrics labels).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobKind {
    Decode,
    Score,
}

impl JobKind {
    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::Decode => "decode",
            JobKind::Score => "score",
        }
    }
}

struct Job {
    input: CriticInput,
    model: Arc<ServedModel>,
    kind: JobKind,
    /// Tokens this job adds to a batch, for the token budget.
    tokens: usize,
    deadline: Option<Instant>,
    enqueued: Instant,
    reply: oneshot::Sender<Result<CriticOutput, EngineError>>,
}

/// Handle to the engine; cheap to clone. The backend thread stops when the last handle is dropped and the
/// queue is drained.
#[derive(Clone)]
pub struct Engine {
    queue: SyncSender<Job>,
    depth: Arc<AtomicUsize>,
    max_queue: usize,
}

impl Engine {
    /// Starts the backend thread.
    pub fn start(config: EngineConfig) -> Self {
        let (queue, rx) = std::sync::mpsc::sync_channel(config.max_queue);
        let depth = Arc::new(AtomicUsize::new(0));
        let max_queue = config.max_queue;
        backend::spawn(rx, config, depth.clone());
        Self { queue, depth, max_queue }
    }

    /// Queues `input` for `model` and waits for its result. Refuses at once when the queue is full. A job
    /// whose `deadline` passes before its batch starts is answered DeadlineExceeded without being computed;
    /// if the caller stops waiting (the client went away), the job is dropped before compute.
    pub async fn submit(
        &self,
        model: Arc<ServedModel>,
        input: CriticInput,
        deadline: Option<Instant>,
    ) -> Result<CriticOutput, EngineError> {
        let kind = if input.candidates.is_some() { JobKind::Score } else { JobKind::Decode };
        let tokens = queue::job_tokens(&model.critic.config, &input);
        let (reply, answer) = oneshot::channel();
        let job = Job { input, model, kind, tokens, deadline, enqueued: Instant::now(), reply };
        self.depth.fetch_add(1, Ordering::Relaxed);
        match self.queue.try_send(job) {
            Ok(()) => {}
            Err(e) => {
                self.depth.fetch_sub(1, Ordering::Relaxed);
                return Err(match e {
                    TrySendError::Full(_) => EngineError::QueueFull(self.max_queue),
                    TrySendError::Disconnected(_) => EngineError::ShuttingDown,
                });
            }
        }
        metrics::gauge!("seeq_queue_depth").set(self.depth.load(Ordering::Relaxed) as f64);
        answer.await.unwrap_or(Err(EngineError::ShuttingDown))
    }
}

/// The model new requests are prepared for. Swapping it never disturbs jobs already queued: they hold
/// their own reference to the model they were prepared with.
#[derive(Default)]
pub struct ModelSlot {
    current: std::sync::RwLock<Option<Arc<ServedModel>>>,
}

impl ModelSlot {
    pub fn current(&self) -> Option<Arc<ServedModel>> {
        self.current.read().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Makes `model` current and returns the one it replaces.
    pub fn swap(&self, model: Arc<ServedModel>) -> Option<Arc<ServedModel>> {
        let mut current = self.current.write().unwrap_or_else(|e| e.into_inner());
        current.replace(model)
    }
}
