"""seeq-steer-proxy end to end: the real openpi-client as the robot, the tests' own openpi policy server
behind the proxy, and a real critic server."""

from __future__ import annotations

import contextlib
import os
import pathlib
import shutil
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
from fake_policy import PolicyServer, RandomPolicy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from seeq_server import free_port

from seeq_client import CriticClient, chunkwise_delta

EMBODIMENT = "aloha_eef"
DELTA = "eef_chunk_delta"  # RandomPolicy's small random actions stand for chunk-wise deltas


def proxy_exe() -> str:
    exe = shutil.which("seeq-steer-proxy", path=os.path.dirname(sys.executable))
    assert exe, "the seeq-steer-proxy console script is not installed next to this Python: pip install ./clients/python"
    return exe


@contextlib.contextmanager
def steer_proxy(policy_uri: str, critic: str, tmp_path: pathlib.Path, *extra: str, action_space: str | None = DELTA):
    """Runs the installed console script on a free loopback port until /healthz answers."""
    if action_space is not None:
        extra = ("--action-space", action_space, *extra)
    for _ in range(5):
        port = free_port()
        log = tmp_path / f"proxy-{port}.log"
        with open(log, "wb") as out:
            proc = subprocess.Popen(
                [proxy_exe(), "--policy", policy_uri, "--critic", critic, "--port", str(port), "--host", "127.0.0.1",
                 "--embodiment", EMBODIMENT, *extra],
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        try:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and proc.poll() is None:
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1) as r:
                        if r.status == 200:
                            break
                except OSError:
                    time.sleep(0.05)
            if proc.poll() is not None:
                continue  # its port was taken: try another
            proc.port, proc.log = port, log  # type: ignore[attr-defined]
            yield proc
            return
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    raise RuntimeError(f"seeq-steer-proxy did not start:\n{log.read_text()}")


@pytest.fixture()
def policy_server():
    with PolicyServer(RandomPolicy(horizon=8)) as s:
        yield s


def robot_obs(fx, name: str = "c_decode") -> dict:
    return {"image": fx.images(name), "state": np.zeros(14, np.float32), "prompt": fx.cases[name]["task"]}


def test_healthz_and_metadata(server, policy_server, tmp_path) -> None:
    with steer_proxy(policy_server.uri, server.target, tmp_path, "--num-candidates", "3") as proxy:
        with urllib.request.urlopen(f"http://127.0.0.1:{proxy.port}/healthz", timeout=5) as r:
            assert (r.status, r.read()) == (200, b"OK\n")
        robot = WebsocketClientPolicy("127.0.0.1", proxy.port)
        meta = robot.get_server_metadata()
        assert meta["policy"] == "random" and meta["action_horizon"] == 8  # the policy server's own metadata
        seeq = meta["seeq"]
        assert (seeq["num_candidates"], seeq["decode_every"], seeq["embodiment"]) == (3, 4, EMBODIMENT)
        assert seeq["action_space"] == DELTA
        assert seeq["model_version"] == "checkpoint"


def test_an_unchanged_openpi_client_gets_the_best_of_n(server, policy_server, fx, tmp_path) -> None:
    name = "c_decode"
    with steer_proxy(policy_server.uri, server.target, tmp_path, "--num-candidates", "4") as proxy:
        robot = WebsocketClientPolicy("127.0.0.1", proxy.port)
        replies = [robot.infer(robot_obs(fx, name)) for _ in range(9)]
    policy = policy_server.policy
    assert policy.calls == 9 * 4
    assert [r["subtask_decoded"] for r in replies] == [True, False, False, False, True, False, False, False, True]
    with CriticClient(server.target) as critic:
        for step, reply in enumerate(replies):
            chunks = np.stack(policy.returned[4 * step : 4 * step + 4])
            assert reply["actions"].shape == (8, 14) and reply["actions"].dtype == np.float32
            assert reply["q_values"].shape == (4,) and reply["q_values"].dtype == np.float32
            assert reply["predicted_subtask"] == fx.cases[name]["decoded_subtask_text"]
            direct = critic.score(fx.images(name), chunks, fx.cases[name]["task"],
                                  subtask=reply["predicted_subtask"], embodiment=EMBODIMENT)
            np.testing.assert_allclose(reply["q_values"], direct.q_values, atol=1e-5)
            np.testing.assert_array_equal(reply["actions"], chunks[direct.best_index])
            assert reply["call"] == 4 * step + direct.best_index + 1
            assert "infer_ms" in reply["server_timing"] and "infer_ms" in reply["policy_server_timing"]
    # The policy server saw the robot's observation as it was sent.
    seen = policy.observations[0]
    assert seen["prompt"] == fx.cases[name]["task"]
    np.testing.assert_array_equal(seen["image"]["base_0_rgb"], fx.images(name)["base_0_rgb"])


