//! `seeq.v1.CheckpointService`: checkpoint push, list and activate, for the holder of the admin token.
//!
//! A push is staged in `<store>/.staging/<version>.<nonce>/` while it streams in (hashed and counted on the
//! way), then checked in this order, the first failure answering the trainer and leaving the serving model
//! untouched: size and sha256 of the payload (DATA_LOSS), the archive (plain files only), the checkpoint's
//! files and config.json, compatibility with the serving model (cameras, action_dim, action_horizon, image
//! size, architecture), every tensor of the serving model's manifest present in the safetensors headers with
//! its shape (shards included, truncated files caught), a full load on the serving device and dtype, and a
//! warm-up forward pass with finite Q-values (all FAILED_PRECONDITION). Only then is the checkpoint moved to
//! `<store>/<version>/` (one rename) and swapped into the [`ModelSlot`]; jobs already queued hold their own
//! `Arc` of the old model and finish on it. The model it replaces stays in memory for an instant rollback.
//!
//! One push or activation at a time: a second one is answered ABORTED. Once the last byte is in, the
//! verification runs to its end on its own task, even if the client goes away; an upload interrupted before
//! that is dropped with its staging directory. The status codes are documented in `checkpoint.proto`.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{SystemTime, UNIX_EPOCH};

use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;
use tonic::service::interceptor::InterceptedService;
use tonic::{Code, Request, Response, Status, Streaming};

use super::auth::{Role, Tokens};
use super::metrics::RpcTimer;
use super::status::Failure;
use crate::checkpoint::{LoadedCritic, Precision};
use crate::config::ServeConfig;
use crate::engine::{ModelSlot, ServedModel};
use crate::model::manifest::expected_tensors;
use crate::model::{CheckpointConfig, CheckpointFiles, TensorPrefixes};
use crate::proto::v1::checkpoint_service_server::{CheckpointService, CheckpointServiceServer};
use crate::proto::v1::push_checkpoint_request::Msg;
use crate::proto::v1::{self as pb};

/// Written into a stored version's directory once it is verified: what was pushed, and when.
pub const MARKER_FILE: &str = "seeq-push.json";
/// Staging area, inside the store so that the final move is one rename on one file system.
pub const STAGING_DIR: &str = ".staging";
/// Largest chunk message the service decodes.
pub const MAX_CHUNK_BYTES: usize = 4 << 20;
/// Shortest admin token accepted.
pub const MIN_ADMIN_TOKEN_LEN: usize = 16;
/// Longest version name.
pub const MAX_VERSION_LEN: usize = 128;
/// A push that sends nothing for this long is abandoned (DEADLINE_EXCEEDED), so that a stalled trainer
/// cannot hold the one push slot forever.
pub const UPLOAD_IDLE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(60);

/// Reads the admin tokens of `path` (one per line, '#' comments): at least one, each of at least
/// [`MIN_ADMIN_TOKEN_LEN`] characters.
pub fn read_admin_tokens(path: &Path) -> anyhow::Result<Vec<String>> {
    let tokens = super::auth::read_token_file(path)?;
    if tokens.is_empty() {
        anyhow::bail!("admin token file {} has no token", path.display());
    }
    if let Some(short) = tokens.iter().find(|t| t.chars().count() < MIN_ADMIN_TOKEN_LEN) {
        anyhow::bail!(
            "admin token file {}: a token of {} characters; admin tokens need at least {MIN_ADMIN_TOKEN_LEN}",
            path.display(),
            short.chars().count()
        );
    }
    Ok(tokens)
}

/// Checks that `version` can name a stored checkpoint: 1 to [`MAX_VERSION_LEN`] characters of
/// `[A-Za-z0-9._+-]`, not starting with '.' (so never "", ".", ".." nor a path).
pub fn validate_version(version: &str) -> Result<(), String> {
    if version.is_empty() {
        return Err("version: must not be empty".into());
    }
    if version.len() > MAX_VERSION_LEN {
        return Err(format!("version: {} characters, the limit is {MAX_VERSION_LEN}", version.len()));
    }
    if let Some(c) = version.chars().find(|c| !(c.is_ascii_alphanumeric() || "._+-".contains(*c))) {
        return Err(format!("version {version:?}: the character {c:?} is not allowed (only A-Z a-z 0-9 . _ + -)"));
    }
    if version.starts_with('.') {
        return Err(format!("version {version:?}: must not start with '.'"));
    }
    Ok(())
}

/// The admin-role gate in front of the service. With no admin token configured it refuses every call.
#[derive(Clone)]
pub struct AdminAuth {
    tokens: Tokens,
    configured: bool,
}

impl AdminAuth {
    pub fn new(robot: &[String], admin: &[String]) -> Self {
        Self { tokens: Tokens::new(robot, admin), configured: !admin.is_empty() }
    }

