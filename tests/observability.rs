//! Running a fleet service: JSON logs with one event per request, the metrics a dashboard needs (build, model
//! loads, checkpoint pushes and activations, the process), and health that tells the truth: readiness
//! NOT_SERVING while the backend is stuck, readiness and liveness NOT_SERVING once it has died (fail points,
//! `--features failpoints`).

mod common;

use std::time::Duration;

use common::server::TestServer;
use common::{fixture_checkpoint, score_request, until, Fixture};
use seeq::proto::v1 as pb;
use serde_json::Value;
use tonic_health::pb::health_check_response::ServingStatus;

const ADMIN: &str = "observability-admin-token";

/// The JSON objects of the `seeq::request` events in `lines` (every line must be a JSON object).
fn request_events(lines: &[String]) -> Vec<Value> {
    lines
        .iter()
        .map(|l| serde_json::from_str::<Value>(l).unwrap_or_else(|e| panic!("not a JSON line ({e}): {l}")))
        .filter(|v| v["target"] == "seeq::request")
        .collect()
}

fn events_of<'a>(events: &'a [Value], robot: &str) -> Vec<&'a Value> {
    events.iter().filter(|e| e["fields"]["robot_id"] == robot).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_logs_are_json_lines_with_one_event_per_request() {
    let fx = Fixture::load();
    let (server, stderr) = TestServer::start_capturing_stderr(
        &fixture_checkpoint(),
        &["--log-format", "json", "--request-log-level", "info"],
        &[("RUST_LOG", "info")],
    )
    .await;
    let mut client = server.client().await;
    let version = client.get_model_info(pb::GetModelInfoRequest {}).await.unwrap().into_inner().model_version;
    let good = score_request(&fx, "a_all_cams_given", "robot-7");
    let candidates = good.candidates.as_ref().unwrap().count;
    let decode = good.subtask.is_none();
    client.score_candidates(good.clone()).await.unwrap();
    let mut bad = good;
    bad.observation.as_mut().unwrap().robot_id = "robot-bad".into();
    bad.candidates = None;
    let err = client.score_candidates(bad).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);

    until("both request events are logged", Duration::from_secs(10), || {
        let events = request_events(&stderr.lines());
        !events_of(&events, "robot-7").is_empty() && !events_of(&events, "robot-bad").is_empty()
    })
    .await;
    let lines = stderr.lines();
    assert!(lines.len() >= 3, "{lines:?}");
    for line in &lines {
        let v: Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("not a JSON line ({e}): {line}"));
        assert!(v["timestamp"].is_string(), "no timestamp: {line}");
        assert!(v["level"].is_string(), "no level: {line}");
        assert!(v["target"].is_string(), "no target: {line}");
        assert!(v["fields"].is_object(), "no fields: {line}");
    }
    let events = request_events(&lines);
    let ok = events_of(&events, "robot-7");
    assert_eq!(ok.len(), 1, "one event per request: {ok:?}");
    let (ok, f) = (ok[0], &ok[0]["fields"]);
    assert_eq!(ok["level"], "INFO");
    assert_eq!(f["rpc"], "ScoreCandidates");
    assert_eq!(f["status"], "OK");
    assert_eq!(f["candidates"], candidates);
    assert_eq!(f["decode"], decode);
    assert_eq!(f["model_version"], version.as_str());
    for timing in ["preprocess_ms", "engine_ms", "queue_ms", "compute_ms", "total_ms"] {
        assert!(f[timing].as_f64().is_some_and(|ms| ms >= 0.0), "{timing}: {ok}");
    }
    let bad = events_of(&events, "robot-bad");
    assert_eq!(bad.len(), 1, "{bad:?}");
    assert_eq!(bad[0]["fields"]["status"], "INVALID_ARGUMENT");
    assert_eq!(bad[0]["fields"]["reason"], "invalid_argument");
    // GetModelInfo is logged too (no robot).
    assert!(events.iter().any(|e| e["fields"]["rpc"] == "GetModelInfo" && e["fields"]["status"] == "OK"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_log_level_off_logs_no_request_events() {
    let fx = Fixture::load();
    let (mut server, stderr) = TestServer::start_capturing_stderr(
        &fixture_checkpoint(),
        &["--log-format", "json", "--request-log-level", "off"],
        &[("RUST_LOG", "info,seeq::request=trace")],
    )
    .await;
    let mut client = server.client().await;
    client.score_candidates(score_request(&fx, "a_all_cams_given", "robot-quiet")).await.unwrap();
    client.get_model_info(pb::GetModelInfoRequest {}).await.unwrap();
    // The drain's last line comes after every request's.
    server.terminate();
    until("the server to drain", Duration::from_secs(20), || stderr.lines().iter().any(|l| l.contains("drained; bye")))
        .await;
    let events = request_events(&stderr.lines());
    assert!(events.is_empty(), "{events:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_running_server_exports_build_model_load_checkpoint_and_process_metrics() {
    let fx = Fixture::load();
    let dir = tempfile::tempdir().unwrap();
    let token_file = dir.path().join("admin-token");
    std::fs::write(&token_file, format!("{ADMIN}\n")).unwrap();
    let store = dir.path().join("store");
    let server = TestServer::start(
        &fixture_checkpoint(),
        &["--admin-token-file", token_file.to_str().unwrap(), "--checkpoint-store", store.to_str().unwrap()],
        &[],
    )
    .await;
    let mut client = server.client().await;
    let first = client.get_model_info(pb::GetModelInfoRequest {}).await.unwrap().into_inner().model_version;
    client.score_candidates(score_request(&fx, "a_all_cams_given", "robot-1")).await.unwrap();

    // A push (a copy of the served checkpoint under a new version), then an activation back.
    let copy = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(fixture_checkpoint()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), copy.path().join(entry.file_name())).unwrap();
    }
    let options = seeq::push::client::PushOptions::default();
    seeq::push::client::push_checkpoint(&server.url(), ADMIN, copy.path(), "v2", &options).await.unwrap();
    let mut admin = pb::checkpoint_service_client::CheckpointServiceClient::new(server.channel().await);
    let mut activate = tonic::Request::new(pb::ActivateCheckpointRequest { version: first.clone() });
    activate.metadata_mut().insert("authorization", format!("Bearer {ADMIN}").parse().unwrap());
    admin.activate_checkpoint(activate).await.unwrap();

    let names = [
        "seeq_build_info",
        "seeq_model_load_duration_seconds_count",
        "seeq_model_warmup_duration_seconds_count",
        "seeq_checkpoint_pushes_total",
        "seeq_checkpoint_push_duration_seconds_count",
        "seeq_checkpoint_activations_total",
        "seeq_checkpoint_activation_duration_seconds_count",
        "seeq_backend_alive",
        "process_resident_memory_bytes",
        "process_cpu_seconds_total",
        "process_open_fds",
        "process_max_fds",
    ];
    let exported = |text: &str, name: &str| text.lines().any(|l| l.split(['{', ' ']).next() == Some(name));
    until("every new metric is exported", Duration::from_secs(15), || {
        let text = server.metrics();
        names.iter().all(|n| exported(&text, n))
    })
    .await;
    let version = format!("version=\"{}\"", env!("CARGO_PKG_VERSION"));
    assert_eq!(server.metric("seeq_build_info", &[&version, "features=\""]), 1.0);
    // The start-up load and the push's (the activation back reuses the model kept for rollback).
    assert!(server.metric("seeq_model_load_duration_seconds_count", &[]) >= 2.0);
    assert!(server.metric("seeq_model_warmup_duration_seconds_count", &[]) >= 2.0);
    assert_eq!(server.metric("seeq_checkpoint_pushes_total", &["outcome=\"ok\""]), 1.0);
    assert_eq!(server.metric("seeq_checkpoint_push_duration_seconds_count", &[]), 1.0);
    assert_eq!(server.metric("seeq_checkpoint_activations_total", &["via=\"push\"", "outcome=\"ok\""]), 1.0);
    assert_eq!(server.metric("seeq_checkpoint_activations_total", &["via=\"activate\"", "outcome=\"ok\""]), 1.0);
    assert_eq!(server.metric("seeq_checkpoint_activation_duration_seconds_count", &[]), 1.0);
    assert_eq!(server.metric("seeq_backend_alive", &[]), 1.0);
    assert!(server.metric("process_resident_memory_bytes", &[]) > 1e6);
    assert!(server.metric("process_open_fds", &[]) >= 3.0);
    assert!(server.metric("process_max_fds", &[]) >= server.metric("process_open_fds", &[]));
    assert_eq!(server.health_of("liveness").await, Some(ServingStatus::Serving));
    assert_eq!(server.health_of("").await, Some(ServingStatus::Serving));

    // Every metric the Grafana dashboard queries is exported by this server, which has now scored, decoded,
    // pushed and activated (histograms as their _count series).
    let listed = std::process::Command::new("python3")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/docker/grafana/metrics_in_dashboard.py"))
        .output()
        .expect("python3 runs the dashboard's metric lister");
    assert!(listed.status.success(), "{}", String::from_utf8_lossy(&listed.stderr));
    let queried: Vec<String> = String::from_utf8(listed.stdout).unwrap().lines().map(String::from).collect();
    assert!(queried.len() >= 10, "the dashboard queries only {queried:?}");
    let text = server.metrics();
    let missing: Vec<&String> =
        queried.iter().filter(|m| !exported(&text, m) && !exported(&text, &format!("{m}_count"))).collect();
    assert!(missing.is_empty(), "the dashboard queries metrics this server does not export: {missing:?}");
}

/// The next status on a health watch stream, within 15 s.
#[cfg(feature = "failpoints")]
async fn next_status(watch: &mut tonic::Streaming<tonic_health::pb::HealthCheckResponse>) -> ServingStatus {
    let next = tokio::time::timeout(Duration::from_secs(15), watch.message()).await.expect("a health change");
    ServingStatus::try_from(next.unwrap().unwrap().status).unwrap()
}

#[cfg(feature = "failpoints")]
async fn watch(server: &TestServer, service: &str) -> tonic::Streaming<tonic_health::pb::HealthCheckResponse> {
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    let request = tonic_health::pb::HealthCheckRequest { service: service.into() };
    health.watch(request).await.unwrap().into_inner()
}

#[cfg(feature = "failpoints")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_backend_makes_readiness_not_serving_until_it_progresses_while_liveness_stays_serving() {
    let fx = Fixture::load();
    let server = TestServer::start(
        &fixture_checkpoint(),
        &["--watchdog-stall-s", "1"],
        &[("FAILPOINTS", "backend-stall=sleep(5000)")],
    )
    .await;
    let mut ready = watch(&server, "").await;
    let mut critic_ready = watch(&server, "seeq.v1.CriticService").await;
    assert_eq!(next_status(&mut ready).await, ServingStatus::Serving);
    assert_eq!(next_status(&mut critic_ready).await, ServingStatus::Serving);

    let mut client = server.client().await;
    let request = score_request(&fx, "a_all_cams_given", "robot-stuck");
    let call = tokio::spawn(async move { client.score_candidates(request).await });
    assert_eq!(next_status(&mut ready).await, ServingStatus::NotServing);
    assert_eq!(next_status(&mut critic_ready).await, ServingStatus::NotServing);
    assert!(!call.is_finished(), "readiness went NOT_SERVING while the stalled batch still ran");
    assert_eq!(server.health_of("liveness").await, Some(ServingStatus::Serving));
    assert_eq!(server.metric("seeq_backend_stalled", &[]), 1.0);

    // The stall ends: the call is answered and readiness comes back.
    let reply = tokio::time::timeout(Duration::from_secs(20), call).await.expect("answered").unwrap();
    assert!(reply.is_ok(), "{reply:?}");
    assert_eq!(next_status(&mut ready).await, ServingStatus::Serving);
    assert_eq!(next_status(&mut critic_ready).await, ServingStatus::Serving);
    assert_eq!(server.health_of("liveness").await, Some(ServingStatus::Serving));
}

