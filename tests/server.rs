//! `seeq serve` over loopback with a real tonic client: batching across robots, validation, deadlines,
//! overload, health, reflection, metrics, auth, TLS and graceful drain.

mod common;

use std::time::Duration;

use common::server::TestServer;
use common::{fixture_checkpoint, max_abs_diff, score_request, Fixture};
use seeq::proto::v1 as pb;
use tonic::Code;

fn case_names(fx: &Fixture) -> Vec<String> {
    fx.cases.iter().map(|(n, _)| n.clone()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_robots_share_batches_and_get_the_same_results_as_alone() {
    let fx = Fixture::load();
    // A window long enough that calls sent together share batches even on a loaded machine.
    let server = TestServer::start(&fixture_checkpoint(), &["--max-batch-delay-ms", "1000"], &[]).await;
    let mut client = server.client().await;
    let names = case_names(&fx);
    let mut alone = Vec::new();
    for name in &names {
        alone.push(client.score_candidates(score_request(&fx, name, "solo")).await.unwrap().into_inner());
    }
    let batches_before = server.metric("seeq_batch_size_requests_count", &[]);
    let requests_before = server.metric("seeq_batch_size_requests_sum", &[]);
    // Three robots per case, all at once.
    let calls = (0..3).flat_map(|r| names.iter().enumerate().map(move |(i, n)| (r, i, n.clone())));
    let handles: Vec<_> = calls
        .map(|(r, i, name)| {
            let (mut client, request) = (client.clone(), score_request(&fx, &name, &format!("robot-{r}")));
            tokio::spawn(async move { (i, client.score_candidates(request).await) })
        })
        .collect();
    for h in handles {
        let (i, reply) = h.await.unwrap();
        let reply = reply.expect("batched call succeeds").into_inner();
        assert_eq!(reply.subtask, alone[i].subtask);
        assert_eq!(reply.best_index, alone[i].best_index);
        assert!(
            max_abs_diff(&reply.q_values, &alone[i].q_values) <= 1e-5,
            "{:?} vs {:?}",
            reply.q_values,
            alone[i].q_values
        );
    }
    let batches = server.metric("seeq_batch_size_requests_count", &[]) - batches_before;
    let requests = server.metric("seeq_batch_size_requests_sum", &[]) - requests_before;
    assert_eq!(requests, (3 * names.len()) as f64);
    assert!(requests / batches > 1.5, "mean batch size {} should be > 1", requests / batches);
    assert!(server.metric("seeq_requests_total", &["rpc=\"ScoreCandidates\"", "outcome=\"ok\""]) >= 20.0);
}

#[tokio::test]
async fn every_rpc_works_and_is_counted_in_the_metrics() {
    let fx = Fixture::load();
    let server = TestServer::start(&fixture_checkpoint(), &[], &[]).await;
    let mut client = server.client().await;
    let info = client.get_model_info(pb::GetModelInfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.camera_names, vec!["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]);
    assert_eq!((info.action_dim, info.action_horizon, info.max_candidates, info.image_size), (14, 8, 64, 56));
    assert_eq!(info.embodiments, vec!["aloha_eef", "galaxea_r1"]);
    assert!(!info.demo);
    assert_eq!(info.model_version, "checkpoint");

    let (name, case) = fx.cases.iter().find(|(_, c)| c.subtask.is_none()).unwrap();
    let request = score_request(&fx, name, "r1");
    let decoded = client
        .decode_subtask(pb::DecodeSubtaskRequest { observation: request.observation.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(Some(decoded.subtask.clone()), case.decoded_subtask_text);
    let scored = client.score_candidates(request).await.unwrap().into_inner();
    assert!(scored.subtask_decoded);
    assert_eq!(scored.subtask, decoded.subtask);
    let want = fx.tensor(&format!("{name}.q_values")).to_vec1::<f32>().unwrap();
    assert!(max_abs_diff(&scored.q_values, &want) <= 1e-4);

    for metric in [
        "seeq_requests_total",
        "seeq_request_duration_seconds_bucket",
        "seeq_queue_duration_seconds_bucket",
        "seeq_inference_duration_seconds_bucket",
        "seeq_batch_size_requests_bucket",
        "seeq_batch_size_candidates_bucket",
        "seeq_candidates_scored_total",
        "seeq_subtask_tokens_decoded_total",
    ] {
        assert!(server.metric(metric, &[]) > 0.0, "{metric} missing or zero");
    }
    // DecodeSubtask ran prefix + decode, ScoreCandidates all three passes.
    for pass in ["prefix", "decode", "suffix"] {
        let label = format!("pass=\"{pass}\"");
        assert!(server.metric("seeq_pass_duration_seconds_count", &[&label]) > 0.0, "no {pass} pass recorded");
    }
    assert!(server.metrics().contains("seeq_queue_depth"));
    assert_eq!(server.metric("seeq_model_info", &["version=\"checkpoint\""]), 1.0);
    assert!(server.metrics().contains("seeq_request_duration_seconds_bucket{rpc=\"ScoreCandidates\",le=\"0.001\"}"));
    assert!(server.metrics().contains("le=\"10\""));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_requests_get_invalid_argument_and_never_hurt_other_robots() {
    let fx = Fixture::load();
    let server =
        TestServer::start(&fixture_checkpoint(), &["--max-batch-delay-ms", "50", "--max-request-bytes", "200000"], &[])
            .await;
    let client = server.client().await;
    let good = score_request(&fx, "a_all_cams_given", "good");
    type Mutation = Box<dyn Fn(&mut pb::ScoreCandidatesRequest) + Send>;
    let bad: Vec<(&str, Mutation)> = vec![
        ("dims must be 14", Box::new(|r| r.candidates.as_mut().unwrap().dims = 13)),
        ("steps must be in 1..=8", Box::new(|r| r.candidates.as_mut().unwrap().steps = 9)),
        ("count must be in 1..=64", Box::new(|r| r.candidates.as_mut().unwrap().count = 0)),
        ("values has", Box::new(|r| r.candidates.as_mut().unwrap().values.pop().map(drop).unwrap_or(()))),
        ("must be finite", Box::new(|r| r.candidates.as_mut().unwrap().values[5] = f32::NAN)),
        ("must be finite", Box::new(|r| r.candidates.as_mut().unwrap().values[0] = f32::INFINITY)),
        ("valid_steps: must be in 1..=8", Box::new(|r| r.valid_steps = Some(0))),
        ("unknown camera \"top\"", Box::new(|r| r.observation.as_mut().unwrap().images[0].camera = "top".into())),
        (
            "is given twice",
            Box::new(|r| {
                let img = r.observation.as_ref().unwrap().images[0].clone();
                r.observation.as_mut().unwrap().images.push(img)
            }),
        ),
        ("unknown embodiment \"spot\"", Box::new(|r| r.observation.as_mut().unwrap().embodiment = "spot".into())),
        ("task: must not be empty", Box::new(|r| r.observation.as_mut().unwrap().task = " ".into())),
        ("task: 129 tokens, the limit is 128", Box::new(|r| r.observation.as_mut().unwrap().task = "x".repeat(127))),
        (
            "images[base_0_rgb]: raw image is 56x56x3",
            Box::new(|r| {
                if let Some(pb::image::Data::Raw(raw)) = &mut r.observation.as_mut().unwrap().images[0].data {
                    raw.rgb8.pop();
                }
            }),
        ),
        (
            "images[base_0_rgb]: Gif images are not accepted; send JPEG, PNG or raw RGB8",
            Box::new(|r| {
                r.observation.as_mut().unwrap().images[0].data = Some(pb::image::Data::Encoded(b"GIF89a...".to_vec()))
            }),
        ),
        (
            "unrecognised image header; send JPEG, PNG or raw RGB8",
            Box::new(|r| {
                r.observation.as_mut().unwrap().images[1].data = Some(pb::image::Data::Encoded(vec![1, 2, 3]))
            }),
        ),
        ("set either encoded or raw", Box::new(|r| r.observation.as_mut().unwrap().images[0].data = None)),
        ("observation: required", Box::new(|r| r.observation = None)),
        ("candidates: required", Box::new(|r| r.candidates = None)),
        (
            "the limit is 200000 bytes",
            Box::new(|r| r.candidates.as_mut().unwrap().values.extend(std::iter::repeat_n(0.0, 60_000))),
        ),
    ];
    // Each bad request runs concurrently with good ones that must all succeed, unharmed.
    for (expect, mutate) in bad {
        let mut request = good.clone();
        mutate(&mut request);
        let (mut c1, mut c2) = (client.clone(), client.clone());
        let good_call = tokio::spawn({
            let good = good.clone();
            async move { c1.score_candidates(good).await }
        });
        let status = c2.score_candidates(request).await.expect_err(expect);
        assert_eq!(status.code(), Code::InvalidArgument, "{expect}: {status:?}");
        assert!(status.message().contains(expect), "{expect:?} not in {:?}", status.message());
        good_call.await.unwrap().expect("the good robot's request succeeds");
    }
    assert!(server.metric("seeq_requests_total", &["outcome=\"error\"", "reason=\"invalid_argument\""]) >= 19.0);
}

/// A request that passes validation but makes its batch fail (a model bug, injected with a fail point) fails
/// alone: the batch is rerun one job at a time and the other robots in it get their normal answers.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_poisonous_request_in_a_shared_batch_fails_alone() {
    let fx = Fixture::load();
    let server = TestServer::start(
        &fixture_checkpoint(),
        &["--max-batch-delay-ms", "1500"],
        &[("FAILPOINTS", "poison-task=return(poison the robot)")],
    )
    .await;
    let client = server.client().await;
    let want = fx.tensor("a_all_cams_given.q_values").to_vec1::<f32>().unwrap();
    let mut poison = score_request(&fx, "a_all_cams_given", "poisoned");
    poison.observation.as_mut().unwrap().task = "poison the robot".into();
    let calls: Vec<_> = (0..4)
        .map(|i| {
            let mut c = client.clone();
            let request =
                if i == 2 { poison.clone() } else { score_request(&fx, "a_all_cams_given", &format!("r{i}")) };
            tokio::spawn(async move { c.score_candidates(request).await })
        })
        .collect();
    let mut results = Vec::new();
    for call in calls {
        results.push(call.await.unwrap());
    }
    for (i, result) in results.into_iter().enumerate() {
        match result {
            Err(status) if i == 2 => {
                assert_eq!(status.code(), Code::Internal, "{status:?}");
                assert!(status.message().contains("injected fault"), "{status:?}");
            }
            Ok(reply) if i != 2 => assert!(max_abs_diff(&reply.into_inner().q_values, &want) <= 1e-4),
            other => panic!("robot {i}: {other:?}"),
        }
    }
    // They did share a batch, and it was the one-at-a-time fallback that saved the others.
    assert_eq!(server.metric("seeq_batch_fallbacks_total", &[]), 1.0);
    assert!(server.metrics().contains("seeq_batch_size_requests_bucket{le=\"4\"} 1"), "one batch of 4");
}

#[tokio::test]
async fn an_expired_request_is_dropped_before_compute() {
    let fx = Fixture::load();
    // A long batching window, so a short-deadline request expires while it waits for company.
    let server = TestServer::start(&fixture_checkpoint(), &["--max-batch-delay-ms", "400"], &[]).await;
    let mut client = server.client().await;
    let scored_before = server.metric("seeq_candidates_scored_total", &[]);
    let mut request = tonic::Request::new(score_request(&fx, "a_all_cams_given", "late"));
    request.set_timeout(Duration::from_millis(100));
    let status = client.score_candidates(request).await.unwrap_err();
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    // The engine, not just the client's timer, gave up on it: counted as expired when its batch formed.
    common::until("the engine to drop the expired job", Duration::from_secs(10), || {
        server.metric("seeq_jobs_dropped_total", &["reason=\"deadline_exceeded\""]) >= 1.0
    })
    .await;
    assert_eq!(server.metric("seeq_candidates_scored_total", &[]), scored_before, "the expired request was computed");
    // A generous deadline is honoured.
    let mut request = tonic::Request::new(score_request(&fx, "a_all_cams_given", "on-time"));
    request.set_timeout(Duration::from_secs(10));
    client.score_candidates(request).await.expect("in time");
}

/// After a burst of calls that time out while queued, an idle server's `seeq_queue_depth` is back to 0 (it
/// used to stay at the number of expired jobs).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_queue_depth_gauge_returns_to_zero_after_timed_out_calls() {
    let fx = Fixture::load();
    let server = TestServer::start(
        &fixture_checkpoint(),
        // A batch waits 300 ms for company (16 never come), so every 50 ms call expires in the queue.
        &["--max-batch-size", "16", "--max-batch-delay-ms", "300", "--max-queue", "16"],
        &[],
    )
    .await;
    let client = server.client().await;
    let burst: Vec<_> = (0..8)
        .map(|i| {
            let mut c = client.clone();
            let mut request = tonic::Request::new(score_request(&fx, "a_all_cams_given", &format!("burst-{i}")));
            request.set_timeout(Duration::from_millis(50));
            tokio::spawn(async move { c.score_candidates(request).await })
        })
        .collect();
    for call in burst {
        // The server's DEADLINE_EXCEEDED and the client's own timer race; either way the call failed.
        let status = call.await.unwrap().unwrap_err();
        assert!(matches!(status.code(), Code::DeadlineExceeded | Code::Cancelled), "{status:?}");
    }
    common::until("the engine to drop every expired job", Duration::from_secs(10), || {
        server.metric("seeq_jobs_dropped_total", &[]) >= 8.0
    })
    .await;
    common::until("seeq_queue_depth to return to 0", Duration::from_secs(10), || {
        server.metric("seeq_queue_depth", &[]) == 0.0
    })
    .await;
}

#[tokio::test]
async fn reflection_lists_the_critic_and_health_services() {
    use tokio_stream::StreamExt;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    let server = TestServer::start(&fixture_checkpoint(), &[], &[]).await;
    let mut client = ServerReflectionClient::new(server.channel().await);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = client.server_reflection_info(tokio_stream::iter([request])).await.unwrap().into_inner();
    let Some(MessageResponse::ListServicesResponse(list)) = replies.next().await.unwrap().unwrap().message_response
    else {
        panic!("expected a service list");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"seeq.v1.CriticService".to_string()), "{names:?}");
    assert!(names.contains(&"grpc.health.v1.Health".to_string()), "{names:?}");
}

#[tokio::test]
async fn bearer_tokens_guard_the_critic_but_not_health() {
    let fx = Fixture::load();
    let server =
        TestServer::start(&fixture_checkpoint(), &[], &[("SEEQ_ROBOT_TOKENS", "robot-1-secret,robot-2-secret")]).await;
    let mut client = server.client().await;
    let call = |token: Option<&str>| {
        let mut r = tonic::Request::new(score_request(&fx, "a_all_cams_given", "r"));
        if let Some(t) = token {
            r.metadata_mut().insert("authorization", format!("Bearer {t}").parse().unwrap());
        }
        r
    };
    assert_eq!(client.score_candidates(call(None)).await.unwrap_err().code(), Code::Unauthenticated);
    assert_eq!(client.score_candidates(call(Some("nope"))).await.unwrap_err().code(), Code::PermissionDenied);
    client.score_candidates(call(Some("robot-2-secret"))).await.expect("a robot token is accepted");
    assert!(server.health().await.is_some(), "health needs no credentials");
}

#[tokio::test]
async fn tls_serves_a_client_that_trusts_the_certificate() {
    let fx = Fixture::load();
    let dir = tempfile::tempdir().unwrap();
    let (cert_path, key_path, cert_pem) = common::server::self_signed_cert(dir.path());
    let (mut child, grpc_port) = common::server::spawn_serve(
        &fixture_checkpoint(),
        &["--tls-cert", cert_path.to_str().unwrap(), "--tls-key", key_path.to_str().unwrap()],
    );
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(&cert_pem))
        .domain_name("localhost");
    let mut reply = None;
    for _ in 0..200 {
        let endpoint = tonic::transport::Channel::from_shared(format!("https://127.0.0.1:{grpc_port}"))
            .unwrap()
            .tls_config(tls.clone())
            .unwrap();
        if let Ok(channel) = endpoint.connect().await {
            let mut client = pb::critic_service_client::CriticServiceClient::new(channel);
            match client.score_candidates(score_request(&fx, "a_all_cams_given", "tls")).await {
                Ok(r) => {
                    reply = Some(r.into_inner());
                    break;
                }
                Err(s) if s.code() == Code::Unavailable => {}
                Err(s) => panic!("{s:?}"),
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // A plaintext client cannot talk to it.
    let plaintext = match tonic::transport::Channel::from_shared(format!("http://127.0.0.1:{grpc_port}"))
        .unwrap()
        .connect()
        .await
    {
        Ok(channel) => pb::critic_service_client::CriticServiceClient::new(channel)
            .score_candidates(score_request(&fx, "a_all_cams_given", "plain"))
            .await
            .map(|_| ()),
        Err(e) => Err(tonic::Status::unavailable(e.to_string())),
    };
    let _ = child.kill();
    let _ = child.wait();
    // Over TLS, the same answer as the fixture's reference.
    let reply = reply.expect("TLS call succeeded");
    let want = fx.tensor("a_all_cams_given.q_values").to_vec1::<f32>().unwrap();
    assert!(max_abs_diff(&reply.q_values, &want) <= 1e-4, "{:?} vs {want:?}", reply.q_values);
    assert!(plaintext.is_err(), "a plaintext call to a TLS server must fail");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sigterm_drains_in_flight_requests_then_exits_zero() {
    let fx = Fixture::load();
    let mut server =
        TestServer::start(&fixture_checkpoint(), &["--max-batch-delay-ms", "1500", "--drain-timeout-s", "20"], &[])
            .await;
    let client = server.client().await;
    // In flight: waiting in the 1.5 s batching window when SIGTERM arrives.
    let handles: Vec<_> = (0..6)
        .map(|i| {
            let (mut c, r) = (client.clone(), score_request(&fx, "b_left_missing_norm", &format!("robot-{i}")));
            tokio::spawn(async move { c.score_candidates(r).await })
        })
        .collect();
    common::until("6 requests in flight", Duration::from_secs(10), || {
        server.metric("seeq_requests_in_flight", &["rpc=\"ScoreCandidates\""]) == 6.0
    })
    .await;
    server.terminate();
    for h in handles {
        h.await.unwrap().expect("a request in flight at SIGTERM completes");
    }
    let status = tokio::task::spawn_blocking(move || {
        let status = server.child.wait().unwrap();
        (status, server)
    })
    .await
    .unwrap()
    .0;
    assert!(status.success(), "exit status {status:?}");
}

#[tokio::test]
async fn a_request_whose_client_went_away_is_dropped_before_compute() {
    let fx = Fixture::load();
    let server = TestServer::start(&fixture_checkpoint(), &["--max-batch-delay-ms", "2000"], &[]).await;
    let mut client = server.client().await;
    let scored_before = server.metric("seeq_candidates_scored_total", &[]);
    let request = score_request(&fx, "a_all_cams_given", "gone");
    let call = tokio::spawn(async move { client.score_candidates(request).await });
    // Abandoned once preprocessed, while it waits in the 2 s batching window.
    common::until("the request to be preprocessed and queued", Duration::from_secs(10), || {
        server.metric("seeq_preprocess_duration_seconds_count", &[]) == 1.0
    })
    .await;
    call.abort();
    common::until("the abandoned job to be dropped", Duration::from_secs(10), || {
        server.metric("seeq_jobs_dropped_total", &["reason=\"cancelled\""]) == 1.0
    })
    .await;
    assert_eq!(server.metric("seeq_candidates_scored_total", &[]), scored_before, "an abandoned request was computed");
    assert_eq!(server.metric("seeq_requests_total", &["outcome=\"cancelled\""]), 1.0);
}

/// Every serve key comes from the command line over the environment over the config file over the default;
/// checked end to end on `max_candidates`, which GetModelInfo reports.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn config_precedence_is_cli_then_env_then_file_then_default() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("seeq.toml");
    std::fs::write(&file, "max_candidates = 10\n").unwrap();
    let config = file.to_str().unwrap();
    let served = |extra: Vec<&'static str>, env: Vec<(&'static str, &'static str)>| {
        let mut args = vec!["--config", config];
        args.extend(extra);
        async move {
            let server = TestServer::start(&fixture_checkpoint(), &args, &env).await;
            let info = server.client().await.get_model_info(pb::GetModelInfoRequest {}).await.unwrap();
            info.into_inner().max_candidates
        }
    };
    let env = vec![("SEEQ_MAX_CANDIDATES", "20")];
    assert_eq!(served(vec!["--max-candidates", "30"], env.clone()).await, 30, "CLI over env");
    assert_eq!(served(vec![], env).await, 20, "env over file");
    assert_eq!(served(vec![], vec![]).await, 10, "file over default");
    let default = TestServer::start(&fixture_checkpoint(), &[], &[]).await;
    let info = default.client().await.get_model_info(pb::GetModelInfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.max_candidates, 64, "the default");
}
