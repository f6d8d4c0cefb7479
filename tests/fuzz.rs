//! Property-based fuzzing (proptest) of what strangers can hand the server: the request path from the wire
//! bytes to model input, and the checkpoint verifier (config, safetensors headers, the push archive). Each
//! property says "never panics, never allocates from a declared size, and every refusal is the documented
//! status". `PROPTEST_CASES` sets the cases per property (CI: the default below, a few seconds in all).

mod common;

use std::io::Write;
use std::path::Path;

use common::{fixture_checkpoint, score_request, Fixture};
use proptest::prelude::*;
use prost::Message;
use seeq::model::checkpoint::verify::{check_compatible, safetensors_shapes};
use seeq::model::{CheckpointConfig, CheckpointFiles};
use seeq::preprocess::Preprocessor;
use seeq::proto::v1 as pb;
use seeq::server::critic::{prepare_decode, prepare_score};
use tonic::Code;

fn cases() -> u32 {
    std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(256)
}

fn preprocessor() -> (Preprocessor, CheckpointConfig) {
    let files = CheckpointFiles::from_dir(&fixture_checkpoint()).unwrap();
    let config = files.read_config().unwrap();
    (Preprocessor::load(&files, &config).unwrap(), config)
}

/// A request's refusal must be INVALID_ARGUMENT with a message: anything else (a panic, INTERNAL) is a bug.
fn assert_refused_cleanly(result: Result<impl Sized, seeq::server::status::Failure>) {
    if let Err(failure) = result {
        assert_eq!(failure.status.code(), Code::InvalidArgument, "{failure:?}");
        assert!(!failure.status.message().is_empty());
    }
}

/// Byte-level edits of a valid request: flips, truncation, insertions, so that decoding reaches deep fields.
fn mutated(valid: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let len = valid.len();
    prop::collection::vec((0..len, any::<u8>(), 0u8..3), 1..12).prop_map(move |edits| {
        let mut bytes = valid.clone();
        for (at, value, kind) in edits {
            let at = at % bytes.len().max(1);
            match kind {
                0 if !bytes.is_empty() => bytes[at] = value,
                1 => bytes.insert(at.min(bytes.len()), value),
                _ => bytes.truncate(at.max(1)),
            }
        }
        bytes
    })
}

/// A PNG or JPEG signature with a header declaring `width` x `height`, then junk.
fn image_header(png: bool, width: u32, height: u32, tail: Vec<u8>) -> Vec<u8> {
    let mut out = Vec::new();
    if png {
        out.extend_from_slice(b"\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR");
        out.extend_from_slice(&width.to_be_bytes());
        out.extend_from_slice(&height.to_be_bytes());
        out.extend_from_slice(&[8, 2, 0, 0, 0, 0, 0, 0, 0]);
    } else {
        out.extend_from_slice(&[0xFF, 0xD8, 0xFF, 0xC0, 0x00, 0x11, 0x08]);
        out.extend_from_slice(&(height.min(65535) as u16).to_be_bytes());
        out.extend_from_slice(&(width.min(65535) as u16).to_be_bytes());
        out.extend_from_slice(&[3, 1, 0x22, 0, 2, 0x11, 1, 3, 0x11, 1]);
    }
    out.extend(tail);
    out
}

#[derive(Debug, Clone)]
enum ImageCase {
    Raw { height: u32, width: u32, len: usize },
    Header { png: bool, width: u32, height: u32, tail: Vec<u8> },
    Junk(Vec<u8>),
    Unset,
}

fn image_case() -> impl Strategy<Value = ImageCase> {
    prop_oneof![
        (0u32..300, 0u32..300, 0usize..300_000).prop_map(|(height, width, len)| ImageCase::Raw { height, width, len }),
        (any::<bool>(), any::<u32>(), any::<u32>(), prop::collection::vec(any::<u8>(), 0..64))
            .prop_map(|(png, width, height, tail)| ImageCase::Header { png, width, height, tail }),
        prop::collection::vec(any::<u8>(), 0..128).prop_map(ImageCase::Junk),
        Just(ImageCase::Unset),
    ]
}

fn image(camera: String, case: ImageCase) -> pb::Image {
    use pb::image::Data;
    let data = match case {
        ImageCase::Raw { height, width, len } => Some(Data::Raw(pb::RawImage { height, width, rgb8: vec![128; len] })),
        ImageCase::Header { png, width, height, tail } => Some(Data::Encoded(image_header(png, width, height, tail))),
        ImageCase::Junk(bytes) => Some(Data::Encoded(bytes)),
        ImageCase::Unset => None,
    };
    pb::Image { camera, data }
}

