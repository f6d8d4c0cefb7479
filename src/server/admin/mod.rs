//! `seeq.v1.CheckpointService`: checkpoint push, list and activate, for the holder of the admin token.
//!
//! A push streams into `<store>/.staging/<version>.<nonce>/` ([`upload`]: hashed and counted on the way), then
//! is checked ([`verify`]: size and sha256 of the payload (DATA_LOSS), the archive (plain files only), the
//! checkpoint's files and config, compatibility with the serving model, every tensor's name and shape, a full
//! load and a warm-up forward pass with finite Q-values (FAILED_PRECONDITION)); the first failure answers the
//! trainer and leaves the serving model untouched. Only then is the checkpoint committed to `<store>/<version>/`
//! ([`store`]: flushed to disk, one rename) and swapped into the [`ModelSlot`]; jobs already queued hold their
//! own `Arc` of the old model and finish on it. The model it replaces stays in memory for an instant rollback.
//!
//! One push or activation at a time: a second one is answered ABORTED. Once the last byte is in, the
//! verification runs to its end on its own task, even if the client goes away; an upload interrupted before
//! that is dropped with its staging directory. The status codes are documented in `checkpoint.proto`.

pub mod store;
pub mod upload;
pub mod verify;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use tokio::sync::watch;

use tonic::service::interceptor::InterceptedService;
use tonic::{Code, Request, Response, Status, Streaming};

use super::auth::{Role, Tokens};
use super::metrics::RpcTimer;
use super::status::Failure;
use crate::config::ServeConfig;
use crate::engine::{ModelSlot, ServedModel};
use crate::load::Precision;
use crate::proto::v1::checkpoint_service_server::{CheckpointService, CheckpointServiceServer};
use crate::proto::v1::{self as pb};
use crate::push::{validate_version, MAX_CHUNK_BYTES};
use store::{PushRecord, Store};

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
    /// The whole upload must arrive within this.
    pub upload_timeout: Duration,
    /// Verification, load and warm-up must finish within this.
    pub verify_timeout: Duration,
    pub limits: crate::preprocess::RequestLimits,
    pub dtype: Precision,
    /// How often to follow the store's activated version; None: never.
    pub store_poll: Option<Duration>,
}

