//! `seeq bench`: a fleet load generator. K simulated robots each replan at R Hz, sending N candidate
//! chunks per call and leaving the subtask out (so the critic decodes it) on every k-th call. Without
//! `--target` it starts the server itself, twice — with batching and with `max_batch_size = 1` — and runs
//! the same load against both, so the gain from batching is measured side by side in one run.

use std::sync::Arc;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use tokio::sync::Mutex;
use tonic::transport::Channel;

use crate::config::ServeConfig;
use crate::proto::v1 as pb;
use crate::proto::v1::critic_service_client::CriticServiceClient;

#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// A running server (host:port). Unset: start one in process, with and without batching.
    #[arg(long)]
    pub target: Option<String>,
    /// Its metrics endpoint (http://host:port/metrics), to report the mean batch size.
    #[arg(long)]
    pub metrics_url: Option<String>,
    /// Checkpoint for the in-process servers (default: the built-in demo).
    #[arg(long)]
    pub checkpoint: Option<String>,
    /// With no --target: run only the unbatched server.
    #[arg(long)]
    pub no_batching: bool,
    /// Simulated robots.
    #[arg(long, default_value_t = 8)]
    pub robots: usize,
    /// Replanning rate per robot.
    #[arg(long, default_value_t = 2.0)]
    pub rate_hz: f64,
    /// Candidates per call.
    #[arg(long, default_value_t = 8)]
    pub candidates: usize,
    /// Decode the subtask on every k-th call (0: never).
    #[arg(long, default_value_t = 4)]
    pub decode_every: usize,
    /// Seconds of load per run.
    #[arg(long, default_value_t = 10.0)]
    pub duration_s: f64,
    /// With no --target: the in-process servers' max_queue (default: the serve default), to measure overload.
    #[arg(long)]
    pub max_queue: Option<usize>,
}

#[derive(Debug, Default)]
struct Tally {
    latencies: Vec<Duration>,
    /// How long RESOURCE_EXHAUSTED answers took (overload is refused; it must be refused fast).
    refused: Vec<Duration>,
    candidates: usize,
    errors: usize,
    first_error: Option<String>,
}

/// One phase's figures.
#[derive(Debug)]
pub struct BenchReport {
    pub label: String,
    pub requests: usize,
    pub errors: usize,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub candidates_per_s: f64,
    pub mean_batch: Option<f64>,
    pub first_error: Option<String>,
    /// Calls answered RESOURCE_EXHAUSTED, and the median and p99 time to that answer.
    pub refused: usize,
    pub refused_p50_ms: f64,
    pub refused_p99_ms: f64,
    /// Calls the fleet would have made at its rate (robots x rate x duration).
    pub offered: usize,
}

impl BenchReport {
    /// Robots wait for each reply before their next call, so a saturated server (or load generator) makes
    /// fewer calls than offered: then the figures are of a closed loop, not of the asked-for rate.
    pub fn shortfall(&self) -> Option<String> {
        (self.requests * 10 < self.offered * 9).then(|| {
            format!(
                "WARNING: the offered load was not reached: {} of {} calls made ({:.0}%); the server or this machine \
                 is saturated, so these figures are of a closed loop, not of the asked-for rate",
                self.requests,
                self.offered,
                100.0 * self.requests as f64 / self.offered.max(1) as f64
            )
        })
    }
}

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i].as_secs_f64() * 1e3
}

/// GET of a Prometheus exposition (`http://host:port/metrics`).
async fn fetch_metrics(url: &str) -> anyhow::Result<String> {
    use http_body_util::BodyExt;
    let client = hyper_util::client::legacy::Client::builder(hyper_util::rt::TokioExecutor::new())
        .build_http::<http_body_util::Empty<bytes::Bytes>>();
    let uri: http::Uri = url.parse().map_err(|e| anyhow::anyhow!("--metrics-url {url:?}: {e}"))?;
    let reply = client.get(uri).await.map_err(|e| anyhow::anyhow!("GET {url}: {e}"))?;
    if !reply.status().is_success() {
        anyhow::bail!("GET {url}: HTTP {}", reply.status());
    }
    let body = reply.into_body().collect().await.map_err(|e| anyhow::anyhow!("GET {url}: {e}"))?.to_bytes();
    Ok(String::from_utf8_lossy(&body).into_owned())
}

/// Mean `seeq_batch_size_requests` between two expositions.
fn mean_batch(before: &str, after: &str) -> f64 {
    let ((s0, c0), (s1, c1)) = (batch_totals(before), batch_totals(after));
    (s1 - s0) / (c1 - c0).max(1.0)
}

