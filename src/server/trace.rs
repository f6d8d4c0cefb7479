//! OpenTelemetry traces over OTLP/gRPC, on when `otlp_endpoint` is set: one span per call
//! (`seeq.v1.CriticService/<rpc>`, `seeq.v1.CheckpointService/<rpc>`; kind server). A critic call's span has a
//! child for each stage it went through: `preprocess`, `queue`, and the `prefix`, `decode` and `suffix` passes
//! of the batch it ran in.
//!
//! The spans are built when the call ends, from the times its handler and the engine recorded, so nothing on the
//! request path waits for the exporter (a batch exporter on its own thread; a collector that is down costs
//! dropped spans, never a request). A batch's passes are shared by every request in it: each request's trace
//! shows them, with `seeq.batch_size`. A caller's W3C `traceparent` header makes the call span its child.

use std::sync::OnceLock;
use std::time::{Instant, SystemTime};

use opentelemetry::propagation::{Extractor, TextMapPropagator};
use opentelemetry::trace::{Span, SpanKind, Status, TraceContextExt, Tracer, TracerProvider};
use opentelemetry::{Context, KeyValue};
use opentelemetry_otlp::WithExportConfig;
use opentelemetry_sdk::propagation::TraceContextPropagator;
use opentelemetry_sdk::trace::{SdkTracer, SdkTracerProvider};
use opentelemetry_sdk::Resource;
use tonic::metadata::MetadataMap;
use tonic::Code;

use super::metrics::RequestLog;
use super::status::code_name;
use crate::model::Interval;

static TRACER: OnceLock<SdkTracer> = OnceLock::new();

/// The exporter of a process that traces; [`Traces::shutdown`] sends what is still buffered.
pub struct Traces(SdkTracerProvider);

/// Starts exporting spans to the OTLP/gRPC collector at `endpoint` (`http://host:4317`, or `https://` for TLS).
/// Must run inside the tokio runtime, once per process. The exporter's batching follows the standard
/// `OTEL_BSP_*` variables; the service name is `seeq-serve` unless `OTEL_SERVICE_NAME` says otherwise, and
/// `OTEL_RESOURCE_ATTRIBUTES` adds to the resource (a pod's name, for example).
pub fn install(endpoint: &str) -> anyhow::Result<Traces> {
    let exporter = opentelemetry_otlp::SpanExporter::builder()
        .with_tonic()
        .with_endpoint(endpoint)
        .with_timeout(std::time::Duration::from_secs(10))
        .build()
        .map_err(|e| anyhow::anyhow!("otlp_endpoint {endpoint:?}: {e}"))?;
    let mut resource = Resource::builder()
        .with_attribute(KeyValue::new("service.version", env!("CARGO_PKG_VERSION")))
        .with_attribute(KeyValue::new("host.name", host_name()));
    if std::env::var_os("OTEL_SERVICE_NAME").is_none() {
        resource = resource.with_service_name("seeq-serve");
    }
    let provider = SdkTracerProvider::builder().with_batch_exporter(exporter).with_resource(resource.build()).build();
    TRACER
        .set(provider.tracer("seeq-serve"))
        .map_err(|_| anyhow::anyhow!("OpenTelemetry traces are installed once per process"))?;
    tracing::info!(endpoint, "OpenTelemetry traces over OTLP/gRPC");
    Ok(Traces(provider))
}

impl Traces {
    /// Sends the spans still buffered and stops the exporter (blocks; the tokio runtime must still be running).
    pub fn shutdown(self) {
        if let Err(e) = self.0.shutdown() {
            tracing::warn!(error = %e, "flushing OpenTelemetry traces at shutdown");
        }
    }
}

fn host_name() -> String {
    std::env::var("HOSTNAME")
        .ok()
        .or_else(|| std::fs::read_to_string("/proc/sys/kernel/hostname").ok())
        .map(|h| h.trim().to_string())
        .unwrap_or_default()
}

struct Metadata<'a>(&'a MetadataMap);

impl Extractor for Metadata<'_> {
    fn get(&self, key: &str) -> Option<&str> {
        self.0.get(key).and_then(|v| v.to_str().ok())
    }

    fn keys(&self) -> Vec<&str> {
        self.0
            .keys()
            .filter_map(|k| match k {
                tonic::metadata::KeyRef::Ascii(k) => Some(k.as_str()),
                tonic::metadata::KeyRef::Binary(_) => None,
            })
            .collect()
    }
}

/// The caller's trace context (W3C `traceparent`/`tracestate`), when traces are on and the call carries one.
pub fn parent_of(metadata: &MetadataMap) -> Option<Context> {
    TRACER.get()?;
    caller_context(metadata)
}

