//! End to end: train a few steps against a running server and push; the served model version changes while
//! a robot keeps scoring in a loop, with zero failed requests. Then what a push can meet: two runs sharing an
//! `out` name, a server that refuses the push (the run fails, unless `push_failure = warn`), and TLS.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use common::server::TestServer;
use common::{fixture_checkpoint, score_request, Fixture};
use seeq::proto::v1 as pb;
use seeq::train::config::{PushFailure, TrainConfig, Trainable};
use seeq::train::synthetic::{write_synthetic_dataset, SyntheticSpec};
use seeq::train::trainer::Trainer;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn training_pushes_new_versions_while_a_robot_scores_without_a_single_failure() {
    let fx = Fixture::load();
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("admin-token");
    std::fs::write(&token, "admin-token-for-the-e2e-test\n").unwrap();
    let store = dir.path().join("store");
    let server = TestServer::start(
        &fixture_checkpoint(),
        &["--admin-token-file", token.to_str().unwrap(), "--checkpoint-store", store.to_str().unwrap()],
        &[],
    )
    .await;

    // The robot: scores in a loop until told to stop, recording versions and failures.
    let stop = Arc::new(AtomicBool::new(false));
    let last_seen = Arc::new(std::sync::Mutex::new(String::new()));
    let robot = {
        let (mut client, stop, request, last_seen) =
            (server.client().await, stop.clone(), score_request(&fx, "a_all_cams_given", "robot"), last_seen.clone());
        tokio::spawn(async move {
            let (mut versions, mut failures, mut calls) = (Vec::<String>::new(), Vec::new(), 0);
            while !stop.load(Ordering::Relaxed) {
                calls += 1;
                match client.score_candidates(request.clone()).await {
                    Ok(r) => {
                        let v = r.into_inner().model_version;
                        last_seen.lock().unwrap().clone_from(&v);
                        if versions.last() != Some(&v) {
                            versions.push(v);
                        }
                    }
                    Err(status) => failures.push(status),
                }
            }
            (versions, failures, calls)
        })
    };

    let cfg = TrainConfig { push_every: 2, ..train_config(dir.path(), "run", &server, &token) };
    let cfg = TrainConfig { activate: true, ..permissive_gate(cfg) };
    std::thread::spawn(move || Trainer::new(cfg).unwrap().run().unwrap()).join().expect("training finishes");

    let mut client = server.client().await;
    let info = client.get_model_info(pb::GetModelInfoRequest {}).await.unwrap().into_inner();
    let last = info.model_version.clone();
    assert!(last.starts_with("run-") && last.ends_with("-step-000004"), "{last}");
    // The lineage of what is served: trained from the fixture (random weights) with the default objective.
    let lineage = info.lineage.expect("GetModelInfo reports the lineage");
    assert_eq!(lineage.trained_from, fixture_checkpoint().display().to_string());
    assert_eq!((lineage.objective.as_str(), lineage.steps), ("seeq-td-bon", 4));
    // Let the robot see the last version, then stop it.
    common::until("the robot to be answered by the last version", std::time::Duration::from_secs(60), || {
        *last_seen.lock().unwrap() == last
    })
    .await;
    stop.store(true, Ordering::Relaxed);
    let (versions, failures, calls) = robot.await.unwrap();
    assert!(failures.is_empty(), "{} of {calls} calls failed: {failures:?}", failures.len());
    assert_eq!(versions.first().map(String::as_str), Some("checkpoint"));
    assert_eq!(versions.last(), Some(&last), "versions seen: {versions:?}");
    assert!(server.metric("seeq_model_info", &[&format!("version=\"{last}\"")]) == 1.0);
}

