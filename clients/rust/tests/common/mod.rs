//! A real `seeq serve` process on loopback, and the golden request/response pairs.

#![allow(dead_code)]

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use prost::Message;
use prost_reflect::{DescriptorPool, DynamicMessage, SerializeOptions};
use seeq_client::proto::v1 as pb;
use seeq_client::proto::FILE_DESCRIPTOR_SET;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

pub fn manifest_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The server binary: $SEEQ_BIN, else the workspace's target/debug/seeq. Missing is a failure, not a skip.
pub fn seeq_bin() -> PathBuf {
    let path = std::env::var_os("SEEQ_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| manifest_dir().join("../../target/debug/seeq"));
    assert!(path.is_file(), "the seeq binary is not at {}: run `cargo build` first, or set SEEQ_BIN", path.display());
    path
}

pub fn fixture_checkpoint() -> PathBuf {
    manifest_dir().join("../../tests/fixtures/parity/checkpoint")
}

pub fn golden_dir() -> PathBuf {
    manifest_dir().join("../contract/golden")
}

pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

pub struct Server {
    pub child: Child,
    /// The loopback address it listens on (127.0.0.1; 127.0.0.2 ... for replicas: all of 127/8 is lo).
    pub host: String,
    pub grpc_port: u16,
    pub metrics_port: u16,
}

impl Server {
    /// Starts `seeq serve` on the parity fixture with `extra` flags and env, without waiting.
    pub fn spawn(extra: &[&str], envs: &[(&str, &str)], grpc_port: u16) -> Self {
        Self::spawn_checkpoint(&fixture_checkpoint(), extra, envs, grpc_port)
    }

    /// The same on another checkpoint directory.
    pub fn spawn_checkpoint(checkpoint: &Path, extra: &[&str], envs: &[(&str, &str)], grpc_port: u16) -> Self {
        Self::spawn_on(checkpoint, "127.0.0.1", extra, envs, grpc_port)
    }

    /// The same on another loopback address.
    pub fn spawn_on(checkpoint: &Path, host: &str, extra: &[&str], envs: &[(&str, &str)], grpc_port: u16) -> Self {
        let metrics_port = free_port();
        let mut cmd = Command::new(seeq_bin());
        cmd.args(["serve", "--checkpoint", checkpoint.to_str().unwrap()])
            .args(["--grpc-addr", &format!("{host}:{grpc_port}")])
            .args(["--metrics-addr", &format!("127.0.0.1:{metrics_port}")])
            .args(extra)
            .env("RUST_LOG", "warn")
            .env_remove("SEEQ_ROBOT_TOKENS")
            .stdout(Stdio::null())
            .stderr(Stdio::inherit());
        for (k, v) in envs {
            cmd.env(k, v);
        }
        Self { child: cmd.spawn().expect("seeq serve starts"), host: host.to_string(), grpc_port, metrics_port }
    }

    /// One server per loopback host, all on the same free gRPC port (each its own metrics port), once every
    /// one is SERVING (a port taken in between: retry on another).
    pub async fn start_replicas(hosts: &[&str], extra: &[&str]) -> Vec<Self> {
        'tries: for _ in 0..5 {
            let port = free_port();
            let mut replicas: Vec<Self> =
                hosts.iter().map(|h| Self::spawn_on(&fixture_checkpoint(), h, extra, &[], port)).collect();
            for r in &mut replicas {
                if !r.wait_serving().await {
                    continue 'tries;
                }
            }
            return replicas;
        }
        panic!("{} replicas did not start after 5 tries", hosts.len());
    }

    /// SIGTERM (the server drains, then exits), and waits for the exit.
    pub fn terminate(&mut self) -> std::process::ExitStatus {
        let pid = self.child.id().to_string();
        assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
        self.child.wait().unwrap()
    }

    /// Starts it on free ports and waits until it reports SERVING (a port taken in between: retry).
    pub async fn start(extra: &[&str], envs: &[(&str, &str)]) -> Self {
        Self::start_checkpoint(&fixture_checkpoint(), extra, envs).await
    }

    /// The same on another checkpoint directory.
    pub async fn start_checkpoint(checkpoint: &Path, extra: &[&str], envs: &[(&str, &str)]) -> Self {
        for _ in 0..5 {
            let mut server = Self::spawn_checkpoint(checkpoint, extra, envs, free_port());
            if server.wait_serving().await {
                return server;
            }
        }
        panic!("seeq serve did not start after 5 tries");
    }

    pub fn url(&self) -> String {
        format!("http://{}:{}", self.host, self.grpc_port)
    }

    /// True once SERVING; false if the process exited first.
    pub async fn wait_serving(&mut self) -> bool {
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(60) {
            if self.child.try_wait().unwrap().is_some() {
                return false;
            }
            if let Ok(channel) = tonic::transport::Channel::from_shared(self.url()).unwrap().connect().await {
                let request = HealthCheckRequest { service: "seeq.v1.CriticService".into() };
                if let Ok(reply) = HealthClient::new(channel).check(request).await {
                    if reply.into_inner().status == ServingStatus::Serving as i32 {
                        return true;
                    }
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("seeq serve did not become SERVING within 60 s");
    }

    /// Sum of the samples of a Prometheus metric whose labels contain all of `labels`.
    pub fn metric(&self, name: &str, labels: &[&str]) -> f64 {
        use std::io::{Read, Write};
        let mut stream = std::net::TcpStream::connect(("127.0.0.1", self.metrics_port)).unwrap();
        write!(stream, "GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").unwrap();
        let mut body = String::new();
        stream.read_to_string(&mut body).unwrap();
        body.lines()
            .filter(|l| !l.starts_with('#'))
            .filter(|l| l.split(['{', ' ']).next() == Some(name))
            .filter(|l| labels.iter().all(|lab| l.contains(lab)))
            .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .sum()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One golden file: {"rpc", "request", "response"} in the protobuf JSON mapping.
pub struct Golden {
    pub name: String,
    pub rpc: String,
    pub request: serde_json::Value,
    pub response: serde_json::Value,
}

pub fn goldens() -> Vec<Golden> {
    let mut files: Vec<_> = std::fs::read_dir(golden_dir())
        .expect("clients/contract/golden exists")
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|path| {
            let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            Golden {
                name: path.file_stem().unwrap().to_string_lossy().into_owned(),
                rpc: doc["rpc"].as_str().unwrap().to_string(),
                request: doc["request"].clone(),
                response: doc["response"].clone(),
            }
        })
        .collect()
}

fn pool() -> DescriptorPool {
    DescriptorPool::decode(FILE_DESCRIPTOR_SET).unwrap()
}

/// JSON (protobuf mapping) to a generated message, through prost-reflect.
pub fn from_json<M: Message + Default>(type_name: &str, json: &serde_json::Value) -> M {
    let desc = pool().get_message_by_name(type_name).unwrap_or_else(|| panic!("no message {type_name}"));
    let dynamic = DynamicMessage::deserialize(desc, json.clone()).unwrap_or_else(|e| panic!("{type_name}: {e}"));
    M::decode(dynamic.encode_to_vec().as_slice()).unwrap()
}

/// A generated message to JSON (protobuf mapping, default-valued fields included, as the golden files are).
pub fn to_json<M: Message>(type_name: &str, message: &M) -> serde_json::Value {
    let desc = pool().get_message_by_name(type_name).unwrap();
    let dynamic = DynamicMessage::decode(desc, message.encode_to_vec().as_slice()).unwrap();
    let options = SerializeOptions::new().skip_default_fields(false);
    dynamic.serialize_with_options(serde_json::value::Serializer, &options).unwrap()
}

/// Floats to 1e-4, everything else exactly.
pub fn assert_close(got: &serde_json::Value, want: &serde_json::Value, path: &str) {
    use serde_json::Value;
    match (got, want) {
        (Value::Object(g), Value::Object(w)) => {
            let (mut gk, mut wk): (Vec<_>, Vec<_>) = (g.keys().collect(), w.keys().collect());
            gk.sort();
            wk.sort();
            assert_eq!(gk, wk, "{path}: keys");
            for k in w.keys() {
                assert_close(&g[k], &w[k], &format!("{path}.{k}"));
            }
        }
        (Value::Array(g), Value::Array(w)) => {
            assert_eq!(g.len(), w.len(), "{path}: length");
            for (i, (a, b)) in g.iter().zip(w).enumerate() {
                assert_close(a, b, &format!("{path}[{i}]"));
            }
        }
        (Value::Number(g), Value::Number(w)) if w.is_f64() || g.is_f64() => {
            let (g, w) = (g.as_f64().unwrap(), w.as_f64().unwrap());
            assert!((g - w).abs() <= 1e-4, "{path}: {g} vs {w} (1e-4)");
        }
        _ => assert_eq!(got, want, "{path}"),
    }
}

/// The golden ScoreCandidates request that decodes its subtask (raw images, all three cameras).
pub fn golden_score_request() -> pb::ScoreCandidatesRequest {
    let g = goldens().into_iter().find(|g| g.name == "ScoreCandidates.decoded_subtask").unwrap();
    from_json("seeq.v1.ScoreCandidatesRequest", &g.request)
}
