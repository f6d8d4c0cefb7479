//! The backend thread: owns the compute, runs one batch at a time, answers every job of it.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::AtomicUsize;
use std::sync::mpsc::Receiver;
use std::sync::Arc;
use std::time::Instant;

use super::queue::Batcher;
use super::{EngineConfig, EngineError, Job};
use crate::model::{CriticInput, CriticOutput};

pub(super) fn spawn(rx: Receiver<Job>, config: EngineConfig, depth: Arc<AtomicUsize>) {
    let mut batcher = Batcher::new(rx, config, depth);
    std::thread::Builder::new()
        .name("seeq-backend".into())
        .spawn(move || {
            while let Some(batch) = batcher.next_batch() {
                run_batch(batch);
            }
            tracing::debug!("engine queue closed; backend thread exits");
        })
        .expect("spawning the backend thread");
}

fn run_batch(batch: Vec<Job>) {
    let started = Instant::now();
    for job in &batch {
        metrics::histogram!("seeq_queue_duration_seconds", "kind" => job.kind.as_str())
            .record(started.duration_since(job.enqueued).as_secs_f64());
    }
    // Jobs prepared for different model versions (a swap happened while they queued) run separately.
    let mut groups: Vec<Vec<Job>> = Vec::new();
    for job in batch {
        match groups.iter_mut().find(|g| Arc::ptr_eq(&g[0].model, &job.model)) {
            Some(g) => g.push(job),
            None => groups.push(vec![job]),
        }
    }
    for group in groups {
        run_group(group);
    }
}

fn run_group(jobs: Vec<Job>) {
    let model = jobs[0].model.clone();
    let inputs: Vec<CriticInput> = jobs.iter().map(|j| j.input.clone()).collect();
    metrics::histogram!("seeq_batch_size_requests").record(jobs.len() as f64);
    let candidates: usize =
        inputs.iter().filter_map(|i| i.candidates.as_ref()).map(|c| c.actions.dim(0).unwrap_or(0)).sum();
    metrics::histogram!("seeq_batch_size_candidates").record(candidates as f64);

    let started = Instant::now();
    let result = run_guarded(&model.critic.critic, &inputs);
    metrics::histogram!("seeq_inference_duration_seconds").record(started.elapsed().as_secs_f64());
    match result {
        Ok(outputs) => {
            for (job, out) in jobs.into_iter().zip(outputs) {
                record_work(&out);
                let _ = job.reply.send(Ok(out));
            }
        }
        // Inputs are validated before they are queued, so a failing batch is a bug; rerun its jobs one by
        // one so that a single poisonous request cannot fail the other robots in its batch.
        Err(message) if jobs.len() > 1 => {
            tracing::error!(%message, jobs = jobs.len(), "batch failed; retrying its jobs one at a time");
            for job in jobs {
                run_group(vec![job]);
            }
        }
        Err(message) => {
            tracing::error!(%message, "inference failed");
            for job in jobs {
                let _ = job.reply.send(Err(EngineError::Internal(message.clone())));
            }
        }
    }
}

fn run_guarded(critic: &crate::model::Critic, inputs: &[CriticInput]) -> Result<Vec<CriticOutput>, String> {
    match std::panic::catch_unwind(AssertUnwindSafe(|| critic.run(inputs))) {
        Ok(Ok(out)) => Ok(out),
        Ok(Err(e)) => Err(e.to_string()),
        Err(panic) => Err(panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "panic in the model".into())),
    }
}

fn record_work(out: &CriticOutput) {
    if let Some(q) = &out.q_values {
        metrics::counter!("seeq_candidates_scored_total").increment(q.len() as u64);
    }
    if out.subtask_decoded {
        metrics::counter!("seeq_subtask_tokens_decoded_total").increment(out.subtask_ids.len() as u64);
    }
}
