//! The server's transport, below the services: accepting connections within a cap and the process's
//! file-descriptor limit, closing idle connections, and what every call goes through before and after its
//! handler ([`CallLayer`]): its deadline, its admission into the engine's queue, and the statuses of requests
//! tonic refuses by itself.

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::Sleep;
use tonic::body::Body;
use tonic::transport::server::{Connected, TlsConnectInfo};

use super::metrics::count_refused;
use super::status::Failure;
use crate::engine::{Admission, Engine, ServedModel};

/// File descriptors kept free for everything else the process opens (model files, the store, metrics).
pub const RESERVED_FDS: u64 = 64;

/// How connections are accepted and kept.
#[derive(Debug, Clone)]
pub struct ConnectionLimits {
    /// Most open connections; more are accepted and closed at once (shed), so that clients fail fast.
    pub max_connections: usize,
    /// A connection with no call in progress for this long is closed.
    pub idle_timeout: Duration,
}

impl ConnectionLimits {
    /// `max_connections`, lowered to fit the process's file-descriptor limit.
    pub fn within_fd_limit(self) -> Self {
        let fds = rlimit::getrlimit(rlimit::Resource::NOFILE).map(|(soft, _)| soft).unwrap_or(u64::MAX);
        let fit = fds.saturating_sub(RESERVED_FDS).max(1) as usize;
        if fit < self.max_connections {
            tracing::warn!(
                max_connections = self.max_connections,
                open_files_limit = fds,
                lowered_to = fit,
                "max_connections lowered to fit the open-files limit (raise it with ulimit -n)"
            );
        }
        Self { max_connections: self.max_connections.min(fit), ..self }
    }
}

/// The accepted connections of `listener`, as tonic's incoming stream. Accept errors (e.g. the descriptor limit)
/// are waited out, never spun on; connections beyond the cap are closed at once; the listener closes when the
/// server stops taking connections.
pub fn incoming(
    listener: TcpListener,
    limits: ConnectionLimits,
) -> tokio_stream::wrappers::ReceiverStream<std::io::Result<Conn>> {
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    tokio::spawn(async move {
        let mut last_warning: Option<Instant> = None;
        loop {
            let accepted = tokio::select! {
                _ = tx.closed() => return,
                accepted = listener.accept() => accepted,
            };
            match accepted {
                Ok((socket, peer)) => match slots.clone().try_acquire_owned() {
                    Ok(permit) => {
                        let _ = socket.set_nodelay(true);
                        if tx.send(Ok(Conn::new(socket, peer, permit, limits.idle_timeout))).await.is_err() {
                            return;
                        }
                    }
                    Err(_) => {
                        metrics::counter!("seeq_connections_shed_total").increment(1);
                        drop(socket);
                    }
                },
                Err(e) => {
                    // EMFILE and friends: nothing can be accepted until a descriptor is freed; wait rather than
                    // spin, and say so at most every 10 s.
                    if last_warning.is_none_or(|t| t.elapsed() > Duration::from_secs(10)) {
                        tracing::warn!(error = %e, "cannot accept connections; backing off");
                        last_warning = Some(Instant::now());
                    }
                    metrics::counter!("seeq_accept_errors_total").increment(1);
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

/// What calls are in progress on a connection, and since when it has had none.
#[derive(Debug)]
struct Activity {
    opened: Instant,
    /// Milliseconds after `opened` of the last call's start or end.
    last_ms: AtomicU64,
    active: AtomicUsize,
}

impl Activity {
    fn touch(&self) {
        self.last_ms.store(self.opened.elapsed().as_millis() as u64, Ordering::Release);
    }

    /// When the connection becomes idle-expired, if no call is in progress.
    fn expires(&self, idle: Duration) -> Option<Instant> {
        (self.active.load(Ordering::Acquire) == 0)
            .then(|| self.opened + Duration::from_millis(self.last_ms.load(Ordering::Acquire)) + idle)
    }
}

/// Marks a call in progress (on its connection, and in the server's count) until dropped, with the response body
/// for streams.
struct CallGuard {
    connection: Option<Arc<Activity>>,
    server: Arc<AtomicUsize>,
}

impl CallGuard {
    fn start(connection: Option<Arc<Activity>>, server: Arc<AtomicUsize>) -> Self {
        if let Some(c) = &connection {
            c.active.fetch_add(1, Ordering::AcqRel);
            c.touch();
        }
        server.fetch_add(1, Ordering::AcqRel);
        Self { connection, server }
    }
}

impl Drop for CallGuard {
    fn drop(&mut self) {
        if let Some(c) = &self.connection {
            c.touch();
            c.active.fetch_sub(1, Ordering::AcqRel);
        }
        self.server.fetch_sub(1, Ordering::AcqRel);
    }
}

/// What tonic records about a connection in each request's extensions.
#[derive(Debug, Clone)]
pub struct ConnInfo {
    pub remote_addr: SocketAddr,
    activity: Arc<Activity>,
}

/// One accepted TCP connection: reads end (EOF) once it has been idle for the idle timeout, which makes the
/// HTTP/2 server close it; it gives its slot back when dropped.
pub struct Conn {
    socket: TcpStream,
    info: ConnInfo,
    idle: Duration,
    timer: Pin<Box<Sleep>>,
    _slot: OwnedSemaphorePermit,
}

impl Conn {
    fn new(socket: TcpStream, remote_addr: SocketAddr, slot: OwnedSemaphorePermit, idle: Duration) -> Self {
        let activity =
            Arc::new(Activity { opened: Instant::now(), last_ms: AtomicU64::new(0), active: AtomicUsize::new(0) });
        metrics::gauge!("seeq_connections_open").increment(1.0);
        let timer = Box::pin(tokio::time::sleep(idle));
        Self { socket, info: ConnInfo { remote_addr, activity }, idle, timer, _slot: slot }
    }
}

impl Drop for Conn {
    fn drop(&mut self) {
        metrics::gauge!("seeq_connections_open").decrement(1.0);
    }
}

impl Connected for Conn {
    type ConnectInfo = ConnInfo;
    fn connect_info(&self) -> ConnInfo {
        self.info.clone()
    }
}

impl AsyncRead for Conn {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<std::io::Result<()>> {
        let expires = self.info.activity.expires(self.idle);
        if expires.is_some_and(|at| at <= Instant::now()) {
            metrics::counter!("seeq_connections_idle_closed_total").increment(1);
            return Poll::Ready(Ok(())); // EOF
        }
        let this = &mut *self;
        let read = Pin::new(&mut this.socket).poll_read(cx, buf);
        if read.is_pending() {
            if let Some(at) = expires {
                // Wake up at the expiry to end the connection if nothing happened meanwhile.
                this.timer.as_mut().reset(at.into());
                if std::future::Future::poll(this.timer.as_mut(), cx).is_ready() {
                    cx.waker().wake_by_ref();
                }
            }
        }
        read
    }
}

impl AsyncWrite for Conn {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.socket).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.socket).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.socket).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.socket).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.socket.is_write_vectored()
    }
}

/// A call's deadline: its `grpc-timeout`, brought forward by a small margin (a tenth of the timeout, at most
/// 5 ms) so that our DEADLINE_EXCEEDED reaches the client before its own timer and before tonic's transport
/// cancels the call with a generic CANCELLED. Put in the request's extensions by [`CallLayer`].
#[derive(Debug, Clone, Copy)]
pub struct Deadline(pub Instant);

/// The queue place a critic call was admitted with, taken by [`CallLayer`] before the request body is read;
/// the handler takes it out of the request's extensions.
#[derive(Clone)]
pub struct Admitted(Arc<Mutex<Option<Admission<ServedModel>>>>);

impl Admitted {
    pub fn take(&self) -> Option<Admission<ServedModel>> {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).take()
    }
}

