//! LeRobot v2.1 reader, synthetic writer and chunk construction, end to end on written datasets.

use std::collections::BTreeMap;
use std::path::Path;

use seeq::train::chunks::{self, ACTION_DIM};
use seeq::train::dataset::{ColumnMapping, DatasetSpec, FrameImage, LeRobotDataset};
use seeq::train::objective::{transition, Boundary, Clock, Objective};
use seeq::train::synthetic::{write_synthetic_dataset, SyntheticSpec, PLACEHOLDER_SUBTASK};
use serde_json::Value;

const CAMERAS: [&str; 3] = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"];

fn write(fps: u32, lengths: Vec<usize>) -> (tempfile::TempDir, SyntheticSpec) {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = SyntheticSpec::new(fps, lengths).with_candidates(4, 50, 1.0);
    spec.rows_per_group = 32;
    write_synthetic_dataset(dir.path(), &spec).unwrap();
    (dir, spec)
}

fn open(root: &Path) -> LeRobotDataset {
    LeRobotDataset::open(&DatasetSpec::new(root)).unwrap()
}

fn open_err(spec: &DatasetSpec) -> String {
    format!("{:#}", LeRobotDataset::open(spec).expect_err("open should fail"))
}

/// The stored bytes of an image feature's frame.
fn encoded(image: &FrameImage) -> &[u8] {
    match image {
        FrameImage::Encoded(bytes) => bytes,
        other => panic!("expected encoded image bytes, got {other:?}"),
    }
}