    pub fn check<T>(&self, request: &Request<T>) -> Result<(), Status> {
        if !self.configured {
            return Err(match request.metadata().get("authorization") {
                None => Status::unauthenticated(
                    "missing credentials: send metadata `authorization: Bearer <admin token>` (and note that this \
                     server has no admin token: start it with --admin-token-file)",
                ),
                Some(_) => Status::permission_denied(
                    "the checkpoint service is disabled: this server was started without --admin-token-file",
                ),
            });
        }
        self.tokens.check(request, Role::Admin)
    }
}

impl tonic::service::Interceptor for AdminAuth {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        self.check(&request).map(|()| request)
    }
}

/// What the service needs from the serve config.
#[derive(Debug, Clone)]
pub struct AdminConfig {
    pub store: PathBuf,
    pub max_checkpoint_bytes: u64,
    pub max_candidates: usize,
    pub dtype: Precision,
}

impl AdminConfig {
    pub fn from_serve(config: &ServeConfig) -> Self {
        Self {
            store: config.checkpoint_store_dir(),
            max_checkpoint_bytes: config.max_checkpoint_bytes,
            max_candidates: config.max_candidates,
            dtype: config.dtype,
        }
    }
}

/// The service, behind its admin gate. With admin tokens, the store is created and its leftover staging
/// directories (an earlier process's interrupted pushes) are removed.
pub fn service(
    config: AdminConfig,
    slot: Arc<ModelSlot>,
    robot: &[String],
    admin: &[String],
) -> anyhow::Result<InterceptedService<CheckpointServiceServer<CheckpointApi>, AdminAuth>> {
    let auth = AdminAuth::new(robot, admin);
    if auth.configured {
        let staging = config.store.join(STAGING_DIR);
        if staging.exists() {
            std::fs::remove_dir_all(&staging)
                .map_err(|e| anyhow::anyhow!("clearing the staging directory {}: {e}", staging.display()))?;
        }
        std::fs::create_dir_all(&staging)
            .map_err(|e| anyhow::anyhow!("creating the checkpoint store {}: {e}", config.store.display()))?;
    }
    let api = CheckpointApi::new(config, slot);
    // Chunks of up to MAX_CHUNK_BYTES plus framing.
    let server = CheckpointServiceServer::new(api).max_decoding_message_size(MAX_CHUNK_BYTES + (64 << 10));
    Ok(InterceptedService::new(server, auth))
}

/// What a stored version's [`MARKER_FILE`] says.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct PushRecord {
    version: String,
    sha256: String,
    size: u64,
    pushed_unix_ms: i64,
}

#[derive(Default)]
struct State {
    /// The model the active one replaced: ActivateCheckpoint's instant rollback.
    previous: Option<Arc<ServedModel>>,
    /// Where every version served so far can be reloaded from (a store directory, or the start-up
    /// checkpoint's directory or hub id).
    sources: BTreeMap<String, String>,
}

struct Inner {
    config: AdminConfig,
    slot: Arc<ModelSlot>,
    state: Mutex<State>,
    /// What is being pushed or activated now, if anything.
    busy: Mutex<Option<String>>,
}

/// Clears [`Inner::busy`] when the push or activation ends, however it ends.
struct BusyGuard(Arc<Inner>);

impl Drop for BusyGuard {
    fn drop(&mut self) {
        *self.0.busy.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }
}

/// A push's staging directory, removed when dropped (the verified checkpoint has been moved out by then).
struct Staging {
    root: PathBuf,
}

impl Staging {
    fn create(store: &Path, version: &str) -> std::io::Result<Self> {
        let root = store.join(STAGING_DIR).join(format!("{version}.{:016x}", rand::random::<u64>()));
        std::fs::create_dir_all(&root)?;
        Ok(Self { root })
    }

    fn payload(&self) -> PathBuf {
        self.root.join("payload.tar")
    }

    fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint")
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if let Err(e) = std::fs::remove_dir_all(&self.root) {
            if e.kind() != std::io::ErrorKind::NotFound {
                tracing::warn!(dir = %self.root.display(), error = %e, "could not remove a staging directory");
            }
        }
    }
}

fn invalid(message: impl Into<String>) -> Failure {
    Failure::invalid(message)
}

fn data_loss(message: impl Into<String>) -> Failure {
    Failure::new(Code::DataLoss, "data_loss", message)
}

fn failed(message: impl Into<String>) -> Failure {
    Failure::new(Code::FailedPrecondition, "verification_failed", message)
}

fn incompatible(message: impl Into<String>) -> Failure {
    Failure::new(Code::FailedPrecondition, "incompatible", message)
}

fn internal(message: impl Into<String>) -> Failure {
    Failure::new(Code::Internal, "internal", message)
}

fn io_failure(what: &str, e: std::io::Error) -> Failure {
    internal(format!("{what}: {e}"))
}