fn parse_grpc_timeout(value: &str) -> Option<Duration> {
    let (digits, unit) = value.split_at(value.len().checked_sub(1)?);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// Calls of the critic service: the ones admitted into the engine's queue and bounded by `request_timeout`.
const CRITIC_PREFIX: &str = "/seeq.v1.CriticService/";

/// The method name of a call's path (`/seeq.v1.CriticService/ScoreCandidates` -> `ScoreCandidates`).
fn rpc_name(path: &str) -> &str {
    path.rsplit('/').next().unwrap_or(path)
}

fn is_queued_work(path: &str) -> bool {
    path.strip_prefix(CRITIC_PREFIX).is_some_and(|m| m == "ScoreCandidates" || m == "DecodeSubtask")
}

/// What every call goes through around its handler:
/// - the activity of its connection is tracked (for the idle timeout) until its response body ends;
/// - its `grpc-timeout` becomes a [`Deadline`]; an already expired one is answered DEADLINE_EXCEEDED at once;
/// - critic calls are bounded by `request_timeout` (a slow or never-ending body is cut), and ScoreCandidates /
///   DecodeSubtask take their queue place before their body is read: a full queue answers RESOURCE_EXHAUSTED
///   without reading, decoding or preprocessing anything;
/// - statuses tonic produces for requests it cannot read are made the documented ones (`status::transport`).
#[derive(Clone)]
pub struct CallLayer {
    engine: Engine<ServedModel>,
    request_timeout: Duration,
    in_flight: Arc<AtomicUsize>,
}

impl CallLayer {
    pub fn new(engine: Engine<ServedModel>, request_timeout: Duration) -> Self {
        Self { engine, request_timeout, in_flight: Arc::default() }
    }

    /// Calls in progress on every connection (responses not yet fully sent).
    pub fn in_flight(&self) -> Arc<AtomicUsize> {
        self.in_flight.clone()
    }
}

impl<S> tower::Layer<S> for CallLayer {
    type Service = Calls<S>;
    fn layer(&self, inner: S) -> Calls<S> {
        Calls { inner, layer: self.clone() }
    }
}

#[derive(Clone)]
pub struct Calls<S> {
    inner: S,
    layer: CallLayer,
}

type BoxFuture<T> = Pin<Box<dyn std::future::Future<Output = T> + Send>>;

fn activity_of(request: &http::Request<Body>) -> Option<Arc<Activity>> {
    let ext = request.extensions();
    ext.get::<ConnInfo>()
        .or_else(|| ext.get::<TlsConnectInfo<ConnInfo>>().map(TlsConnectInfo::get_ref))
        .map(|c| c.activity.clone())
}

impl<S> tower::Service<http::Request<Body>> for Calls<S>
where
    S: tower::Service<http::Request<Body>, Response = http::Response<Body>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = S::Error;
    type Future = BoxFuture<Result<http::Response<Body>, S::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: http::Request<Body>) -> Self::Future {
        // The clone that was made ready is the one to call.
        let mut inner = self.inner.clone();
        std::mem::swap(&mut self.inner, &mut inner);
        let layer = self.layer.clone();
        let guard = CallGuard::start(activity_of(&request), layer.in_flight.clone());
        let path = request.uri().path().to_string();
        let now = Instant::now();
        let timeout = request.headers().get("grpc-timeout").and_then(|v| v.to_str().ok()).and_then(parse_grpc_timeout);
        let deadline = timeout.map(|t| now.checked_add(t - (t / 10).min(Duration::from_millis(5))).unwrap_or(now));
        if let Some(d) = deadline {
            request.extensions_mut().insert(Deadline(d));
        }
        let critic = path.starts_with(CRITIC_PREFIX);
        Box::pin(async move {
            let refuse = |failure: Failure| {
                count_refused(rpc_name(&path), &failure);
                failure.status.into_http()
            };
            if deadline.is_some_and(|d| d <= now) {
                return Ok(with_guard(refuse(Failure::deadline_passed()), guard));
            }
            if is_queued_work(&path) {
                match layer.engine.admit() {
                    Ok(admission) => {
                        request.extensions_mut().insert(Admitted(Arc::new(Mutex::new(Some(admission)))));
                    }
                    Err(e) => return Ok(with_guard(refuse(e.into()), guard)),
                }
            }
            let limit = match (critic, deadline) {
                (true, Some(d)) => Some(d.min(now + layer.request_timeout)),
                (true, None) => Some(now + layer.request_timeout),
                (false, d) => d,
            };
            let call = inner.call(request);
            let response = match limit {
                None => call.await?,
                Some(limit) => match tokio::time::timeout_at(limit.into(), call).await {
                    Ok(response) => response?,
                    Err(_) if deadline == Some(limit) => refuse(Failure::deadline_passed()),
                    Err(_) => refuse(Failure::request_timed_out(layer.request_timeout)),
                },
            };
            // A request tonic could not read never reached a handler: give it the documented status.
            let response =
                match tonic::Status::from_header_map(response.headers()).as_ref().and_then(Failure::from_transport) {
                    Some(failure) => refuse(failure),
                    None => response,
                };
            Ok(with_guard(response, guard))
        })
    }
}

