"""Best-of-N steering of any openpi-style policy (`infer(obs) -> {"actions": ...}`) with the SeeQ critic."""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from .client import CriticClient, ModelInfo, default_embodiment

log = logging.getLogger("seeq_client.steering")

# openpi's ALOHA clients name their cameras like this; the critic's names pass through as they are.
DEFAULT_CAMERA_ALIASES: dict[str, str] = {
    "cam_high": "base_0_rgb",
    "cam_left_wrist": "left_wrist_0_rgb",
    "cam_right_wrist": "right_wrist_0_rgb",
}


def to_hwc_uint8(name: str, image: Any) -> np.ndarray:
    """An openpi camera image as HxWx3 uint8: accepts HxWx3 or 3xHxW (CHW, as openpi's ALOHA clients send),
    a leading batch axis of 1, and float images in [0, 1]."""
    array = np.asarray(image)
    if array.ndim == 4 and array.shape[0] == 1:
        array = array[0]
    if array.ndim != 3:
        raise ValueError(f"image[{name}]: expected HxWx3 or 3xHxW, got shape {array.shape}")
    if array.shape[-1] != 3 and array.shape[0] == 3:
        array = np.transpose(array, (1, 2, 0))
    if array.shape[-1] != 3:
        raise ValueError(f"image[{name}]: expected HxWx3 or 3xHxW, got shape {array.shape}")
    if np.issubdtype(array.dtype, np.floating):
        array = (np.clip(array, 0.0, 1.0) * 255).astype(np.uint8)
    elif array.dtype != np.uint8:
        raise ValueError(f"image[{name}]: expected uint8 or float in [0, 1], got {array.dtype}")
    return np.ascontiguousarray(array)


