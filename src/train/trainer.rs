//! The training loop: sample transitions, compute TD targets with the EMA target network (best-of-N over the
//! cached candidates, the data's next chunk, or the Monte-Carlo return), regress the online network's Q onto
//! them with the teacher-forced next-token loss, save checkpoints in the project format and push them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::chunks::{chunk_at, subtask_end, valid_steps, ACTION_DIM};
use super::config::{PushFailure, TrainConfig, Trainable};
use super::dataset::{CachedCandidates, DatasetSpec, LeRobotDataset};
use super::objective::{transition, Backup, Boundary, Clock, ObjectiveSpec, Scope, Transition};
use super::optim::{ema_update, AdamW, AdamWParams, CosineSchedule};
use super::run_log::RunLog;
pub use super::run_log::StepStats;
use crate::load::CheckpointSource;
use crate::model::checkpoint::write::{write_files, CheckpointContents};
use crate::model::config::TrainedFrom;
use crate::model::{CheckpointConfig, Critic, CriticInput, TensorPrefixes, Weights};
use crate::preprocess::{Preprocessor, RawCandidates, RawObservation};

/// What one micro-batch's forward and backward pass gave: its gradients, its share of the losses, and the
/// Q-values and TD targets of its transitions.
struct MicroBatch {
    grads: GradStore,
    td: f64,
    ntp: f64,
    q: Vec<f32>,
    targets: Vec<f64>,
}

/// A sample: frame `frame` of episode `episode` (indices into the dataset's episode list).
#[derive(Debug, Clone, Copy)]
struct Sample {
    episode: usize,
    frame: usize,
}

pub struct Trainer {
    cfg: TrainConfig,
    spec: ObjectiveSpec,
    clock: Clock,
    dataset: LeRobotDataset,
    candidates: HashMap<usize, CachedCandidates>,
    samples: Vec<Sample>,
    /// The checkpoint trained from: its files, config and preprocessor.
    source: CheckpointSource,
    model_cfg: CheckpointConfig,
    embodiment: String,
    online: Critic,
    target: Critic,
    online_vars: Vec<(String, Var)>,
    target_vars: Vec<(String, Var)>,
    frozen: HashMap<String, Tensor>,
    opt: AdamW,
    schedule: CosineSchedule,
    rng: ChaCha8Rng,
    step: usize,
    device: Device,
    /// This run's name: the `out` directory's name and a random suffix drawn when the run starts (kept on
    /// resume), so that versions pushed by two runs into the same `out` never collide.
    run: String,
    /// What this run trains from, recorded in every checkpoint it writes.
    lineage: TrainedFrom,
    /// Episodes (indices into the dataset's list) left out of training for the evaluation gate.
    holdout: Vec<usize>,
}

/// The held-out split when none is configured: the last tenth of the episodes, at least one.
fn default_holdout(episodes: usize) -> anyhow::Result<Vec<usize>> {
    if episodes < 2 {
        bail!("`activate` evaluates each checkpoint on held-out episodes, and the dataset has only {episodes}");
    }
    let n = (episodes / 10).max(1);
    Ok((episodes - n..episodes).collect())
}

/// The resolved training config written beside each checkpoint.
pub const TRAIN_CONFIG_FILE: &str = "train.toml";

/// `out/checkpoints`: `step-NNNNNN/` per saved checkpoint, and `last`, a symlink to the newest.
pub fn checkpoints_dir(out: &Path) -> PathBuf {
    out.join("checkpoints")
}

/// The name of the `out` directory, which starts every run's name.
fn out_name(out: &Path) -> String {
    out.file_name().map_or("seeq".into(), |n| n.to_string_lossy().into_owned())
}

fn resume_dir(out: &Path) -> PathBuf {
    out.join("resume")
}

/// A run's state between steps (see [`Trainer::state`]).
pub struct TrainingState {
    pub step: usize,
    pub sampler_word_pos: u128,
    /// Trainable tensors of the online network, by checkpoint name.
    pub online: HashMap<String, Tensor>,
    /// The same tensors of the EMA target network.
    pub target: HashMap<String, Tensor>,
    /// AdamW moments, `m.<name>` and `v.<name>`.
    pub optimizer: HashMap<String, Tensor>,
}

