//! What a training run shows while it runs and leaves behind: `OUT/metrics.jsonl` (one JSON object per logged
//! step), TensorBoard event files under `OUT/tensorboard/`, a progress line (a bar on a terminal, log lines
//! otherwise) with the loss terms, steps/s and the time left, and the curves as PNGs under `OUT/plots/`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;

use super::tfevents::EventWriter;

/// What one optimiser step measured.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct StepStats {
    pub step: usize,
    /// Mean squared TD error of the batch.
    pub td_loss: f64,
    /// Teacher-forced next-token loss of the subtask (0 when the objective has none).
    pub ntp_loss: f64,
    /// What was minimised: td_loss + ntp_weight * ntp_loss.
    pub loss: f64,
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Mean of the batch's TD targets.
    pub td_target_mean: f64,
    /// Mean and standard deviation of the online network's Q over the batch.
    pub q_mean: f64,
    pub q_std: f64,
}

/// One line of `metrics.jsonl`.
#[derive(Debug, serde::Serialize)]
struct Record<'a> {
    #[serde(flatten)]
    stats: &'a StepStats,
    /// Seconds since the Unix epoch.
    wall_time: f64,
    steps_per_s: f64,
}

/// The run's metrics file, event file and progress display.
pub struct RunLog {
    jsonl: std::fs::File,
    events: EventWriter,
    progress: Option<indicatif::ProgressBar>,
    started: Instant,
    first_step: usize,
    total_steps: usize,
}

/// `OUT/metrics.jsonl`.
pub fn metrics_path(out: &Path) -> PathBuf {
    out.join("metrics.jsonl")
}

/// `OUT/tensorboard/`.
pub fn tensorboard_dir(out: &Path) -> PathBuf {
    out.join("tensorboard")
}

/// Drops the records of steps after `step` from `path` (a run resumed from `step` logs them again).
fn truncate_after(path: &Path, step: usize) -> anyhow::Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(()) };
    let kept: String = text
        .lines()
        .filter(|line| {
            serde_json::from_str::<serde_json::Value>(line)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s as usize <= step)
        })
        .flat_map(|line| [line, "\n"])
        .collect();
    if kept.len() != text.len() {
        crate::durable::write_file(path, kept.as_bytes())?;
    }
    Ok(())
}