/// A 4-step heads-only run on a fresh synthetic dataset in `dir`, into `dir/<out>`, pushing to `server`.
fn train_config(dir: &std::path::Path, out: &str, server: &TestServer, token: &std::path::Path) -> TrainConfig {
    let root = dir.join(format!("{out}-dataset"));
    write_synthetic_dataset(&root, &SyntheticSpec::new(30, vec![60, 45]).with_candidates(4, 8, 1.0)).unwrap();
    TrainConfig {
        dataset: Some(root),
        init: Some(fixture_checkpoint().display().to_string()),
        out: dir.join(out),
        embodiment: Some("aloha_eef".into()),
        steps: 4,
        batch_size: 2,
        lr: 1e-3,
        trainable: Trainable::Heads,
        push: Some(format!("127.0.0.1:{}", server.grpc_port)),
        admin_token_file: Some(token.to_path_buf()),
        log_every: 0,
        ..TrainConfig::default()
    }
}

fn train(cfg: TrainConfig) -> anyhow::Result<()> {
    std::thread::spawn(move || Trainer::new(cfg)?.run().map(drop)).join().expect("training does not panic")
}

struct PushServer {
    server: TestServer,
    token: std::path::PathBuf,
    dir: tempfile::TempDir,
}

async fn push_server(tls: bool) -> PushServer {
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("admin-token");
    std::fs::write(&token, "admin-token-for-the-e2e-test\n").unwrap();
    let store = dir.path().join("store");
    let mut args = vec![
        "--admin-token-file".to_string(),
        token.display().to_string(),
        "--checkpoint-store".into(),
        store.display().to_string(),
    ];
    if tls {
        let (cert, key, _) = common::server::self_signed_cert(dir.path());
        args.extend(["--tls-cert".into(), cert.display().to_string(), "--tls-key".into(), key.display().to_string()]);
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let server = if tls {
        // TestServer's readiness probe speaks plaintext: wait for the port instead.
        let (child, grpc_port) = common::server::spawn_serve(&fixture_checkpoint(), &args);
        let server = TestServer { child, grpc_port, metrics_port: 0 };
        common::until("the TLS server to listen", std::time::Duration::from_secs(60), || {
            std::net::TcpStream::connect(("127.0.0.1", grpc_port)).is_ok()
        })
        .await;
        server
    } else {
        TestServer::start(&fixture_checkpoint(), &args, &[]).await
    };
    PushServer { server, token, dir }
}

/// A gate every finite evaluation passes: what is measured here is the push, not the critic.
fn permissive_gate(cfg: TrainConfig) -> TrainConfig {
    TrainConfig { gate_max_td_error: 1e9, gate_min_return_correlation: -1.0, ..cfg }
}

/// The served version of `s` and the versions it lists as stored but not serving.
async fn served_and_staged(s: &PushServer) -> (String, Vec<String>) {
    let mut client = s.server.client().await;
    let served = client.get_model_info(pb::GetModelInfoRequest {}).await.unwrap().into_inner().model_version;
    let admin_token = std::fs::read_to_string(&s.token).unwrap();
    let target = format!("127.0.0.1:{}", s.server.grpc_port);
    let mut admin = seeq::push::AdminClient::connect(&target, admin_token.trim(), &Default::default()).await.unwrap();
    let listed = admin.list().await.unwrap();
    assert_eq!(listed.active_version, served);
    let staged = listed.checkpoints.into_iter().filter(|c| c.stored && !c.active).map(|c| c.version).collect();
    (served, staged)
}

/// With `activate`, a checkpoint whose held-out evaluation misses a gate is only staged, and its evaluation is
/// kept beside it; one that meets every gate is served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_activate_only_a_checkpoint_that_passes_its_evaluation_gate_is_served() {
    let s = push_server(false).await;
    let strict = TrainConfig {
        activate: true,
        gate_max_td_error: 0.0,
        ..train_config(s.dir.path(), "strict", &s.server, &s.token)
    };
    train(strict).expect("a push that misses its gate still succeeds, staged");
    let (served, staged) = served_and_staged(&s).await;
    assert_eq!(served, "checkpoint", "a checkpoint that missed its gate is not served");
    assert!(staged.iter().any(|v| v.starts_with("strict-")), "{staged:?}");
    let eval: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(s.dir.path().join("strict/checkpoints/step-000004/eval.json")).unwrap(),
    )
    .unwrap();
    let failures = eval["gate_failures"].as_array().unwrap();
    assert!(failures.iter().any(|f| f.as_str().unwrap().contains("gate_max_td_error 0")), "{eval}");
    assert_eq!(eval["report"]["episodes"], serde_json::json!([1]), "the last episode is held out");
    assert!(s.dir.path().join("strict/checkpoints/step-000004/eval/episode_000001.png").is_file());

    let lenient =
        TrainConfig { activate: true, ..permissive_gate(train_config(s.dir.path(), "lenient", &s.server, &s.token)) };
    train(lenient).expect("the run and its push succeed");
    let (served, _) = served_and_staged(&s).await;
    assert!(served.starts_with("lenient-") && served.ends_with("-step-000004"), "{served}");
}