/// `resume/state.json`.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct ResumeState {
    step: usize,
    objective: super::objective::Objective,
    trainable: Trainable,
    /// The sampler's position in its ChaCha stream (a u128, as a decimal string); absent in resume states
    /// written before it was recorded, which then reseed from the step.
    #[serde(default)]
    sampler_word_pos: Option<String>,
    /// The run's name; absent in resume states written before runs were named (then: `out`'s name).
    #[serde(default)]
    run: Option<String>,
}

/// Whether `name` is updated under `mode`.
fn is_trainable(name: &str, mode: Trainable, prefixes: &TensorPrefixes) -> bool {
    match mode {
        Trainable::Full => true,
        Trainable::FreezeVision => !name.starts_with(&format!("{}.", prefixes.vision)),
        Trainable::Heads => name.starts_with("seeq."),
    }
}

impl Trainer {
    pub fn new(cfg: TrainConfig) -> anyhow::Result<Self> {
        let device = cfg.device.open()?;
        let spec = {
            let mut s = cfg.objective.spec();
            if s.ntp_weight > 0.0 {
                s.ntp_weight = cfg.ntp_weight;
            }
            s
        };
        let mut source = CheckpointSource::open(cfg.init.as_deref())?;
        let lineage = TrainedFrom {
            init: cfg.init.clone().unwrap_or_else(|| "the built-in demo critic".into()),
            init_random: source.config.seeq.demo || source.config.seeq.trained.as_ref().is_some_and(|t| t.init_random),
            objective: serde_json::to_value(cfg.objective)?.as_str().unwrap_or_default().to_string(),
            steps: 0,
        };
        source.config.seeq.subtask_conditioning = spec.subtask_conditioning;
        source.config.seeq.network = "target".into();
        source.config.seeq.demo = false;
        let embodiment = match (cfg.embodiment.as_deref(), source.preprocessor.norm_stats().embodiments().as_slice()) {
            (None, [only]) => only.clone(),
            (None, known) => bail!("set `embodiment`: the checkpoint has norm stats for {known:?}"),
            (Some(e), _) => {
                source.preprocessor.norm_stats().get(e)?;
                e.to_string()
            }
        };
        let model_cfg = source.config.clone();

        let dataset_dir = cfg.dataset.clone().context("set `dataset` (--dataset DIR)")?;
        let mut ds_spec = DatasetSpec::new(&dataset_dir);
        ds_spec.action_column = cfg.action_mapping()?;
        ds_spec.state_column = cfg.state_mapping()?;
        ds_spec.subtask_column = cfg.subtask_column.clone();
        for (camera, feature) in cfg.camera_map()? {
            ds_spec = ds_spec.with_camera(camera, feature);
        }
        let dataset =
            LeRobotDataset::open(&ds_spec).with_context(|| format!("opening dataset {}", dataset_dir.display()))?;
        if dataset.action_dim != model_cfg.seeq.action_dim || model_cfg.seeq.action_dim != ACTION_DIM {
            bail!(
                "action_column {:?} gives {}-D actions, the critic's are {}-D",
                cfg.action_column,
                dataset.action_dim,
                model_cfg.seeq.action_dim
            );
        }
        if dataset.state_dim != dataset.action_dim {
            bail!(
                "state_column {:?} gives {}-D states, but the actions are {}-D (chunks are actions relative to the state)",
                cfg.state_column,
                dataset.state_dim,
                dataset.action_dim
            );
        }
        let holdout = match (&cfg.eval_episodes, cfg.activate) {
            (Some(spec), _) => super::eval::select_episodes(&dataset, spec)?,
            (None, true) => default_holdout(dataset.episodes.len())?,
            (None, false) => Vec::new(),
        };
        if holdout.len() == dataset.episodes.len() {
            bail!("eval_episodes holds out every episode of the dataset: none is left to train on");
        }
        let samples: Vec<Sample> = dataset
            .episodes
            .iter()
            .enumerate()
            .filter(|(e, _)| !holdout.contains(e))
            .flat_map(|(e, ep)| {
                (0..ep.len())
                    .filter(move |&f| spec.scope == Scope::Task || ep.subtask[f].is_some())
                    .map(move |frame| Sample { episode: e, frame })
            })
            .collect();
        if samples.is_empty() {
            bail!("the dataset has no usable frames (subtask objectives need subtask annotations)");
        }
        let mut candidates = HashMap::new();
        if spec.backup == Backup::BestOfN {
            for (e, ep) in dataset.episodes.iter().enumerate() {
                let cached = dataset.candidates(e)?.with_context(|| {
                    format!(
                        "objective {:?} needs cached base-policy candidates for episode {} ({})",
                        cfg.objective,
                        ep.index,
                        dataset.candidates_path(ep.index).display()
                    )
                })?;
                cached.expect_horizon(model_cfg.seeq.action_horizon)?;
                candidates.insert(e, cached);
            }
        }

        // Weights: trainable ones become Vars (online) with an EMA copy (target); frozen ones are shared.
        let weights = source.tensors(DType::F32, &device)?;
        let prefixes = source.prefixes(|n| weights.contains_key(n))?;
        let (mut online_map, mut target_map) = (HashMap::new(), HashMap::new());
        let (mut online_vars, mut target_vars, mut frozen) = (Vec::new(), Vec::new(), HashMap::new());
        for (name, t) in weights {
            if is_trainable(&name, cfg.trainable, &prefixes) {
                let (online, target) = (Var::from_tensor(&t)?, Var::from_tensor(&t)?);
                online_map.insert(name.clone(), online.as_tensor().clone());
                target_map.insert(name.clone(), target.as_detached_tensor());
                online_vars.push((name.clone(), online));
                target_vars.push((name, target));
            } else {
                online_map.insert(name.clone(), t.clone());
                target_map.insert(name.clone(), t.clone());
                frozen.insert(name, t);
            }
        }
        online_vars.sort_by(|a, b| a.0.cmp(&b.0));
        target_vars.sort_by(|a, b| a.0.cmp(&b.0));
        let tokens = source.preprocessor.prompt().special_tokens();
        let network = |map| {
            Critic::load(
                VarBuilder::from_tensors(map, DType::F32, &device),
                &prefixes,
                &model_cfg,
                tokens,
                Weights::Live,
            )
        };
        let (online, target) = (network(online_map)?, network(target_map)?);
        let params = AdamWParams { weight_decay: cfg.weight_decay, ..Default::default() };
        let opt = AdamW::new(online_vars.clone(), params)?;
        let schedule = CosineSchedule { peak: cfg.lr, end: cfg.lr_end, warmup: cfg.warmup_steps, total: cfg.steps };
        let clock = Clock { reference_hz: cfg.reference_hz, chunk_seconds: model_cfg.seeq.chunk_seconds };
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let run = format!("{}-{:08x}", out_name(&cfg.out), rand::random::<u32>());
        let mut trainer = Self {
            cfg,
            spec,
            clock,
            dataset,
            candidates,
            samples,
            source,
            model_cfg,
            embodiment,
            online,
            target,
            online_vars,
            target_vars,
            frozen,
            opt,
            schedule,
            rng,
            step: 0,
            device,
            run,
            lineage,
            holdout,
        };
        trainer.try_resume()?;
        tracing::info!(
            samples = trainer.samples.len(),
            episodes = trainer.dataset.episodes.len(),
            held_out = ?trainer.holdout.iter().map(|&e| trainer.dataset.episodes[e].index).collect::<Vec<_>>(),
            trainable = trainer.online_vars.len(),
            objective = ?trainer.cfg.objective,
            start_step = trainer.step,
            "training"
        );
        Ok(trainer)
    }

