//! The training worker on tiny LeRobot datasets written by the tests: TD targets checked by hand, losses
//! that go down, resume.

mod common;

use std::path::Path;

use seeq::config::{load_layered, Layered};
use seeq::train::config::{TrainArgs, TrainConfig, Trainable};
use seeq::train::objective::Objective;
use seeq::train::synthetic::{write_synthetic_dataset, SyntheticSpec};
use seeq::train::trainer::Trainer;

/// A run on the parity fixture checkpoint (56x56 cameras, horizon 8, embodiment aloha_eef).
fn config(dataset: &Path, out: &Path) -> TrainConfig {
    TrainConfig {
        dataset: Some(dataset.to_path_buf()),
        init: Some(common::fixture_checkpoint().display().to_string()),
        out: out.to_path_buf(),
        embodiment: Some("aloha_eef".into()),
        batch_size: 4,
        log_every: 0,
        ..TrainConfig::default()
    }
}

fn dataset(dir: &Path, fps: u32) -> std::path::PathBuf {
    let root = dir.join(format!("ds-{fps}"));
    let spec = SyntheticSpec::new(fps, vec![3 * fps as usize, 2 * fps as usize]).with_candidates(4, 8, 1.0);
    write_synthetic_dataset(&root, &spec).unwrap();
    root
}

#[test]
fn td_targets_are_the_discounted_boundary_reward_or_the_best_candidate_under_the_target_network() {
    let dir = tempfile::tempdir().unwrap();
    for fps in [30u32, 50] {
        let root = dataset(dir.path(), fps);
        let trainer = Trainer::new(config(&root, &dir.path().join(format!("run-{fps}")))).unwrap();
        let ds = trainer.dataset();
        let ep = &ds.episodes[0];
        let window = fps as usize; // round(fps * 1 s)
        let end_of = |t: usize| (t + 1..ep.len()).find(|&f| ep.subtask[f] != ep.subtask[t]).unwrap_or(ep.len());
        // A frame whose subtask ends within the window: terminal, y = 0.999^(150 * seconds to the boundary).
        let terminal = (0..ep.len()).find(|&t| end_of(t) <= t + window && end_of(t) > t + 3).unwrap();
        let seconds = (end_of(terminal) - terminal) as f64 / fps as f64;
        // A frame whose subtask goes on past the window: y = 0.999^150 * max_k Q_target(s_{t+H}, a_k).
        let bootstrapped = (0..ep.len()).find(|&t| end_of(t) > t + window).unwrap();
        let y = trainer.td_targets(&[(0, terminal), (0, bootstrapped)]).unwrap();
        assert!(
            (y[0] - 0.999f64.powf(150.0 * seconds)).abs() < 1e-9,
            "fps {fps}: {} vs {}",
            y[0],
            0.999f64.powf(150.0 * seconds)
        );

        let next = bootstrapped + window;
        let cached = ds.candidates(0).unwrap().unwrap();
        let valid = window.min(8).min(ep.len() - next);
        let input = trainer.critic_input(0, next, cached.frame(next), cached.num_candidates, valid).unwrap();
        let q = trainer.target().run(&[input]).unwrap().remove(0).q_values.unwrap();
        assert_eq!(q.len(), 4);
        let best = q.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
        assert!(q.iter().any(|&v| (v as f64) < best), "candidates should score differently: {q:?}");
        let expect = 0.999f64.powi(150) * best;
        assert!((y[1] - expect).abs() < 1e-5, "fps {fps}: {} vs {expect}", y[1]);
    }
}