fn float() -> impl Strategy<Value = f32> {
    prop_oneof![-2.0f32..2.0, Just(f32::NAN), Just(f32::INFINITY), Just(f32::MAX), Just(-0.0)]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), ..ProptestConfig::default() })]

    /// Mutated wire bytes of real requests: decoding either fails (tonic answers that INVALID_ARGUMENT) or
    /// the request is prepared or refused with INVALID_ARGUMENT.
    #[test]
    fn mutated_score_requests_are_prepared_or_refused(
        bytes in mutated(score_request(&Fixture::load(), "a_all_cams_given", "fuzz").encode_to_vec()),
    ) {
        let (preprocessor, _) = preprocessor();
        if let Ok(request) = pb::ScoreCandidatesRequest::decode(bytes.as_slice()) {
            assert_refused_cleanly(prepare_score(&preprocessor, &request));
        }
        if let Ok(request) = pb::DecodeSubtaskRequest::decode(bytes.as_slice()) {
            assert_refused_cleanly(prepare_decode(&preprocessor, &request));
        }
    }

    /// Structured requests with any shapes, values, cameras, images, tasks and subtasks.
    #[test]
    fn any_score_request_is_prepared_or_refused(
        count in 0u32..70,
        steps in 0u32..70,
        dims in 0u32..20,
        extra_values in -3i64..3,
        value in float(),
        valid_steps in prop::option::of(0u32..100),
        normalized in any::<bool>(),
        cameras in prop::collection::vec(
            (prop_oneof![Just("base_0_rgb".to_string()), Just("left_wrist_0_rgb".to_string()), ".{0,12}".prop_map(String::from)], image_case()),
            0..5,
        ),
        task in ".{0,300}",
        subtask in prop::option::of(".{0,80}"),
        embodiment in prop_oneof![Just(String::new()), ".{0,10}".prop_map(String::from)],
    ) {
        let (preprocessor, config) = preprocessor();
        let embodiment = if embodiment.is_empty() {
            preprocessor.norm_stats().embodiments().into_iter().next().unwrap_or_default()
        } else {
            embodiment
        };
        let n = (count as i64 * steps as i64 * dims as i64 + extra_values).clamp(0, 1 << 20) as usize;
        let request = pb::ScoreCandidatesRequest {
            observation: Some(pb::Observation {
                task,
                embodiment,
                robot_id: "fuzz".into(),
                images: cameras.into_iter().map(|(camera, case)| image(camera, case)).collect(),
            }),
            candidates: Some(pb::ActionCandidates { count, steps, dims, values: vec![value; n] }),
            subtask,
            valid_steps,
            normalized,
        };
        match prepare_score(&preprocessor, &request) {
            Ok(input) => {
                let c = input.candidates.expect("a score request has candidates");
                prop_assert_eq!(c.actions.dims()[2], config.seeq.action_dim);
            }
            Err(failure) => {
                prop_assert_eq!(failure.status.code(), Code::InvalidArgument, "{:?}", failure);
            }
        }
    }

    /// Any config.json: parsed and validated with bounds, and a config that passes has shapes whose
    /// products do not overflow (the compatibility check computes every tensor's shape).
    #[test]
    fn any_config_is_bounded_before_use(
        field in prop::sample::select(vec![
            ("text_config", "num_hidden_layers"), ("text_config", "num_attention_heads"),
            ("text_config", "num_key_value_heads"), ("text_config", "head_dim"), ("text_config", "hidden_size"),
            ("text_config", "intermediate_size"), ("text_config", "vocab_size"), ("vision_config", "hidden_size"),
            ("vision_config", "num_hidden_layers"), ("vision_config", "image_size"), ("vision_config", "patch_size"),
            ("vision_config", "num_attention_heads"), ("seeq", "action_dim"), ("seeq", "action_horizon"),
            ("seeq", "max_subtask_tokens"), ("seeq", "max_task_tokens"), ("seeq", "norm_clip"),
            ("seeq", "chunk_seconds"),
        ]),
        value in prop_oneof![
            any::<u64>().prop_map(serde_json::Value::from),
            (0u64..5000).prop_map(serde_json::Value::from),
            any::<i64>().prop_map(serde_json::Value::from),
            prop_oneof![-1e30f64..1e30, Just(0.0), Just(-1.0)].prop_map(serde_json::Value::from),
            Just(serde_json::Value::Null),
            ".{0,8}".prop_map(serde_json::Value::from),
        ],
    ) {
        let (_, serving) = preprocessor();
        let text = std::fs::read_to_string(fixture_checkpoint().join("config.json")).unwrap();
        let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
        json[field.0][field.1] = value;
        if let Ok(pushed) = serde_json::from_value::<CheckpointConfig>(json) {
            if pushed.validate().is_ok() {
                let _ = check_compatible(&serving, &pushed);
                let _ = seeq::model::manifest::expected_tensors(&pushed);
            }
        }
    }

    /// Any bytes as a safetensors file, and any header length: refused or read, never allocating more than
    /// the bound.
    #[test]
    fn any_safetensors_header_is_bounded(
        declared in prop_oneof![any::<u64>(), 0u64..4096],
        body in prop::collection::vec(any::<u8>(), 0..2048),
        json in prop_oneof![
            Just(r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#.to_string()),
            Just(r#"{"a":{"dtype":"F32","shape":[18446744073709551615],"data_offsets":[0,18446744073709551615]}}"#.to_string()),
            ".{0,64}".prop_map(String::from),
        ],
        honest in any::<bool>(),
    ) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.safetensors");
        let mut file = std::fs::File::create(&path).unwrap();
        let header = if honest { json.len() as u64 } else { declared };
        file.write_all(&header.to_le_bytes()).unwrap();
        file.write_all(json.as_bytes()).unwrap();
        file.write_all(&body).unwrap();
        drop(file);
        let _ = safetensors_shapes(&path, 4096);
    }

    /// Any bytes as a pushed archive: unpacked or refused, and nothing is ever written outside the
    /// destination.
    #[test]
    fn any_archive_is_unpacked_inside_its_directory_or_refused(
        entries in prop::collection::vec(
            (prop_oneof![
                Just("config.json".to_string()), Just("../escape".to_string()), Just("/abs".to_string()),
                Just("a/b".to_string()), "[a-z./]{1,12}".prop_map(String::from),
            ], prop::collection::vec(any::<u8>(), 0..64), any::<u8>()),
            0..6,
        ),
        cut in any::<prop::sample::Index>(),
        junk in prop::collection::vec(any::<u8>(), 0..64),
    ) {
        let dir = tempfile::tempdir().unwrap();
        let mut tar = Vec::new();
        for (name, data, kind) in &entries {
            tar.extend(raw_tar_entry(name, data, *kind));
        }
        tar.extend_from_slice(&[0u8; 1024]);
        if !tar.is_empty() {
            tar.truncate(cut.index(tar.len() + 1).max(1));
        }
        tar.extend(junk);
        let payload = dir.path().join("payload.tar");
        std::fs::write(&payload, &tar).unwrap();
        let dest = dir.path().join("out");
        std::fs::create_dir(&dest).unwrap();
        let _ = seeq::push::unpack(&payload, &dest);
        let outside: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        prop_assert!(outside.len() == 2, "written outside the destination: {:?}", outside);
        for entry in walk(&dest) {
            let meta = std::fs::symlink_metadata(&entry).unwrap();
            prop_assert!(meta.is_file() || meta.is_dir(), "{} is neither a file nor a directory", entry.display());
        }
    }
}