/// (sum, count) of `seeq_batch_size_requests` in a Prometheus exposition.
fn batch_totals(text: &str) -> (f64, f64) {
    let value = |name: &str| {
        text.lines().find(|l| l.starts_with(name)).and_then(|l| l.rsplit(' ').next()?.parse().ok()).unwrap_or(0.0)
    };
    (value("seeq_batch_size_requests_sum"), value("seeq_batch_size_requests_count"))
}

async fn robot(
    robot: usize,
    mut client: CriticServiceClient<Channel>,
    info: pb::GetModelInfoResponse,
    args: BenchArgs,
    until: Instant,
    tally: Arc<Mutex<Tally>>,
) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(robot as u64);
    let side = info.image_size;
    let images: Vec<pb::Image> = info
        .camera_names
        .iter()
        .map(|c| pb::Image {
            camera: c.clone(),
            data: Some(pb::image::Data::Raw(pb::RawImage {
                height: side,
                width: side,
                rgb8: (0..side * side * 3).map(|_| rng.random()).collect(),
            })),
        })
        .collect();
    let observation = pb::Observation {
        robot_id: format!("bench-{robot}"),
        task: "fold the towel".into(),
        embodiment: String::new(),
        images,
    };
    let (steps, dims) = (info.action_horizon, info.action_dim);
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(1.0 / args.rate_hz));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut subtask: Option<String> = None;
    let mut call = 0usize;
    while Instant::now() < until {
        ticker.tick().await;
        let decode = subtask.is_none() || (args.decode_every > 0 && call.is_multiple_of(args.decode_every));
        call += 1;
        let values = (0..args.candidates * (steps * dims) as usize).map(|_| rng.random_range(-1.0..1.0)).collect();
        let request = pb::ScoreCandidatesRequest {
            observation: Some(observation.clone()),
            subtask: if decode { None } else { subtask.clone() },
            candidates: Some(pb::ActionCandidates { count: args.candidates as u32, steps, dims, values }),
            valid_steps: None,
            normalized: true,
        };
        let started = Instant::now();
        let reply = client.score_candidates(request).await;
        let elapsed = started.elapsed();
        let mut t = tally.lock().await;
        match reply {
            Ok(r) => {
                let r = r.into_inner();
                t.latencies.push(elapsed);
                t.candidates += r.q_values.len();
                subtask = Some(r.subtask).filter(|s| !s.is_empty()).or(Some("reach".into()));
            }
            Err(status) => {
                if status.code() == tonic::Code::ResourceExhausted {
                    t.refused.push(elapsed);
                    drop(t);
                    // A refused robot backs off before its next call, as the clients do.
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
                t.errors += 1;
                t.first_error.get_or_insert_with(|| format!("{:?}: {}", status.code(), status.message()));
            }
        }
    }
}

/// Runs the fleet against `target` and reports.
async fn run_phase(
    label: &str,
    target: &str,
    metrics: Option<&dyn Fn() -> String>,
    args: &BenchArgs,
) -> anyhow::Result<BenchReport> {
    let channel = Channel::from_shared(format!("http://{target}"))?.connect().await?;
    let mut client = CriticServiceClient::new(channel);
    let info = client.get_model_info(pb::GetModelInfoRequest {}).await?.into_inner();
    let before = metrics.map(|m| m());
    let tally = Arc::new(Mutex::new(Tally::default()));
    let started = Instant::now();
    let until = started + Duration::from_secs_f64(args.duration_s);
    let robots: Vec<_> = (0..args.robots)
        .map(|r| tokio::spawn(robot(r, client.clone(), info.clone(), args.clone(), until, tally.clone())))
        .collect();
    for r in robots {
        r.await?;
    }
    let wall = started.elapsed().as_secs_f64();
    let mean_batch = metrics.zip(before).map(|(m, before)| mean_batch(&before, &m()));
    let mut t = std::mem::take(&mut *tally.lock().await);
    t.latencies.sort();
    t.refused.sort();
    Ok(BenchReport {
        label: label.into(),
        requests: t.latencies.len() + t.errors + t.refused.len(),
        refused: t.refused.len(),
        refused_p50_ms: percentile(&t.refused, 0.5),
        refused_p99_ms: percentile(&t.refused, 0.99),
        errors: t.errors,
        p50_ms: percentile(&t.latencies, 0.5),
        p90_ms: percentile(&t.latencies, 0.9),
        p99_ms: percentile(&t.latencies, 0.99),
        candidates_per_s: t.candidates as f64 / wall,
        mean_batch,
        first_error: t.first_error,
        offered: (args.robots as f64 * args.rate_hz * args.duration_s).round() as usize,
    })
}

