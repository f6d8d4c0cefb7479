//! The base policy: chunk shape, reachability, diverse candidates with real failure modes, and its success
//! rate (the statistical band of the task's design), with the oracle well above it.

use seeq_sim::geom::dist;
use seeq_sim::policy::Role;
use seeq_sim::rng::stream_rng;
use seeq_sim::rollout::{rollout, RolloutOptions};
use seeq_sim::steer::{choose_avoid_bad, choose_oracle, OracleConfig};
use seeq_sim::{BasePolicy, TaskConfig, World};

#[test]
fn chunks_are_h_reachable_absolute_targets_and_candidates_differ() {
    let cfg = TaskConfig::default();
    let policy = BasePolicy::new(&cfg);
    let mut rng = stream_rng(11, 1);
    let (mut wrong, mut hesitant, mut total) = (0, 0, 0);
    for seed in 0..30 {
        let mut w = World::new(seed, &cfg);
        for _ in 0..12 {
            let cands = policy.propose_n(&w, 8, &mut rng);
            assert!(cands.iter().all(|c| c.actions.len() == cfg.horizon));
            for c in &cands {
                // Each step is reachable from the previous one within the linear speed limit.
                let mut prev = w.state();
                for a in &c.actions {
                    for arm in 0..2 {
                        let p = |s: &[f32; 14]| [s[arm * 7], s[arm * 7 + 1], s[arm * 7 + 2]];
                        assert!(dist(p(a), p(&prev)) <= cfg.max_linear_speed * cfg.dt() + 1e-5);
                        assert!((0.0..=1.0).contains(&a[arm * 7 + 6]));
                    }
                    prev = *a;
                }
                let m = c.meta.arms.iter().find(|m| m.role == Role::Work);
                if let Some(m) = m {
                    total += 1;
                    wrong += m.wrong_target as usize;
                    hesitant += (m.speed < 1.0) as usize;
                }
            }
            assert!(cands.windows(2).any(|p| p[0].actions != p[1].actions), "N draws at one state differ");
            for a in &cands[0].actions[..cfg.replan_every()] {
                w.step(a);
            }
        }
    }
    let frac = |k: usize| k as f32 / total as f32;
    let n = cfg.noise;
    assert!(frac(wrong) >= n.wrong_target_prob * 0.7, "wrong-target chunks occur: {}", frac(wrong));
    assert!((frac(hesitant) - n.hesitate_prob).abs() < 0.05, "hesitation rate {}", frac(hesitant));
}

#[test]
fn base_success_lies_in_the_design_band_and_steering_raises_it() {
    let cfg = TaskConfig::default();
    let policy = BasePolicy::new(&cfg);
    let opts = RolloutOptions::default();
    let seeds = 0..200u64;
    let base = seeds.clone().filter(|&s| rollout(s, &cfg, &policy, &opts, |_, _| 0).success).count();
    let rate = base as f64 / 200.0;
    assert!((0.25..=0.45).contains(&rate), "base success {base}/200");
    // On a subset (for time): the oracle at least doubles it, avoiding gross errors alone helps.
    let sub = 0..80u64;
    let count = |choose: &dyn Fn(&World, &[seeq_sim::Chunk]) -> usize| {
        sub.clone().filter(|&s| rollout(s, &cfg, &policy, &opts, |w, c| choose(w, c)).success).count()
    };
    let base_sub = count(&|_, _| 0);
    let oc = OracleConfig::default();
    let oracle = count(&|w, c| choose_oracle(w, c, &oc));
    let avoid = count(&choose_avoid_bad);
    assert!(oracle >= 2 * base_sub, "oracle {oracle} vs base {base_sub} of 80");
    assert!(avoid > base_sub + 10, "avoid-bad {avoid} vs base {base_sub} of 80");
}
