//! `CriticClient`: the generated tonic client behind deadlines, retries on UNAVAILABLE, TLS and tokens.

use std::future::Future;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::time::Instant;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Response, Status};

use crate::proto::v1 as pb;
use crate::proto::v1::critic_service_client::CriticServiceClient;
use crate::types::{Candidates, DecodeResult, ModelInfo, Observation, ScoreOptions, ScoreResult};
use crate::ClientError;

/// Retries on UNAVAILABLE only: `retries` more tries, sleeping `initial_backoff * multiplier^i` (capped at
/// `max_backoff`), scaled by a random factor in [1 - jitter, 1], and never past the call's deadline.
#[derive(Debug, Clone, PartialEq)]
pub struct RetryPolicy {
    pub retries: u32,
    pub initial_backoff: Duration,
    pub max_backoff: Duration,
    pub multiplier: f64,
    pub jitter: f64,
}

impl Default for RetryPolicy {
    fn default() -> Self {
        Self {
            retries: 3,
            initial_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(2),
            multiplier: 2.0,
            jitter: 0.2,
        }
    }
}

impl RetryPolicy {
    /// No retries at all.
    pub fn none() -> Self {
        Self { retries: 0, ..Self::default() }
    }

    /// The pause before retry number `attempt` (0-based).
    pub fn delay(&self, attempt: u32) -> Duration {
        let base = self.initial_backoff.as_secs_f64() * self.multiplier.powi(attempt as i32);
        let base = base.min(self.max_backoff.as_secs_f64());
        Duration::from_secs_f64(base * (1.0 - self.jitter.clamp(0.0, 1.0) * rand::random::<f64>()))
    }
}

/// TLS to the critic: trust `ca_pem` (PEM roots) or, without it, the public web roots; check the server's
/// certificate for `domain` (default: the URL's host).
#[derive(Debug, Clone, Default)]
pub struct TlsOptions {
    pub ca_pem: Option<Vec<u8>>,
    pub domain: Option<String>,
}

/// How to reach the critic.
#[derive(Debug, Clone)]
pub struct ClientOptions {
    /// TLS; also turned on by an `https://` URL.
    pub tls: Option<TlsOptions>,
    /// Bearer token for servers with robot auth on (sent as `authorization: Bearer <token>`).
    pub token: Option<String>,
    /// Default deadline of each call, retries included. None: no deadline.
    pub timeout: Option<Duration>,
    /// Limit on establishing the connection.
    pub connect_timeout: Duration,
    pub retry: RetryPolicy,
}

impl Default for ClientOptions {
    fn default() -> Self {
        Self {
            tls: None,
            token: None,
            timeout: Some(Duration::from_secs(10)),
            connect_timeout: Duration::from_secs(5),
            retry: RetryPolicy::default(),
        }
    }
}

impl ClientOptions {
    pub fn token(mut self, token: impl Into<String>) -> Self {
        self.token = Some(token.into());
        self
    }

    pub fn timeout(mut self, timeout: Option<Duration>) -> Self {
        self.timeout = timeout;
        self
    }

    pub fn retry(mut self, retry: RetryPolicy) -> Self {
        self.retry = retry;
        self
    }

    pub fn tls(mut self, tls: TlsOptions) -> Self {
        self.tls = Some(tls);
        self
    }
}

/// One replica of the critic: its connection, and whether it is out of the rotation (it failed a call with
/// UNAVAILABLE; a background probe puts it back once it answers).
struct Replica {
    client: CriticServiceClient<Channel>,
    down: AtomicBool,
}

/// The replicas a client balances over, round-robin.
struct Replicas {
    replicas: Vec<Replica>,
    next: AtomicUsize,
}

impl Replicas {
    /// The next replica in turn that is up (when none is, the next in turn all the same).
    fn pick(&self) -> usize {
        let n = self.replicas.len();
        if n == 1 {
            return 0;
        }
        let start = self.next.fetch_add(1, Ordering::Relaxed) % n;
        (0..n).map(|i| (start + i) % n).find(|&i| !self.replicas[i].down.load(Ordering::Relaxed)).unwrap_or(start)
    }
}

