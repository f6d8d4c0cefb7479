//! Base policy vs critic-like heuristics vs the oracle, on seeded episodes.
//!
//! cargo run --release --example steering_table -- [--seeds 200] [--first 0] [--n 8]

use std::time::Instant;

use seeq_sim::rng::{normal, stream_rng};
use seeq_sim::rollout::{rollout, RolloutOptions};
use seeq_sim::steer::{argmax, choose_avoid_bad, choose_endpoint, choose_oracle, endpoint_scores, OracleConfig};
use seeq_sim::world::{Event, GraspQuality, Rest};
use seeq_sim::{BasePolicy, Chunk, TaskConfig, World};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str, default: u64| {
        args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).map_or(default, |v| v.parse().unwrap())
    };
    let seeds = arg("--seeds", 200);
    let first = arg("--first", 0);
    let n = arg("--n", 8) as usize;
    let cfg = TaskConfig::default();
    let policy = BasePolicy::new(&cfg);
    let opts = RolloutOptions { n_candidates: n, ..RolloutOptions::default() };
    let oc = OracleConfig::default();
    // A chooser is made fresh per episode (from its seed) so that stateful ones stay reproducible.
    type Chooser = Box<dyn Fn(u64) -> Box<dyn FnMut(&World, &[Chunk]) -> usize>>;
    let first_candidate: Chooser = Box::new(|_| Box::new(|_: &World, _: &[Chunk]| 0));
    let noiseless = BasePolicy::noiseless(&cfg);
    let mut choosers: Vec<(String, &BasePolicy, Chooser)> =
        vec![("noiseless script".into(), &noiseless, first_candidate)];
    let mut rows: Vec<(String, Chooser)> = vec![
        ("base (first candidate)".into(), Box::new(|_| Box::new(|_: &World, _: &[Chunk]| 0))),
        ("avoid obviously bad".into(), Box::new(|_| Box::new(choose_avoid_bad))),
    ];
    // A trivial cue: the candidate whose working arm moves most (no notion of where it goes).
    rows.push((
        "most motion only".into(),
        Box::new(|_| {
            Box::new(|w: &World, c: &[Chunk]| {
                let moved = |ch: &Chunk| -> f32 {
                    let mut prev = w.state();
                    let mut len = 0.0;
                    for a in &ch.actions {
                        len += (0..14).filter(|k| k % 7 < 3).map(|k| (a[k] - prev[k]).abs()).sum::<f32>();
                        prev = *a;
                    }
                    len
                };
                argmax(&c.iter().map(moved).collect::<Vec<_>>())
            })
        }),
    ));
    // The endpoint ranking as judged by an imperfect critic: Gaussian error on each candidate's distance.
    for sigma_cm in [2.0f32, 1.0] {
        rows.push((
            format!("endpoint, {sigma_cm} cm error"),
            Box::new(move |seed| {
                let mut rng = stream_rng(seed, 99);
                Box::new(move |w: &World, c: &[Chunk]| {
                    let s: Vec<f32> =
                        endpoint_scores(w, c).iter().map(|d| d + normal(&mut rng) * sigma_cm / 100.0).collect();
                    argmax(&s)
                })
            }),
        ));
    }
    rows.push(("endpoint distance".into(), Box::new(|_| Box::new(choose_endpoint))));
    rows.push((
        "oracle (simulated)".into(),
        Box::new(move |_| Box::new(move |w: &World, c: &[Chunk]| choose_oracle(w, c, &oc))),
    ));
    choosers.extend(rows.into_iter().map(|(n, c)| (n, &policy, c)));
    println!(
        "{seeds} seeds from {first}, N = {n}, H = {}, time budget {} s per instruction step",
        cfg.horizon, cfg.time_per_step_s
    );
    println!(
        "{:<24} {:>9} {:>7} {:>15} {:>9} {:>9} {:>10}",
        "chooser", "success", "rate", "95% CI", "2-step", "3-step", "ms/episode"
    );
    let mut base_rate = None;
    for (name, pol, choose) in &choosers {
        let start = Instant::now();
        let (mut ok, mut by_len, mut len_n) = (0, [0usize; 2], [0usize; 2]);
        // firm, sloppy, miss, wrong-tray landings, table landings; success time
        let mut counts = [0usize; 5];
        let mut ok_time = 0.0f64;
        for seed in first..first + seeds {
            let mut chooser = choose(seed);
            let ep = rollout(seed, &cfg, pol, &opts, |w, c| chooser(w, c));
            let world = World::new(seed, &cfg);
            let tray_of = |b: usize| world.steps().iter().find(|s| s.block == b).map(|s| s.tray);
            for e in ep.frames.iter().flat_map(|f| &f.events) {
                match *e {
                    Event::Grasp { quality: GraspQuality::Firm, .. } => counts[0] += 1,
                    Event::Grasp { quality: GraspQuality::Sloppy, .. } => counts[1] += 1,
                    Event::Miss { .. } => counts[2] += 1,
                    Event::Release { block, landed, .. } | Event::Slip { block, landed, .. } => match landed {
                        Rest::Tray(k) if tray_of(block) != Some(k) => counts[3] += 1,
                        Rest::Table => counts[4] += 1,
                        _ => {}
                    },
                    _ => {}
                }
            }
            if ep.success {
                ok_time += ep.duration_s as f64;
            }
            let l = (ep.subtasks.len() / 2 - 2).min(1);
            len_n[l] += 1;
            if ep.success {
                ok += 1;
                by_len[l] += 1;
            }
        }
        let ms = start.elapsed().as_secs_f64() * 1e3 / seeds as f64;
        let [lo, hi] = seeq_sim::stats::wilson_interval(ok, seeds as usize);
        let rate = ok as f64 / seeds as f64;
        let gain = base_rate.map_or(String::new(), |b: f64| format!("  x{:.2}", rate / b));
        if name != "noiseless script" {
            base_rate.get_or_insert(rate);
        }
        println!(
            "{:<24} {:>4}/{:<4} {:>6.1}% {:>6.1}-{:<5.1}% {:>4}/{:<4} {:>4}/{:<4} {:>10.1}{}",
            name,
            ok,
            seeds,
            100.0 * rate,
            100.0 * lo,
            100.0 * hi,
            by_len[0],
            len_n[0],
            by_len[1],
            len_n[1],
            ms,
            gain
        );
        let per = |c: usize| c as f64 / seeds as f64;
        println!(
            "    per episode: firm {:.2} sloppy {:.2} miss {:.2} wrong-tray {:.2} dropped-on-table {:.2}; mean success time {:.1} s",
            per(counts[0]), per(counts[1]), per(counts[2]), per(counts[3]), per(counts[4]), ok_time / ok.max(1) as f64
        );
    }
    let start = Instant::now();
    let rec = RolloutOptions { record_images: true, record_candidates: true, ..opts };
    let eps = 5;
    let frames: usize = (first..first + eps).map(|s| rollout(s, &cfg, &policy, &rec, |_, _| 0).frames.len()).sum();
    println!(
        "recording (3 cameras {0}x{0} + {n} cached candidates per frame): {1:.1} ms/episode, {2} frames/episode",
        cfg.image_size,
        start.elapsed().as_secs_f64() * 1e3 / eps as f64,
        frames / eps as usize
    );
}
