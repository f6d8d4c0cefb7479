//! Batch formation: take the oldest request, then every request that arrives within `max_batch_delay` of
//! it, up to `max_batch_size` requests and `max_batch_tokens` tokens. Expired and abandoned requests are
//! answered (or dropped) here, before they cost any compute.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, TryRecvError};
use std::sync::Arc;
use std::time::Instant;

use super::{EngineConfig, EngineError, Job};
use crate::model::{CheckpointConfig, CriticInput};

/// Tokens a request occupies in a batch: its prefix (present cameras, task, subtask or the decode budget,
/// "\n") and its candidates' suffixes.
pub fn job_tokens(cfg: &CheckpointConfig, input: &CriticInput) -> usize {
    let images = input.images.iter().flatten().count() * cfg.vision_config.tokens_per_image();
    let subtask = input.subtask_ids.as_ref().map_or(cfg.seeq.max_subtask_tokens, Vec::len) + 1;
    let suffix = input.candidates.as_ref().map_or(0, |c| c.actions.dim(0).unwrap_or(0) * (c.valid_steps + 1));
    images + input.task_ids.len() + subtask + suffix
}

pub(super) struct Batcher {
    rx: Receiver<Job>,
    config: EngineConfig,
    depth: Arc<AtomicUsize>,
    /// A job taken from the channel that did not fit the previous batch's token budget.
    held: Option<Job>,
}

impl Batcher {
    pub fn new(rx: Receiver<Job>, config: EngineConfig, depth: Arc<AtomicUsize>) -> Self {
        Self { rx, config, depth, held: None }
    }

    /// Blocks until a batch is ready; None once every engine handle is gone and the queue is empty.
    pub fn next_batch(&mut self) -> Option<Vec<Job>> {
        loop {
            let first = match self.held.take() {
                Some(job) => job,
                None => self.take(self.rx.recv().ok()?),
            };
            let Some(first) = admit(first) else { continue };
            let window_end = first.enqueued + self.config.max_batch_delay;
            let mut tokens = first.tokens;
            let mut batch = vec![first];
            while batch.len() < self.config.max_batch_size {
                let next = match self.rx.try_recv() {
                    Ok(job) => job,
                    Err(TryRecvError::Disconnected) => break,
                    Err(TryRecvError::Empty) => match window_end.checked_duration_since(Instant::now()) {
                        None => break,
                        Some(wait) => match self.rx.recv_timeout(wait) {
                            Ok(job) => job,
                            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
                        },
                    },
                };
                let Some(job) = admit(self.take(next)) else { continue };
                if tokens + job.tokens > self.config.max_batch_tokens {
                    self.held = Some(job);
                    break;
                }
                tokens += job.tokens;
                batch.push(job);
            }
            metrics::gauge!("seeq_queue_depth").set(self.depth.load(Ordering::Relaxed) as f64);
            // Waiting for the batch to fill may have outlived some deadlines, or some callers.
            let batch: Vec<Job> = batch.into_iter().filter_map(admit).collect();
            if batch.is_empty() {
                continue;
            }
            return Some(batch);
        }
    }

    fn take(&self, job: Job) -> Job {
        self.depth.fetch_sub(1, Ordering::Relaxed);
        job
    }
}

/// Keeps a job only if someone still waits for it and its deadline has not passed.
fn admit(job: Job) -> Option<Job> {
    if job.reply.is_closed() {
        metrics::counter!("seeq_jobs_dropped_total", "reason" => "cancelled").increment(1);
        return None;
    }
    if job.deadline.is_some_and(|d| d <= Instant::now()) {
        metrics::counter!("seeq_jobs_dropped_total", "reason" => "deadline_exceeded").increment(1);
        let _ = job.reply.send(Err(EngineError::DeadlineExceeded));
        return None;
    }
    Some(job)
}
