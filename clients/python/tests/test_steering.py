"""SteeredPolicy's logic with a scripted critic, and against the real critic."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from fake_policy import RandomPolicy

from seeq_client import ActionSpace, CriticClient, ModelInfo, ScoreResult, SteeredPolicy, chunkwise_delta
from seeq_client.steering import _euler_xyz_to_matrix, to_hwc_uint8

INFO = ModelInfo(
    model_version="scripted",
    camera_names=("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"),
    action_dim=14,
    action_horizon=8,
    max_candidates=64,
    embodiments=("aloha_eef",),
    demo=False,
    image_size=56,
    max_subtask_tokens=16,
    action_space=ActionSpace("eef_chunk_delta", ("left_x", "...", "right_gripper")),
)
DELTA = "eef_chunk_delta"  # RandomPolicy's small random actions stand for chunk-wise deltas


class ScriptedCritic:
    """Scores a chunk by its first value; decodes the subtask "decoded-<n>" when none is given."""

    target = "scripted"

    def __init__(self, info: ModelInfo = INFO) -> None:
        self.info = info
        self.calls: list[dict] = []
        self.decodes = 0

    def model_info(self) -> ModelInfo:
        return self.info

    def score(self, images, candidates, task, **kw) -> ScoreResult:
        candidates = np.asarray(candidates)
        self.calls.append({"images": images, "candidates": candidates, "task": task, **kw})
        q = candidates[:, 0, 0].astype(np.float32)
        subtask = kw.get("subtask")
        decoded = subtask is None
        if decoded:
            self.decodes += 1
            subtask = f"decoded-{self.decodes}"
        return ScoreResult(q, int(np.argmax(q)), subtask, decoded, "scripted")


def obs(prompt: str = "fold the towel", **extra) -> dict:
    image = np.zeros((56, 56, 3), np.uint8)
    return {"image": {"base_0_rgb": image}, "prompt": prompt, "state": np.zeros(14, np.float32), **extra}


def test_best_of_n_returns_the_highest_scoring_chunk_and_its_reply() -> None:
    policy, critic = RandomPolicy(), ScriptedCritic()
    steered = SteeredPolicy(policy, critic, action_space=DELTA, num_candidates=5, embodiment="aloha_eef")
    reply = steered.infer(obs())
    assert policy.calls == 5
    chunks = np.stack(policy.returned)
    best = int(np.argmax(chunks[:, 0, 0]))
    np.testing.assert_array_equal(reply["actions"], chunks[best])
    assert reply["call"] == best + 1  # the rest of the reply is the best chunk's own
    np.testing.assert_array_equal(reply["q_values"], chunks[:, 0, 0])
    assert reply["q_values"].dtype == np.float32
    assert reply["predicted_subtask"] == "decoded-1" and reply["subtask_decoded"] is True
    assert set(reply["seeq_timing"]) == {"policy_ms", "critic_ms"}
    assert critic.calls[0]["embodiment"] == "aloha_eef"


@pytest.mark.parametrize("every,decoding_calls", [(4, [0, 4, 8]), (1, list(range(10))), (3, [0, 3, 6, 9])])
def test_the_subtask_is_decoded_every_k_calls_and_reused_in_between(every, decoding_calls) -> None:
    critic = ScriptedCritic()
    steered = SteeredPolicy(RandomPolicy(), critic, action_space=DELTA, num_candidates=2, decode_every=every)
    replies = [steered.infer(obs()) for _ in range(10)]
    sent = [c["subtask"] for c in critic.calls]
    assert [i for i, s in enumerate(sent) if s is None] == decoding_calls
    for i, reply in enumerate(replies):
        n = sum(1 for d in decoding_calls if d <= i)
        assert reply["predicted_subtask"] == f"decoded-{n}"
        assert reply["subtask_decoded"] == (i in decoding_calls)
        if i not in decoding_calls:
            assert sent[i] == f"decoded-{n}"


def test_an_empty_decoded_subtask_is_never_sent_back() -> None:
    class Mute(ScriptedCritic):
        def score(self, images, candidates, task, **kw):
            r = super().score(images, candidates, task, **kw)
            return ScoreResult(r.q_values, r.best_index, "", r.subtask_decoded, r.model_version)

    critic = Mute()
    steered = SteeredPolicy(RandomPolicy(), critic, action_space=DELTA, num_candidates=2)
    for _ in range(3):
        assert steered.infer(obs())["predicted_subtask"] == ""
    assert [c["subtask"] for c in critic.calls] == [None, None, None]


def test_a_new_prompt_or_reset_decodes_at_once() -> None:
    critic = ScriptedCritic()
    steered = SteeredPolicy(RandomPolicy(), critic, action_space=DELTA, num_candidates=2)
    steered.infer(obs("a"))
    steered.infer(obs("a"))
    steered.infer(obs("b"))
    steered.infer(obs("b"))
    steered.reset()
    steered.infer(obs("b"))
    assert [c["subtask"] is None for c in critic.calls] == [True, False, True, False, True]


def test_the_default_cadence_is_four() -> None:
    steered = SteeredPolicy(RandomPolicy(), ScriptedCritic(), action_space=DELTA)
    assert (steered.decode_every, steered.num_candidates) == (4, 8)


def test_one_batched_call_with_batch_key() -> None:
    policy = RandomPolicy()
    steered = SteeredPolicy(policy, ScriptedCritic(), action_space=DELTA, num_candidates=6, batch_key="num_samples")
    reply = steered.infer(obs())
    assert policy.calls == 1 and policy.observations[0]["num_samples"] == 6
    batch = policy.returned[0]
    assert batch.shape == (6, 8, 14)
    np.testing.assert_array_equal(reply["actions"], batch[int(np.argmax(batch[:, 0, 0]))])
    assert reply["q_values"].shape == (6,)


def test_a_policy_that_returns_a_batch_by_itself_is_called_once() -> None:
    class Batched:
        calls = 0

        def infer(self, o):
            Batched.calls += 1
            return {"actions": np.random.default_rng(0).normal(size=(3, 8, 14)).astype(np.float32)}

    reply = SteeredPolicy(Batched(), ScriptedCritic(), action_space=DELTA, num_candidates=8).infer(obs())
    assert Batched.calls == 1 and reply["q_values"].shape == (3,) and reply["actions"].shape == (8, 14)


def test_chunks_longer_than_the_critics_horizon_are_scored_on_their_leading_steps() -> None:
    critic = ScriptedCritic()
    steered = SteeredPolicy(RandomPolicy(horizon=10), critic, action_space=DELTA, num_candidates=2, valid_steps=9)
    reply = steered.infer(obs())
    assert critic.calls[0]["candidates"].shape == (2, 8, 14)
    assert critic.calls[0]["valid_steps"] == 8
    assert reply["actions"].shape == (10, 14)  # the robot still gets the whole chunk


def test_wrong_action_width_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="7 values per step; the critic expects 14"):
        SteeredPolicy(RandomPolicy(dim=7), ScriptedCritic(), action_space=DELTA, num_candidates=2).infer(obs())


def test_options_are_checked_against_the_critic() -> None:
    with pytest.raises(ValueError, match="exceeds the critic's limit 64"):
        SteeredPolicy(RandomPolicy(), ScriptedCritic(), action_space=DELTA, num_candidates=65)
    with pytest.raises(ValueError, match="not one of the critic's"):
        SteeredPolicy(RandomPolicy(), ScriptedCritic(), action_space=DELTA, embodiment="spot")
    with pytest.raises(ValueError, match="decode_every"):
        SteeredPolicy(RandomPolicy(), ScriptedCritic(), action_space=DELTA, decode_every=0)
    with pytest.raises(ValueError, match="no 'prompt'"):
        SteeredPolicy(RandomPolicy(), ScriptedCritic(), action_space=DELTA).infer({"image": {}})


def test_openpi_images_map_onto_the_critics_cameras() -> None:
    critic = ScriptedCritic()
    camera_map = {"wrist": "left_wrist_0_rgb"}
    steered = SteeredPolicy(RandomPolicy(), critic, action_space=DELTA, num_candidates=1, camera_map=camera_map)
    rng = np.random.default_rng(0)
    hwc = rng.integers(0, 256, (56, 56, 3), dtype=np.uint8)
    o = {
        "images": {  # openpi's ALOHA clients use "images" and CHW
            "base_0_rgb": np.transpose(hwc, (2, 0, 1)),
            "wrist": hwc.astype(np.float32) / 255.0,
            "cam_unknown": hwc,
        },
        "prompt": "x",
    }
    steered.infer(o)
    sent = critic.calls[0]["images"]
    assert set(sent) == {"base_0_rgb", "left_wrist_0_rgb"}
    np.testing.assert_array_equal(sent["base_0_rgb"], hwc)
    assert sent["left_wrist_0_rgb"].dtype == np.uint8
    assert np.abs(sent["left_wrist_0_rgb"].astype(int) - hwc).max() <= 1


def test_the_default_camera_map_knows_alohas_names() -> None:
    critic = ScriptedCritic()
    image = np.zeros((3, 224, 224), np.uint8)
    o = {"images": {"cam_high": image, "cam_left_wrist": image, "cam_right_wrist": image}, "prompt": "x"}
    SteeredPolicy(RandomPolicy(), critic, action_space=DELTA, num_candidates=1).infer(o)
    assert set(critic.calls[0]["images"]) == {"base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"}
    assert critic.calls[0]["images"]["base_0_rgb"].shape == (224, 224, 3)


def test_to_hwc_uint8_refuses_what_is_not_an_image() -> None:
    with pytest.raises(ValueError, match="HxWx3 or 3xHxW"):
        to_hwc_uint8("cam", np.zeros((4, 5), np.uint8))
    with pytest.raises(ValueError, match="uint8 or float"):
        to_hwc_uint8("cam", np.zeros((5, 5, 3), np.int32))
    assert to_hwc_uint8("cam", np.zeros((1, 5, 6, 3), np.uint8)).shape == (5, 6, 3)


def test_chunkwise_delta_follows_spec_section_3() -> None:
    rng = np.random.default_rng(3)
    state = rng.uniform(-1, 1, 14)
    actions = rng.uniform(-1, 1, (2, 5, 14))
    delta = chunkwise_delta(actions, state)
    assert delta.dtype == np.float32 and delta.shape == actions.shape
    np.testing.assert_allclose(delta[..., 0:3], actions[..., 0:3] - state[0:3], atol=1e-6)
    np.testing.assert_allclose(delta[..., 7:10], actions[..., 7:10] - state[7:10], atol=1e-6)
    np.testing.assert_allclose(delta[..., [6, 13]], actions[..., [6, 13]], atol=1e-6)  # grippers absolute
    for rot in (slice(3, 6), slice(10, 13)):
        # R(delta) . R(s) == R(a)
        composed = _euler_xyz_to_matrix(delta[..., rot].astype(np.float64)) @ _euler_xyz_to_matrix(state[rot])
        np.testing.assert_allclose(composed, _euler_xyz_to_matrix(actions[..., rot]), atol=1e-5)
    # Acting the current state is no motion at all.
    still = chunkwise_delta(np.tile(state, (1, 3, 1)), state)
    np.testing.assert_allclose(still[..., [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]], 0.0, atol=1e-6)
    # A pure yaw about z: the delta is the yaw difference.
    s, a = np.zeros(14), np.zeros((1, 1, 14))
    s[5], a[0, 0, 5] = 0.5, 0.7
    assert chunkwise_delta(a, s)[0, 0, 5] == pytest.approx(0.2, abs=1e-6)


@pytest.mark.parametrize("spelling", [{"action_space": "eef_absolute"}, {"absolute_actions": True}])
def test_absolute_actions_are_scored_as_deltas_but_returned_as_they_came(spelling) -> None:
    critic = ScriptedCritic()
    steered = SteeredPolicy(RandomPolicy(), critic, num_candidates=2, **spelling)
    assert steered.action_space == "eef_absolute"
    o = obs()
    o["state"] = np.full(14, 0.1, np.float32)
    reply = steered.infer(o)
    policy_chunks = np.stack(steered.policy.returned)
    np.testing.assert_allclose(critic.calls[0]["candidates"], chunkwise_delta(policy_chunks, o["state"]), atol=1e-6)
    assert any(np.array_equal(reply["actions"], c) for c in policy_chunks)
    with pytest.raises(ValueError, match="eef_absolute needs the observation's 'state'"):
        steered.infer({k: v for k, v in o.items() if k != "state"})


def test_chunk_deltas_pass_through_as_they_are() -> None:
    critic, policy = ScriptedCritic(), RandomPolicy()
    o = obs()
    o["state"] = np.full(14, 0.1, np.float32)  # not used: the actions are deltas already
    SteeredPolicy(policy, critic, action_space=DELTA, num_candidates=2).infer(o)
    np.testing.assert_array_equal(critic.calls[0]["candidates"], np.stack(policy.returned))


def with_kind(kind: str) -> ModelInfo:
    return dataclasses.replace(INFO, action_space=ActionSpace(kind, INFO.action_space.dimension_names))


REFUSED = [
    # (the policy's stated action space, the critic's kind, what the message must say)
    ({"action_space": "joint"}, "eef_chunk_delta",
     "the policy's actions are joint positions; this critic scores eef_chunk_delta actions (chunk-wise EEF deltas, "
     "docs/method.md). Serve a policy that outputs EEF poses and pass action_space='eef_absolute' (seeq-steer-proxy "
     "--action-space eef_absolute), or use a critic trained on joint positions."),
    ({}, "eef_chunk_delta", "state the policy's action space (action_space=..., --action-space): one of "
     "'eef_chunk_delta' (chunk-wise EEF deltas, docs/method.md), 'eef_absolute' (absolute EEF poses), 'joint' (joint "
     "positions)"),
    ({"action_space": "joints"}, "eef_chunk_delta", "action space 'joints' is not one of 'eef_chunk_delta' ("),
    ({"action_space": "joint", "absolute_actions": True}, "eef_chunk_delta",
     "absolute_actions (--absolute-actions) means action space 'eef_absolute', not 'joint'"),
    ({"action_space": DELTA}, "", "the critic does not report the action space it scores"),
    ({"action_space": "eef_absolute"}, "", "the critic does not report the action space it scores"),
    ({"action_space": "eef_absolute"}, "joint",
     "the policy's actions are absolute EEF poses; this critic scores joint actions (joint positions). Use a critic "
     "trained on absolute EEF poses."),
    ({"action_space": DELTA}, "ee_velocity", "this critic scores 'ee_velocity' actions. Use a critic trained on"),
]


@pytest.mark.parametrize("stated,kind,message", REFUSED, ids=[f"{s}-{k}" for s, k, _ in REFUSED])
def test_action_spaces_the_critic_cannot_score_are_refused_at_construction(stated, kind, message) -> None:
    critic = ScriptedCritic(with_kind(kind))
    with pytest.raises(ValueError) as e:
        SteeredPolicy(RandomPolicy(), critic, **stated)
    assert message in str(e.value)
    assert not critic.calls


def test_a_critic_of_another_action_space_gets_its_own_space_unconverted() -> None:
    critic = ScriptedCritic(with_kind("joint"))
    policy = RandomPolicy()
    SteeredPolicy(policy, critic, action_space="joint", num_candidates=2).infer(obs())
    np.testing.assert_array_equal(critic.calls[0]["candidates"], np.stack(policy.returned))


def test_the_embodiment_defaults_to_the_critics_only_one() -> None:
    critic = ScriptedCritic()
    steered = SteeredPolicy(RandomPolicy(), critic, action_space=DELTA, num_candidates=2)
    steered.infer(obs())
    assert steered.embodiment == "aloha_eef" and critic.calls[0]["embodiment"] == "aloha_eef"
    several = ScriptedCritic(dataclasses.replace(INFO, embodiments=("aloha_eef", "galaxea_r1")))
    with pytest.raises(ValueError, match=r"several, \['aloha_eef', 'galaxea_r1'\]; name one with embodiment="):
        SteeredPolicy(RandomPolicy(), several, action_space=DELTA)
    named = SteeredPolicy(RandomPolicy(), several, action_space=DELTA, embodiment="galaxea_r1")
    assert named.embodiment == "galaxea_r1"
    # Normalized actions need no embodiment's statistics.
    assert SteeredPolicy(RandomPolicy(), several, action_space=DELTA, normalized=True).embodiment == ""


def test_steering_with_the_real_critic(server, fx) -> None:
    name = "c_decode"
    case = fx.cases[name]
    policy = RandomPolicy()
    with CriticClient(server.target) as critic:
        steered = SteeredPolicy(policy, critic, action_space=DELTA, num_candidates=4, embodiment=case["embodiment"])
        o = {"image": fx.images(name), "prompt": case["task"]}
        first = steered.infer(o)
        second = steered.infer(o)
        chunks = np.stack(policy.returned[4:8])
        direct = critic.score(fx.images(name), chunks, case["task"], subtask=first["predicted_subtask"],
                              embodiment=case["embodiment"])
    assert first["predicted_subtask"] == case["decoded_subtask_text"] and first["subtask_decoded"]
    assert second["predicted_subtask"] == first["predicted_subtask"] and not second["subtask_decoded"]
    np.testing.assert_allclose(second["q_values"], direct.q_values, atol=1e-5)
    np.testing.assert_array_equal(second["actions"], chunks[direct.best_index])