/// Starts an in-process server on a free loopback port; returns its address and a stop handle.
async fn spawn_server(config: ServeConfig) -> anyhow::Result<(String, tokio::sync::oneshot::Sender<()>)> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?.to_string();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let loader = crate::server::checkpoint_loader(&config);
    tokio::spawn(crate::server::serve(config, listener, loader, async move {
        let _ = stopped.await;
    }));
    // Ready when GetModelInfo answers (NOT_SERVING servers answer UNAVAILABLE).
    for _ in 0..600 {
        if let Ok(channel) = Channel::from_shared(format!("http://{addr}"))?.connect().await {
            if CriticServiceClient::new(channel).get_model_info(pb::GetModelInfoRequest {}).await.is_ok() {
                return Ok((addr, stop));
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    anyhow::bail!("the in-process server did not become ready")
}

pub async fn run(args: BenchArgs) -> anyhow::Result<Vec<BenchReport>> {
    let mut reports = Vec::new();
    if let Some(target) = &args.target {
        let before = match &args.metrics_url {
            Some(url) => Some(fetch_metrics(url).await?),
            None => None,
        };
        let mut report = run_phase(target, target, None, &args).await?;
        if let (Some(url), Some(before)) = (&args.metrics_url, before) {
            report.mean_batch = Some(mean_batch(&before, &fetch_metrics(url).await?));
        }
        reports.push(report);
        return Ok(reports);
    }
    let recorder = metrics_exporter_prometheus::PrometheusBuilder::new().install_recorder()?;
    let render = move || recorder.render();
    let modes: &[(&str, usize)] =
        if args.no_batching { &[("unbatched", 1)] } else { &[("batched", 16), ("unbatched", 1)] };
    for &(label, max_batch_size) in modes {
        let config = ServeConfig {
            checkpoint: args.checkpoint.clone(),
            max_batch_size,
            max_batch_delay_ms: 5,
            max_queue: args.max_queue.unwrap_or(ServeConfig::default().max_queue),
            ..ServeConfig::default()
        };
        let (addr, stop) = spawn_server(config).await?;
        reports.push(run_phase(label, &addr, Some(&render), &args).await?);
        let _ = stop.send(());
    }
    Ok(reports)
}

pub fn print(args: &BenchArgs, reports: &[BenchReport]) {
    println!(
        "{} robots x {} Hz, {} candidates/call, decode every {} calls, {} s per run",
        args.robots, args.rate_hz, args.candidates, args.decode_every, args.duration_s
    );
    println!(
        "{:<10} {:>8} {:>7} {:>9} {:>9} {:>9} {:>13} {:>11}",
        "server", "requests", "errors", "p50 ms", "p90 ms", "p99 ms", "candidates/s", "mean batch"
    );
    for r in reports {
        let batch = r.mean_batch.map_or("-".into(), |b| format!("{b:.2}"));
        println!(
            "{:<10} {:>8} {:>7} {:>9.1} {:>9.1} {:>9.1} {:>13.1} {:>11}",
            r.label, r.requests, r.errors, r.p50_ms, r.p90_ms, r.p99_ms, r.candidates_per_s, batch
        );
        if let Some(e) = &r.first_error {
            println!("  first error: {e}");
        }
        if r.refused > 0 {
            println!(
                "  {} calls refused (RESOURCE_EXHAUSTED, retried after 50 ms): p50 {:.2} ms, p99 {:.2} ms to the answer",
                r.refused, r.refused_p50_ms, r.refused_p99_ms
            );
        }
        if let Some(warning) = r.shortfall() {
            println!("  {warning}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(requests: usize, offered: usize) -> BenchReport {
        BenchReport {
            label: "batched".into(),
            requests,
            errors: 0,
            p50_ms: 1.0,
            p90_ms: 1.0,
            p99_ms: 1.0,
            candidates_per_s: 1.0,
            mean_batch: None,
            first_error: None,
            refused: 0,
            refused_p50_ms: f64::NAN,
            refused_p99_ms: f64::NAN,
            offered,
        }
    }

    #[test]
    fn a_load_that_was_not_offered_is_called_out() {
        let warning = report(32, 80).shortfall().expect("32 of 80 calls is a shortfall");
        assert!(warning.contains("32 of 80 calls made (40%)"), "{warning}");
        assert_eq!(report(78, 80).shortfall(), None, "within 10% of the offered load");
        assert_eq!(report(80, 80).shortfall(), None);
    }
}
