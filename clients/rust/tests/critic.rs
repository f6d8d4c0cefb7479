//! The Rust client against a real `seeq serve` on loopback (the parity fixture checkpoint): golden pairs,
//! the ergonomic layer, and the status codes that bad inputs and bad conditions get.

mod common;

use std::time::{Duration, Instant};

use common::{assert_close, fixture_checkpoint, free_port, from_json, golden_score_request, goldens, to_json, Server};
use seeq_client::proto::v1 as pb;
use seeq_client::{
    CameraImage, Candidates, ClientError, ClientOptions, CriticClient, Observation, RetryPolicy, ScoreOptions,
    TlsOptions,
};

async fn client(server: &Server) -> CriticClient {
    CriticClient::connect(&server.url(), ClientOptions::default().timeout(Some(Duration::from_secs(30)))).await.unwrap()
}

/// The ergonomic types for a proto request (the golden ones).
fn ergonomic(request: &pb::ScoreCandidatesRequest) -> (Observation, Candidates, ScoreOptions) {
    let o = request.observation.as_ref().unwrap();
    let mut obs = Observation::new(&o.task).embodiment(&o.embodiment).robot_id("rust");
    for image in &o.images {
        obs = obs.image(match image.data.as_ref().unwrap() {
            pb::image::Data::Raw(raw) => {
                CameraImage::raw(&image.camera, raw.height, raw.width, raw.rgb8.clone()).unwrap()
            }
            pb::image::Data::Encoded(bytes) => CameraImage::encoded(&image.camera, bytes.clone()),
        });
    }
    let c = request.candidates.as_ref().unwrap();
    let candidates = Candidates::new(c.count as usize, c.steps as usize, c.dims as usize, c.values.clone()).unwrap();
    let options = ScoreOptions {
        subtask: request.subtask.clone(),
        valid_steps: request.valid_steps,
        normalized: request.normalized,
    };
    (obs, candidates, options)
}

#[tokio::test]
async fn golden_pairs_replay_against_a_live_server() {
    let server = Server::start(&[], &[]).await;
    let critic = client(&server).await;
    let goldens = goldens();
    let mut rpcs: Vec<&str> = goldens.iter().map(|g| g.rpc.as_str()).collect();
    rpcs.sort();
    rpcs.dedup();
    assert_eq!(rpcs, ["DecodeSubtask", "GetModelInfo", "ScoreCandidates"], "a golden pair for every RPC");
    for g in &goldens {
        let got = match g.rpc.as_str() {
            "GetModelInfo" => {
                let request: pb::GetModelInfoRequest = from_json("seeq.v1.GetModelInfoRequest", &g.request);
                to_json("seeq.v1.GetModelInfoResponse", &critic.get_model_info_raw(request).await.unwrap())
            }
            "DecodeSubtask" => {
                let request: pb::DecodeSubtaskRequest = from_json("seeq.v1.DecodeSubtaskRequest", &g.request);
                to_json("seeq.v1.DecodeSubtaskResponse", &critic.decode_subtask_raw(request).await.unwrap())
            }
            "ScoreCandidates" => {
                let request: pb::ScoreCandidatesRequest = from_json("seeq.v1.ScoreCandidatesRequest", &g.request);
                to_json("seeq.v1.ScoreCandidatesResponse", &critic.score_candidates_raw(request).await.unwrap())
            }
            other => panic!("golden {} names an unknown RPC {other}", g.name),
        };
        assert_close(&got, &g.response, &g.name);
    }
}

