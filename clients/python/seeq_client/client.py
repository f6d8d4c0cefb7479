"""`CriticClient`: the SeeQ critic over gRPC, with numpy in and numpy out."""

from __future__ import annotations

import dataclasses
import io
import ipaddress
import random
import time
from collections.abc import Mapping, Sequence
from typing import Any, Callable, Union

import grpc
import numpy as np

from . import errors
from ._proto import critic_pb2 as pb
from ._proto import critic_pb2_grpc as pb_grpc

# One camera's image: an HxWx3 uint8 array, or the bytes of a JPEG/PNG file sent as they are.
ImageLike = Union[np.ndarray, bytes]

IMAGE_FORMATS = ("raw", "jpeg", "png")


@dataclasses.dataclass(frozen=True)
class ActionSpace:
    """What the values of one action step mean. `kind` "eef_chunk_delta" (SeeQ): end-effector poses as
    chunk-wise deltas w.r.t. the current state (docs/method.md); "" from a server too old to say."""

    kind: str
    dimension_names: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class ModelInfo:
    """What the server hosts (GetModelInfo), to shape requests with."""

    model_version: str
    camera_names: tuple[str, ...]
    action_dim: int
    action_horizon: int
    max_candidates: int
    embodiments: tuple[str, ...]
    demo: bool
    image_size: int
    max_subtask_tokens: int
    action_space: ActionSpace


@dataclasses.dataclass(frozen=True)
class DecodeResult:
    subtask: str
    model_version: str


@dataclasses.dataclass(frozen=True)
class ScoreResult:
    """One Q-value per candidate (float32, request order), the index of the best, and the subtask used."""

    q_values: np.ndarray
    best_index: int
    subtask: str
    subtask_decoded: bool
    model_version: str


@dataclasses.dataclass(frozen=True)
class RetryPolicy:
    """Retries on UNAVAILABLE only: `retries` more tries, sleeping initial*multiplier^i (capped at maximum),
    scaled by a random factor in [1-jitter, 1], and never past the call's deadline."""

    retries: int = 3
    initial_backoff: float = 0.1
    max_backoff: float = 2.0
    multiplier: float = 2.0
    jitter: float = 0.2

    def delay(self, attempt: int) -> float:
        base = min(self.max_backoff, self.initial_backoff * self.multiplier**attempt)
        return base * (1.0 - self.jitter * random.random())


def encode_image(camera: str, image: ImageLike, image_format: str = "raw", jpeg_quality: int = 90) -> pb.Image:
    """One camera's proto Image. Arrays must be HxWx3 uint8 (RGB); bytes are a JPEG or PNG file, sent as is."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        return pb.Image(camera=camera, encoded=bytes(image))
    array = np.asarray(image)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"images[{camera}]: expected an HxWx3 array, got shape {array.shape}")
    if array.dtype != np.uint8:
        raise ValueError(f"images[{camera}]: expected dtype uint8, got {array.dtype}")
    if image_format == "raw":
        height, width, _ = array.shape
        raw = pb.RawImage(height=height, width=width, rgb8=np.ascontiguousarray(array).tobytes())
        return pb.Image(camera=camera, raw=raw)
    if image_format in ("jpeg", "png"):
        from PIL import Image as PILImage

        buf = io.BytesIO()
        pil = PILImage.fromarray(np.ascontiguousarray(array))
        if image_format == "jpeg":
            pil.save(buf, format="JPEG", quality=jpeg_quality)
        else:
            pil.save(buf, format="PNG")
        return pb.Image(camera=camera, encoded=buf.getvalue())
    raise ValueError(f"image_format must be one of {IMAGE_FORMATS}, got {image_format!r}")


def make_observation(
    images: Mapping[str, ImageLike],
    task: str,
    *,
    embodiment: str = "",
    robot_id: str = "",
    image_format: str = "raw",
    jpeg_quality: int = 90,
) -> pb.Observation:
    return pb.Observation(
        robot_id=robot_id,
        task=task,
        embodiment=embodiment,
        images=[encode_image(c, img, image_format, jpeg_quality) for c, img in images.items()],
    )


def default_embodiment(embodiments: Sequence[str]) -> str:
    """The embodiment to use when the caller names none: the critic's only one ("" when it has none, for the
    server to refuse); with several, a ValueError naming them, since each has its own normalization."""
    if len(embodiments) > 1:
        raise ValueError(f"embodiment: the critic has several, {list(embodiments)}; name one with embodiment=...")
    return embodiments[0] if embodiments else ""


def make_candidates(candidates: Any) -> pb.ActionCandidates:
    """N x H x D candidate chunks (anything numpy converts) as ActionCandidates (float32, row-major)."""
    array = np.asarray(candidates, dtype=np.float32)
    if array.ndim != 3:
        raise ValueError(f"candidates: expected an N x H x D array, got shape {array.shape}")
    count, steps, dims = array.shape
    return pb.ActionCandidates(count=count, steps=steps, dims=dims, values=array.ravel().tolist())


# gRPC target schemes passed through as they are, each balanced round-robin ("unix:" and the rest stay as today).
_BALANCED_SCHEMES = ("dns:", "ipv4:", "ipv6:")


@dataclasses.dataclass(frozen=True)
class ChannelTarget:
    """How `CriticClient` reaches the critic: the gRPC target, whether it is balanced round-robin over several
    addresses, the :authority to send (a static list has none of its own), and whether an https:// asked TLS."""

    target: str
    balanced: bool
    authority: str | None
    tls: bool


