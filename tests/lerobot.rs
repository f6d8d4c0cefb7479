//! The dataset reader on datasets written by the real `lerobot` (tests/fixtures/lerobot, see its README):
//! v3.0 and v2.1, image (PNG) and video (AV1, H.264) cameras, state and action assembled from several columns,
//! RoboCOIN subtask annotations; checked against what lerobot's own loader returned (`expected.json`). Video is
//! decoded with the system ffmpeg: without it these tests fail.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use seeq::train::dataset::{CameraSource, ColumnMapping, DatasetSpec, FrameImage, LeRobotDataset};
use serde_json::Value;

const VARIANTS: [&str; 4] = ["v30_video_av1", "v30_image", "v21_video_h264", "v21_image"];
/// The critic's cameras, fed from the variant's `cameras` in this order.
const CRITIC_CAMERAS: [&str; 3] = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"];
/// Largest difference of a video frame's block mean from lerobot's decode (the fixture README measured at most
/// 11.3 from the designed colours, and at least 33.9 mean error to any other frame).
const VIDEO_BLOCK_TOLERANCE: f64 = 12.0;
/// `expected.json` rounds block means to 3 decimals.
const ROUNDING: f64 = 5e-4;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot")
}

fn expected() -> Value {
    serde_json::from_slice(&std::fs::read(fixtures().join("expected.json")).unwrap()).unwrap()
}

/// The variant's `mapping_14d[key]` as a column-mapping string: a slice that covers its whole column is written
/// as the bare column name, so both forms are exercised.
fn mapping(variant: &Value, key: &str) -> String {
    variant["mapping_14d"][key]
        .as_array()
        .unwrap()
        .iter()
        .map(|slice| {
            let column = slice[0].as_str().unwrap();
            let (start, end) = (slice[1].as_u64().unwrap(), slice[2].as_u64().unwrap());
            let width = variant["features"][column]["shape"][0].as_u64().unwrap();
            if (start, end) == (0, width) {
                column.to_string()
            } else {
                format!("{column}[{start}:{end}]")
            }
        })
        .collect::<Vec<_>>()
        .join("+")
}

/// `critic=feature,...` for the variant's cameras.
fn camera_flag(variant: &Value) -> String {
    let features = variant["cameras"].as_array().unwrap().iter().map(|f| f.as_str().unwrap());
    CRITIC_CAMERAS.iter().zip(features).map(|(c, f)| format!("{c}={f}")).collect::<Vec<_>>().join(",")
}

fn spec(root: &Path, variant: &Value) -> DatasetSpec {
    let mut spec = DatasetSpec::new(root);
    spec.state_column = ColumnMapping::parse(&mapping(variant, "state")).unwrap();
    spec.action_column = ColumnMapping::parse(&mapping(variant, "action")).unwrap();
    for (camera, feature) in CRITIC_CAMERAS.iter().zip(variant["cameras"].as_array().unwrap()) {
        spec = spec.with_camera(*camera, feature.as_str().unwrap());
    }
    spec
}

fn open(name: &str) -> (LeRobotDataset, Value) {
    let variant = expected()["variants"][name].clone();
    let ds = LeRobotDataset::open(&spec(&fixtures().join(name), &variant)).unwrap_or_else(|e| panic!("{name}: {e:#}"));
    (ds, variant)
}

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

/// (width, height, row-major RGB) of a frame.
fn rgb(image: &FrameImage) -> (u32, u32, Vec<u8>) {
    match image {
        FrameImage::Encoded(bytes) => {
            let img = image::load_from_memory(bytes).unwrap().to_rgb8();
            (img.width(), img.height(), img.into_raw())
        }
        FrameImage::Decoded { clip, frame } => (clip.width, clip.height, clip.frame(*frame).to_vec()),
    }
}

/// Mean colour of each 16x16 block's 12x12 interior, blocks row-major (the fixture README's measure).
fn block_means(image: &FrameImage, geometry: &Value) -> Vec<[f64; 3]> {
    let g = |k: &str| geometry[k].as_u64().unwrap() as usize;
    let (block, rows, cols, margin) = (g("block"), g("block_rows"), g("block_cols"), g("block_margin"));
    let (width, height, pixels) = rgb(image);
    assert_eq!((width as usize, height as usize), (g("width"), g("height")));
    let mut means = Vec::new();
    for r in 0..rows {
        for c in 0..cols {
            let mut sum = [0f64; 3];
            let side = block - 2 * margin;
            for y in r * block + margin..r * block + block - margin {
                for x in c * block + margin..c * block + block - margin {
                    let p = (y * width as usize + x) * 3;
                    for (s, v) in sum.iter_mut().zip(&pixels[p..p + 3]) {
                        *s += f64::from(*v);
                    }
                }
            }
            means.push(sum.map(|s| s / (side * side) as f64));
        }
    }
    means
}

