from __future__ import annotations

import pytest

from seeq_server import Fixture, SeeqServer, seeq_bin

from seeq_client import CriticClient


def pytest_sessionstart(session: pytest.Session) -> None:
    # Fail, never skip, when the server binary is missing.
    try:
        seeq_bin()
    except FileNotFoundError as exc:
        raise pytest.UsageError(str(exc)) from None


@pytest.fixture(scope="session")
def fx() -> Fixture:
    return Fixture()


@pytest.fixture(scope="session")
def server():
    with SeeqServer() as s:
        yield s


@pytest.fixture()
def critic(server: SeeqServer):
    with CriticClient(server.target, timeout=30) as c:
        yield c