    pub fn step_index(&self) -> usize {
        self.step
    }

    /// The online network (what gradients update).
    pub fn online(&self) -> &Critic {
        &self.online
    }

    /// The EMA target network (what checkpoints hold).
    pub fn target(&self) -> &Critic {
        &self.target
    }

    pub fn preprocessor(&self) -> &Preprocessor {
        &self.source.preprocessor
    }

    pub fn dataset(&self) -> &LeRobotDataset {
        &self.dataset
    }

    /// The critic input for frame `frame` of episode `episode` (an index into the dataset's episodes) with
    /// `actions` ([n, horizon, 14] chunk-wise deltas, `valid` leading steps) as candidates, preprocessed as the
    /// server preprocesses a robot's request.
    pub fn critic_input(
        &self,
        episode: usize,
        frame: usize,
        actions: &[f32],
        n: usize,
        valid: usize,
    ) -> anyhow::Result<CriticInput> {
        self.input(Sample { episode, frame }, actions, n, valid)
    }

    /// TD targets for (episode, frame) samples, under the target network.
    pub fn td_targets(&self, samples: &[(usize, usize)]) -> anyhow::Result<Vec<f64>> {
        self.targets(&samples.iter().map(|&(episode, frame)| Sample { episode, frame }).collect::<Vec<_>>())
    }