def _split_host_port(address: str) -> tuple[str, str]:
    if address.startswith("["):
        host, sep, port = address[1:].partition("]:")
    else:
        host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"critic address {address!r}: expected host:port ([v6addr]:port for IPv6)")
    return host, port


def channel_target(target: str | Sequence[str]) -> ChannelTarget:
    """Parses what `CriticClient` accepts: "host:port"; several, comma-separated or as a list of strings, of IP
    addresses ("127.0.0.1:5001,127.0.0.2:5001", "[::1]:5001,..."), made a static `ipv4:`/`ipv6:` list balanced
    round-robin; or one gRPC target with a resolver ("dns:///critic.internal:50051", every address the name
    resolves to, re-resolved as connections drop), also balanced round-robin. An "http://" or "https://"
    prefix (TLS) may precede each host:port. Several host names cannot be a static list: use one dns:/// name
    that resolves to all the replicas."""
    if isinstance(target, str):
        stripped = target.strip()
        if stripped.startswith(_BALANCED_SCHEMES):
            entries = [stripped]
        else:
            entries = [e.strip() for e in stripped.split(",")]
    else:
        entries = [str(e).strip() for e in target]
    if not entries or any(not e for e in entries):
        raise ValueError(f"critic target {target!r}: an empty address")
    tls = False
    addresses = []
    for entry in entries:
        if entry.startswith("https://"):
            entry, tls = entry[len("https://") :], True
        elif entry.startswith("http://"):
            entry = entry[len("http://") :]
        addresses.append(entry.rstrip("/"))
    if len(addresses) == 1:
        address = addresses[0]
        if address.startswith(_BALANCED_SCHEMES):
            authority = None
            if address.startswith(("ipv4:", "ipv6:")):
                # A static list's target is no authority (a comma in :authority is refused by the server).
                first = address.split(":", 1)[1].split(",")[0]
                authority = first
            return ChannelTarget(address, True, authority, tls)
        return ChannelTarget(address, False, None, tls)
    families = set()
    for address in addresses:
        if address.startswith(_BALANCED_SCHEMES) or "://" in address:
            raise ValueError(f"critic address {address!r}: a list takes host:port entries only")
        host, _ = _split_host_port(address)
        try:
            families.add(ipaddress.ip_address(host).version)
        except ValueError:
            raise ValueError(
                f"critic address {address!r}: several addresses must be IP addresses; for host names use one "
                f"'dns:///NAME:PORT' whose name resolves to every replica"
            ) from None
    if len(families) > 1:
        raise ValueError(f"critic target {target!r}: mixes IPv4 and IPv6 addresses; list one family")
    scheme = "ipv4" if families == {4} else "ipv6"
    return ChannelTarget(f"{scheme}:{','.join(addresses)}", True, addresses[0], tls)


