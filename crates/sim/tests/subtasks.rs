//! The instruction, its subtask list, and when the active subtask advances.

mod common;

use common::*;
use rand::SeedableRng;
use seeq_sim::geom::*;
use seeq_sim::world::{Event, Rest, RIGHT};
use seeq_sim::{BasePolicy, Color, Goal, TaskConfig, World};

#[test]
fn the_subtask_list_spells_out_the_instruction() {
    let cfg = TaskConfig::default();
    let mut step_counts = [0usize; 4];
    for seed in 0..300 {
        let w = World::new(seed, &cfg);
        let (nb, nt, ns) = (w.blocks().len(), w.trays().len(), w.steps().len());
        assert!((2..=4).contains(&nb) && (2..=3).contains(&nt) && (2..=3).contains(&ns) && ns <= nb, "seed {seed}");
        step_counts[ns] += 1;
        // Distinct colours per kind, distinct blocks per step.
        let mut bc: Vec<Color> = w.blocks().iter().map(|b| b.color).collect();
        bc.dedup();
        assert_eq!(bc.len(), nb);
        let mut used: Vec<usize> = w.steps().iter().map(|s| s.block).collect();
        used.sort();
        used.dedup();
        assert_eq!(used.len(), ns);
        // Parse the instruction text on its own and rebuild the expected subtasks from it.
        let parts: Vec<&str> = w.instruction().split(", then ").collect();
        assert_eq!(parts.len(), ns, "{}", w.instruction());
        let mut expected = Vec::new();
        for (i, part) in parts.iter().enumerate() {
            let rest = if i == 0 { part.strip_prefix("put ").expect("starts with put") } else { part };
            let words: Vec<&str> = rest.split(' ').collect();
            assert_eq!(words.len(), 7, "{rest}");
            assert_eq!([words[0], words[2], words[3], words[4], words[6]], ["the", "block", "in", "the", "tray"]);
            let (block, tray) = (words[1], words[5]);
            // The words name the world's objects of this step.
            let s = w.steps()[i];
            assert_eq!(block, w.blocks()[s.block].color.name());
            assert_eq!(tray, w.trays()[s.tray].color.name());
            expected.push(format!("pick up the {block} block"));
            expected.push(format!("place the {block} block in the {tray} tray"));
        }
        assert_eq!(w.subtasks(), expected.as_slice());
        assert_eq!(w.active_subtask(), Some(0));
    }
    assert!(step_counts[2] > 50 && step_counts[3] > 50, "both lengths occur: {step_counts:?}");
}

/// The condition of subtask `i`, recomputed from the public state.
fn condition(w: &World, i: usize) -> bool {
    let s = w.steps()[i / 2];
    let b = w.blocks()[s.block];
    if i.is_multiple_of(2) {
        w.arms().iter().any(|a| a.held.is_some_and(|h| h.block == s.block && b.pos[2] - h.grasp_z >= PICK_LIFT))
    } else {
        b.rest == Rest::Tray(s.tray)
    }
}

#[test]
fn the_active_subtask_advances_exactly_when_its_condition_is_met() {
    let cfg = TaskConfig::default();
    let policy = BasePolicy::new(&cfg);
    let mut advances = 0;
    let mut successes = 0;
    for seed in 0..40 {
        let mut w = World::new(seed, &cfg);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut chunk = Vec::new();
        while !w.done() {
            if chunk.is_empty() {
                chunk = policy.propose(&w, &mut rng).actions[..cfg.replan_every()].to_vec();
            }
            let before = w.active_subtask().expect("not done");
            let active_goal = w.active_goal().unwrap();
            assert_eq!(active_goal.block(), w.steps()[before / 2].block);
            assert_eq!(matches!(active_goal, Goal::Pick { .. }), before.is_multiple_of(2));
            assert!(!condition(&w, before), "seed {seed}: condition held but subtask {before} still active");
            w.step(&chunk.remove(0));
            let after = w.completed_subtasks();
            let done_events: Vec<usize> = w
                .events()
                .iter()
                .filter_map(|e| if let Event::SubtaskDone { index } = e { Some(*index) } else { None })
                .collect();
            if condition(&w, before) {
                assert_eq!(after, before + 1, "seed {seed}: condition met, must advance by one");
                assert_eq!(done_events, vec![before]);
                advances += 1;
            } else {
                assert_eq!(after, before, "seed {seed}: advanced without its condition");
                assert!(done_events.is_empty());
            }
        }
        assert_eq!(w.success(), w.completed_subtasks() == w.subtasks().len());
        assert_eq!(w.success(), w.active_subtask().is_none());
        successes += w.success() as usize;
    }
    assert!(advances > 100 && successes > 0, "the check saw real progress: {advances} advances, {successes} successes");
}

#[test]
fn steps_count_only_in_order() {
    // Put the second step's block (green) in its tray first: nothing advances.
    let mut w = world(two_step_layout());
    let g = w.blocks()[1].pos;
    // Kinematics do not limit which arm reaches where; the right arm fetches the left block.
    drive(&mut w, RIGHT, [g[0], g[1], 0.1], 0.0, 100);
    drive(&mut w, RIGHT, g, 0.0, 100);
    drive(&mut w, RIGHT, g, 1.0, 20);
    assert_eq!(w.blocks()[1].rest, Rest::Held(RIGHT));
    drive(&mut w, RIGHT, [g[0], g[1], CARRY_Z], 1.0, 100);
    assert_eq!(w.active_subtask(), Some(0), "lifting the wrong block is not the pick of the red one");
    let c = w.trays()[1].center;
    drive(&mut w, RIGHT, [c[0], c[1], CARRY_Z], 1.0, 100);
    let ev = drive(&mut w, RIGHT, [c[0], c[1], CARRY_Z], 0.0, 20);
    assert!(ev.contains(&Event::Release { arm: RIGHT, block: 1, landed: Rest::Tray(1) }));
    assert_eq!(w.active_subtask(), Some(0));
    assert!(!w.blocks()[1].locked);
}
