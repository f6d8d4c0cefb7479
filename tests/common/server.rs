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

/// The `seeq serve` command on loopback ports with `checkpoint` and `extra` flags, run through `wrapper` (a
/// command prefix: util-linux `prlimit`, which execs the server in its own process, or strace) if any.
fn serve_command(checkpoint: &Path, grpc_port: u16, metrics_port: u16, extra: &[&str], wrapper: &[&str]) -> Command {
    let bin = env!("CARGO_BIN_EXE_seeq");
    let mut cmd = match wrapper.split_first() {
        None => Command::new(bin),
        Some((program, args)) => {
            let mut cmd = Command::new(program);
            cmd.args(args).arg(bin);
            cmd
        }
    };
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
    (serve_command(checkpoint, grpc_port, free_port(), extra, &[]).spawn().expect("seeq serve starts"), grpc_port)
}

pub struct TestServer {
    pub child: Child,
    pub grpc_port: u16,
    pub metrics_port: u16,
}

/// A server outlives nothing: the test's end (or panic) kills it, so no test leaves processes behind.
impl Drop for TestServer {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

impl TestServer {
    /// Starts `seeq serve` on free loopback ports with `checkpoint` and extra flags, and waits until it
    /// reports SERVING. A port taken between probing and binding (tests run in parallel) means a retry.
    pub async fn start(checkpoint: &Path, extra: &[&str], envs: &[(&str, &str)]) -> Self {
        Self::start_wrapped(checkpoint, extra, envs, &[]).await
    }

    /// [`TestServer::start`] under an open-files limit of `nofile`.
    pub async fn start_with_nofile(checkpoint: &Path, extra: &[&str], nofile: u32) -> Self {
        Self::start_wrapped(checkpoint, extra, &[], &["prlimit", &format!("--nofile={nofile}:{nofile}")]).await
    }