fn max_block_diff(means: &[[f64; 3]], expected: &Value) -> f64 {
    let expected = expected.as_array().unwrap();
    assert_eq!(means.len(), expected.len());
    means
        .iter()
        .zip(expected)
        .flat_map(|(m, e)| m.iter().zip(e.as_array().unwrap()).map(|(a, b)| (a - b.as_f64().unwrap()).abs()))
        .fold(0.0, f64::max)
}

fn check_variant(name: &str) {
    let (ds, v) = open(name);
    let all = expected();
    let is_video = !v["video_path"].is_null();

    // Totals, episodes, tasks, subtasks.
    assert_eq!(ds.info.codebase_version, v["codebase_version"].as_str().unwrap());
    assert_eq!(ds.fps, v["fps"].as_f64().unwrap());
    assert_eq!(ds.episodes.len() as u64, v["total_episodes"].as_u64().unwrap());
    assert_eq!(ds.num_frames() as u64, v["total_frames"].as_u64().unwrap());
    assert_eq!(ds.tasks.len() as u64, v["total_tasks"].as_u64().unwrap());
    assert_eq!((ds.action_dim, ds.state_dim), (14, 14));
    for s in all["subtasks"].as_array().unwrap() {
        assert_eq!(ds.subtasks[&(s["subtask_index"].as_u64().unwrap() as usize)], s["subtask"].as_str().unwrap());
    }
    let features: Vec<&str> = v["cameras"].as_array().unwrap().iter().map(|f| f.as_str().unwrap()).collect();
    for (camera, feature) in CRITIC_CAMERAS.iter().zip(&features) {
        let source = &ds.cameras[*camera];
        assert_eq!(source.feature(), *feature);
        let expect_video = CameraSource::Video { feature: feature.to_string(), height: 48, width: 64 };
        assert_eq!(matches!(source, CameraSource::Video { .. }), is_video, "{name} {camera}");
        if is_video {
            assert_eq!(source, &expect_video);
        }
    }
    for (ep, e) in ds.episodes.iter().zip(v["episodes"].as_array().unwrap()) {
        assert_eq!(ep.index as u64, e["episode_index"].as_u64().unwrap());
        assert_eq!(ep.len() as u64, e["length"].as_u64().unwrap());
        assert_eq!(ep.task, e["task"].as_str().unwrap());
        for s in e["subtasks"].as_array().unwrap() {
            let (from, to) = (s["from_frame"].as_u64().unwrap() as usize, s["to_frame"].as_u64().unwrap() as usize);
            let index = Some(s["subtask_index"].as_u64().unwrap() as usize);
            assert!(ep.subtask[from..to].iter().all(|i| *i == index), "{name} episode {}: {s}", ep.index);
        }
        if is_video {
            for feature in &features {
                let (span, want) = (&ep.videos[*feature], &e["videos"][*feature]);
                assert_eq!(span.file, fixtures().join(name).join(want["path"].as_str().unwrap()));
                assert!((span.from_timestamp - want["from_timestamp"].as_f64().unwrap()).abs() < 1e-9);
            }
        }
    }

    // Every pick: task, subtask, the assembled 14-D state and action, and each camera's frame.
    let picks = v["picks"].as_array().unwrap();
    assert_eq!(picks.len(), 12);
    for pick in picks {
        let (e, frame) =
            (pick["episode_index"].as_u64().unwrap() as usize, pick["frame_index"].as_u64().unwrap() as usize);
        let at = format!("{name} episode {e} frame {frame}");
        let ep = &ds.episodes[e];
        assert_eq!(ep.task, pick["task"].as_str().unwrap(), "{at}");
        assert_eq!(ep.subtask[frame], Some(pick["subtask_index"].as_u64().unwrap() as usize), "{at}");
        assert_eq!(ep.subtask_text(&ds.subtasks, frame), pick["subtask"].as_str(), "{at}");
        assert_eq!(ep.states[frame], f32s(&pick["state14"]), "{at}");
        assert_eq!(ep.actions[frame], f32s(&pick["action14"]), "{at}");
        // float32 as stored (expected.json's last digit can differ from the f32's f64 value).
        assert_eq!(ep.timestamps[frame] as f32, pick["timestamp"].as_f64().unwrap() as f32, "{at}");

        let images = ds.frame_images(e, frame).unwrap_or_else(|err| panic!("{at}: {err:#}"));
        assert_eq!(images.iter().map(|(c, _)| c.as_str()).collect::<Vec<_>>(), CRITIC_CAMERAS, "{at}");
        for ((camera, image), feature) in images.iter().zip(&features) {
            let want = &pick["cameras"][*feature];
            let means = block_means(image, &all["image"]);
            let (to_decode, to_design) =
                (max_block_diff(&means, &want["block_mean_rgb"]), max_block_diff(&means, &want["designed_block_rgb"]));
            let tolerance = if is_video { VIDEO_BLOCK_TOLERANCE } else { ROUNDING };
            assert!(to_decode <= tolerance && to_design <= tolerance, "{at} {camera}: {to_decode}, {to_design}");
            assert_eq!(matches!(image, FrameImage::Decoded { .. }), is_video, "{at} {camera}");
            // The tolerance tells frames apart: the neighbouring frame is far from this one's colours.
            let neighbour = if frame + 1 < ep.len() { frame + 1 } else { frame - 1 };
            let other = ds.frame_images(e, neighbour).unwrap().into_iter().find(|(c, _)| c == camera).unwrap().1;
            let off = max_block_diff(&block_means(&other, &all["image"]), &want["block_mean_rgb"]);
            assert!(off > 2.0 * VIDEO_BLOCK_TOLERANCE, "{at} {camera}: frame {neighbour} is only {off} away");
        }
    }
}