class CriticClient:
    """A client of one critic server. Thread-safe; share one per process.

    target: "host:port" ("https://host:port" turns TLS on); or several replicas, balanced round-robin:
        IP addresses comma-separated or as a list ("10.0.0.1:50051,10.0.0.2:50051", ["10.0.0.1:50051", ...]),
        or "dns:///critic.internal:50051" (every address the name resolves to). See `channel_target`.
    tls / root_certificates / tls_server_name: TLS, with the system's roots or these PEM roots, and the name
        to check in the server's certificate when it differs from the host.
    token: bearer token for servers with robot auth on (sent as `authorization: Bearer <token>`).
    timeout: the default deadline of each call in seconds, retries included (None: no deadline).
    retries: a RetryPolicy or a count of retries on UNAVAILABLE (0: none).
    """

    def __init__(
        self,
        target: str | Sequence[str],
        *,
        tls: bool = False,
        root_certificates: bytes | None = None,
        tls_server_name: str | None = None,
        token: str | None = None,
        timeout: float | None = 10.0,
        retries: RetryPolicy | int = RetryPolicy(),
        options: list[tuple[str, Any]] | None = None,
    ):
        parsed = channel_target(target)
        target, tls = parsed.target, tls or parsed.tls
        self.target = target
        self.balanced = parsed.balanced
        self.timeout = timeout
        self.retry = retries if isinstance(retries, RetryPolicy) else RetryPolicy(retries=int(retries))
        self._metadata: tuple[tuple[str, str], ...] = (("authorization", f"Bearer {token}"),) if token else ()
        reconnect_ms = max(50, int(self.retry.initial_backoff * 1000))
        opts: list[tuple[str, Any]] = [
            ("grpc.max_send_message_length", -1),
            ("grpc.max_receive_message_length", 64 * 1024 * 1024),
            # Reconnect about as fast as we retry, so a retry after a restart finds a fresh connection.
            ("grpc.initial_reconnect_backoff_ms", reconnect_ms),
            ("grpc.min_reconnect_backoff_ms", reconnect_ms),
            ("grpc.max_reconnect_backoff_ms", max(reconnect_ms, int(self.retry.max_backoff * 1000))),
        ]
        if tls_server_name:
            opts.append(("grpc.ssl_target_name_override", tls_server_name))
        if parsed.balanced:
            # Spread calls over every replica; connections the server ends (GOAWAY at its max connection age,
            # a replica leaving) are remade, to replicas that joined since included.
            opts.append(("grpc.lb_policy_name", "round_robin"))
        if parsed.authority and not any(k == "grpc.default_authority" for k, _ in options or []):
            opts.append(("grpc.default_authority", parsed.authority))
        opts.extend(options or [])
        if tls or root_certificates is not None:
            credentials = grpc.ssl_channel_credentials(root_certificates=root_certificates)
            self._channel = grpc.secure_channel(target, credentials, options=opts)
        else:
            self._channel = grpc.insecure_channel(target, options=opts)
        self._stub = pb_grpc.CriticServiceStub(self._channel)
        self._info: ModelInfo | None = None

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "CriticClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- RPCs ---------------------------------------------------------------------------------------------

    def model_info(self, *, timeout: float | None = ...) -> ModelInfo:  # type: ignore[assignment]
        """What the server hosts; also remembered, for `score`'s default embodiment."""
        r = self.call("GetModelInfo", pb.GetModelInfoRequest(), timeout=timeout)
        info = ModelInfo(
            model_version=r.model_version,
            camera_names=tuple(r.camera_names),
            action_dim=r.action_dim,
            action_horizon=r.action_horizon,
            max_candidates=r.max_candidates,
            embodiments=tuple(r.embodiments),
            demo=r.demo,
            image_size=r.image_size,
            max_subtask_tokens=r.max_subtask_tokens,
            action_space=ActionSpace(kind=r.action_space.kind, dimension_names=tuple(r.action_space.dimension_names)),
        )
        self._info = info
        return info

    def decode_subtask(
        self,
        images: Mapping[str, ImageLike],
        task: str,
        *,
        embodiment: str = "",
        robot_id: str = "",
        image_format: str = "raw",
        jpeg_quality: int = 90,
        timeout: float | None = ...,  # type: ignore[assignment]
    ) -> DecodeResult:
        """Decodes the active subtask from the images and task."""
        obs = make_observation(
            images, task, embodiment=embodiment, robot_id=robot_id, image_format=image_format, jpeg_quality=jpeg_quality
        )
        r = self.call("DecodeSubtask", pb.DecodeSubtaskRequest(observation=obs), timeout=timeout)
        return DecodeResult(subtask=r.subtask, model_version=r.model_version)

    def score(
        self,
        images: Mapping[str, ImageLike],
        candidates: Any,
        task: str,
        *,
        subtask: str | None = None,
        embodiment: str = "",
        robot_id: str = "",
        valid_steps: int | None = None,
        normalized: bool = False,
        image_format: str = "raw",
        jpeg_quality: int = 90,
        timeout: float | None = ...,  # type: ignore[assignment]
    ) -> ScoreResult:
        """Scores N x H x D candidate chunks. Without `subtask` the critic decodes it first (same prefix pass)
        and returns it in the result, to be passed back on the next calls. Without `embodiment`, un-normalized
        actions are normalized for the critic's only embodiment (a ValueError when it has several)."""
        obs = make_observation(
            images, task, embodiment=embodiment, robot_id=robot_id, image_format=image_format, jpeg_quality=jpeg_quality
        )
        request = pb.ScoreCandidatesRequest(observation=obs, candidates=make_candidates(candidates), normalized=normalized)
        if not embodiment and not normalized:
            # Asked once per client, not per call; model_info() refreshes it.
            info = self._info or self.model_info(timeout=timeout)
            request.observation.embodiment = default_embodiment(info.embodiments)
        if subtask is not None:
            request.subtask = subtask
        if valid_steps is not None:
            request.valid_steps = int(valid_steps)
        r = self.call("ScoreCandidates", request, timeout=timeout)
        return ScoreResult(
            q_values=np.asarray(r.q_values, dtype=np.float32),
            best_index=int(r.best_index),
            subtask=r.subtask,
            subtask_decoded=r.subtask_decoded,
            model_version=r.model_version,
        )

    # -- the raw layer --------------------------------------------------------------------------------------

    def call(self, rpc: str, request: Any, *, timeout: float | None = ...) -> Any:  # type: ignore[assignment]
        """Calls `rpc` ("ScoreCandidates", ...) with a proto request; returns the proto response.

        The deadline (`timeout`, default the client's) covers every try. UNAVAILABLE is retried with backoff;
        every other failure raises its typed CriticError at once."""
        method: Callable[..., Any] = getattr(self._stub, rpc)
        timeout = self.timeout if timeout is ... else timeout
        deadline = None if timeout is None else time.monotonic() + timeout
        attempt = 0
        while True:
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                raise errors.DeadlineExceededError(f"{rpc}: the {timeout} s deadline passed before the critic answered")
            try:
                return method(request, timeout=remaining, metadata=self._metadata)
            except grpc.RpcError as err:
                typed = errors.from_rpc_error(err)
                if not isinstance(typed, errors.UnavailableError) or attempt >= self.retry.retries:
                    raise typed from None
                pause = self.retry.delay(attempt)
                if deadline is not None and time.monotonic() + pause >= deadline:
                    raise typed from None
                time.sleep(pause)
                attempt += 1