    /// The DecodeSubtask input of frame `frame` of episode `episode`: its images and task, the subtask left for
    /// the critic to decode.
    pub fn decode_input(&self, episode: usize, frame: usize) -> anyhow::Result<CriticInput> {
        self.prepare(Sample { episode, frame }, None, None)
    }

    /// A frame as the server would preprocess a robot's request of it, with `subtask` and `candidates`
    /// (values, count, valid steps).
    fn prepare(
        &self,
        sample: Sample,
        subtask: Option<&str>,
        candidates: Option<(&[f32], usize, usize)>,
    ) -> anyhow::Result<CriticInput> {
        let ep = &self.dataset.episodes[sample.episode];
        let images = self.dataset.frame_images(sample.episode, sample.frame)?;
        let obs = RawObservation {
            task: &ep.task,
            embodiment: &self.embodiment,
            images: images.iter().map(|(c, image)| (c.as_str(), image.image_data())).collect(),
        };
        let raw = candidates.map(|(values, count, valid)| RawCandidates {
            count,
            steps: self.model_cfg.seeq.action_horizon,
            dims: ACTION_DIM,
            values,
            valid_steps: Some(valid),
            normalized: false,
        });
        Ok(self.source.preprocessor.prepare(&obs, subtask, raw.as_ref())?)
    }

    /// A frame with its annotated subtask and `n` candidate `actions` of `valid` steps.
    fn input(&self, sample: Sample, actions: &[f32], n: usize, valid: usize) -> anyhow::Result<CriticInput> {
        let subtask = self.dataset.episodes[sample.episode].subtask_text(&self.dataset.subtasks, sample.frame);
        self.prepare(sample, Some(subtask.unwrap_or("")), Some((actions, n, valid)))
    }

    /// The objective trained (and evaluated) against.
    pub fn objective(&self) -> &ObjectiveSpec {
        &self.spec
    }

    /// How seconds map to discounts and chunk windows.
    pub fn clock(&self) -> &Clock {
        &self.clock
    }

    /// Where the return of frame `frame` of episode `episode` ends: the first frame past its subtask (or past
    /// the episode, for task-scoped objectives). The end of a failed episode earns nothing.
    pub fn return_boundary(&self, episode: usize, frame: usize) -> Boundary {
        let ep = &self.dataset.episodes[episode];
        let end = match self.spec.scope {
            Scope::Subtask => subtask_end(&ep.subtask, frame),
            Scope::Task => ep.len(),
        };
        Boundary { frame: end, rewarded: ep.success || end < ep.len() }
    }

    fn transition(&self, sample: Sample) -> Transition {
        let boundary = self.return_boundary(sample.episode, sample.frame);
        transition(&self.spec, &self.clock, self.dataset.episodes[sample.episode].fps, sample.frame, boundary)
    }

    /// TD targets for a batch, with the target network.
    fn targets(&self, batch: &[Sample]) -> anyhow::Result<Vec<f64>> {
        let horizon = self.model_cfg.seeq.action_horizon;
        let transitions: Vec<Transition> = batch.iter().map(|&s| self.transition(s)).collect();
        let mut inputs = Vec::new();
        for (s, t) in batch.iter().zip(&transitions) {
            let Some((next, _)) = t.bootstrap else { continue };
            let ep = &self.dataset.episodes[s.episode];
            let next_sample = Sample { episode: s.episode, frame: next };
            let valid = valid_steps(ep.fps, self.clock.chunk_seconds, horizon, ep.len() - next);
            inputs.push(match self.spec.backup {
                Backup::BestOfN => {
                    let cached = &self.candidates[&s.episode];
                    self.input(next_sample, cached.frame(next), cached.num_candidates, valid)?
                }
                Backup::NextAction => {
                    let chunk = chunk_at(ep, next, horizon, self.clock.chunk_seconds)?;
                    self.input(next_sample, &chunk.actions, 1, chunk.valid_steps)?
                }
                Backup::MonteCarlo => unreachable!("Monte-Carlo transitions never bootstrap"),
            });
        }
        let mut next_q = if inputs.is_empty() { Vec::new() } else { self.target.run(&inputs)? }.into_iter();
        transitions
            .iter()
            .map(|t| {
                let q = match t.bootstrap {
                    Some(_) => {
                        let out = next_q.next().expect("one output per bootstrapped transition");
                        let q = out.q_values.unwrap_or_default();
                        Some(q.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64)
                    }
                    None => None,
                };
                Ok(t.target(q))
            })
            .collect()
    }

