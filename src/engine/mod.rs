//! The serving engine: admission, a queue of preprocessed requests, a batcher that turns the requests of many
//! robots into few large batches, and a backend thread that owns the compute and runs them (TEI's router
//! shape).
//!
//! The engine is generic over a [`Backend`]: what runs a batch and what a job costs. The one used in serving
//! is the [`ServedModel`] (a loaded critic and its version); tests drive the same engine with fakes.
//!
//! A request first takes an [`Admission`] (a place in the queue, refused at once when `max_queue` requests are
//! already admitted), then is preprocessed, then submitted. So an overloaded server refuses before it decodes
//! a single image, and what it holds in memory is bounded by `max_queue` requests.
//!
//! The engine does not own a model: each job carries the backend it was preprocessed for, so a checkpoint swap
//! never runs a request on a model whose tokenizer or norm stats it was not prepared with, and jobs already
//! queued finish on the model they started with.

mod backend;
mod batcher;
mod served;

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::Sender;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

pub use served::{Answer, ServedModel};

/// What runs batches: a model, or a fake in tests.
pub trait Backend: Send + Sync + 'static {
    type Input: Send + 'static;
    type Output: Send + 'static;
    /// What `input` adds to a batch, for the token budget and the metrics.
    fn cost(&self, input: &Self::Input) -> JobCost;
    /// Runs one batch: one output per input, in order. An error fails the whole batch (the engine then
    /// retries its jobs one by one).
    fn run(&self, batch: &[Self::Input]) -> Result<Vec<Self::Output>, String>;
}

/// What one job costs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JobCost {
    pub kind: JobKind,
    /// Tokens the job adds to a batch (prefix and suffixes, padded).
    pub tokens: usize,
    /// Candidates it scores.
    pub candidates: usize,
}

/// A job's output, with where its time went.
#[derive(Debug)]
pub struct Done<T> {
    pub output: T,
    /// From queueing to the start of its batch.
    pub queued: Duration,
    /// Its batch's compute (a job that failed in its batch and was rerun alone: both runs).
    pub compute: Duration,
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
    /// Requests admitted (being preprocessed or waiting) beyond this are refused at once.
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
    #[error("this replica's inference backend has stopped; retry on another replica (it is being restarted)")]
    BackendDead,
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

struct Job<B: Backend> {
    input: B::Input,
    model: Arc<B>,
    cost: JobCost,
    deadline: Option<Instant>,
    enqueued: Instant,
    reply: oneshot::Sender<Result<Done<B::Output>, EngineError>>,
    /// Its place in the queue, given back when the batcher takes it.
    place: Option<Place>,
}

/// Requests admitted and not yet taken by the batcher, published as `seeq_queue_depth`.
#[derive(Debug, Default)]
struct Depth(AtomicUsize);

impl Depth {
    /// Takes a place unless `max` are taken.
    fn try_take(self: &Arc<Self>, max: usize) -> Option<Place> {
        self.0.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n < max).then_some(n + 1)).ok()?;
        self.publish();
        Some(Place(self.clone()))
    }

    fn get(&self) -> usize {
        self.0.load(Ordering::Acquire)
    }

    fn publish(&self) {
        metrics::gauge!("seeq_queue_depth").set(self.get() as f64);
    }
}

/// One admitted request's place in the queue; given back when dropped.
#[derive(Debug)]
struct Place(Arc<Depth>);

impl Drop for Place {
    fn drop(&mut self) {
        self.0 .0.fetch_sub(1, Ordering::AcqRel);
        self.0.publish();
    }
}

/// What the backend thread is doing, published by it for the server's watchdog.
#[derive(Debug)]
struct Heartbeat {
    /// False once the backend thread has ended (panicked, or the queue closed).
    alive: AtomicBool,
    /// When the batch being run now was taken; None between batches.
    busy_since: std::sync::Mutex<Option<Instant>>,
}

impl Default for Heartbeat {
    fn default() -> Self {
        Self { alive: AtomicBool::new(true), busy_since: std::sync::Mutex::new(None) }
    }
}