/// The target network that the TD targets come from scores with the weights its moving average gave it: the
/// Q-values of the checkpoint it saves, loaded as the server loads one. (Its RMSNorms once formed (1 + w) when the
/// network was built and kept the initial norm weights from then on.)
#[test]
fn the_target_network_scores_with_the_weights_its_moving_average_gave_it() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), 30);
    let cfg = TrainConfig { lr: 1e-2, lr_end: 1e-2, ema_tau: 1.0, ..config(&root, &dir.path().join("run")) };
    let mut trainer = Trainer::new(cfg).unwrap();
    let before = seeq::load::LoadedCritic::load(
        common::fixture_checkpoint().to_str(),
        &candle_core::Device::Cpu,
        seeq::load::Precision::F32,
    )
    .unwrap();
    for _ in 0..2 {
        trainer.train_step().unwrap();
    }
    let (_, saved) = trainer.save_checkpoint().unwrap();
    let after =
        seeq::load::LoadedCritic::load(saved.to_str(), &candle_core::Device::Cpu, seeq::load::Precision::F32).unwrap();
    let cached = trainer.dataset().candidates(0).unwrap().unwrap();
    let input = trainer.critic_input(0, 0, cached.frame(0), cached.num_candidates, 8).unwrap();
    let q =
        |critic: &seeq::model::Critic| critic.run(std::slice::from_ref(&input)).unwrap().remove(0).q_values.unwrap();
    let (target, saved, initial) = (q(trainer.target()), q(&after.network), q(&before.network));
    let gap = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert!(gap(&saved, &initial) > 1e-3, "two steps at lr 1e-2 moved the target: {saved:?} vs {initial:?}");
    assert!(gap(&target, &saved) < 1e-5, "the target network {target:?} scores as its saved weights {saved:?}");
}

#[test]
fn a_short_run_lowers_both_the_td_and_the_next_token_loss() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), 30);
    let cfg = TrainConfig {
        steps: 30,
        lr: 2e-3,
        lr_end: 2e-3,
        ntp_weight: 1.0,
        seed: 7,
        ..config(&root, &dir.path().join("run"))
    };
    let history = Trainer::new(cfg).unwrap().run().unwrap();
    assert_eq!(history.len(), 30);
    let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
    let td: Vec<f64> = history.iter().map(|s| s.td_loss).collect();
    let ntp: Vec<f64> = history.iter().map(|s| s.ntp_loss).collect();
    println!("td {td:?}\nntp {ntp:?}");
    assert!(mean(&td[25..]) < 0.5 * mean(&td[..5]), "TD loss did not drop: {td:?}");
    assert!(mean(&ntp[25..]) < 0.7 * mean(&ntp[..5]), "NTP loss did not drop: {ntp:?}");
    assert!(history.iter().all(|s| s.grad_norm.is_finite() && s.lr == 2e-3));
    assert!(saved_checkpoint(&dir.path().join("run"), 30).join("model.safetensors").is_file());
}

#[test]
fn a_restarted_run_resumes_from_its_last_save() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), 30);
    let out = dir.path().join("run");
    let cfg = TrainConfig { steps: 2, push_every: 2, trainable: Trainable::Heads, ..config(&root, &out) };
    let mut first = Trainer::new(cfg.clone()).unwrap();
    first.run().unwrap();
    let mut resumed = Trainer::new(TrainConfig { steps: 3, ..cfg.clone() }).unwrap();
    assert_eq!(resumed.step_index(), 2);
    // The resumed run keeps its name, so its pushes continue the same version series.
    assert_eq!(resumed.run_name(), first.run_name());
    assert!(first.run_name().starts_with("run-"), "{}", first.run_name());
    resumed.run().unwrap();
    assert_eq!(resumed.step_index(), 3);
    let three = saved_checkpoint(&out, 3);
    let saved: serde_json::Value = serde_json::from_slice(&std::fs::read(three.join("config.json")).unwrap()).unwrap();
    assert_eq!(saved["seeq"]["trained"]["steps"], serde_json::json!(3), "the lineage counts the resumed steps");
    assert_eq!(saved["seeq"]["trained"]["objective"], serde_json::json!("seeq-td-bon"));
    // A different objective must not silently reuse the state.
    let other = TrainConfig { objective: Objective::SubtaskSarsa, ..cfg };
    assert!(Trainer::new(other).is_err());
}