#[test]
fn v30_video_av1_reads_as_lerobot_does() {
    check_variant("v30_video_av1");
}

#[test]
fn v30_image_reads_as_lerobot_does() {
    check_variant("v30_image");
}

#[test]
fn v21_video_h264_reads_as_lerobot_does() {
    check_variant("v21_video_h264");
}

#[test]
fn v21_image_reads_as_lerobot_does() {
    check_variant("v21_image");
}

#[test]
fn without_a_camera_mapping_the_observation_images_features_are_the_cameras() {
    for name in VARIANTS {
        let root = fixtures().join(name);
        let mut spec = DatasetSpec::new(&root);
        if name == "v21_video_h264" {
            spec.state_column = ColumnMapping::column("left_eef_pose_state");
            spec.action_column = ColumnMapping::column("left_eef_pose_action");
        }
        let ds = LeRobotDataset::open(&spec).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        assert_eq!(ds.cameras.len(), 3, "{name}");
        assert!(ds.cameras.keys().all(|c| c.starts_with("cam_")), "{name}: {:?}", ds.cameras.keys());
        assert_eq!(ds.frame_images(2, 44).unwrap().len(), 3, "{name}");
    }
}

// ---------------------------------------------------------------------------------------------------------
// Errors.

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

/// A writable copy of fixture `name`, with its expected values.
fn copy(name: &str) -> (tempfile::TempDir, PathBuf, Value) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join(name);
    copy_dir(&fixtures().join(name), &root);
    (dir, root, expected()["variants"][name].clone())
}

fn open_err(spec: &DatasetSpec) -> String {
    format!("{:#}", LeRobotDataset::open(spec).expect_err("open should fail"))
}

#[test]
fn wrong_column_mappings_are_refused_by_name() {
    let (root, variant) = (fixtures().join("v30_video_av1"), expected()["variants"]["v30_video_av1"].clone());
    let with_state = |mapping: &str| DatasetSpec { state_column: mapping.parse().unwrap(), ..spec(&root, &variant) };
    let err = open_err(&with_state("eef_pose_state[0:6]+observation.state[6:7]"));
    assert!(err.contains("state_column") && err.contains("no feature \"eef_pose_state\""), "{err}");
    let err = open_err(&with_state("eef_sim_pose_state[6:14]+observation.state[6:7]"));
    assert!(err.contains("eef_sim_pose_state[6:14] is out of range") && err.contains("12 values"), "{err}");
    let err = open_err(&with_state("subtask_annotation"));
    assert!(err.contains("\"subtask_annotation\" has dtype \"int32\""), "{err}");
    let ds = LeRobotDataset::open(&with_state("eef_sim_pose_state")).unwrap();
    assert_eq!(ds.state_dim, 12, "the width is the mapping's; the trainer checks it against the critic's");
}