def test_the_critic_decodes_only_every_k_steps(server, policy_server, fx, tmp_path) -> None:
    tokens = lambda: server.metric("seeq_subtask_tokens_decoded_total")  # noqa: E731
    with steer_proxy(policy_server.uri, server.target, tmp_path, "--num-candidates", "2", "--decode-every", "3") as p:
        robot = WebsocketClientPolicy("127.0.0.1", p.port)
        before = tokens()
        robot.infer(robot_obs(fx))
        per_decode = tokens() - before
        assert per_decode > 0
        for _ in range(5):
            robot.infer(robot_obs(fx))
        assert tokens() - before == 2 * per_decode  # steps 1 and 4 of 6


def test_chw_images_under_alohas_camera_names(server, policy_server, fx, tmp_path) -> None:
    name = "a_all_cams_given"
    aliases = {"base_0_rgb": "cam_high", "left_wrist_0_rgb": "cam_left_wrist", "right_wrist_0_rgb": "cam_right_wrist"}
    chw = {aliases[c]: np.transpose(img, (2, 0, 1)).copy() for c, img in fx.images(name).items()}
    obs = {"images": chw, "state": np.zeros(14, np.float32), "prompt": fx.cases[name]["task"]}
    with steer_proxy(policy_server.uri, server.target, tmp_path, "--num-candidates", "3") as proxy:
        reply = WebsocketClientPolicy("127.0.0.1", proxy.port).infer(obs)
    chunks = np.stack(policy_server.policy.returned[:3])
    with CriticClient(server.target) as critic:
        direct = critic.score(fx.images(name), chunks, fx.cases[name]["task"], subtask=reply["predicted_subtask"],
                              embodiment=EMBODIMENT)
    np.testing.assert_allclose(reply["q_values"], direct.q_values, atol=1e-5)


def test_one_batched_policy_call_with_batch_key(server, policy_server, fx, tmp_path) -> None:
    args = ("--num-candidates", "5", "--batch-key", "num_samples")
    with steer_proxy(policy_server.uri, server.target, tmp_path, *args) as proxy:
        robot = WebsocketClientPolicy("127.0.0.1", proxy.port)
        reply = robot.infer(robot_obs(fx))
    assert policy_server.policy.calls == 1
    batch = policy_server.policy.returned[0]
    assert batch.shape == (5, 8, 14) and reply["q_values"].shape == (5,)
    assert any(np.array_equal(reply["actions"], c) for c in batch)


