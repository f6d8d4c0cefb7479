//! `seeq sim eval`: closed-loop success rates on seeded episodes of the simulated task, per arm: `base` (the
//! policy alone: the first of its N draws at every replan) and one steered arm per critic (best-of-N through a
//! running `seeq serve`, over gRPC with the project's client). Every arm runs the same scenes with the same
//! policy draws. The cadence is the paper's: a replan every half chunk, the subtask decoded every
//! `decode_every` replans and sent back between.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, ensure, Context, Result};
use seeq_client::{CameraImage, Candidates, ClientOptions, CriticClient, Observation, ScoreOptions};
use seeq_sim::stats::wilson_interval;
use seeq_sim::{rollout, BasePolicy, Chunk, Episode, RolloutOptions, TaskConfig, World};
use serde::Serialize;

use crate::plot;

/// A critic to steer with: the arm's name and the server's address (host:port or a URL).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CriticArm {
    pub name: String,
    pub url: String,
}

impl CriticArm {
    /// `NAME=HOST:PORT`, or `HOST:PORT` named `default_name`.
    pub fn parse(spec: &str, default_name: &str) -> Result<Self> {
        let (name, url) = match spec.split_once('=') {
            Some((name, url)) => (name.trim(), url.trim()),
            None => (default_name, spec.trim()),
        };
        ensure!(!name.is_empty() && !url.is_empty(), "--critic {spec:?}: expected HOST:PORT or NAME=HOST:PORT");
        ensure!(name != BASE_ARM, "--critic {spec:?}: the name {BASE_ARM:?} is the unsteered arm's");
        Ok(Self { name: name.to_string(), url: url.to_string() })
    }
}

/// The unsteered arm.
pub const BASE_ARM: &str = "base";

#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub episodes: usize,
    /// Scene seed of the first episode (episode i is scene `seed + i`).
    pub seed: u64,
    pub critics: Vec<CriticArm>,
    pub num_candidates: usize,
    /// Decode the subtask every this many replans; reuse it between.
    pub decode_every: usize,
    /// Episodes run at once per steered arm (robots sharing the server, which batches them).
    pub robots: usize,
    /// Where the PNG plots go.
    pub plots: PathBuf,
}

/// One arm's outcome. The JSON shape is a contract (`--json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ArmReport {
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// Wilson score interval, 95%.
    pub ci95: [f64; 2],
    /// Subtasks completed per episode, on average (partial progress on failed episodes shows here).
    pub mean_subtasks_completed: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    pub arms: BTreeMap<String, ArmReport>,
}

/// The report, the arms in the order they ran, and the plots written.
pub struct Evaluation {
    pub report: EvalReport,
    pub order: Vec<String>,
    pub plots: Vec<PathBuf>,
}

fn arm_report(episodes: &[Episode]) -> ArmReport {
    let n = episodes.len();
    let successes = episodes.iter().filter(|e| e.success).count();
    let completed: usize = episodes.iter().map(|e| e.completed).sum();
    ArmReport {
        episodes: n,
        successes,
        success_rate: if n == 0 { 0.0 } else { successes as f64 / n as f64 },
        ci95: wilson_interval(successes, n),
        mean_subtasks_completed: if n == 0 { 0.0 } else { completed as f64 / n as f64 },
    }
}

/// What one steered replan saw and chose, for the value-curve plot.
#[derive(Debug, Clone)]
struct Replan {
    time_s: f64,
    q_best: f64,
    decoded: String,
}