    /// Loss gradients of one micro-batch, with its losses weighted by `weight` (its share of the batch).
    fn micro_batch(&self, batch: &[Sample], weight: f64) -> anyhow::Result<MicroBatch> {
        let horizon = self.model_cfg.seeq.action_horizon;
        let targets = self.targets(batch)?;
        let inputs = batch
            .iter()
            .map(|&s| {
                let chunk = chunk_at(&self.dataset.episodes[s.episode], s.frame, horizon, self.clock.chunk_seconds)?;
                self.input(s, &chunk.actions, 1, chunk.valid_steps)
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let prefix = self.online.prefill(&inputs)?;
        let candidates: Vec<_> = inputs.iter().map(|i| i.candidates.as_ref()).collect();
        let q = self.online.score_tensor(&prefix, &candidates)?;
        let y = Tensor::new(targets.iter().map(|&v| v as f32).collect::<Vec<_>>().as_slice(), &self.device)?;
        let q_values: Vec<f32> = q.to_dtype(DType::F32)?.to_vec1()?;
        let td = (q - y)?.sqr()?.mean_all()?;
        let (loss, ntp) = if self.spec.ntp_weight > 0.0 {
            let ntp = self.online.subtask_nll(&prefix)?;
            ((&td + (&ntp * self.spec.ntp_weight)?)?, ntp.to_scalar::<f32>()? as f64)
        } else {
            (td.clone(), 0.0)
        };
        let grads = (loss * weight)?.backward()?;
        Ok(MicroBatch { grads, td: td.to_scalar::<f32>()? as f64 * weight, ntp: ntp * weight, q: q_values, targets })
    }

    /// One optimiser step on a random batch, in micro-batches of `micro_batch_size` whose gradients add up
    /// to the whole batch's.
    pub fn train_step(&mut self) -> anyhow::Result<StepStats> {
        let batch: Vec<Sample> =
            (0..self.cfg.batch_size).map(|_| self.samples[self.rng.random_range(0..self.samples.len())]).collect();
        let micro = match self.cfg.micro_batch_size {
            0 => batch.len(),
            m => m.min(batch.len()),
        };
        let (mut grads, mut td_loss, mut ntp_loss): (Option<GradStore>, f64, f64) = (None, 0.0, 0.0);
        let (mut q, mut targets) = (Vec::new(), Vec::new());
        for part in batch.chunks(micro) {
            let MicroBatch { grads: g, td, ntp, q: part_q, targets: part_targets } =
                self.micro_batch(part, part.len() as f64 / batch.len() as f64)?;
            td_loss += td;
            ntp_loss += ntp;
            q.extend(part_q.into_iter().map(f64::from));
            targets.extend(part_targets);
            grads = Some(match grads {
                None => g,
                Some(mut acc) => {
                    for (_, var) in &self.online_vars {
                        if let Some(new) = g.get(var.as_tensor()) {
                            let sum = match acc.get(var.as_tensor()) {
                                Some(old) => (old + new)?,
                                None => new.clone(),
                            };
                            acc.insert(var.as_tensor(), sum);
                        }
                    }
                    acc
                }
            });
        }
        let grads = grads.expect("a batch has at least one micro-batch");
        let lr = self.schedule.lr(self.step);
        let grad_norm = self.opt.step(&grads, lr, self.cfg.grad_clip)?;
        let pairs: Vec<(Var, Tensor)> = self
            .target_vars
            .iter()
            .zip(&self.online_vars)
            .map(|((_, t), (_, o))| (t.clone(), o.as_tensor().clone()))
            .collect();
        ema_update(&pairs, self.cfg.ema_tau)?;
        self.step += 1;
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let q_mean = mean(&q);
        let q_std = (q.iter().map(|x| (x - q_mean).powi(2)).sum::<f64>() / q.len().max(1) as f64).sqrt();
        Ok(StepStats {
            step: self.step,
            td_loss,
            ntp_loss,
            loss: td_loss + self.spec.ntp_weight * ntp_loss,
            lr,
            grad_norm,
            td_target_mean: mean(&targets),
            q_mean,
            q_std,
        })
    }

    /// Tensors of the target network by checkpoint name.
    fn target_tensors(&self) -> HashMap<String, Tensor> {
        self.target_vars
            .iter()
            .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
            .chain(self.frozen.iter().map(|(n, t)| (n.clone(), t.clone())))
            .collect()
    }

    /// Writes the target network with its lineage as a checkpoint directory `out/checkpoints/step-NNNNNN`, with
    /// the run's resolved training config beside it (`train.toml`, loadable with `--config`), points
    /// `out/checkpoints/last` at it, and returns it with the version it is pushed as, `<run>-step-NNNNNN`.
    pub fn save_checkpoint(&self) -> anyhow::Result<(String, PathBuf)> {
        let version = format!("{}-step-{:06}", self.run, self.step);
        let name = format!("step-{:06}", self.step);
        let checkpoints = checkpoints_dir(&self.cfg.out);
        let dir = checkpoints.join(&name);
        let tokenizer_json = std::fs::read(&self.source.files.tokenizer)?;
        let norm_stats_json = std::fs::read(&self.source.files.norm_stats)?;
        let mut config = self.model_cfg.clone();
        config.seeq.trained = Some(TrainedFrom { steps: self.step as u64, ..self.lineage.clone() });
        let contents = CheckpointContents {
            config: &config,
            tensors: &self.target_tensors(),
            tokenizer_json: &tokenizer_json,
            norm_stats_json: &norm_stats_json,
        };
        let train_toml = toml::to_string(&self.cfg).context("the training config as TOML")?;
        crate::durable::write_dir(&dir, |staging| {
            write_files(staging, &contents)?;
            Ok(std::fs::write(staging.join(TRAIN_CONFIG_FILE), train_toml)?)
        })
        .with_context(|| format!("writing checkpoint {}", dir.display()))?;
        crate::durable::point_symlink(&checkpoints.join("last"), Path::new(&name))
            .with_context(|| format!("pointing {}/last at {name}", checkpoints.display()))?;
        self.save_resume()?;
        Ok((version, dir))
    }

    /// Evaluates the checkpoint just saved (the target network) on the held-out episodes, writes the evaluation
    /// beside it (`eval.json`, `eval/*.png`), and says whether it meets every gate (logging the ones it misses).
    fn passes_gate(&self, version: &str, dir: &Path) -> anyhow::Result<bool> {
        let gate = super::eval::Gate {
            max_td_mse: self.cfg.gate_max_td_error,
            min_return_correlation: self.cfg.gate_min_return_correlation,
            min_subtask_exact_match: self.cfg.gate_min_subtask_exact_match,
        };
        let options = super::eval::EvalOptions {
            episodes: self.holdout.clone(),
            stride: self.cfg.eval_stride,
            decode: gate.min_subtask_exact_match > 0.0,
        };
        let evaluation = super::eval::evaluate(self, &options)?;
        let failures = gate.failures(&evaluation.report);
        let record = serde_json::json!({ "version": version, "report": evaluation.report, "gate_failures": failures });
        crate::durable::write_file(&dir.join("eval.json"), serde_json::to_string_pretty(&record)?.as_bytes())?;
        evaluation.write_plots(&dir.join("eval"))?;
        let report = &evaluation.report;
        if failures.is_empty() {
            tracing::info!(
                version,
                td_mse = report.td_mse,
                q_return_correlation = report.q_return_correlation,
                "the held-out evaluation meets every gate: the push activates it"
            );
        } else {
            tracing::warn!(version, failed = %failures.join("; "),
                "the held-out evaluation misses a gate: the push only stages it (`seeq checkpoints activate` serves \
                 it by hand)");
        }
        Ok(failures.is_empty())
    }

    /// Deletes the oldest `out/checkpoints/step-*` beyond the newest `keep` (0: keep all), except those in
    /// `busy` (a push still reading them).
    fn prune_checkpoints(&self, busy: &std::collections::HashSet<PathBuf>) -> anyhow::Result<()> {
        if self.cfg.keep == 0 {
            return Ok(());
        }
        let checkpoints = checkpoints_dir(&self.cfg.out);
        let mut steps: Vec<PathBuf> = std::fs::read_dir(&checkpoints)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("step-")) && p.is_dir())
            .collect();
        steps.sort();
        let old = steps.len().saturating_sub(self.cfg.keep);
        for dir in steps.into_iter().take(old).filter(|d| !busy.contains(d)) {
            std::fs::remove_dir_all(&dir).with_context(|| format!("removing old checkpoint {}", dir.display()))?;
            tracing::info!(dir = %dir.display(), keep = self.cfg.keep, "removed an old checkpoint");
        }
        Ok(())
    }

