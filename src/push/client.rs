//! The sending side of a push (`seeq.v1.CheckpointService.PushCheckpoint`), with retries.
//!
//! Failures are retried with exponential backoff by the project's [`RetryPolicy`]: an unreachable server, a
//! broken connection, a busy server (ABORTED), a checksum mismatch (the files are hashed again first), a
//! timeout, a server-side error (INTERNAL, e.g. its disk filled while unpacking). A refusal that a retry cannot
//! fix (bad credentials, an incompatible or broken checkpoint, over the size limit, a version that exists) is
//! returned at once. Either way the error is a [`PushError`] inside the `anyhow::Error` (downcast it for the
//! code), and nothing panics.
//!
//! Before uploading, each attempt lists the server's checkpoints: a version already stored with the same
//! sha256 (an earlier attempt whose answer was lost) is not sent again, only activated if needed.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};
use tonic::Code;

pub use seeq_client::RetryPolicy;

use super::archive::{archive_digest, checkpoint_files, write_archive};
use crate::proto::v1::checkpoint_service_client::CheckpointServiceClient;
use crate::proto::v1::{self as pb, push_checkpoint_request::Msg};

/// How to push.
#[derive(Debug, Clone)]
pub struct PushOptions {
    /// Retries after failed attempts.
    pub retry: RetryPolicy,
    /// Longest wait for the TCP (and TLS) connection.
    pub connect_timeout: Duration,
    /// Longest time one attempt (connect, upload, the server's verification) may take; None: no limit.
    pub attempt_timeout: Option<Duration>,
    /// Verify and store the checkpoint without serving it (activate it later with ActivateCheckpoint).
    pub stage_only: bool,
    /// Payload bytes per message; at most the server's 4 MiB.
    pub chunk_bytes: usize,
    /// For `https://` targets: the CA certificate (PEM) to trust; None: the Mozilla (webpki) roots.
    pub tls_ca_pem: Option<Vec<u8>>,
    /// For `https://` targets: the name the server's certificate must carry, when not the target's host.
    pub tls_domain: Option<String>,
}

impl Default for PushOptions {
    /// 6 attempts, waits of about 1, 2, 4, 8, 16 s; 10 s to connect, 2 h per attempt: about half a minute of
    /// retrying against an unreachable server.
    fn default() -> Self {
        Self {
            retry: RetryPolicy {
                retries: 5,
                initial_backoff: Duration::from_secs(1),
                max_backoff: Duration::from_secs(60),
                multiplier: 2.0,
                jitter: 0.2,
            },
            connect_timeout: Duration::from_secs(10),
            attempt_timeout: Some(Duration::from_secs(2 * 3600)),
            stage_only: false,
            chunk_bytes: 1 << 20,
            tls_ca_pem: None,
            tls_domain: None,
        }
    }
}

impl PushOptions {
    /// The defaults, trusting the CA certificate in the PEM file `ca_file` (which turns TLS on for a bare
    /// host:port target too) and expecting the certificate to name `tls_name` instead of the target's host.
    pub fn with_tls_files(ca_file: Option<&Path>, tls_name: Option<&str>) -> anyhow::Result<Self> {
        let tls_ca_pem = match ca_file {
            None => None,
            Some(file) => Some(std::fs::read(file).map_err(|e| anyhow::anyhow!("reading {}: {e}", file.display()))?),
        };
        Ok(Self { tls_ca_pem, tls_domain: tls_name.map(String::from), ..Default::default() })
    }
}

/// What the server answered to a successful push.
#[derive(Debug, Clone, PartialEq)]
pub struct PushReceipt {
    pub version: String,
    /// True when the version is serving now.
    pub activated: bool,
    /// The version it replaced (the server's instant rollback); empty when not activated or unknown.
    pub previous_version: String,
    /// SHA-256 of the payload, 64 lowercase hex digits.
    pub sha256: String,
    /// Payload bytes.
    pub size: u64,
    /// Attempts it took (1 = the first one succeeded).
    pub attempts: u32,
    /// True when the server already had this version with this sha256 (a retry after a lost answer), so
    /// nothing was uploaded.
    pub already_stored: bool,
}

/// A push that did not succeed: every attempt failed, or one was refused for good.
#[derive(Debug, Clone, thiserror::Error)]
#[error("pushing checkpoint {version} to {target} failed after {attempts} attempt(s){}: {message}",
    if *.retryable { " (giving up)" } else { " (not retried)" })]
