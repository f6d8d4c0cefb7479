//! What one `score` costs on this machine: the prefix pass, the decode and the batched suffix, for the demo
//! model and the small (165M) PaliGemma-shaped model with random weights, alone and with 8 robots in a batch.
//! Prints medians; run with `cargo bench --bench model [-- demo|small|medium|seeq3b ...]`.

use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use seeq::demo::{write_random_checkpoint, Preset, DEMO_SEED};
use seeq::load::{LoadedCritic, Precision};
use seeq::model::{Candidates, CriticInput};

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn time(reps: usize, mut f: impl FnMut()) -> Duration {
    f(); // warm-up
    median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed()
            })
            .collect(),
    )
}

fn input(loaded: &LoadedCritic, robot: usize, subtask: bool, n: usize) -> CriticInput {
    let cfg = &loaded.config;
    let size = cfg.vision_config.image_size;
    let images = (0..cfg.seeq.camera_names.len())
        .map(|c| {
            Some(Tensor::rand(-1f32, 1f32, (3, size, size), &Device::Cpu).unwrap() * (0.5 + 0.1 * (robot + c) as f64))
        })
        .map(|t| t.map(|t| t.unwrap()))
        .collect();
    let prompt = loaded.preprocessor.prompt();
    let actions = Tensor::rand(-1f32, 1f32, (n, cfg.seeq.action_horizon, cfg.seeq.action_dim), &Device::Cpu).unwrap();
    CriticInput {
        images,
        task_ids: prompt.task_ids("fold the towel and put it in the basket").unwrap(),
        subtask_ids: subtask.then(|| prompt.subtask_ids("grasp the left corner").unwrap()),
        candidates: Some(Candidates { actions, valid_steps: cfg.seeq.action_horizon / 2 }),
    }
}

fn main() {
    seeq::allocator::tune();
    // `cargo bench` passes --bench; `cargo test --all-targets` runs this binary without it: then it is a
    // one-shot smoke run of the demo model, so the benchmark code is exercised without costing CI time.
    let smoke = !std::env::args().any(|a| a == "--bench");
    let presets: Vec<Preset> = match std::env::args().skip(1).filter(|a| !a.starts_with('-')).collect::<Vec<_>>() {
        _ if smoke => vec![Preset::Demo],
        names if names.is_empty() => vec![Preset::Demo, Preset::Small],
        names => names
            .iter()
            .map(|n| <Preset as clap::ValueEnum>::from_str(n, true).expect("demo|small|medium|seeq3b"))
            .collect(),
    };
    println!(
        "{:<8} {:>8} {:>9} {:>14} {:>12} {:>14} {:>18} {:>16}",
        "model", "params", "robots", "score (given)", "(suffix)", "decode+score", "(full LM head)", "per robot given"
    );
    for preset in presets {
        let dir = tempfile::tempdir().unwrap();
        let cfg = write_random_checkpoint(dir.path(), preset, DEMO_SEED).unwrap();
        let loaded = LoadedCritic::load(dir.path().to_str(), &Device::Cpu, Precision::F32).unwrap();
        // The same weights, decoding through the whole LM head instead of its int8 screen.
        let mut full_head = loaded.network.clone();
        full_head.set_greedy_screen(false).unwrap();
        let params = seeq::model::manifest::parameter_count(&cfg) as f64 / 1e6;
        let reps = match (smoke, preset) {
            (true, _) => 1,
            (false, Preset::Demo) => 9,
            (false, _) => 3,
        };
        for robots in if smoke { vec![1usize] } else { vec![1, 8] } {
            let given: Vec<_> = (0..robots).map(|r| input(&loaded, r, true, 8)).collect();
            let decode: Vec<_> = (0..robots).map(|r| input(&loaded, r, false, 8)).collect();
            // The suffix pass of each scoring call, the part that runs the candidates.
            let mut suffixes = Vec::new();
            let t_given = time(reps, || {
                let (_, passes) = loaded.network.run_timed(&given).unwrap();
                suffixes.push(passes.suffix.expect("every row has candidates").duration());
            });
            let t_decode = time(reps, || drop(loaded.network.run(&decode).unwrap()));
            let t_full_head = time(reps, || drop(full_head.run(&decode).unwrap()));
            println!(
                "{:<8} {:>7.1}M {:>9} {:>12.1}ms {:>10.1}ms {:>12.1}ms {:>16.1}ms {:>14.1}ms",
                format!("{preset:?}"),
                params,
                robots,
                t_given.as_secs_f64() * 1e3,
                median(suffixes).as_secs_f64() * 1e3,
                t_decode.as_secs_f64() * 1e3,
                t_full_head.as_secs_f64() * 1e3,
                t_given.as_secs_f64() * 1e3 / robots as f64
            );
        }
    }
    println!("(N = 8 candidates of 60x14 actions, 30 valid steps, 3 cameras at 224x224; medians)");
}