impl AdminConfig {
    pub fn from_serve(config: &ServeConfig) -> Self {
        Self {
            store: config.checkpoint_store_dir(),
            max_checkpoint_bytes: config.max_checkpoint_bytes,
            upload_timeout: Duration::from_secs(config.upload_timeout_s.max(1)),
            verify_timeout: Duration::from_secs(config.verify_timeout_s.max(1)),
            limits: config.request_limits(),
            dtype: config.dtype,
            store_poll: (config.store_poll_s > 0).then(|| Duration::from_secs(config.store_poll_s)),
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
    shutting_down: watch::Receiver<bool>,
) -> anyhow::Result<InterceptedService<CheckpointServiceServer<CheckpointApi>, AdminAuth>> {
    let auth = AdminAuth::new(robot, admin);
    let store = Store::new(config.store.clone());
    if auth.configured {
        // A staging directory older than a push's whole time budget belongs to no push in progress.
        store.prepare(config.upload_timeout + config.verify_timeout)?;
    }
    let follow = config.store_poll.filter(|_| auth.configured);
    let inner = Arc::new(Inner {
        config,
        store,
        slot,
        state: Mutex::default(),
        busy: Mutex::default(),
        shutting_down,
        follow_failed: Mutex::default(),
    });
    if let Some(every) = follow {
        tokio::spawn(follow_store(inner.clone(), every));
    }
    let api = CheckpointApi { inner };
    // Chunks of up to MAX_CHUNK_BYTES plus framing.
    let server = CheckpointServiceServer::new(api).max_decoding_message_size(MAX_CHUNK_BYTES + (64 << 10));
    Ok(InterceptedService::new(server, auth))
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
    store: Store,
    slot: Arc<ModelSlot>,
    state: Mutex<State>,
    /// What is being pushed or activated now, if anything.
    busy: Mutex<Option<String>>,
    /// Becomes true when the server starts draining: a push still uploading or verifying is given up.
    shutting_down: watch::Receiver<bool>,
    /// The activated version the store follower last failed to load (not retried until the record changes).
    follow_failed: Mutex<Option<String>>,
}

/// Clears [`Inner::busy`] when the push or activation ends, however it ends.
struct BusyGuard(Arc<Inner>);

impl Drop for BusyGuard {
    fn drop(&mut self) {
        *self.0.busy.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }
}

fn already_exists(message: String) -> Failure {
    Failure::new(Code::AlreadyExists, "already_exists", message)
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

    fn refuse_existing(&self, version: &str, current: &ServedModel) -> Result<(), Failure> {
        let exists = |what: &str| {
            Err(already_exists(format!(
                "version {version} already exists ({what}); versions are immutable: push under a new version, \
                 or ActivateCheckpoint this one"
            )))
        };
        if current.version == version {
            return exists("it is serving now");
        }
        if self.store.occupied(version) {
            return exists("it is in the checkpoint store");
        }
        let state = self.state();
        if state.previous.as_ref().is_some_and(|p| p.version == version) || state.sources.contains_key(version) {
            return exists("it was served before");
        }
        Ok(())
    }

    /// Resolves once the server starts draining.
    async fn shutdown(&self) {
        let _ = self.shutting_down.clone().wait_for(|down| *down).await;
    }

    /// Unpacks, verifies and commits a complete, checksummed upload. Runs on a blocking thread; once
    /// `abandoned` is set (time budget spent, or shutdown) nothing is committed.
    fn verify_upload(
        &self,
        staging: &store::Staging,
        record: &PushRecord,
        serving: &ServedModel,
        abandoned: &AtomicBool,
    ) -> Result<ServedModel, Failure> {
        // Test builds: FAILPOINTS="verify-stall=sleep(<ms>)" makes verification slow.
        fail::fail_point!("verify-stall");
        let dir = verify::unpack_upload(staging)?;
        let label = format!("<pushed {}>", record.version);
        let mut model =
            verify::load_verified(&dir.display().to_string(), &label, serving, &record.version, &self.config)?;
        if abandoned.load(Ordering::Acquire) {
            return Err(Failure::internal("verification was given up; nothing was stored"));
        }
        let stored = self.store.commit(&dir, record).map_err(|e| match e {
            store::CommitError::Exists(_) => already_exists(e.to_string()),
            store::CommitError::Io(m) => Failure::internal(m),
        })?;
        verify::rehome(&mut model, &stored)?;
        Ok(model)
    }

    /// Makes `model` current and keeps the one it replaces for rollback. Returns the replaced version. The
    /// store records the activation first, so that a restart serves what was rolled out; if that record cannot
    /// be written, nothing changes.
    fn activate(&self, model: Arc<ServedModel>) -> Result<Option<String>, Failure> {
        self.store
            .set_active(&model.version)
            .map_err(|e| Failure::internal(format!("recording the activation in the checkpoint store: {e}")))?;
        Ok(self.swap_in(model))
    }

    /// Makes `model` current (without recording it) and keeps the one it replaces for rollback.
    fn swap_in(&self, model: Arc<ServedModel>) -> Option<String> {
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
        super::log_lineage(&model);
        old_version
    }

    /// One look at the store: if it names an activated version other than the serving one (another replica
    /// activated it), load it with every check and swap it in. Skipped while a push or activation runs here.
    async fn follow_once(self: &Arc<Self>) {
        let Some(version) = self.store.active() else { return };
        let Ok(serving) = self.current() else { return };
        let failed = self.follow_failed.lock().unwrap_or_else(|e| e.into_inner()).clone();
        if serving.version == version || failed.as_deref() == Some(version.as_str()) {
            return;
        }
        let Ok(_busy) = self.begin(format!("following the checkpoint store to version {version}")) else { return };
        match self.load(self.store.dir(&version).display().to_string(), &version, serving).await {
            Ok(model) => {
                tracing::info!(%version, "following the checkpoint store: another replica activated this version");
                self.swap_in(Arc::new(model));
            }
            Err(f) => {
                tracing::error!(%version, error = %f.status.message(), "cannot serve the store's activated version");
                *self.follow_failed.lock().unwrap_or_else(|e| e.into_inner()) = Some(version);
            }
        }
    }

    /// Loads `spec` as `version` next to `serving`, with every check, on a blocking thread (load time recorded).
    async fn load(
        self: &Arc<Self>,
        spec: String,
        version: &str,
        serving: Arc<ServedModel>,
    ) -> Result<ServedModel, Failure> {
        let (inner, version) = (self.clone(), version.to_string());
        tokio::task::spawn_blocking(move || {
            let label = format!("<version {version}>");
            verify::load_verified(&spec, &label, &serving, &version, &inner.config)
        })
        .await
        .map_err(|e| Failure::internal(format!("loading panicked: {e}")))?
    }
}

/// Follows the store's activated version every `every`, until the server drains.
async fn follow_store(inner: Arc<Inner>, every: Duration) {
    let mut ticks = tokio::time::interval(every);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = ticks.tick() => inner.follow_once().await,
            () = inner.shutdown() => return,
        }
    }
}

/// The `seeq.v1.CheckpointService` implementation.
pub struct CheckpointApi {
    inner: Arc<Inner>,
}

