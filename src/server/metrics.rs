//! Prometheus metrics for fleet dashboards. Names follow Prometheus conventions: `seeq_` prefix, units in
//! names, `_total` on counters.
//!
//! - `seeq_requests_total{rpc, outcome, reason, code}`, `seeq_request_duration_seconds{rpc}` and
//!   `seeq_requests_in_flight{rpc}` (here), `seeq_preprocess_duration_seconds` (critic service);
//! - `seeq_queue_duration_seconds{kind}`, `seeq_inference_duration_seconds`,
//!   `seeq_pass_duration_seconds{pass}` (prefix, decode, suffix: one sample per batch), `seeq_batch_size_requests`,
//!   `seeq_batch_size_candidates`, `seeq_queue_depth`, `seeq_candidates_scored_total`,
//!   `seeq_subtask_tokens_decoded_total`, `seeq_jobs_dropped_total{reason}`, `seeq_batch_fallbacks_total`
//!   (engine);
//! - `seeq_model_info{version, demo}` = 1 for the model being served;
//!   `seeq_build_info{version, features[, git_sha]}` = 1; `seeq_model_load_duration_seconds` and
//!   `seeq_model_warmup_duration_seconds` (histograms: the start-up load, and every checkpoint pushed or
//!   activated from the store);
//! - `seeq_checkpoint_pushes_total{outcome, reason}`, `seeq_checkpoint_push_duration_seconds{outcome}`,
//!   `seeq_checkpoint_activations_total{outcome, via}` (via push or activate),
//!   `seeq_checkpoint_activation_duration_seconds{outcome}` (ActivateCheckpoint calls);
//! - `seeq_backend_alive`, `seeq_backend_stalled` (the watchdog: 1 or 0);
//! - process metrics, Prometheus' standard names (Linux, from /proc/self, refreshed every few seconds):
//!   `process_resident_memory_bytes`, `process_virtual_memory_bytes`, `process_cpu_seconds_total` (a gauge, for
//!   sub-second precision), `process_open_fds`, `process_max_fds`, `process_start_time_seconds`.
//!
//! Every critic call also gives one log event (target `seeq::request`, at `request_log_level`) from
//! [`RpcTimer`] or [`count_refused`]: the one place a call's outcome is known. [`RpcTimer`] also exports the
//! call's trace (`super::trace`) when traces are on.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU8, Ordering};
use std::time::{Duration, Instant};

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder};
use tonic::{Code, Response, Status};

use super::status::{code_name, Failure};
use crate::config::RequestLogLevel;
use crate::model::{Interval, Passes};

/// Latency buckets from 1 ms to 10 s.
const SECONDS_BUCKETS: [f64; 16] =
    [0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.25, 0.5, 0.75, 1.0, 2.5, 5.0, 7.5, 10.0];
const BATCH_BUCKETS: [f64; 12] = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0, 2048.0];
/// Model loads, warm-ups and checkpoint pushes: 50 ms to 1 h.
const SLOW_BUCKETS: [f64; 14] = [0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 900.0, 3600.0];
const SLOW_HISTOGRAMS: [&str; 4] = [
    "seeq_model_load_duration_seconds",
    "seeq_model_warmup_duration_seconds",
    "seeq_checkpoint_push_duration_seconds",
    "seeq_checkpoint_activation_duration_seconds",
];

/// Serves `GET /metrics` on `addr`. Must run inside the tokio runtime; call once per process.
pub fn install_exporter(addr: SocketAddr) -> anyhow::Result<()> {
    let mut builder = PrometheusBuilder::new()
        .with_http_listener(addr)
        .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), &SECONDS_BUCKETS)?
        .set_buckets_for_metric(Matcher::Prefix("seeq_batch_size".into()), &BATCH_BUCKETS)?;
    // Full-name matchers win over prefix and suffix ones.
    for name in SLOW_HISTOGRAMS {
        builder = builder.set_buckets_for_metric(Matcher::Full(name.into()), &SLOW_BUCKETS)?;
    }
    builder.install()?;
    set_build_info();
    register_zeroes();
    tokio::spawn(async {
        let mut tick = tokio::time::interval(Duration::from_secs(5));
        loop {
            tick.tick().await;
            record_process_metrics();
        }
    });
    Ok(())
}