fn now_unix_ms() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The header's sha256, lowercased; 64 hex digits.
fn parse_sha256(s: &str) -> Result<String, String> {
    if s.len() != 64 || !s.chars().all(|c| c.is_ascii_hexdigit()) {
        return Err(format!("header.sha256: must be 64 hex digits, got {:?}", s.chars().take(80).collect::<String>()));
    }
    Ok(s.to_ascii_lowercase())
}

/// Unpacks the payload archive into `dest`: regular files with plain names only (a leading "./" and a "."
/// directory entry, as `tar -C dir .` writes them, are accepted). Returns the file names.
fn unpack(archive: &Path, dest: &Path) -> Result<Vec<String>, String> {
    let file = std::fs::File::open(archive).map_err(|e| format!("opening the payload: {e}"))?;
    let mut archive = tar::Archive::new(std::io::BufReader::new(file));
    let mut names = Vec::new();
    let mut seen = HashSet::new();
    let entries = archive.entries().map_err(|e| format!("the payload is not a tar archive: {e}"))?;
    for entry in entries {
        let mut entry = entry.map_err(|e| format!("the payload is not a valid tar archive: {e}"))?;
        let kind = entry.header().entry_type();
        let raw = entry.path().map_err(|e| format!("archive entry with an unreadable name: {e}"))?;
        let raw = raw.to_string_lossy().into_owned();
        let name = raw.strip_prefix("./").unwrap_or(&raw).trim_end_matches('/');
        if kind.is_pax_global_extensions() || (kind.is_dir() && (name.is_empty() || name == ".")) {
            continue;
        }
        if !kind.is_file() {
            return Err(format!("archive entry {raw:?} is not a regular file (type {kind:?}); send plain files only"));
        }
        validate_file_name(name).map_err(|m| format!("archive entry {raw:?}: {m}"))?;
        if !seen.insert(name.to_string()) {
            return Err(format!("archive has {name:?} twice"));
        }
        let mut out = std::fs::File::create_new(dest.join(name)).map_err(|e| format!("writing {name}: {e}"))?;
        std::io::copy(&mut entry, &mut out).map_err(|e| format!("unpacking {name}: {e}"))?;
        names.push(name.to_string());
    }
    if names.is_empty() {
        return Err("the archive has no files".into());
    }
    Ok(names)
}

fn validate_file_name(name: &str) -> Result<(), String> {
    if name.is_empty() || name.starts_with('.') || name.contains('/') || name.contains('\\') {
        return Err("file names must be plain names, not paths (no '/', no leading '.')".into());
    }
    if let Some(c) = name.chars().find(|c| !(c.is_ascii_alphanumeric() || "._+-".contains(*c))) {
        return Err(format!("the character {c:?} is not allowed in file names"));
    }
    if name == MARKER_FILE {
        return Err(format!("{MARKER_FILE} is reserved for the server"));
    }
    Ok(())
}

/// Tensor names and shapes of one safetensors file, from its header; checks that the file holds all the data
/// the header promises (a truncated file fails here).
fn safetensors_shapes(path: &Path) -> Result<BTreeMap<String, Vec<usize>>, String> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut file = std::fs::File::open(path).map_err(|e| format!("{name}: {e}"))?;
    let len = file.metadata().map_err(|e| format!("{name}: {e}"))?.len();
    let mut n = [0u8; 8];
    file.read_exact(&mut n).map_err(|_| format!("{name} is truncated: {len} bytes, not even a safetensors header"))?;
    let n = u64::from_le_bytes(n);
    if n > 100 << 20 || 8 + n > len {
        return Err(format!("{name} is truncated or not safetensors: a {n}-byte header in a {len}-byte file"));
    }
    let mut header = vec![0u8; n as usize];
    file.read_exact(&mut header).map_err(|e| format!("{name}: reading its header: {e}"))?;
    #[derive(serde::Deserialize)]
    struct Info {
        shape: Vec<usize>,
        data_offsets: [u64; 2],
    }
    let mut raw: HashMap<String, serde_json::Value> =
        serde_json::from_slice(&header).map_err(|e| format!("{name}: invalid safetensors header: {e}"))?;
    raw.remove("__metadata__");
    let mut shapes = BTreeMap::new();
    let mut end = 0;
    for (tensor, value) in raw {
        let info: Info =
            serde_json::from_value(value).map_err(|e| format!("{name}: tensor {tensor}: invalid header entry: {e}"))?;
        end = end.max(info.data_offsets[1]);
        shapes.insert(tensor, info.shape);
    }
    let need = 8 + n + end;
    if need > len {
        return Err(format!("{name} is truncated: its header needs {need} bytes, the file has {len}"));
    }
    Ok(shapes)
}

