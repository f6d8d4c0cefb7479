//! OpenTelemetry traces: a real `seeq serve --otlp-endpoint` exports to an OTLP/gRPC receiver in the test (the
//! collector's own protocol, from `opentelemetry-proto`), and its spans are checked: one per call, children
//! for preprocessing, the queue and the batch's passes, the caller's traceparent honoured; a collector that is
//! down costs no request and no shutdown.

mod common;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::server::{free_port, TestServer};
use common::{fixture_checkpoint, score_request, until, Fixture};
use opentelemetry_proto::tonic::collector::trace::v1::trace_service_server::{TraceService, TraceServiceServer};
use opentelemetry_proto::tonic::collector::trace::v1::{ExportTraceServiceRequest, ExportTraceServiceResponse};
use opentelemetry_proto::tonic::common::v1::any_value::Value as AnyValue;
use opentelemetry_proto::tonic::trace::v1::{span::SpanKind, status::StatusCode, Span};

/// One received span, with its resource's service name.
#[derive(Debug, Clone)]
struct Received {
    service: String,
    span: Span,
}

impl Received {
    fn attr(&self, key: &str) -> Option<AnyValue> {
        self.span.attributes.iter().find(|kv| kv.key == key)?.value.clone()?.value
    }

    fn string(&self, key: &str) -> Option<String> {
        match self.attr(key)? {
            AnyValue::StringValue(s) => Some(s),
            _ => None,
        }
    }

    fn int(&self, key: &str) -> Option<i64> {
        match self.attr(key)? {
            AnyValue::IntValue(i) => Some(i),
            _ => None,
        }
    }
}

/// The OTLP trace receiver: keeps every span exported to it.
#[derive(Clone, Default)]
struct Receiver(Arc<Mutex<Vec<Received>>>);

#[tonic::async_trait]
impl TraceService for Receiver {
    async fn export(
        &self,
        request: tonic::Request<ExportTraceServiceRequest>,
    ) -> Result<tonic::Response<ExportTraceServiceResponse>, tonic::Status> {
        let mut spans = self.0.lock().unwrap();
        for resource_spans in request.into_inner().resource_spans {
            let service = resource_spans
                .resource
                .iter()
                .flat_map(|r| &r.attributes)
                .find(|kv| kv.key == "service.name")
                .and_then(|kv| match kv.value.clone()?.value? {
                    AnyValue::StringValue(s) => Some(s),
                    _ => None,
                })
                .unwrap_or_default();
            for scope in resource_spans.scope_spans {
                spans.extend(scope.spans.into_iter().map(|span| Received { service: service.clone(), span }));
            }
        }
        Ok(tonic::Response::new(ExportTraceServiceResponse { partial_success: None }))
    }
}

impl Receiver {
    /// Listens on a free loopback port; returns its endpoint.
    async fn start(&self) -> String {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let service = TraceServiceServer::new(self.clone());
        tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(service)
                .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
        );
        format!("http://{addr}")
    }

    fn spans(&self) -> Vec<Received> {
        self.0.lock().unwrap().clone()
    }
}