/// Runs every arm; steered arms against their servers.
pub async fn run(opts: &EvalOptions) -> Result<Evaluation> {
    ensure!(opts.episodes > 0, "--episodes must be at least 1");
    ensure!(opts.num_candidates > 0, "--num-candidates must be at least 1");
    ensure!(opts.decode_every > 0, "--decode-every must be at least 1");
    let mut names: Vec<&str> = vec![BASE_ARM];
    for c in &opts.critics {
        ensure!(!names.contains(&c.name.as_str()), "two arms are named {:?}: name them NAME=HOST:PORT", c.name);
        names.push(&c.name);
    }
    let cfg = super::task();
    let seeds: Vec<u64> = (0..opts.episodes as u64).map(|i| opts.seed + i).collect();
    let rollout_opts = RolloutOptions { n_candidates: opts.num_candidates, ..RolloutOptions::default() };

    let mut arms = BTreeMap::new();
    let mut order = vec![BASE_ARM.to_string()];
    let base: Vec<Episode> = {
        let (cfg, seeds) = (cfg, seeds.clone());
        tokio::task::spawn_blocking(move || {
            let policy = BasePolicy::new(&cfg);
            seeds.iter().map(|&s| rollout(s, &cfg, &policy, &rollout_opts, |_, _| 0)).collect()
        })
        .await?
    };
    tracing::info!(
        arm = BASE_ARM,
        successes = base.iter().filter(|e| e.success).count(),
        episodes = base.len(),
        "arm done"
    );
    arms.insert(BASE_ARM.to_string(), arm_report(&base));

    let mut curve: Option<(String, Episode, Vec<Replan>)> = None;
    for critic in &opts.critics {
        let client = connect(critic, &cfg).await?;
        let started = std::time::Instant::now();
        let results = steered_arm(&client, &cfg, &seeds, &rollout_opts, opts)
            .await
            .with_context(|| format!("arm {:?} (critic at {})", critic.name, critic.url))?;
        let (episodes, traces): (Vec<Episode>, Vec<Vec<Replan>>) = results.into_iter().unzip();
        tracing::info!(arm = %critic.name, successes = episodes.iter().filter(|e| e.success).count(),
            episodes = episodes.len(), seconds = started.elapsed().as_secs_f64(), "arm done");
        if curve.is_none() {
            curve = Some((critic.name.clone(), episodes[0].clone(), traces[0].clone()));
        }
        arms.insert(critic.name.clone(), arm_report(&episodes));
        order.push(critic.name.clone());
    }
    let report = EvalReport { arms };
    let plots = write_plots(&opts.plots, &report, &order, curve.as_ref())?;
    Ok(Evaluation { report, order, plots })
}

/// How long `sim eval` waits for a critic that is still starting (a server loads its checkpoint first).
const CONNECT_PATIENCE: std::time::Duration = std::time::Duration::from_secs(30);

/// Connects (waiting for a server that is still starting) and checks that the critic scores this task's
/// chunks.
async fn connect(critic: &CriticArm, cfg: &TaskConfig) -> Result<CriticClient> {
    let deadline = tokio::time::Instant::now() + CONNECT_PATIENCE;
    let (client, info) = loop {
        let attempt = async {
            let client = CriticClient::connect(&critic.url, ClientOptions::default()).await?;
            let info = client.model_info().await?;
            Ok::<_, seeq_client::ClientError>((client, info))
        };
        match attempt.await {
            Ok(ok) => break ok,
            Err(e) if tokio::time::Instant::now() >= deadline => {
                bail!("--critic {}: no critic answers at {} after {CONNECT_PATIENCE:?}: {e}", critic.name, critic.url)
            }
            Err(_) => tokio::time::sleep(std::time::Duration::from_millis(250)).await,
        }
    };
    if info.action_horizon != cfg.horizon || info.action_dim != 14 {
        bail!(
            "--critic {} at {} scores {}x{} chunks, the sim's are {}x14: serve a critic trained on `seeq sim record` \
             data (e.g. `seeq serve --builtin sim`)",
            critic.name,
            critic.url,
            info.action_horizon,
            info.action_dim,
            cfg.horizon
        );
    }
    if info.demo {
        tracing::warn!(critic = %critic.name, "this critic's weights are random (a demo model): its steering means nothing");
    }
    Ok(client)
}

/// The arm's episodes (in seed order), `opts.robots` at a time.
async fn steered_arm(
    client: &CriticClient,
    cfg: &TaskConfig,
    seeds: &[u64],
    rollout_opts: &RolloutOptions,
    opts: &EvalOptions,
) -> Result<Vec<(Episode, Vec<Replan>)>> {
    let slots = Arc::new(tokio::sync::Semaphore::new(opts.robots.max(1)));
    let mut tasks = Vec::with_capacity(seeds.len());
    for &seed in seeds {
        let (client, cfg, rollout_opts, slots) = (client.clone(), *cfg, *rollout_opts, slots.clone());
        let decode_every = opts.decode_every;
        let handle = tokio::runtime::Handle::current();
        tasks.push(tokio::spawn(async move {
            let _slot = slots.acquire_owned().await?;
            tokio::task::spawn_blocking(move || {
                steered_episode(&handle, &client, &cfg, seed, &rollout_opts, decode_every)
            })
            .await?
        }));
    }
    let mut out = Vec::with_capacity(tasks.len());
    for task in tasks {
        out.push(task.await??);
    }
    Ok(out)
}