/// A client of the critic: one server, or several replicas balanced round-robin. Cheap to clone; clones
/// share the connections.
#[derive(Clone)]
pub struct CriticClient {
    replicas: Arc<Replicas>,
    auth: Option<MetadataValue<Ascii>>,
    timeout: Option<Duration>,
    retry: RetryPolicy,
    url: String,
    /// The last ModelInfo, shared by clones: `score` asks for it once, for the default embodiment.
    info: Arc<Mutex<Option<Arc<ModelInfo>>>>,
}

impl std::fmt::Debug for CriticClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CriticClient").field("url", &self.url).field("timeout", &self.timeout).finish()
    }
}

impl CriticClient {
    /// A client of the critic at `url` ("host:port", "http://host:port" or "https://host:port"), or of
    /// several replicas listed comma-separated ("10.0.0.1:50051,10.0.0.2:50051"), as [`connect_many`] does:
    /// the same string works here, in the Python client and in `seeq-steer-proxy --critic`.
    ///
    /// The connection is made on the first call (and remade after failures), so a server that is not up
    /// yet gives UNAVAILABLE there, which is retried.
    ///
    /// [`connect_many`]: CriticClient::connect_many
    pub async fn connect(url: &str, options: ClientOptions) -> Result<Self, ClientError> {
        Self::connect_many(url.split(','), options).await
    }

    /// A client of several replicas of the critic, one URL each (the forms [`connect`] takes), balanced
    /// round-robin: each call (and each retry) goes to the next replica in turn. A replica that fails a call
    /// with UNAVAILABLE, or whose connection closes under the call (a replica stopping), leaves the rotation
    /// and is probed in the background (GetModelInfo, backing off as the retry policy does, up to its
    /// `max_backoff`) until it answers, then rejoins; the failed call is retried under the retry policy on
    /// the next replica. So a listed replica that starts late gets calls within `max_backoff` of coming up,
    /// and one that stops costs no call. Each connection is remade when it ends (the server's GOAWAY at its
    /// max connection age). One URL is the plain single connection of [`connect`]. Host names are resolved
    /// when each connection is made; a `dns:///` target (every address of one name) is not supported:
    /// list the replicas.
    ///
    /// [`connect`]: CriticClient::connect
    pub async fn connect_many<I, S>(urls: I, options: ClientOptions) -> Result<Self, ClientError>
    where
        I: IntoIterator<Item = S>,
        S: AsRef<str>,
    {
        let mut endpoints = Vec::new();
        let mut shown = Vec::new();
        for url in urls {
            let url = url.as_ref().trim();
            if url.is_empty() {
                return Err(ClientError::Config("an empty critic URL".into()));
            }
            let (endpoint, url) = endpoint(url, &options)?;
            endpoints.push(endpoint);
            shown.push(url);
        }
        let auth = match &options.token {
            Some(token) => Some(
                format!("Bearer {token}")
                    .parse::<MetadataValue<Ascii>>()
                    .map_err(|_| ClientError::Config("the token must be printable ASCII".into()))?,
            ),
            None => None,
        };
        if endpoints.is_empty() {
            return Err(ClientError::Config("no critic URL".into()));
        }
        let replicas = endpoints
            .into_iter()
            .map(|e| Replica {
                client: CriticServiceClient::new(e.connect_lazy()).max_decoding_message_size(64 << 20),
                down: AtomicBool::new(false),
            })
            .collect();
        Ok(Self {
            replicas: Arc::new(Replicas { replicas, next: AtomicUsize::new(0) }),
            auth,
            timeout: options.timeout,
            retry: options.retry,
            url: shown.join(","),
            info: Arc::default(),
        })
    }

    /// The critic's URL; with several replicas, their URLs comma-separated.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The same client with another default deadline (e.g. for one call: `client.with_timeout(..).score(..)`).
    pub fn with_timeout(&self, timeout: Option<Duration>) -> Self {
        Self { timeout, ..self.clone() }
    }

    /// The same client with another retry policy.
    pub fn with_retry(&self, retry: RetryPolicy) -> Self {
        Self { retry, ..self.clone() }
    }