#[cfg(feature = "failpoints")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dead_backend_makes_readiness_and_liveness_not_serving_and_calls_unavailable() {
    let fx = Fixture::load();
    let server = TestServer::start(&fixture_checkpoint(), &[], &[("FAILPOINTS", "backend-panic=panic")]).await;
    let mut ready = watch(&server, "").await;
    let mut live = watch(&server, "liveness").await;
    assert_eq!(next_status(&mut ready).await, ServingStatus::Serving);
    assert_eq!(next_status(&mut live).await, ServingStatus::Serving);

    let mut client = server.client().await;
    let request = score_request(&fx, "a_all_cams_given", "robot-1");
    let first = tokio::time::timeout(Duration::from_secs(15), client.score_candidates(request.clone()))
        .await
        .expect("answered, not hung");
    assert_eq!(first.unwrap_err().code(), tonic::Code::Unavailable);
    assert_eq!(next_status(&mut ready).await, ServingStatus::NotServing);
    assert_eq!(next_status(&mut live).await, ServingStatus::NotServing);
    assert_eq!(server.health_of("seeq.v1.CriticService").await, Some(ServingStatus::NotServing));
    let again = tokio::time::timeout(Duration::from_secs(15), client.score_candidates(request))
        .await
        .expect("answered, not hung");
    assert_eq!(again.unwrap_err().code(), tonic::Code::Unavailable);
    until("the dead backend is exported", Duration::from_secs(10), || server.metric("seeq_backend_alive", &[]) == 0.0)
        .await;
}