/// One episode steered by `client`; the first failed call ends it with that error.
fn steered_episode(
    handle: &tokio::runtime::Handle,
    client: &CriticClient,
    cfg: &TaskConfig,
    seed: u64,
    rollout_opts: &RolloutOptions,
    decode_every: usize,
) -> Result<(Episode, Vec<Replan>)> {
    let policy = BasePolicy::new(cfg);
    let mut replans: Vec<Replan> = Vec::new();
    let mut subtask = String::new();
    let mut failure: Option<anyhow::Error> = None;
    let robot = format!("sim-{seed}");
    let episode = rollout(seed, cfg, &policy, rollout_opts, |world: &World, candidates: &[Chunk]| {
        if failure.is_some() {
            return 0;
        }
        let decode = replans.len().is_multiple_of(decode_every);
        match handle.block_on(score(client, world, candidates, (!decode).then_some(subtask.as_str()), &robot)) {
            Ok(scored) => {
                if decode {
                    subtask = scored.subtask;
                }
                let q_best = scored.q_values.get(scored.best_index).copied().unwrap_or(f32::NAN) as f64;
                replans.push(Replan { time_s: world.time_s() as f64, q_best, decoded: subtask.clone() });
                scored.best_index.min(candidates.len() - 1)
            }
            Err(e) => {
                failure = Some(e.context(format!("episode seed {seed}, t = {:.1} s", world.time_s())));
                0
            }
        }
    });
    match failure {
        Some(e) => Err(e),
        None => Ok((episode, replans)),
    }
}

async fn score(
    client: &CriticClient,
    world: &World,
    candidates: &[Chunk],
    subtask: Option<&str>,
    robot: &str,
) -> Result<seeq_client::ScoreResult> {
    let size = world.config().image_size as u32;
    let mut observation = Observation::new(world.instruction()).robot_id(robot);
    for (camera, pixels) in super::camera_images(world) {
        observation = observation.image(CameraImage::raw(camera, size, size, pixels)?);
    }
    let state = world.state();
    let horizon = candidates.first().map_or(0, |c| c.actions.len());
    let mut values = Vec::with_capacity(candidates.len() * horizon * 14);
    for chunk in candidates {
        values.extend(super::chunk_deltas(chunk, &state)?);
    }
    let candidates = Candidates::new(candidates.len(), horizon, 14, values)?;
    let mut options = ScoreOptions::default();
    if let Some(s) = subtask {
        options = options.subtask(s);
    }
    Ok(client.score(&observation, &candidates, &options).await?)
}

/// `success.png` (every arm with its interval) and `value-curve.png` (Q along the first steered episode with
/// its true and decoded subtask switches).
fn write_plots(
    dir: &Path,
    report: &EvalReport,
    order: &[String],
    curve: Option<&(String, Episode, Vec<Replan>)>,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let bars: Vec<plot::Bar> = order
        .iter()
        .map(|name| {
            let arm = &report.arms[name];
            plot::Bar { label: name.clone(), value: arm.success_rate, interval: (arm.ci95[0], arm.ci95[1]) }
        })
        .collect();
    let success = dir.join("success.png");
    let n = report.arms[BASE_ARM].episodes;
    let title = format!("success on {n} seeded episodes (95% Wilson intervals)");
    plot::bar_chart(&success, &plot::Labels { title: &title, x: "arm", y: "success rate" }, &bars, 0.0..1.0)?;
    let mut written = vec![success];
    if let Some((arm, episode, replans)) = curve {
        let path = dir.join("value-curve.png");
        let series = plot::Series {
            label: format!("Q of the chosen candidate ({arm})"),
            points: replans.iter().map(|r| (r.time_s, r.q_best)).collect(),
        };
        let mut markers = Vec::new();
        for w in episode.frames.windows(2) {
            if w[0].subtask != w[1].subtask {
                markers.push(plot::Marker { x: w[1].time_s as f64, group: "true subtask switch".into() });
            }
        }
        for w in replans.windows(2) {
            if w[0].decoded != w[1].decoded {
                markers.push(plot::Marker { x: w[1].time_s, group: "decoded subtask switch".into() });
            }
        }
        let outcome = if episode.success { "success" } else { "failure" };
        let title = format!("scene seed {} ({outcome}, {} subtasks)", episode.seed, episode.subtasks.len());
        plot::line_chart(&path, &plot::Labels { title: &title, x: "time (s)", y: "Q" }, &[series], &markers)?;
        written.push(path);
    }
    Ok(written)
}

/// The table `seeq sim eval` prints without `--json`.
pub fn print(evaluation: &Evaluation) {
    println!(
        "{:<16} {:>8} {:>9} {:>8} {:>17} {:>10}",
        "arm", "episodes", "successes", "rate", "95% CI (Wilson)", "subtasks"
    );
    for name in &evaluation.order {
        let a = &evaluation.report.arms[name];
        println!(
            "{:<16} {:>8} {:>9} {:>7.1}% {:>7.1}% - {:>5.1}% {:>10.2}",
            name,
            a.episodes,
            a.successes,
            100.0 * a.success_rate,
            100.0 * a.ci95[0],
            100.0 * a.ci95[1],
            a.mean_subtasks_completed
        );
    }
    for p in &evaluation.plots {
        println!("wrote {}", p.display());
    }
}