/// Exports the counters dashboards plot as rates at 0 from the start (a counter absent until its first event
/// shows as "no data", and its first increase is lost to `rate()`), and the histograms of checkpoint pushes
/// and activations with no samples yet.
pub fn register_zeroes() {
    for reason in ["deadline_exceeded", "cancelled"] {
        metrics::counter!("seeq_jobs_dropped_total", "reason" => reason).increment(0);
    }
    metrics::counter!("seeq_checkpoint_pushes_total", "outcome" => "ok", "reason" => "").increment(0);
    for via in ["push", "activate"] {
        metrics::counter!("seeq_checkpoint_activations_total", "outcome" => "ok", "via" => via).increment(0);
    }
    metrics::counter!("seeq_batch_fallbacks_total").increment(0);
    metrics::counter!("seeq_candidates_scored_total").increment(0);
    metrics::counter!("seeq_subtask_tokens_decoded_total").increment(0);
    metrics::gauge!("seeq_queue_depth").increment(0.0);
}

/// `seeq_build_info{version, features[, git_sha]}` = 1: the crate version, the cargo features compiled in
/// (`cuda`, `failpoints`, comma-separated, or `none`), and the commit when the build's environment set
/// SEEQ_GIT_SHA.
pub fn set_build_info() {
    let version = env!("CARGO_PKG_VERSION");
    let features: Vec<&str> = [("cuda", cfg!(feature = "cuda")), ("failpoints", cfg!(feature = "failpoints"))]
        .into_iter()
        .filter_map(|(name, on)| on.then_some(name))
        .collect();
    let features = if features.is_empty() { "none".to_string() } else { features.join(",") };
    match option_env!("SEEQ_GIT_SHA").filter(|s| !s.is_empty()) {
        Some(sha) => {
            metrics::gauge!("seeq_build_info", "version" => version, "features" => features, "git_sha" => sha).set(1.0)
        }
        None => metrics::gauge!("seeq_build_info", "version" => version, "features" => features).set(1.0),
    }
}

/// Process metrics from /proc/self (Linux; nothing elsewhere).
pub fn record_process_metrics() {
    #[cfg(target_os = "linux")]
    {
        let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
        let kib = |key: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(key)?.strip_prefix(':'))
                .and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok())
        };
        if let Some(rss) = kib("VmRSS") {
            metrics::gauge!("process_resident_memory_bytes").set(rss * 1024.0);
        }
        if let Some(vm) = kib("VmSize") {
            metrics::gauge!("process_virtual_memory_bytes").set(vm * 1024.0);
        }
        // utime, stime and starttime are the 14th, 15th and 22nd fields, in clock ticks (USER_HZ, 100 on Linux).
        const TICKS: f64 = 100.0;
        let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
        if let Some((_, after_name)) = stat.rsplit_once(')') {
            let fields: Vec<f64> = after_name.split_whitespace().map(|f| f.parse().unwrap_or(0.0)).collect();
            if fields.len() > 19 {
                metrics::gauge!("process_cpu_seconds_total").set((fields[11] + fields[12]) / TICKS);
                let boot = std::fs::read_to_string("/proc/stat")
                    .ok()
                    .and_then(|s| s.lines().find_map(|l| l.strip_prefix("btime ")?.trim().parse::<f64>().ok()));
                if let Some(boot) = boot {
                    metrics::gauge!("process_start_time_seconds").set(boot + fields[19] / TICKS);
                }
            }
        }
        if let Ok(fds) = std::fs::read_dir("/proc/self/fd") {
            metrics::gauge!("process_open_fds").set(fds.count() as f64);
        }
        let limits = std::fs::read_to_string("/proc/self/limits").unwrap_or_default();
        let max_fds = limits
            .lines()
            .find_map(|l| l.strip_prefix("Max open files"))
            .and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok());
        if let Some(max) = max_fds {
            metrics::gauge!("process_max_fds").set(max);
        }
    }
}

/// Records one model load (weights mapped and converted, before its warm-up) that took since `started`.
pub fn record_model_load(started: Instant) {
    metrics::histogram!("seeq_model_load_duration_seconds").record(started.elapsed().as_secs_f64());
}

