"""Several replicas: the client balances round-robin over a list of addresses (or a dns:/// name), picks up a
replica that starts late, and rides out one that stops (SIGTERM) without failing a call.

The replicas are real `seeq serve` processes on 127.0.0.1, .2, .3 (all of 127/8 is loopback on Linux), on the
same port, with `--max-connection-age-s 2` as a fleet would run them."""

from __future__ import annotations

import subprocess
import threading
import time

import pytest

from seeq_server import SeeqServer, start_replicas

from seeq_client import CriticClient, PermissionDeniedError, RetryPolicy
from seeq_client.client import channel_target

FLEET_ARGS = ["--max-connection-age-s", "2", "--max-connection-age-grace-s", "1"]
HOSTS = ["127.0.0.1", "127.0.0.2", "127.0.0.3"]


def served(server: SeeqServer) -> float:
    return server.metric("seeq_requests_total", 'rpc="GetModelInfo"', 'outcome="ok"')


@pytest.fixture()
def replicas():
    started = start_replicas(HOSTS, FLEET_ARGS)
    yield started
    for r in started:
        r.stop()


class Load:
    """`threads` threads calling model_info() in a loop until stopped; counts successes and keeps failures."""

    def __init__(self, client: CriticClient, threads: int = 4):
        self.client = client
        self.ok = 0
        self.failures: list[BaseException] = []
        self.lock = threading.Lock()
        self.stopping = threading.Event()
        self.threads = [threading.Thread(target=self.run, daemon=True) for _ in range(threads)]

    def run(self) -> None:
        while not self.stopping.is_set():
            try:
                self.client.model_info()
                with self.lock:
                    self.ok += 1
            except Exception as exc:  # noqa: BLE001 - every failure is counted
                with self.lock:
                    self.failures.append(exc)
            time.sleep(0.002)

    def __enter__(self) -> "Load":
        for t in self.threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stopping.set()
        for t in self.threads:
            t.join(timeout=30)


def wait_until(predicate, timeout: float) -> float:
    """Seconds until `predicate()` held; fails after `timeout`."""
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout:
            pytest.fail(f"not within {timeout} s")
        time.sleep(0.05)
    return time.monotonic() - start


# -- parsing the target --------------------------------------------------------------------------------------


def test_the_accepted_target_forms() -> None:
    one = channel_target("localhost:50051")
    assert (one.target, one.balanced, one.authority, one.tls) == ("localhost:50051", False, None, False)
    assert channel_target("https://critic:443").tls
    listed = channel_target("127.0.0.1:5001, 127.0.0.2:5001")
    assert listed.target == "ipv4:127.0.0.1:5001,127.0.0.2:5001"
    assert (listed.balanced, listed.authority) == (True, "127.0.0.1:5001")
    assert channel_target(["127.0.0.1:5001", "127.0.0.2:5001"]) == listed
    assert channel_target(["https://10.0.0.1:5001", "https://10.0.0.2:5001"]).tls
    v6 = channel_target("[::1]:5001,[fe80::1]:5001")
    assert v6.target == "ipv6:[::1]:5001,[fe80::1]:5001" and v6.authority == "[::1]:5001"
    dns = channel_target("dns:///critic.internal:50051")
    assert (dns.target, dns.balanced, dns.authority) == ("dns:///critic.internal:50051", True, None)
    assert channel_target("ipv4:127.0.0.1:1,127.0.0.2:1").authority == "127.0.0.1:1"
    with pytest.raises(ValueError, match="dns:///"):
        channel_target("critic-a:5001,critic-b:5001")
    with pytest.raises(ValueError, match="mixes"):
        channel_target("127.0.0.1:5001,[::1]:5001")
    with pytest.raises(ValueError, match="empty"):
        channel_target("127.0.0.1:5001,")
    with pytest.raises(ValueError, match="host:port"):
        channel_target("127.0.0.1,127.0.0.2")


# -- real replicas -------------------------------------------------------------------------------------------


def test_calls_spread_over_every_replica(replicas) -> None:
    target = ",".join(r.target for r in replicas)
    with CriticClient(target, timeout=10) as c:
        for _ in range(300):
            c.model_info()
    counts = [served(r) for r in replicas]
    assert sum(counts) == 300, counts
    # Round-robin: each replica gets about a third, not one of them all.
    assert all(n >= 50 for n in counts), counts