#[tokio::test]
async fn the_ergonomic_layer_gives_the_golden_answers() {
    let server = Server::start(&[], &[]).await;
    let critic = client(&server).await;
    let info = critic.model_info().await.unwrap();
    assert_eq!(info.camera_names, ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]);
    assert_eq!((info.action_dim, info.action_horizon, info.max_candidates, info.image_size), (14, 8, 64, 56));
    assert_eq!(info.embodiments, ["aloha_eef", "galaxea_r1"]);
    assert!(!info.demo);
    assert_eq!(info.action_space.kind, "eef_chunk_delta");
    let names = &info.action_space.dimension_names;
    assert_eq!((names.len(), names[0].as_str(), names[13].as_str()), (14, "left_x", "right_gripper"));
    for g in goldens() {
        match g.rpc.as_str() {
            "ScoreCandidates" => {
                let request: pb::ScoreCandidatesRequest = from_json("seeq.v1.ScoreCandidatesRequest", &g.request);
                let (obs, candidates, options) = ergonomic(&request);
                let scored = critic.score(&obs, &candidates, &options).await.unwrap();
                let want: pb::ScoreCandidatesResponse = from_json("seeq.v1.ScoreCandidatesResponse", &g.response);
                assert_eq!(scored.q_values.len(), want.q_values.len());
                for (a, b) in scored.q_values.iter().zip(&want.q_values) {
                    assert!((a - b).abs() <= 1e-4, "{}: {a} vs {b}", g.name);
                }
                assert_eq!(scored.best_index, want.best_index as usize);
                assert_eq!(
                    (scored.subtask.as_str(), scored.subtask_decoded),
                    (want.subtask.as_str(), want.subtask_decoded)
                );
                assert_eq!(candidates.chunk(scored.best_index).len(), candidates.shape().1 * 14);
            }
            "DecodeSubtask" => {
                let request: pb::DecodeSubtaskRequest = from_json("seeq.v1.DecodeSubtaskRequest", &g.request);
                let score = pb::ScoreCandidatesRequest {
                    observation: request.observation,
                    candidates: Some(pb::ActionCandidates { count: 1, steps: 1, dims: 14, values: vec![0.0; 14] }),
                    ..Default::default()
                };
                let (obs, _, _) = ergonomic(&score);
                let decoded = critic.decode_subtask(&obs).await.unwrap();
                assert_eq!(decoded.subtask, g.response["subtask"].as_str().unwrap());
            }
            _ => {}
        }
    }
}

#[tokio::test]
async fn without_an_embodiment_score_uses_the_critics_only_one_or_names_the_choices() {
    let (obs, candidates, options) = ergonomic(&golden_score_request());
    assert!(!options.normalized && !obs.embodiment.is_empty());
    let unnamed = Observation { embodiment: String::new(), ..obs.clone() };
    let server = Server::start(&[], &[]).await;
    let err = client(&server).await.score(&unnamed, &candidates, &options).await.unwrap_err();
    assert!(
        matches!(&err, ClientError::InvalidInput(m) if m.contains(r#"several, ["aloha_eef", "galaxea_r1"]"#)),
        "{err:?}"
    );
    // The fixture with the golden request's embodiment's statistics only.
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(fixture_checkpoint()).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, dir.path().join(path.file_name().unwrap())).unwrap();
    }
    let stats_path = dir.path().join("norm_stats.json");
    let stats: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats_path).unwrap()).unwrap();
    let only = serde_json::json!({ obs.embodiment.as_str(): stats[obs.embodiment.as_str()] });
    std::fs::write(&stats_path, only.to_string()).unwrap();
    let single = Server::start_checkpoint(dir.path(), &[], &[]).await;
    let critic = client(&single).await;
    let named = critic.score(&obs, &candidates, &options).await.unwrap();
    let defaulted = critic.score(&unnamed, &candidates, &options).await.unwrap();
    assert_eq!(defaulted.q_values, named.q_values);
    // Asked once, also by clones.
    critic.with_timeout(Some(Duration::from_secs(20))).score(&unnamed, &candidates, &options).await.unwrap();
    assert_eq!(single.metric("seeq_requests_total", &["rpc=\"GetModelInfo\""]), 1.0);
}

#[cfg(feature = "jpeg")]
#[tokio::test]
async fn jpeg_and_png_images_are_accepted() {
    let server = Server::start(&[], &[]).await;
    let critic = client(&server).await;
    let (obs, candidates, options) = ergonomic(&golden_score_request());
    let reencode = |png: bool| {
        let mut o = obs.clone();
        o.images = obs
            .images
            .iter()
            .map(|img| match &img.data {
                seeq_client::ImageData::Raw { height, width, rgb8 } if png => {
                    CameraImage::png(&img.camera, *height, *width, rgb8).unwrap()
                }
                seeq_client::ImageData::Raw { height, width, rgb8 } => {
                    CameraImage::jpeg(&img.camera, *height, *width, rgb8, 90).unwrap()
                }
                _ => img.clone(),
            })
            .collect();
        o
    };
    let raw = critic.score(&obs, &candidates, &options).await.unwrap();
    let png = critic.score(&reencode(true), &candidates, &options).await.unwrap();
    for (a, b) in png.q_values.iter().zip(&raw.q_values) {
        assert!((a - b).abs() <= 1e-5, "PNG is lossless: {a} vs {b}");
    }
    let jpeg = critic.score(&reencode(false), &candidates, &options).await.unwrap();
    assert_eq!(jpeg.q_values.len(), raw.q_values.len());
    assert!(jpeg.q_values.iter().all(|q| q.is_finite()));
}