def test_robots_are_served_concurrently_each_with_its_own_subtask_cadence(server, policy_server, fx, tmp_path):
    results: dict[int, list] = {}

    def robot(i: int, port: int) -> None:
        client = WebsocketClientPolicy("127.0.0.1", port)
        results[i] = [client.infer(robot_obs(fx))["subtask_decoded"] for _ in range(5)]

    with steer_proxy(policy_server.uri, server.target, tmp_path, "--num-candidates", "2") as proxy:
        threads = [threading.Thread(target=robot, args=(i, proxy.port)) for i in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
    assert results == {i: [True, False, False, False, True] for i in range(3)}
    assert len(policy_server.headers) == 3  # one policy connection per robot


def test_policy_errors_reach_the_robot_as_openpi_reports_them(server, policy_server, fx, tmp_path) -> None:
    with steer_proxy(policy_server.uri, server.target, tmp_path) as proxy:
        robot = WebsocketClientPolicy("127.0.0.1", proxy.port)
        with pytest.raises(RuntimeError, match="Error in inference server") as e:
            robot.infer({**robot_obs(fx), "prompt": "explode"})
        assert "the policy exploded on purpose" in str(e.value)
        # The proxy keeps serving other robots.
        assert WebsocketClientPolicy("127.0.0.1", proxy.port).infer(robot_obs(fx))["actions"].shape == (8, 14)


def test_critic_errors_reach_the_robot_with_the_critics_message(server, policy_server, fx, tmp_path) -> None:
    with steer_proxy(policy_server.uri, server.target, tmp_path) as proxy:
        robot = WebsocketClientPolicy("127.0.0.1", proxy.port)
        with pytest.raises(RuntimeError) as e:
            robot.infer({**robot_obs(fx), "prompt": "x" * 127})
        text = str(e.value)
        assert "InvalidArgumentError" in text and "task: 129 tokens, the limit is 128" in text
        with pytest.raises(RuntimeError, match="no 'prompt'"):
            WebsocketClientPolicy("127.0.0.1", proxy.port).infer({"image": fx.images("c_decode")})


def test_an_unreachable_policy_server_closes_the_robots_connection(server, tmp_path) -> None:
    dead = f"ws://127.0.0.1:{free_port()}"
    with steer_proxy(dead, server.target, tmp_path) as proxy:
        with pytest.raises(Exception):
            WebsocketClientPolicy("127.0.0.1", proxy.port)
        assert "cannot reach the policy server" in proxy.log.read_text()


def test_bad_options_exit_non_zero_with_a_message(server, policy_server) -> None:
    run = lambda *a: subprocess.run([proxy_exe(), "--policy", policy_server.uri, "--critic", server.target,  # noqa
                                     "--port", str(free_port()), *a], capture_output=True, text=True, timeout=60)
    r = run("--action-space", DELTA, "--embodiment", "spot")
    assert r.returncode == 2 and "not one of the critic's" in r.stderr
    r = run("--action-space", DELTA)  # the fixture has two embodiments: the flag is required
    assert r.returncode == 2 and "pass --embodiment" in r.stderr
    r = run("--action-space", DELTA, "--embodiment", EMBODIMENT, "--num-candidates", "65")
    assert r.returncode == 2 and "exceeds the critic's limit" in r.stderr


def test_an_action_space_the_critic_cannot_score_exits_2_before_serving(server, policy_server) -> None:
    def run(*a: str) -> subprocess.CompletedProcess:
        argv = [proxy_exe(), "--policy", policy_server.uri, "--critic", server.target, "--port", str(free_port())]
        return subprocess.run([*argv, "--embodiment", EMBODIMENT, *a], capture_output=True, text=True, timeout=60)

    r = run("--action-space", "joint")
    assert r.returncode == 2, r.stderr
    assert (
        "seeq-steer-proxy: the policy's actions are joint positions; this critic scores eef_chunk_delta actions "
        "(chunk-wise EEF deltas, docs/method.md). Serve a policy that outputs EEF poses and pass action_space='eef_absolute' "
        "(seeq-steer-proxy --action-space eef_absolute), or use a critic trained on joint positions."
    ) in r.stderr
    r = run()
    assert r.returncode == 2 and "state the policy's action space" in r.stderr
    assert "'joint' (joint positions)" in r.stderr
    r = run("--action-space", "joints")
    assert r.returncode == 2 and "invalid choice: 'joints'" in r.stderr and "eef_absolute" in r.stderr
    r = run("--action-space", "joint", "--absolute-actions")
    assert r.returncode == 2 and "means action space 'eef_absolute', not 'joint'" in r.stderr
    assert "--action-space" in subprocess.run([proxy_exe(), "--help"], capture_output=True, text=True).stdout


@pytest.mark.parametrize("spelling", [("--action-space", "eef_absolute"), ("--absolute-actions",)], ids=" ".join)
def test_absolute_eef_actions_are_scored_as_chunk_deltas(server, policy_server, fx, tmp_path, spelling) -> None:
    name = "c_decode"
    obs = {**robot_obs(fx, name), "state": np.linspace(-0.5, 0.5, 14).astype(np.float32)}
    with steer_proxy(policy_server.uri, server.target, tmp_path, "--num-candidates", "3", *spelling,
                     action_space=None) as proxy:
        robot = WebsocketClientPolicy("127.0.0.1", proxy.port)
        assert robot.get_server_metadata()["seeq"]["action_space"] == "eef_absolute"
        reply = robot.infer(obs)
    chunks = np.stack(policy_server.policy.returned[:3])
    with CriticClient(server.target) as critic:
        direct = critic.score(fx.images(name), chunkwise_delta(chunks, obs["state"]), fx.cases[name]["task"],
                              subtask=reply["predicted_subtask"], embodiment=EMBODIMENT)
    np.testing.assert_allclose(reply["q_values"], direct.q_values, atol=1e-5)
    np.testing.assert_array_equal(reply["actions"], chunks[direct.best_index])  # the absolute chunk, as it came


def test_steered_policy_wraps_openpis_own_websocket_client(server, policy_server, fx) -> None:
    from seeq_client import SteeredPolicy

    with CriticClient(server.target) as critic:
        policy = WebsocketClientPolicy("127.0.0.1", policy_server.port)
        steered = SteeredPolicy(policy, critic, action_space=DELTA, num_candidates=3, embodiment=EMBODIMENT)
        assert steered.get_server_metadata()["policy"] == "random"
        replies = [steered.infer(robot_obs(fx)) for _ in range(5)]
    assert policy_server.policy.calls == 15
    assert [r["subtask_decoded"] for r in replies] == [True, False, False, False, True]
    assert all(r["actions"].shape == (8, 14) and r["q_values"].shape == (3,) for r in replies)