#[test]
fn v3_datasets_with_missing_files_name_them() {
    let (_dir, root, variant) = copy("v30_video_av1");
    let remove = |rel: &str| {
        let path = root.join(rel);
        let saved = std::fs::read(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        let err = open_err(&spec(&root, &variant));
        std::fs::write(&path, saved).unwrap();
        err
    };
    for (rel, named) in [
        ("meta/tasks.parquet", "meta/tasks.parquet"),
        ("meta/episodes/chunk-000/file-000.parquet", "meta/episodes: no chunk-*/file-*.parquet"),
        ("data/chunk-000/file-000.parquet", "data/chunk-000/file-000.parquet"),
        (
            "videos/observation.images.cam_left_wrist_rgb/chunk-000/file-000.mp4",
            "videos/observation.images.cam_left_wrist_rgb/chunk-000/file-000.mp4",
        ),
    ] {
        let err = remove(rel);
        assert!(err.contains(named), "removing {rel}: {err}");
    }
    LeRobotDataset::open(&spec(&root, &variant)).expect("every file restored");
}

#[test]
fn unknown_versions_are_refused_with_what_is_supported() {
    let (_dir, root, variant) = copy("v30_image");
    let info = root.join("meta/info.json");
    let text = std::fs::read_to_string(&info).unwrap();
    std::fs::write(&info, text.replace("\"v3.0\"", "\"v1.6\"")).unwrap();
    let err = open_err(&spec(&root, &variant));
    assert!(err.contains("\"v1.6\"") && err.contains("v2.1") && err.contains("v3.0"), "{err}");
}

#[test]
fn missing_ffmpeg_says_how_to_install_it() {
    let (root, variant) = (fixtures().join("v21_video_h264"), expected()["variants"]["v21_video_h264"].clone());
    let spec = DatasetSpec { ffmpeg: Some(root.join("no/such/ffmpeg")), ..spec(&root, &variant) };
    let err = open_err(&spec);
    assert!(err.contains("apt-get install ffmpeg") && err.contains("observation.images.cam_high"), "{err}");
}

#[test]
fn broken_short_or_wrongly_sized_videos_are_refused() {
    let (_dir, root, variant) = copy("v21_video_h264");
    let videos = root.join("videos/chunk-000/observation.images.cam_high");
    // Not a video: ffmpeg's own message comes through, with the file.
    std::fs::write(videos.join("episode_000001.mp4"), b"not an mp4 at all").unwrap();
    // Episode 2 (45 frames) given episode 0's 23-frame video.
    std::fs::copy(videos.join("episode_000000.mp4"), videos.join("episode_000002.mp4")).unwrap();
    let ds = LeRobotDataset::open(&spec(&root, &variant)).unwrap();
    let err = format!("{:#}", ds.frame_images(1, 0).unwrap_err());
    assert!(err.contains("episode_000001.mp4") && err.contains("ffmpeg failed"), "{err}");
    assert!(err.contains("Invalid data found"), "ffmpeg's stderr: {err}");
    let err = format!("{:#}", ds.frame_images(2, 0).unwrap_err());
    assert!(err.contains("decoded only 23 frames") && err.contains("has 45"), "{err}");
    ds.frame_images(0, 22).expect("the untouched episode decodes");

    // info.json claiming another frame size than the mp4 has.
    let info = root.join("meta/info.json");
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
    let feature = &mut v["features"]["observation.images.cam_left_wrist"];
    feature["shape"] = serde_json::json!([64, 48, 3]);
    feature["info"]["video.height"] = 64.into();
    feature["info"]["video.width"] = 48.into();
    std::fs::write(&info, serde_json::to_string(&v).unwrap()).unwrap();
    let ds = LeRobotDataset::open(&spec(&root, &variant)).unwrap();
    let err = format!("{:#}", ds.frame_images(0, 0).unwrap_err());
    assert!(err.contains("is 64x48 (width x height), but meta/info.json says 48x64"), "{err}");
    // ... or a shape that disagrees with its own video info.
    v["features"]["observation.images.cam_left_wrist"]["shape"] = serde_json::json!([48, 64, 3]);
    std::fs::write(&info, serde_json::to_string(&v).unwrap()).unwrap();
    let err = open_err(&spec(&root, &variant));
    assert!(err.contains("video.height is 64"), "{err}");
}

// ---------------------------------------------------------------------------------------------------------
// `seeq train` on the fixtures.

/// `seeq train` for a few steps on fixture `name` with its mappings (`action`: another action mapping) and
/// `path` as PATH, if given.
fn seeq_train(name: &str, out: &Path, action: Option<&str>, path: Option<&Path>) -> Output {
    let variant = expected()["variants"][name].clone();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_seeq"));
    let dataset = fixtures().join(name);
    cmd.arg("train")
        .args(["--dataset".as_ref(), dataset.as_os_str(), "--out".as_ref(), out.as_os_str()])
        .args(["--steps", "2", "--batch-size", "2", "--trainable", "heads", "--objective", "subtask-sarsa"])
        .args(["--cameras", &camera_flag(&variant)])
        .args(["--state-column", &mapping(&variant, "state")])
        .args(["--action-column", action.unwrap_or(&mapping(&variant, "action"))])
        .env("RUST_LOG", "warn");
    if let Some(path) = path {
        cmd.env("PATH", path);
    }
    cmd.output().expect("seeq runs")
}

/// `seeq eval --json` of `checkpoint` on episodes `episodes` of fixture `name`, writing into `out`.
fn seeq_eval(name: &str, checkpoint: &Path, episodes: &str, out: &Path) -> Output {
    let variant = expected()["variants"][name].clone();
    Command::new(env!("CARGO_BIN_EXE_seeq"))
        .arg("eval")
        .arg("--checkpoint")
        .arg(checkpoint)
        .arg("--dataset")
        .arg(fixtures().join(name))
        .args(["--episodes", episodes, "--json", "--stride", "5"])
        .arg("--out")
        .arg(out)
        .args(["--cameras", &camera_flag(&variant)])
        .args(["--state-column", &mapping(&variant, "state")])
        .args(["--action-column", &mapping(&variant, "action")])
        .env("RUST_LOG", "warn")
        .output()
        .expect("seeq runs")
}

/// Train then evaluate on every variant (v3.0 and v2.1, image and video cameras): the evaluation covers every
/// fifth annotated frame of the held-out episode, decodes each one, and writes its summary, frames and plots.
#[test]
fn seeq_train_then_seeq_eval_on_v3_and_v21_with_image_and_video_cameras() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["v30_video_av1", "v30_image", "v21_video_h264", "v21_image"] {
        let out = dir.path().join(name);
        let run = seeq_train(name, &out, None, None);
        assert!(run.status.success(), "{name}: {}", String::from_utf8_lossy(&run.stderr));
        let checkpoint = out.join("checkpoints/last");
        assert!(checkpoint.join("model.safetensors").is_file(), "{name}: no checkpoint written");

        let eval_out = dir.path().join(format!("{name}-eval"));
        let eval = seeq_eval(name, &checkpoint, "2", &eval_out);
        assert!(eval.status.success(), "{name}: {}", String::from_utf8_lossy(&eval.stderr));
        let report: Value = serde_json::from_slice(&eval.stdout).unwrap();
        let episode = &expected()["variants"][name]["episodes"][2];
        let length = episode["length"].as_u64().unwrap().div_ceil(5);
        assert_eq!(report["episodes"], serde_json::json!([2]), "{name}");
        assert_eq!(report["frames"].as_u64(), Some(length), "{name}: every fifth frame (all are annotated)");
        assert!(report["td_mse"].as_f64().unwrap().is_finite() && report["q_finite"] == true, "{name}: {report}");
        assert_eq!(report["subtask"]["frames"].as_u64(), Some(length), "{name}: every frame decoded");
        let exact = report["subtask"]["exact_match"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&exact), "{name}: {report}");
        assert!(report["candidates"].is_null(), "{name}: the fixtures have no cached candidates");
        assert_eq!(
            serde_json::from_str::<Value>(&std::fs::read_to_string(eval_out.join("eval.json")).unwrap()).unwrap(),
            report
        );
        let frames = std::fs::read_to_string(eval_out.join("frames.jsonl")).unwrap();
        assert_eq!(frames.lines().count() as u64, length, "{name}");
        for plot in ["episode_000002.png", "q_vs_return.png"] {
            let png = std::fs::read(eval_out.join("plots").join(plot)).unwrap();
            assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{name}: {plot}");
        }
    }
}

#[test]
fn seeq_train_names_what_is_wrong_with_the_data() {
    let dir = tempfile::tempdir().unwrap();
    // No ffmpeg on PATH.
    let empty = dir.path().join("empty-path");
    std::fs::create_dir(&empty).unwrap();
    let run = seeq_train("v21_video_h264", &dir.path().join("a"), None, Some(&empty));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success() && stderr.contains("apt-get install ffmpeg"), "{stderr}");
    // A mapping of the wrong width for the critic.
    let narrow = "left_eef_pose_action+right_eef_pose_action";
    let run = seeq_train("v21_video_h264", &dir.path().join("b"), Some(narrow), None);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success() && stderr.contains("gives 12-D actions") && stderr.contains(narrow), "{stderr}");
}