    /// This run's name, which its pushed versions start with.
    pub fn run_name(&self) -> &str {
        &self.run
    }

    /// Everything a resumed run needs to continue exactly: online and target networks, optimiser moments, the
    /// step and the sampler's position.
    pub fn state(&self) -> TrainingState {
        let vars = |v: &[(String, Var)]| v.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())).collect();
        TrainingState {
            step: self.step,
            sampler_word_pos: self.rng.get_word_pos(),
            online: vars(&self.online_vars),
            target: vars(&self.target_vars),
            optimizer: self.opt.state(),
        }
    }

    fn save_resume(&self) -> anyhow::Result<()> {
        let state = self.state();
        let record = ResumeState {
            step: state.step,
            objective: self.cfg.objective,
            trainable: self.cfg.trainable,
            sampler_word_pos: Some(state.sampler_word_pos.to_string()),
            run: Some(self.run.clone()),
        };
        crate::durable::write_dir(&resume_dir(&self.cfg.out), |dir| {
            candle_core::safetensors::save(&state.online, dir.join("online.safetensors"))?;
            candle_core::safetensors::save(&state.target, dir.join("target.safetensors"))?;
            candle_core::safetensors::save(&state.optimizer, dir.join("optimizer.safetensors"))?;
            std::fs::write(dir.join("state.json"), serde_json::to_string_pretty(&record)?)?;
            Ok(())
        })
    }

    fn try_resume(&mut self) -> anyhow::Result<()> {
        let dir = resume_dir(&self.cfg.out);
        crate::durable::recover_dir(&dir)?;
        let Ok(text) = std::fs::read_to_string(dir.join("state.json")) else { return Ok(()) };
        let state: ResumeState =
            serde_json::from_str(&text).with_context(|| format!("{}: invalid resume state", dir.display()))?;
        if state.objective != self.cfg.objective || state.trainable != self.cfg.trainable {
            bail!("{} holds a run with a different objective or trainable set; use another `out`", dir.display());
        }
        let load = |file: &str| candle_core::safetensors::load(dir.join(file), &self.device);
        for (file, vars) in [("online.safetensors", &self.online_vars), ("target.safetensors", &self.target_vars)] {
            let saved = load(file)?;
            for (name, var) in vars {
                var.set(saved.get(name).with_context(|| format!("{file} lacks {name}"))?)?;
            }
        }
        self.opt.restore(&load("optimizer.safetensors")?, state.step)?;
        self.step = state.step;
        self.run = state.run.unwrap_or_else(|| out_name(&self.cfg.out));
        self.rng = match &state.sampler_word_pos {
            Some(pos) => {
                let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed);
                rng.set_word_pos(pos.parse().context("resume state: sampler_word_pos")?);
                rng
            }
            None => ChaCha8Rng::seed_from_u64(self.cfg.seed.wrapping_add(state.step as u64)),
        };
        tracing::info!(step = state.step, dir = %dir.display(), "resumed");
        Ok(())
    }

    /// Trains to `steps`, logging every `log_every` steps (`out/metrics.jsonl`, TensorBoard events, progress),
    /// saving every `save_every` and `push_every` steps and at the end (keeping the newest `keep`), and pushing
    /// every `push_every` steps and at the end. Pushes run in the background, one after the other, with
    /// retries; a failed intermediate push is logged and training goes on. A failed final push is an error
    /// (`push_failure = fail`, the default) or a warning (`warn`).
    pub fn run(&mut self) -> anyhow::Result<Vec<StepStats>> {
        let runtime = tokio::runtime::Runtime::new()?;
        // Pushes run one after the other: each waits for the one before, so only the last is held here.
        let mut last_push: Option<tokio::task::JoinHandle<anyhow::Result<()>>> = None;
        // Checkpoints a push has yet to read, which pruning must leave alone.
        let pushing: Arc<std::sync::Mutex<std::collections::HashSet<PathBuf>>> = Arc::default();
        let push_target = self.cfg.push.clone();
        let admin_token = match &self.cfg.admin_token_file {
            None => String::new(),
            Some(file) => {
                crate::push::read_token_file(file)?.into_iter().next().context("the admin token file is empty")?
            }
        };
        let push_options = Arc::new(self.push_options()?);
        let mut history = Vec::new();
        let started = Instant::now();
        let first = self.step;
        let mut log = RunLog::open(&self.cfg.out, first, self.cfg.steps)?;
        let every = |n: usize, step: usize| n > 0 && step.is_multiple_of(n);
        while self.step < self.cfg.steps {
            let stats = self.train_step()?;
            log.tick(&stats);
            if self.cfg.log_every > 0 && (stats.step % self.cfg.log_every == 0 || stats.step == 1) {
                log.record(&stats)?;
            }
            history.push(stats);
            let (at_push, last) = (every(self.cfg.push_every, self.step), self.step == self.cfg.steps);
            if at_push || last || every(self.cfg.save_every, self.step) {
                let (version, dir) = self.save_checkpoint()?;
                tracing::info!(%version, dir = %dir.display(), "saved checkpoint");
                if let (Some(target), true) = (push_target.clone(), at_push || last) {
                    let serve_it = self.cfg.activate && self.passes_gate(&version, &dir)?;
                    let options =
                        Arc::new(crate::push::PushOptions { stage_only: !serve_it, ..(*push_options).clone() });
                    let token = admin_token.clone();
                    let previous = last_push.take();
                    let pushing = pushing.clone();
                    pushing.lock().unwrap_or_else(|e| e.into_inner()).insert(dir.clone());
                    last_push = Some(runtime.spawn(async move {
                        if let Some(p) = previous {
                            if let Ok(Err(e)) = p.await {
                                tracing::warn!("an earlier push failed, training goes on: {e:#}");
                            }
                        }
                        let pushed = crate::push::push_checkpoint(&target, &token, &dir, &version, &options).await;
                        pushing.lock().unwrap_or_else(|e| e.into_inner()).remove(&dir);
                        let receipt = pushed.with_context(|| format!("pushing {version} to {target}"))?;
                        tracing::info!(version = %receipt.version, activated = receipt.activated, "pushed checkpoint");
                        Ok(())
                    }));
                }
                self.prune_checkpoints(&pushing.lock().unwrap_or_else(|e| e.into_inner()))?;
            }
        }
        log.finish(&self.cfg.out)?;
        let secs = started.elapsed().as_secs_f64();
        tracing::info!(
            steps = self.step - first,
            seconds = secs,
            steps_per_s = (self.step - first) as f64 / secs,
            "training done"
        );
        // The last push waits for the ones before it, so its outcome is the final push's.
        if let Some(last) = last_push {
            match (runtime.block_on(last)?, self.cfg.push_failure) {
                (Ok(()), _) => {}
                (Err(e), PushFailure::Fail) => {
                    return Err(e.context(
                        "the final checkpoint did not reach the server (it is saved under out/checkpoints/; push it \
                         again, or pass --push-failure warn to accept this)",
                    ))
                }
                (Err(e), PushFailure::Warn) => tracing::warn!("the final push failed (push_failure = warn): {e:#}"),
            }
        }
        Ok(history)
    }

    fn push_options(&self) -> anyhow::Result<crate::push::PushOptions> {
        crate::push::PushOptions::with_tls_files(self.cfg.push_ca_file.as_deref(), self.cfg.push_tls_name.as_deref())
            .context("push_ca_file")
    }
}
