//! What one `score` costs on this machine: the prefix pass, the decode and the batched suffix, for the demo
//! model and the small (165M) PaliGemma-shaped model with random weights, alone and with 8 robots in a batch.
//! Prints medians; run with `cargo bench --bench model [-- demo|small|medium|seeq3b ...]`.
//!
//! `-- PRESET --decode-batch` prints only the batched decode's gain instead: the decode pass of 8 robots stepping
//! together against one robot's, from prefixes computed once. `--checkpoint DIR` reads the preset's weights from
//! DIR (for seeq3b, the 12 GB that `benches/peer/bench.py --work` keeps) instead of writing random ones.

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

/// The preset's critic: from `checkpoint` when given, else random weights written into a temporary directory
/// (returned, to live as long as the critic). With its parameter count, in millions.
fn load(preset: Preset, checkpoint: Option<&str>) -> (Option<tempfile::TempDir>, LoadedCritic, f64) {
    let dir = checkpoint.is_none().then(|| tempfile::tempdir().unwrap());
    if let Some(dir) = &dir {
        write_random_checkpoint(dir.path(), preset, DEMO_SEED).unwrap();
    }
    let path = checkpoint.map(str::to_string).unwrap_or_else(|| dir.as_ref().unwrap().path().display().to_string());
    let loaded = LoadedCritic::load(Some(&path), &Device::Cpu, Precision::F32).unwrap();
    let params = seeq::model::manifest::parameter_count(&loaded.config) as f64 / 1e6;
    (dir, loaded, params)
}

/// The decode pass alone, for one robot and for 8 stepping together, each from prefixes computed once.
fn time_decode_batch(loaded: &LoadedCritic, reps: usize) -> (Duration, Duration) {
    let prefix = |robots: usize| {
        let inputs: Vec<_> = (0..robots).map(|r| input(loaded, r, false, 8)).collect();
        loaded.network.prefill(&inputs).unwrap()
    };
    let (one, eight) = (prefix(1), prefix(8));
    let decode = |prefix: &seeq::model::Prefix| loaded.network.decode(&mut prefix.clone()).unwrap();
    (time(reps, || decode(&one)), time(reps, || decode(&eight)))
}

fn main() {
    seeq::allocator::tune();
    // `cargo bench` passes --bench; `cargo test --all-targets` runs this binary without it: then it is a
    // one-shot smoke run of the demo model, so the benchmark code is exercised without costing CI time.
    let smoke = !std::env::args().any(|a| a == "--bench");
    let args: Vec<String> = std::env::args().skip(1).collect();
    let checkpoint = args.iter().position(|a| a == "--checkpoint").map(|i| args[i + 1].clone());
    let decode_batch = args.iter().any(|a| a == "--decode-batch");
    let names: Vec<&String> = (0..args.len())
        .filter(|&i| !args[i].starts_with('-') && (i == 0 || args[i - 1] != "--checkpoint"))
        .map(|i| &args[i])
        .collect();
    let presets: Vec<Preset> = match names {
        _ if smoke => vec![Preset::Demo],
        names if names.is_empty() => vec![Preset::Demo, Preset::Small],
        names => names
            .iter()
            .map(|n| <Preset as clap::ValueEnum>::from_str(n, true).expect("demo|small|medium|seeq3b"))
            .collect(),
    };
    if decode_batch || smoke {
        println!("{:<8} {:>8} {:>22} {:>22} {:>10}", "model", "params", "decode 1 robot", "decode 8 robots", "gain");
    }
    for &preset in &presets {
        if decode_batch || smoke {
            let (_dir, loaded, params) = load(preset, checkpoint.as_deref());
            let (one, eight) = time_decode_batch(&loaded, if smoke { 1 } else { 3 });
            println!(
                "{:<8} {:>7.1}M {:>20.1}ms {:>20.1}ms {:>9.2}x",
                format!("{preset:?}"),
                params,
                one.as_secs_f64() * 1e3,
                eight.as_secs_f64() * 1e3,
                8.0 * one.as_secs_f64() / eight.as_secs_f64()
            );
        }
    }
    if decode_batch {
        println!(
            "(the decode pass of 16 greedy tokens per robot, from prefixes computed once; gain: 8 robots one after"
        );
        println!(" another against the 8 stepping together; medians)");
        return;
    }
    println!(
        "{:<8} {:>8} {:>9} {:>14} {:>12} {:>14} {:>18} {:>16}",
        "model", "params", "robots", "score (given)", "(suffix)", "decode+score", "(full LM head)", "per robot given"
    );
    for preset in presets {
        let (_dir, loaded, params) = load(preset, checkpoint.as_deref());
        // The same weights, decoding through the whole LM head instead of its int8 screen.
        let mut full_head = loaded.network.clone();
        full_head.set_greedy_screen(false).unwrap();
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