impl Heartbeat {
    fn set_busy(&self, busy: bool) {
        *self.busy_since.lock().unwrap_or_else(|e| e.into_inner()) = busy.then(Instant::now);
    }
}

/// The backend thread as the watchdog sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BackendState {
    /// False once the backend thread has died (a panic outside a batch's guarded run): no job will ever be
    /// answered again, and new ones are refused UNAVAILABLE.
    pub alive: bool,
    /// How long the batch being run now has been running; None between batches.
    pub busy_for: Option<Duration>,
}

/// Reads the backend thread's [`BackendState`]; holding one does not keep the engine open.
#[derive(Debug, Clone)]
pub struct BackendMonitor(Arc<Heartbeat>);

impl BackendMonitor {
    pub fn state(&self) -> BackendState {
        let busy_since = *self.0.busy_since.lock().unwrap_or_else(|e| e.into_inner());
        BackendState { alive: self.0.alive.load(Ordering::Acquire), busy_for: busy_since.map(|t| t.elapsed()) }
    }
}

/// Handle to the engine; cheap to clone. The backend thread stops when the last handle is dropped and the
/// queue is drained.
pub struct Engine<B: Backend> {
    queue: Sender<Job<B>>,
    depth: Arc<Depth>,
    max_queue: usize,
    heartbeat: Arc<Heartbeat>,
}

impl<B: Backend> Clone for Engine<B> {
    fn clone(&self) -> Self {
        Self {
            queue: self.queue.clone(),
            depth: self.depth.clone(),
            max_queue: self.max_queue,
            heartbeat: self.heartbeat.clone(),
        }
    }
}

/// A request's admission: its place in the queue, taken before any work is done for it.
pub struct Admission<B: Backend> {
    engine: Engine<B>,
    place: Place,
}

impl<B: Backend> Engine<B> {
    /// Starts the backend thread.
    pub fn start(config: EngineConfig) -> Self {
        let (queue, rx) = std::sync::mpsc::channel();
        let depth = Arc::new(Depth::default());
        let max_queue = config.max_queue.max(1);
        let heartbeat = Arc::new(Heartbeat::default());
        backend::spawn(rx, config, heartbeat.clone());
        Self { queue, depth, max_queue, heartbeat }
    }

    /// A view of the backend thread that does not keep the engine open (for a watchdog).
    pub fn monitor(&self) -> BackendMonitor {
        BackendMonitor(self.heartbeat.clone())
    }

    /// Admits one request, or refuses at once with QueueFull when `max_queue` are admitted already (and with
    /// BackendDead once the backend thread has died: nothing would answer it).
    pub fn admit(&self) -> Result<Admission<B>, EngineError> {
        if !self.heartbeat.alive.load(Ordering::Acquire) {
            return Err(EngineError::BackendDead);
        }
        match self.depth.try_take(self.max_queue) {
            Some(place) => Ok(Admission { engine: self.clone(), place }),
            None => Err(EngineError::QueueFull(self.max_queue)),
        }
    }

    /// Requests admitted and not yet taken into a batch.
    pub fn queue_depth(&self) -> usize {
        self.depth.get()
    }
}

impl<B: Backend> Admission<B> {
    /// Queues `input` for `model` now, and returns the wait for its result. A job whose `deadline` passes
    /// before its batch starts is answered DeadlineExceeded without being computed; if the caller stops waiting
    /// (the client went away), the job is dropped before compute.
    pub fn submit(
        self,
        model: Arc<B>,
        input: B::Input,
        deadline: Option<Instant>,
    ) -> impl std::future::Future<Output = Result<Done<B::Output>, EngineError>> {
        let cost = model.cost(&input);
        let (reply, answer) = oneshot::channel();
        let job = Job { input, model, cost, deadline, enqueued: Instant::now(), reply, place: Some(self.place) };
        // If the backend is gone, the job (and its reply sender) is dropped and the wait below says so.
        let _ = self.engine.queue.send(job);
        async move { answer.await.unwrap_or(Err(EngineError::ShuttingDown)) }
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

#[cfg(test)]
mod tests;