    /// [`TestServer::start`] with the process run through the command prefix `wrapper`.
    pub async fn start_wrapped(checkpoint: &Path, extra: &[&str], envs: &[(&str, &str)], wrapper: &[&str]) -> Self {
        for _ in 0..5 {
            let (grpc_port, metrics_port) = (free_port(), free_port());
            let mut cmd = serve_command(checkpoint, grpc_port, metrics_port, extra, wrapper);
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
                // The health checks' connections end on the server's side a little later: a test that counts
                // connections (or fills the connection cap) starts from none.
                let closed = || self.metric("seeq_connections_open", &[]) == 0.0;
                super::until("the health checks' connections to close", Duration::from_secs(10), closed).await;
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

    /// Peak resident memory of the server process so far, in MiB (VmHWM).
    pub fn peak_rss_mib(&self) -> f64 {
        proc_status_kib(self.child.id(), "VmHWM") / 1024.0
    }

    /// CPU time the server process has used, in seconds.
    pub fn cpu_seconds(&self) -> f64 {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.child.id())).unwrap();
        // Fields after the command name (which is in parentheses): utime and stime are the 12th and 13th.
        let fields: Vec<&str> = stat.rsplit_once(')').unwrap().1.split_whitespace().collect();
        let ticks: f64 = fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap();
        ticks / 100.0 // USER_HZ
    }
}

/// A `VmXxx` line of /proc/<pid>/status, in KiB.
pub fn proc_status_kib(pid: u32, key: &str) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status.lines().find(|l| l.starts_with(&format!("{key}:"))).unwrap_or_else(|| panic!("no {key}"));
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

/// One gRPC call sent by hand over HTTP/2 (h2), for what a tonic client cannot send: arbitrary headers
/// (`grpc-timeout: 0n`), bytes that are not a valid message, bodies that never end.
pub struct RawCall {
    pub response: h2::client::ResponseFuture,
    pub body: h2::SendStream<bytes::Bytes>,
}

/// An HTTP/2 connection to `port` for raw calls.
pub async fn raw_connection(port: u16) -> h2::client::SendRequest<bytes::Bytes> {
    let tcp = tokio::net::TcpStream::connect(("127.0.0.1", port)).await.unwrap();
    let (client, connection) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(async move {
        let _ = connection.await;
    });
    client
}

/// Starts a call of `path` with `headers` on `client`; the body is then the caller's. h2 queues a request
/// beyond the server's stream limit without opening it, and makes the next request on the same handle wait
/// until that one is opened.
pub async fn raw_call_on(
    client: &mut h2::client::SendRequest<bytes::Bytes>,
    port: u16,
    path: &str,
    headers: &[(&str, &str)],
) -> RawCall {
    std::future::poll_fn(|cx| client.poll_ready(cx)).await.unwrap();
    let mut request = http::Request::post(format!("http://127.0.0.1:{port}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers");
    for (k, v) in headers {
        request = request.header(*k, *v);
    }
    let (response, body) = client.send_request(request.body(()).unwrap(), false).unwrap();
    RawCall { response, body }
}

/// [`raw_call_on`] on a connection of its own.
pub async fn raw_call(port: u16, path: &str, headers: &[(&str, &str)]) -> RawCall {
    raw_call_on(&mut raw_connection(port).await, port, path, headers).await
}

/// The grpc-status and grpc-message of a raw call's answer (headers of a trailers-only answer, else trailers).
pub async fn raw_status(response: h2::client::ResponseFuture) -> (i32, String) {
    let response = response.await.unwrap();
    let pick = |h: &http::HeaderMap| {
        let code = h.get("grpc-status")?.to_str().ok()?.parse().ok()?;
        let message = h.get("grpc-message").and_then(|m| m.to_str().ok()).unwrap_or("");
        Some((code, percent_encoding::percent_decode_str(message).decode_utf8_lossy().into_owned()))
    };
    if let Some(found) = pick(response.headers()) {
        return found;
    }
    let mut body = response.into_body();
    while let Some(chunk) = body.data().await {
        let _ = chunk;
    }
    let trailers = body.trailers().await.unwrap().expect("trailers");
    pick(&trailers).expect("grpc-status in the trailers")
}

/// The lines a server wrote on stderr so far (opt-in: [`TestServer::start_capturing_stderr`]); they are also
/// echoed to the test's stderr.
#[derive(Clone, Default)]
pub struct CapturedStderr(std::sync::Arc<std::sync::Mutex<Vec<String>>>);

impl CapturedStderr {
    pub fn lines(&self) -> Vec<String> {
        self.0.lock().unwrap().clone()
    }

    fn read_from(&self, stderr: std::process::ChildStderr) {
        let lines = self.0.clone();
        std::thread::spawn(move || {
            use std::io::BufRead;
            for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
                eprintln!("{line}");
                lines.lock().unwrap().push(line);
            }
        });
    }
}

impl TestServer {
    /// [`TestServer::start`] with the server's stderr captured (every other start inherits it).
    pub async fn start_capturing_stderr(
        checkpoint: &Path,
        extra: &[&str],
        envs: &[(&str, &str)],
    ) -> (Self, CapturedStderr) {
        for _ in 0..5 {
            let (grpc_port, metrics_port) = (free_port(), free_port());
            let mut cmd = serve_command(checkpoint, grpc_port, metrics_port, extra, &[]);
            cmd.stderr(Stdio::piped());
            for (k, v) in envs {
                cmd.env(k, v);
            }
            let mut child = cmd.spawn().expect("seeq serve starts");
            let captured = CapturedStderr::default();
            captured.read_from(child.stderr.take().expect("piped stderr"));
            let mut server = Self { child, grpc_port, metrics_port };
            if server.wait_serving().await {
                return (server, captured);
            }
        }
        panic!("seeq serve did not start after 5 tries");
    }

    /// The health status of `service` ("" for the whole server, "liveness", "seeq.v1.CriticService"); None if
    /// the server cannot be asked.
    pub async fn health_of(&self, service: &str) -> Option<ServingStatus> {
        let channel = Channel::from_shared(self.url()).unwrap().connect().await.ok()?;
        let reply = HealthClient::new(channel).check(HealthCheckRequest { service: service.into() }).await.ok()?;
        ServingStatus::try_from(reply.into_inner().status).ok()
    }
}
