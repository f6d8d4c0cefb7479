//! The `seeq` binary end to end: demo checkpoint, `score` on PNG files, offline hub resolution, and
//! bad input exiting non-zero with the error on stderr.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{max_abs_diff, Fixture};
use serde_json::{json, Value};

fn seeq(args: &[&str], envs: &[(&str, &Path)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_seeq"));
    cmd.args(args).env("RUST_LOG", "warn").env_remove("SEEQ_CHECKPOINT");
    for (k, v) in envs {
        cmd.env(k, v);
    }
    cmd.output().expect("seeq runs")
}

fn stdout_json(out: &Output) -> Value {
    assert!(out.status.success(), "seeq failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("stdout is one JSON object")
}

fn write_png(path: &Path, rgb: &[u8], width: u32, height: u32) {
    image::RgbImage::from_raw(width, height, rgb.to_vec()).unwrap().save(path).unwrap();
}

/// A request file for fixture case `name` with its images as PNG files next to it.
fn fixture_request(fx: &Fixture, name: &str, dir: &Path) -> PathBuf {
    let (_, case) = fx.cases.iter().find(|(n, _)| n == name).unwrap();
    let size = fx.critic.config.vision_config.image_size as u32;
    let mut images = serde_json::Map::new();
    for camera in &case.cameras {
        let file = format!("{name}-{camera}.png");
        write_png(&dir.join(&file), &fx.image_bytes(name, camera), size, size);
        images.insert(camera.clone(), json!(file));
    }
    let candidates = fx.tensor(&format!("{name}.candidates")).to_vec3::<f32>().unwrap();
    let request = json!({
        "task": case.task, "embodiment": case.embodiment, "images": images, "subtask": case.subtask,
        "candidates": candidates, "valid_steps": case.valid_steps, "normalized": case.normalized,
    });
    let path = dir.join(format!("{name}.json"));
    std::fs::write(&path, request.to_string()).unwrap();
    path
}

#[test]
fn score_prints_the_reference_q_values_for_png_inputs() {
    let fx = Fixture::load();
    let dir = tempfile::tempdir().unwrap();
    let ckpt = common::fixture_checkpoint();
    for (name, case) in &fx.cases {
        let request = fixture_request(&fx, name, dir.path());
        let out = stdout_json(&seeq(
            &["score", "--checkpoint", ckpt.to_str().unwrap(), "--request", request.to_str().unwrap()],
            &[],
        ));
        let q: Vec<f32> = serde_json::from_value(out["q_values"].clone()).unwrap();
        let want = fx.tensor(&format!("{name}.q_values")).to_vec1::<f32>().unwrap();
        assert!(
            max_abs_diff(&q, &want) <= 1e-4 * want.iter().fold(1f32, |m, v| m.max(v.abs())),
            "{name}: {q:?} vs {want:?}"
        );
        let best = want.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap().0;
        assert_eq!(out["best_index"], json!(best), "{name}");
        assert_eq!(out["subtask_decoded"], json!(case.subtask.is_none()), "{name}");
        let subtask = case.subtask.clone().or(case.decoded_subtask_text.clone()).unwrap();
        assert_eq!(out["subtask"], json!(subtask), "{name}");
    }
}

#[test]
fn demo_checkpoint_is_deterministic_and_scores() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    for d in [&a, &b] {
        let out = seeq(&["demo-checkpoint", "--out", d.to_str().unwrap()], &[]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    for f in ["config.json", "model.safetensors", "tokenizer.json", "norm_stats.json"] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f} differs between two runs"
        );
    }
    let config: Value = serde_json::from_slice(&std::fs::read(a.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["seeq"]["demo"], json!(true));

    let request = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/requests/demo_request.json");
    let out = stdout_json(&seeq(
        &["score", "--checkpoint", a.to_str().unwrap(), "--request", request.to_str().unwrap()],
        &[],
    ));
    let q: Vec<f32> = serde_json::from_value(out["q_values"].clone()).unwrap();
    assert_eq!(q.len(), 4);
    assert!(q.iter().all(|v| v.is_finite()));
    assert_eq!(out["subtask_decoded"], json!(true));
    assert!(q.windows(2).any(|w| w[0] != w[1]), "candidates should get different scores: {q:?}");
}

#[test]
fn a_hub_id_resolves_offline_from_the_local_cache() {
    let home = tempfile::tempdir().unwrap();
    let commit = "0123456789abcdef0123456789abcdef01234567";
    let repo = home.path().join("hub/models--acme--tiny-seeq");
    let snapshot = repo.join("snapshots").join(commit);
    std::fs::create_dir_all(&snapshot).unwrap();
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), commit).unwrap();
    for entry in std::fs::read_dir(common::fixture_checkpoint()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), snapshot.join(entry.file_name())).unwrap();
    }
    let fx = Fixture::load();
    let req_dir = tempfile::tempdir().unwrap();
    let request = fixture_request(&fx, "a_all_cams_given", req_dir.path());
    let offline = Path::new("1");
    let out = seeq(
        &["score", "--checkpoint", "acme/tiny-seeq", "--request", request.to_str().unwrap()],
        &[("HF_HOME", home.path()), ("HF_HUB_OFFLINE", offline)],
    );
    let q: Vec<f32> = serde_json::from_value(stdout_json(&out)["q_values"].clone()).unwrap();
    let want = fx.tensor("a_all_cams_given.q_values").to_vec1::<f32>().unwrap();
    assert!(max_abs_diff(&q, &want) <= 1e-4);

    // A repo that is not cached fails offline with a message naming the cache.
    let out = seeq(
        &["score", "--checkpoint", "acme/not-cached", "--request", request.to_str().unwrap()],
        &[("HF_HOME", home.path()), ("HF_HUB_OFFLINE", offline)],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not in the local cache") && err.contains("HF_HUB_OFFLINE"), "{err}");
}