pub struct PushError {
    pub version: String,
    pub target: String,
    /// Attempts made (0 when the checkpoint was refused locally before any).
    pub attempts: u32,
    /// The gRPC status of the last failure; None for connection and local errors.
    pub code: Option<Code>,
    /// Whether the last failure was of the kind that is retried (so the policy ran out).
    pub retryable: bool,
    /// What the last failure was, as the server or the transport said it.
    pub message: String,
}

/// Whether a failure with this status is worth another attempt.
pub fn is_retryable(code: Code) -> bool {
    matches!(
        code,
        Code::Unavailable
            | Code::DeadlineExceeded
            | Code::Aborted
            | Code::Cancelled
            | Code::Unknown
            | Code::Internal
            | Code::DataLoss
    )
}

/// One failed attempt: what happened, and whether to try again.
struct Failed {
    code: Option<Code>,
    message: String,
    retry: bool,
}

impl Failed {
    fn status(s: &tonic::Status) -> Self {
        Self {
            code: Some(s.code()),
            message: format!("{:?}: {}", s.code(), s.message()),
            retry: is_retryable(s.code()),
        }
    }

    fn retry(message: String) -> Self {
        Self { code: None, message, retry: true }
    }

    fn fatal(message: String) -> Self {
        Self { code: None, message, retry: false }
    }
}

/// Pushes the checkpoint at `dir` to the server at `target` (`host:port`, `http://host:port` or
/// `https://host:port`; a bare host:port is TLS when `options` has a CA) as `version`, with the admin token, retrying by `options.retry`; unless
/// `options.stage_only`, the server activates it once verified. Never panics; see [`PushError`] for what a
/// failure carries.
pub async fn push_checkpoint(
    target: &str,
    admin_token: &str,
    dir: &Path,
    version: &str,
    options: &PushOptions,
) -> anyhow::Result<PushReceipt> {
    let error = |attempts, failed: Failed| PushError {
        version: version.to_string(),
        target: target.to_string(),
        attempts,
        code: failed.code,
        retryable: failed.retry,
        message: failed.message,
    };
    let local = |message: String| anyhow::Error::new(error(0, Failed::fatal(message)));
    super::validate_version(version).map_err(local)?;
    let auth = bearer(admin_token).map_err(local)?;
    let files = checkpoint_files(dir).map_err(|e| local(format!("{e:#}")))?;
    let started = Instant::now();
    let mut digest: Option<(String, u64)> = None;
    let mut attempt = 0;
    loop {
        attempt += 1;
        let push = Attempt { target, auth: &auth, version, files: &files, options };
        let outcome = async {
            if digest.is_none() {
                let files = files.clone();
                let computed = tokio::task::spawn_blocking(move || archive_digest(&files))
                    .await
                    .map_err(|e| Failed::fatal(format!("hashing the checkpoint panicked: {e}")))?
                    .map_err(|e| Failed::retry(format!("reading the checkpoint in {}: {e}", dir.display())))?;
                digest = Some(computed);
            }
            let (sha256, size) = digest.clone().unwrap_or_default();
            match options.attempt_timeout {
                Some(limit) => tokio::time::timeout(limit, push.run(&sha256, size))
                    .await
                    .unwrap_or_else(|_| Err(Failed::retry(format!("the attempt timed out after {limit:?}")))),
                None => push.run(&sha256, size).await,
            }
        }
        .await;
        let failed = match outcome {
            Ok(mut receipt) => {
                receipt.attempts = attempt;
                tracing::info!(version, target, attempt, elapsed = ?started.elapsed(), activated = receipt.activated,
                    "checkpoint pushed");
                return Ok(receipt);
            }
            Err(failed) => failed,
        };
        if !failed.retry || attempt > options.retry.retries {
            tracing::warn!(version, target, attempt, error = %failed.message, "checkpoint push failed");
            return Err(error(attempt, failed).into());
        }
        if failed.code == Some(Code::DataLoss) {
            digest = None; // the files may have changed under us: hash them again
        }
        let wait = options.retry.delay(attempt - 1);
        tracing::warn!(version, target, attempt, ?wait, error = %failed.message, "checkpoint push failed; retrying");
        tokio::time::sleep(wait).await;
    }
}