/// `hub_name` (the manifest's layout) in the layout `prefixes` found in the checkpoint.
fn in_layout(hub_name: &str, prefixes: &TensorPrefixes) -> String {
    let hub = TensorPrefixes::hub();
    for (from, to) in
        [(&hub.vision, &prefixes.vision), (&hub.projector, &prefixes.projector), (&hub.text, &prefixes.text)]
    {
        if let Some(rest) = hub_name.strip_prefix(from.as_str()).and_then(|r| r.strip_prefix('.')) {
            return format!("{to}.{rest}");
        }
    }
    hub_name.to_string()
}

/// The pushed config against the serving one: the request shapes robots use, then the architecture.
fn check_compatible(serving: &CheckpointConfig, pushed: &CheckpointConfig) -> Result<(), String> {
    let mut problems = Vec::new();
    let (s, p) = (&serving.seeq, &pushed.seeq);
    if p.camera_names != s.camera_names {
        problems.push(format!("camera_names is {:?}, the serving model's is {:?}", p.camera_names, s.camera_names));
    }
    if p.action_dim != s.action_dim {
        problems.push(format!("action_dim is {}, the serving model's is {}", p.action_dim, s.action_dim));
    }
    if p.action_horizon != s.action_horizon {
        problems.push(format!("action_horizon is {}, the serving model's is {}", p.action_horizon, s.action_horizon));
    }
    let (pi, si) = (pushed.vision_config.image_size, serving.vision_config.image_size);
    if pi != si {
        problems.push(format!("vision_config.image_size is {pi}, the serving model's is {si}"));
    }
    if !problems.is_empty() {
        return Err(format!("config.json is incompatible with the serving model: {}", problems.join("; ")));
    }
    let want = expected_tensors(serving);
    let got: HashMap<String, Vec<usize>> = expected_tensors(pushed).into_iter().map(|t| (t.name, t.shape)).collect();
    for spec in &want {
        match got.get(&spec.name) {
            None => {
                return Err(format!(
                    "config.json describes another architecture than the serving model's: it has no tensor {}",
                    spec.name
                ))
            }
            Some(shape) if *shape != spec.shape => {
                return Err(format!(
                    "config.json describes another architecture than the serving model's: its tensor {} would have \
                     shape {shape:?}, the serving model's has {:?}",
                    spec.name, spec.shape
                ))
            }
            Some(_) => {}
        }
    }
    if got.len() != want.len() {
        let known: HashSet<&str> = want.iter().map(|t| t.name.as_str()).collect();
        let extra = got.keys().find(|n| !known.contains(n.as_str())).cloned().unwrap_or_default();
        return Err(format!(
            "config.json describes another architecture than the serving model's: it has {} tensors, the serving \
             model {} (e.g. {extra})",
            got.len(),
            want.len()
        ));
    }
    Ok(())
}

/// Every tensor of the serving model's manifest must be in the weight files with the same shape.
fn check_tensors(serving: &CheckpointConfig, files: &CheckpointFiles) -> Result<(), String> {
    let mut shapes = HashMap::new();
    let mut home: HashMap<String, String> = HashMap::new();
    for path in &files.weights {
        let file = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        for (name, shape) in safetensors_shapes(path)? {
            if let Some(other) = home.insert(name.clone(), file.clone()) {
                return Err(format!("tensor {name} is in both {other} and {file}"));
            }
            shapes.insert(name, shape);
        }
    }
    let prefixes = TensorPrefixes::detect(|n| shapes.contains_key(n))?;
    let mut problems = Vec::new();
    for spec in expected_tensors(serving) {
        let name = in_layout(&spec.name, &prefixes);
        match shapes.get(&name) {
            None => problems.push(format!("tensor {name} is missing")),
            Some(shape) if *shape != spec.shape => {
                problems.push(format!("tensor {name} has shape {shape:?}, the serving model needs {:?}", spec.shape))
            }
            Some(_) => {}
        }
    }
    match problems.len() {
        0 => Ok(()),
        1 => Err(problems.remove(0)),
        n => Err(format!(
            "{n} tensors do not match the serving model: {}{}",
            problems.iter().take(5).cloned().collect::<Vec<_>>().join("; "),
            if n > 5 { "; ..." } else { "" }
        )),
    }
}