def test_a_list_of_strings_and_a_dns_target_work() -> None:
    with SeeqServer(args=FLEET_ARGS) as s:
        with CriticClient([s.target], timeout=10) as c:
            assert c.model_info().model_version
        # localhost resolves to 127.0.0.1 (and maybe ::1, not listened on: round-robin skips it).
        with CriticClient(f"dns:///localhost:{s.grpc_port}", timeout=10) as c:
            assert c.balanced
            for _ in range(20):
                c.model_info()
        assert served(s) >= 21


def test_a_listed_replica_that_starts_late_gets_traffic_within_seconds(replicas) -> None:
    late = SeeqServer(args=FLEET_ARGS, grpc_port=replicas[0].grpc_port, host="127.0.0.4")
    target = ",".join([*(r.target for r in replicas), late.target])
    try:
        with CriticClient(target, timeout=10) as c, Load(c) as load:
            wait_until(lambda: load.ok >= 100, 20)
            late.start()
            took = wait_until(lambda: served(late) > 0, 5)
            before, late_before = load.ok, served(late)
            wait_until(lambda: load.ok >= before + 100, 20)
            # In the rotation: about a quarter of the calls since.
            assert served(late) - late_before >= 10
        assert load.failures == []
        assert served(late) > 0, f"the late replica got nothing ({took:.1f} s)"
        assert all(served(r) > 0 for r in replicas)
    finally:
        late.stop()


def test_stopping_a_replica_under_load_fails_no_call(replicas) -> None:
    target = ",".join(r.target for r in replicas)
    with CriticClient(target, timeout=10, retries=RetryPolicy()) as c, Load(c) as load:  # the default policy
        wait_until(lambda: load.ok >= 150 and served(replicas[1]) > 0, 20)
        assert replicas[1].terminate() == 0
        stopped_at = load.ok
        # Past the 2 s max connection age: the remaining replicas' GOAWAYs and reconnections too.
        time.sleep(3)
        assert load.ok >= stopped_at + 200
    assert load.failures == [], load.failures[:3]
    assert served(replicas[0]) > 0 and served(replicas[2]) > 0


def test_connections_recycled_at_max_age_fail_no_call(replicas) -> None:
    target = ",".join(r.target for r in replicas)
    with CriticClient(target, timeout=10) as c, Load(c) as load:
        time.sleep(5)  # two and a half connection ages: every connection gets a GOAWAY and is remade
        assert load.ok > 300
    assert load.failures == [], load.failures[:3]
    assert served(replicas[0]) > 0 and served(replicas[2]) > 0


def test_the_steering_proxy_balances_over_the_listed_critics(replicas, fx, tmp_path) -> None:
    from fake_policy import PolicyServer, RandomPolicy
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    from test_proxy import robot_obs, steer_proxy

    critics = ",".join(r.target for r in replicas)
    with PolicyServer(RandomPolicy(horizon=8)) as policy:
        with steer_proxy(policy.uri, critics, tmp_path, "--num-candidates", "2", "--decode-every", "1") as proxy:
            robot = WebsocketClientPolicy("127.0.0.1", proxy.port)
            for _ in range(9):
                assert robot.infer(robot_obs(fx))["q_values"].shape == (2,)
    scored = [r.metric("seeq_requests_total", 'rpc="ScoreCandidates"', 'outcome="ok"') for r in replicas]
    assert sum(scored) == 9 and all(n > 0 for n in scored), scored


def test_tls_and_tokens_work_over_a_balanced_list(tmp_path) -> None:
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert)]
        + ["-days", "1", "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True,
        capture_output=True,
    )
    ca = cert.read_bytes()
    tls = ["--tls-cert", str(cert), "--tls-key", str(key)]
    replicas = start_replicas(HOSTS[:2], [*FLEET_ARGS, *tls], tls_ca=ca, env={"SEEQ_ROBOT_TOKENS": "robot-secret"})
    try:
        target = [r.target for r in replicas]
        # The name checked in the certificate: tls_server_name, else the first address (the :authority sent).
        for name in ("localhost", None):
            with CriticClient(target, root_certificates=ca, tls_server_name=name, token="robot-secret") as c:
                for _ in range(20):
                    c.model_info()
        counts = [served(r) for r in replicas]
        assert sum(counts) == 40 and all(n >= 5 for n in counts), counts
        with CriticClient(["https://" + t for t in target], root_certificates=ca, token="nope") as c:
            with pytest.raises(PermissionDeniedError):
                c.model_info()
    finally:
        for r in replicas:
            r.stop()