/// Connects to the CheckpointService at `target` with `options`' timeouts and TLS settings.
async fn connect(target: &str, options: &PushOptions) -> Result<CheckpointServiceClient<Channel>, Failed> {
    // With a CA to trust, a bare host:port means TLS.
    let url = match (target.contains("://"), options.tls_ca_pem.is_some()) {
        (true, _) => target.to_string(),
        (false, true) => format!("https://{target}"),
        (false, false) => format!("http://{target}"),
    };
    let mut endpoint = Channel::from_shared(url.clone())
        .map_err(|e| Failed::fatal(format!("bad target {url:?}: {e}")))?
        .connect_timeout(options.connect_timeout)
        .tcp_nodelay(true);
    if url.starts_with("https://") {
        let mut tls = match &options.tls_ca_pem {
            Some(pem) => ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem)),
            None => ClientTlsConfig::new().with_webpki_roots(),
        };
        if let Some(domain) = &options.tls_domain {
            tls = tls.domain_name(domain);
        }
        endpoint = endpoint.tls_config(tls).map_err(|e| Failed::fatal(format!("TLS settings: {e}")))?;
    }
    let limit = options.connect_timeout.saturating_mul(2);
    let channel = tokio::time::timeout(limit, endpoint.connect())
        .await
        .map_err(|_| Failed::retry(format!("connecting to {url}: no connection within {limit:?}")))?
        .map_err(|e| Failed::retry(format!("connecting to {url}: {}", error_chain(&e))))?;
    Ok(CheckpointServiceClient::new(channel)
        .max_decoding_message_size(16 << 20)
        .max_encoding_message_size(options.chunk_bytes.max(1) + (64 << 10)))
}

fn bearer(admin_token: &str) -> Result<tonic::metadata::MetadataValue<tonic::metadata::Ascii>, String> {
    format!("Bearer {admin_token}")
        .parse()
        .map_err(|_| "the admin token has characters that cannot go in gRPC metadata".to_string())
}

/// A connection to a server's CheckpointService as its admin, for listing and activating versions (pushes go
/// through [`push_checkpoint`], which retries). Calls are made once; their errors are the server's statuses.
pub struct AdminClient {
    client: CheckpointServiceClient<Channel>,
    auth: tonic::metadata::MetadataValue<tonic::metadata::Ascii>,
}

impl AdminClient {
    /// Connects to `target` (`host:port`, `http://host:port` or `https://host:port`) with `options`' connect
    /// timeout and TLS settings.
    pub async fn connect(target: &str, admin_token: &str, options: &PushOptions) -> anyhow::Result<Self> {
        let auth = bearer(admin_token).map_err(anyhow::Error::msg)?;
        let client = connect(target, options).await.map_err(|f| anyhow::anyhow!(f.message))?;
        Ok(Self { client, auth })
    }

    fn request<T>(&self, message: T) -> tonic::Request<T> {
        let mut request = tonic::Request::new(message);
        request.metadata_mut().insert("authorization", self.auth.clone());
        request
    }

    pub async fn list(&mut self) -> Result<pb::ListCheckpointsResponse, tonic::Status> {
        let request = self.request(pb::ListCheckpointsRequest {});
        Ok(self.client.list_checkpoints(request).await?.into_inner())
    }

    pub async fn activate(&mut self, version: &str) -> Result<pb::ActivateCheckpointResponse, tonic::Status> {
        let request = self.request(pb::ActivateCheckpointRequest { version: version.into() });
        Ok(self.client.activate_checkpoint(request).await?.into_inner())
    }
}

struct Attempt<'a> {
    target: &'a str,
    auth: &'a tonic::metadata::MetadataValue<tonic::metadata::Ascii>,
    version: &'a str,
    files: &'a [(String, PathBuf)],
    options: &'a PushOptions,
}

