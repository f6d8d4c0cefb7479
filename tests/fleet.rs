//! Replicas sharing one checkpoint store serve the same critic: a version pushed to any one of them reaches the
//! others (they follow the store's activated version), a replica that was down when it was pushed starts on
//! it, and robots scoring all the while see no failure.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use common::server::TestServer;
use common::{fixture_checkpoint, score_request, shifted, Fixture};
use seeq::proto::v1 as pb;
use seeq::push::PushOptions;

const ADMIN: &str = "admin-token-for-the-fleet-test";

struct Fleet {
    dir: tempfile::TempDir,
}

impl Fleet {
    fn new() -> Self {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("admin-token"), format!("{ADMIN}\n")).unwrap();
        Self { dir }
    }

    /// A replica on the shared store, following it every second.
    async fn replica(&self) -> TestServer {
        let (token, store) = (self.dir.path().join("admin-token"), self.dir.path().join("store"));
        let args = [
            "--admin-token-file",
            token.to_str().unwrap(),
            "--checkpoint-store",
            store.to_str().unwrap(),
            "--store-poll-s",
            "1",
        ];
        TestServer::start(&fixture_checkpoint(), &args, &[]).await
    }
}

async fn version(server: &TestServer) -> String {
    let mut client = server.client().await;
    client.get_model_info(pb::GetModelInfoRequest {}).await.unwrap().into_inner().model_version
}

async fn push(server: &TestServer, checkpoint: &std::path::Path, version: &str) {
    let target = format!("127.0.0.1:{}", server.grpc_port);
    let receipt = seeq::push::push_checkpoint(&target, ADMIN, checkpoint, version, &PushOptions::default())
        .await
        .expect("the push succeeds");
    assert!(receipt.activated);
}

/// Waits (up to 30 s) until `server` serves `want`.
async fn converge(server: &TestServer, want: &str) {
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while version(server).await != want {
        assert!(
            std::time::Instant::now() < deadline,
            "port {} did not converge on {want} within 30 s",
            server.grpc_port
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Scores on `server` in a loop until `stop`; returns the failures.
fn robot(server: &TestServer, stop: Arc<AtomicBool>) -> tokio::task::JoinHandle<Vec<tonic::Status>> {
    let url = server.url();
    let request = score_request(&Fixture::load(), "a_all_cams_given", "fleet-robot");
    tokio::spawn(async move {
        let channel = tonic::transport::Channel::from_shared(url).unwrap().connect().await.unwrap();
        let mut client = pb::critic_service_client::CriticServiceClient::new(channel);
        let mut failures = Vec::new();
        while !stop.load(Ordering::Relaxed) {
            if let Err(status) = client.score_candidates(request.clone()).await {
                failures.push(status);
            }
        }
        failures
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_push_to_one_replica_reaches_every_replica_sharing_its_store() {
    let fleet = Fleet::new();
    let mut replicas = vec![fleet.replica().await, fleet.replica().await, fleet.replica().await];
    let stop = Arc::new(AtomicBool::new(false));
    let robots = vec![robot(&replicas[0], stop.clone()), robot(&replicas[1], stop.clone())];

    let v1 = shifted(0.25);
    push(&replicas[0], v1.path(), "v1").await;
    for replica in &replicas {
        converge(replica, "v1").await;
    }

    // Replica 2 is down while v2 is pushed to replica 1; it starts on v2.
    replicas[2].terminate();
    let _ = replicas[2].child.wait();
    let v2 = shifted(0.5);
    push(&replicas[1], v2.path(), "v2").await;
    converge(&replicas[0], "v2").await;
    replicas[2] = fleet.replica().await;
    assert_eq!(version(&replicas[2]).await, "v2", "a replica started after the push serves the activated version");

    stop.store(true, Ordering::Relaxed);
    for robot in robots {
        let failures = robot.await.unwrap();
        assert!(failures.is_empty(), "{} calls failed while versions rolled out: {failures:?}", failures.len());
    }
}
