//! Evaluating a critic on held-out episodes (`seeq eval`, and the trainer's gate before it activates a push):
//! the TD error against the target as trained, how well Q follows the discounted Monte-Carlo return, subtask
//! decoding against the annotations, and, with cached candidates, how often the demonstrated action outranks
//! the base policy's. Plots: Q along each episode with the annotated and decoded subtask boundaries (the
//! paper's value curves), and Q against the return.
//!
//! The critic evaluated is the trainer's target network: for `seeq eval`, the checkpoint's weights.

use std::path::{Path, PathBuf};

use anyhow::Context;

use super::chunks::chunk_at;
use super::dataset::LeRobotDataset;
use super::trainer::Trainer;
use crate::model::CriticInput;
use crate::plot::{Labels, Marker, Series};

/// Frames scored per forward pass.
const BATCH: usize = 8;

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Episodes (indices into the dataset's episode list).
    pub episodes: Vec<usize>,
    /// Every this many frames (1 = all).
    pub stride: usize,
    /// Decode each frame's subtask and compare it with the annotation.
    pub decode: bool,
}

/// The summary `seeq eval --json` prints and gates read.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EvalReport {
    /// `episode_index` of every evaluated episode.
    pub episodes: Vec<usize>,
    pub frames: usize,
    /// Mean squared TD error of Q(s_t, a_t) (the data's chunk) against the target network's TD target.
    pub td_mse: f64,
    /// Pearson correlation of Q(s_t, a_t) with the discounted Monte-Carlo return (the boundary's reward 1
    /// discounted to t); None with fewer than two frames or a constant series.
    pub q_return_correlation: Option<f64>,
    pub q_mean: f64,
    pub q_std: f64,
    /// False when any Q-value was NaN or infinite.
    pub q_finite: bool,
    /// Subtask decoding, when decoded.
    pub subtask: Option<SubtaskScores>,
    /// With cached candidates, the demonstrated chunk against them.
    pub candidates: Option<CandidateScores>,
    pub per_episode: Vec<EpisodeScores>,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SubtaskScores {
    /// Annotated frames decoded.
    pub frames: usize,
    /// Fraction whose decoded subtask equals the annotation (whitespace-trimmed).
    pub exact_match: f64,
    /// Fraction of the annotations' tokens decoded correctly at their position.
    pub token_accuracy: f64,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CandidateScores {
    pub frames: usize,
    /// Cached candidates per frame.
    pub candidates: usize,
    /// Fraction of frames where the demonstrated chunk scores above every candidate.
    pub demo_beats_all: f64,
    /// Mean fraction of candidates the demonstrated chunk scores above.
    pub demo_beats_fraction: f64,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EpisodeScores {
    pub episode_index: usize,
    pub frames: usize,
    pub td_mse: f64,
    pub q_return_correlation: Option<f64>,
}

/// One evaluated frame (a line of `frames.jsonl`).
#[derive(Debug, Clone, serde::Serialize)]
struct Frame {
    episode_index: usize,
    frame: usize,
    q: f64,
    target: f64,
    mc_return: f64,
    annotated: Option<String>,
    decoded: Option<String>,
    /// With cached candidates: (the demonstration beats them all, the fraction it beats, how many there are).
    versus: Option<(bool, f64, usize)>,
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

fn std(v: &[f64]) -> f64 {
    let m = mean(v);
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// Pearson correlation; None when undefined.
pub fn pearson(x: &[f64], y: &[f64]) -> Option<f64> {
    let (mx, my) = (mean(x), mean(y));
    let cov: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let (vx, vy): (f64, f64) = (x.iter().map(|a| (a - mx).powi(2)).sum(), y.iter().map(|b| (b - my).powi(2)).sum());
    (x.len() >= 2 && vx > 0.0 && vy > 0.0).then(|| cov / (vx * vy).sqrt())
}

/// The episodes named by `spec` (`episode_index` values, comma-separated, each a number or a half-open range
/// `a..b`) as indices into `dataset`'s episode list, in the dataset's order.
pub fn select_episodes(dataset: &LeRobotDataset, spec: &str) -> anyhow::Result<Vec<usize>> {
    let mut wanted = std::collections::BTreeSet::new();
    for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let number = |s: &str| {
            s.trim().parse::<usize>().map_err(|_| anyhow::anyhow!("episodes: {part:?} is not an index or a range a..b"))
        };
        match part.split_once("..") {
            Some((a, b)) => wanted.extend(number(a)?..number(b)?),
            None => {
                wanted.insert(number(part)?);
            }
        }
    }
    anyhow::ensure!(!wanted.is_empty(), "episodes: {spec:?} names no episode");
    let selected: Vec<usize> =
        dataset.episodes.iter().enumerate().filter(|(_, ep)| wanted.contains(&ep.index)).map(|(i, _)| i).collect();
    let found: std::collections::BTreeSet<usize> = selected.iter().map(|&i| dataset.episodes[i].index).collect();
    if let Some(missing) = wanted.difference(&found).next() {
        let have: Vec<usize> = dataset.episodes.iter().map(|ep| ep.index).collect();
        anyhow::bail!("episodes: the dataset has no episode_index {missing} (it has {have:?})");
    }
    Ok(selected)
}

/// Fraction of `want`'s tokens that `got` has at the same position.
fn token_accuracy(got: &[u32], want: &[u32]) -> (usize, usize) {
    (want.iter().zip(got).filter(|(a, b)| a == b).count(), want.len())
}

/// An evaluation: its summary and the frames behind it (for the plots).
pub struct Evaluation {
    pub report: EvalReport,
    /// (episode_index, its evaluated frames).
    frames: Vec<(usize, Vec<Frame>)>,
}

/// Evaluates `trainer`'s target network on `options.episodes`.
pub fn evaluate(trainer: &Trainer, options: &EvalOptions) -> anyhow::Result<Evaluation> {
    let dataset = trainer.dataset();
    let critic = trainer.target();
    let cfg = critic.config();
    let (horizon, chunk_seconds) = (cfg.seeq.action_horizon, cfg.seeq.chunk_seconds);
    let prompt = trainer.preprocessor().prompt();
    let mut per_episode = Vec::new();
    for &e in &options.episodes {
        let ep = dataset.episodes.get(e).with_context(|| format!("the dataset has no episode #{e}"))?;
        let cached = dataset.candidates(e)?;
        if let Some(c) = &cached {
            c.expect_horizon(horizon)?;
        }
        let frames: Vec<usize> =
            (0..ep.len()).step_by(options.stride.max(1)).filter(|&t| ep.subtask[t].is_some()).collect();
        let mut scored = Vec::with_capacity(frames.len());
        for part in frames.chunks(BATCH) {
            let inputs: Vec<CriticInput> = part
                .iter()
                .map(|&t| {
                    let chunk = chunk_at(ep, t, horizon, chunk_seconds)?;
                    let (actions, n) = match &cached {
                        Some(c) => ([chunk.actions.as_slice(), c.frame(t)].concat(), 1 + c.num_candidates),
                        None => (chunk.actions.clone(), 1),
                    };
                    trainer.critic_input(e, t, &actions, n, chunk.valid_steps)
                })
                .collect::<anyhow::Result<_>>()?;
            let outputs = critic.run(&inputs)?;
            let targets = trainer.td_targets(&part.iter().map(|&t| (e, t)).collect::<Vec<_>>())?;
            let decoded = if options.decode {
                let inputs = part.iter().map(|&t| trainer.decode_input(e, t)).collect::<anyhow::Result<Vec<_>>>()?;
                critic.run(&inputs)?.into_iter().map(|o| Some(o.subtask_ids)).collect()
            } else {
                vec![None; part.len()]
            };
            for (((&t, out), target), decoded_ids) in part.iter().zip(outputs).zip(targets).zip(decoded) {
                let q = out.q_values.unwrap_or_default();
                let demo = q.first().copied().unwrap_or(f32::NAN);
                let versus = (q.len() > 1).then(|| {
                    let (beaten, others) = (q[1..].iter().filter(|&&c| demo > c).count(), q.len() - 1);
                    (beaten == others, beaten as f64 / others as f64, others)
                });
                let boundary = trainer.return_boundary(e, t);
                scored.push(Frame {
                    episode_index: ep.index,
                    frame: t,
                    q: demo as f64,
                    target,
                    mc_return: boundary.reward(trainer.objective(), trainer.clock(), ep.fps, t),
                    annotated: ep.subtask_text(&dataset.subtasks, t).map(String::from),
                    decoded: decoded_ids.map(|ids| prompt.decode(&ids)),
                    versus,
                });
            }
        }
        per_episode.push((e, scored));
    }
    let report = summarize(trainer, &per_episode)?;
    let frames = per_episode.into_iter().map(|(e, f)| (dataset.episodes[e].index, f)).collect();
    Ok(Evaluation { report, frames })
}

fn summarize(trainer: &Trainer, per_episode: &[(usize, Vec<Frame>)]) -> anyhow::Result<EvalReport> {
    let dataset = trainer.dataset();
    let prompt = trainer.preprocessor().prompt();
    let all: Vec<&Frame> = per_episode.iter().flat_map(|(_, f)| f).collect();
    let q: Vec<f64> = all.iter().map(|f| f.q).collect();
    let returns: Vec<f64> = all.iter().map(|f| f.mc_return).collect();
    let sq_err = |f: &[&Frame]| mean(&f.iter().map(|f| (f.q - f.target).powi(2)).collect::<Vec<_>>());
    let decoded: Vec<(&str, &str)> =
        all.iter().filter_map(|f| Some((f.decoded.as_deref()?, f.annotated.as_deref()?))).collect();
    let subtask = if decoded.is_empty() {
        None
    } else {
        let exact = decoded.iter().filter(|(got, want)| got.trim() == want.trim()).count();
        let (mut right, mut total) = (0, 0);
        for (got, want) in &decoded {
            let (r, t) = token_accuracy(&prompt.subtask_ids(got.trim())?, &prompt.subtask_ids(want.trim())?);
            (right, total) = (right + r, total + t);
        }
        Some(SubtaskScores {
            frames: decoded.len(),
            exact_match: exact as f64 / decoded.len() as f64,
            token_accuracy: right as f64 / total.max(1) as f64,
        })
    };
    let versus: Vec<(bool, f64, usize)> = all.iter().filter_map(|f| f.versus).collect();
    let candidates = (!versus.is_empty()).then(|| CandidateScores {
        frames: versus.len(),
        candidates: versus[0].2,
        demo_beats_all: versus.iter().filter(|v| v.0).count() as f64 / versus.len() as f64,
        demo_beats_fraction: mean(&versus.iter().map(|v| v.1).collect::<Vec<_>>()),
    });
    Ok(EvalReport {
        episodes: per_episode.iter().map(|(e, _)| dataset.episodes[*e].index).collect(),
        frames: all.len(),
        td_mse: sq_err(&all),
        q_return_correlation: pearson(&q, &returns),
        q_mean: mean(&q),
        q_std: std(&q),
        q_finite: q.iter().all(|v| v.is_finite()),
        subtask,
        candidates,
        per_episode: per_episode
            .iter()
            .map(|(e, frames)| {
                let refs: Vec<&Frame> = frames.iter().collect();
                let (q, r): (Vec<f64>, Vec<f64>) = frames.iter().map(|f| (f.q, f.mc_return)).unzip();
                EpisodeScores {
                    episode_index: dataset.episodes[*e].index,
                    frames: frames.len(),
                    td_mse: sq_err(&refs),
                    q_return_correlation: pearson(&q, &r),
                }
            })
            .collect(),
    })
}

/// Frames where `label` changes from the frame before (subtask boundaries), as chart markers of `group`.
fn boundaries<'a>(frames: &'a [Frame], label: impl Fn(&'a Frame) -> Option<&'a str>, group: &str) -> Vec<Marker> {
    frames
        .windows(2)
        .filter(|w| label(&w[0]) != label(&w[1]))
        .map(|w| Marker { x: w[1].frame as f64, group: group.into() })
        .collect()
}

impl Evaluation {
    /// Writes every evaluated frame as a line of JSON (episode_index, frame, q, target, mc_return, annotated,
    /// decoded, versus) to `path`, for scripts that want more than the summary.
    pub fn write_frames(&self, path: &Path) -> anyhow::Result<()> {
        let mut text = String::new();
        for frame in self.frames.iter().flat_map(|(_, f)| f) {
            text.push_str(&serde_json::to_string(frame)?);
            text.push('\n');
        }
        Ok(crate::durable::write_file(path, text.as_bytes())?)
    }

    /// Writes `episode_NNNNNN.png` (Q and the Monte-Carlo return along the episode, with the annotated and
    /// decoded subtask boundaries) per episode and `q_vs_return.png` into `dir`; returns their paths.
    pub fn write_plots(&self, dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut written = Vec::new();
        for (index, frames) in &self.frames {
            let path = dir.join(format!("episode_{index:06}.png"));
            let series = |label: &str, value: fn(&Frame) -> f64| Series {
                label: label.into(),
                points: frames.iter().map(|f| (f.frame as f64, value(f))).collect(),
            };
            let mut markers = boundaries(frames, |f| f.annotated.as_deref(), "annotated subtask boundary");
            markers.extend(boundaries(frames, |f| f.decoded.as_deref().map(str::trim), "decoded subtask boundary"));
            let title = format!("episode {index}: Q along the episode");
            crate::plot::line_chart(
                &path,
                &Labels { title: &title, x: "frame", y: "value" },
                &[series("Q(s, demonstrated chunk)", |f| f.q), series("discounted return", |f| f.mc_return)],
                &markers,
            )?;
            written.push(path);
        }
        let path = dir.join("q_vs_return.png");
        let points: Vec<(f64, f64)> = self.frames.iter().flat_map(|(_, f)| f).map(|f| (f.mc_return, f.q)).collect();
        crate::plot::scatter(
            &path,
            &Labels { title: "Q against the discounted Monte-Carlo return", x: "return", y: "Q" },
            &points,
            true,
        )?;
        written.push(path);
        Ok(written)
    }
}

/// What a pushed checkpoint's evaluation must reach before the trainer activates it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gate {
    pub max_td_mse: f64,
    pub min_return_correlation: f64,
    pub min_subtask_exact_match: f64,
}

impl Gate {
    /// Every threshold `report` misses, said in words (empty: it passes). Non-finite Q always fails.
    pub fn failures(&self, report: &EvalReport) -> Vec<String> {
        let mut failed = Vec::new();
        if !report.q_finite {
            failed.push("some Q-values are NaN or infinite".to_string());
        }
        if report.frames == 0 {
            failed.push("no held-out frame was evaluated".to_string());
        }
        // NaN compares false: a NaN TD error fails the gate.
        if report.td_mse.partial_cmp(&self.max_td_mse).is_none_or(|o| o == std::cmp::Ordering::Greater) {
            failed.push(format!("TD error {:.5} > gate_max_td_error {}", report.td_mse, self.max_td_mse));
        }
        match report.q_return_correlation {
            Some(r) if r >= self.min_return_correlation => {}
            r => failed.push(format!(
                "Q-return correlation {} < gate_min_return_correlation {}",
                r.map_or("undefined".into(), |r| format!("{r:.3}")),
                self.min_return_correlation
            )),
        }
        let exact = report.subtask.as_ref().map_or(0.0, |s| s.exact_match);
        if exact < self.min_subtask_exact_match {
            failed.push(format!(
                "subtask exact match {exact:.3} < gate_min_subtask_exact_match {}",
                self.min_subtask_exact_match
            ));
        }
        failed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pearson_matches_a_hand_computed_value_and_is_undefined_for_constant_series() {
        // x = 1..4, y = 2, 4, 5, 9: sum of dx*dy 11, of dx^2 5, of dy^2 26 -> 11 / sqrt(130).
        let r = pearson(&[1.0, 2.0, 3.0, 4.0], &[2.0, 4.0, 5.0, 9.0]).unwrap();
        assert!((r - 11.0 / 130f64.sqrt()).abs() < 1e-12, "{r}");
        assert!(pearson(&[1.0, 1.0], &[1.0, 2.0]).is_none());
        assert!(pearson(&[1.0], &[1.0]).is_none());
    }

    #[test]
    fn token_accuracy_counts_positions_of_the_annotation() {
        assert_eq!(token_accuracy(&[1, 2, 9], &[1, 2, 3, 4]), (2, 4));
        assert_eq!(token_accuracy(&[], &[1]), (0, 1));
    }

    fn report(td_mse: f64, r: Option<f64>, exact: f64, finite: bool) -> EvalReport {
        EvalReport {
            episodes: vec![0],
            frames: 10,
            td_mse,
            q_return_correlation: r,
            q_mean: 0.5,
            q_std: 0.1,
            q_finite: finite,
            subtask: Some(SubtaskScores { frames: 10, exact_match: exact, token_accuracy: exact }),
            candidates: None,
            per_episode: Vec::new(),
        }
    }

    #[test]
    fn the_gate_names_every_threshold_missed() {
        let gate = Gate { max_td_mse: 0.05, min_return_correlation: 0.5, min_subtask_exact_match: 0.8 };
        assert!(gate.failures(&report(0.01, Some(0.9), 0.9, true)).is_empty());
        let failed = gate.failures(&report(0.2, Some(0.1), 0.5, false));
        assert_eq!(failed.len(), 4, "{failed:?}");
        assert!(failed[1].contains("TD error 0.20000 > gate_max_td_error 0.05"), "{failed:?}");
        assert!(gate.failures(&report(f64::NAN, Some(0.9), 0.9, true))[0].contains("TD error"));
        assert!(gate.failures(&report(0.01, None, 0.9, true))[0].contains("undefined"));
    }
}
