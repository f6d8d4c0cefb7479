//! `seeq serve` configuration. Every field is a TOML key in the `--config` file, a CLI flag and an env var;
//! precedence is CLI > env > file > default. The field list below is the single source of all four.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use crate::engine::EngineConfig;
use crate::load::{DeviceSpec, Precision};

/// Options that can come from a TOML file, the environment and the command line.
pub trait Layered: Sized + Default + serde::de::DeserializeOwned {
    type Resolved;
    /// Values set in `self` win over `lower`'s.
    fn over(self, lower: Self) -> Self;
    /// Fills what is still unset with the defaults.
    fn resolve(self) -> Self::Resolved;
}

/// Layers CLI/env `args` over the optional TOML `file`, then the defaults.
pub fn load_layered<A: Layered>(args: A, file: Option<&Path>) -> anyhow::Result<A::Resolved> {
    let from_file = match file {
        Some(path) => {
            let text =
                std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("reading config {}: {e}", path.display()))?;
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?
        }
        None => A::default(),
    };
    Ok(args.over(from_file).resolve())
}

/// Declares an options struct whose fields are all optional (`$args`: clap flags with env vars, and TOML
/// keys) and the resolved struct (`$resolved`), from one field list: fields with a default resolve to it, fields
/// after `optional` resolve to an `Option` (None when unset; an empty value, e.g. `tls_cert = ""`, also means
/// unset). A defaulted field may add clap settings with `#[arg(...)]` after its docs (a bool flag that needs no
/// value: `#[arg(num_args = 0..=1, default_missing_value = "true")]`).
macro_rules! layered_config {
    ($args:ident => $resolved:ident {
        $( $(#[doc = $doc:literal])* $(#[arg($($arg:tt)*)])? $name:ident : $ty:ty = $default:expr, $env:literal; )*
    } optional {
        $( $(#[doc = $odoc:literal])* $oname:ident : $oty:ty, $oenv:literal; )*
    }) => {
        #[derive(Debug, Clone, Default, clap::Args, serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        pub struct $args {
            $( $(#[doc = $doc])* #[arg(long, env = $env $(, $($arg)*)?)] pub $name: Option<$ty>, )*
            $( $(#[doc = $odoc])* #[arg(long, env = $oenv)]
               #[serde(default, deserialize_with = "crate::config::empty_as_none")] pub $oname: Option<$oty>, )*
        }

        #[derive(Debug, Clone, PartialEq, serde::Serialize)]
        pub struct $resolved {
            $( $(#[doc = $doc])* pub $name: $ty, )*
            $( $(#[doc = $odoc])* pub $oname: Option<$oty>, )*
        }

        impl $crate::config::Layered for $args {
            type Resolved = $resolved;
            fn over(self, lower: Self) -> Self {
                Self { $( $name: self.$name.or(lower.$name), )* $( $oname: self.$oname.or(lower.$oname), )* }
            }
            fn resolve(self) -> $resolved {
                let defaults = $resolved::default();
                $resolved {
                    $( $name: self.$name.unwrap_or(defaults.$name), )*
                    $( $oname: self.$oname.filter(|v| !$crate::config::IsEmpty::is_empty(v)), )*
                }
            }
        }

        impl Default for $resolved {
            fn default() -> Self {
                Self { $( $name: $default, )* $( $oname: None, )* }
            }
        }
    };
}
pub(crate) use layered_config;

/// Values whose empty form means "unset" in a config file, a flag or an env var.
pub trait IsEmpty {
    fn is_empty(&self) -> bool;
}

impl IsEmpty for PathBuf {
    fn is_empty(&self) -> bool {
        self.as_os_str().is_empty()
    }
}

impl IsEmpty for String {
    fn is_empty(&self) -> bool {
        str::is_empty(self)
    }
}

/// TOML: a missing key or an empty string is None.
pub fn empty_as_none<'de, D, T>(d: D) -> Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::Deserialize<'de> + IsEmpty,
{
    Ok(<Option<T> as serde::Deserialize>::deserialize(d)?.filter(|v| !v.is_empty()))
}

/// Which checkpoint `serve` loads at start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StartupCheckpoint {
    /// The version last activated in the checkpoint store, if any (a restart keeps what was rolled out).
    #[default]
    Active,
    /// `checkpoint` (or the demo), whatever the store says.
    Configured,
}

layered_config! { ServeArgs => ServeConfig {
    /// gRPC listen address.
    grpc_addr: SocketAddr = "0.0.0.0:50051".parse().unwrap(), "SEEQ_GRPC_ADDR";
    /// Prometheus metrics listen address (GET /metrics).
    metrics_addr: SocketAddr = "0.0.0.0:9464".parse().unwrap(), "SEEQ_METRICS_ADDR";
    /// cpu, cuda or cuda:N.
    device: DeviceSpec = DeviceSpec::Cpu, "SEEQ_DEVICE";
    /// Weight precision: f32, f16 or bf16 (bf16 needs CUDA).
    dtype: Precision = Precision::F32, "SEEQ_DTYPE";
    /// Most requests in one forward pass (1 disables batching).
    max_batch_size: usize = EngineConfig::default().max_batch_size, "SEEQ_MAX_BATCH_SIZE";
    /// Most tokens (prefixes + candidate suffixes) in one forward pass.
    max_batch_tokens: usize = EngineConfig::default().max_batch_tokens, "SEEQ_MAX_BATCH_TOKENS";
    /// How long the first request of a batch waits for others, in milliseconds.
    max_batch_delay_ms: u64 = EngineConfig::default().max_batch_delay.as_millis() as u64, "SEEQ_MAX_BATCH_DELAY_MS";
    /// Requests waiting beyond this get RESOURCE_EXHAUSTED at once.
    max_queue: usize = EngineConfig::default().max_queue, "SEEQ_MAX_QUEUE";
    /// Most candidates per ScoreCandidates call.
    max_candidates: usize = crate::preprocess::DEFAULT_MAX_CANDIDATES, "SEEQ_MAX_CANDIDATES";
    /// Largest request accepted, in bytes (INVALID_ARGUMENT above it).
    max_request_bytes: usize = 16 << 20, "SEEQ_MAX_REQUEST_BYTES";
    /// Largest checkpoint payload PushCheckpoint accepts, in bytes (RESOURCE_EXHAUSTED above it).
    max_checkpoint_bytes: u64 = 32 << 30, "SEEQ_MAX_CHECKPOINT_BYTES";
    /// A push's whole upload must arrive within this many seconds (DEADLINE_EXCEEDED after).
    upload_timeout_s: u64 = 7200, "SEEQ_UPLOAD_TIMEOUT_S";
    /// A pushed checkpoint's verification (load and warm-up included) must finish within this many seconds.
    verify_timeout_s: u64 = 900, "SEEQ_VERIFY_TIMEOUT_S";
    /// Longest wait for in-flight requests on SIGTERM/SIGINT, in seconds.
    drain_timeout_s: u64 = 30, "SEEQ_DRAIN_TIMEOUT_S";
    /// What a start serves: `active`, the version last activated in the checkpoint store (with the checkpoint
    /// service on), else `checkpoint`; `configured`, always `checkpoint`.
    startup_checkpoint: StartupCheckpoint = StartupCheckpoint::Active, "SEEQ_STARTUP_CHECKPOINT";
    /// With the checkpoint service on: every this many seconds, follow the store's activated version (replicas
    /// sharing one store converge on what any of them activated); 0 = never.
    store_poll_s: u64 = 5, "SEEQ_STORE_POLL_S";
    /// A critic call (ScoreCandidates, DecodeSubtask, GetModelInfo) must be received and answered within this
    /// many seconds, whatever its own deadline (cuts bodies that never end).
    request_timeout_s: u64 = 30, "SEEQ_REQUEST_TIMEOUT_S";
    /// Most concurrent calls (HTTP/2 streams) on one connection.
    max_concurrent_streams: u32 = 64, "SEEQ_MAX_CONCURRENT_STREAMS";
    /// Most open connections (lowered to fit the open-files limit); more are accepted and closed at once.
    max_connections: usize = 1024, "SEEQ_MAX_CONNECTIONS";
    /// A connection with no call in progress for this many seconds is closed.
    idle_timeout_s: u64 = 120, "SEEQ_IDLE_TIMEOUT_S";
    /// Connections are asked to reconnect (HTTP/2 GOAWAY) after this many seconds, so that clients spread over
    /// replicas that joined since; 0 = never.
    max_connection_age_s: u64 = 300, "SEEQ_MAX_CONNECTION_AGE_S";
    /// Calls in progress at a connection's max age get this many seconds to finish (long checkpoint uploads
    /// included) before it is closed.
    max_connection_age_grace_s: u64 = 3600, "SEEQ_MAX_CONNECTION_AGE_GRACE_S";
    /// HTTP/2 keepalive: ping an idle connection every this many seconds (0 = off)...
    http2_keepalive_interval_s: u64 = 30, "SEEQ_HTTP2_KEEPALIVE_INTERVAL_S";
    /// ...and close it when the ping is not answered within this many seconds.
    http2_keepalive_timeout_s: u64 = 10, "SEEQ_HTTP2_KEEPALIVE_TIMEOUT_S";
    /// Largest image accepted, in pixels (width x height), checked from its header before it is decoded.
    max_image_pixels: u64 = crate::preprocess::DEFAULT_MAX_IMAGE_PIXELS, "SEEQ_MAX_IMAGE_PIXELS";
    /// Most requests preprocessed (images decoded) at once; 0 = the number of CPU cores.
    max_concurrent_preprocess: usize = 0, "SEEQ_MAX_CONCURRENT_PREPROCESS";
    /// Level of the one log event per critic call (target `seeq::request`): off, error, warn, info, debug or
    /// trace. It is shown when RUST_LOG lets that level through for that target.
    request_log_level: RequestLogLevel = RequestLogLevel::Debug, "SEEQ_REQUEST_LOG_LEVEL";
    /// Readiness goes NOT_SERVING when the backend has run one batch for longer than this many seconds (it
    /// comes back when the batch ends); 0 = no stall check. A dead backend thread is always detected.
    watchdog_stall_s: u64 = 60, "SEEQ_WATCHDOG_STALL_S";
    /// The built-in critic served when no checkpoint is given: `demo` (random weights with SeeQ-3B's input
    /// shapes, what clients of the real model can be tested against) or `sim` (the trained critic of `seeq sim`'s
    /// task: 32x32 cameras, 10-step chunks).
    builtin: crate::demo::Builtin = crate::demo::Builtin::Demo, "SEEQ_BUILTIN";
} optional {
    /// Checkpoint directory or hub repo id; unset = the built-in critic (`builtin`).
    checkpoint: String, "SEEQ_CHECKPOINT";
    /// File of robot bearer tokens, one per line ('#' comments). Unset (and no SEEQ_ROBOT_TOKENS): no auth.
    robot_tokens_file: PathBuf, "SEEQ_ROBOT_TOKENS_FILE";
    /// File with the admin token(s) guarding seeq.v1.CheckpointService (checkpoint push, list, activate), one
    /// per line ('#' comments), each at least 16 characters. Unset: that service refuses every call.
    admin_token_file: PathBuf, "SEEQ_ADMIN_TOKEN_FILE";
    /// Where pushed checkpoints are staged and kept (one directory per version); unset = the system temp dir's
    /// seeq-checkpoints.
    checkpoint_store: PathBuf, "SEEQ_CHECKPOINT_STORE";
    /// TLS certificate chain (PEM). Set with tls_key to serve gRPC over TLS.
    tls_cert: PathBuf, "SEEQ_TLS_CERT";
    /// TLS private key (PEM).
    tls_key: PathBuf, "SEEQ_TLS_KEY";
    /// OpenTelemetry collector (OTLP/gRPC, `http://host:4317`; `https://` for TLS): one trace per call, with
    /// spans for its preprocessing, queue wait and the prefix, decode and suffix passes. Unset: no traces.
    otlp_endpoint: String, "SEEQ_OTLP_ENDPOINT";
}}

/// The level of the per-request log event, or off.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RequestLogLevel {
    Off,
    Error,
    Warn,
    Info,
    Debug,
    Trace,
}

/// Env var holding robot tokens directly (comma-separated), as an alternative to robot_tokens_file.
pub const ROBOT_TOKENS_ENV: &str = "SEEQ_ROBOT_TOKENS";

impl ServeConfig {
    pub fn request_limits(&self) -> crate::preprocess::RequestLimits {
        crate::preprocess::RequestLimits {
            max_candidates: self.max_candidates,
            max_image_pixels: self.max_image_pixels,
        }
    }

    pub fn engine(&self) -> EngineConfig {
        EngineConfig {
            max_batch_size: self.max_batch_size.max(1),
            max_batch_tokens: self.max_batch_tokens,
            max_batch_delay: std::time::Duration::from_millis(self.max_batch_delay_ms),
            max_queue: self.max_queue.max(1),
        }
    }

    /// The checkpoint store directory (checkpoint_store, or <temp dir>/seeq-checkpoints when unset).
    pub fn checkpoint_store_dir(&self) -> PathBuf {
        self.checkpoint_store.clone().unwrap_or_else(|| std::env::temp_dir().join("seeq-checkpoints"))
    }

    /// The TLS certificate and key, when both are set.
    pub fn tls(&self) -> Option<(&Path, &Path)> {
        Some((self.tls_cert.as_deref()?, self.tls_key.as_deref()?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_config_file_documents_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/seeq.toml");
        let from_file = load_layered(ServeArgs::default(), Some(&path)).unwrap();
        assert_eq!(from_file, ServeConfig::default());
    }

    #[test]
    fn cli_beats_file_beats_default() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("seeq.toml");
        std::fs::write(&file, "max_batch_size = 4\nmax_queue = 7\n").unwrap();
        let cli = ServeArgs { max_batch_size: Some(2), ..Default::default() };
        let cfg = load_layered(cli, Some(&file)).unwrap();
        assert_eq!((cfg.max_batch_size, cfg.max_queue, cfg.max_candidates), (2, 7, 64));
    }

    #[test]
    fn unknown_keys_in_the_file_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("seeq.toml");
        std::fs::write(&file, "max_batch_szie = 4\n").unwrap();
        let err = load_layered(ServeArgs::default(), Some(&file)).unwrap_err().to_string();
        assert!(err.contains("max_batch_szie"), "{err}");
    }
}
