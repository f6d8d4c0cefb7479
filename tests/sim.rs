//! `seeq sim` end to end, scaled down: record a few episodes, train a few steps on them from the sim preset,
//! serve the result, and evaluate base against steering through it over gRPC. The full recipe (README) is a
//! benchmark, not a test; these check the plumbing and the contracts (the dataset `seeq train` reads, the
//! `--json` shape, the plots, the built-in sim critic).

mod common;

use std::path::Path;
use std::process::{Command, Output};

use seeq::train::dataset::{DatasetSpec, FrameImage, LeRobotDataset};
use seeq_sim::{rollout, BasePolicy, RolloutOptions, TaskConfig};
use serde_json::Value;

use common::server::TestServer;

fn seeq(args: &[&str]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_seeq")).args(args).env("RUST_LOG", "warn").output().unwrap();
    assert!(out.status.success(), "seeq {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    out
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn recorded_rollouts_are_a_dataset_train_reads_with_the_sims_annotations() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    seeq(&["sim", "record", "--episodes", "3", "--seed", "6", "--num-candidates", "4", "--out", path(&ds)]);
    let dataset = LeRobotDataset::open(&DatasetSpec::new(&ds)).unwrap();
    assert_eq!(dataset.episodes.len(), 3);
    assert_eq!(dataset.fps, 10.0);

    // Scenes 6-8 with N = 4: one success and two time-outs, so both kinds of episode are checked.
    let outcomes: Vec<bool> = dataset.episodes.iter().map(|e| e.success).collect();
    assert!(outcomes.contains(&true) && outcomes.contains(&false), "{outcomes:?}");
    // The same episodes, rolled out here: what the dataset holds is what the sim did.
    let cfg = TaskConfig::default();
    let opts = RolloutOptions { n_candidates: 4, record_candidates: true, ..RolloutOptions::default() };
    for (e, recorded) in dataset.episodes.iter().enumerate() {
        let sim = rollout(6 + e as u64, &cfg, &BasePolicy::new(&cfg), &opts, |_, _| 0);
        assert_eq!(recorded.len(), sim.frames.len(), "episode {e}");
        assert_eq!(recorded.success, sim.success, "episode {e}: the per-episode success flag");
        assert_eq!(recorded.task, sim.instruction);
        for (t, frame) in sim.frames.iter().enumerate() {
            assert_eq!(recorded.states[t], frame.state.to_vec(), "episode {e} frame {t}");
            assert_eq!(recorded.actions[t], frame.action.to_vec(), "episode {e} frame {t}");
            let text = recorded.subtask_text(&dataset.subtasks, t).unwrap();
            assert_eq!(text, sim.subtasks[frame.subtask.unwrap()], "episode {e} frame {t}");
        }
        // The cache holds the offered candidates as chunk-wise deltas from the frame's state.
        let cached = dataset.candidates(e).unwrap().unwrap();
        assert_eq!((cached.num_frames, cached.num_candidates, cached.horizon), (sim.frames.len(), 4, cfg.horizon));
        let first = &sim.frames[0];
        let offered = &first.candidates.as_ref().unwrap()[2];
        let want = seeq::sim::chunk_deltas(offered, &first.state).unwrap();
        assert_eq!(&cached.frame(0)[2 * cfg.horizon * 14..3 * cfg.horizon * 14], want.as_slice());
        // Cameras: 32x32 PNGs of the sim's renders.
        let images = dataset.frame_images(e, 5).unwrap();
        assert_eq!(images.len(), 3);
        let FrameImage::Encoded(png) = &images[0].1 else { panic!("image cameras are stored encoded") };
        let decoded = image::load_from_memory(png).unwrap().to_rgb8();
        let world_at = |t: usize| {
            let mut w = seeq_sim::World::new(6 + e as u64, &cfg);
            sim.frames[..t].iter().for_each(|f| w.step(&f.action));
            w
        };
        assert_eq!(decoded.as_raw(), &world_at(5).render(seeq_sim::Camera::Base).data, "episode {e}");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn record_train_serve_and_evaluate_base_against_steering() {
    let dir = tempfile::tempdir().unwrap();
    let (ds, init, run) = (dir.path().join("ds"), dir.path().join("init"), dir.path().join("run"));
    seeq(&["sim", "record", "--episodes", "2", "--seed", "7", "--out", path(&ds)]);
    seeq(&["demo-checkpoint", "--preset", "sim", "--out", path(&init)]);
    let train = [
        "train",
        "--dataset",
        path(&ds),
        "--init",
        path(&init),
        "--out",
        path(&run),
        "--steps",
        "2",
        "--batch-size",
        "4",
    ];
    seeq(&train);
    let checkpoint = run.join("checkpoints/last");
    let server = TestServer::start(&checkpoint, &[], &[]).await;
    let addr = format!("127.0.0.1:{}", server.grpc_port);
    let plots = dir.path().join("plots");
    let mc = format!("mc={addr}");
    let args: Vec<String> = ["sim", "eval", "--episodes", "2", "--seed", "3", "--robots", "1", "--critic", &addr]
        .into_iter()
        .chain(["--critic", &mc, "--json", "--plots", path(&plots)])
        .map(String::from)
        .collect();
    let out =
        tokio::task::spawn_blocking(move || seeq(&args.iter().map(String::as_str).collect::<Vec<_>>())).await.unwrap();
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    let arms = report["arms"].as_object().unwrap();
    assert_eq!(arms.keys().collect::<Vec<_>>(), ["base", "mc", "steered"], "{report}");
    for (name, arm) in arms {
        assert_eq!(arm["episodes"], 2, "{name}");
        let successes = arm["successes"].as_u64().unwrap();
        let rate = arm["success_rate"].as_f64().unwrap();
        assert!(successes <= 2 && (rate - successes as f64 / 2.0).abs() < 1e-12, "{name}: {arm}");
        let ci: Vec<f64> = serde_json::from_value(arm["ci95"].clone()).unwrap();
        assert!(ci[0] <= rate && rate <= ci[1] && 0.0 <= ci[0] && ci[1] <= 1.0, "{name}: {arm}");
    }
    // The two steered arms send the same calls, one at a time, to the same critic: the same outcome.
    assert_eq!(arms["steered"], arms["mc"]);
    for png in ["success.png", "value-curve.png"] {
        let bytes = std::fs::read(plots.join(png)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{png}");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_critic_for_other_chunks_is_refused_with_what_to_serve() {
    let demo = seeq::demo::builtin_demo_dir().unwrap();
    let server = TestServer::start(&demo, &[], &[]).await;
    let addr = format!("127.0.0.1:{}", server.grpc_port);
    let out = tokio::task::spawn_blocking(move || {
        Command::new(env!("CARGO_BIN_EXE_seeq"))
            .args(["sim", "eval", "--episodes", "1", "--critic", &addr])
            .env("RUST_LOG", "warn")
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("60x14") && err.contains("seeq serve --builtin sim"), "{err}");
}

#[test]
fn eval_flags_are_checked() {
    for (args, message) in [
        (&["--critic", "base=127.0.0.1:1"][..], "the unsteered arm's"),
        (&["--critic", "a=127.0.0.1:1", "--critic", "a=127.0.0.1:2"][..], "two arms are named"),
        (&["--episodes", "0"][..], "--episodes must be at least 1"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_seeq")).args(["sim", "eval"]).args(args).output().unwrap();
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(message), "{args:?}: {err}");
    }
}
