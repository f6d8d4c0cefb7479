//! Shared helpers for the integration tests: the committed parity fixture (made by
//! `tests/fixtures/make_parity_fixture.py` with HF transformers) and numeric comparisons.

#![allow(dead_code)] // each test binary uses a different subset

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};
use seeq::load::{LoadedCritic, Precision};
use seeq::model::CriticInput;
use seeq::preprocess::{ImageData, RawCandidates, RawObservation};
use serde::Deserialize;

pub fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/parity")
}

pub fn fixture_checkpoint() -> PathBuf {
    fixture_dir().join("checkpoint")
}

#[derive(Debug, Clone, Deserialize)]
pub struct Case {
    pub task: String,
    pub subtask: Option<String>,
    pub embodiment: String,
    pub cameras: Vec<String>,
    pub valid_steps: usize,
    pub normalized: bool,
    pub decoded_subtask_text: Option<String>,
}

pub struct Fixture {
    pub critic: LoadedCritic,
    pub cases: Vec<(String, Case)>,
    pub expected: HashMap<String, Tensor>,
}

/// Where the fixture critic runs: `SEEQ_TEST_DEVICE` (cpu, cuda, cuda:N; tools/gpu-check.sh sets cuda), else
/// the CPU.
pub fn test_device() -> Device {
    let spec = std::env::var("SEEQ_TEST_DEVICE").unwrap_or_else(|_| "cpu".into());
    let spec: seeq::load::DeviceSpec = spec.parse().unwrap_or_else(|e| panic!("SEEQ_TEST_DEVICE={spec:?}: {e}"));
    spec.open().expect("SEEQ_TEST_DEVICE opens")
}

impl Fixture {
    pub fn load() -> Self {
        let critic = LoadedCritic::load(fixture_checkpoint().to_str(), &test_device(), Precision::F32)
            .expect("fixture checkpoint loads");
        let text = std::fs::read_to_string(fixture_dir().join("cases.json")).unwrap();
        let cases: std::collections::BTreeMap<String, Case> = serde_json::from_str(&text).unwrap();
        let expected =
            candle_core::safetensors::load(fixture_dir().join("expected.safetensors"), &Device::Cpu).unwrap();
        Self { critic, cases: cases.into_iter().collect(), expected }
    }

    pub fn tensor(&self, key: &str) -> &Tensor {
        self.expected.get(key).unwrap_or_else(|| panic!("fixture has no tensor {key}"))
    }

    pub fn has(&self, key: &str) -> bool {
        self.expected.contains_key(key)
    }

    pub fn image_bytes(&self, name: &str, camera: &str) -> Vec<u8> {
        self.tensor(&format!("{name}.image.{camera}")).flatten_all().unwrap().to_vec1::<u8>().unwrap()
    }