#[tokio::test]
async fn bad_inputs_get_invalid_argument_with_the_servers_message() {
    let server = Server::start(&[], &[]).await;
    let critic = client(&server).await;
    let good = golden_score_request();
    type Mutation = Box<dyn Fn(&mut pb::ScoreCandidatesRequest)>;
    let cases: Vec<(&str, Mutation)> = vec![
        ("dims must be 14", Box::new(|r| r.candidates.as_mut().unwrap().dims = 13)),
        ("steps must be in 1..=8", Box::new(|r| r.candidates.as_mut().unwrap().steps = 9)),
        ("count must be in 1..=64", Box::new(|r| r.candidates.as_mut().unwrap().count = 0)),
        ("must be finite", Box::new(|r| r.candidates.as_mut().unwrap().values[5] = f32::NAN)),
        ("valid_steps: must be in 1..=8", Box::new(|r| r.valid_steps = Some(0))),
        ("unknown camera \"top\"", Box::new(|r| r.observation.as_mut().unwrap().images[0].camera = "top".into())),
        ("unknown embodiment \"spot\"", Box::new(|r| r.observation.as_mut().unwrap().embodiment = "spot".into())),
        ("task: must not be empty", Box::new(|r| r.observation.as_mut().unwrap().task = " ".into())),
        ("task: 129 tokens, the limit is 128", Box::new(|r| r.observation.as_mut().unwrap().task = "x".repeat(127))),
        (
            "raw image is 56x56x3",
            Box::new(|r| {
                if let Some(pb::image::Data::Raw(raw)) = &mut r.observation.as_mut().unwrap().images[0].data {
                    raw.rgb8.pop();
                }
            }),
        ),
        (
            "unrecognised image header",
            Box::new(|r| {
                r.observation.as_mut().unwrap().images[1].data = Some(pb::image::Data::Encoded(vec![1, 2, 3]))
            }),
        ),
        ("observation: required", Box::new(|r| r.observation = None)),
        ("candidates: required", Box::new(|r| r.candidates = None)),
    ];
    for (expect, mutate) in cases {
        let mut request = good.clone();
        mutate(&mut request);
        let err = critic.score_candidates_raw(request).await.expect_err(expect);
        assert!(matches!(&err, ClientError::InvalidArgument(m) if m.contains(expect)), "{expect:?}: {err:?}");
        assert_eq!(err.code(), Some(tonic::Code::InvalidArgument));
        assert!(err.to_string().starts_with("INVALID_ARGUMENT: "));
    }
    // The same through the ergonomic layer.
    let (obs, candidates, options) = ergonomic(&good);
    let err = critic.score(&obs.clone().embodiment("spot"), &candidates, &options).await.unwrap_err();
    assert!(matches!(&err, ClientError::InvalidArgument(m) if m.contains("unknown embodiment \"spot\"")), "{err:?}");
    let ragged = Candidates::from_chunks(&[vec![vec![0.0f32; 14]; 8], vec![vec![0.0f32; 14]; 7]]).unwrap_err();
    assert!(matches!(ragged, ClientError::InvalidInput(_)) && ragged.code().is_none());
}

#[tokio::test]
async fn bearer_tokens() {
    let server = Server::start(&[], &[("SEEQ_ROBOT_TOKENS", "robot-1-secret,robot-2-secret")]).await;
    let request = golden_score_request();
    let url = server.url();
    let with = |token: Option<&str>| {
        let options = ClientOptions { token: token.map(String::from), ..Default::default() };
        CriticClient::connect(&url, options)
    };
    let err = with(None).await.unwrap().score_candidates_raw(request.clone()).await.unwrap_err();
    assert!(matches!(err, ClientError::Unauthenticated(_)), "{err:?}");
    let err = with(Some("nope")).await.unwrap().score_candidates_raw(request.clone()).await.unwrap_err();
    assert!(matches!(err, ClientError::PermissionDenied(_)), "{err:?}");
    let ok = with(Some("robot-2-secret")).await.unwrap().score_candidates_raw(request).await.unwrap();
    assert_eq!(ok.q_values.len(), 2);
}