    /// The generated tonic client on the same connection, for anything the ergonomic layer does not cover
    /// (with several replicas, the next one's in turn).
    pub fn grpc(&self) -> CriticServiceClient<Channel> {
        self.replicas.replicas[self.replicas.pick()].client.clone()
    }

    /// Takes replica `index` out of the rotation, and probes it (GetModelInfo, backing off as the retry
    /// policy does, up to its `max_backoff`) until it answers, then puts it back.
    fn eject(&self, index: usize) {
        let replica = &self.replicas.replicas[index];
        if self.replicas.replicas.len() == 1 || replica.down.swap(true, Ordering::Relaxed) {
            return; // alone (nowhere else to go), or already out and probed
        }
        let Ok(runtime) = tokio::runtime::Handle::try_current() else {
            replica.down.store(false, Ordering::Relaxed);
            return;
        };
        let (replicas, auth, retry) = (self.replicas.clone(), self.auth.clone(), self.retry.clone());
        runtime.spawn(async move {
            let replica = &replicas.replicas[index];
            let mut attempt = 0;
            loop {
                tokio::time::sleep(retry.delay(attempt)).await;
                attempt = (attempt + 1).min(16);
                let mut req = tonic::Request::new(pb::GetModelInfoRequest {});
                req.set_timeout(retry.max_backoff.max(Duration::from_secs(1)));
                if let Some(auth) = &auth {
                    req.metadata_mut().insert("authorization", auth.clone());
                }
                match replica.client.clone().get_model_info(req).await {
                    Err(status) if is_unavailable(&status) => continue,
                    _ => break, // it answers (an error other than UNAVAILABLE is an answer too)
                }
            }
            replica.down.store(false, Ordering::Relaxed);
        });
    }

    /// Describes the model being served (and remembers it, for `score`'s default embodiment).
    pub async fn model_info(&self) -> Result<ModelInfo, ClientError> {
        let info: ModelInfo = self.get_model_info_raw(pb::GetModelInfoRequest {}).await?.into();
        *self.info.lock().unwrap() = Some(Arc::new(info.clone()));
        Ok(info)
    }

    /// The remembered ModelInfo, asked for on first use.
    async fn cached_model_info(&self) -> Result<Arc<ModelInfo>, ClientError> {
        if let Some(info) = self.info.lock().unwrap().clone() {
            return Ok(info);
        }
        Ok(Arc::new(self.model_info().await?))
    }

    /// Decodes the robot's active subtask.
    pub async fn decode_subtask(&self, observation: &Observation) -> Result<DecodeResult, ClientError> {
        let request = pb::DecodeSubtaskRequest { observation: Some(observation.to_proto()) };
        Ok(self.decode_subtask_raw(request).await?.into())
    }

    /// Scores the candidates; decodes the subtask first when `options.subtask` is None. An observation
    /// without an embodiment gets the critic's only one unless the actions are normalized (an
    /// `InvalidInput` naming them when the critic has several).
    pub async fn score(
        &self,
        observation: &Observation,
        candidates: &Candidates,
        options: &ScoreOptions,
    ) -> Result<ScoreResult, ClientError> {
        let mut observation = observation.to_proto();
        if observation.embodiment.is_empty() && !options.normalized {
            observation.embodiment = default_embodiment(&self.cached_model_info().await?.embodiments)?;
        }
        let request = pb::ScoreCandidatesRequest {
            observation: Some(observation),
            subtask: options.subtask.clone(),
            candidates: Some(candidates.to_proto()),
            valid_steps: options.valid_steps,
            normalized: options.normalized,
        };
        Ok(self.score_candidates_raw(request).await?.into())
    }

    /// GetModelInfo with a proto request, with the client's deadline, retries and token.
    pub async fn get_model_info_raw(
        &self,
        request: pb::GetModelInfoRequest,
    ) -> Result<pb::GetModelInfoResponse, ClientError> {
        self.call("GetModelInfo", request, |mut c, r| async move { c.get_model_info(r).await }).await
    }

