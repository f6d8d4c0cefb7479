"""openpi's websocket policy protocol, spoken from both ends.

The wire format, as openpi-client and openpi's policy server use it:
- binary frames of msgpack; numpy arrays travel as maps {b"__ndarray__": True, b"data": raw bytes,
  b"dtype": dtype.str, b"shape": shape}, numpy scalars as {b"__npgeneric__": True, b"data": value,
  b"dtype": dtype.str}; object, void and complex dtypes are refused;
- on connect the server sends one frame: its metadata (a map);
- then each client frame is an observation and each server frame the reply;
- a failing server sends its traceback as a *text* frame and closes with 1011 (internal error);
- `GET /healthz` answers 200 "OK".
"""

from __future__ import annotations

import inspect
from typing import Any

import msgpack
import numpy as np

_ND = b"__ndarray__"
_NG = b"__npgeneric__"


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"cannot send numpy dtype {obj.dtype} over the openpi protocol")
    if isinstance(obj, np.ndarray):
        return {_ND: True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {_NG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot serialize {type(obj).__name__}")


def _decode(obj: dict) -> Any:
    if _ND in obj:
        array = np.frombuffer(obj[b"data"], dtype=np.dtype(obj[b"dtype"]))
        return array.reshape(tuple(obj[b"shape"]))
    if _NG in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode)


def unpackb(data: bytes) -> Any:
    return msgpack.unpackb(data, object_hook=_decode)


class PolicyServerError(RuntimeError):
    """The policy server answered with an error (its traceback text) instead of a reply."""


class WebsocketPolicy:
    """A synchronous client of an openpi policy server: `infer(obs) -> dict`, `metadata`.

    Same behaviour as openpi-client's WebsocketClientPolicy, plus a connect timeout and pass-through headers.
    """

    def __init__(
        self,
        uri: str,
        *,
        api_key: str | None = None,
        headers: dict[str, str] | None = None,
        open_timeout: float = 10.0,
    ):
        import websockets.sync.client

        self.uri = uri if uri.startswith(("ws://", "wss://")) else f"ws://{uri}"
        extra = dict(headers or {})
        if api_key:
            extra["Authorization"] = f"Api-Key {api_key}"
        kwargs = dict(compression=None, max_size=None, additional_headers=extra or None, open_timeout=open_timeout)
        if "legacy" in inspect.signature(websockets.sync.client.connect).parameters:
            kwargs["legacy"] = True  # websockets >= 17: a long-lived connection, not a context manager
        self._ws = websockets.sync.client.connect(self.uri, **kwargs)
        first = self._ws.recv()
        if isinstance(first, str):
            raise PolicyServerError(f"policy server at {self.uri} sent an error instead of its metadata:\n{first}")
        self.metadata: dict = unpackb(first)

    def infer(self, obs: dict) -> dict:
        self._ws.send(packb(obs))
        reply = self._ws.recv()
        if isinstance(reply, str):
            raise PolicyServerError(f"Error in policy server {self.uri}:\n{reply}")
        return unpackb(reply)

    def reset(self) -> None:
        pass

    def close(self) -> None:
        self._ws.close()
