"""CriticClient against a real `seeq serve` on loopback (the parity fixture checkpoint)."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import threading
import time

import numpy as np
import pytest
from PIL import Image
from seeq_server import CHECKPOINT, SeeqServer, free_port

from seeq_client import (
    CriticClient,
    CriticError,
    DeadlineExceededError,
    InvalidArgumentError,
    PermissionDeniedError,
    ResourceExhaustedError,
    RetryPolicy,
    UnauthenticatedError,
    UnavailableError,
)


def test_model_info_describes_the_fixture(critic: CriticClient) -> None:
    info = critic.model_info()
    assert info.camera_names == ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
    assert (info.action_dim, info.action_horizon, info.image_size, info.max_candidates) == (14, 8, 56, 64)
    assert info.embodiments == ("aloha_eef", "galaxea_r1")
    assert info.model_version == "checkpoint" and not info.demo
    assert info.action_space.kind == "eef_chunk_delta"
    arm = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
    assert info.action_space.dimension_names == tuple(f"{side}_{d}" for side in ("left", "right") for d in arm)


def test_without_an_embodiment_score_uses_the_critics_only_one_or_names_the_choices(critic, fx, tmp_path) -> None:
    name = "a_all_cams_given"
    case = fx.cases[name]
    args = (fx.images(name), fx.candidates(name), case["task"])
    with pytest.raises(ValueError, match=r"several, \['aloha_eef', 'galaxea_r1'\]"):
        critic.score(*args, subtask=case["subtask"])
    # The same checkpoint with one embodiment's statistics only.
    single = tmp_path / "checkpoint"
    shutil.copytree(CHECKPOINT, single)
    stats = json.loads((single / "norm_stats.json").read_text())
    (single / "norm_stats.json").write_text(json.dumps({"aloha_eef": stats["aloha_eef"]}))
    with SeeqServer(checkpoint=single) as s, CriticClient(s.target) as c:
        got = c.score(*args, subtask=case["subtask"], valid_steps=case["valid_steps"])
    np.testing.assert_allclose(got.q_values, fx.q_values(name), atol=1e-4)


def test_scores_match_the_parity_fixture_for_every_case(critic: CriticClient, fx) -> None:
    for name, case in fx.cases.items():
        result = critic.score(
            fx.images(name),
            fx.candidates(name),
            case["task"],
            subtask=case["subtask"],
            embodiment=case["embodiment"],
            valid_steps=case["valid_steps"],
            normalized=case["normalized"],
            robot_id="pytest",
        )
        assert result.q_values.dtype == np.float32
        np.testing.assert_allclose(result.q_values, fx.q_values(name), atol=1e-4, err_msg=name)
        assert result.best_index == int(np.argmax(result.q_values))
        if case["subtask"] is None:
            assert result.subtask_decoded and result.subtask == case["decoded_subtask_text"]
        else:
            assert not result.subtask_decoded and result.subtask == case["subtask"]


def test_decode_subtask_matches_the_fixture(critic: CriticClient, fx) -> None:
    for name in ("c_decode", "d_decode_long"):
        case = fx.cases[name]
        decoded = critic.decode_subtask(fx.images(name), case["task"], embodiment=case["embodiment"])
        assert decoded.subtask == case["decoded_subtask_text"]
        assert decoded.model_version == "checkpoint"


def test_images_may_go_raw_jpeg_png_or_as_encoded_bytes(critic: CriticClient, fx) -> None:
    name = "a_all_cams_given"
    case = fx.cases[name]
    kw = dict(subtask=case["subtask"], embodiment=case["embodiment"], valid_steps=case["valid_steps"])
    raw = critic.score(fx.images(name), fx.candidates(name), case["task"], **kw)
    png = critic.score(fx.images(name), fx.candidates(name), case["task"], image_format="png", **kw)
    np.testing.assert_allclose(png.q_values, raw.q_values, atol=1e-5)  # PNG is lossless
    jpeg = critic.score(fx.images(name), fx.candidates(name), case["task"], image_format="jpeg", **kw)
    assert jpeg.q_values.shape == (3,) and np.all(np.isfinite(jpeg.q_values))
    files = {}
    for camera, image in fx.images(name).items():
        buf = io.BytesIO()
        Image.fromarray(image).save(buf, format="PNG")
        files[camera] = buf.getvalue()
    encoded = critic.score(files, fx.candidates(name), case["task"], **kw)
    np.testing.assert_allclose(encoded.q_values, raw.q_values, atol=1e-5)


def test_candidates_may_be_nested_lists_or_float64(critic: CriticClient, fx) -> None:
    name = "a_all_cams_given"
    case = fx.cases[name]
    kw = dict(subtask=case["subtask"], embodiment=case["embodiment"], valid_steps=case["valid_steps"])
    want = critic.score(fx.images(name), fx.candidates(name), case["task"], **kw).q_values
    as_list = critic.score(fx.images(name), fx.candidates(name).tolist(), case["task"], **kw).q_values
    as_f64 = critic.score(fx.images(name), fx.candidates(name).astype(np.float64), case["task"], **kw).q_values
    np.testing.assert_array_equal(as_list, want)
    np.testing.assert_array_equal(as_f64, want)


def test_local_shape_errors_are_value_errors(critic: CriticClient, fx) -> None:
    name = "a_all_cams_given"
    with pytest.raises(ValueError, match="N x H x D"):
        critic.score(fx.images(name), fx.candidates(name)[0], "task")
    with pytest.raises(ValueError, match="HxWx3"):
        critic.score({"base_0_rgb": np.zeros((3, 56, 56), np.uint8)}, fx.candidates(name), "task")
    with pytest.raises(ValueError, match="uint8"):
        critic.score({"base_0_rgb": np.zeros((56, 56, 3), np.float32)}, fx.candidates(name), "task")


BAD_INPUTS = [
    # (what the server must say, mutation of (images, candidates, kwargs))
    ("dims must be 14", lambda im, c, kw: (im, c[:, :, :13], kw)),
    ("steps must be in 1..=8", lambda im, c, kw: (im, np.concatenate([c, c[:, :1]], axis=1), kw)),
    ("count must be in 1..=64", lambda im, c, kw: (im, np.zeros((65, 8, 14), np.float32), kw)),
    ("must be finite", lambda im, c, kw: (im, np.where(np.arange(c.size).reshape(c.shape) == 5, np.nan, c), kw)),
    ("valid_steps: must be in 1..=8", lambda im, c, kw: (im, c, {**kw, "valid_steps": 0})),
    ('unknown camera "top"', lambda im, c, kw: ({"top": im["base_0_rgb"]}, c, kw)),
    ('unknown embodiment "spot"', lambda im, c, kw: (im, c, {**kw, "embodiment": "spot"})),
    ("task: must not be empty", lambda im, c, kw: (im, c, {**kw, "task": " "})),
    ("task: 129 tokens, the limit is 128", lambda im, c, kw: (im, c, {**kw, "task": "x" * 127})),
    ("unrecognised image header", lambda im, c, kw: ({"base_0_rgb": b"\x01\x02\x03"}, c, kw)),
]


@pytest.mark.parametrize("expect,mutate", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_inputs_raise_invalid_argument_with_the_servers_message(critic: CriticClient, fx, expect, mutate) -> None:
    name = "a_all_cams_given"
    case = fx.cases[name]
    kw = dict(task=case["task"], subtask=case["subtask"], embodiment=case["embodiment"])
    images, candidates, kw = mutate(fx.images(name), fx.candidates(name), kw)
    with pytest.raises(InvalidArgumentError) as info:
        critic.score(images, candidates, **kw)
    assert expect in info.value.message
    assert info.value.code.name == "INVALID_ARGUMENT"
    assert str(info.value).startswith("INVALID_ARGUMENT: ")


def test_bearer_tokens(fx) -> None:
    name = "a_all_cams_given"
    case = fx.cases[name]
    args = (fx.images(name), fx.candidates(name), case["task"])
    kw = dict(subtask=case["subtask"], embodiment=case["embodiment"])
    with SeeqServer(env={"SEEQ_ROBOT_TOKENS": "robot-1-secret,robot-2-secret"}) as s:
        with CriticClient(s.target) as c:
            with pytest.raises(UnauthenticatedError) as e:
                c.score(*args, **kw)
            assert e.value.message
        with CriticClient(s.target, token="nope") as c:
            with pytest.raises(PermissionDeniedError):
                c.score(*args, **kw)
        with CriticClient(s.target, token="robot-2-secret") as c:
            assert c.score(*args, **kw).q_values.shape == (3,)


def test_tls_with_a_trusted_certificate(fx, tmp_path) -> None:
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert)]
        + ["-days", "1", "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost"],
        check=True,
        capture_output=True,
    )
    ca = cert.read_bytes()
    name = "a_all_cams_given"
    case = fx.cases[name]
    with SeeqServer(args=["--tls-cert", str(cert), "--tls-key", str(key)], tls_ca=ca) as s:
        with CriticClient(s.target, root_certificates=ca, tls_server_name="localhost") as c:
            r = c.score(fx.images(name), fx.candidates(name), case["task"], subtask=case["subtask"],
                        embodiment=case["embodiment"], valid_steps=case["valid_steps"])
            np.testing.assert_allclose(r.q_values, fx.q_values(name), atol=1e-4)
        # A plaintext client cannot talk to it; that failure is UNAVAILABLE, retried, then raised.
        with CriticClient(s.target, timeout=3, retries=1) as c:
            with pytest.raises(UnavailableError):
                c.model_info()


def test_a_short_deadline_raises_deadline_exceeded(fx) -> None:
    name = "a_all_cams_given"
    case = fx.cases[name]
    with SeeqServer(args=["--max-batch-delay-ms", "400"]) as s, CriticClient(s.target) as c:
        with pytest.raises(DeadlineExceededError):
            c.score(fx.images(name), fx.candidates(name), case["task"], subtask=case["subtask"],
                    embodiment=case["embodiment"], timeout=0.1)
        # The client's default deadline applies when the call names none.
        with CriticClient(s.target, timeout=0.1) as short:
            with pytest.raises(DeadlineExceededError):
                short.score(fx.images(name), fx.candidates(name), case["task"], subtask=case["subtask"],
                            embodiment=case["embodiment"])
        r = c.score(fx.images(name), fx.candidates(name), case["task"], subtask=case["subtask"],
                    embodiment=case["embodiment"], timeout=10)
        assert r.q_values.shape == (3,)


def test_a_full_queue_raises_resource_exhausted_and_is_not_retried(fx) -> None:
    name = "e_long_task_one_token"
    case = fx.cases[name]
    args = ["--max-queue", "2", "--max-batch-size", "1", "--max-batch-delay-ms", "0"]
    with SeeqServer(args=args) as s, CriticClient(s.target, timeout=60, retries=5) as c:
        outcomes: list[object] = []
        lock = threading.Lock()

        def call() -> None:
            try:
                c.score(fx.images(name), fx.candidates(name), case["task"], subtask=case["subtask"],
                        embodiment=case["embodiment"])
                out: object = "ok"
            except CriticError as exc:
                out = exc
            with lock:
                outcomes.append(out)

        threads = [threading.Thread(target=call) for _ in range(48)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        exhausted = [o for o in outcomes if isinstance(o, ResourceExhaustedError)]
        others = [o for o in outcomes if o != "ok" and not isinstance(o, ResourceExhaustedError)]
        assert len(outcomes) == 48 and not others, others
        assert exhausted and "queue is full" in exhausted[0].message
        assert "ok" in outcomes
        # One try per robot: the server counted exactly the rejections the robots saw.
        assert s.metric("seeq_requests_total", 'reason="queue_full"') == len(exhausted)


def test_unreachable_server_is_unavailable_after_retries_with_backoff() -> None:
    port = free_port()  # nothing listens there
    policy = RetryPolicy(retries=3, initial_backoff=0.2, max_backoff=1.0, jitter=0.0)
    with CriticClient(f"127.0.0.1:{port}", retries=policy, timeout=30) as c:
        start = time.monotonic()
        with pytest.raises(UnavailableError):
            c.model_info()
        elapsed = time.monotonic() - start
    assert elapsed >= 0.2 + 0.4 + 0.8 - 0.05, f"backoff 0.2+0.4+0.8 s expected, took {elapsed:.2f} s"
    assert elapsed < 10
    with CriticClient(f"127.0.0.1:{port}", retries=0, timeout=30) as c:
        start = time.monotonic()
        with pytest.raises(UnavailableError):
            c.model_info()
        assert time.monotonic() - start < 1.5


def test_retries_ride_out_a_server_that_starts_late(fx) -> None:
    port = free_port()
    policy = RetryPolicy(retries=40, initial_backoff=0.1, max_backoff=0.3)
    result: dict[str, object] = {}
    with CriticClient(f"127.0.0.1:{port}", retries=policy, timeout=30) as c:
        t = threading.Thread(target=lambda: result.setdefault("info", c.model_info()))
        t.start()
        time.sleep(1.0)
        assert t.is_alive(), "the call should still be retrying"
        with SeeqServer(grpc_port=port):
            t.join(timeout=30)
            assert result["info"].action_dim == 14