/// Counts and times one checkpoint push that ended with `result`.
pub fn record_push<T>(started: Instant, result: &Result<T, Failure>) {
    let (outcome, reason) = match result {
        Ok(_) => ("ok", ""),
        Err(f) => ("error", f.reason),
    };
    metrics::counter!("seeq_checkpoint_pushes_total", "outcome" => outcome, "reason" => reason).increment(1);
    metrics::histogram!("seeq_checkpoint_push_duration_seconds", "outcome" => outcome)
        .record(started.elapsed().as_secs_f64());
}

/// Counts one checkpoint activation (`via` push or activate) that ended `ok`; times ActivateCheckpoint calls.
pub fn record_activation(via: &'static str, ok: bool, started: Option<Instant>) {
    let outcome = if ok { "ok" } else { "error" };
    metrics::counter!("seeq_checkpoint_activations_total", "outcome" => outcome, "via" => via).increment(1);
    if let Some(started) = started {
        metrics::histogram!("seeq_checkpoint_activation_duration_seconds", "outcome" => outcome)
            .record(started.elapsed().as_secs_f64());
    }
}

/// The watchdog's view of the backend thread.
pub fn set_backend_health(alive: bool, stalled: bool) {
    metrics::gauge!("seeq_backend_alive").set(if alive { 1.0 } else { 0.0 });
    metrics::gauge!("seeq_backend_stalled").set(if stalled { 1.0 } else { 0.0 });
}

static REQUEST_LOG_LEVEL: AtomicU8 = AtomicU8::new(RequestLogLevel::Debug as u8);

/// Sets the level of the per-request log event (process-wide; `serve` sets it from its config).
pub fn set_request_log_level(level: RequestLogLevel) {
    REQUEST_LOG_LEVEL.store(level as u8, Ordering::Relaxed);
}

fn request_log_level() -> RequestLogLevel {
    // The variants in declaration order, so a discriminant indexes its variant.
    let levels = <RequestLogLevel as clap::ValueEnum>::value_variants();
    levels.get(REQUEST_LOG_LEVEL.load(Ordering::Relaxed) as usize).copied().unwrap_or(RequestLogLevel::Debug)
}

/// What the handler learnt about a call, for its log event. Unset fields are left out of the event.
#[derive(Debug, Default, Clone)]
pub struct RequestLog {
    /// Observation.robot_id (cut to 128 characters).
    pub robot_id: Option<String>,
    pub candidates: Option<u64>,
    /// Whether the subtask is (to be) decoded.
    pub decode: Option<bool>,
    /// Preprocessing (waiting for a preprocessing slot included); logged as preprocess_ms.
    pub preprocess: Option<Interval>,
    /// From queueing the job to its answer (queued + batched compute); logged as engine_ms.
    pub engine: Option<Interval>,
    /// Of that, the wait for its batch (queue_ms) and the batch's compute (compute_ms).
    pub queue: Option<Duration>,
    pub compute: Option<Duration>,
    /// When the passes of the batch that answered it ran (for its trace).
    pub passes: Option<Passes>,
    pub model_version: Option<String>,
    /// The caller's trace context, when traces are on and the call carried one.
    pub parent: Option<opentelemetry::Context>,
}

impl RequestLog {
    pub fn set_robot_id(&mut self, id: &str) {
        self.robot_id = Some(id.chars().take(128).collect());
    }
}

fn millis(d: Duration) -> f64 {
    (d.as_secs_f64() * 1e6).round() / 1e3
}

/// Emits one request event at the configured level.
macro_rules! request_event {
    ($($fields:tt)*) => {
        match request_log_level() {
            RequestLogLevel::Off => {}
            RequestLogLevel::Error => tracing::event!(target: "seeq::request", tracing::Level::ERROR, $($fields)*),
            RequestLogLevel::Warn => tracing::event!(target: "seeq::request", tracing::Level::WARN, $($fields)*),
            RequestLogLevel::Info => tracing::event!(target: "seeq::request", tracing::Level::INFO, $($fields)*),
            RequestLogLevel::Debug => tracing::event!(target: "seeq::request", tracing::Level::DEBUG, $($fields)*),
            RequestLogLevel::Trace => tracing::event!(target: "seeq::request", tracing::Level::TRACE, $($fields)*),
        }
    };
}