/// The call span of `robot` and its children by name.
fn call_of(spans: &[Received], robot: &str) -> Option<(Received, HashMap<String, Received>)> {
    let call = spans.iter().find(|s| s.string("seeq.robot_id").as_deref() == Some(robot))?.clone();
    let children = spans
        .iter()
        .filter(|s| s.span.parent_span_id == call.span.span_id && s.span.trace_id == call.span.trace_id)
        .map(|s| (s.span.name.clone(), s.clone()))
        .collect();
    Some((call, children))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

const TRACE_ID: &str = "4bf92f3577b34da6a3ce929d0e0e4736";
const CALLER_SPAN: &str = "00f067aa0ba902b7";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_call_is_a_span_with_its_queue_and_the_batch_passes_under_the_callers_trace() {
    let receiver = Receiver::default();
    let endpoint = receiver.start().await;
    // Two requests fill a batch of two (the first waits up to 5 s for the second), so the passes are shared.
    let server = TestServer::start(
        &fixture_checkpoint(),
        &["--otlp-endpoint", &endpoint, "--max-batch-size", "2", "--max-batch-delay-ms", "5000"],
        &[("OTEL_BSP_SCHEDULE_DELAY", "100")],
    )
    .await;
    let fx = Fixture::load();
    let mut decoding = score_request(&fx, "a_all_cams_given", "robot-traced");
    decoding.subtask = None;
    let mut given = score_request(&fx, "a_all_cams_given", "robot-untraced");
    given.subtask = Some("pick up the cube".into());
    let mut traced = tonic::Request::new(decoding);
    traced.metadata_mut().insert("traceparent", format!("00-{TRACE_ID}-{CALLER_SPAN}-01").parse().unwrap());
    let (mut a, mut b) = (server.client().await, server.client().await);
    let (ra, rb) = tokio::join!(a.score_candidates(traced), b.score_candidates(given));
    let (ra, rb) = (ra.unwrap().into_inner(), rb.unwrap().into_inner());
    assert!(ra.subtask_decoded && !rb.subtask_decoded);
    let mut bad = score_request(&fx, "a_all_cams_given", "robot-bad");
    bad.candidates = None;
    assert_eq!(a.score_candidates(bad).await.unwrap_err().code(), tonic::Code::InvalidArgument);

    until("the three calls' spans reach the collector", Duration::from_secs(20), || {
        let spans = receiver.spans();
        let full = |robot| call_of(&spans, robot).is_some_and(|(_, children)| children.len() == 5);
        full("robot-traced") && full("robot-untraced") && call_of(&spans, "robot-bad").is_some()
    })
    .await;
    let spans = receiver.spans();

    let (call, children) = call_of(&spans, "robot-traced").unwrap();
    assert_eq!(call.service, "seeq-serve");
    assert_eq!(call.span.name, "seeq.v1.CriticService/ScoreCandidates");
    assert_eq!(call.span.kind, SpanKind::Server as i32);
    assert_eq!(hex(&call.span.trace_id), TRACE_ID, "the caller's trace continues");
    assert_eq!(hex(&call.span.parent_span_id), CALLER_SPAN, "the call is a child of the caller's span");
    assert_eq!(call.string("rpc.system").as_deref(), Some("grpc"));
    assert_eq!(call.int("rpc.grpc.status_code"), Some(0));
    assert_eq!(
        call.int("seeq.candidates"),
        Some(score_request(&fx, "a_all_cams_given", "x").candidates.unwrap().count as i64)
    );
    assert_eq!(call.attr("seeq.decode"), Some(AnyValue::BoolValue(true)));
    assert_eq!(call.string("seeq.model_version"), Some(ra.model_version.clone()));
    // The stages follow one another inside the call.
    let order = ["preprocess", "queue", "prefix", "decode", "suffix"];
    let mut names: Vec<&String> = children.keys().collect();
    names.sort_by_key(|n| order.iter().position(|o| o == n));
    assert_eq!(names, order.iter().collect::<Vec<_>>());
    let mut previous_end = call.span.start_time_unix_nano;
    for name in order {
        let span = &children[name].span;
        assert!(span.start_time_unix_nano + 1_000 >= previous_end, "{name} starts before the stage before it ends");
        assert!(span.end_time_unix_nano >= span.start_time_unix_nano, "{name} ends before it starts");
        assert!(span.end_time_unix_nano <= call.span.end_time_unix_nano + 1_000, "{name} ends after the call");
        previous_end = span.end_time_unix_nano;
    }
    for pass in ["prefix", "decode", "suffix"] {
        assert_eq!(children[pass].int("seeq.batch_size"), Some(2), "{pass}: the two requests ran as one batch");
    }

    // The other request of the batch: a trace of its own, the same passes.
    let (other, other_children) = call_of(&spans, "robot-untraced").unwrap();
    assert_ne!(hex(&other.span.trace_id), TRACE_ID);
    assert!(other.span.parent_span_id.is_empty(), "no traceparent: a root span");
    assert_eq!(other.attr("seeq.decode"), Some(AnyValue::BoolValue(false)));
    for pass in ["prefix", "decode", "suffix"] {
        let (mine, theirs) = (&children[pass].span, &other_children[pass].span);
        let apart = mine.start_time_unix_nano.abs_diff(theirs.start_time_unix_nano);
        assert!(apart < 2_000_000, "{pass}: one pass, shown in both traces ({apart} ns apart)");
    }

    // A refused call: an error span that names the code, and no stage it never reached.
    let (bad, bad_children) = call_of(&spans, "robot-bad").unwrap();
    assert_eq!(bad.int("rpc.grpc.status_code"), Some(tonic::Code::InvalidArgument as i64));
    let status = bad.span.status.clone().unwrap();
    assert_eq!(status.code, StatusCode::Error as i32);
    assert!(status.message.contains("INVALID_ARGUMENT"), "{status:?}");
    assert!(bad_children.is_empty(), "refused in preprocessing, it has no stages: {:?}", bad_children.keys());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_collector_that_is_down_costs_no_request_and_no_shutdown() {
    let endpoint = format!("http://127.0.0.1:{}", free_port());
    let mut server = TestServer::start(
        &fixture_checkpoint(),
        &["--otlp-endpoint", &endpoint],
        &[("OTEL_BSP_SCHEDULE_DELAY", "100")],
    )
    .await;
    let fx = Fixture::load();
    let mut client = server.client().await;
    for i in 0..3 {
        client.score_candidates(score_request(&fx, "a_all_cams_given", &format!("robot-{i}"))).await.unwrap();
    }
    let asked = Instant::now();
    server.terminate();
    let status = tokio::task::spawn_blocking(move || {
        let status = server.child.wait();
        (status, server)
    })
    .await
    .unwrap()
    .0
    .unwrap();
    assert!(status.success(), "{status:?}");
    assert!(asked.elapsed() < Duration::from_secs(20), "shutdown took {:?}", asked.elapsed());
}