#[tokio::test]
async fn tls_with_a_trusted_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let cert = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let (cert_path, key_path) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
    std::fs::write(&cert_path, cert.cert.pem()).unwrap();
    std::fs::write(&key_path, cert.signing_key.serialize_pem()).unwrap();
    let port = free_port();
    let _server =
        Server::spawn(&["--tls-cert", cert_path.to_str().unwrap(), "--tls-key", key_path.to_str().unwrap()], &[], port);
    let tls = TlsOptions { ca_pem: Some(cert.cert.pem().into_bytes()), domain: Some("localhost".into()) };
    // Waits for the server by retrying UNAVAILABLE, as a robot would.
    let patient = RetryPolicy {
        retries: 100,
        initial_backoff: Duration::from_millis(50),
        max_backoff: Duration::from_millis(200),
        ..Default::default()
    };
    let options = ClientOptions::default().tls(tls).retry(patient).timeout(Some(Duration::from_secs(30)));
    let critic = CriticClient::connect(&format!("https://127.0.0.1:{port}"), options).await.unwrap();
    assert!(critic.url().starts_with("https://"));
    let scored = critic.score_candidates_raw(golden_score_request()).await.unwrap();
    assert_eq!(scored.q_values.len(), 2);
    // A plaintext client cannot talk to it.
    let plain =
        CriticClient::connect(&format!("http://127.0.0.1:{port}"), ClientOptions::default().retry(RetryPolicy::none()))
            .await
            .unwrap();
    assert!(plain.model_info().await.is_err());
}

#[tokio::test]
async fn a_short_deadline_is_deadline_exceeded() {
    let server = Server::start(&["--max-batch-delay-ms", "400"], &[]).await;
    let critic = client(&server).await;
    let err = critic
        .with_timeout(Some(Duration::from_millis(100)))
        .score_candidates_raw(golden_score_request())
        .await
        .unwrap_err();
    assert!(matches!(err, ClientError::DeadlineExceeded(_)), "{err:?}");
    critic
        .with_timeout(Some(Duration::from_secs(10)))
        .score_candidates_raw(golden_score_request())
        .await
        .expect("in time");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_full_queue_is_resource_exhausted_and_not_retried() {
    let server = Server::start(&["--max-queue", "2", "--max-batch-size", "1", "--max-batch-delay-ms", "0"], &[]).await;
    let critic = client(&server).await.with_retry(RetryPolicy { retries: 5, ..Default::default() });
    let handles: Vec<_> = (0..48)
        .map(|_| {
            let critic = critic.clone();
            tokio::spawn(async move { critic.score_candidates_raw(golden_score_request()).await })
        })
        .collect();
    let (mut ok, mut exhausted) = (0, 0);
    for h in handles {
        match h.await.unwrap() {
            Ok(_) => ok += 1,
            Err(ClientError::ResourceExhausted(m)) => {
                assert!(m.contains("queue is full"), "{m}");
                exhausted += 1;
            }
            Err(e) => panic!("unexpected {e:?}"),
        }
    }
    assert!(ok > 0 && exhausted > 0, "ok {ok}, exhausted {exhausted}");
    // One try per robot: the server counted exactly the rejections the robots saw.
    assert_eq!(server.metric("seeq_requests_total", &["reason=\"queue_full\""]), exhausted as f64);
}

#[tokio::test]
async fn an_unreachable_server_is_unavailable_after_retries_with_backoff() {
    let url = format!("http://127.0.0.1:{}", free_port());
    let policy =
        RetryPolicy { retries: 3, initial_backoff: Duration::from_millis(200), jitter: 0.0, ..Default::default() };
    let critic = CriticClient::connect(&url, ClientOptions::default().retry(policy)).await.unwrap();
    let start = Instant::now();
    let err = critic.model_info().await.unwrap_err();
    let elapsed = start.elapsed();
    assert!(matches!(err, ClientError::Unavailable(_)), "{err:?}");
    assert!(elapsed >= Duration::from_millis(1350), "backoff 0.2 + 0.4 + 0.8 s expected, took {elapsed:?}");
    assert!(elapsed < Duration::from_secs(10));
    let start = Instant::now();
    assert!(matches!(critic.with_retry(RetryPolicy::none()).model_info().await, Err(ClientError::Unavailable(_))));
    assert!(start.elapsed() < Duration::from_millis(1000));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retries_ride_out_a_server_that_starts_late() {
    let port = free_port();
    let policy = RetryPolicy {
        retries: 60,
        initial_backoff: Duration::from_millis(100),
        max_backoff: Duration::from_millis(300),
        ..Default::default()
    };
    let critic = CriticClient::connect(
        &format!("127.0.0.1:{port}"),
        ClientOptions::default().retry(policy).timeout(Some(Duration::from_secs(30))),
    )
    .await
    .unwrap();
    let call = tokio::spawn(async move { critic.model_info().await });
    tokio::time::sleep(Duration::from_millis(1000)).await;
    assert!(!call.is_finished(), "the call should still be retrying");
    let _server = Server::spawn(&[], &[], port);
    let info = tokio::time::timeout(Duration::from_secs(30), call).await.unwrap().unwrap().unwrap();
    assert_eq!(info.action_dim, 14);
}