#[test]
fn bad_requests_exit_non_zero_with_a_clear_message() {
    let fx = Fixture::load();
    let dir = tempfile::tempdir().unwrap();
    let ckpt = common::fixture_checkpoint();
    let base_path = fixture_request(&fx, "a_all_cams_given", dir.path());
    let base: Value = serde_json::from_slice(&std::fs::read(&base_path).unwrap()).unwrap();
    let step = vec![0.0f32; 14];
    type Mutation = Box<dyn Fn(&mut Value)>;
    let cases: Vec<(&str, Mutation, &str)> = vec![
        (
            "unknown camera",
            Box::new(|r| r["images"]["top_cam"] = json!("a_all_cams_given-base_0_rgb.png")),
            "unknown camera \"top_cam\"",
        ),
        ("unknown embodiment", Box::new(|r| r["embodiment"] = json!("hexapod")), "unknown embodiment \"hexapod\""),
        ("empty task", Box::new(|r| r["task"] = json!("   ")), "task: must not be empty"),
        ("wrong dims", Box::new(|r| r["candidates"] = json!([[vec![0.0f32; 13]]])), "dims must be 14"),
        (
            "too many steps",
            Box::new(move |r| r["candidates"] = json!([vec![step.clone(); 9]])),
            "steps must be in 1..=8",
        ),
        ("valid_steps too large", Box::new(|r| r["valid_steps"] = json!(12)), "valid_steps: must be in 1..=8"),
        ("no candidates", Box::new(|r| r["candidates"] = json!([])), "count must be in 1..="),
        (
            "undecodable image",
            Box::new(|r| r["images"]["base_0_rgb"] = json!("a_all_cams_given.json")),
            "images[base_0_rgb]",
        ),
        ("unknown field", Box::new(|r| r["temperature"] = json!(0.5)), "unknown field"),
    ];
    for (what, mutate, expect) in cases {
        let mut request = base.clone();
        mutate(&mut request);
        let path = dir.path().join("bad.json");
        std::fs::write(&path, request.to_string()).unwrap();
        let out = seeq(&["score", "--checkpoint", ckpt.to_str().unwrap(), "--request", path.to_str().unwrap()], &[]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{what}: should fail");
        assert!(out.stdout.is_empty(), "{what}: nothing on stdout");
        assert!(err.contains(expect), "{what}: stderr {err:?} should contain {expect:?}");
    }
}