fn caller_context(metadata: &MetadataMap) -> Option<Context> {
    let cx = TraceContextPropagator::new().extract(&Metadata(metadata));
    cx.span().span_context().is_valid().then_some(cx)
}

/// Wall-clock time of a monotonic instant (spans carry wall-clock times).
fn wall(at: Instant, now: Instant, wall_now: SystemTime) -> SystemTime {
    wall_now - now.saturating_duration_since(at)
}

/// Exports the spans of one finished call, when traces are on.
pub fn export_call(
    service: &'static str,
    rpc: &'static str,
    log: &RequestLog,
    started: Instant,
    code: Code,
    reason: &str,
) {
    let Some(tracer) = TRACER.get() else { return };
    let (now, wall_now) = (Instant::now(), SystemTime::now());
    let at = |t: Instant| wall(t, now, wall_now);
    let mut attributes = vec![
        KeyValue::new("rpc.system", "grpc"),
        KeyValue::new("rpc.service", service),
        KeyValue::new("rpc.method", rpc),
        KeyValue::new("rpc.grpc.status_code", code as i64),
    ];
    if let Some(robot) = &log.robot_id {
        attributes.push(KeyValue::new("seeq.robot_id", robot.clone()));
    }
    if let Some(n) = log.candidates {
        attributes.push(KeyValue::new("seeq.candidates", n as i64));
    }
    if let Some(decode) = log.decode {
        attributes.push(KeyValue::new("seeq.decode", decode));
    }
    if let Some(version) = &log.model_version {
        attributes.push(KeyValue::new("seeq.model_version", version.clone()));
    }
    if !reason.is_empty() {
        attributes.push(KeyValue::new("seeq.reason", reason.to_string()));
    }
    let parent = log.parent.clone().unwrap_or_default();
    let mut call = tracer
        .span_builder(format!("{service}/{rpc}"))
        .with_kind(SpanKind::Server)
        .with_start_time(at(started))
        .with_attributes(attributes)
        .start_with_context(tracer, &parent);
    if code != Code::Ok {
        call.set_status(Status::error(format!("{}: {reason}", code_name(code))));
    }
    let cx = parent.with_span(call);

    let child = |name: &'static str, interval: Interval, attributes: Vec<KeyValue>| {
        let mut span = tracer
            .span_builder(name)
            .with_kind(SpanKind::Internal)
            .with_start_time(at(interval.start))
            .with_attributes(attributes)
            .start_with_context(tracer, &cx);
        span.end_with_timestamp(at(interval.end));
    };
    if let Some(preprocess) = log.preprocess {
        child("preprocess", preprocess, Vec::new());
    }
    if let (Some(engine), Some(queued)) = (log.engine, log.queue) {
        child("queue", Interval { start: engine.start, end: engine.start + queued }, Vec::new());
    }
    if let Some(passes) = log.passes {
        let batch = || vec![KeyValue::new("seeq.batch_size", passes.rows as i64)];
        child("prefix", passes.prefix, batch());
        if let Some(decode) = passes.decode {
            child("decode", decode, batch());
        }
        if let Some(suffix) = passes.suffix {
            child("suffix", suffix, batch());
        }
    }
    cx.span().end_with_timestamp(wall_now);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_monotonic_instant_maps_to_the_wall_clock_it_was_at() {
        let now = Instant::now();
        let wall_now = SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1_000);
        let earlier = now - std::time::Duration::from_millis(250);
        assert_eq!(wall(earlier, now, wall_now), wall_now - std::time::Duration::from_millis(250));
        // An instant after `now` (recorded by another thread a moment later) is not in the future.
        assert_eq!(wall(now + std::time::Duration::from_millis(5), now, wall_now), wall_now);
    }

    #[test]
    fn the_callers_traceparent_is_the_parent_and_a_malformed_one_is_ignored() {
        let mut metadata = MetadataMap::new();
        assert!(caller_context(&metadata).is_none());
        metadata.insert("traceparent", "00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01".parse().unwrap());
        let cx = caller_context(&metadata).expect("a valid traceparent");
        let span = cx.span();
        assert_eq!(span.span_context().trace_id().to_string(), "4bf92f3577b34da6a3ce929d0e0e4736");
        assert_eq!(span.span_context().span_id().to_string(), "00f067aa0ba902b7");
        assert!(span.span_context().is_remote());
        metadata.insert("traceparent", "00-not-a-trace-01".parse().unwrap());
        assert!(caller_context(&metadata).is_none());
    }
}