impl Attempt<'_> {
    fn request<T>(&self, message: T) -> tonic::Request<T> {
        let mut request = tonic::Request::new(message);
        request.metadata_mut().insert("authorization", self.auth.clone());
        request
    }

    async fn run(&self, sha256: &str, size: u64) -> Result<PushReceipt, Failed> {
        let mut client = connect(self.target, self.options).await?;
        let receipt = |activated, previous_version, already_stored| PushReceipt {
            version: self.version.to_string(),
            activated,
            previous_version,
            sha256: sha256.to_string(),
            size,
            attempts: 0,
            already_stored,
        };
        // A version the server already has: done if it is this payload, refused otherwise.
        let listed = client
            .list_checkpoints(self.request(pb::ListCheckpointsRequest {}))
            .await
            .map_err(|s| Failed::status(&s))?
            .into_inner();
        if let Some(known) = listed.checkpoints.iter().find(|c| c.version == self.version) {
            if !known.stored || known.sha256 != sha256 {
                return Err(Failed {
                    code: Some(Code::AlreadyExists),
                    message: format!(
                        "AlreadyExists: the server already has version {} with other contents (sha256 {:?}, ours \
                         {sha256}); versions are immutable, push under a new one",
                        self.version, known.sha256
                    ),
                    retry: false,
                });
            }
            if self.options.stage_only || known.active {
                return Ok(receipt(known.active, String::new(), true));
            }
            let reply = client
                .activate_checkpoint(self.request(pb::ActivateCheckpointRequest { version: self.version.into() }))
                .await
                .map_err(|s| Failed::status(&s))?
                .into_inner();
            return Ok(receipt(true, reply.previous_version, true));
        }

        let header = pb::PushHeader {
            version: self.version.to_string(),
            sha256: sha256.to_string(),
            size,
            stage_only: self.options.stage_only,
        };
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tx.try_send(pb::PushCheckpointRequest { msg: Some(Msg::Header(header)) })
            .map_err(|e| Failed::fatal(format!("queueing the header: {e}")))?;
        let files = self.files.to_vec();
        let chunk = self.options.chunk_bytes.clamp(1, super::MAX_CHUNK_BYTES);
        let producer = tokio::task::spawn_blocking(move || {
            let mut sender = ChunkSender { tx, buf: Vec::with_capacity(chunk), chunk };
            write_archive(&files, &mut sender)?;
            sender.send()
        });
        let answer = client.push_checkpoint(self.request(ReceiverStream::new(rx))).await;
        // The producer ends once the stream is dropped (send fails); do not wait on it forever regardless.
        let produced = tokio::time::timeout(Duration::from_secs(10), producer).await;
        let local_error = match produced {
            Ok(Ok(Err(e))) if e.kind() != std::io::ErrorKind::BrokenPipe => Some(e),
            _ => None,
        };
        match answer {
            Ok(reply) => {
                let reply = reply.into_inner();
                Ok(receipt(reply.activated, reply.previous_version, false))
            }
            Err(status) => match local_error {
                Some(e) => Err(Failed::retry(format!("reading the checkpoint while sending it: {e}"))),
                None => Err(Failed::status(&status)),
            },
        }
    }
}

/// An `io::Write` that cuts the payload into chunk messages for the upload stream.
struct ChunkSender {
    tx: tokio::sync::mpsc::Sender<pb::PushCheckpointRequest>,
    buf: Vec<u8>,
    chunk: usize,
}

impl ChunkSender {
    fn send(&mut self) -> std::io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let bytes = std::mem::replace(&mut self.buf, Vec::with_capacity(self.chunk));
        self.tx
            .blocking_send(pb::PushCheckpointRequest { msg: Some(Msg::Chunk(bytes)) })
            .map_err(|_| std::io::Error::new(std::io::ErrorKind::BrokenPipe, "the server stopped reading the upload"))
    }
}

impl Write for ChunkSender {
    fn write(&mut self, data: &[u8]) -> std::io::Result<usize> {
        let take = data.len().min(self.chunk - self.buf.len());
        self.buf.extend_from_slice(&data[..take]);
        if self.buf.len() >= self.chunk {
            self.send()?;
        }
        Ok(take)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        out.push_str(": ");
        out.push_str(&s.to_string());
        source = s.source();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_transient_failures_are_retried() {
        for code in [Code::Unavailable, Code::Aborted, Code::DataLoss, Code::DeadlineExceeded, Code::Cancelled] {
            assert!(is_retryable(code), "{code:?}");
        }
        for code in [
            Code::Unauthenticated,
            Code::PermissionDenied,
            Code::InvalidArgument,
            Code::FailedPrecondition,
            Code::ResourceExhausted,
            Code::AlreadyExists,
            Code::NotFound,
            Code::Unimplemented,
        ] {
            assert!(!is_retryable(code), "{code:?}");
        }
    }

    fn fixture() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/parity/checkpoint")
    }

    #[test]
    fn chunks_are_cut_at_the_chunk_size() {
        let (tx, mut rx) = tokio::sync::mpsc::channel(16);
        let mut sender = ChunkSender { tx, buf: Vec::new(), chunk: 4 };
        sender.write_all(b"0123456789").unwrap();
        sender.send().unwrap();
        drop(sender);
        let mut sizes = Vec::new();
        while let Ok(m) = rx.try_recv() {
            let Some(Msg::Chunk(bytes)) = m.msg else { panic!("a chunk") };
            sizes.push(bytes.len());
        }
        assert_eq!(sizes, [4, 4, 2]);
    }

    #[test]
    fn bad_versions_are_refused_before_any_attempt() {
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        let err = runtime
            .block_on(push_checkpoint("127.0.0.1:1", "t", &fixture(), "../up", &PushOptions::default()))
            .unwrap_err();
        let push = err.downcast_ref::<PushError>().unwrap();
        assert_eq!((push.attempts, push.retryable), (0, false));
        assert!(push.message.contains("not allowed"), "{err}");
    }
}