/// Bit-for-bit: a run interrupted after its save at step 2 and restarted continues exactly as if it had never
/// stopped (weights, target network, optimizer moments and the sampler's draws).
#[test]
fn two_steps_a_restart_and_one_more_equal_three_straight_steps_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), 30);
    let cfg = |out: &str| TrainConfig {
        steps: 3,
        lr: 1e-3,
        warmup_steps: 1,
        trainable: Trainable::Heads,
        seed: 5,
        ..config(&root, &dir.path().join(out))
    };
    let mut straight = Trainer::new(cfg("straight")).unwrap();
    for _ in 0..3 {
        straight.train_step().unwrap();
    }
    let mut interrupted = Trainer::new(cfg("interrupted")).unwrap();
    interrupted.train_step().unwrap();
    interrupted.train_step().unwrap();
    interrupted.save_checkpoint().unwrap();
    drop(interrupted);
    let mut resumed = Trainer::new(cfg("interrupted")).unwrap();
    assert_eq!(resumed.step_index(), 2);
    resumed.train_step().unwrap();

    let (a, b) = (straight.state(), resumed.state());
    assert_eq!((a.step, a.sampler_word_pos), (b.step, b.sampler_word_pos));
    let bits = |t: &candle_core::Tensor| -> Vec<u32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap().into_iter().map(f32::to_bits).collect()
    };
    for (what, x, y) in
        [("online", &a.online, &b.online), ("target", &a.target, &b.target), ("adam", &a.optimizer, &b.optimizer)]
    {
        assert_eq!(x.len(), y.len(), "{what}");
        assert!(!x.is_empty(), "{what}");
        for (name, t) in x {
            assert_eq!(bits(t), bits(&y[name]), "{what} {name} differs after the restart");
        }
    }
}

#[test]
fn every_objective_trains_a_step() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), 50);
    for objective in [
        Objective::SubtaskSarsa,
        Objective::TaskMc,
        Objective::TaskTdBon,
        Objective::NtpNoConditioning,
        Objective::Neither,
    ] {
        let out = dir.path().join(format!("{objective:?}"));
        let cfg = TrainConfig { steps: 1, objective, trainable: Trainable::Heads, ..config(&root, &out) };
        let stats = Trainer::new(cfg).unwrap().run().unwrap();
        assert!(stats[0].td_loss.is_finite(), "{objective:?}");
        let spec = objective.spec();
        assert_eq!(stats[0].ntp_loss > 0.0, spec.ntp_weight > 0.0, "{objective:?}");
        let config = saved_checkpoint(&out, 1).join("config.json");
        let saved: serde_json::Value = serde_json::from_slice(&std::fs::read(config).unwrap()).unwrap();
        assert_eq!(
            saved["seeq"]["subtask_conditioning"],
            serde_json::json!(spec.subtask_conditioning),
            "{objective:?}"
        );
        assert_eq!(saved["seeq"]["network"], serde_json::json!("target"));
    }
}

#[test]
fn the_train_config_layers_flags_over_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("train.toml");
    std::fs::write(&file, "steps = 5\nobjective = \"task-mc\"\nbatch_size = 3\n").unwrap();
    let args = TrainArgs { steps: Some(9), ..Default::default() };
    let cfg = load_layered(args, Some(&file)).unwrap();
    assert_eq!((cfg.steps, cfg.objective, cfg.batch_size), (9, Objective::TaskMc, 3));
    assert_eq!(TrainArgs::default().resolve(), TrainConfig::default());
}

