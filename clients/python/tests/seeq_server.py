"""A real `seeq serve` process on loopback for the tests, and the parity fixture's data."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import socket
import struct
import subprocess
import time
import urllib.request

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

CLIENTS = pathlib.Path(__file__).resolve().parents[2]
REPO = CLIENTS.parent
FIXTURE = REPO / "tests" / "fixtures" / "parity"
CHECKPOINT = FIXTURE / "checkpoint"
GOLDEN = CLIENTS / "contract" / "golden"
SERVICE = "seeq.v1.CriticService"


def seeq_bin() -> pathlib.Path:
    """The `seeq` binary: $SEEQ_BIN, else target/debug/seeq of this repository. Missing is an error."""
    path = pathlib.Path(os.environ.get("SEEQ_BIN") or REPO / "target" / "debug" / "seeq")
    if not path.is_file():
        raise FileNotFoundError(f"the seeq binary is not at {path}: run `cargo build` first, or set SEEQ_BIN")
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def health(target: str, *, credentials: grpc.ChannelCredentials | None = None, options=None) -> int | None:
    channel = (
        grpc.secure_channel(target, credentials, options=options or [])
        if credentials
        else grpc.insecure_channel(target)
    )
    try:
        reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=SERVICE), timeout=1)
        return reply.status
    except grpc.RpcError:
        return None
    finally:
        channel.close()


class SeeqServer:
    """`seeq serve --checkpoint DIR` on free loopback ports; `with` waits until SERVING and kills it after."""

    def __init__(
        self,
        checkpoint: pathlib.Path = CHECKPOINT,
        args: list[str] | tuple[str, ...] = (),
        env: dict[str, str] | None = None,
        grpc_port: int | None = None,
        tls_ca: bytes | None = None,
        host: str = "127.0.0.1",
    ):
        self.host = host
        self.checkpoint = checkpoint
        self.args = list(args)
        self.env = env or {}
        self.fixed_port = grpc_port
        if grpc_port is not None:
            self.grpc_port = grpc_port
        self.tls_ca = tls_ca
        self.proc: subprocess.Popen | None = None

    @property
    def target(self) -> str:
        return f"{self.host}:{self.grpc_port}"

    def start(self, wait: bool = True) -> "SeeqServer":
        for _ in range(5):
            self.grpc_port = self.fixed_port or free_port()
            self.metrics_port = free_port()
            env = {k: v for k, v in os.environ.items() if k != "SEEQ_ROBOT_TOKENS"}
            env.update({"RUST_LOG": "warn", **self.env})
            self.proc = subprocess.Popen(
                [
                    str(seeq_bin()),
                    "serve",
                    "--checkpoint",
                    str(self.checkpoint),
                    "--grpc-addr",
                    self.target,
                    "--metrics-addr",
                    f"127.0.0.1:{self.metrics_port}",
                    *self.args,
                ],
                env=env,
                stdout=subprocess.DEVNULL,
            )
            if not wait or self.wait_serving():
                return self
        raise RuntimeError("seeq serve did not start after 5 tries")

    def wait_serving(self, timeout: float = 60.0) -> bool:
        """True once SERVING; False if the process exited first (its port was taken)."""
        credentials = grpc.ssl_channel_credentials(self.tls_ca) if self.tls_ca else None
        options = [("grpc.ssl_target_name_override", "localhost")] if self.tls_ca else None
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                return False
            if health(self.target, credentials=credentials, options=options) == health_pb2.HealthCheckResponse.SERVING:
                return True
            time.sleep(0.05)
        raise TimeoutError("seeq serve did not become SERVING")

    def metrics(self) -> str:
        with urllib.request.urlopen(f"http://127.0.0.1:{self.metrics_port}/metrics", timeout=5) as r:
            return r.read().decode()

    def metric(self, name: str, *labels: str) -> float:
        total = 0.0
        for line in self.metrics().splitlines():
            if line.startswith("#") or line.split("{")[0].split(" ")[0] != name:
                continue
            if all(label in line for label in labels):
                total += float(line.rsplit(" ", 1)[1])
        return total

    def terminate(self, timeout: float = 30.0) -> int:
        """SIGTERM (drain, then exit), and waits for the exit; returns the exit status."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=timeout)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def __enter__(self) -> "SeeqServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_replicas(
    hosts: list[str], args: list[str] | tuple[str, ...] = (), tries: int = 5, **kwargs
) -> list[SeeqServer]:
    """One `seeq serve` per loopback host (127.0.0.2 ...: Linux routes all of 127/8 to lo), all on the same
    free gRPC port, each with its own metrics port; waits until every one is SERVING (a port taken: retry).
    `kwargs` go to each SeeqServer (env, tls_ca)."""
    for _ in range(tries):
        port = free_port()
        replicas = [SeeqServer(args=args, grpc_port=port, host=h, **kwargs) for h in hosts]
        for r in replicas:
            r.start(wait=False)
        if all(r.wait_serving() for r in replicas):
            return replicas
        for r in replicas:
            r.stop()
    raise RuntimeError(f"{len(hosts)} replicas did not start after {tries} tries")


def load_safetensors(path: pathlib.Path) -> dict[str, np.ndarray]:
    """A minimal safetensors reader (header length, JSON header, little-endian data)."""
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    dtypes = {"F32": np.float32, "U8": np.uint8, "I64": np.int64, "F64": np.float64}
    out = {}
    for name, meta in header.items():
        if name == "__metadata__":
            continue
        start, end = meta["data_offsets"]
        buf = data[8 + n + start : 8 + n + end]
        out[name] = np.frombuffer(buf, dtype=dtypes[meta["dtype"]]).reshape(meta["shape"])
    return out


class Fixture:
    """The committed parity fixture: cases.json and expected.safetensors."""

    def __init__(self) -> None:
        self.cases: dict[str, dict] = json.loads((FIXTURE / "cases.json").read_text())
        self.tensors = load_safetensors(FIXTURE / "expected.safetensors")

    def images(self, name: str) -> dict[str, np.ndarray]:
        return {c: self.tensors[f"{name}.image.{c}"] for c in self.cases[name]["cameras"]}

    def candidates(self, name: str) -> np.ndarray:
        return self.tensors[f"{name}.candidates"]

    def q_values(self, name: str) -> np.ndarray:
        return self.tensors[f"{name}.q_values"]
