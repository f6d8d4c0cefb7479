//! Several replicas: one client balanced over a list of URLs spreads its calls over all of them, picks up a
//! listed replica that starts late, and rides out one that stops (SIGTERM) without failing a call. Real
//! `seeq serve` processes on 127.0.0.1, .2, .3 (all of 127/8 is loopback on Linux), on the same port, with
//! `--max-connection-age-s 2` as a fleet runs them.

mod common;

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{fixture_checkpoint, Server};
use seeq_client::{ClientError, ClientOptions, CriticClient};

const FLEET: &[&str] = &["--max-connection-age-s", "2", "--max-connection-age-grace-s", "1"];
const HOSTS: &[&str] = &["127.0.0.1", "127.0.0.2", "127.0.0.3"];

fn served(server: &Server) -> f64 {
    server.metric("seeq_requests_total", &["rpc=\"GetModelInfo\"", "outcome=\"ok\""])
}

async fn balanced(urls: &[String]) -> CriticClient {
    CriticClient::connect_many(urls, ClientOptions::default().timeout(Some(Duration::from_secs(10)))).await.unwrap()
}

/// `tasks` tasks calling model_info() in a loop until stopped; counts successes, keeps failures.
struct Load {
    ok: Arc<AtomicUsize>,
    failures: Arc<Mutex<Vec<ClientError>>>,
    stop: Arc<AtomicBool>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl Load {
    fn start(client: &CriticClient, tasks: usize) -> Self {
        let failures: Arc<Mutex<Vec<ClientError>>> = Arc::default();
        let (ok, stop) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicBool::new(false)));
        let tasks = (0..tasks)
            .map(|_| {
                let (client, ok, failures, stop) = (client.clone(), ok.clone(), Arc::clone(&failures), stop.clone());
                tokio::spawn(async move {
                    while !stop.load(Ordering::Relaxed) {
                        match client.model_info().await {
                            Ok(_) => {
                                ok.fetch_add(1, Ordering::Relaxed);
                            }
                            Err(e) => failures.lock().unwrap().push(e),
                        }
                        tokio::time::sleep(Duration::from_millis(2)).await;
                    }
                })
            })
            .collect();
        Self { ok, failures, stop, tasks }
    }

    fn ok(&self) -> usize {
        self.ok.load(Ordering::Relaxed)
    }

    async fn finish(self) -> (usize, Vec<ClientError>) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.tasks {
            t.await.unwrap();
        }
        (self.ok.load(Ordering::Relaxed), std::mem::take(&mut *self.failures.lock().unwrap()))
    }
}

async fn wait_until(what: &str, timeout: Duration, mut predicate: impl FnMut() -> bool) -> Duration {
    let start = Instant::now();
    while !predicate() {
        assert!(start.elapsed() < timeout, "{what}: not within {timeout:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    start.elapsed()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn calls_spread_over_every_replica() {
    let replicas = Server::start_replicas(HOSTS, FLEET).await;
    let urls: Vec<String> = replicas.iter().map(Server::url).collect();
    let critic = balanced(&urls).await;
    assert_eq!(critic.url(), urls.join(","));
    for _ in 0..300 {
        critic.model_info().await.unwrap();
    }
    let counts: Vec<f64> = replicas.iter().map(served).collect();
    assert_eq!(counts.iter().sum::<f64>(), 300.0, "{counts:?}");
    assert!(counts.iter().all(|&n| n >= 30.0), "every replica should get a share: {counts:?}");
    // The comma-separated form of `connect` is the same.
    let joined = CriticClient::connect(&urls.join(","), ClientOptions::default()).await.unwrap();
    for _ in 0..60 {
        joined.model_info().await.unwrap();
    }
    assert_eq!(replicas.iter().map(served).sum::<f64>(), 360.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_listed_replica_that_starts_late_gets_calls_within_seconds() {
    let replicas = Server::start_replicas(HOSTS, FLEET).await;
    let port = replicas[0].grpc_port;
    let mut urls: Vec<String> = replicas.iter().map(Server::url).collect();
    urls.push(format!("http://127.0.0.4:{port}"));
    let critic = balanced(&urls).await;
    let load = Load::start(&critic, 4);
    wait_until("100 calls", Duration::from_secs(20), || load.ok() >= 100).await;
    let mut late = Server::spawn_on(&fixture_checkpoint(), "127.0.0.4", FLEET, &[], port);
    assert!(late.wait_serving().await, "the late replica did not start");
    let took = wait_until("the late replica gets calls", Duration::from_secs(5), || served(&late) > 0.0).await;
    let (before, late_before) = (load.ok(), served(&late));
    wait_until("100 more calls", Duration::from_secs(20), || load.ok() >= before + 100).await;
    let (ok, failures) = load.finish().await;
    // Back in the rotation: about a quarter of the calls since, not just the probe.
    let late_share = served(&late) - late_before;
    assert!(late_share >= 10.0, "the late replica got {late_share} of the last {} calls", ok - before);
    assert!(failures.is_empty(), "{} of {} failed: {:?}", failures.len(), ok, &failures[..failures.len().min(3)]);
    assert!(replicas.iter().all(|r| served(r) > 0.0));
    eprintln!("the late replica got its first call {took:?} after SERVING");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn stopping_a_replica_under_load_fails_no_call() {
    let mut replicas = Server::start_replicas(HOSTS, FLEET).await;
    let urls: Vec<String> = replicas.iter().map(Server::url).collect();
    let critic = balanced(&urls).await; // the default retry policy
    let load = Load::start(&critic, 4);
    wait_until("150 calls", Duration::from_secs(20), || load.ok() >= 150 && served(&replicas[1]) > 0.0).await;
    assert!(replicas[1].terminate().success());
    let stopped_at = load.ok();
    // Past the 2 s max connection age: the other replicas' GOAWAYs and reconnections too.
    tokio::time::sleep(Duration::from_secs(3)).await;
    let (ok, failures) = load.finish().await;
    assert!(ok >= stopped_at + 200, "{ok} calls, {stopped_at} when the replica stopped");
    assert!(failures.is_empty(), "{} of {} failed: {:?}", failures.len(), ok, &failures[..failures.len().min(3)]);
    assert!(served(&replicas[0]) > 0.0 && served(&replicas[2]) > 0.0);
}
