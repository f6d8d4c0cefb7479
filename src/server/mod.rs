//! The network face: tonic services (critic, health, reflection), auth, TLS, metrics, and the `serve`
//! lifecycle: bind, load and warm up the model (NOT_SERVING meanwhile), SERVING, then on SIGTERM/SIGINT
//! NOT_SERVING, stop accepting, drain in-flight requests, exit.

pub mod admin;
pub mod auth;
pub mod critic;
pub mod metrics;
pub mod status;
pub mod trace;
pub mod transport;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use tokio::net::TcpListener;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;

use crate::config::{ServeConfig, StartupCheckpoint, ROBOT_TOKENS_ENV};
use crate::engine::{BackendMonitor, Engine, ModelSlot, ServedModel};
use crate::load::LoadedCritic;
use crate::model::{Candidates, CriticInput};
use crate::proto::v1::critic_service_server::CriticServiceServer;
use auth::{Role, Tokens};
use critic::CriticApi;

/// Loads the model to serve; runs on a blocking thread after the port is bound.
pub type Loader = Box<dyn FnOnce() -> anyhow::Result<ServedModel> + Send>;

/// The loader for `config`: its checkpoint, or the built-in demo.
pub fn checkpoint_loader(config: &ServeConfig) -> Loader {
    let config = config.clone();
    Box::new(move || {
        let device = config.device.open()?;
        let activated = activated_version(&config).and_then(|dir| {
            match LoadedCritic::load(Some(&dir.display().to_string()), &device, config.dtype) {
                Ok(critic) => {
                    tracing::info!(dir = %dir.display(), "serving the version last activated in the checkpoint store");
                    Some(critic)
                }
                Err(e) => {
                    tracing::error!(
                        dir = %dir.display(),
                        "the version last activated cannot be loaded ({e}); serving the configured checkpoint"
                    );
                    None
                }
            }
        });
        let mut critic = match activated {
            Some(critic) => critic,
            None => {
                let spec = crate::demo::checkpoint_or_builtin(config.checkpoint.as_deref(), config.builtin)?;
                LoadedCritic::load(Some(&spec), &device, config.dtype)?
            }
        };
        critic.preprocessor = critic.preprocessor.with_limits(config.request_limits());
        let version = model_version(&critic);
        Ok(ServedModel { critic, version })
    })
}

/// The stored version to start from: the one last activated through the checkpoint service, unless
/// `startup_checkpoint = "configured"` or the service is off.
fn activated_version(config: &ServeConfig) -> Option<std::path::PathBuf> {
    if config.startup_checkpoint != StartupCheckpoint::Active || config.admin_token_file.is_none() {
        return None;
    }
    let store = admin::store::Store::new(config.checkpoint_store_dir());
    store.active().map(|version| store.dir(&version))
}

/// The version a checkpoint is served under: `demo-<seed>` or `sim-<hash>` for the built-in ones, a
/// directory's name, or the hub id.
pub fn model_version(critic: &LoadedCritic) -> String {
    let source = std::path::Path::new(&critic.files.source);
    if let Some(builtin) = crate::demo::Builtin::at(source) {
        return builtin.version();
    }
    match source.file_name().filter(|_| source.is_dir()) {
        Some(name) => name.to_string_lossy().into_owned(),
        None => critic.files.source.clone(),
    }
}

/// One decode + score through the model, so the first robot does not pay for lazy allocations. Returns its
/// output (checkpoint pushes check that its Q-values are finite). Timed as `seeq_model_warmup_duration_seconds`.
pub(crate) fn warm_up(critic: &LoadedCritic) -> crate::Result<Vec<crate::model::CriticOutput>> {
    let started = std::time::Instant::now();
    let out = warm_up_pass(critic);
    if out.is_ok() {
        ::metrics::histogram!("seeq_model_warmup_duration_seconds").record(started.elapsed().as_secs_f64());
    }
    out
}