fn edit_json(path: &Path, f: impl FnOnce(&mut Value)) {
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

/// Brightness of a pixel away from the frame-row marker and the camera bar: the frame's progress.
fn progress_level(png: &[u8], frame: usize) -> u8 {
    let img = image::load_from_memory_with_format(png, image::ImageFormat::Png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (32, 32));
    let y = if frame % 32 == 31 { 0 } else { 31 };
    img.get_pixel(31, y as u32)[0]
}

fn check_roundtrip(fps: u32, lengths: Vec<usize>) {
    let (dir, spec) = write(fps, lengths.clone());
    let ds = open(dir.path());
    assert_eq!(ds.fps, fps as f64);
    assert_eq!(ds.info.codebase_version, "v2.1");
    assert_eq!(ds.action_dim, ACTION_DIM);
    assert_eq!(ds.state_dim, ACTION_DIM);
    assert_eq!(ds.episodes.iter().map(|e| e.len()).collect::<Vec<_>>(), lengths);
    assert_eq!(ds.num_frames(), lengths.iter().sum::<usize>());
    assert_eq!(ds.cameras.keys().map(String::as_str).collect::<Vec<_>>(), CAMERAS);

    // Subtask names, with RoboCOIN's placeholder last.
    let mut names: Vec<&str> = spec.subtasks.iter().map(String::as_str).collect();
    names.push(PLACEHOLDER_SUBTASK);
    assert_eq!(ds.subtasks.values().map(String::as_str).collect::<Vec<_>>(), names);

    for (e, ep) in ds.episodes.iter().enumerate() {
        assert_eq!(ep.index, e);
        assert_eq!(ep.fps, fps as f64);
        assert_eq!(ep.task, spec.tasks[e % spec.tasks.len()]);
        let expect: Vec<Option<usize>> = (0..ep.len()).map(|i| Some(spec.subtask_at(e, i))).collect();
        assert_eq!(ep.subtask, expect, "episode {e}");
        let segments = 1 + ep.subtask.windows(2).filter(|w| w[0] != w[1]).count();
        assert!((2..=3).contains(&segments), "episode {e} has {segments} subtasks");
        assert_eq!(ep.subtask_text(&ds.subtasks, 0), Some(spec.subtasks[spec.subtask_at(e, 0)].as_str()));
        for (i, ts) in ep.timestamps.iter().enumerate() {
            assert!((ts - i as f64 / fps as f64).abs() < 1e-5);
        }
        // The action at t is the pose commanded for t+1, which the state then reaches.
        for i in 0..ep.len() - 1 {
            assert_eq!(ep.actions[i], ep.states[i + 1]);
        }
        for a in &ep.actions {
            assert_eq!(a.len(), ACTION_DIM);
            assert!((0.0..=1.0).contains(&a[6]) && (0.0..=1.0).contains(&a[13]));
        }
    }

    // Images decode as 32x32 PNGs whose brightness is the frame's progress, across row groups.
    let last = lengths[1] - 1;
    for (e, frame) in [(0, 0), (0, 40), (1, last), (0, 33), (1, 5)] {
        let images = ds.frame_images(e, frame).unwrap();
        assert_eq!(images.iter().map(|(c, _)| c.as_str()).collect::<Vec<_>>(), CAMERAS);
        let n = lengths[e];
        let expect = (frame as f64 / (n - 1) as f64 * 255.0).round() as u8;
        for (camera, image) in &images {
            let png = encoded(image);
            assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{camera}");
            assert_eq!(progress_level(png, frame), expect, "episode {e} frame {frame} {camera}");
        }
    }
    assert!(ds.frame_images(0, lengths[0]).is_err());
    assert!(ds.frame_images(9, 0).is_err());

    // Candidates: [frames, N, H, 14]; candidate 0 is the recorded chunk.
    for (e, ep) in ds.episodes.iter().enumerate() {
        let c = ds.candidates(e).unwrap().expect("candidates were written");
        assert_eq!((c.num_frames, c.num_candidates, c.horizon, c.action_dim), (ep.len(), 4, 50, ACTION_DIM));
        assert_eq!(c.actions.len(), ep.len() * 4 * 50 * ACTION_DIM);
        c.expect_horizon(50).unwrap();
        assert!(format!("{:#}", c.expect_horizon(60).unwrap_err()).contains("horizon 50"));
        for t in [0, 10, ep.len() - 3] {
            let chunk = chunks::chunk_at(ep, t, 50, 1.0).unwrap();
            assert_eq!(c.candidate(t, 0), chunk.actions.as_slice());
            for k in 1..4 {
                let cand = c.candidate(t, k);
                assert_ne!(cand, chunk.actions.as_slice());
                assert!(cand[chunk.valid_steps * ACTION_DIM..].iter().all(|v| *v == 0.0));
            }
        }
    }
}

#[test]
fn roundtrip_30_fps() {
    check_roundtrip(30, vec![90, 75]);
}

#[test]
fn roundtrip_50_fps() {
    check_roundtrip(50, vec![120, 101]);
}

#[test]
fn episodes_spread_over_chunk_folders() {
    let dir = tempfile::tempdir().unwrap();
    let mut spec = SyntheticSpec::new(30, vec![20, 20, 20]);
    spec.chunks_size = 2;
    write_synthetic_dataset(dir.path(), &spec).unwrap();
    assert!(dir.path().join("data/chunk-000/episode_000001.parquet").is_file());
    assert!(dir.path().join("data/chunk-001/episode_000002.parquet").is_file());
    let ds = open(dir.path());
    assert_eq!(ds.episodes.len(), 3);
    assert!(ds.candidates(2).unwrap().is_none());
    // Global `index` continues across episodes (read back through the info totals).
    assert_eq!(ds.info.total_frames, 60);
    assert_eq!(ds.info.total_episodes, 3);

    // RoboCOIN's discarded episodes are skipped, even when their files are gone.
    std::fs::remove_file(dir.path().join("data/chunk-000/episode_000001.parquet")).unwrap();
    let err = open_err(&DatasetSpec::new(dir.path()));
    assert!(err.contains("episode_000001.parquet"), "{err}");
    edit_json(&dir.path().join("meta/info.json"), |v| v["discarded_episode_indices"] = serde_json::json!([1]));
    let ds = open(dir.path());
    assert_eq!(ds.episodes.iter().map(|e| e.index).collect::<Vec<_>>(), [0, 2]);
    assert_eq!(ds.frame_images(1, 3).unwrap().len(), 3);
}

#[test]
fn layout_matches_lerobot_v21() {
    let (dir, _) = write(30, vec![40]);
    let root = dir.path();
    for f in [
        "meta/info.json",
        "meta/episodes.jsonl",
        "meta/tasks.jsonl",
        "meta/episodes_stats.jsonl",
        "annotations/subtask_annotations.jsonl",
        "data/chunk-000/episode_000000.parquet",
        "candidates/episode_000000.safetensors",
    ] {
        assert!(root.join(f).is_file(), "{f}");
    }
    let info: Value = serde_json::from_str(&std::fs::read_to_string(root.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["codebase_version"], "v2.1");
    assert_eq!(info["fps"], 30);
    assert_eq!(info["chunks_size"], 1000);
    assert_eq!(info["data_path"], "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet");
    assert!(info["video_path"].is_null());
    assert_eq!(info["features"]["observation.images.base_0_rgb"]["dtype"], "image");
    assert_eq!(info["features"]["observation.images.base_0_rgb"]["shape"], serde_json::json!([32, 32, 3]));
    assert_eq!(info["features"]["action"]["shape"], serde_json::json!([14]));
    assert_eq!(info["features"]["timestamp"]["dtype"], "float32");
    let episodes = std::fs::read_to_string(root.join("meta/episodes.jsonl")).unwrap();
    let line: Value = serde_json::from_str(episodes.lines().next().unwrap()).unwrap();
    assert_eq!(line["length"], 40);
    assert_eq!(line["tasks"][0], "fold the towel");
    let stats = std::fs::read_to_string(root.join("meta/episodes_stats.jsonl")).unwrap();
    let line: Value = serde_json::from_str(stats.lines().next().unwrap()).unwrap();
    assert_eq!(line["stats"]["observation.images.base_0_rgb"]["mean"].as_array().unwrap().len(), 3);
    assert_eq!(line["stats"]["action"]["count"], serde_json::json!([40]));
}

#[test]
fn chunks_on_written_data() {
    for (fps, valid) in [(30, 30), (50, 50)] {
        let (dir, _) = write(fps, vec![150]);
        let ds = open(dir.path());
        let ep = &ds.episodes[0];
        let chunk = chunks::chunk_at(ep, 20, 50, 1.0).unwrap();
        assert_eq!(chunk.valid_steps, valid, "{fps} fps");
        assert_eq!(chunk.actions.len(), 50 * ACTION_DIM);
        assert!(chunk.actions[valid * ACTION_DIM..].iter().all(|v| *v == 0.0), "trailing steps are masked");
        assert!(chunk.step(valid - 1).iter().any(|v| *v != 0.0));
        // Step 0 is a_t relative to s_t: a small motion, grippers absolute.
        let d = chunk.step(0);
        assert!(d[..3].iter().all(|v| v.abs() < 0.05));
        assert_eq!(d[6], ep.actions[20][6]);
        assert_eq!(d[13], ep.actions[20][13]);
        // Near the end only the frames left are valid.
        let tail = chunks::chunk_at(ep, 145, 50, 1.0).unwrap();
        assert_eq!(tail.valid_steps, 5);
        assert!(tail.actions[5 * ACTION_DIM..].iter().all(|v| *v == 0.0));
        // A horizon of 60 (downstream) at 50 fps still has 50 valid steps.
        assert_eq!(chunks::chunk_at(ep, 0, 60, 1.0).unwrap().valid_steps, valid);

        // The TD timeline on the real data: the subtask boundary, and the frame a bootstrap reads.
        let end = chunks::subtask_end(&ep.subtask, 20);
        assert!(end > 20 && ep.subtask[end] != ep.subtask[20]);
        assert!(ep.subtask[20..end].iter().all(|s| *s == ep.subtask[20]));
        let spec = Objective::SeeqTdBon.spec();
        let clock = Clock { reference_hz: 150.0, chunk_seconds: 1.0 };
        let t = transition(&spec, &clock, ep.fps, 20, Boundary::reached(end));
        match t.bootstrap {
            Some((next, _)) => assert!(end > 20 + fps as usize && next == 20 + fps as usize),
            None => assert!(
                end <= 20 + fps as usize
                    && (t.reward - 0.999f64.powf(150.0 * (end - 20) as f64 / fps as f64)).abs() < 1e-12
            ),
        }
    }
}

// ---------------------------------------------------------------------------------------------------------
// Errors.

#[test]
fn missing_meta_files_are_named() {
    let (dir, _) = write(30, vec![20]);
    let spec = DatasetSpec::new(dir.path());
    std::fs::remove_file(dir.path().join("meta/tasks.jsonl")).unwrap();
    let err = open_err(&spec);
    assert!(err.contains("meta/tasks.jsonl"), "{err}");
    std::fs::remove_file(dir.path().join("meta/info.json")).unwrap();
    let err = open_err(&spec);
    assert!(err.contains("meta/info.json"), "{err}");
    let err = open_err(&DatasetSpec::new(dir.path().join("nowhere")));
    assert!(err.contains("info.json"), "{err}");
}

#[test]
fn missing_columns_are_named() {
    let (dir, _) = write(30, vec![20]);
    // Not a feature at all.
    let mut spec = DatasetSpec::new(dir.path());
    spec.action_column = ColumnMapping::column("actions");
    let err = open_err(&spec);
    assert!(err.contains("\"actions\"") && err.contains("info.json"), "{err}");
    // Declared in info.json but absent from the parquet file.
    edit_json(&dir.path().join("meta/info.json"), |v| {
        v["features"]["observation.eef"] = serde_json::json!({"dtype": "float32", "shape": [14], "names": null});
    });
    let mut spec = DatasetSpec::new(dir.path());
    spec.state_column = ColumnMapping::column("observation.eef");
    let err = open_err(&spec);
    assert!(err.contains("episode_000000.parquet") && err.contains("missing column \"observation.eef\""), "{err}");
    // A subtask column under another name than the spec's.
    let mut spec = DatasetSpec::new(dir.path());
    spec.subtask_column = "subtask_index".into();
    let err = open_err(&spec);
    assert!(err.contains("missing column \"subtask_index\""), "{err}");
}

#[test]
fn wrong_lengths_and_dims_are_named() {
    let (dir, _) = write(30, vec![20]);
    let episodes = dir.path().join("meta/episodes.jsonl");
    let text = std::fs::read_to_string(&episodes).unwrap();
    std::fs::write(&episodes, text.replace("\"length\":20", "\"length\":21")).unwrap();
    let err = open_err(&DatasetSpec::new(dir.path()));
    assert!(err.contains("episode_000000.parquet") && err.contains("20 rows") && err.contains("21"), "{err}");
    std::fs::write(&episodes, text).unwrap();

    edit_json(&dir.path().join("meta/info.json"), |v| v["features"]["action"]["shape"] = serde_json::json!([12]));
    let err = open_err(&DatasetSpec::new(dir.path()));
    assert!(err.contains("\"action\"") && err.contains("expected 12 values, got 14"), "{err}");
}

#[test]
fn unknown_subtask_index_is_named() {
    let (dir, _) = write(30, vec![20]);
    let path = dir.path().join("annotations/subtask_annotations.jsonl");
    let text = std::fs::read_to_string(&path).unwrap();
    let kept: String = text.lines().filter(|l| !l.contains("\"subtask_index\":0")).map(|l| format!("{l}\n")).collect();
    std::fs::write(&path, kept).unwrap();
    let err = open_err(&DatasetSpec::new(dir.path()));
    assert!(err.contains("subtask index 0") && err.contains("subtask_annotations.jsonl"), "{err}");
    std::fs::remove_file(&path).unwrap();
    let err = open_err(&DatasetSpec::new(dir.path()));
    assert!(err.contains("subtask_annotations.jsonl") && err.contains("missing"), "{err}");
}

fn write_candidates(path: &Path, shape: Vec<usize>) {
    let n: usize = shape.iter().product();
    let bytes: Vec<u8> = vec![0f32; n].iter().flat_map(|v| v.to_le_bytes()).collect();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape, &bytes).unwrap();
    safetensors::serialize_to_file([("actions", view)], None, path).unwrap();
}

#[test]
fn wrong_candidate_shapes_are_named() {
    let (dir, _) = write(30, vec![20]);
    let ds = open(dir.path());
    let path = ds.candidates_path(0);
    write_candidates(&path, vec![19, 4, 50, 14]);
    let err = format!("{:#}", ds.candidates(0).unwrap_err());
    assert!(err.contains("episode_000000.safetensors") && err.contains("19 frames") && err.contains("20"), "{err}");
    write_candidates(&path, vec![20, 4, 50, 7]);
    let err = format!("{:#}", ds.candidates(0).unwrap_err());
    assert!(err.contains("action_dim 7") && err.contains("14"), "{err}");
    write_candidates(&path, vec![20, 200, 14]);
    let err = format!("{:#}", ds.candidates(0).unwrap_err());
    assert!(err.contains("[frames, N, H, action_dim]"), "{err}");
    std::fs::write(&path, b"not safetensors").unwrap();
    let err = format!("{:#}", ds.candidates(0).unwrap_err());
    assert!(err.contains("not a safetensors file"), "{err}");
}

#[test]
fn video_features_need_ffmpeg_and_their_files() {
    let (dir, _) = write(30, vec![20]);
    edit_json(&dir.path().join("meta/info.json"), |v| {
        v["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4".into();
        v["features"]["observation.images.cam_high"] = serde_json::json!({
            "dtype": "video", "shape": [480, 640, 3], "names": ["height", "width", "channels"],
            "info": {"video.fps": 30.0, "video.codec": "av1"}
        });
    });
    // No ffmpeg where it is looked for: the error says how to install it.
    let spec = DatasetSpec { ffmpeg: Some(dir.path().join("no-ffmpeg")), ..DatasetSpec::new(dir.path()) };
    let err = open_err(&spec);
    assert!(err.contains("\"observation.images.cam_high\"") && err.contains("apt-get install ffmpeg"), "{err}");
    assert!(err.contains("no-ffmpeg"), "{err}");
    // An ffmpeg there (any file: opening fails before anything is decoded), the mp4 missing: the file is named.
    let spec = DatasetSpec { ffmpeg: Some(std::env::current_exe().unwrap()), ..DatasetSpec::new(dir.path()) };
    let err = open_err(&spec);
    assert!(err.contains("videos/chunk-000/observation.images.cam_high/episode_000000.mp4"), "{err}");
    assert!(err.contains("missing") && err.contains("\"observation.images.cam_high\""), "{err}");
    // Mapping only image features reads the dataset.
    let spec = DatasetSpec::new(dir.path()).with_camera("base_0_rgb", "observation.images.base_0_rgb");
    let ds = LeRobotDataset::open(&spec).unwrap();
    assert_eq!(ds.frame_images(0, 3).unwrap().len(), 1);
}

#[test]
fn explicit_camera_mapping() {
    let (dir, _) = write(30, vec![20]);
    let mut cameras = BTreeMap::new();
    cameras.insert("base_0_rgb".to_string(), "observation.images.left_wrist_0_rgb".to_string());
    cameras.insert("right_wrist_0_rgb".to_string(), "observation.images.right_wrist_0_rgb".to_string());
    let spec = DatasetSpec { cameras, ..DatasetSpec::new(dir.path()) };
    let ds = LeRobotDataset::open(&spec).unwrap();
    let images = ds.frame_images(0, 7).unwrap();
    assert_eq!(images.iter().map(|(c, _)| c.as_str()).collect::<Vec<_>>(), ["base_0_rgb", "right_wrist_0_rgb"]);
    // base_0_rgb now shows the left wrist camera's frames.
    let auto = open(dir.path());
    let auto_images = auto.frame_images(0, 7).unwrap();
    assert_eq!(encoded(&images[0].1), encoded(&auto_images[1].1));

    let spec = DatasetSpec::new(dir.path()).with_camera("base_0_rgb", "observation.images.cam_high");
    let err = open_err(&spec);
    assert!(err.contains("\"observation.images.cam_high\"") && err.contains("does not exist"), "{err}");
    let spec = DatasetSpec::new(dir.path()).with_camera("base_0_rgb", "action");
    let err = open_err(&spec);
    assert!(err.contains("expected image or video"), "{err}");
}
