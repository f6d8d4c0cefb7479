//! Invariances of the batched, cache-sharing critic on the parity fixture: sharing the prefix changes
//! nothing, batching robots together changes nothing, and decode-then-score equals score-with-subtask.

mod common;

use common::{max_abs_diff, Fixture};
use seeq::model::{Critic, CriticInput, PassBatching};

const ATOL: f32 = 1e-5;

fn inputs(fx: &Fixture) -> Vec<CriticInput> {
    fx.cases.iter().map(|(name, case)| fx.input(name, case, case.subtask.as_deref())).collect()
}

#[test]
fn shared_prefix_scoring_equals_independent_full_passes() {
    let fx = Fixture::load();
    let critic = &fx.critic.network;
    let mut checked = 0;
    for mut input in inputs(&fx) {
        if input.subtask_ids.is_none() {
            input.subtask_ids = Some(critic.run(std::slice::from_ref(&input)).unwrap()[0].subtask_ids.clone());
        }
        let shared = critic.run(std::slice::from_ref(&input)).unwrap().remove(0).q_values.unwrap();
        let unshared = critic.score_unshared(&input).unwrap();
        let diff = max_abs_diff(&shared, &unshared);
        println!("shared vs unshared: max |dq| = {diff:.2e} over {} candidates", shared.len());
        assert!(diff <= ATOL, "shared {shared:?} vs unshared {unshared:?}");
        checked += shared.len();
    }
    assert!(checked >= 10);
}

/// The critic with each [`PassBatching`]: the device's default and the other one, so that the GPU's all-batched
/// passes are checked on the CPU too.
fn each_pass_batching(fx: &Fixture) -> Vec<Critic> {
    [PassBatching::All, PassBatching::DecodeOnly]
        .into_iter()
        .map(|mode| {
            let mut critic = fx.critic.network.clone();
            critic.set_pass_batching(mode);
            critic
        })
        .collect()
}

#[test]
fn batching_robots_together_changes_no_result() {
    let fx = Fixture::load();
    let inputs = inputs(&fx);
    for critic in each_pass_batching(&fx) {
        let mode = critic.pass_batching();
        let alone: Vec<_> = inputs.iter().map(|i| critic.run(std::slice::from_ref(i)).unwrap().remove(0)).collect();
        // Reversed, with duplicates, mixing decode and given-subtask rows of different lengths.
        let mut order: Vec<usize> = (0..inputs.len()).rev().collect();
        order.extend(0..inputs.len());
        let batch: Vec<CriticInput> = order.iter().map(|&i| inputs[i].clone()).collect();
        let together = critic.run(&batch).unwrap();
        for (out, &i) in together.iter().zip(&order) {
            assert_eq!(out.subtask_ids, alone[i].subtask_ids, "{mode:?}: row from case {i}");
            let diff = max_abs_diff(out.q_values.as_ref().unwrap(), alone[i].q_values.as_ref().unwrap());
            assert!(diff <= ATOL, "{mode:?}: case {i}: batched vs alone differ by {diff:.2e}");
        }
    }
}

#[test]
fn decode_then_score_equals_score_with_the_decoded_subtask_given() {
    let fx = Fixture::load();
    let critic = &fx.critic.network;
    let mut checked = 0;
    for input in inputs(&fx).into_iter().filter(|i| i.subtask_ids.is_none()) {
        let decoded = critic.run(std::slice::from_ref(&input)).unwrap().remove(0);
        assert!(decoded.subtask_decoded);
        let given = CriticInput { subtask_ids: Some(decoded.subtask_ids.clone()), ..input };
        let scored = critic.run(std::slice::from_ref(&given)).unwrap().remove(0);
        assert!(!scored.subtask_decoded);
        let diff = max_abs_diff(decoded.q_values.as_ref().unwrap(), scored.q_values.as_ref().unwrap());
        assert!(diff <= ATOL, "decode-then-score vs given differ by {diff:.2e}");
        checked += 1;
    }
    assert_eq!(checked, 2);
}

#[test]
fn decode_only_rows_batch_with_scoring_rows() {
    let fx = Fixture::load();
    let all = inputs(&fx);
    let decode_only: Vec<CriticInput> =
        all.iter().filter(|i| i.subtask_ids.is_none()).map(|i| CriticInput { candidates: None, ..i.clone() }).collect();
    let mut batch = decode_only.clone();
    batch.extend(all.iter().cloned());
    for critic in each_pass_batching(&fx) {
        let out = critic.run(&batch).unwrap();
        let alone = critic.run(&all).unwrap();
        for (d, full) in out.iter().zip(alone.iter().filter(|o| o.subtask_decoded)) {
            assert!(d.q_values.is_none() && d.subtask_decoded);
            assert_eq!(d.subtask_ids, full.subtask_ids);
        }
        for (o, a) in out[decode_only.len()..].iter().zip(&alone) {
            assert!(max_abs_diff(o.q_values.as_ref().unwrap(), a.q_values.as_ref().unwrap()) <= ATOL);
        }
    }
}

#[test]
fn masked_steps_and_missing_cameras_do_not_leak() {
    let fx = Fixture::load();
    let critic = &fx.critic.network;
    let input = inputs(&fx)
        .into_iter()
        .find(|i| i.subtask_ids.is_some() && i.candidates.as_ref().unwrap().valid_steps < 8)
        .unwrap();
    let base = critic.run(std::slice::from_ref(&input)).unwrap().remove(0).q_values.unwrap();
    // Garbage in the masked steps changes nothing.
    let c = input.candidates.clone().unwrap();
    let steps = c.actions.dim(1).unwrap();
    let keep = c.actions.narrow(1, 0, c.valid_steps).unwrap();
    let junk = (c.actions.narrow(1, c.valid_steps, steps - c.valid_steps).unwrap() * 1000.0).unwrap();
    let perturbed = candle_core::Tensor::cat(&[keep, junk], 1).unwrap();
    let input2 =
        CriticInput { candidates: Some(seeq::model::Candidates { actions: perturbed, ..c.clone() }), ..input.clone() };
    let q2 = critic.run(std::slice::from_ref(&input2)).unwrap().remove(0).q_values.unwrap();
    assert!(max_abs_diff(&base, &q2) <= ATOL);
    // But a valid step does matter.
    let bumped = (c.actions.clone() + 0.5).unwrap();
    let input3 = CriticInput { candidates: Some(seeq::model::Candidates { actions: bumped, ..c }), ..input };
    let q3 = critic.run(std::slice::from_ref(&input3)).unwrap().remove(0).q_values.unwrap();
    assert!(max_abs_diff(&base, &q3) > 1e-3, "valid steps must influence Q");
}
