//! The engine's behaviour with a fake backend: batch formation, the token budget and held jobs, deadlines,
//! cancellation, a poisonous job retried alone, model-version groups, admission limits.
//!
//! The fake can hold the backend thread inside a batch (a "gate" job) until the test lets it go, so that jobs
//! pile up in the queue deterministically, without sleeps.

use std::sync::mpsc::{Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::*;

#[derive(Debug, Clone)]
struct Input {
    label: String,
    tokens: usize,
}

fn input(label: &str) -> Input {
    Input { label: label.into(), tokens: 10 }
}

/// Records every batch it runs; fails any batch holding "poison", panics on "panic", and blocks on "gate" until
/// the test sends on `release` (after telling the test it has entered).
struct Fake {
    name: &'static str,
    runs: Mutex<Vec<Vec<String>>>,
    entered: Mutex<Sender<()>>,
    release: Mutex<Receiver<()>>,
}

struct Control {
    entered: Receiver<()>,
    release: Sender<()>,
}

fn fake(name: &'static str) -> (Arc<Fake>, Control) {
    let (entered_tx, entered) = std::sync::mpsc::channel();
    let (release, release_rx) = std::sync::mpsc::channel();
    let fake = Fake { name, runs: Mutex::default(), entered: Mutex::new(entered_tx), release: Mutex::new(release_rx) };
    (Arc::new(fake), Control { entered, release })
}

impl Fake {
    fn runs(&self) -> Vec<Vec<String>> {
        self.runs.lock().unwrap().clone()
    }
}

impl Backend for Fake {
    type Input = Input;
    type Output = String;

    fn cost(&self, input: &Input) -> JobCost {
        JobCost { kind: JobKind::Score, tokens: input.tokens, candidates: 1 }
    }

    fn run(&self, batch: &[Input]) -> Result<Vec<String>, String> {
        let labels: Vec<String> = batch.iter().map(|i| i.label.clone()).collect();
        self.runs.lock().unwrap().push(labels.clone());
        if labels.iter().any(|l| l == "gate") {
            self.entered.lock().unwrap().send(()).unwrap();
            self.release.lock().unwrap().recv().unwrap();
        }
        if labels.iter().any(|l| l == "panic") {
            panic!("the model panicked");
        }
        if labels.iter().any(|l| l == "poison") {
            return Err("a poisonous input".into());
        }
        Ok(labels.into_iter().map(|l| format!("{}:{l}", self.name)).collect())
    }
}

fn config(max_batch_size: usize, max_batch_tokens: usize, delay_ms: u64, max_queue: usize) -> EngineConfig {
    EngineConfig { max_batch_size, max_batch_tokens, max_batch_delay: Duration::from_millis(delay_ms), max_queue }
}

type Answer = tokio::task::JoinHandle<Result<String, EngineError>>;

fn submit(engine: &Engine<Fake>, model: &Arc<Fake>, input: Input, deadline: Option<Instant>) -> Answer {
    let admission = engine.admit().expect("admitted");
    let answer = admission.submit(model.clone(), input, deadline);
    tokio::spawn(async move { answer.await.map(|done| done.output) })
}

/// Holds the backend thread inside a "gate" batch; returns its answer.
async fn hold(engine: &Engine<Fake>, model: &Arc<Fake>, control: &Control) -> Answer {
    let gate = submit(engine, model, input("gate"), None);
    let deadline = Instant::now() + Duration::from_secs(10);
    while control.entered.try_recv().is_err() {
        assert!(Instant::now() < deadline, "the backend never reached the gate");
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    gate
}

/// Waits until `n` jobs wait in the queue (they are submitted from other tasks).
async fn queued(engine: &Engine<Fake>, n: usize) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while engine.queue_depth() < n {
        assert!(Instant::now() < deadline, "only {} of {n} jobs queued", engine.queue_depth());
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
}

#[tokio::test]
async fn requests_waiting_together_run_as_one_batch_in_order() {
    let engine = Engine::start(config(8, 1000, 0, 16));
    let (model, control) = fake("m");
    let gate = hold(&engine, &model, &control).await;
    let answers: Vec<Answer> = ["a", "b", "c"].iter().map(|l| submit(&engine, &model, input(l), None)).collect();
    queued(&engine, 3).await;
    control.release.send(()).unwrap();
    assert_eq!(gate.await.unwrap().unwrap(), "m:gate");
    for (answer, label) in answers.into_iter().zip(["a", "b", "c"]) {
        assert_eq!(answer.await.unwrap().unwrap(), format!("m:{label}"));
    }
    assert_eq!(model.runs(), [vec!["gate"], vec!["a", "b", "c"]]);
}

#[tokio::test]
async fn the_batch_size_limit_splits_a_backlog() {
    let engine = Engine::start(config(2, 1000, 0, 16));
    let (model, control) = fake("m");
    let gate = hold(&engine, &model, &control).await;
    let answers: Vec<Answer> = ["a", "b", "c"].iter().map(|l| submit(&engine, &model, input(l), None)).collect();
    queued(&engine, 3).await;
    control.release.send(()).unwrap();
    gate.await.unwrap().unwrap();
    for answer in answers {
        answer.await.unwrap().unwrap();
    }
    assert_eq!(model.runs(), [vec!["gate"], vec!["a", "b"], vec!["c"]]);
}

#[tokio::test]
async fn a_job_over_the_token_budget_is_held_and_leads_the_next_batch() {
    let engine = Engine::start(config(8, 100, 0, 16));
    let (model, control) = fake("m");
    let gate = hold(&engine, &model, &control).await;
    let sizes = [("a", 40), ("b", 40), ("big", 90), ("c", 5)];
    let answers: Vec<Answer> = sizes
        .iter()
        .map(|(l, tokens)| submit(&engine, &model, Input { label: l.to_string(), tokens: *tokens }, None))
        .collect();
    queued(&engine, 4).await;
    control.release.send(()).unwrap();
    gate.await.unwrap().unwrap();
    for answer in answers {
        answer.await.unwrap().unwrap();
    }
    // a + b = 80 fit; "big" would make 170, so it waits and opens the next batch, which "c" joins (95).
    assert_eq!(model.runs(), [vec!["gate"], vec!["a", "b"], vec!["big", "c"]]);
}

#[tokio::test]
async fn an_expired_job_is_answered_deadline_exceeded_and_never_computed() {
    let engine = Engine::start(config(8, 1000, 0, 16));
    let (model, control) = fake("m");
    let gate = hold(&engine, &model, &control).await;
    let soon = Instant::now() + Duration::from_millis(20);
    let late = submit(&engine, &model, input("late"), Some(soon));
    let fine = submit(&engine, &model, input("fine"), Some(Instant::now() + Duration::from_secs(60)));
    queued(&engine, 2).await;
    tokio::time::sleep(Duration::from_millis(40)).await;
    control.release.send(()).unwrap();
    gate.await.unwrap().unwrap();
    assert_eq!(late.await.unwrap(), Err(EngineError::DeadlineExceeded));
    assert_eq!(fine.await.unwrap().unwrap(), "m:fine");
    assert_eq!(model.runs(), [vec!["gate"], vec!["fine"]]);
}

#[tokio::test]
async fn a_job_whose_caller_went_away_is_dropped_before_compute() {
    let engine = Engine::start(config(8, 1000, 0, 16));
    let (model, control) = fake("m");
    let gate = hold(&engine, &model, &control).await;
    let gone = submit(&engine, &model, input("gone"), None);
    let kept = submit(&engine, &model, input("kept"), None);
    queued(&engine, 2).await;
    gone.abort();
    assert!(gone.await.unwrap_err().is_cancelled());
    control.release.send(()).unwrap();
    gate.await.unwrap().unwrap();
    assert_eq!(kept.await.unwrap().unwrap(), "m:kept");
    assert_eq!(model.runs(), [vec!["gate"], vec!["kept"]]);
}

#[tokio::test]
async fn a_poisonous_job_fails_alone_and_its_batch_mates_are_answered() {
    for poison in ["poison", "panic"] {
        let engine = Engine::start(config(8, 1000, 0, 16));
        let (model, control) = fake("m");
        let gate = hold(&engine, &model, &control).await;
        let answers: Vec<Answer> = ["a", poison, "b"].iter().map(|l| submit(&engine, &model, input(l), None)).collect();
        queued(&engine, 3).await;
        control.release.send(()).unwrap();
        gate.await.unwrap().unwrap();
        let results: Vec<Result<String, EngineError>> =
            join_all(answers).await.into_iter().map(|r| r.unwrap()).collect();
        assert_eq!(results[0], Ok("m:a".to_string()), "{poison}");
        assert!(matches!(&results[1], Err(EngineError::Internal(_))), "{poison}: {:?}", results[1]);
        assert_eq!(results[2], Ok("m:b".to_string()), "{poison}");
        assert_eq!(model.runs(), [vec!["gate"], vec!["a", poison, "b"], vec!["a"], vec![poison], vec!["b"]]);
    }
}

async fn join_all(answers: Vec<Answer>) -> Vec<Result<Result<String, EngineError>, tokio::task::JoinError>> {
    let mut out = Vec::new();
    for a in answers {
        out.push(a.await);
    }
    out
}

#[tokio::test]
async fn jobs_for_different_models_never_share_a_forward_pass() {
    let engine = Engine::start(config(8, 1000, 0, 16));
    let (old, control) = fake("old");
    let (new, _) = fake("new");
    let gate = hold(&engine, &old, &control).await;
    let answers = vec![
        submit(&engine, &old, input("a"), None),
        submit(&engine, &new, input("b"), None),
        submit(&engine, &old, input("c"), None),
    ];
    queued(&engine, 3).await;
    control.release.send(()).unwrap();
    gate.await.unwrap().unwrap();
    let results: Vec<String> = join_all(answers).await.into_iter().map(|r| r.unwrap().unwrap()).collect();
    assert_eq!(results, ["old:a", "new:b", "old:c"]);
    assert_eq!(old.runs(), [vec!["gate"], vec!["a", "c"]]);
    assert_eq!(new.runs(), [vec!["b"]]);
}

#[tokio::test]
async fn admission_is_refused_at_once_beyond_max_queue_and_given_back_on_drop() {
    let engine: Engine<Fake> = Engine::start(config(8, 1000, 0, 2));
    let first = engine.admit().unwrap();
    let _second = engine.admit().unwrap();
    let started = Instant::now();
    assert_eq!(engine.admit().err(), Some(EngineError::QueueFull(2)));
    assert!(started.elapsed() < Duration::from_millis(50));
    assert_eq!(engine.queue_depth(), 2);
    drop(first); // e.g. its request failed validation
    assert_eq!(engine.queue_depth(), 1);
    assert!(engine.admit().is_ok());
}

#[tokio::test]
async fn a_job_gives_back_its_place_once_the_batcher_takes_it() {
    let engine = Engine::start(config(8, 1000, 0, 1));
    let (model, control) = fake("m");
    let gate = hold(&engine, &model, &control).await;
    // The gate job is running, not waiting: the one place is free again.
    assert_eq!(engine.queue_depth(), 0);
    let waiting = submit(&engine, &model, input("a"), None);
    queued(&engine, 1).await;
    assert_eq!(engine.admit().err(), Some(EngineError::QueueFull(1)));
    control.release.send(()).unwrap();
    gate.await.unwrap().unwrap();
    waiting.await.unwrap().unwrap();
    assert_eq!(engine.queue_depth(), 0);
}

#[tokio::test]
async fn the_backend_state_tells_how_long_the_current_batch_has_run() {
    let engine = Engine::start(config(8, 1000, 0, 16));
    let (model, control) = fake("m");
    assert_eq!(engine.monitor().state(), BackendState { alive: true, busy_for: None });
    let gate = hold(&engine, &model, &control).await;
    let state = engine.monitor().state();
    assert!(state.alive && state.busy_for.is_some(), "{state:?}");
    control.release.send(()).unwrap();
    gate.await.unwrap().unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while engine.monitor().state().busy_for.is_some() {
        assert!(Instant::now() < deadline, "the backend never became idle");
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    assert!(engine.monitor().state().alive);
}