/// Keeps `guard` (the call in progress) alive until the response body ends.
fn with_guard(response: http::Response<Body>, guard: CallGuard) -> http::Response<Body> {
    response.map(|body| Body::new(Guarded { body, _guard: guard }))
}

struct Guarded {
    body: Body,
    _guard: CallGuard,
}

impl http_body::Body for Guarded {
    type Data = bytes::Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<bytes::Bytes>, tonic::Status>>> {
        Pin::new(&mut self.body).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.body.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeouts_parse_in_every_unit() {
        assert_eq!(parse_grpc_timeout("250m"), Some(Duration::from_millis(250)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout("99999u"), Some(Duration::from_micros(99999)));
        assert_eq!(parse_grpc_timeout("7n"), Some(Duration::from_nanos(7)));
        assert_eq!(parse_grpc_timeout("10x"), None);
        assert_eq!(parse_grpc_timeout(""), None);
    }

    #[test]
    fn only_scoring_and_decoding_take_a_queue_place() {
        assert!(is_queued_work("/seeq.v1.CriticService/ScoreCandidates"));
        assert!(is_queued_work("/seeq.v1.CriticService/DecodeSubtask"));
        assert!(!is_queued_work("/seeq.v1.CriticService/GetModelInfo"));
        assert!(!is_queued_work("/seeq.v1.CheckpointService/PushCheckpoint"));
        assert!(!is_queued_work("/grpc.health.v1.Health/Check"));
    }

    #[test]
    fn a_connection_expires_only_when_no_call_is_in_progress() {
        let activity =
            Arc::new(Activity { opened: Instant::now(), last_ms: AtomicU64::new(0), active: AtomicUsize::new(0) });
        let idle = Duration::from_secs(5);
        assert!(activity.expires(idle).is_some());
        let server = Arc::new(AtomicUsize::new(0));
        let call = CallGuard::start(Some(activity.clone()), server.clone());
        assert_eq!(activity.expires(idle), None, "a call is in progress");
        assert_eq!(server.load(Ordering::Acquire), 1);
        drop(call);
        assert_eq!(server.load(Ordering::Acquire), 0);
        let at = activity.expires(idle).unwrap();
        assert!(at >= activity.opened + idle, "the idle period restarts when the call ends");
    }
}
