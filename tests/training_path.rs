//! The differentiable path (weights as `Var`s, as the trainer builds the critic) computes the same Q-values
//! and next-token loss as the fused inference kernels, and gradients reach every part of the model.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Var};
use candle_nn::VarBuilder;
use common::{max_abs_diff, Fixture};
use seeq::model::{Critic, TensorPrefixes, Weights};

fn trainable_critic(fx: &Fixture) -> (Critic, Vec<(String, Var)>) {
    let mut map = HashMap::new();
    let mut vars = Vec::new();
    for file in &fx.critic.files.weights {
        for (name, t) in candle_core::safetensors::load(file, &Device::Cpu).unwrap() {
            let var = Var::from_tensor(&t).unwrap();
            map.insert(name.clone(), var.as_tensor().clone());
            vars.push((name, var));
        }
    }
    let prefixes = TensorPrefixes::detect(|n| map.contains_key(n)).unwrap();
    let critic = Critic::load(
        VarBuilder::from_tensors(map, DType::F32, &Device::Cpu),
        &prefixes,
        &fx.critic.config,
        fx.critic.network.special_tokens(),
        Weights::Live,
    )
    .unwrap();
    (critic, vars)
}

#[test]
fn tracked_weights_give_the_inference_results_and_gradients_everywhere() {
    let fx = Fixture::load();
    let (trainable, vars) = trainable_critic(&fx);
    let inputs: Vec<_> = fx.cases.iter().map(|(n, c)| fx.input(n, c, c.subtask.as_deref())).collect();
    let fused = fx.critic.network.run(&inputs).unwrap();
    let tracked = trainable.run(&inputs).unwrap();
    for (a, b) in fused.iter().zip(&tracked) {
        assert_eq!(a.subtask_ids, b.subtask_ids);
        assert!(max_abs_diff(a.q_values.as_ref().unwrap(), b.q_values.as_ref().unwrap()) <= 1e-5);
    }

    // Loss on given-subtask rows: Q regression + NTP, both through the prefix cache.
    let given: Vec<_> = inputs.iter().filter(|i| i.subtask_ids.is_some()).cloned().collect();
    let prefix = trainable.prefill(&given).unwrap();
    let candidates: Vec<_> = given.iter().map(|i| i.candidates.as_ref()).collect();
    let q = trainable.score_tensor(&prefix, &candidates).unwrap();
    let nll = trainable.subtask_nll(&prefix).unwrap();
    let fused_nll = fx.critic.network.subtask_nll(&fx.critic.network.prefill(&given).unwrap()).unwrap();
    let (a, b) = (nll.to_scalar::<f32>().unwrap(), fused_nll.to_scalar::<f32>().unwrap());
    assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{a} vs {b}");
    assert!(a > 0.0 && a.is_finite());
    let loss = (q.sqr().unwrap().mean_all().unwrap() + nll).unwrap();
    let grads = loss.backward().unwrap();
    let mut missing = Vec::new();
    for (name, var) in &vars {
        // A key bias adds the same q.b to every score of a query row: softmax is blind to it, its gradient
        // is exactly zero.
        if name.contains("k_proj.bias") {
            continue;
        }
        match grads.get(var.as_tensor()) {
            Some(g) if g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0 => {}
            _ => missing.push(name.clone()),
        }
    }
    assert!(missing.is_empty(), "no gradient reached {missing:?}");
}

#[test]
fn the_subtask_blind_ablation_scores_as_if_the_subtask_were_absent() {
    let fx = Fixture::load();
    let mut cfg = fx.critic.config.clone();
    cfg.seeq.subtask_conditioning = false;
    let vb = fx.critic.files.var_builder(DType::F32, &Device::Cpu).unwrap();
    let prefixes = TensorPrefixes::detect(|n| vb.contains_tensor(n)).unwrap();
    let blind = Critic::load(vb, &prefixes, &cfg, fx.critic.network.special_tokens(), Weights::Fixed).unwrap();
    let (name, case) = fx.cases.iter().find(|(_, c)| c.subtask.is_some()).unwrap();
    let a = fx.input(name, case, Some("reach the cup"));
    let b = fx.input(name, case, Some("something else entirely"));
    let qa = blind.run(std::slice::from_ref(&a)).unwrap().remove(0).q_values.unwrap();
    let qb = blind.run(std::slice::from_ref(&b)).unwrap().remove(0).q_values.unwrap();
    assert!(max_abs_diff(&qa, &qb) <= 1e-6, "a blind critic must not depend on the subtask");
    // The conditioned critic on the same weights does read the subtask.
    let conditioned_a = fx.critic.network.run(std::slice::from_ref(&a)).unwrap().remove(0).q_values.unwrap();
    assert!(max_abs_diff(&qa, &conditioned_a) > 1e-4, "the ablation must differ from the conditioned critic");
}