fn log_request(rpc: &str, log: &RequestLog, total: Option<Duration>, code: Code, reason: &str) {
    request_event!(
        rpc,
        robot_id = log.robot_id.as_deref(),
        candidates = log.candidates,
        decode = log.decode,
        preprocess_ms = log.preprocess.map(|i| millis(i.duration())),
        engine_ms = log.engine.map(|i| millis(i.duration())),
        queue_ms = log.queue.map(millis),
        compute_ms = log.compute.map(millis),
        total_ms = total.map(millis),
        status = code_name(code),
        reason,
        model_version = log.model_version.as_deref(),
        "request"
    );
}

/// Marks `version` as the model being served (and `previous`, if any, as no longer served).
pub fn set_model_info(version: &str, demo: bool, previous: Option<(&str, bool)>) {
    if let Some((v, d)) = previous {
        metrics::gauge!("seeq_model_info", "version" => v.to_string(), "demo" => d.to_string()).set(0.0);
    }
    metrics::gauge!("seeq_model_info", "version" => version.to_string(), "demo" => demo.to_string()).set(1.0);
}

fn count(rpc: String, outcome: &'static str, reason: &'static str, code: Code) {
    metrics::counter!("seeq_requests_total", "rpc" => rpc, "outcome" => outcome, "reason" => reason,
        "code" => code_name(code))
    .increment(1);
}

/// Counts a call answered before its handler ran (refused at admission, expired on arrival, cut by the request
/// timeout, unreadable).
pub fn count_refused(rpc: &str, failure: &Failure) {
    count(rpc.to_string(), "error", failure.reason, failure.status.code());
    log_request(rpc, &RequestLog::default(), None, failure.status.code(), failure.reason);
}

/// Times one RPC and counts its outcome. Dropped unfinished (the client went away, or its deadline cut
/// the call short), it counts the call as cancelled.
/// It also gives the call's one log event, with what the handler wrote into [`RpcTimer::log`].
pub struct RpcTimer {
    service: &'static str,
    rpc: &'static str,
    started: Instant,
    done: bool,
    log: RequestLog,
}

impl RpcTimer {
    /// Starts timing a call of `service`'s `rpc`; `metadata` may carry the caller's trace context.
    pub fn start(service: &'static str, rpc: &'static str, metadata: &tonic::metadata::MetadataMap) -> Self {
        metrics::gauge!("seeq_requests_in_flight", "rpc" => rpc).increment(1.0);
        let log = RequestLog { parent: super::trace::parent_of(metadata), ..Default::default() };
        Self { service, rpc, started: Instant::now(), done: false, log }
    }

    /// The call's details for its log event, filled in by the handler as it learns them.
    pub fn log(&mut self) -> &mut RequestLog {
        &mut self.log
    }

    fn record(&mut self, outcome: &'static str, reason: &'static str, code: Code) {
        self.done = true;
        metrics::gauge!("seeq_requests_in_flight", "rpc" => self.rpc).decrement(1.0);
        count(self.rpc.to_string(), outcome, reason, code);
        let elapsed = self.started.elapsed();
        metrics::histogram!("seeq_request_duration_seconds", "rpc" => self.rpc).record(elapsed.as_secs_f64());
        log_request(self.rpc, &self.log, Some(elapsed), code, reason);
        super::trace::export_call(self.service, self.rpc, &self.log, self.started, code, reason);
    }

    pub fn finish<T>(mut self, result: Result<T, Failure>) -> Result<Response<T>, Status> {
        match result {
            Ok(v) => {
                self.record("ok", "", Code::Ok);
                Ok(Response::new(v))
            }
            Err(f) => {
                self.record("error", f.reason, f.status.code());
                Err(f.status)
            }
        }
    }
}

impl Drop for RpcTimer {
    fn drop(&mut self) {
        if !self.done {
            self.record("cancelled", "cancelled", Code::Cancelled);
        }
    }
}
