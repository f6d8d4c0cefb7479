//! A real `seeq serve` process on loopback, and tonic clients for it.

use std::net::TcpListener;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use seeq::proto::v1::critic_service_client::CriticServiceClient;
use tonic::transport::Channel;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A self-signed certificate for "localhost" written into `dir`: (cert path, key path, cert PEM).
pub fn self_signed_cert(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf, String) {
    let cert = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let (cert_path, key_path) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert_path, cert.cert.pem()).unwrap();
    std::fs::write(&key_path, cert.signing_key.serialize_pem()).unwrap();
    (cert_path, key_path, cert.cert.pem())
}

/// The `seeq serve` command on loopback ports with `checkpoint` and `extra` flags.
fn serve_command(checkpoint: &Path, grpc_port: u16, metrics_port: u16, extra: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_seeq"));
    cmd.args(["serve", "--checkpoint", checkpoint.to_str().unwrap()])
        .args([
            "--grpc-addr",
            &format!("127.0.0.1:{grpc_port}"),
            "--metrics-addr",
            &format!("127.0.0.1:{metrics_port}"),
        ])
        .args(extra)
        .env("RUST_LOG", "warn")
        .env_remove("SEEQ_ROBOT_TOKENS")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit());
    cmd
}

/// `seeq serve` on free loopback ports with `extra` flags, not waited for: (process, gRPC port).
pub fn spawn_serve(checkpoint: &Path, extra: &[&str]) -> (Child, u16) {
    let grpc_port = free_port();
    (serve_command(checkpoint, grpc_port, free_port(), extra).spawn().expect("seeq serve starts"), grpc_port)
}

pub struct TestServer {
    pub child: Child,
    pub grpc_port: u16,
    pub metrics_port: u16,
}

impl TestServer {
    /// Starts `seeq serve` on free loopback ports with `checkpoint` and extra flags, and waits until it
    /// reports SERVING. A port taken between probing and binding (tests run in parallel) means a retry.
    pub async fn start(checkpoint: &Path, extra: &[&str], envs: &[(&str, &str)]) -> Self {
        for _ in 0..5 {
            let (grpc_port, metrics_port) = (free_port(), free_port());
            let mut cmd = serve_command(checkpoint, grpc_port, metrics_port, extra);
            for (k, v) in envs {
                cmd.env(k, v);
            }
            let mut server = Self { child: cmd.spawn().expect("seeq serve starts"), grpc_port, metrics_port };
            if server.wait_serving().await {
                return server;
            }
        }
        panic!("seeq serve did not start after 5 tries");
    }

    pub fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.grpc_port)
    }

    pub async fn channel(&self) -> Channel {
        Channel::from_shared(self.url()).unwrap().connect().await.expect("connects")
    }

    pub async fn client(&self) -> CriticServiceClient<Channel> {
        CriticServiceClient::new(self.channel().await)
    }

    pub async fn health(&self) -> Option<ServingStatus> {
        let channel = Channel::from_shared(self.url()).unwrap().connect().await.ok()?;
        let reply = HealthClient::new(channel)
            .check(HealthCheckRequest { service: "seeq.v1.CriticService".into() })
            .await
            .ok()?;
        ServingStatus::try_from(reply.into_inner().status).ok()
    }

    /// True once SERVING; false if the process exited first (e.g. its port was taken).
    async fn wait_serving(&mut self) -> bool {
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(60) {
            if self.child.try_wait().unwrap().is_some() {
                return false;
            }
            if self.health().await == Some(ServingStatus::Serving) {
                return true;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("seeq serve did not become SERVING within 60 s");
    }

    /// The Prometheus exposition text.
    pub fn metrics(&self) -> String {
        use std::io::{Read, Write};
        let mut stream = std::net::TcpStream::connect(("127.0.0.1", self.metrics_port)).unwrap();
        write!(stream, "GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").unwrap();
        let mut body = String::new();
        stream.read_to_string(&mut body).unwrap();
        assert!(body.starts_with("HTTP/1.1 200"), "metrics endpoint: {}", body.lines().next().unwrap_or(""));
        body
    }

    /// Sum of every sample of `name` whose labels contain all of `labels`.
    pub fn metric(&self, name: &str, labels: &[&str]) -> f64 {
        self.metrics()
            .lines()
            .filter(|l| !l.starts_with('#'))
            .filter(|l| l.split(['{', ' ']).next() == Some(name))
            .filter(|l| labels.iter().all(|lab| l.contains(lab)))
            .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .sum()
    }

    pub fn terminate(&mut self) {
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