/// Without `activate`, a push stages: the version is stored and listed, and the fleet keeps its critic.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_push_without_activate_stages_the_checkpoint_and_the_served_version_stays() {
    let s = push_server(false).await;
    train(train_config(s.dir.path(), "staged", &s.server, &s.token)).expect("the run and its push succeed");
    let (served, staged) = served_and_staged(&s).await;
    assert_eq!(served, "checkpoint", "a staged push does not change what is served");
    assert_eq!(staged.len(), 1, "{staged:?}");
    assert!(staged[0].starts_with("staged-") && staged[0].ends_with("-step-000004"));
}

/// Two runs whose `out` directories share a name push versions that do not collide.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_runs_with_the_same_out_name_push_distinct_versions() {
    let s = push_server(false).await;
    let (a, b) = (s.dir.path().join("a"), s.dir.path().join("b"));
    for parent in [&a, &b] {
        std::fs::create_dir_all(parent).unwrap();
        train(train_config(parent, "demo", &s.server, &s.token)).expect("the run and its push succeed");
    }
    let stored: Vec<String> = std::fs::read_dir(s.dir.path().join("store"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.starts_with("demo-"))
        .collect();
    assert_eq!(stored.len(), 2, "{stored:?}");
}

/// A push the server refuses fails the run (non-zero exit), unless `push_failure = warn`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_refused_final_push_fails_the_run_unless_told_to_warn() {
    let s = push_server(false).await;
    let wrong = s.dir.path().join("wrong-token");
    std::fs::write(&wrong, "not-the-admin-token-at-all\n").unwrap();
    let err = train(train_config(s.dir.path(), "refused", &s.server, &wrong)).expect_err("the push is refused");
    let message = format!("{err:#}");
    assert!(message.contains("the final checkpoint did not reach the server"), "{message}");
    assert!(message.contains("PermissionDenied") || message.contains("permission"), "{message}");
    let warn =
        TrainConfig { push_failure: PushFailure::Warn, ..train_config(s.dir.path(), "warned", &s.server, &wrong) };
    train(warn).expect("push_failure = warn keeps the run's exit status");
}

/// `--push https://...` with the CA file and name of a TLS server.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn train_pushes_to_a_tls_server_with_its_ca_file() {
    let s = push_server(true).await;
    let cfg = TrainConfig {
        push_ca_file: Some(s.dir.path().join("cert.pem")),
        push_tls_name: Some("localhost".into()),
        ..train_config(s.dir.path(), "tls", &s.server, &s.token)
    };
    train(cfg).expect("the push over TLS succeeds");
    let stored = std::fs::read_dir(s.dir.path().join("store")).unwrap();
    let stored: Vec<_> = stored.map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    assert!(stored.iter().any(|n| n.starts_with("tls-") && n.ends_with("-step-000004")), "{stored:?}");
}