impl CheckpointApi {
    async fn push(
        &self,
        request: Request<Streaming<pb::PushCheckpointRequest>>,
    ) -> Result<pb::PushCheckpointResponse, Failure> {
        let inner = &self.inner;
        let mut stream = request.into_inner();
        let header = upload::read_header(&mut stream, inner.config.max_checkpoint_bytes).await?;
        let serving = inner.current()?;
        let busy = inner.begin(format!("the push of version {}", header.version))?;
        inner.refuse_existing(&header.version, &serving)?;
        let staging = inner
            .store
            .stage(&header.version)
            .map_err(|e| Failure::internal(format!("creating the staging directory: {e}")))?;
        let limit = inner.config.upload_timeout;
        let stopped = format!(
            "the server is shutting down; version {} was not stored: push it again once it is back (or to another \
             replica)",
            header.version
        );
        let payload = staging.payload();
        tokio::select! {
            received = tokio::time::timeout(limit, upload::receive_payload(&mut stream, &header, &payload)) => {
                received.map_err(|_| {
                    Failure::new(
                        Code::DeadlineExceeded,
                        "upload_timeout",
                        format!("the upload did not complete within upload_timeout_s ({} s)", limit.as_secs()),
                    )
                })??
            }
            () = inner.shutdown() => return Err(Failure::unavailable(stopped)),
        }
        // Everything is in: verify and activate on a task of its own, so that a client going away now does
        // not leave the push half done.
        let record = PushRecord::new(header.version.clone(), header.sha256.clone(), header.size);
        let inner = inner.clone();
        let task = tokio::spawn(async move {
            let verifier = inner.clone();
            let for_reply = record.clone();
            let limit = inner.config.verify_timeout;
            let abandoned = Arc::new(AtomicBool::new(false));
            let given_up = abandoned.clone();
            // The push slot stays taken until the verification thread is done, even past its time budget.
            let verification = tokio::task::spawn_blocking(move || {
                let model = verifier.verify_upload(&staging, &record, &serving, &given_up);
                drop((staging, busy));
                model
            });
            let outcome = tokio::select! {
                outcome = tokio::time::timeout(limit, verification) => outcome,
                () = inner.shutdown() => {
                    abandoned.store(true, Ordering::Release);
                    return Err(Failure::unavailable(stopped));
                }
            };
            let model = outcome
                .map_err(|_| {
                    abandoned.store(true, Ordering::Release);
                    Failure::new(
                        Code::DeadlineExceeded,
                        "verify_timeout",
                        format!("verifying the checkpoint took longer than verify_timeout_s ({} s)", limit.as_secs()),
                    )
                })?
                .map_err(|e| Failure::internal(format!("verification panicked: {e}")))??;
            let mut reply = pb::PushCheckpointResponse {
                version: for_reply.version.clone(),
                activated: false,
                previous_version: String::new(),
                sha256: for_reply.sha256.clone(),
                size: for_reply.size,
            };
            if header.stage_only {
                tracing::info!(version = %reply.version, "checkpoint verified and stored (not activated)");
            } else {
                reply.previous_version = inner.activate(Arc::new(model))?.unwrap_or_default();
                reply.activated = true;
            }
            Ok(reply)
        });
        task.await.map_err(|e| Failure::internal(format!("push task failed: {e}")))?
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
            .store
            .versions()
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
        validate_version(&version).map_err(Failure::invalid)?;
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
            let replaced = inner.activate(model)?.unwrap_or_default();
            return Ok(pb::ActivateCheckpointResponse {
                version,
                previous_version: replaced,
                loaded_from_store: false,
            });
        }
        let spec = if inner.store.record(&version).is_some() {
            inner.store.dir(&version).display().to_string()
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
            let model = inner.load(spec, &version, serving).await?;
            let replaced = inner.activate(Arc::new(model))?.unwrap_or_default();
            Ok(pb::ActivateCheckpointResponse { version, previous_version: replaced, loaded_from_store: true })
        });
        task.await.map_err(|e| Failure::internal(format!("activation task failed: {e}")))?
    }
}

const CHECKPOINT_SERVICE: &str = "seeq.v1.CheckpointService";

#[tonic::async_trait]
impl CheckpointService for CheckpointApi {
    async fn push_checkpoint(
        &self,
        request: Request<Streaming<pb::PushCheckpointRequest>>,
    ) -> Result<Response<pb::PushCheckpointResponse>, Status> {
        let timer = RpcTimer::start(CHECKPOINT_SERVICE, "PushCheckpoint", request.metadata());
        let started = std::time::Instant::now();
        let result = self.push(request).await;
        super::metrics::record_push(started, &result);
        if result.as_ref().is_ok_and(|r| r.activated) {
            super::metrics::record_activation("push", true, None);
        }
        if let Err(f) = &result {
            tracing::warn!(code = ?f.status.code(), message = f.status.message(), "checkpoint push refused");
        }
        timer.finish(result)
    }

    async fn list_checkpoints(
        &self,
        request: Request<pb::ListCheckpointsRequest>,
    ) -> Result<Response<pb::ListCheckpointsResponse>, Status> {
        RpcTimer::start(CHECKPOINT_SERVICE, "ListCheckpoints", request.metadata()).finish(Ok(self.list()))
    }

    async fn activate_checkpoint(
        &self,
        request: Request<pb::ActivateCheckpointRequest>,
    ) -> Result<Response<pb::ActivateCheckpointResponse>, Status> {
        let timer = RpcTimer::start(CHECKPOINT_SERVICE, "ActivateCheckpoint", request.metadata());
        let started = std::time::Instant::now();
        let result = self.activate(request.into_inner()).await;
        super::metrics::record_activation("activate", result.is_ok(), Some(started));
        timer.finish(result)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
