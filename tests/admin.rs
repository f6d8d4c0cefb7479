//! `seeq.v1.CheckpointService` against a real `seeq serve` on loopback, serving the parity fixture: pushes
//! that swap the model (and change its Q-values), rollback, auth, every kind of bad push leaving the serving
//! model untouched, a swap under load, and the trainer-side `push_checkpoint` with its retries.

mod common;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::server::{free_port, TestServer};
use common::{fixture_checkpoint, max_abs_diff, score_request, shifted, until, variant, Fixture};
use seeq::proto::v1 as pb;
use seeq::proto::v1::checkpoint_service_client::CheckpointServiceClient;
use seeq::proto::v1::push_checkpoint_request::Msg;
use seeq::push::{self, PushError, PushOptions};
use seeq_client::RetryPolicy;
use sha2::{Digest, Sha256};
use tonic::transport::Channel;
use tonic::{Code, Request};

const ADMIN: &str = "admin-token-0123456789abcdef";
const ROBOT: &str = "robot-token-1";
const CASE: &str = "a_all_cams_given";

/// A server with an admin token, a robot token and a checkpoint store of its own.
struct Admin {
    server: TestServer,
    store: PathBuf,
    fx: Fixture,
    _dir: tempfile::TempDir,
}

impl Admin {
    async fn start(extra: &[&str]) -> Self {
        Self::start_with_env(extra, &[]).await
    }

    /// [`Admin::start`] with more environment variables (fail points).
    async fn start_with_env(extra: &[&str], envs: &[(&str, &str)]) -> Self {
        Self::start_wrapped(extra, envs, &[]).await
    }

    /// [`Admin::start_with_env`] with the server run through a command prefix (strace).
    async fn start_wrapped(extra: &[&str], envs: &[(&str, &str)], wrapper: &[&str]) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let token_file = dir.path().join("admin-token");
        std::fs::write(&token_file, format!("# the trainer's token\n{ADMIN}\n")).unwrap();
        let store = dir.path().join("store");
        let mut args =
            vec!["--admin-token-file", token_file.to_str().unwrap(), "--checkpoint-store", store.to_str().unwrap()];
        args.extend_from_slice(extra);
        let mut envs = envs.to_vec();
        envs.push(("SEEQ_ROBOT_TOKENS", ROBOT));
        let server = TestServer::start_wrapped(&fixture_checkpoint(), &args, &envs, wrapper).await;
        Self { server, store, fx: Fixture::load(), _dir: dir }
    }

    /// Stops the server (SIGTERM, waits for it) and starts a new one on the same store and tokens, with `extra`.
    async fn restart(&mut self, extra: &[&str]) {
        self.server.terminate();
        let _ = self.server.child.wait();
        let token_file = self._dir.path().join("admin-token");
        let mut args = vec![
            "--admin-token-file",
            token_file.to_str().unwrap(),
            "--checkpoint-store",
            self.store.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        self.server = TestServer::start(&fixture_checkpoint(), &args, &[("SEEQ_ROBOT_TOKENS", ROBOT)]).await;
    }

    async fn admin(&self) -> CheckpointServiceClient<Channel> {
        CheckpointServiceClient::new(self.server.channel().await)
    }

    /// (Q-values, model_version) of the fixture case scored now, and GetModelInfo's version (must agree).
    async fn scored(&self) -> (Vec<f32>, String) {
        let mut client = self.server.client().await;
        let reply = client.score_candidates(auth(score_request(&self.fx, CASE, "r"), Some(ROBOT))).await.unwrap();
        let reply = reply.into_inner();
        let info = client.get_model_info(auth(pb::GetModelInfoRequest {}, Some(ROBOT))).await.unwrap().into_inner();
        assert_eq!(info.model_version, reply.model_version);
        (reply.q_values, reply.model_version)
    }

    async fn list(&self) -> pb::ListCheckpointsResponse {
        let mut admin = self.admin().await;
        admin.list_checkpoints(auth(pb::ListCheckpointsRequest {}, Some(ADMIN))).await.unwrap().into_inner()
    }

    fn staging_entries(&self) -> usize {
        std::fs::read_dir(self.store.join(".staging")).map(|d| d.count()).unwrap_or(0)
    }

    fn model_info(&self, version: &str) -> f64 {
        self.server.metric("seeq_model_info", &[&format!("version=\"{version}\"")])
    }
}

