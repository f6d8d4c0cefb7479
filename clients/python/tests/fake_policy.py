"""A small openpi policy server of the tests' own: openpi's websocket protocol (msgpack-numpy frames packed
by the real openpi-client's msgpack_numpy, metadata on connect, GET /healthz, errors as a traceback text
frame then close 1011), serving a deterministic random policy."""

from __future__ import annotations

import http
import threading
import traceback

import numpy as np
import websockets.sync.server
from openpi_client import msgpack_numpy
from websockets.exceptions import ConnectionClosed


class RandomPolicy:
    """Chunks of small random deltas, a fresh draw per call (seeded by the call count, so reproducible).

    With `batch_key` in the observation it returns that many chunks at once (N x H x D)."""

    def __init__(self, horizon: int = 8, dim: int = 14):
        self.horizon, self.dim = horizon, dim
        self.lock = threading.Lock()
        self.calls = 0
        self.observations: list[dict] = []
        self.returned: list[np.ndarray] = []

    def infer(self, obs: dict) -> dict:
        if obs.get("prompt") == "explode":
            raise RuntimeError("the policy exploded on purpose")
        with self.lock:
            self.calls += 1
            call = self.calls
            self.observations.append(obs)
        n = obs.get("num_samples")
        shape = (int(n), self.horizon, self.dim) if n is not None else (self.horizon, self.dim)
        actions = np.random.default_rng(call).normal(0.0, 0.02, shape).astype(np.float32)
        with self.lock:
            self.returned.append(actions)
        return {"actions": actions, "call": call, "state": np.asarray(obs.get("state", np.zeros(14)), np.float32)}


class PolicyServer:
    """Serves `policy` on 127.0.0.1 (a free port) in a background thread."""

    def __init__(self, policy: RandomPolicy, metadata: dict | None = None):
        self.policy = policy
        self.metadata = metadata or {"policy": "random", "action_horizon": policy.horizon}
        self.headers: list[dict] = []
        self._server = websockets.sync.server.serve(
            self._handle,
            "127.0.0.1",
            0,
            compression=None,
            max_size=None,
            process_request=self._health,
        )
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    @property
    def uri(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def _health(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    def _handle(self, ws) -> None:
        self.headers.append(dict(ws.request.headers))
        packer = msgpack_numpy.Packer()
        ws.send(packer.pack(self.metadata))
        while True:
            try:
                obs = msgpack_numpy.unpackb(ws.recv())
                reply = self.policy.infer(obs)
                reply["server_timing"] = {"infer_ms": 1.0}
                ws.send(packer.pack(reply))
            except ConnectionClosed:
                break
            except Exception:
                ws.send(traceback.format_exc())
                ws.close(1011, "Internal server error. Traceback included in previous frame.")
                break

    def __enter__(self) -> "PolicyServer":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.shutdown()
        self._thread.join(timeout=10)