    /// DecodeSubtask with a proto request, with the client's deadline, retries and token.
    pub async fn decode_subtask_raw(
        &self,
        request: pb::DecodeSubtaskRequest,
    ) -> Result<pb::DecodeSubtaskResponse, ClientError> {
        self.call("DecodeSubtask", request, |mut c, r| async move { c.decode_subtask(r).await }).await
    }

    /// ScoreCandidates with a proto request, with the client's deadline, retries and token.
    pub async fn score_candidates_raw(
        &self,
        request: pb::ScoreCandidatesRequest,
    ) -> Result<pb::ScoreCandidatesResponse, ClientError> {
        self.call("ScoreCandidates", request, |mut c, r| async move { c.score_candidates(r).await }).await
    }

    /// One RPC under the deadline (covering every try), retried with backoff on UNAVAILABLE only.
    async fn call<Req, Resp, F, Fut>(&self, rpc: &str, request: Req, send: F) -> Result<Resp, ClientError>
    where
        Req: Clone,
        F: Fn(CriticServiceClient<Channel>, tonic::Request<Req>) -> Fut,
        Fut: Future<Output = Result<Response<Resp>, Status>>,
    {
        let deadline = self.timeout.map(|t| Instant::now() + t);
        let expired = || {
            ClientError::DeadlineExceeded(format!(
                "{rpc}: the {:?} deadline passed before the critic answered",
                self.timeout.unwrap_or_default()
            ))
        };
        let mut attempt = 0;
        loop {
            let remaining = match deadline {
                Some(d) if Instant::now() >= d => return Err(expired()),
                Some(d) => Some(d - Instant::now()),
                None => None,
            };
            let mut req = tonic::Request::new(request.clone());
            if let Some(r) = remaining {
                req.set_timeout(r);
            }
            if let Some(auth) = &self.auth {
                req.metadata_mut().insert("authorization", auth.clone());
            }
            let index = self.replicas.pick();
            let reply = send(self.replicas.replicas[index].client.clone(), req);
            let reply = match remaining {
                Some(r) => tokio::time::timeout(r, reply).await.map_err(|_| expired())?,
                None => reply.await,
            };
            let err = match reply {
                Ok(response) => return Ok(response.into_inner()),
                // tonic enforces the grpc-timeout it sends, racing the timer above: same deadline, same error.
                Err(status) if status.code() == tonic::Code::Cancelled && status.message() == "Timeout expired" => {
                    return Err(expired())
                }
                Err(status) if is_unavailable(&status) => {
                    self.eject(index);
                    ClientError::Unavailable(status.message().to_string())
                }
                Err(status) => ClientError::from(status),
            };
            if !matches!(err, ClientError::Unavailable(_)) || attempt >= self.retry.retries {
                return Err(err);
            }
            let pause = self.retry.delay(attempt);
            if deadline.is_some_and(|d| Instant::now() + pause >= d) {
                return Err(err);
            }
            tokio::time::sleep(pause).await;
            attempt += 1;
        }
    }
}

/// UNAVAILABLE, or the call failed in the transport without an answer from the server (the connection closed
/// under it: a replica stopping, a connection ended at its max age), which tonic reports as CANCELLED or UNKNOWN
/// with the transport error as source. A status the server sent has no source.
fn is_unavailable(status: &Status) -> bool {
    match status.code() {
        tonic::Code::Unavailable => true,
        tonic::Code::Cancelled | tonic::Code::Unknown => std::error::Error::source(status).is_some(),
        _ => false,
    }
}