impl RunLog {
    /// Opens the run's logs in `out` for steps `first_step + 1 ..= total_steps` (a resumed run keeps the records
    /// up to `first_step`). The progress bar is drawn when stderr is a terminal.
    pub fn open(out: &Path, first_step: usize, total_steps: usize) -> anyhow::Result<Self> {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let path = metrics_path(out);
        truncate_after(&path, first_step)?;
        let jsonl = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        let dir = tensorboard_dir(out);
        let events =
            EventWriter::create(&dir).with_context(|| format!("creating an event file in {}", dir.display()))?;
        let progress = std::io::IsTerminal::is_terminal(&std::io::stderr()).then(|| {
            let bar = indicatif::ProgressBar::new(total_steps as u64).with_position(first_step as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {per_sec}  ETA {eta}  {msg}")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            bar
        });
        Ok(Self { jsonl, events, progress, started: Instant::now(), first_step, total_steps })
    }

    /// Steps per second since the run (or its resumption) started, and the time left at that rate.
    fn rate(&self, step: usize) -> (f64, Option<Duration>) {
        let rate = (step - self.first_step) as f64 / self.started.elapsed().as_secs_f64().max(1e-9);
        let left = (rate > 0.0).then(|| Duration::from_secs_f64((self.total_steps - step) as f64 / rate));
        (rate, left)
    }

    /// Advances the progress display by one step.
    pub fn tick(&self, stats: &StepStats) {
        if let Some(bar) = &self.progress {
            bar.set_position(stats.step as u64);
            bar.set_message(format!("td {:.4}  ntp {:.4}  q {:.3}", stats.td_loss, stats.ntp_loss, stats.q_mean));
        }
    }

    /// Records a logged step: a metrics.jsonl line, TensorBoard scalars and, without a bar, a log line.
    pub fn record(&mut self, stats: &StepStats) -> anyhow::Result<()> {
        let (steps_per_s, left) = self.rate(stats.step);
        let wall_time =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
        let mut line = serde_json::to_string(&Record { stats, wall_time, steps_per_s })?;
        line.push('\n');
        self.jsonl.write_all(line.as_bytes()).context("writing metrics.jsonl")?;
        self.events
            .scalars(
                stats.step as u64,
                &[
                    ("loss/total", stats.loss),
                    ("loss/td", stats.td_loss),
                    ("loss/ntp", stats.ntp_loss),
                    ("optim/lr", stats.lr),
                    ("optim/grad_norm", stats.grad_norm),
                    ("q/td_target_mean", stats.td_target_mean),
                    ("q/mean", stats.q_mean),
                    ("q/std", stats.q_std),
                    ("perf/steps_per_s", steps_per_s),
                ],
            )
            .context("writing the TensorBoard event file")?;
        let eta_s = left.map(|d| d.as_secs());
        match &self.progress {
            Some(bar) => bar.suspend(|| log_step(stats, steps_per_s, eta_s, self.total_steps)),
            None => log_step(stats, steps_per_s, eta_s, self.total_steps),
        }
        Ok(())
    }

    /// Clears the progress bar and draws the run's curves from metrics.jsonl (the whole run, resumed parts
    /// included) into `OUT/plots/`: `loss.png` (TD and next-token loss) and `q.png` (Q mean and TD target).
    pub fn finish(&self, out: &Path) -> anyhow::Result<()> {
        if let Some(bar) = &self.progress {
            bar.finish_and_clear();
        }
        let text = std::fs::read_to_string(metrics_path(out))?;
        let records: Vec<serde_json::Value> = text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
        let series = |key: &str, label: &str| crate::plot::Series {
            label: label.into(),
            points: records.iter().filter_map(|r| Some((r["step"].as_f64()?, r[key].as_f64()?))).collect(),
        };
        if records.is_empty() {
            return Ok(());
        }
        let dir = plots_dir(out);
        std::fs::create_dir_all(&dir)?;
        let labels = |title, y| crate::plot::Labels { title, x: "step", y };
        crate::plot::line_chart(
            &dir.join("loss.png"),
            &labels("training losses", "loss"),
            &[series("td_loss", "TD (mean squared error)"), series("ntp_loss", "next-token (subtask)")],
            &[],
        )?;
        crate::plot::line_chart(
            &dir.join("q.png"),
            &labels("Q on the training batches", "value"),
            &[series("q_mean", "Q mean"), series("td_target_mean", "TD target mean")],
            &[],
        )
    }
}

/// `OUT/plots/`.
pub fn plots_dir(out: &Path) -> PathBuf {
    out.join("plots")
}

fn log_step(stats: &StepStats, steps_per_s: f64, eta_s: Option<u64>, total: usize) {
    tracing::info!(
        step = stats.step,
        of = total,
        td = stats.td_loss,
        ntp = stats.ntp_loss,
        q_mean = stats.q_mean,
        lr = stats.lr,
        grad_norm = stats.grad_norm,
        steps_per_s,
        eta_s,
        "train"
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(step: usize) -> StepStats {
        StepStats {
            step,
            td_loss: 0.5 / step as f64,
            ntp_loss: 2.0,
            loss: 0.5 / step as f64 + 0.2,
            lr: 1e-4,
            grad_norm: 1.5,
            td_target_mean: 0.7,
            q_mean: 0.6,
            q_std: 0.1,
        }
    }

    fn steps_in(path: &Path) -> Vec<u64> {
        let text = std::fs::read_to_string(path).unwrap();
        text.lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap()).collect()
    }

    #[test]
    fn every_logged_step_is_a_json_line_and_a_resumed_run_drops_the_steps_it_redoes() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = RunLog::open(dir.path(), 0, 4).unwrap();
        for step in 1..=4 {
            log.record(&stats(step)).unwrap();
        }
        let path = metrics_path(dir.path());
        let first: serde_json::Value =
            serde_json::from_str(std::fs::read_to_string(&path).unwrap().lines().next().unwrap()).unwrap();
        for key in ["td_loss", "ntp_loss", "loss", "lr", "grad_norm", "td_target_mean", "q_mean", "q_std"] {
            assert!(first[key].is_f64(), "{key} missing from {first}");
        }
        assert!(first["wall_time"].as_f64().unwrap() > 1.7e9 && first["steps_per_s"].as_f64().unwrap() > 0.0);
        assert_eq!(steps_in(&path), [1, 2, 3, 4]);
        // Resumed from the checkpoint at step 2: steps 3 and 4 are logged again, once.
        let mut log = RunLog::open(dir.path(), 2, 4).unwrap();
        log.record(&stats(3)).unwrap();
        assert_eq!(steps_in(&path), [1, 2, 3]);
        let runs = std::fs::read_dir(tensorboard_dir(dir.path())).unwrap().count();
        assert_eq!(runs, 2, "one event file per start");
    }

    #[test]
    fn the_rate_and_time_left_follow_the_steps_done_since_the_start() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = RunLog::open(dir.path(), 10, 110).unwrap();
        log.started = Instant::now() - Duration::from_secs(10);
        let (rate, left) = log.rate(30);
        assert!((rate - 2.0).abs() < 0.05, "{rate}");
        assert!((left.unwrap().as_secs_f64() - 40.0).abs() < 1.5, "{left:?}");
    }
}