/// A one-subtask problem with a closed-form optimal Q. Every episode starts from the same still pose and the
/// same images; its chunk pushes the left arm by `dx` per step, and a larger push finishes sooner: episodes
/// last 24, 16 or 8 frames at 30 fps, all inside one 1 s window, so every transition is terminal and
/// Q*(s_0, a_dx) = 0.999^(150 * length / 30). The trained critic must rank the three chunks by it.
#[test]
fn the_trained_critic_ranks_candidates_by_the_closed_form_optimal_q() {
    use seeq::train::synthetic::{write_episodes, EpisodeData};
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let pushes = [(0.0f32, 24usize), (0.35, 16), (0.7, 8)];
    let pose: Vec<f32> = vec![0.3, 0.2, 0.2, 0.0, 0.0, 0.0, 0.5, 0.3, -0.2, 0.2, 0.0, 0.0, 0.0, 0.5];
    let episodes: Vec<EpisodeData> = (0..6)
        .map(|i| {
            let (dx, len) = pushes[i % 3];
            let mut action = pose.clone();
            action[0] += dx;
            EpisodeData::new(0, vec![pose.clone(); len], vec![action; len], vec![0; len])
        })
        .collect();
    let mut spec = SyntheticSpec::new(30, vec![]).with_candidates(2, 8, 1.0);
    spec.tasks = vec!["push the block".into()];
    spec.subtasks = vec!["push".into()];
    write_episodes(&root, &spec, &episodes).unwrap();

    let cfg = TrainConfig {
        steps: 240,
        batch_size: 8,
        lr: 1e-3,
        lr_end: 1e-3,
        seed: 3,
        ..config(&root, &dir.path().join("run"))
    };
    let mut trainer = Trainer::new(cfg).unwrap();
    trainer.run().unwrap();

    // The three chunks at frame 0 (where every episode looks the same), scored together.
    let mut actions = Vec::new();
    for e in 0..3 {
        let chunk = seeq::train::chunks::chunk_at(&trainer.dataset().episodes[e], 0, 8, 1.0).unwrap();
        actions.extend(chunk.actions);
    }
    let input = trainer.critic_input(0, 0, &actions, 3, 8).unwrap();
    let q = trainer.online().run(&[input]).unwrap().remove(0).q_values.unwrap();
    let optimal: Vec<f64> = pushes.iter().map(|(_, len)| 0.999f64.powf(150.0 * *len as f64 / 30.0)).collect();
    println!("learned {q:?}, optimal {optimal:?}");
    assert!(q[0] < q[1] && q[1] < q[2], "ranking {q:?} should follow the optimal Q {optimal:?}");
    for (learned, best) in q.iter().zip(&optimal) {
        assert!((*learned as f64 - best).abs() < 0.05, "learned {q:?} vs optimal {optimal:?}");
    }
}

#[test]
fn micro_batches_give_the_same_step_as_the_whole_batch() {
    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), 30);
    let run = |micro: usize, name: &str| {
        let cfg = TrainConfig {
            steps: 1,
            lr: 1e-3,
            micro_batch_size: micro,
            seed: 11,
            ..config(&root, &dir.path().join(name))
        };
        let mut trainer = Trainer::new(cfg).unwrap();
        let stats = trainer.train_step().unwrap();
        let chunk = seeq::train::chunks::chunk_at(&trainer.dataset().episodes[0], 0, 8, 1.0).unwrap();
        let input = trainer.critic_input(0, 0, &chunk.actions, 1, chunk.valid_steps).unwrap();
        (stats, trainer.online().run(&[input]).unwrap().remove(0).q_values.unwrap()[0])
    };
    let (whole, q_whole) = run(0, "whole");
    let (parts, q_parts) = run(1, "parts");
    assert!((whole.td_loss - parts.td_loss).abs() < 1e-5 * whole.td_loss.max(1.0), "{whole:?} vs {parts:?}");
    assert!((whole.ntp_loss - parts.ntp_loss).abs() < 1e-4, "{whole:?} vs {parts:?}");
    assert!((whole.grad_norm - parts.grad_norm).abs() < 1e-3 * whole.grad_norm.max(1.0), "{whole:?} vs {parts:?}");
    // Adam's first step is ~lr * sign(g) per weight, so float rounding in the summed gradients shows up at
    // the 1e-5 level in Q after one step at lr 1e-3; a wrong accumulation (e.g. unweighted) is off by far more.
    assert!((q_whole - q_parts).abs() < 1e-4, "{q_whole} vs {q_parts}");
}