/// One critic URL as a lazily connected tonic endpoint with the options' TLS, and the URL with its scheme.
fn endpoint(url: &str, options: &ClientOptions) -> Result<(Endpoint, String), ClientError> {
    if url.starts_with("dns:") || url.starts_with("ipv4:") || url.starts_with("ipv6:") {
        return Err(ClientError::Config(format!(
            "critic URL {url:?}: gRPC resolver targets are not supported; list the replicas' URLs comma-separated"
        )));
    }
    let tls = options.tls.clone().or_else(|| url.starts_with("https://").then(TlsOptions::default));
    let url = if url.contains("://") {
        url.to_string()
    } else {
        format!("{}://{url}", if tls.is_some() { "https" } else { "http" })
    };
    let mut endpoint = Endpoint::from_shared(url.clone())
        .map_err(|e| ClientError::Config(format!("bad critic URL {url:?}: {e}")))?
        .connect_timeout(options.connect_timeout)
        .tcp_nodelay(true);
    if let Some(tls) = tls {
        let mut config = ClientTlsConfig::new();
        config = match &tls.ca_pem {
            Some(pem) => config.ca_certificate(Certificate::from_pem(pem)),
            None => config.with_webpki_roots(),
        };
        if let Some(domain) = &tls.domain {
            config = config.domain_name(domain.clone());
        }
        endpoint = endpoint.tls_config(config).map_err(|e| ClientError::Config(format!("TLS: {e}")))?;
    }
    Ok((endpoint, url))
}

/// The embodiment for an observation that names none: the critic's only one ("" when it has none, for the
/// server to refuse); with several, an error naming them, since each has its own normalization.
fn default_embodiment(embodiments: &[String]) -> Result<String, ClientError> {
    match embodiments {
        [] => Ok(String::new()),
        [only] => Ok(only.clone()),
        several => Err(ClientError::InvalidInput(format!(
            "embodiment: the critic has several, {several:?}; name one with Observation::embodiment"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_embodiment_is_the_only_one_or_an_error_naming_the_choices() {
        let names = |n: &[&str]| n.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(default_embodiment(&names(&["bimanual_eef"])).unwrap(), "bimanual_eef");
        assert_eq!(default_embodiment(&[]).unwrap(), "");
        let err = default_embodiment(&names(&["aloha_eef", "galaxea_r1"])).unwrap_err();
        assert!(
            matches!(&err, ClientError::InvalidInput(m) if m.contains(r#"several, ["aloha_eef", "galaxea_r1"]"#)),
            "{err:?}"
        );
    }

    #[test]
    fn backoff_grows_to_its_cap_with_bounded_jitter() {
        let policy = RetryPolicy { jitter: 0.0, ..RetryPolicy::default() };
        let delays: Vec<u128> = (0..7).map(|i| policy.delay(i).as_millis()).collect();
        assert_eq!(delays, vec![100, 200, 400, 800, 1600, 2000, 2000]);
        let jittered = RetryPolicy::default();
        for i in 0..50 {
            let d = jittered.delay(i % 3).as_secs_f64();
            let base = 0.1 * 2f64.powi((i % 3) as i32);
            assert!(d <= base + 1e-9 && d >= base * 0.8 - 1e-9, "{d} vs {base}");
        }
    }

    #[tokio::test]
    async fn bad_options_are_config_errors() {
        let err = CriticClient::connect("http://[not a url", ClientOptions::default()).await.unwrap_err();
        assert!(matches!(err, ClientError::Config(_)), "{err:?}");
        let err = CriticClient::connect("127.0.0.1:1", ClientOptions::default().token("bad\ntoken")).await.unwrap_err();
        assert!(matches!(err, ClientError::Config(m) if m.contains("ASCII")));
        let client = CriticClient::connect("127.0.0.1:1", ClientOptions::default()).await.unwrap();
        assert_eq!(client.url(), "http://127.0.0.1:1");
        let several =
            CriticClient::connect("127.0.0.1:1, https://127.0.0.2:1", ClientOptions::default()).await.unwrap();
        assert_eq!(several.url(), "http://127.0.0.1:1,https://127.0.0.2:1");
        let listed =
            CriticClient::connect_many(["127.0.0.1:1", "127.0.0.2:1"], ClientOptions::default()).await.unwrap();
        assert_eq!(listed.url(), "http://127.0.0.1:1,http://127.0.0.2:1");
        for bad in ["127.0.0.1:1,", "dns:///critic:1"] {
            let err = CriticClient::connect(bad, ClientOptions::default()).await.unwrap_err();
            assert!(matches!(err, ClientError::Config(_)), "{bad}: {err:?}");
        }
        let none: [&str; 0] = [];
        assert!(matches!(
            CriticClient::connect_many(none, ClientOptions::default()).await,
            Err(ClientError::Config(_))
        ));
    }
}