fn warm_up_pass(critic: &LoadedCritic) -> crate::Result<Vec<crate::model::CriticOutput>> {
    let cfg = &critic.config;
    let size = cfg.vision_config.image_size;
    let gray = candle_core::Tensor::zeros((3, size, size), candle_core::DType::F32, &candle_core::Device::Cpu)?;
    let actions = candle_core::Tensor::zeros(
        (1, cfg.seeq.action_horizon, cfg.seeq.action_dim),
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    )?;
    let input = CriticInput {
        images: vec![Some(gray); cfg.seeq.camera_names.len()],
        task_ids: critic.preprocessor.prompt().task_ids("warm up")?,
        subtask_ids: None,
        candidates: Some(Candidates { actions, valid_steps: cfg.seeq.action_horizon }),
    };
    Ok(critic.network.run(&[input])?)
}

fn robot_tokens(config: &ServeConfig) -> anyhow::Result<Vec<String>> {
    let mut tokens = Vec::new();
    if let Some(file) = &config.robot_tokens_file {
        tokens.extend(crate::push::read_token_file(file)?);
    }
    if let Ok(list) = std::env::var(ROBOT_TOKENS_ENV) {
        tokens.extend(list.split(',').map(str::trim).filter(|t| !t.is_empty()).map(String::from));
    }
    Ok(tokens)
}

/// The health service name that stays SERVING while the process can answer; NOT_SERVING only once the
/// backend thread has died (a liveness probe: restart the process).
pub const LIVENESS_SERVICE: &str = "liveness";

/// The readiness services: "" (the whole server) and the critic service.
const READINESS_SERVICES: [&str; 2] = ["", <CriticServiceServer<CriticApi> as tonic::server::NamedService>::NAME];

/// What readiness and liveness are made of.
#[derive(Debug, Default, Clone, Copy)]
struct HealthFlags {
    loaded: bool,
    draining: bool,
    stalled: bool,
    dead: bool,
}

/// The one writer of the health statuses: readiness ("" and seeq.v1.CriticService) is SERVING only when the
/// model is loaded, the server is not draining and the backend is neither stalled nor dead; liveness only
/// goes NOT_SERVING when the backend is dead. A status is written only when it changes.
struct Health {
    reporter: HealthReporter,
    state: tokio::sync::Mutex<(HealthFlags, Option<(ServingStatus, ServingStatus)>)>,
}

impl Health {
    async fn new(reporter: HealthReporter) -> Arc<Self> {
        let health = Arc::new(Self { reporter, state: tokio::sync::Mutex::new((HealthFlags::default(), None)) });
        health.update(|_| {}).await;
        health
    }

    async fn update(&self, change: impl FnOnce(&mut HealthFlags)) {
        let mut state = self.state.lock().await;
        change(&mut state.0);
        let f = state.0;
        let serving = |yes: bool| if yes { ServingStatus::Serving } else { ServingStatus::NotServing };
        let ready = serving(f.loaded && !f.draining && !f.stalled && !f.dead);
        let live = serving(!f.dead);
        let (old_ready, old_live) = match state.1 {
            Some((r, l)) => (Some(r), Some(l)),
            None => (None, None),
        };
        if old_ready != Some(ready) {
            for name in READINESS_SERVICES {
                self.reporter.set_service_status(name, ready).await;
            }
        }
        if old_live != Some(live) {
            self.reporter.set_service_status(LIVENESS_SERVICE, live).await;
        }
        state.1 = Some((ready, live));
    }
}

/// Watches the backend thread: readiness NOT_SERVING while one batch has run longer than `stall` (None: no
/// stall check), and readiness and liveness NOT_SERVING for good once the thread has died.
async fn watchdog(backend: BackendMonitor, health: Arc<Health>, stall: Option<Duration>) {
    let period =
        stall.map_or(Duration::from_millis(500), |s| (s / 4).clamp(Duration::from_millis(50), Duration::from_secs(1)));
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut was_stalled = false;
    metrics::set_backend_health(true, false);
    loop {
        tick.tick().await;
        let state = backend.state();
        if !state.alive {
            if health.state.lock().await.0.draining {
                return; // the engine closed at the end of a drain
            }
            tracing::error!("watchdog: the backend thread has died: NOT_SERVING (readiness and liveness)");
            metrics::set_backend_health(false, false);
            health.update(|f| f.dead = true).await;
            return;
        }
        let stalled = matches!((stall, state.busy_for), (Some(limit), Some(busy)) if busy > limit);
        if stalled != was_stalled {
            if stalled {
                tracing::warn!(
                    busy_s = state.busy_for.map(|b| b.as_secs_f64()),
                    "watchdog: the backend has made no \
                    progress for longer than watchdog_stall_s: readiness NOT_SERVING"
                );
            } else {
                tracing::info!("watchdog: the backend made progress again");
            }
            metrics::set_backend_health(true, stalled);
            health.update(|f| f.stalled = stalled).await;
            was_stalled = stalled;
        }
    }
}

