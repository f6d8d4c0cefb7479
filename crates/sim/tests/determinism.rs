//! Same seeds, same bytes.

use seeq_sim::rollout::{rollout, RolloutOptions};
use seeq_sim::steer::{choose_oracle, OracleConfig};
use seeq_sim::{BasePolicy, Camera, TaskConfig, World};

fn record(seed: u64, policy_seed: u64, oracle: bool) -> Vec<u8> {
    let cfg = TaskConfig::default();
    let policy = BasePolicy::new(&cfg);
    let opts =
        RolloutOptions { policy_seed, record_images: true, record_candidates: true, ..RolloutOptions::default() };
    let oc = OracleConfig::default();
    let ep = rollout(seed, &cfg, &policy, &opts, |w, c| if oracle { choose_oracle(w, c, &oc) } else { 0 });
    assert!(!ep.frames.is_empty());
    assert!(ep.frames.iter().all(|f| f.images.is_some() && f.candidates.as_ref().is_some_and(|c| c.len() == 8)));
    ep.to_bytes()
}

#[test]
fn same_seed_same_rollout_bytes() {
    for seed in [0u64, 5, 123] {
        let a = record(seed, 0, false);
        assert_eq!(a, record(seed, 0, false), "seed {seed}");
        assert_ne!(a, record(seed + 1, 0, false));
        assert_ne!(a, record(seed, 1, false), "another policy seed executes differently");
    }
    assert_eq!(record(9, 0, true), record(9, 0, true), "the oracle is deterministic too");
}

#[test]
fn scenes_are_reproducible_and_clones_evolve_identically() {
    let cfg = TaskConfig::default();
    for seed in 0..20 {
        let a = World::new(seed, &cfg);
        let b = World::new(seed, &cfg);
        assert_eq!(a.instruction(), b.instruction());
        assert_eq!(a.blocks(), b.blocks());
        assert_eq!(a.trays(), b.trays());
    }
    let policy = BasePolicy::new(&cfg);
    let mut w = World::new(3, &cfg);
    let mut rng = seeq_sim::rng::stream_rng(3, 1);
    for _ in 0..40 {
        let c = policy.propose(&w, &mut rng);
        w.step(&c.actions[0]);
    }
    let mut twin = w.clone();
    let mut rng2 = rng.clone();
    for _ in 0..60 {
        let a = policy.propose(&w, &mut rng).actions[0];
        let b = policy.propose(&twin, &mut rng2).actions[0];
        assert_eq!(a, b);
        w.step(&a);
        twin.step(&b);
        assert_eq!(w.state(), twin.state());
        assert_eq!(w.events(), twin.events());
    }
    for cam in Camera::ALL {
        assert_eq!(w.render(cam), twin.render(cam));
    }
}
