//! Parity with HF transformers' PaliGemma on the same weights (fixture made by
//! `tests/fixtures/make_parity_fixture.py`): image features, prefix hidden states, greedy subtask tokens
//! and Q-values, to <= 1e-4 relative, with each robot alone and with all of them in one batch.

mod common;

use candle_core::{Device, Tensor};
use common::{assert_close, Fixture};
use seeq::preprocess::image::to_pixels;
use seeq::preprocess::ImageData;

const RTOL: f32 = 1e-4;

fn ids(t: &Tensor) -> Vec<u32> {
    t.to_vec1::<i64>().unwrap().into_iter().map(|v| v as u32).collect()
}

#[test]
fn image_features_match_transformers() {
    let fx = Fixture::load();
    for (name, case) in &fx.cases {
        let input = fx.input(name, case, case.subtask.as_deref());
        let present: Vec<Tensor> = input.images.iter().flatten().cloned().collect();
        assert_eq!(present.len(), case.cameras.len());
        let pixels = Tensor::stack(&present, 0).unwrap().to_device(fx.critic.network.device()).unwrap();
        let features = fx.critic.network.image_features(&pixels).unwrap();
        let features = features.reshape(((), fx.critic.config.hidden_size())).unwrap();
        assert_close(&format!("{name} image features"), &features, fx.tensor(&format!("{name}.image_features")), RTOL);
    }
}

#[test]
fn text_ids_follow_the_prompt_format() {
    let fx = Fixture::load();
    let newline = fx.critic.network.special_tokens().newline;
    for (name, case) in &fx.cases {
        let input = fx.input(name, case, case.subtask.as_deref());
        let subtask = match &case.subtask {
            Some(_) => input.subtask_ids.clone().unwrap(),
            None => ids(fx.tensor(&format!("{name}.decoded_ids"))),
        };
        let text: Vec<u32> = input.task_ids.iter().chain(&subtask).copied().chain([newline]).collect();
        assert_eq!(text, ids(fx.tensor(&format!("{name}.text_ids"))), "{name}");
    }
}

#[test]
fn prefix_hidden_states_match_transformers() {
    let fx = Fixture::load();
    for (name, case) in &fx.cases {
        // With the subtask the reference used (given, or the one it decoded), in one prefix pass.
        let subtask_ids = match &case.subtask {
            Some(_) => None,
            None => Some(ids(fx.tensor(&format!("{name}.decoded_ids")))),
        };
        let mut input = fx.input(name, case, case.subtask.as_deref().or(Some("placeholder")));
        if let Some(s) = subtask_ids {
            input.subtask_ids = Some(s);
        }
        let prefix = fx.critic.network.prefill(std::slice::from_ref(&input)).unwrap();
        let hidden = prefix.hidden_states(0).unwrap();
        assert_close(&format!("{name} prefix hidden"), &hidden, fx.tensor(&format!("{name}.prefix_hidden")), RTOL);
    }
}

#[test]
fn decoded_subtasks_and_q_values_match_transformers_alone_and_batched() {
    let fx = Fixture::load();
    let inputs: Vec<_> = fx.cases.iter().map(|(name, case)| fx.input(name, case, case.subtask.as_deref())).collect();
    let batched = fx.critic.network.run(&inputs).unwrap();
    for (i, (name, case)) in fx.cases.iter().enumerate() {
        let alone = fx.critic.network.run(std::slice::from_ref(&inputs[i])).unwrap().remove(0);
        for (how, out) in [("alone", &alone), ("batched", &batched[i])] {
            assert_eq!(out.subtask_decoded, case.subtask.is_none(), "{name} {how}");
            if case.subtask.is_none() {
                assert_eq!(
                    out.subtask_ids,
                    ids(fx.tensor(&format!("{name}.decoded_ids"))),
                    "{name} {how}: greedy tokens"
                );
                let text = fx.critic.preprocessor.prompt().decode(&out.subtask_ids);
                assert_eq!(Some(text), case.decoded_subtask_text, "{name} {how}: decoded text");
            }
            let q = Tensor::new(out.q_values.clone().unwrap().as_slice(), &Device::Cpu).unwrap();
            assert_close(&format!("{name} {how} q"), &q, fx.tensor(&format!("{name}.q_values")), RTOL);
        }
    }
}

#[test]
fn resize_matches_torch_bilinear() {
    let fx = Fixture::load();
    let size = fx.critic.config.vision_config.image_size;
    let mut checked = 0;
    for key in ["resize", "resize_down"] {
        let input = fx.tensor(&format!("{key}.input"));
        let (h, w, _) = input.dims3().unwrap();
        let bytes = input.flatten_all().unwrap().to_vec1::<u8>().unwrap();
        let got =
            to_pixels(ImageData::Raw { height: h as u32, width: w as u32, rgb8: &bytes }, size, u64::MAX).unwrap();
        assert_close(&format!("{key} {h}x{w} -> {size}"), &got, fx.tensor(&format!("{key}.output")), 1e-5);
        checked += 1;
    }
    assert_eq!(checked, 2);
}

#[test]
fn f16_weights_score_close_to_f32() {
    use seeq::load::{LoadedCritic, Precision};
    let fx = Fixture::load();
    let half = LoadedCritic::load(common::fixture_checkpoint().to_str(), &Device::Cpu, Precision::F16).unwrap();
    assert_eq!(half.network.dtype(), candle_core::DType::F16);
    for (name, case) in fx.cases.iter().filter(|(_, c)| c.subtask.is_some()) {
        let input = fx.input(name, case, case.subtask.as_deref());
        let q = half.network.run(std::slice::from_ref(&input)).unwrap().remove(0).q_values.unwrap();
        let q = Tensor::new(q.as_slice(), &Device::Cpu).unwrap();
        assert_close(&format!("{name} f16 q"), &q, fx.tensor(&format!("{name}.q_values")), 2e-2);
    }
    // bf16 has no CPU matmul in candle: refused at load with the way out, not at the first request.
    let err = LoadedCritic::load(common::fixture_checkpoint().to_str(), &Device::Cpu, Precision::Bf16)
        .err()
        .expect("bf16 on CPU is refused")
        .to_string();
    assert!(err.contains("bf16") && err.contains("f16") && err.contains("cuda"), "{err}");
}