def _euler_xyz_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """Extrinsic-xyz Euler angles [..., 3] to rotation matrices [..., 3, 3] (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    m = np.empty(rpy.shape[:-1] + (3, 3), dtype=np.float64)
    m[..., 0, 0] = cy * cp
    m[..., 0, 1] = cy * sp * sr - sy * cr
    m[..., 0, 2] = cy * sp * cr + sy * sr
    m[..., 1, 0] = sy * cp
    m[..., 1, 1] = sy * sp * sr + cy * cr
    m[..., 1, 2] = sy * sp * cr - cy * sr
    m[..., 2, 0] = -sp
    m[..., 2, 1] = cp * sr
    m[..., 2, 2] = cp * cr
    return m


def _matrix_to_euler_xyz(m: np.ndarray) -> np.ndarray:
    roll = np.arctan2(m[..., 2, 1], m[..., 2, 2])
    pitch = -np.arcsin(np.clip(m[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def chunkwise_delta(actions: np.ndarray, state: np.ndarray) -> np.ndarray:
    """Absolute 14-D bimanual EEF actions [..., 14] to the critic's chunk-wise deltas w.r.t. `state` [14]
    (docs/method.md): positions a - s, each rpy triple the extrinsic-xyz angles of R(a)·R(s)^-1, grippers absolute."""
    a = np.asarray(actions, dtype=np.float64)
    s = np.asarray(state, dtype=np.float64).reshape(-1)
    if a.shape[-1] != 14 or s.shape[0] < 14:
        raise ValueError(f"chunk-wise deltas need 14-D actions and state, got {a.shape[-1]} and {s.shape[0]}")
    out = a.copy()
    for pos, rot in ((slice(0, 3), slice(3, 6)), (slice(7, 10), slice(10, 13))):
        out[..., pos] = a[..., pos] - s[pos]
        rel = _euler_xyz_to_matrix(a[..., rot]) @ _euler_xyz_to_matrix(s[rot]).T
        out[..., rot] = _matrix_to_euler_xyz(rel)
    return out.astype(np.float32)


# The action spaces a policy may state, in the words of the messages. The critic says which one it scores
# (ModelInfo.action_space.kind); scoring actions of another space gives scores that are silently wrong.
ACTION_SPACES: dict[str, str] = {
    "eef_chunk_delta": "chunk-wise EEF deltas, docs/method.md",
    "eef_absolute": "absolute EEF poses",
    "joint": "joint positions",
}
# The conversions there are (from the policy's space to the critic's). Joint angles have none: their EEF
# poses need the robot's kinematics, which neither the policy server nor the critic knows.
_CONVERSIONS = {("eef_absolute", "eef_chunk_delta")}


def stated_action_space(action_space: str | None, absolute_actions: bool = False) -> str:
    """The policy's action space as stated: one of ACTION_SPACES, required. `absolute_actions` (the proxy's
    --absolute-actions) is the older spelling of "eef_absolute", kept as it is published."""
    if absolute_actions:
        if action_space not in (None, "eef_absolute"):
            raise ValueError(
                f"absolute_actions (--absolute-actions) means action space 'eef_absolute', not {action_space!r}"
            )
        return "eef_absolute"
    choices = ", ".join(f"{k!r} ({v})" for k, v in ACTION_SPACES.items())
    if action_space is None:
        raise ValueError(f"state the policy's action space (action_space=..., --action-space): one of {choices}")
    if action_space not in ACTION_SPACES:
        raise ValueError(f"action space {action_space!r} is not one of {choices}")
    return action_space


def check_action_space(action_space: str, critic_kind: str) -> None:
    """Accepts the policy's action space when the critic scores it (passed through) or there is a conversion
    to the one the critic scores; else a ValueError that says what to do."""
    if not critic_kind:
        raise ValueError(
            "the critic does not report the action space it scores (a server older than GetModelInfo's "
            "action_space): upgrade it, so that the policy's actions can be checked against it"
        )
    if action_space == critic_kind or (action_space, critic_kind) in _CONVERSIONS:
        return
    known = ACTION_SPACES.get(critic_kind)
    critic = f"{critic_kind} actions ({known})" if known else f"{critic_kind!r} actions"
    trained = f"a critic trained on {ACTION_SPACES[action_space]}"
    fix = f"Use {trained}"
    if critic_kind == "eef_chunk_delta":
        fix = (
            "Serve a policy that outputs EEF poses and pass action_space='eef_absolute' "
            f"(seeq-steer-proxy --action-space eef_absolute), or use {trained}"
        )
    raise ValueError(f"the policy's actions are {ACTION_SPACES[action_space]}; this critic scores {critic}. {fix}.")


class SteeredPolicy:
    """Wraps a policy with best-of-N steering by the critic.

    Each `infer(obs)`:
    1. gets `num_candidates` action chunks from the policy: N calls of `policy.infer(obs)`, or one call when
       the policy samples a batch: with `batch_key`, the call carries `obs[batch_key] = N` and must return
       N x H x D actions; a policy whose single reply already holds N x H x D actions is used as is;
    2. scores them with the critic; the subtask is decoded (on the scoring pass) every `decode_every` calls,
       and whenever the prompt changes, and reused in between (the paper's cadence: every 4 replans);
    3. returns the policy's reply for the best chunk, with `actions` the best chunk, plus `q_values` (float32,
       one per candidate), `predicted_subtask` and `subtask_decoded`.

    The observation follows openpi: `prompt` (the task), and camera images under `image` (or `images`), a dict
    camera name -> HxWx3 or 3xHxW uint8. Cameras are renamed by `camera_map` (default: openpi's ALOHA names
    to the critic's) and cameras the critic does not know are left out. Chunks longer than the critic's
    horizon are scored on their leading steps.

    `action_space` is required: what the policy's actions are (one of ACTION_SPACES). "eef_chunk_delta" is the
    critic's own and passes through; "eef_absolute" is scored as chunk-wise deltas w.r.t. `obs["state"]` (the
    robot still gets the absolute chunk; `absolute_actions=True` is the older spelling); anything the critic
    cannot score, e.g. openpi's stock ALOHA policies' "joint" actions, is refused here. `embodiment` defaults
    to the critic's only one.
    """

    def __init__(
        self,
        policy: Any,
        critic: CriticClient,
        *,
        action_space: str | None = None,
        embodiment: str = "",
        num_candidates: int = 8,
        decode_every: int = 4,
        batch_key: str | None = None,
        camera_map: Mapping[str, str] | None = None,
        valid_steps: int | None = None,
        normalized: bool = False,
        absolute_actions: bool = False,
        image_format: str = "raw",
        robot_id: str = "",
        default_prompt: str | None = None,
        model_info: ModelInfo | None = None,
        timeout: float | None = ...,  # type: ignore[assignment]
    ):
        if num_candidates < 1:
            raise ValueError("num_candidates must be at least 1")
        if decode_every < 1:
            raise ValueError("decode_every must be at least 1")
        self.policy = policy
        self.critic = critic
        self.info = model_info or critic.model_info()
        if num_candidates > self.info.max_candidates:
            raise ValueError(f"num_candidates {num_candidates} exceeds the critic's limit {self.info.max_candidates}")
        self.action_space = stated_action_space(action_space, absolute_actions)
        check_action_space(self.action_space, self.info.action_space.kind)
        # The one conversion there is: absolute EEF poses to the critic's chunk-wise deltas.
        self._to_chunk_delta = self.action_space != self.info.action_space.kind
        if embodiment and self.info.embodiments and embodiment not in self.info.embodiments:
            raise ValueError(f"embodiment {embodiment!r} is not one of the critic's {list(self.info.embodiments)}")
        if not embodiment and not normalized:
            embodiment = default_embodiment(self.info.embodiments)
        self.embodiment = embodiment
        self.num_candidates = num_candidates
        self.decode_every = decode_every
        self.batch_key = batch_key
        self.camera_map = dict(DEFAULT_CAMERA_ALIASES if camera_map is None else camera_map)
        self.valid_steps = valid_steps
        self.normalized = normalized
        self.image_format = image_format
        self.robot_id = robot_id
        self.default_prompt = default_prompt
        self.timeout = timeout
        self._subtask: str | None = None
        self._subtask_task: str | None = None
        self._since_decode = 0
        self._warned: set[str] = set()

    # -- openpi's policy interface -------------------------------------------------------------------------

    def infer(self, obs: dict) -> dict:
        task = obs.get("prompt", self.default_prompt)
        if isinstance(task, bytes):
            task = task.decode()
        if not task:
            raise ValueError("the observation has no 'prompt' (and no default prompt is set)")
        images = self.critic_images(obs)
        t0 = time.monotonic()
        actions, replies = self._sample(obs)
        t1 = time.monotonic()
        if actions.shape[-1] != self.info.action_dim:
            raise ValueError(
                f"the policy's actions have {actions.shape[-1]} values per step; the critic expects {self.info.action_dim}"
            )
        steps = min(actions.shape[1], self.info.action_horizon)
        scored = actions[:, :steps].astype(np.float32)
        if self._to_chunk_delta:
            if "state" not in obs:
                raise ValueError("action space eef_absolute needs the observation's 'state' (the robot's EEF pose)")
            scored = chunkwise_delta(scored, obs["state"])
        # An empty decoded subtask cannot be sent back (the critic refuses an empty one): decode again.
        decode = not self._subtask or self._since_decode >= self.decode_every or task != self._subtask_task
        result = self.critic.score(
            images,
            scored,
            task,
            subtask=None if decode else self._subtask,
            embodiment=self.embodiment,
            robot_id=self.robot_id,
            valid_steps=None if self.valid_steps is None else min(self.valid_steps, steps),
            normalized=self.normalized,
            image_format=self.image_format,
            timeout=self.timeout,
        )
        t2 = time.monotonic()
        if decode:
            self._subtask, self._subtask_task, self._since_decode = result.subtask, task, 0
        self._since_decode += 1
        best = result.best_index
        reply = dict(replies[best] if len(replies) == len(actions) else replies[0])
        reply["actions"] = np.asarray(actions[best])
        reply["q_values"] = result.q_values
        reply["predicted_subtask"] = result.subtask
        reply["subtask_decoded"] = bool(result.subtask_decoded)
        reply["seeq_timing"] = {"policy_ms": (t1 - t0) * 1000, "critic_ms": (t2 - t1) * 1000}
        return reply

    def reset(self) -> None:
        """A new episode: the next call decodes the subtask afresh."""
        self._subtask, self._subtask_task, self._since_decode = None, None, 0
        reset = getattr(self.policy, "reset", None)
        if callable(reset):
            reset()

    @property
    def metadata(self) -> dict:
        meta = getattr(self.policy, "metadata", None)
        if meta is None and callable(getattr(self.policy, "get_server_metadata", None)):
            meta = self.policy.get_server_metadata()
        return dict(meta or {})

    def get_server_metadata(self) -> dict:
        return self.metadata

    # -- helpers ---------------------------------------------------------------------------------------------

    def critic_images(self, obs: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The observation's cameras under the critic's names, as HxWx3 uint8."""
        raw = obs.get("image")
        if raw is None:
            raw = obs.get("images")
        if raw is None:
            raw = {}
        if not isinstance(raw, Mapping):
            raise ValueError("the observation's 'image' must be a dict camera name -> image")
        known = set(self.info.camera_names)
        images: dict[str, np.ndarray] = {}
        for name, image in raw.items():
            name = name.decode() if isinstance(name, bytes) else str(name)
            camera = self.camera_map.get(name, name)
            if camera not in known:
                if name not in self._warned:
                    self._warned.add(name)
                    log.warning("camera %r is not one of the critic's %s; left out", name, sorted(known))
                continue
            images[camera] = to_hwc_uint8(name, image)
        return images

    def _sample(self, obs: dict) -> tuple[np.ndarray, list[dict]]:
        n = self.num_candidates
        if self.batch_key:
            reply = self.policy.infer({**obs, self.batch_key: n})
            actions = np.asarray(reply["actions"])
            if actions.ndim != 3:
                raise ValueError(f"asked for a batch of {n} with {self.batch_key!r}; got actions of shape {actions.shape}")
            return actions, [reply]
        first = self.policy.infer(obs)
        actions = np.asarray(first["actions"])
        if actions.ndim == 3:  # the policy samples a batch by itself
            return actions, [first]
        if actions.ndim != 2:
            raise ValueError(f"expected H x D actions from the policy, got shape {actions.shape}")
        replies = [first] + [self.policy.infer(obs) for _ in range(n - 1)]
        chunks = [np.asarray(r["actions"]) for r in replies]
        if any(c.shape != actions.shape for c in chunks):
            raise ValueError(f"the policy's chunks differ in shape: {[c.shape for c in chunks]}")
        return np.stack(chunks), replies