/// The checkpoint a run into `out` saved at `step`.
fn saved_checkpoint(out: &Path, step: usize) -> std::path::PathBuf {
    out.join("checkpoints").join(format!("step-{step:06}"))
}

/// A run leaves what labs read: metrics.jsonl and TensorBoard scalars equal to the steps it took, the newest
/// `keep` checkpoints of those saved every `save_every` steps, `last` pointing at the newest, and beside each
/// checkpoint the resolved config, which `--config` loads back to the same run.
#[test]
fn a_run_writes_its_metrics_tensorboard_events_and_keeps_the_newest_checkpoints_with_their_config() {
    use seeq::train::run_log::{metrics_path, tensorboard_dir};
    use seeq::train::tfevents::{read_events, What};
    use seeq::train::trainer::{checkpoints_dir, TRAIN_CONFIG_FILE};

    let dir = tempfile::tempdir().unwrap();
    let root = dataset(dir.path(), 30);
    let out = dir.path().join("run");
    let cfg = TrainConfig {
        steps: 6,
        batch_size: 2,
        trainable: Trainable::Heads,
        log_every: 1,
        save_every: 2,
        keep: 2,
        ..config(&root, &out)
    };
    let history = Trainer::new(cfg.clone()).unwrap().run().unwrap();
    assert_eq!(history.len(), 6);

    let lines: Vec<serde_json::Value> = std::fs::read_to_string(metrics_path(&out))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 6, "one record per logged step");
    for (line, stats) in lines.iter().zip(&history) {
        assert_eq!(line["step"].as_u64(), Some(stats.step as u64));
        // serde_json's default float parsing may differ from the printed value in the last digit.
        let close = |key: &str, want: f64| (line[key].as_f64().unwrap() - want).abs() <= 1e-12 * want.abs().max(1.0);
        assert!(close("td_loss", stats.td_loss) && close("q_std", stats.q_std), "{line} vs {stats:?}");
        assert!(stats.q_std > 0.0 && stats.td_target_mean.is_finite() && stats.loss >= stats.td_loss);
    }

    let event_files: Vec<_> = std::fs::read_dir(tensorboard_dir(&out)).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(event_files.len(), 1);
    let td: Vec<(i64, f32)> = read_events(&event_files[0])
        .unwrap()
        .into_iter()
        .filter_map(|e| match e.what {
            Some(What::Summary(s)) => {
                s.value.iter().find(|v| v.tag == "loss/td").and_then(|v| v.simple_value).map(|v| (e.step, v))
            }
            _ => None,
        })
        .collect();
    let want: Vec<(i64, f32)> = history.iter().map(|s| (s.step as i64, s.td_loss as f32)).collect();
    assert_eq!(td, want);
    for plot in ["loss.png", "q.png"] {
        let png = std::fs::read(seeq::train::run_log::plots_dir(&out).join(plot)).unwrap();
        let decoded = image::load_from_memory(&png).unwrap();
        assert_eq!((decoded.width(), decoded.height()), (960, 540), "{plot}");
    }

    let checkpoints = checkpoints_dir(&out);
    let mut saved: Vec<String> = std::fs::read_dir(&checkpoints)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.starts_with("step-"))
        .collect();
    saved.sort();
    assert_eq!(saved, ["step-000004", "step-000006"], "the newest 2 of steps 2, 4, 6");
    assert_eq!(std::fs::read_link(checkpoints.join("last")).unwrap(), Path::new("step-000006"));
    let written = checkpoints.join("last").join(TRAIN_CONFIG_FILE);
    let reloaded: TrainConfig = load_layered(TrainArgs::default(), Some(&written)).unwrap();
    assert_eq!(reloaded, cfg, "the saved config is the run's, loadable with --config");
}
