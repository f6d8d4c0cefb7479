//! `seeq sim record`: base-policy rollouts (suboptimal: slips, misses, wrong placements and their recoveries,
//! and failures at the time limit) written as a LeRobot v2.1 dataset that `seeq train` reads unchanged:
//! absolute 14-D EEF states and actions, the three cameras as PNG images, RoboCOIN subtask annotations, each
//! episode's `success`, and N base-policy candidates per frame as the TD-BoN cache.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{ensure, Result};
use seeq_sim::{rollout, BasePolicy, Episode, RolloutOptions};
use serde::Serialize;

use crate::demo::CAMERA_NAMES;
use crate::train::synthetic::{write_episodes, EpisodeData, SyntheticCandidates, SyntheticSpec};

/// What to record.
#[derive(Debug, Clone, Copy)]
pub struct RecordOptions {
    pub episodes: usize,
    /// Seed of the first episode; episode i is scene `seed + i`.
    pub seed: u64,
    /// Candidates cached per frame (N of the best-of-N backup).
    pub num_candidates: usize,
}

/// What was recorded, for the log and `--json`.
#[derive(Debug, Clone, Serialize)]
pub struct RecordSummary {
    pub episodes: usize,
    pub successes: usize,
    pub frames: usize,
    pub tasks: usize,
    pub subtasks: usize,
}

/// Records `opts.episodes` base-policy episodes into `out` (a new or empty directory).
pub fn record(out: &Path, opts: &RecordOptions) -> Result<RecordSummary> {
    ensure!(opts.episodes > 0, "--episodes must be at least 1");
    ensure!(opts.num_candidates > 0, "--num-candidates must be at least 1");
    let empty = std::fs::read_dir(out).map(|mut d| d.next().is_none()).unwrap_or(true);
    ensure!(empty, "{} is not empty: record into a new directory", out.display());
    let cfg = super::task();
    let policy = BasePolicy::new(&cfg);
    let rollout_opts = RolloutOptions {
        n_candidates: opts.num_candidates,
        record_images: true,
        record_candidates: true,
        ..Default::default()
    };
    // The recorded robot runs the base policy alone: it executes the first of the N draws at each replan. Each
    // episode becomes the writer's data as soon as it ends, its frames moved, not copied.
    let mut tasks = Interner::default();
    let mut subtasks = Interner::default();
    let mut successes = 0;
    let data = (0..opts.episodes as u64)
        .map(|i| {
            let episode = rollout(opts.seed + i, &cfg, &policy, &rollout_opts, |_, _| 0);
            successes += usize::from(episode.success);
            episode_data(episode, &mut tasks, &mut subtasks)
        })
        .collect::<Result<Vec<_>>>()?;
    let spec = SyntheticSpec {
        fps: cfg.fps.round() as u32,
        episode_lengths: data.iter().map(|e| e.states.len()).collect(),
        cameras: CAMERA_NAMES.map(String::from).to_vec(),
        image_size: cfg.image_size as u32,
        tasks: tasks.values,
        subtasks: subtasks.values,
        chunks_size: 1000,
        rows_per_group: 100,
        robot_type: "seeq_sim_bimanual_eef".into(),
        seed: opts.seed,
        candidates: Some(SyntheticCandidates {
            count: opts.num_candidates,
            horizon: cfg.horizon,
            chunk_seconds: cfg.horizon as f64 / cfg.fps as f64,
            noise: 0.0,
        }),
    };
    write_episodes(out, &spec, &data)?;
    Ok(RecordSummary {
        episodes: data.len(),
        successes,
        frames: data.iter().map(|e| e.states.len()).sum(),
        tasks: spec.tasks.len(),
        subtasks: spec.subtasks.len(),
    })
}

/// Distinct strings in order of first appearance.
#[derive(Default)]
struct Interner {
    values: Vec<String>,
    index: BTreeMap<String, usize>,
}

impl Interner {
    fn id(&mut self, s: &str) -> usize {
        if let Some(&i) = self.index.get(s) {
            return i;
        }
        self.values.push(s.to_string());
        self.index.insert(s.to_string(), self.values.len() - 1);
        self.values.len() - 1
    }
}

fn episode_data(ep: Episode, tasks: &mut Interner, subtasks: &mut Interner) -> Result<EpisodeData> {
    let ids: Vec<usize> = ep.subtasks.iter().map(|s| subtasks.id(s)).collect();
    let last = ep.subtasks.len() - 1;
    let n = ep.frames.len();
    let mut images = vec![Vec::with_capacity(n); CAMERA_NAMES.len()];
    let mut candidates = Vec::new();
    let (mut states, mut actions, mut subtask) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    for f in ep.frames {
        for chunk in f.candidates.as_ref().expect("recorded with candidates") {
            candidates.extend(super::chunk_deltas(chunk, &f.state)?);
        }
        for (camera, image) in images.iter_mut().zip(f.images.expect("recorded with images")) {
            camera.push(image.data);
        }
        states.push(f.state.to_vec());
        actions.push(f.action.to_vec());
        // A frame's subtask is None only once the task is complete, which ends the episode before the frame.
        subtask.push(ids[f.subtask.unwrap_or(last)]);
    }
    Ok(EpisodeData {
        task: tasks.id(&ep.instruction),
        states,
        actions,
        subtask,
        images: Some(images),
        candidates: Some(candidates),
        success: ep.success,
    })
}
