"""Retry and error mapping against an in-process gRPC server that fails on purpose."""

from __future__ import annotations

import time
from concurrent import futures

import grpc
import pytest

import seeq_client
from seeq_client import (
    CriticClient,
    CriticError,
    InternalError,
    ResourceExhaustedError,
    RetryPolicy,
    UnavailableError,
    pb,
)
from seeq_client._proto import critic_pb2_grpc as pb_grpc


class Flaky(pb_grpc.CriticServiceServicer):
    """Answers GetModelInfo with `failures` first (codes), then OK; counts calls and their metadata."""

    def __init__(self, failures: list[grpc.StatusCode]):
        self.failures = list(failures)
        self.calls = 0
        self.metadata: list[dict] = []
        self.deadlines: list[float | None] = []

    def GetModelInfo(self, request, context):
        self.calls += 1
        self.metadata.append(dict(context.invocation_metadata()))
        self.deadlines.append(context.time_remaining())
        if self.failures:
            code = self.failures.pop(0)
            context.abort(code, f"scripted {code.name} #{self.calls}")
        return pb.GetModelInfoResponse(model_version="flaky", action_dim=14)


@pytest.fixture()
def flaky():
    servers = []

    def start(failures: list[grpc.StatusCode]) -> tuple[Flaky, str]:
        servicer = Flaky(failures)
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
        pb_grpc.add_CriticServiceServicer_to_server(servicer, server)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        servers.append(server)
        return servicer, f"127.0.0.1:{port}"

    yield start
    for s in servers:
        s.stop(grace=None)


FAST = RetryPolicy(retries=3, initial_backoff=0.01, max_backoff=0.05)


def test_unavailable_is_retried_until_it_succeeds(flaky) -> None:
    servicer, target = flaky([grpc.StatusCode.UNAVAILABLE] * 2)
    with CriticClient(target, retries=FAST) as c:
        assert c.model_info().model_version == "flaky"
    assert servicer.calls == 3


def test_retries_give_up_after_the_configured_count(flaky) -> None:
    servicer, target = flaky([grpc.StatusCode.UNAVAILABLE] * 10)
    with CriticClient(target, retries=FAST) as c:
        with pytest.raises(UnavailableError) as e:
            c.model_info()
    assert servicer.calls == 4
    assert e.value.message == "scripted UNAVAILABLE #4"


@pytest.mark.parametrize(
    "code",
    [
        grpc.StatusCode.RESOURCE_EXHAUSTED,
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.DEADLINE_EXCEEDED,
        grpc.StatusCode.INTERNAL,
        grpc.StatusCode.PERMISSION_DENIED,
    ],
)
def test_other_codes_are_not_retried(flaky, code) -> None:
    servicer, target = flaky([code])
    with CriticClient(target, retries=FAST) as c:
        with pytest.raises(CriticError) as e:
            c.model_info()
    assert servicer.calls == 1
    assert e.value.code == code
    assert e.value.message == f"scripted {code.name} #1"
    if code == grpc.StatusCode.RESOURCE_EXHAUSTED:
        assert isinstance(e.value, ResourceExhaustedError)
    if code == grpc.StatusCode.INTERNAL:
        assert isinstance(e.value, InternalError)


@pytest.mark.parametrize("code", [c for c in grpc.StatusCode if c != grpc.StatusCode.OK], ids=lambda c: c.name)
def test_every_status_code_raises_its_own_exported_subclass(flaky, code) -> None:
    _, target = flaky([code])
    with CriticClient(target, retries=0) as c:
        with pytest.raises(CriticError) as e:
            c.model_info()
    cls = type(e.value)
    assert cls is not CriticError and cls.code == code and e.value.code == code
    assert e.value.message == f"scripted {code.name} #1" and str(e.value) == f"{code.name}: scripted {code.name} #1"
    assert getattr(seeq_client, cls.__name__) is cls and cls.__name__ in seeq_client.__all__


def test_the_deadline_covers_all_tries(flaky) -> None:
    servicer, target = flaky([grpc.StatusCode.UNAVAILABLE] * 100)
    slow = RetryPolicy(retries=100, initial_backoff=0.2, max_backoff=0.2, jitter=0.0)
    with CriticClient(target, retries=slow) as c:
        start = time.monotonic()
        with pytest.raises(UnavailableError):
            c.model_info(timeout=1.0)
        elapsed = time.monotonic() - start
    assert elapsed < 1.5
    assert 3 <= servicer.calls <= 6
    # Each try carried the remaining deadline, shrinking.
    remaining = [d for d in servicer.deadlines if d is not None]
    assert len(remaining) == servicer.calls and remaining == sorted(remaining, reverse=True)
    assert remaining[0] <= 1.05  # (the wire rounds the timeout)


def test_the_token_goes_as_a_bearer_header(flaky) -> None:
    servicer, target = flaky([])
    with CriticClient(target, token="robot-7") as c:
        c.model_info()
    with CriticClient(target) as c:
        c.model_info()
    assert servicer.metadata[0]["authorization"] == "Bearer robot-7"
    assert "authorization" not in servicer.metadata[1]