fn auth<T>(message: T, token: Option<&str>) -> Request<T> {
    let mut request = Request::new(message);
    if let Some(t) = token {
        request.metadata_mut().insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    request
}

fn sha_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn header(version: &str, sha256: &str, size: u64) -> pb::PushCheckpointRequest {
    let header = pb::PushHeader { version: version.into(), sha256: sha256.into(), size, stage_only: false };
    pb::PushCheckpointRequest { msg: Some(Msg::Header(header)) }
}

fn chunk(bytes: &[u8]) -> pb::PushCheckpointRequest {
    pb::PushCheckpointRequest { msg: Some(Msg::Chunk(bytes.to_vec())) }
}

/// The messages of a well-formed push of `payload`, in 64 KiB chunks.
fn messages(version: &str, payload: &[u8]) -> Vec<pb::PushCheckpointRequest> {
    let mut out = vec![header(version, &sha_hex(payload), payload.len() as u64)];
    out.extend(payload.chunks(64 << 10).map(chunk));
    out
}

async fn push_messages(
    admin: &mut CheckpointServiceClient<Channel>,
    messages: Vec<pb::PushCheckpointRequest>,
) -> Result<pb::PushCheckpointResponse, tonic::Status> {
    admin.push_checkpoint(auth(tokio_stream::iter(messages), Some(ADMIN))).await.map(|r| r.into_inner())
}

fn assert_q_moved(after: &[f32], before: &[f32], delta: f32) {
    let moved: Vec<f32> = before.iter().map(|q| q + delta).collect();
    assert!(max_abs_diff(after, &moved) < 1e-4, "{after:?} should be {before:?} + {delta}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_push_swaps_the_model_and_activate_rolls_it_back() {
    let t = Admin::start(&[]).await;
    let (q0, v0) = t.scored().await;
    assert_eq!(v0, "checkpoint");
    assert_eq!(t.model_info("checkpoint"), 1.0);

    let v2 = shifted(0.5);
    let payload = push::archive_bytes(v2.path()).unwrap();
    let mut admin = t.admin().await;
    let reply = push_messages(&mut admin, messages("step-100", &payload)).await.unwrap();
    assert_eq!(
        reply,
        pb::PushCheckpointResponse {
            version: "step-100".into(),
            activated: true,
            previous_version: "checkpoint".into(),
            sha256: sha_hex(&payload),
            size: payload.len() as u64,
        }
    );
    let (q2, version) = t.scored().await;
    assert_eq!(version, "step-100");
    assert_q_moved(&q2, &q0, 0.5);
    assert_eq!((t.model_info("step-100"), t.model_info("checkpoint")), (1.0, 0.0));
    assert!(t.store.join("step-100/model.safetensors").is_file());
    assert_eq!(t.staging_entries(), 0);

    let list = t.list().await;
    assert_eq!((list.active_version.as_str(), list.previous_version.as_str()), ("step-100", "checkpoint"));
    let stored = list.checkpoints.iter().find(|c| c.version == "step-100").unwrap();
    assert!(stored.active && stored.loaded && stored.stored && stored.pushed_unix_ms > 0);
    assert_eq!((stored.sha256.clone(), stored.size), (sha_hex(&payload), payload.len() as u64));
    let boot = list.checkpoints.iter().find(|c| c.version == "checkpoint").unwrap();
    assert!(!boot.active && boot.loaded && !boot.stored);

    // Instant rollback to the previous version, and forward again.
    let started = Instant::now();
    let back = admin
        .activate_checkpoint(auth(pb::ActivateCheckpointRequest { version: "checkpoint".into() }, Some(ADMIN)))
        .await
        .unwrap()
        .into_inner();
    assert!(started.elapsed() < Duration::from_secs(1));
    assert_eq!(
        (back.version.as_str(), back.previous_version.as_str(), back.loaded_from_store),
        ("checkpoint", "step-100", false)
    );
    let (q, version) = t.scored().await;
    assert_eq!(version, "checkpoint");
    assert!(max_abs_diff(&q, &q0) < 1e-6);
    assert_eq!((t.model_info("step-100"), t.model_info("checkpoint")), (0.0, 1.0));
    let forward = admin
        .activate_checkpoint(auth(pb::ActivateCheckpointRequest { version: "step-100".into() }, Some(ADMIN)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(forward.previous_version, "checkpoint");
    assert_q_moved(&t.scored().await.0, &q0, 0.5);

    // A second push makes the first one "previous"; the start-up model is then reloaded from its directory.
    let v3 = shifted(-1.0);
    push_messages(&mut admin, messages("step-200", &push::archive_bytes(v3.path()).unwrap())).await.unwrap();
    assert_q_moved(&t.scored().await.0, &q0, -1.0);
    let reload = admin
        .activate_checkpoint(auth(pb::ActivateCheckpointRequest { version: "checkpoint".into() }, Some(ADMIN)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((reload.previous_version.as_str(), reload.loaded_from_store), ("step-200", true));
    assert!(max_abs_diff(&t.scored().await.0, &q0) < 1e-6);

    let missing = admin
        .activate_checkpoint(auth(pb::ActivateCheckpointRequest { version: "step-999".into() }, Some(ADMIN)))
        .await
        .unwrap_err();
    assert_eq!(missing.code(), Code::NotFound, "{missing:?}");
    assert!(missing.message().contains("step-999 is neither in the checkpoint store nor loaded"), "{missing:?}");

    // The admin token also works on the critic service.
    let mut critic = t.server.client().await;
    critic.get_model_info(auth(pb::GetModelInfoRequest {}, Some(ADMIN))).await.expect("admin may score");
    assert!(t.server.metric("seeq_requests_total", &["rpc=\"PushCheckpoint\"", "outcome=\"ok\""]) >= 2.0);
}

#[tokio::test]
async fn only_the_admin_token_may_push_list_or_activate() {
    let t = Admin::start(&[]).await;
    let mut admin = t.admin().await;
    let payload = push::archive_bytes(&fixture_checkpoint()).unwrap();
    for (token, code) in
        [(None, Code::Unauthenticated), (Some(ROBOT), Code::PermissionDenied), (Some("guess"), Code::PermissionDenied)]
    {
        let push = admin.push_checkpoint(auth(tokio_stream::iter(messages("x", &payload)), token)).await.unwrap_err();
        let list = admin.list_checkpoints(auth(pb::ListCheckpointsRequest {}, token)).await.unwrap_err();
        let activate = admin
            .activate_checkpoint(auth(pb::ActivateCheckpointRequest { version: "checkpoint".into() }, token))
            .await
            .unwrap_err();
        assert_eq!((push.code(), list.code(), activate.code()), (code, code, code), "{token:?}: {push:?}");
    }
    assert_eq!(t.scored().await.1, "checkpoint");
    assert_eq!(t.list().await.checkpoints.len(), 1);
}

#[tokio::test]
async fn without_an_admin_token_file_the_checkpoint_service_refuses_everything() {
    let server = TestServer::start(&fixture_checkpoint(), &[], &[]).await;
    let mut admin = CheckpointServiceClient::new(server.channel().await);
    for (token, code) in [(None, Code::Unauthenticated), (Some(ADMIN), Code::PermissionDenied)] {
        let err = admin.list_checkpoints(auth(pb::ListCheckpointsRequest {}, token)).await.unwrap_err();
        assert_eq!(err.code(), code, "{err:?}");
        let payload = push::archive_bytes(&fixture_checkpoint()).unwrap();
        let err = admin.push_checkpoint(auth(tokio_stream::iter(messages("x", &payload)), token)).await.unwrap_err();
        assert_eq!(err.code(), code, "{err:?}");
    }
    // Robots are unaffected: auth stays off for the critic.
    let fx = Fixture::load();
    server.client().await.score_candidates(score_request(&fx, CASE, "r")).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_push_leaves_the_serving_model_untouched_and_says_why() {
    let limit = 2_000_000u64;
    let t = Admin::start(&["--max-checkpoint-bytes", &limit.to_string()]).await;
    let (q0, _) = t.scored().await;
    let good = push::archive_bytes(shifted(0.25).path()).unwrap();
    let sha = sha_hex(&good);
    let n = good.len() as u64;
    let half = &good[..good.len() / 2];
    let packed = |dir: &Path| push::archive_bytes(dir).unwrap();
    let wrong_shape = packed(
        variant(
            |t| {
                let w = t["model.language_model.layers.0.mlp.up_proj.weight"].narrow(0, 0, 95).unwrap();
                t.insert("model.language_model.layers.0.mlp.up_proj.weight".into(), w);
            },
            |_| {},
        )
        .path(),
    );
    let no_bias = packed(
        variant(
            |t| {
                t.remove("seeq.q_head.bias");
            },
            |_| {},
        )
        .path(),
    );
    let nan = packed(
        variant(
            |t| {
                let b = t["seeq.q_head.bias"].clone();
                t.insert("seeq.q_head.bias".into(), (b * f64::NAN).unwrap());
            },
            |_| {},
        )
        .path(),
    );
    let horizon = packed(variant(|_| {}, |c| c["seeq"]["action_horizon"] = 9.into()).path());
    let truncated_file = {
        let dir = shifted(0.25);
        let weights = dir.path().join("model.safetensors");
        let len = std::fs::metadata(&weights).unwrap().len();
        std::fs::OpenOptions::new().write(true).open(&weights).unwrap().set_len(len - 100).unwrap();
        packed(dir.path())
    };
    // Checkpoint contents that must be refused from the config and headers alone, before anything is read
    // outside the checkpoint or allocated from the numbers they declare.
    let with_config = |edit: fn(&mut serde_json::Value)| packed(variant(|_| {}, edit).path());
    // The push client refuses such an index itself, so these archives are written by hand.
    let shard_at = |shard: &str| {
        let dir = shifted(0.25);
        let index = serde_json::json!({"weight_map": {"seeq.q_head.bias": shard}});
        std::fs::write(dir.path().join("model.safetensors.index.json"), index.to_string()).unwrap();
        let mut tar = tar::Builder::new(Vec::new());
        for entry in std::fs::read_dir(dir.path()).unwrap() {
            let path = entry.unwrap().path();
            tar.append_path_with_name(&path, path.file_name().unwrap()).unwrap();
        }
        tar.into_inner().unwrap()
    };
    let absolute_shard = shard_at("/etc/passwd");
    let parent_shard = shard_at("../model.safetensors");
    let layers = with_config(|c| c["text_config"]["num_hidden_layers"] = 1_000_000.into());
    let heads = with_config(|c| c["text_config"]["num_attention_heads"] = (1u64 << 59).into());
    let negative_clip = with_config(|c| c["seeq"]["norm_clip"] = (-1.0).into());
    let subtask_tokens = with_config(|c| c["seeq"]["max_subtask_tokens"] = 100_000.into());
    let huge_header = {
        let dir = shifted(0.25);
        // A header that declares 100 MiB: refused from its length prefix, never read or parsed.
        let mut bytes = (100u64 << 20).to_le_bytes().to_vec();
        bytes.extend_from_slice(&[b' '; 4096]);
        std::fs::write(dir.path().join("model.safetensors"), bytes).unwrap();
        packed(dir.path())
    };
    let not_tar: Vec<u8> = (0..5000u32).map(|i| (i * 7 % 251) as u8).collect();
    let weights_len = {
        let dir = shifted(0.25);
        std::fs::metadata(dir.path().join("model.safetensors")).unwrap().len()
    };

    let zeros = "0".repeat(64);
    let mut wrong_sha = messages("bad", &good);
    wrong_sha[0] = header("bad", &zeros, n);
    let mut two_headers = messages("bad", &good);
    two_headers.insert(2, header("bad", &sha, n));
    let up_proj = "model.language_model.layers.0.mlp.up_proj.weight";
    let cases: Vec<(&str, Vec<pb::PushCheckpointRequest>, Code, String)> = vec![
        (
            "wrong sha256",
            wrong_sha,
            Code::DataLoss,
            format!("sha256 mismatch: the header says {zeros}, the {n} bytes received hash to {sha}"),
        ),
        (
            "truncated upload",
            vec![header("bad", &sha, n), chunk(half)],
            Code::DataLoss,
            format!("the upload ended after {} of {n} bytes (truncated)", half.len()),
        ),
        (
            "longer than announced",
            vec![header("bad", &sha, 1000), chunk(&good[..4000])],
            Code::DataLoss,
            "the upload is longer than the header's size of 1000 bytes (4000 bytes received)".into(),
        ),
        (
            "over the size limit",
            vec![header("bad", &sha, limit + 1)],
            Code::ResourceExhausted,
            format!("the checkpoint is {} bytes, over this server's max_checkpoint_bytes of {limit} bytes", limit + 1),
        ),
        (
            "bad version",
            messages("../evil", &good),
            Code::InvalidArgument,
            "version \"../evil\": the character '/' is not allowed (only A-Z a-z 0-9 . _ + -)".into(),
        ),
        (
            "bad sha256",
            vec![header("bad", "abc", n)],
            Code::InvalidArgument,
            "header.sha256: must be 64 hex digits, got \"abc\"".into(),
        ),
        (
            "no header",
            vec![chunk(half)],
            Code::InvalidArgument,
            "the first message must be the header (version, sha256, size)".into(),
        ),
        (
            "two headers",
            two_headers,
            Code::InvalidArgument,
            format!("a second header after {} payload bytes; send it once, first", 64 << 10),
        ),
        (
            "existing version",
            messages("checkpoint", &good),
            Code::AlreadyExists,
            "version checkpoint already exists (it is serving now); versions are immutable: push under a new \
             version, or ActivateCheckpoint this one"
                .into(),
        ),
        (
            "shape mismatch",
            messages("bad", &wrong_shape),
            Code::FailedPrecondition,
            format!("tensor {up_proj} has shape [95, 64], the serving model needs [96, 64]"),
        ),
        (
            "missing tensor",
            messages("bad", &no_bias),
            Code::FailedPrecondition,
            "tensor seeq.q_head.bias is missing".into(),
        ),
        (
            "incompatible config",
            messages("bad", &horizon),
            Code::FailedPrecondition,
            "config.json is incompatible with the serving model: action_horizon is 9, the serving model's is 8".into(),
        ),
        (
            "truncated file",
            messages("bad", &truncated_file),
            Code::FailedPrecondition,
            format!(
                "model.safetensors is truncated: its header needs {weights_len} bytes, the file has {}",
                weights_len - 100
            ),
        ),
        ("not a tar", messages("bad", &not_tar), Code::FailedPrecondition, "tar archive".into()),
        (
            "absolute shard path",
            messages("bad", &absolute_shard),
            Code::FailedPrecondition,
            "weight_map names the shard \"/etc/passwd\"; shards must be plain *.safetensors file names".into(),
        ),
        (
            "shard outside the checkpoint",
            messages("bad", &parent_shard),
            Code::FailedPrecondition,
            "weight_map names the shard \"../model.safetensors\"".into(),
        ),
        (
            "a million layers",
            messages("bad", &layers),
            Code::FailedPrecondition,
            "text_config.num_hidden_layers = 1000000 is outside 1..=256".into(),
        ),
        (
            "2^59 heads",
            messages("bad", &heads),
            Code::FailedPrecondition,
            "text_config.num_attention_heads = 576460752303423488 is outside 1..=1024".into(),
        ),
        (
            "negative norm_clip",
            messages("bad", &negative_clip),
            Code::FailedPrecondition,
            "seeq.norm_clip = -1 must be a positive number".into(),
        ),
        (
            "subtask decode budget",
            messages("bad", &subtask_tokens),
            Code::FailedPrecondition,
            "seeq.max_subtask_tokens = 100000 is outside 1..=256".into(),
        ),
        (
            "100 MiB safetensors header",
            messages("bad", &huge_header),
            Code::FailedPrecondition,
            "model.safetensors: its safetensors header declares 104857600 bytes".into(),
        ),
        (
            "non-finite weights",
            messages("bad", &nan),
            Code::FailedPrecondition,
            "warm-up forward pass gave non-finite Q-values".into(),
        ),
    ];
    let mut admin = t.admin().await;
    let rss_before = t.server.peak_rss_mib();
    for (what, msgs, code, message) in cases {
        let err = push_messages(&mut admin, msgs).await.expect_err(what);
        assert_eq!(err.code(), code, "{what}: {err:?}");
        assert!(err.message().contains(&message), "{what}: {:?} should contain {message:?}", err.message());
        assert!(!err.message().contains("root:") && !err.message().contains("/tmp"), "{what}: {:?}", err.message());
        let (q, version) = t.scored().await;
        assert_eq!(version, "checkpoint", "{what}");
        assert!(max_abs_diff(&q, &q0) < 1e-6, "{what}: the serving model changed");
        let list = t.list().await;
        assert_eq!(list.checkpoints.len(), 1, "{what}: {list:?}");
        assert!(!t.store.join("bad").exists(), "{what}");
        assert_eq!(t.staging_entries(), 0, "{what}: the staging directory is left behind");
    }
    // Nothing was allocated from what the bad checkpoints declare (a million layers, 2^59 heads, a 100 MiB
    // header): the verifications of good-sized ones (a full load and warm-up) are all it cost.
    let rss_after = t.server.peak_rss_mib();
    println!("peak RSS {rss_before:.0} MiB before the bad pushes, {rss_after:.0} MiB after");
    assert!(rss_after - rss_before < 128.0, "peak RSS grew from {rss_before:.0} to {rss_after:.0} MiB");

    // One push at a time: while one is uploading, another push or an activation is refused with ABORTED.
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    let mut first = messages("step-0", &good).into_iter();
    tx.send(first.next().unwrap()).await.unwrap();
    let mut client = admin.clone();
    let slow = tokio::spawn(async move {
        client.push_checkpoint(auth(tokio_stream::wrappers::ReceiverStream::new(rx), Some(ADMIN))).await
    });
    let deadline = Instant::now() + Duration::from_secs(10);
    while t.staging_entries() == 0 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let busy = "the push of version step-0 is in progress; one push or activation at a time: retry after it finishes";
    let second = push_messages(&mut admin, messages("step-00", &good)).await.unwrap_err();
    assert_eq!((second.code(), second.message()), (Code::Aborted, busy));
    let activate = pb::ActivateCheckpointRequest { version: "checkpoint".into() };
    let activation = admin.activate_checkpoint(auth(activate, Some(ADMIN))).await;
    assert_eq!(activation.unwrap().into_inner().previous_version, "", "activating the active version is a no-op");
    let activate = pb::ActivateCheckpointRequest { version: "nope".into() };
    let err = admin.activate_checkpoint(auth(activate, Some(ADMIN))).await.unwrap_err();
    assert_eq!(err.code(), Code::Aborted, "{err:?}");
    for message in first {
        tx.send(message).await.unwrap();
    }
    drop(tx);
    let reply = slow.await.unwrap().expect("the first push completes").into_inner();
    assert_eq!((reply.version.as_str(), reply.previous_version.as_str()), ("step-0", "checkpoint"));
    assert_q_moved(&t.scored().await.0, &q0, 0.25);
    let back = pb::ActivateCheckpointRequest { version: "checkpoint".into() };
    admin.activate_checkpoint(auth(back, Some(ADMIN))).await.unwrap();
    assert!(max_abs_diff(&t.scored().await.0, &q0) < 1e-6);

    // An upload interrupted mid-stream (the trainer's connection dies) is discarded, and the next push goes
    // through.
    let proxy = Proxy::start(t.server.grpc_port).await;
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let all = messages("step-1", &good);
    tx.send(all[0].clone()).await.unwrap();
    tx.send(all[1].clone()).await.unwrap();
    let channel = Channel::from_shared(format!("http://127.0.0.1:{}", proxy.port)).unwrap().connect().await.unwrap();
    let mut doomed = CheckpointServiceClient::new(channel);
    let call = tokio::spawn(async move {
        doomed.push_checkpoint(auth(tokio_stream::wrappers::ReceiverStream::new(rx), Some(ADMIN))).await
    });
    let deadline = Instant::now() + Duration::from_secs(10);
    while t.staging_entries() == 0 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(t.staging_entries(), 1, "the upload was staged");
    proxy.cut();
    while t.staging_entries() > 0 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(t.staging_entries(), 0, "the interrupted upload's staging directory is removed");
    assert!(call.await.unwrap().is_err(), "the interrupted client sees an error");
    drop(tx);
    let (q, version) = t.scored().await;
    assert_eq!(version, "checkpoint");
    assert!(max_abs_diff(&q, &q0) < 1e-6);
    let reply = push_messages(&mut admin, messages("step-1", &good)).await.expect("the next push works");
    assert!(reply.activated);
    assert_q_moved(&t.scored().await.0, &q0, 0.25);
    assert!(t.server.metric("seeq_requests_total", &["rpc=\"PushCheckpoint\"", "reason=\"data_loss\""]) >= 3.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn robots_scoring_through_swaps_see_no_failure() {
    let t = Arc::new(Admin::start(&["--max-batch-delay-ms", "2"]).await);
    let (q0, _) = t.scored().await;
    let stop = Arc::new(AtomicBool::new(false));
    let (ok, failed) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let robots: Vec<_> = (0..3)
        .map(|r| {
            let (t, stop, ok, failed, q0) = (t.clone(), stop.clone(), ok.clone(), failed.clone(), q0.clone());
            tokio::spawn(async move {
                let mut client = t.server.client().await;
                let mut versions = std::collections::BTreeSet::new();
                let started = Instant::now();
                while !stop.load(Ordering::Relaxed) && started.elapsed() < Duration::from_secs(60) {
                    let request = auth(score_request(&t.fx, CASE, &format!("robot-{r}")), Some(ROBOT));
                    match client.score_candidates(request).await {
                        Ok(reply) => {
                            // Each answer comes whole from the model it names.
                            let reply = reply.into_inner();
                            let delta = if reply.model_version == "under-load" { 0.5 } else { 0.0 };
                            let want: Vec<f32> = q0.iter().map(|q| q + delta).collect();
                            if max_abs_diff(&reply.q_values, &want) < 1e-4 {
                                ok.fetch_add(1, Ordering::Relaxed);
                            } else {
                                eprintln!("robot-{r}: {} answered {:?}", reply.model_version, reply.q_values);
                                failed.fetch_add(1, Ordering::Relaxed);
                            }
                            versions.insert(reply.model_version);
                        }
                        Err(e) => {
                            eprintln!("robot-{r}: {e:?}");
                            failed.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                }
                versions
            })
        })
        .collect();
    let mut admin = t.admin().await;
    // Between changes, let the robots complete a few more calls (however slow the machine is).
    let more_calls = |n: usize| {
        let (ok, target) = (ok.clone(), ok.load(Ordering::Relaxed) + n);
        common::until("robots to keep scoring", Duration::from_secs(60), move || ok.load(Ordering::Relaxed) >= target)
    };
    more_calls(3).await;
    let v2 = shifted(0.5);
    push_messages(&mut admin, messages("under-load", &push::archive_bytes(v2.path()).unwrap())).await.unwrap();
    more_calls(3).await;
    for version in ["checkpoint", "under-load"] {
        let request = pb::ActivateCheckpointRequest { version: version.into() };
        admin.activate_checkpoint(auth(request, Some(ADMIN))).await.unwrap();
        more_calls(3).await;
    }
    stop.store(true, Ordering::Relaxed);
    let mut seen = std::collections::BTreeSet::new();
    for robot in robots {
        seen.extend(robot.await.unwrap());
    }
    assert_eq!(failed.load(Ordering::Relaxed), 0, "failed requests during the swaps");
    assert!(ok.load(Ordering::Relaxed) >= 10, "only {} requests", ok.load(Ordering::Relaxed));
    assert_eq!(seen, ["checkpoint".to_string(), "under-load".to_string()].into(), "{seen:?}");
    assert_q_moved(&t.scored().await.0, &q0, 0.5);
}

/// A loopback TCP proxy to a server, whose connections can be cut at once (a client's network dying).
struct Proxy {
    port: u16,
    tasks: Arc<std::sync::Mutex<Vec<tokio::task::JoinHandle<()>>>>,
}

impl Proxy {
    async fn start(to: u16) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = listener.local_addr().unwrap().port();
        let tasks = Arc::new(std::sync::Mutex::new(Vec::new()));
        let conns = tasks.clone();
        let accept = tokio::spawn(async move {
            while let Ok((mut inbound, _)) = listener.accept().await {
                let conn = tokio::spawn(async move {
                    let mut outbound = tokio::net::TcpStream::connect(("127.0.0.1", to)).await.unwrap();
                    let _ = tokio::io::copy_bidirectional(&mut inbound, &mut outbound).await;
                });
                conns.lock().unwrap().push(conn);
            }
        });
        tasks.lock().unwrap().push(accept);
        Self { port, tasks }
    }

    /// Drops every proxied connection (both sockets close).
    fn cut(&self) {
        for task in self.tasks.lock().unwrap().drain(..) {
            task.abort();
        }
    }
}

/// The whole upload has one time budget: a client that trickles bytes (each message well within any
/// per-message timeout) is cut at upload_timeout_s, its staging directory removed, and the slot freed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trickling_upload_is_cut_at_the_total_upload_deadline() {
    let t = Admin::start(&["--upload-timeout-s", "2"]).await;
    let good = push::archive_bytes(shifted(0.25).path()).unwrap();
    let all = messages("slow", &good);
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut admin = t.admin().await;
    let started = Instant::now();
    let call = tokio::spawn({
        let mut admin = admin.clone();
        async move { admin.push_checkpoint(auth(tokio_stream::wrappers::ReceiverStream::new(rx), Some(ADMIN))).await }
    });
    tx.send(all[0].clone()).await.unwrap();
    let trickle = tokio::spawn(async move {
        for byte in all[1].msg.iter().flat_map(|m| match m {
            Msg::Chunk(c) => c.clone(),
            Msg::Header(_) => Vec::new(),
        }) {
            if tx.send(chunk(&[byte])).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    });
    let err = call.await.unwrap().unwrap_err();
    trickle.abort();
    let took = started.elapsed();
    assert_eq!(err.code(), Code::DeadlineExceeded, "{err:?}");
    assert!(err.message().contains("upload_timeout_s (2 s)"), "{err:?}");
    assert!(took < Duration::from_secs(10), "cut after {took:?}");
    until("the staging directory is removed", Duration::from_secs(10), || t.staging_entries() == 0).await;
    let reply = push_messages(&mut admin, messages("next", &good)).await.expect("the slot is free again");
    assert!(reply.activated);
}

/// Verification has a time budget: past verify_timeout_s the push answers DEADLINE_EXCEEDED, and the
/// verification thread, when it finally ends, stores nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_verification_is_given_up_at_its_budget_and_stores_nothing() {
    let t = Admin::start_with_env(&["--verify-timeout-s", "1"], &[("FAILPOINTS", "verify-stall=sleep(3000)")]).await;
    let good = push::archive_bytes(shifted(0.25).path()).unwrap();
    let mut admin = t.admin().await;
    let started = Instant::now();
    let err = push_messages(&mut admin, messages("slow", &good)).await.unwrap_err();
    assert_eq!(err.code(), Code::DeadlineExceeded, "{err:?}");
    assert!(err.message().contains("verify_timeout_s (1 s)"), "{err:?}");
    assert!(started.elapsed() < Duration::from_millis(2900), "answered after {:?}", started.elapsed());
    // The stalled thread ends ~3 s in, verifies the checkpoint, and must not commit it.
    until("the staging directory is removed", Duration::from_secs(20), || t.staging_entries() == 0).await;
    assert!(!t.store.join("slow").exists(), "a push given up must not be stored");
    let list = t.list().await;
    assert!(list.checkpoints.iter().all(|c| c.version != "slow"), "{list:?}");
    assert_eq!(t.scored().await.1, "checkpoint");
}

/// SIGTERM while a push is being verified: the push is answered UNAVAILABLE at once and the process exits
/// well before the verification (stalled for a minute) would end.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_during_a_slow_verification_exits_promptly() {
    let mut t = Admin::start_with_env(&[], &[("FAILPOINTS", "verify-stall=sleep(60000)")]).await;
    let good = push::archive_bytes(shifted(0.25).path()).unwrap();
    let mut admin = t.admin().await;
    let call = tokio::spawn(async move { push_messages(&mut admin, messages("slow", &good)).await });
    until("the upload is staged", Duration::from_secs(10), || t.staging_entries() == 1).await;
    // Let the upload finish and the verification start.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let stopping = Instant::now();
    t.server.terminate();
    let err = call.await.unwrap().unwrap_err();
    assert_eq!(err.code(), Code::Unavailable, "{err:?}");
    assert!(err.message().contains("shutting down; version slow was not stored"), "{err:?}");
    let deadline = Instant::now() + Duration::from_secs(10);
    let status = loop {
        if let Some(status) = t.server.child.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "still running 10 s after SIGTERM");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    println!("exited {status} {:?} after SIGTERM", stopping.elapsed());
    assert!(status.success(), "{status}");
    assert!(!t.store.join("slow").exists());
}

/// What was rolled out survives a restart: the store records the activated version and a new process serves
/// it; `--startup-checkpoint configured` serves the configured checkpoint instead; rolling back to the
/// configured checkpoint clears the record.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_serves_the_version_last_activated() {
    let mut t = Admin::start(&[]).await;
    let (q0, _) = t.scored().await;
    let good = push::archive_bytes(shifted(0.25).path()).unwrap();
    let mut admin = t.admin().await;
    push_messages(&mut admin, messages("step-1", &good)).await.expect("the push succeeds");
    t.restart(&[]).await;
    let (q, version) = t.scored().await;
    assert_eq!(version, "step-1", "a restart serves the version last activated");
    assert_q_moved(&q, &q0, 0.25);
    assert_eq!(t.list().await.active_version, "step-1");

    t.restart(&["--startup-checkpoint", "configured"]).await;
    assert_eq!(t.scored().await.1, "checkpoint", "configured: the --checkpoint, whatever the store says");
    // Activating from the store, then rolling back to the configured checkpoint, clears the record.
    let mut admin = t.admin().await;
    let to = |version: &str| auth(pb::ActivateCheckpointRequest { version: version.into() }, Some(ADMIN));
    admin.activate_checkpoint(to("step-1")).await.expect("step-1 is in the store");
    assert_eq!(t.scored().await.1, "step-1");
    admin.activate_checkpoint(to("checkpoint")).await.expect("the previous model swaps back");
    t.restart(&[]).await;
    let (q, version) = t.scored().await;
    assert_eq!(version, "checkpoint", "after a rollback to the configured checkpoint, a restart serves it");
    assert!(max_abs_diff(&q, &q0) < 1e-6);
}

/// A power loss must never leave a version listed whose files are not on disk: every file of a pushed
/// checkpoint, and its directory, are fsynced before the one rename that publishes it, and the store directory
/// after it. Checked on the real process with strace.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pushed_version_is_on_disk_before_it_is_published() {
    let trace_dir = tempfile::tempdir().unwrap();
    let trace = trace_dir.path().join("strace.log");
    let trace_arg = trace.to_str().unwrap();
    let strace =
        ["strace", "-f", "-qq", "-y", "-e", "trace=fsync,fdatasync,rename,renameat,renameat2", "-o", trace_arg];
    let mut t = Admin::start_wrapped(&[], &[], &strace).await;
    let good = push::archive_bytes(shifted(0.25).path()).unwrap();
    let mut admin = t.admin().await;
    push_messages(&mut admin, messages("durable", &good)).await.expect("the push succeeds");
    // SIGTERM to the server (strace's child); strace exits with it, its log complete.
    let strace_pid = t.server.child.id().to_string();
    let server_pid = std::process::Command::new("pgrep").args(["-P", &strace_pid]).output().unwrap();
    let server_pid = String::from_utf8(server_pid.stdout).unwrap().trim().to_string();
    assert!(!server_pid.is_empty(), "the server runs under strace");
    std::process::Command::new("kill").args(["-TERM", &server_pid]).status().unwrap();
    t.server.child.wait().unwrap();

    let log = std::fs::read_to_string(&trace).unwrap();
    let calls: Vec<&str> = log.lines().filter(|l| l.contains("= 0")).collect();
    let stored = t.store.join("durable");
    let stored = stored.to_str().unwrap();
    let publish = calls
        .iter()
        .position(|l| l.contains("rename") && l.contains(&format!("\"{stored}\"")))
        .unwrap_or_else(|| panic!("no rename into {stored} in the trace:\n{log}"));
    let staged = calls[publish].split('"').nth(1).unwrap().to_string();
    let synced_before =
        |path: &str| calls[..publish].iter().any(|l| l.contains("fsync(") && l.contains(&format!("<{path}>")));
    for name in std::fs::read_dir(t.store.join("durable")).unwrap().map(|e| e.unwrap().file_name()) {
        let file = format!("{staged}/{}", name.to_str().unwrap());
        assert!(synced_before(&file), "{file} is not fsynced before the version is published");
    }
    assert!(synced_before(&staged), "the checkpoint directory is not fsynced before it is published");
    let store = t.store.to_str().unwrap();
    assert!(
        calls[publish..].iter().any(|l| l.contains("fsync(") && l.contains(&format!("<{store}>"))),
        "the store directory is not fsynced after the rename"
    );
}

/// `attempts` in all, waits of 100 ms, 200 ms, ... without jitter.
fn quick(attempts: u32) -> PushOptions {
    PushOptions {
        retry: RetryPolicy {
            retries: attempts - 1,
            initial_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(1),
            multiplier: 2.0,
            jitter: 0.0,
        },
        connect_timeout: Duration::from_secs(2),
        attempt_timeout: Some(Duration::from_secs(60)),
        ..PushOptions::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_trainer_pushes_with_push_checkpoint() {
    let t = Admin::start(&[]).await;
    let (q0, _) = t.scored().await;
    let v2 = shifted(0.5);
    let target = format!("127.0.0.1:{}", t.server.grpc_port);
    let receipt = push::push_checkpoint(&target, ADMIN, v2.path(), "step-500", &quick(3)).await.unwrap();
    assert!(receipt.activated && !receipt.already_stored);
    assert_eq!((receipt.attempts, receipt.previous_version.as_str()), (1, "checkpoint"));
    assert_eq!(receipt.sha256, sha_hex(&push::archive_bytes(v2.path()).unwrap()));
    assert_eq!(t.scored().await.1, "step-500");
    assert_q_moved(&t.scored().await.0, &q0, 0.5);

    // The same push again (as after a lost answer) is recognised, not re-sent.
    let again = push::push_checkpoint(&t.server.url(), ADMIN, v2.path(), "step-500", &quick(3)).await.unwrap();
    assert!(again.already_stored && again.activated);

    // Staged, then activated by a repeated push.
    let v3 = shifted(1.0);
    let staged = PushOptions { stage_only: true, chunk_bytes: 100_000, ..quick(1) };
    let receipt = push::push_checkpoint(&target, ADMIN, v3.path(), "step-600", &staged).await.unwrap();
    assert!(!receipt.activated);
    assert_eq!(t.scored().await.1, "step-500");
    let receipt = push::push_checkpoint(&target, ADMIN, v3.path(), "step-600", &quick(1)).await.unwrap();
    assert!(receipt.activated && receipt.already_stored);
    assert_eq!(receipt.previous_version, "step-500");
    assert_q_moved(&t.scored().await.0, &q0, 1.0);

    // Refusals a retry cannot fix are returned at once, with the server's reason.
    for (token, dir, version, code, says) in [
        (ROBOT, v2.path(), "step-700", Code::PermissionDenied, "may not call"),
        (ADMIN, v2.path(), "step-600", Code::AlreadyExists, "other contents"),
    ] {
        let started = Instant::now();
        let err = push::push_checkpoint(&target, token, dir, version, &quick(5)).await.unwrap_err();
        let e = err.downcast_ref::<PushError>().unwrap();
        assert_eq!((e.attempts, e.code, e.retryable), (1, Some(code), false), "{err}");
        assert!(e.message.contains(says), "{err}");
        assert!(started.elapsed() < Duration::from_secs(5));
    }
    let horizon = variant(|_| {}, |c| c["seeq"]["action_horizon"] = 9.into());
    let err = push::push_checkpoint(&target, ADMIN, horizon.path(), "step-800", &quick(5)).await.unwrap_err();
    assert!(err.to_string().contains("action_horizon is 9, the serving model's is 8"), "{err}");
    assert_eq!(err.downcast_ref::<PushError>().unwrap().attempts, 1);
    assert_eq!(t.scored().await.1, "step-600");
}

#[tokio::test]
async fn an_unreachable_server_is_retried_with_backoff_then_given_up() {
    let port = free_port(); // bound and released: nothing listens there
    let started = Instant::now();
    let err = push::push_checkpoint(&format!("127.0.0.1:{port}"), ADMIN, &fixture_checkpoint(), "v1", &quick(3))
        .await
        .unwrap_err();
    let elapsed = started.elapsed();
    let e = err.downcast_ref::<PushError>().expect("a PushError");
    assert_eq!((e.attempts, e.retryable), (3, true), "{err}");
    assert!(e.message.contains("connecting to"), "{err}");
    assert!(err.to_string().contains("giving up"), "{err}");
    // Waits of 100 and 200 ms between the three attempts.
    assert!(elapsed >= Duration::from_millis(300), "{elapsed:?}");
    assert!(elapsed < Duration::from_secs(10), "{elapsed:?}");
}

#[tokio::test]
async fn a_server_that_never_answers_is_bounded_by_the_attempt_timeout() {
    // Accepts TCP connections (the kernel's backlog) but never speaks HTTP/2.
    let silent = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let target = format!("127.0.0.1:{}", silent.local_addr().unwrap().port());
    let policy = PushOptions {
        connect_timeout: Duration::from_millis(300),
        attempt_timeout: Some(Duration::from_millis(500)),
        ..quick(2)
    };
    let started = Instant::now();
    let err = push::push_checkpoint(&target, ADMIN, &fixture_checkpoint(), "v1", &policy).await.unwrap_err();
    let e = err.downcast_ref::<PushError>().unwrap();
    assert_eq!((e.attempts, e.retryable), (2, true), "{err}");
    assert!(started.elapsed() < Duration::from_secs(10), "{:?}", started.elapsed());
    drop(silent);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn push_checkpoint_speaks_tls_and_waits_for_a_server_that_is_still_starting() {
    let dir = tempfile::tempdir().unwrap();
    let (cert_path, key_path, cert_pem) = common::server::self_signed_cert(dir.path());
    let token_file = dir.path().join("admin-token");
    std::fs::write(&token_file, ADMIN).unwrap();
    let store = dir.path().join("store");
    let (mut child, grpc_port) = common::server::spawn_serve(
        &fixture_checkpoint(),
        &[
            "--tls-cert",
            cert_path.to_str().unwrap(),
            "--tls-key",
            key_path.to_str().unwrap(),
            "--admin-token-file",
            token_file.to_str().unwrap(),
            "--checkpoint-store",
            store.to_str().unwrap(),
        ],
    );
    let v2 = shifted(0.5);
    // Pushed right away: refused connections and UNAVAILABLE (loading) are retried until it serves.
    let quick_200 = quick(200);
    let options = PushOptions {
        tls_ca_pem: Some(cert_pem.into_bytes()),
        tls_domain: Some("localhost".into()),
        retry: RetryPolicy { max_backoff: Duration::from_millis(200), ..quick_200.retry.clone() },
        ..quick_200
    };
    let target = format!("https://127.0.0.1:{grpc_port}");
    let pushed = push::push_checkpoint(&target, ADMIN, v2.path(), "over-tls", &options).await;
    let plaintext =
        push::push_checkpoint(&format!("127.0.0.1:{grpc_port}"), ADMIN, v2.path(), "plain", &quick(1)).await;
    let _ = child.kill();
    let _ = child.wait();
    let receipt = pushed.unwrap();
    assert!(receipt.activated, "{receipt:?}");
    assert!(plaintext.is_err(), "a plaintext client cannot push to a TLS server");
}

/// `seeq checkpoints ...` against `t`'s server with `token_file`: (success, stdout, stderr).
fn checkpoints_cli(t: &Admin, token_file: &Path, args: &[&str]) -> (bool, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_seeq"))
        .arg("checkpoints")
        .args(args)
        .args(["--server", &format!("127.0.0.1:{}", t.server.grpc_port)])
        .arg("--admin-token-file")
        .arg(token_file)
        .output()
        .expect("seeq checkpoints runs");
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    (out.status.success(), text(&out.stdout), text(&out.stderr))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_checkpoints_command_lists_activates_a_staged_push_and_rolls_it_back() {
    let t = Admin::start(&[]).await;
    let token = t._dir.path().join("admin-token");
    let staged = PushOptions { stage_only: true, ..quick(1) };
    let target = format!("127.0.0.1:{}", t.server.grpc_port);
    let receipt = push::push_checkpoint(&target, ADMIN, shifted(0.25).path(), "step-1", &staged).await.unwrap();
    assert!(!receipt.activated);
    assert_eq!(t.scored().await.1, "checkpoint", "a staged push does not serve");

    let (ok, out, err) = checkpoints_cli(&t, &token, &["list", "--json"]);
    assert!(ok, "{err}");
    let listed: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(listed["active_version"], "checkpoint");
    let step1 = listed["checkpoints"].as_array().unwrap().iter().find(|c| c["version"] == "step-1").unwrap();
    assert_eq!((step1["active"].as_bool(), step1["stored"].as_bool()), (Some(false), Some(true)));
    assert_eq!(step1["sha256"], receipt.sha256.as_str());
    let (ok, table, _) = checkpoints_cli(&t, &token, &["list"]);
    assert!(ok);
    let row = |version: &str| table.lines().find(|l| l.starts_with(version)).map(|l| l.split_whitespace().nth(1));
    assert_eq!((row("step-1"), row("checkpoint")), (Some(Some("staged")), Some(Some("serving"))), "{table}");

    let (ok, out, err) = checkpoints_cli(&t, &token, &["activate", "step-1"]);
    assert!(ok, "{err}");
    assert_eq!(out.trim(), "serving step-1 (was checkpoint)");
    assert_eq!(t.scored().await.1, "step-1");

    let (ok, out, err) = checkpoints_cli(&t, &token, &["rollback"]);
    assert!(ok, "{err}");
    assert_eq!(out.trim(), "rolled back: serving checkpoint (was step-1)");
    assert_eq!(t.scored().await.1, "checkpoint");

    let (ok, _, err) = checkpoints_cli(&t, &token, &["activate", "step-9"]);
    assert!(!ok);
    assert!(err.contains("NotFound") && err.contains("seeq checkpoints list"), "{err}");
    let wrong = t._dir.path().join("wrong-token");
    std::fs::write(&wrong, "not-the-admin-token-at-all\n").unwrap();
    let (ok, _, err) = checkpoints_cli(&t, &wrong, &["list"]);
    assert!(!ok);
    assert!(err.contains("PermissionDenied") && err.contains("--admin-token-file"), "{err}");
}