impl Inner {
    fn state(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn current(&self) -> Result<Arc<ServedModel>, Failure> {
        self.slot.current().ok_or_else(|| Failure::unavailable("the serving model is still loading; retry shortly"))
    }

    fn begin(self: &Arc<Self>, what: String) -> Result<BusyGuard, Failure> {
        let mut busy = self.busy.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(running) = busy.as_ref() {
            return Err(Failure::new(
                Code::Aborted,
                "busy",
                format!("{running} is in progress; one push or activation at a time: retry after it finishes"),
            ));
        }
        *busy = Some(what);
        Ok(BusyGuard(self.clone()))
    }

    fn stored_dir(&self, version: &str) -> PathBuf {
        self.config.store.join(version)
    }

    fn stored_record(&self, version: &str) -> Option<PushRecord> {
        let text = std::fs::read_to_string(self.stored_dir(version).join(MARKER_FILE)).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// Every verified version in the store, by push time.
    fn stored(&self) -> Vec<PushRecord> {
        let Ok(dir) = std::fs::read_dir(&self.config.store) else { return Vec::new() };
        let mut out: Vec<PushRecord> = dir
            .filter_map(|e| e.ok())
            .filter_map(|e| e.file_name().to_str().map(String::from))
            .filter(|name| validate_version(name).is_ok())
            .filter_map(|name| self.stored_record(&name).filter(|r| r.version == name))
            .collect();
        out.sort_by(|a, b| (a.pushed_unix_ms, &a.version).cmp(&(b.pushed_unix_ms, &b.version)));
        out
    }

    fn refuse_existing(&self, version: &str, current: &ServedModel) -> Result<(), Failure> {
        let exists = |what: &str| {
            Err(Failure::new(
                Code::AlreadyExists,
                "already_exists",
                format!(
                    "version {version} already exists ({what}); versions are immutable: push under a new version, \
                     or ActivateCheckpoint this one"
                ),
            ))
        };
        if current.version == version {
            return exists("it is serving now");
        }
        if self.stored_dir(version).exists() {
            return exists("it is in the checkpoint store");
        }
        let state = self.state();
        if state.previous.as_ref().is_some_and(|p| p.version == version) || state.sources.contains_key(version) {
            return exists("it was served before");
        }
        Ok(())
    }

    /// Loads a checkpoint directory (or hub id) for serving next to `serving`, with every check a push gets
    /// after its archive: files, config, compatibility, tensors, load, warm-up. `label` replaces the
    /// directory's path in messages.
    fn load_verified(
        &self,
        spec: &str,
        label: &str,
        serving: &ServedModel,
        version: &str,
    ) -> Result<ServedModel, Failure> {
        let tidy = |m: String| m.replace(spec, label);
        let files = CheckpointFiles::resolve(spec).map_err(|e| failed(tidy(e.to_string())))?;
        let config = files.read_config().map_err(|e| failed(tidy(e.to_string())))?;
        check_compatible(&serving.critic.config, &config).map_err(incompatible)?;
        check_tensors(&serving.critic.config, &files).map_err(incompatible)?;
        let device = serving.critic.critic.device().clone();
        let mut critic = LoadedCritic::from_files(files, &device, self.config.dtype)
            .map_err(|e| failed(format!("loading the checkpoint: {}", tidy(e.to_string()))))?;
        critic.preprocessor = critic.preprocessor.with_max_candidates(self.config.max_candidates);
        let out = super::warm_up(&critic).map_err(|e| failed(format!("warm-up forward pass failed: {e}")))?;
        let q = out.first().and_then(|o| o.q_values.clone()).unwrap_or_default();
        if q.is_empty() || q.iter().any(|v| !v.is_finite()) {
            return Err(failed(format!("warm-up forward pass gave non-finite Q-values {q:?}")));
        }
        Ok(ServedModel { critic, version: version.to_string() })
    }

    /// Unpacks, verifies and stores a complete, checksummed upload. Runs on a blocking thread.
    fn verify_upload(
        &self,
        staging: &Staging,
        record: &PushRecord,
        serving: &ServedModel,
    ) -> Result<ServedModel, Failure> {
        let dir = staging.checkpoint();
        std::fs::create_dir_all(&dir).map_err(|e| io_failure("creating the staging directory", e))?;
        unpack(&staging.payload(), &dir).map_err(failed)?;
        let _ = std::fs::remove_file(staging.payload());
        let spec = dir.display().to_string();
        let mut model = self.load_verified(&spec, &format!("<pushed {}>", record.version), serving, &record.version)?;
        let marker = serde_json::to_vec_pretty(record).map_err(|e| internal(e.to_string()))?;
        std::fs::write(dir.join(MARKER_FILE), marker).map_err(|e| io_failure("writing the push record", e))?;
        let stored = self.stored_dir(&record.version);
        if stored.exists() {
            return Err(Failure::new(
                Code::AlreadyExists,
                "already_exists",
                format!("version {} appeared in the store during the push", record.version),
            ));
        }
        std::fs::rename(&dir, &stored).map_err(|e| io_failure("moving the checkpoint into the store", e))?;
        // The weights stay mapped across the rename; point the paths at their new home.
        model.critic.files = CheckpointFiles::from_dir(&stored).map_err(|e| internal(e.to_string()))?;
        Ok(model)
    }

    /// Makes `model` current and keeps the one it replaces for rollback. Returns the replaced version.
    fn activate(&self, model: Arc<ServedModel>) -> Option<String> {
        let mut state = self.state();
        let old = self.slot.swap(model.clone());
        super::metrics::set_model_info(
            &model.version,
            model.critic.config.seeq.demo,
            old.as_ref().map(|o| (o.version.as_str(), o.critic.config.seeq.demo)),
        );
        state.sources.entry(model.version.clone()).or_insert_with(|| model.critic.files.source.clone());
        if let Some(o) = &old {
            state.sources.entry(o.version.clone()).or_insert_with(|| o.critic.files.source.clone());
        }
        let old_version = old.as_ref().map(|o| o.version.clone());
        state.previous = old;
        tracing::info!(version = %model.version, previous = ?old_version, "checkpoint activated");
        old_version
    }
}

/// The `seeq.v1.CheckpointService` implementation.
pub struct CheckpointApi {
    inner: Arc<Inner>,
}

impl CheckpointApi {
    pub fn new(config: AdminConfig, slot: Arc<ModelSlot>) -> Self {
        Self { inner: Arc::new(Inner { config, slot, state: Mutex::default(), busy: Mutex::default() }) }
    }

    async fn push(
        &self,
        request: Request<Streaming<pb::PushCheckpointRequest>>,
    ) -> Result<pb::PushCheckpointResponse, Failure> {
        let inner = &self.inner;
        let mut stream = request.into_inner();
        let stream_error =
            |s: Status| Failure::new(s.code(), "upload_error", format!("reading the upload stream: {}", s.message()));
        let stalled = |received: u64| {
            Failure::new(
                Code::DeadlineExceeded,
                "upload_stalled",
                format!(
                    "no upload data for {} s after {received} payload bytes; the push is abandoned",
                    UPLOAD_IDLE_TIMEOUT.as_secs()
                ),
            )
        };
        let next = tokio::time::timeout(UPLOAD_IDLE_TIMEOUT, stream.message()).await.map_err(|_| stalled(0))?;
        let header = match next.map_err(stream_error)? {
            Some(pb::PushCheckpointRequest { msg: Some(Msg::Header(header)) }) => header,
            Some(_) => return Err(invalid("the first message must be the header (version, sha256, size)")),
            None => return Err(invalid("the stream ended before its header")),
        };
        validate_version(&header.version).map_err(invalid)?;
        let sha256 = parse_sha256(&header.sha256).map_err(invalid)?;
        let (version, size, max) = (header.version.clone(), header.size, inner.config.max_checkpoint_bytes);
        if size == 0 {
            return Err(invalid("header.size: must be at least 1 byte"));
        }
        if size > max {
            return Err(Failure::new(
                Code::ResourceExhausted,
                "too_large",
                format!("the checkpoint is {size} bytes, over this server's max_checkpoint_bytes of {max} bytes"),
            ));
        }
        let serving = inner.current()?;
        let busy = inner.begin(format!("the push of version {version}"))?;
        inner.refuse_existing(&version, &serving)?;
        let staging = Staging::create(&inner.config.store, &version)
            .map_err(|e| io_failure("creating the staging directory", e))?;
        let mut file =
            tokio::fs::File::create(staging.payload()).await.map_err(|e| io_failure("creating the staging file", e))?;
        let mut hasher = Sha256::new();
        let mut received = 0u64;
        loop {
            let next = tokio::time::timeout(UPLOAD_IDLE_TIMEOUT, stream.message()).await;
            let Some(message) = next.map_err(|_| stalled(received))?.map_err(stream_error)? else { break };
            match message.msg {
                Some(Msg::Chunk(bytes)) => {
                    received += bytes.len() as u64;
                    if received > size {
                        return Err(data_loss(format!(
                            "the upload is longer than the header's size of {size} bytes ({received} bytes received)"
                        )));
                    }
                    hasher.update(&bytes);
                    file.write_all(&bytes).await.map_err(|e| io_failure("writing the staging file", e))?;
                }
                Some(Msg::Header(_)) => {
                    return Err(invalid(format!("a second header after {received} payload bytes; send it once, first")))
                }
                None => return Err(invalid("a message with neither header nor chunk")),
            }
        }
        file.flush().await.map_err(|e| io_failure("writing the staging file", e))?;
        drop(file);
        if received < size {
            return Err(data_loss(format!("the upload ended after {received} of {size} bytes (truncated)")));
        }
        let got = hex(&hasher.finalize());
        if got != sha256 {
            return Err(data_loss(format!(
                "sha256 mismatch: the header says {sha256}, the {received} bytes received hash to {got}"
            )));
        }
        // Everything is in: verify and activate on a task of its own, so that a client going away now does
        // not leave the push half done.
        let record = PushRecord { version: version.clone(), sha256: got, size, pushed_unix_ms: now_unix_ms() };
        let stage_only = header.stage_only;
        let inner = inner.clone();
        let task = tokio::spawn(async move {
            let _busy = busy;
            let verifier = inner.clone();
            let for_reply = record.clone();
            let model = tokio::task::spawn_blocking(move || {
                let model = verifier.verify_upload(&staging, &record, &serving);
                drop(staging);
                model
            })
            .await
            .map_err(|e| internal(format!("verification panicked: {e}")))??;
            let mut reply = pb::PushCheckpointResponse {
                version: for_reply.version.clone(),
                activated: false,
                previous_version: String::new(),
                sha256: for_reply.sha256.clone(),
                size: for_reply.size,
            };
            if stage_only {
                tracing::info!(version = %reply.version, "checkpoint verified and stored (not activated)");
            } else {
                reply.previous_version = inner.activate(Arc::new(model)).unwrap_or_default();
                reply.activated = true;
            }
            Ok(reply)
        });
        task.await.map_err(|e| internal(format!("push task failed: {e}")))?
    }

    fn list(&self) -> pb::ListCheckpointsResponse {
        let inner = &self.inner;
        let active = inner.slot.current().map(|m| m.version.clone()).unwrap_or_default();
        let (previous, sources) = {
            let state = inner.state();
            (state.previous.as_ref().map(|p| p.version.clone()).unwrap_or_default(), state.sources.clone())
        };
        let loaded = |v: &str| !v.is_empty() && (v == active || v == previous);
        let mut checkpoints: Vec<pb::CheckpointInfo> = inner
            .stored()
            .into_iter()
            .map(|r| pb::CheckpointInfo {
                active: r.version == active,
                loaded: loaded(&r.version),
                stored: true,
                version: r.version,
                sha256: r.sha256,
                size: r.size,
                pushed_unix_ms: r.pushed_unix_ms,
            })
            .collect();
        let mut others: Vec<String> = vec![active.clone(), previous.clone()];
        others.extend(sources.into_keys());
        for version in others {
            if version.is_empty() || checkpoints.iter().any(|c| c.version == version) {
                continue;
            }
            checkpoints.push(pb::CheckpointInfo {
                active: version == active,
                loaded: loaded(&version),
                version,
                ..Default::default()
            });
        }
        pb::ListCheckpointsResponse { checkpoints, active_version: active, previous_version: previous }
    }

    async fn activate(
        &self,
        request: pb::ActivateCheckpointRequest,
    ) -> Result<pb::ActivateCheckpointResponse, Failure> {
        let inner = &self.inner;
        let version = request.version;
        validate_version(&version).map_err(invalid)?;
        let serving = inner.current()?;
        if serving.version == version {
            return Ok(pb::ActivateCheckpointResponse {
                version,
                previous_version: String::new(),
                loaded_from_store: false,
            });
        }
        let busy = inner.begin(format!("the activation of version {version}"))?;
        let (previous, source) = {
            let state = inner.state();
            (state.previous.clone().filter(|p| p.version == version), state.sources.get(&version).cloned())
        };
        if let Some(model) = previous {
            let replaced = inner.activate(model).unwrap_or_default();
            return Ok(pb::ActivateCheckpointResponse {
                version,
                previous_version: replaced,
                loaded_from_store: false,
            });
        }
        let spec = if inner.stored_record(&version).is_some() {
            inner.stored_dir(&version).display().to_string()
        } else if let Some(source) = source {
            source
        } else {
            let known: Vec<String> = self.list().checkpoints.into_iter().map(|c| c.version).collect();
            return Err(Failure::new(
                Code::NotFound,
                "not_found",
                format!("version {version} is neither in the checkpoint store nor loaded; known versions: {known:?}"),
            ));
        };
        let inner = inner.clone();
        let task = tokio::spawn(async move {
            let _busy = busy;
            let loader = inner.clone();
            let label = format!("<version {version}>");
            let v = version.clone();
            let model = tokio::task::spawn_blocking(move || loader.load_verified(&spec, &label, &serving, &v))
                .await
                .map_err(|e| internal(format!("loading panicked: {e}")))??;
            let replaced = inner.activate(Arc::new(model)).unwrap_or_default();
            Ok(pb::ActivateCheckpointResponse { version, previous_version: replaced, loaded_from_store: true })
        });
        task.await.map_err(|e| internal(format!("activation task failed: {e}")))?
    }
}

#[tonic::async_trait]
impl CheckpointService for CheckpointApi {
    async fn push_checkpoint(
        &self,
        request: Request<Streaming<pb::PushCheckpointRequest>>,
    ) -> Result<Response<pb::PushCheckpointResponse>, Status> {
        let timer = RpcTimer::start("PushCheckpoint");
        let result = self.push(request).await;
        if let Err(f) = &result {
            tracing::warn!(code = ?f.status.code(), message = f.status.message(), "checkpoint push refused");
        }
        timer.finish(result)
    }

    async fn list_checkpoints(
        &self,
        _request: Request<pb::ListCheckpointsRequest>,
    ) -> Result<Response<pb::ListCheckpointsResponse>, Status> {
        RpcTimer::start("ListCheckpoints").finish(Ok(self.list()))
    }

    async fn activate_checkpoint(
        &self,
        request: Request<pb::ActivateCheckpointRequest>,
    ) -> Result<Response<pb::ActivateCheckpointResponse>, Status> {
        RpcTimer::start("ActivateCheckpoint").finish(self.activate(request.into_inner()).await)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_are_safe_path_components() {
        for ok in ["v1", "step-000100", "2024.06.01_a", "v1+rc.2", "a..b"] {
            assert!(validate_version(ok).is_ok(), "{ok}");
        }
        for bad in ["", ".", "..", ".hidden", "a/b", "../x", "a\\b", "v 1", "ü", &"x".repeat(129)] {
            assert!(validate_version(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn sha256_must_be_64_hex_digits() {
        assert_eq!(parse_sha256(&"AB".repeat(32)).unwrap(), "ab".repeat(32));
        assert!(parse_sha256("abc").is_err());
        assert!(parse_sha256(&"g".repeat(64)).is_err());
    }

    fn archive(entries: &[(&str, tar::EntryType, &[u8])]) -> tempfile::NamedTempFile {
        let file = tempfile::NamedTempFile::new().unwrap();
        let mut builder = tar::Builder::new(file.reopen().unwrap());
        for (name, kind, data) in entries {
            let mut header = tar::Header::new_gnu();
            header.set_entry_type(*kind);
            header.set_size(data.len() as u64);
            header.set_mode(0o644);
            // set_path refuses "..", so write the raw name as a hostile archive would.
            let raw = &mut header.as_old_mut().name;
            raw[..name.len()].copy_from_slice(name.as_bytes());
            header.set_cksum();
            builder.append(&header, *data).unwrap();
        }
        builder.finish().unwrap();
        file
    }

    #[test]
    fn archives_may_hold_plain_files_only() {
        use tar::EntryType::{Directory, Regular, Symlink};
        let dest = tempfile::tempdir().unwrap();
        let ok = archive(&[("./", Directory, b""), ("./config.json", Regular, b"{}"), ("b.json", Regular, b"1")]);
        assert_eq!(unpack(ok.path(), dest.path()).unwrap(), vec!["config.json", "b.json"]);
        assert_eq!(std::fs::read(dest.path().join("config.json")).unwrap(), b"{}");
        for (entries, want) in [
            (vec![("../evil", Regular, &b"x"[..])], "not paths"),
            (vec![("sub/file", Regular, &b"x"[..])], "not paths"),
            (vec![("link", Symlink, &b""[..])], "not a regular file"),
            (vec![("sub", Directory, &b""[..])], "not a regular file"),
            (vec![("a", Regular, &b"1"[..]), ("a", Regular, &b"2"[..])], "twice"),
            (vec![(MARKER_FILE, Regular, &b"{}"[..])], "reserved"),
            (vec![], "no files"),
        ] {
            let dest = tempfile::tempdir().unwrap();
            let err = unpack(archive(&entries).path(), dest.path()).unwrap_err();
            assert!(err.contains(want), "{entries:?}: {err}");
            assert!(!dest.path().parent().unwrap().join("evil").exists());
        }
    }

    #[test]
    fn manifest_names_follow_the_checkpoint_layout() {
        let t5 = TensorPrefixes {
            vision: "model.vision_tower".into(),
            projector: "model.multi_modal_projector.linear".into(),
            text: "model.language_model".into(),
        };
        assert_eq!(
            in_layout("language_model.model.layers.0.mlp.up_proj.weight", &t5),
            "model.language_model.layers.0.mlp.up_proj.weight"
        );
        assert_eq!(
            in_layout("vision_tower.vision_model.post_layernorm.bias", &t5),
            "model.vision_tower.post_layernorm.bias"
        );
        assert_eq!(in_layout("multi_modal_projector.linear.weight", &t5), "model.multi_modal_projector.linear.weight");
        assert_eq!(in_layout("seeq.q_head.bias", &t5), "seeq.q_head.bias");
    }

    #[test]
    fn without_an_admin_token_everything_is_refused() {
        let call = |token: Option<&str>| {
            let mut r = Request::new(());
            if let Some(t) = token {
                r.metadata_mut().insert("authorization", format!("Bearer {t}").parse().unwrap());
            }
            r
        };
        let off = AdminAuth::new(&[], &[]);
        assert_eq!(off.check(&call(None)).unwrap_err().code(), Code::Unauthenticated);
        assert_eq!(off.check(&call(Some("anything"))).unwrap_err().code(), Code::PermissionDenied);
        let on = AdminAuth::new(&["robot-token".into()], &["admin-token-0123456789".into()]);
        assert_eq!(on.check(&call(None)).unwrap_err().code(), Code::Unauthenticated);
        assert_eq!(on.check(&call(Some("robot-token"))).unwrap_err().code(), Code::PermissionDenied);
        assert_eq!(on.check(&call(Some("guess"))).unwrap_err().code(), Code::PermissionDenied);
        assert!(on.check(&call(Some("admin-token-0123456789"))).is_ok());
    }
}
