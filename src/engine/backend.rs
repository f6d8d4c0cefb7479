//! The backend thread: owns the compute, runs one batch at a time, answers every job of it.

use std::panic::AssertUnwindSafe;
use std::sync::mpsc::Receiver;
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::batcher::Batcher;
use super::{Backend, Done, EngineConfig, EngineError, Heartbeat, Job};

/// Marks the backend thread dead when it ends, by a panic too (the watchdog reads it).
struct AliveGuard(Arc<Heartbeat>);

impl Drop for AliveGuard {
    fn drop(&mut self) {
        self.0.alive.store(false, std::sync::atomic::Ordering::Release);
        self.0.set_busy(false);
        if std::thread::panicking() {
            tracing::error!("the backend thread panicked: no request will be answered any more");
        }
    }
}

pub(super) fn spawn<B: Backend>(rx: Receiver<Job<B>>, config: EngineConfig, heartbeat: Arc<Heartbeat>) {
    let mut batcher = Batcher::new(rx, config);
    std::thread::Builder::new()
        .name("seeq-backend".into())
        .spawn(move || {
            let alive = AliveGuard(heartbeat);
            while let Some(batch) = batcher.next_batch() {
                alive.0.set_busy(true);
                // Test builds: FAILPOINTS="backend-stall=sleep(<ms>)" holds every batch (a stuck device), and
                // "backend-panic=panic" kills the thread (a bug outside the guarded model run).
                fail::fail_point!("backend-stall");
                fail::fail_point!("backend-panic");
                run_batch(batch);
                alive.0.set_busy(false);
            }
            tracing::debug!("engine queue closed; backend thread exits");
        })
        .expect("spawning the backend thread");
}

fn run_batch<B: Backend>(batch: Vec<Job<B>>) {
    // Jobs prepared for different models (a swap happened while they queued) run separately.
    let mut groups: Vec<Vec<Job<B>>> = Vec::new();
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

/// One job's reply channel and how long it queued, apart from its input.
type Reply<B> = (tokio::sync::oneshot::Sender<Result<Done<<B as Backend>::Output>, EngineError>>, Duration);

fn run_group<B: Backend>(jobs: Vec<Job<B>>) {
    let model = jobs[0].model.clone();
    metrics::histogram!("seeq_batch_size_requests").record(jobs.len() as f64);
    let candidates: usize = jobs.iter().map(|j| j.cost.candidates).sum();
    metrics::histogram!("seeq_batch_size_candidates").record(candidates as f64);
    let started = Instant::now();
    let (inputs, replies): (Vec<B::Input>, Vec<Reply<B>>) = jobs
        .into_iter()
        .map(|j| {
            let queued = started.duration_since(j.enqueued);
            metrics::histogram!("seeq_queue_duration_seconds", "kind" => j.cost.kind.as_str())
                .record(queued.as_secs_f64());
            (j.input, (j.reply, queued))
        })
        .unzip();

    let result = run_guarded(model.as_ref(), &inputs);
    let compute = started.elapsed();
    metrics::histogram!("seeq_inference_duration_seconds").record(compute.as_secs_f64());
    match result {
        Ok(outputs) => {
            for ((reply, queued), output) in replies.into_iter().zip(outputs) {
                let _ = reply.send(Ok(Done { output, queued, compute }));
            }
        }
        // Inputs are validated before they are queued, so a failing batch is a bug; rerun its jobs one by
        // one so that a single poisonous request cannot fail the other robots in its batch.
        Err(message) if inputs.len() > 1 => {
            tracing::error!(%message, jobs = inputs.len(), "batch failed; retrying its jobs one at a time");
            metrics::counter!("seeq_batch_fallbacks_total").increment(1);
            for (input, (reply, queued)) in inputs.iter().zip(replies) {
                // run_guarded answers exactly one output for one input.
                let alone = Instant::now();
                let output = run_guarded(model.as_ref(), std::slice::from_ref(input)).map(|mut out| out.remove(0));
                let compute = compute + alone.elapsed();
                let _ = reply.send(output.map(|output| Done { output, queued, compute }).map_err(|message| {
                    tracing::error!(%message, "inference failed");
                    EngineError::Internal(message)
                }));
            }
        }
        Err(message) => {
            tracing::error!(%message, "inference failed");
            for (reply, _) in replies {
                let _ = reply.send(Err(EngineError::Internal(message.clone())));
            }
        }
    }
}

/// Runs a batch, turning a panic into an error and checking that every input got its output.
fn run_guarded<B: Backend>(model: &B, inputs: &[B::Input]) -> Result<Vec<B::Output>, String> {
    let outputs = match std::panic::catch_unwind(AssertUnwindSafe(|| model.run(inputs))) {
        Ok(result) => result?,
        Err(panic) => {
            return Err(panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "panic in the model".into()))
        }
    };
    if outputs.len() != inputs.len() {
        return Err(format!("the backend answered {} outputs for {} inputs", outputs.len(), inputs.len()));
    }
    Ok(outputs)
}