/// Aborts a task when dropped.
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Serves until `shutdown` resolves, then drains. `listener` is already bound; the model comes from
/// `loader` (NOT_SERVING until it is loaded and warmed up). Returns an error if the model cannot be loaded.
pub async fn serve(
    config: ServeConfig,
    listener: TcpListener,
    loader: Loader,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let (reporter, health_service) = tonic_health::server::health_reporter();
    let health = Health::new(reporter).await;
    metrics::set_request_log_level(config.request_log_level);
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;

    let robots = robot_tokens(&config)?;
    let admins = match &config.admin_token_file {
        None => Vec::new(),
        Some(file) => crate::push::read_admin_tokens(file)?,
    };
    // Robot auth stays off without robot tokens; when it is on, the admin token is accepted too.
    let tokens = if robots.is_empty() { Tokens::default() } else { Tokens::new(&robots, &admins) };
    if tokens.enabled() {
        tracing::info!(robot_tokens = tokens.robot_count(), "bearer-token auth is on");
    }
    let engine = Engine::start(config.engine());
    let stall = (config.watchdog_stall_s > 0).then(|| Duration::from_secs(config.watchdog_stall_s));
    let _watchdog = AbortOnDrop(tokio::spawn(watchdog(engine.monitor(), health.clone(), stall)));
    let slot = Arc::new(ModelSlot::default());
    let admin_config = admin::AdminConfig::from_serve(&config);
    if !admins.is_empty() {
        tracing::info!(store = %admin_config.store.display(), "checkpoint push is on (seeq.v1.CheckpointService)");
    }
    let (shutting_down, shutdown_seen) = tokio::sync::watch::channel(false);
    let checkpoints = admin::service(admin_config, slot.clone(), &robots, &admins, shutdown_seen)?;
    let preprocess_permits = match config.max_concurrent_preprocess {
        0 => std::thread::available_parallelism().map_or(2, |n| n.get()),
        n => n,
    };
    let api = CriticApi::new(slot.clone(), &config, preprocess_permits);
    // tonic refuses larger messages from their length prefix, before buffering them (answered
    // INVALID_ARGUMENT naming the limit, by the call layer).
    let critic = CriticServiceServer::new(api).max_decoding_message_size(config.max_request_bytes);
    let critic_tokens = tokens.clone();
    let critic = InterceptedService::new(critic, move |req: tonic::Request<()>| {
        critic_tokens.check(&req, Role::Robot).map(|()| req)
    });

    let seconds = |s: u64| (s > 0).then(|| Duration::from_secs(s));
    let calls = transport::CallLayer::new(engine, Duration::from_secs(config.request_timeout_s.max(1)));
    let mut builder = Server::builder()
        .max_concurrent_streams(config.max_concurrent_streams.max(1))
        .http2_keepalive_interval(seconds(config.http2_keepalive_interval_s))
        .http2_keepalive_timeout(seconds(config.http2_keepalive_timeout_s))
        .tcp_nodelay(true);
    if let Some(age) = seconds(config.max_connection_age_s) {
        builder = builder
            .max_connection_age(age)
            .max_connection_age_grace(Duration::from_secs(config.max_connection_age_grace_s));
    }
    if let Some((cert, key)) = config.tls() {
        let identity = Identity::from_pem(
            std::fs::read(cert).with_context(|| format!("reading {}", cert.display()))?,
            std::fs::read(key).with_context(|| format!("reading {}", key.display()))?,
        );
        builder = builder.tls_config(ServerTlsConfig::new().identity(identity))?;
        tracing::info!("TLS is on");
    }
    let addr = listener.local_addr()?;
    let limits = transport::ConnectionLimits {
        max_connections: config.max_connections.max(1),
        idle_timeout: Duration::from_secs(config.idle_timeout_s.max(1)),
    }
    .within_fd_limit();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let draining = Arc::new(tokio::sync::Notify::new());
    let drain_health = health.clone();
    let drain_started = draining.clone();
    let drain_signal = async move {
        tokio::select! {
            _ = shutdown => tracing::info!("shutdown requested: draining in-flight requests"),
            _ = stop_rx => {}
        }
        drain_health.update(|f| f.draining = true).await;
        let _ = shutting_down.send(true);
        drain_started.notify_one();
    };
    let in_flight = calls.in_flight();
    let server = builder
        .layer(calls)
        .add_service(health_service)
        .add_service(reflection)
        .add_service(critic)
        .add_service(checkpoints)
        .serve_with_incoming_shutdown(transport::incoming(listener, limits), drain_signal);
    tracing::info!(%addr, "gRPC listening (NOT_SERVING until the model is warmed up)");

    let load = async move {
        let model = tokio::task::spawn_blocking(move || {
            let started = std::time::Instant::now();
            let model = loader()?;
            metrics::record_model_load(started);
            warm_up(&model.critic).context("warm-up forward pass")?;
            anyhow::Ok(model)
        })
        .await??;
        let demo = model.critic.config.seeq.demo;
        let version = model.version.clone();
        log_lineage(&model);
        metrics::set_model_info(&version, demo, None);
        slot.swap(Arc::new(model));
        health.update(|f| f.loaded = true).await;
        tracing::info!(%version, "model loaded and warmed up: SERVING");
        anyhow::Ok(())
    };
    let drain_timeout = Duration::from_secs(config.drain_timeout_s);
    tokio::pin!(server);
    tokio::select! {
        result = &mut server => return result.context("gRPC server"),
        loaded = load => if let Err(e) = loaded {
            let _ = stop_tx.send(());
            let _ = tokio::time::timeout(drain_timeout, &mut server).await;
            return Err(e.context("loading the model"));
        },
    }
    // Done when no call is in flight (idle connections are not waited for), or at the drain timeout.
    let drained = async {
        draining.notified().await;
        let deadline = tokio::time::Instant::now() + drain_timeout;
        let mut quiet_polls = 0;
        while quiet_polls < 2 {
            if tokio::time::Instant::now() >= deadline {
                return false;
            }
            quiet_polls = if in_flight.load(std::sync::atomic::Ordering::Acquire) == 0 { quiet_polls + 1 } else { 0 };
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
        true
    };
    tokio::select! {
        result = server => result.context("gRPC server")?,
        done = drained => if !done {
            tracing::warn!(?drain_timeout, "drain timeout: exiting with requests still in flight");
        },
    }
    tracing::info!("drained; bye");
    Ok(())
}

/// Says in the log where the served weights come from, and warns when their scores cannot mean anything.
pub(crate) fn log_lineage(model: &ServedModel) {
    let seeq = &model.critic.config.seeq;
    let version = &model.version;
    if seeq.demo {
        tracing::warn!(
            %version,
            "serving a critic with RANDOM weights (the demo or a benchmark preset, not SeeQ-3B): its scores are \
             meaningless. Convert the SeeQ-3B checkpoint with tools/convert_orbax.py and pass --checkpoint DIR (or a \
             hub id), or serve a trained critic."
        );
    }
    match &seeq.trained {
        Some(t) if t.init_random => tracing::warn!(
            %version, init = %t.init, objective = %t.objective, steps = t.steps,
            "this critic was trained from random weights: check its evaluation (seeq eval) before it steers robots"
        ),
        Some(t) => {
            tracing::info!(%version, init = %t.init, objective = %t.objective, steps = t.steps, "trained critic")
        }
        None => {}
    }
}

/// Resolves on SIGTERM or SIGINT.
pub async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).expect("SIGTERM handler");
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}