/// One ustar entry written by hand (the tar crate refuses the names we want to try): `kind` picks the type
/// flag among file, directory, symlink, hard link and junk.
fn raw_tar_entry(name: &str, data: &[u8], kind: u8) -> Vec<u8> {
    let mut header = [0u8; 512];
    let name = name.as_bytes();
    header[..name.len().min(100)].copy_from_slice(&name[..name.len().min(100)]);
    header[100..108].copy_from_slice(b"0000644\0");
    header[124..136].copy_from_slice(format!("{:011o}\0", data.len()).as_bytes());
    header[136..148].copy_from_slice(b"00000000000\0");
    header[156] = [b'0', b'5', b'2', b'1', kind][kind as usize % 5];
    header[157..163].copy_from_slice(b"../etc");
    header[257..263].copy_from_slice(b"ustar\0");
    header[263..265].copy_from_slice(b"00");
    header[148..156].copy_from_slice(b"        ");
    let sum: u32 = header.iter().map(|&b| b as u32).sum();
    header[148..156].copy_from_slice(format!("{sum:06o}\0 ").as_bytes());
    let mut out = header.to_vec();
    out.extend_from_slice(data);
    out.resize(out.len().div_ceil(512) * 512, 0);
    out
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() && !path.is_symlink() {
            out.extend(walk(&path));
        }
        out.push(path);
    }
    out
}