    pub fn candidate_values(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let t = self.tensor(&format!("{name}.candidates"));
        (t.dims().to_vec(), t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
    }

    /// The case as a robot would send it, through the preprocessor. `subtask_override` replaces the
    /// case's subtask (Some(None) forces decoding).
    pub fn input(&self, name: &str, case: &Case, subtask: Option<&str>) -> CriticInput {
        let size = self.critic.config.vision_config.image_size as u32;
        let images: Vec<(String, Vec<u8>)> =
            case.cameras.iter().map(|c| (c.clone(), self.image_bytes(name, c))).collect();
        let obs = RawObservation {
            task: &case.task,
            embodiment: &case.embodiment,
            images: images
                .iter()
                .map(|(c, b)| (c.as_str(), ImageData::Raw { height: size, width: size, rgb8: b }))
                .collect(),
        };
        let (dims, values) = self.candidate_values(name);
        let raw = RawCandidates {
            count: dims[0],
            steps: dims[1],
            dims: dims[2],
            values: &values,
            valid_steps: Some(case.valid_steps),
            normalized: case.normalized,
        };
        self.critic.preprocessor.prepare(&obs, subtask, Some(&raw)).expect("fixture case is valid")
    }
}

/// max |got - want| / max |want|: the error relative to the tensor's scale.
pub fn relative_error(got: &Tensor, want: &Tensor) -> f32 {
    assert_eq!(got.dims(), want.dims(), "shape mismatch");
    // Computed on the device the critic ran on (SEEQ_TEST_DEVICE); compared on the CPU, in f32.
    let got = &got.to_device(&Device::Cpu).unwrap().to_dtype(candle_core::DType::F32).unwrap();
    let diff = (got - want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    let scale = want.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    diff / scale.max(1e-12)
}

pub fn assert_close(what: &str, got: &Tensor, want: &Tensor, rtol: f32) -> f32 {
    let err = relative_error(got, want);
    println!("{what}: relative error {err:.3e}");
    assert!(err <= rtol, "{what}: relative error {err:.3e} > {rtol:.0e}");
    err
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

pub mod server;

/// Polls `condition` every 10 ms until it holds; panics naming `what` after `timeout`. Tests wait on a state or a
/// metric this way, never on a fixed sleep, so that they hold on a loaded machine.
pub async fn until(what: &str, timeout: std::time::Duration, mut condition: impl FnMut() -> bool) {
    let deadline = std::time::Instant::now() + timeout;
    while !condition() {
        assert!(std::time::Instant::now() < deadline, "timed out after {timeout:?} waiting for {what}");
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
}

/// The fixture case as a ScoreCandidatesRequest with raw images.
pub fn score_request(fx: &Fixture, name: &str, robot: &str) -> seeq::proto::v1::ScoreCandidatesRequest {
    use seeq::proto::v1 as pb;
    let (_, case) = fx.cases.iter().find(|(n, _)| n == name).unwrap();
    let size = fx.critic.config.vision_config.image_size as u32;
    let images = case
        .cameras
        .iter()
        .map(|c| pb::Image {
            camera: c.clone(),
            data: Some(pb::image::Data::Raw(pb::RawImage { height: size, width: size, rgb8: fx.image_bytes(name, c) })),
        })
        .collect();
    let (dims, values) = fx.candidate_values(name);
    pb::ScoreCandidatesRequest {
        observation: Some(pb::Observation {
            robot_id: robot.into(),
            task: case.task.clone(),
            embodiment: case.embodiment.clone(),
            images,
        }),
        subtask: case.subtask.clone(),
        candidates: Some(pb::ActionCandidates {
            count: dims[0] as u32,
            steps: dims[1] as u32,
            dims: dims[2] as u32,
            values,
        }),
        valid_steps: Some(case.valid_steps as u32),
        normalized: case.normalized,
    }
}

/// A copy of the fixture checkpoint with its tensors and config.json edited.
pub fn variant(
    edit_tensors: impl FnOnce(&mut HashMap<String, Tensor>),
    edit_config: impl FnOnce(&mut serde_json::Value),
) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(fixture_checkpoint()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
    }
    let weights = dir.path().join("model.safetensors");
    let mut tensors = candle_core::safetensors::load(&weights, &Device::Cpu).unwrap();
    edit_tensors(&mut tensors);
    candle_core::safetensors::save(&tensors, &weights).unwrap();
    let config_path = dir.path().join("config.json");
    let mut config: serde_json::Value = serde_json::from_slice(&std::fs::read(&config_path).unwrap()).unwrap();
    edit_config(&mut config);
    std::fs::write(&config_path, serde_json::to_vec_pretty(&config).unwrap()).unwrap();
    dir
}

/// The fixture with `seeq.q_head.bias` moved by `delta`: every Q-value moves by exactly `delta`.
pub fn shifted(delta: f32) -> tempfile::TempDir {
    variant(
        |t| {
            let bias = t["seeq.q_head.bias"].clone();
            t.insert("seeq.q_head.bias".into(), (bias + delta as f64).unwrap());
        },
        |_| {},
    )
}
