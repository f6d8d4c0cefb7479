"""The README doc-test: every ```sh and ```python block of README.md runs here, as written, so that the README
cannot drift from the code.

How a block runs:
- Every block is claimed by exactly one entry of BLOCKS (by a marker string it contains) and run by that entry's
  test; a ```sh or ```python block that no entry claims fails `test_every_block_is_run_or_excepted`, and so does a
  block of any other language but ```json (every ```json block is checked too: it must parse and be accepted by
  the program whose format it documents).
- Lines are skipped only when listed in EXCEPTIONS, each with its reason: the set-up commands that cannot run
  inside the suite because they ARE the suite's set-up. Everything else runs.
- Before running, a block's text goes through SUBSTITUTIONS (one table, below), and `cargo run --release --` is
  a shell function (CARGO_STANDIN, below) that runs the prebuilt `$SEEQ_BIN` instead: CI builds debug once for
  all its tests, and a release build would double CI time.
- A foreground `serve` is started in the background, waited for (grpc.health.v1 SERVING), then stopped with
  SIGINT as a person stops it with Ctrl-C; it must drain and exit 0. `serve ... &` keeps running in the
  background: the commands after it wait until it is SERVING, and it is killed when the block ends (each block
  runs in its own process group, which is killed at the end). `seeq-steer-proxy` (a foreground server too) is
  started the same way, waited for (GET /healthz), called by a robot (openpi-client's WebsocketClientPolicy,
  as the README's next paragraph says), then stopped with SIGTERM; it must exit 0.
- Blocks run in a fresh directory that looks like the repository (its top-level entries linked or copied), so
  relative paths work as written and nothing the README writes (runs/, build outputs) lands in the work tree.
- Python blocks, the proxy and `pip` run in a venv the test controls (target/readme-doctest/venv; the clients'
  pinned test requirements, with seeq-client uninstalled first): the README's own `pip install ./clients/python`
  block is what installs the client into it (it runs with that venv's bin first on PATH).

Run: .venv-test/bin/python -m pytest -q tools/tests/test_readme.py   (needs the seeq binary: `cargo build`, or
SEEQ_BIN; network for pip on the first run).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

from test_convert_orbax import tiny, train_sentencepiece  # noqa: F401  (tiny: the tiny SeeQ-3B-shaped Orbax checkpoint)

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"
SEEQ_BIN = Path(os.environ.get("SEEQ_BIN", str(REPO / "target" / "debug" / "seeq")))
CLIENT_REQUIREMENTS = REPO / "clients" / "python" / "requirements-test.txt"
DOCTEST_DIR = REPO / "target" / "readme-doctest"  # the cached client venv (git-ignored, like all of target/)
DEMO_EMBODIMENT = "bimanual_eef"  # src/demo.rs, DEMO_EMBODIMENT: the one name the README's examples use
BLOCK_TIMEOUT = 300


# ----------------------------------------------------------------------------------------------------------------
# The tables: what is run, what is not (and why), and what is changed before running
# ----------------------------------------------------------------------------------------------------------------
# key -> (language, a string that occurs in exactly one block): every sh/python block of the README is one of these.
BLOCKS: dict[str, tuple[str, str]] = {
    "setup": ("sh", "bash tools/test-all.sh"),
    "serving": ("sh", "serve --checkpoint /models/seeq-3b"),
    "buf_curl": ("sh", "$BUF curl"),
    "bench": ("sh", "-- bench"),
    "pip_install": ("sh", "pip install ./clients/python"),
    "python_score": ("python", "from seeq_client import CriticClient"),
    "proxy": ("sh", "seeq-steer-proxy --policy"),
    "train": ("sh", "-- train --dataset"),
    "score_cli": ("sh", "-- score --checkpoint"),
    "converter": ("sh", "tools/convert_orbax.py"),
    "request_json": ("json", '"task": "fold the towel"'),
    "sim": ("sh", "sim eval --critic"),
}

# Lines that are not run, exactly as written in the README, with the reason. Only set-up that IS the suite's own.
EXCEPTIONS: dict[str, str] = {
    "bash tools/test-all.sh": "the whole test suite, which is running this test",
    "python3 -m venv .venv-test && .venv-test/bin/pip install -r tools/requirements-test.txt":
        "creates the venv this test runs in: tools/test-all.sh runs exactly these two commands before the Python "
        "tools tests (checked by test_exceptions_are_in_the_readme_and_what_the_suite_does)",
}

# (pattern, replacement, why): applied to every block before it runs. Each must be used by some block.
# {grpc}, {metrics}, {proxy}, {policy}: loopback ports of this run; {tmp}: this run's scratch directory;
# {orbax}, {norm}: the tiny Orbax checkpoint and its openpi norm stats (tools/tests/test_convert_orbax.py builds them).
SUBSTITUTIONS: list[tuple[str, str, str]] = [
    (r"(?<![\w.])localhost:50051\b", "localhost:{grpc}", "free ports, so that runs do not collide"),
    (r"(?<![\w.])host:50051\b", "127.0.0.1:{grpc}", "`host` is a placeholder for the server's host"),
    (r"http://host:9464\b", "http://127.0.0.1:{metrics}", "`host` is a placeholder; a free port"),
    (r"ws://localhost:8000\b", "ws://127.0.0.1:{policy}", "the fake openpi policy server (clients/python/tests/fake_policy.py) on a free port"),
    (r"--port 8001\b", "--port {proxy}", "a free port for the proxy"),
    (r"(?<![\w.])/tmp/", "{tmp}/", "this run's scratch directory, so that runs start clean and do not collide"),
    (r"/path/to/SeeQ-3B\b", "{orbax}", "the tiny Orbax checkpoint with SeeQ-3B's tree"),
    (r"/path/to/norm_stats\.json\b", "{norm}", "its openpi norm_stats.json"),
    (r"/models/seeq-3b\b", "{tmp}/models/seeq-3b", "the converted checkpoint (the converter block writes it)"),
    (r"(?<=sim eval) --critic", " --episodes 4 --critic", "4 episodes, not 200: the suite checks that the commands run; tools/sim-recipe.sh measures"),
]
# Not text: the environment every block runs with (besides PATH with the client venv first, and no SEEQ_* from the
# caller). `serve` also gets SEEQ_GRPC_ADDR / SEEQ_METRICS_ADDR = 127.0.0.1:{grpc} / :{metrics} (CARGO_STANDIN).
ENVIRONMENT = {
    "HF_HOME": "{tmp}/hf: a hub cache holding `your-org/seeq-3b-converted` (a demo checkpoint)",
    "HF_HUB_OFFLINE": "1, as the README's comment says",
    "SEEQ_CHECKPOINT_STORE": "{tmp}/store: pushed checkpoints go there, not to the system temp dir shared by runs",
    "JAX_PLATFORMS": "cpu (the converter)",
}

# The shell functions every sh block runs with. `cargo run --release -- ARGS` runs `$SEEQ_BIN ARGS`; see the
# module docstring for `serve` and `seeq-steer-proxy`.
CARGO_STANDIN = r'''
_rt_say() { echo "readme-doctest: $*" >&2; }
cargo() {
  if [ "$#" -lt 3 ] || [ "$1 $2 $3" != "run --release --" ]; then
    _rt_say "the doc-test only knows 'cargo run --release -- ARGS', not: cargo $*"; return 97
  fi
  shift 3
  if [ "${1:-}" = serve ]; then _rt_serve "$@"; return; fi
  _rt_wait_background || return 1
  "$SEEQ_BIN" "$@"
}
_rt_serve() {
  if [ "$BASHPID" != "$$" ]; then  # `serve ... &`: this subshell becomes the server
    SEEQ_GRPC_ADDR="127.0.0.1:$RT_GRPC" SEEQ_METRICS_ADDR="127.0.0.1:$RT_METRICS" \
      exec "$SEEQ_BIN" "$@" >>"$RT_DIR/serve-background.log" 2>&1
  fi
  RT_SERVES=$((RT_SERVES + 1))
  local log="$RT_DIR/serve-$RT_SERVES.log" pid rc=0
  SEEQ_GRPC_ADDR="127.0.0.1:$RT_GRPC" SEEQ_METRICS_ADDR="127.0.0.1:$RT_METRICS" "$SEEQ_BIN" "$@" >"$log" 2>&1 &
  pid=$!
  "$RT_PY" "$RT_HELPER" wait-serving "127.0.0.1:$RT_GRPC" "$pid" "$log" || { kill -9 "$pid" 2>/dev/null; return 1; }
  kill -INT "$pid"
  wait "$pid" || rc=$?
  if [ "$rc" -ne 0 ]; then _rt_say "'seeq $*' exited $rc after SIGINT (want 0)"; tail -n 30 "$log" >&2; return 1; fi
  _rt_say "served, then drained and exited 0: seeq $*"
  echo "seeq $*" >>"$RT_DIR/served"
}
_rt_wait_background() {  # a command after `serve ... &` waits for that server, as a person waits for its log line
  local pid
  for pid in $(jobs -pr); do
    "$RT_PY" "$RT_HELPER" wait-serving "127.0.0.1:$RT_GRPC" "$pid" "$RT_DIR/serve-background.log" || return 1
  done
}
seeq-steer-proxy() {
  local log="$RT_DIR/proxy.log" pid rc=0
  command seeq-steer-proxy "$@" >"$log" 2>&1 &
  pid=$!
  "$RT_PY" "$RT_HELPER" robot "$RT_PROXY" "$pid" "$log" || { kill -9 "$pid" 2>/dev/null; return 1; }
  kill -TERM "$pid"
  wait "$pid" || rc=$?
  if [ "$rc" -ne 0 ]; then _rt_say "seeq-steer-proxy exited $rc after SIGTERM (want 0)"; tail -n 30 "$log" >&2; return 1; fi
  _rt_say "the proxy served a robot, then exited 0"
  echo "seeq-steer-proxy $*" >>"$RT_DIR/served"
}
RT_SERVES=0
set -e -o pipefail
'''

# Run with the client venv's Python: waits and probes that need grpcio / openpi-client.
HELPER = r'''
import json, os, sys, time, urllib.request

def alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False

def tail(log):
    try:
        return "".join(open(log, errors="replace").readlines()[-30:])
    except OSError:
        return "(no log)"

def wait_serving(addr, pid, log, timeout=240):
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    deadline = time.monotonic() + timeout
    with grpc.insecure_channel(addr) as ch:
        stub = health_pb2_grpc.HealthStub(ch)
        while time.monotonic() < deadline:
            if not alive(pid):
                sys.exit(f"readme-doctest: the server (pid {pid}) exited before SERVING:\n{tail(log)}")
            try:
                if stub.Check(health_pb2.HealthCheckRequest(), timeout=1).status == health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                pass
            time.sleep(0.2)
    sys.exit(f"readme-doctest: no SERVING from {addr} within {timeout} s:\n{tail(log)}")

def robot(port, pid, log, timeout=120):
    """What the README says a robot gets from the proxy: the best of 8 chunks, q_values, predicted_subtask."""
    import numpy as np
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    deadline = time.monotonic() + timeout
    while True:
        if not alive(pid):
            sys.exit(f"readme-doctest: the proxy exited before serving:\n{tail(log)}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1) as r:
                if r.status == 200:
                    break
        except OSError:
            pass
        if time.monotonic() > deadline:
            sys.exit(f"readme-doctest: the proxy's /healthz did not answer within {timeout} s:\n{tail(log)}")
        time.sleep(0.2)
    rng = np.random.default_rng(0)
    obs = {"image": {c: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for c in ("cam_high", "cam_left_wrist", "cam_right_wrist")},
           "state": np.zeros(14, np.float32), "prompt": "fold the towel"}
    policy = WebsocketClientPolicy("localhost", int(port))
    for _ in range(2):
        out = policy.infer(obs)
        assert np.asarray(out["actions"]).shape == (60, 14), np.asarray(out["actions"]).shape
        assert len(out["q_values"]) == 8, out["q_values"]
        assert isinstance(out["predicted_subtask"], str), out
    print("readme-doctest: robot got", {k: np.asarray(v).shape for k, v in out.items() if k in ("actions", "q_values")})

def policy(port_file, horizon):
    sys.path.insert(0, os.environ["RT_FAKE_POLICY_DIR"])
    from fake_policy import PolicyServer, RandomPolicy
    import signal, threading
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with PolicyServer(RandomPolicy(horizon=int(horizon))) as server:
        with open(port_file + ".part", "w") as f:
            f.write(str(server.port))
        os.replace(port_file + ".part", port_file)
        stop.wait()

def model_info(addr):
    from seeq_client import CriticClient
    with CriticClient(addr, timeout=10) as c:
        i = c.model_info()
        print(json.dumps({"model_version": i.model_version, "embodiments": list(i.embodiments)}))

cmd, *args = sys.argv[1:]
{"wait-serving": lambda a, p, l: wait_serving(a, int(p), l), "robot": robot, "policy": policy,
 "model-info": model_info}[cmd](*args)
'''


# ----------------------------------------------------------------------------------------------------------------
# Parsing the README
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class Block:
    lang: str
    text: str
    line: int  # 1-based line of the opening fence

    def where(self) -> str:
        return f"README.md:{self.line} (```{self.lang})"


def parse_blocks(markdown: str) -> list[Block]:
    blocks, lang, start, body = [], None, 0, []
    for n, line in enumerate(markdown.splitlines(), 1):
        fence = re.match(r"^\s*(`{3,}|~{3,})\s*([^\s`]*)", line)
        if lang is None and fence:
            lang, start, body = fence.group(2), n, []
        elif lang is not None and re.match(r"^\s*(`{3,}|~{3,})\s*$", line):
            blocks.append(Block(lang, "\n".join(body) + "\n", start))
            lang = None
        elif lang is not None:
            body.append(line)
    assert lang is None, f"README.md:{start}: a code block is not closed"
    return blocks


BLOCKS_IN_README = parse_blocks(README.read_text())


def block(key: str) -> Block:
    lang, marker = BLOCKS[key]
    found = [b for b in BLOCKS_IN_README if b.lang == lang and marker in b.text]
    assert len(found) == 1, f"BLOCKS[{key!r}]: {len(found)} ```{lang} blocks of README.md contain {marker!r} (want 1)"
    return found[0]


# ----------------------------------------------------------------------------------------------------------------
# The fixtures: a scratch area, the client venv, ports, and running blocks
# ----------------------------------------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tail(path: Path, n: int = 40) -> str:
    try:
        return "".join(path.read_text(errors="replace").splitlines(keepends=True)[-n:])
    except OSError:
        return "(none)"


class Doc:
    """This run's scratch directory, repository view, client venv and environment."""

    def __init__(self, root: Path):
        self.root = root
        self.tmp = root / "tmp"  # what the README's /tmp/ becomes
        self.tmp.mkdir()
        self.view = root / "repo"  # the directory blocks run in
        self.view.mkdir()
        for entry in REPO.iterdir():
            if entry.name in (".git", "target", "runs", "clients"):
                continue
            (self.view / entry.name).symlink_to(entry)
        # .venv-test is the venv running this test, wherever it is; clients/ is copied so that pip builds there.
        if (self.view / ".venv-test").is_symlink():
            (self.view / ".venv-test").unlink()
        (self.view / ".venv-test").symlink_to(Path(sys.prefix))
        shutil.copytree(REPO / "clients", self.view / "clients", symlinks=True,
                        ignore=shutil.ignore_patterns(".venv", "build", "*.egg-info", "node_modules", "target", "__pycache__"))
        self.venv = DOCTEST_DIR / "venv"
        self.py = self.venv / "bin" / "python"
        self.helper = root / "helper.py"
        self.helper.write_text(HELPER)
        self.values: dict[str, str] = {"tmp": str(self.tmp)}
        self.runs = 0

    def env(self, rt_dir: Path, ports: dict[str, int]) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("SEEQ_", "VIRTUAL_ENV", "PYTHON", "HF_"))}
        env.update(
            PATH=f"{self.venv / 'bin'}{os.pathsep}{os.environ.get('PATH', '/usr/bin:/bin')}",
            SEEQ_BIN=str(SEEQ_BIN),
            HF_HOME=str(self.tmp / "hf"),
            HF_HUB_OFFLINE="1",
            SEEQ_CHECKPOINT_STORE=str(rt_dir / "store"),
            JAX_PLATFORMS="cpu",
            RT_DIR=str(rt_dir),
            RT_PY=str(self.py),
            RT_HELPER=str(self.helper),
            RT_GRPC=str(ports["grpc"]),
            RT_METRICS=str(ports["metrics"]),
            RT_PROXY=str(ports["proxy"]),
            RT_FAKE_POLICY_DIR=str(REPO / "clients" / "python" / "tests"),
            PIP_DISABLE_PIP_VERSION_CHECK="1",
        )
        return env

    def substitute(self, text: str, ports: dict[str, int]) -> str:
        values = {**self.values, **{k: str(v) for k, v in ports.items()}}
        for pattern, replacement, _why in SUBSTITUTIONS:
            if re.search(pattern, text):
                USED_SUBSTITUTIONS.add(pattern)
                text = re.sub(pattern, lambda _m, r=replacement: r.format(**values), text)
        return text

    def ports(self, **given: int) -> dict[str, int]:
        return {"grpc": free_port(), "metrics": free_port(), "proxy": free_port(), "policy": 0, **given}


USED_SUBSTITUTIONS: set[str] = set()
USED_EXCEPTIONS: set[str] = set()
RAN: set[str] = set()  # the blocks whose test passed


def strip_exceptions(text: str) -> str:
    out = []
    for line in text.splitlines():
        if line.strip() in EXCEPTIONS:
            USED_EXCEPTIONS.add(line.strip())
            out.append(f": 'not run by the doc-test: {EXCEPTIONS[line.strip()]}'")
        else:
            out.append(line)
    return "\n".join(out) + "\n"


@dataclass
class Ran:
    rc: int
    output: str
    rt_dir: Path
    ports: dict[str, int]
    env: dict[str, str]

    def served(self) -> list[str]:
        f = self.rt_dir / "served"
        return f.read_text().splitlines() if f.exists() else []


def group_alive(pgid: int) -> bool:
    """Whether a process of group `pgid` still runs (zombies, exited and not yet reaped, do not count)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


def kill_group(proc: subprocess.Popen) -> None:
    """Ends `proc` and everything it left in its process group (SIGTERM, then SIGKILL after 15 s)."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGTERM)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        proc.poll()
        if not group_alive(proc.pid):
            break
        time.sleep(0.05)
    else:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=5)


@contextlib.contextmanager
def run_sh(doc: Doc, b: Block, ports: dict[str, int] | None = None, timeout: int = BLOCK_TIMEOUT):
    """Runs sh block `b` (substituted, exceptions skipped) in its own process group; yields a Ran once the script
    has ended, with what it left in the background still running; kills the group afterwards."""
    doc.runs += 1
    rt_dir = doc.root / f"run-{doc.runs}"
    rt_dir.mkdir()
    ports = ports or doc.ports()
    script = CARGO_STANDIN + doc.substitute(strip_exceptions(b.text), ports)
    (rt_dir / "script.sh").write_text(script)
    env = doc.env(rt_dir, ports)
    log = rt_dir / "output.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(["bash", str(rt_dir / "script.sh")], cwd=doc.view, env=env, stdout=out,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            rc = -1
        output = log.read_text(errors="replace")
        if rc != 0:
            logs = "".join(f"\n--- {p.name}:\n{tail(p)}" for p in sorted(rt_dir.glob("*.log")) if p != log)
            pytest.fail(f"{b.where()} failed (exit {rc}{', timed out' if rc == -1 else ''}); script {rt_dir / 'script.sh'}\n"
                        f"{output[-6000:]}{logs}")
        yield Ran(rc, output, rt_dir, ports, env)
    finally:
        kill_group(proc)


@contextlib.contextmanager
def background_server(doc: Doc, *args: str, ports: dict[str, int] | None = None):
    """`$SEEQ_BIN serve ARGS` on loopback ports until SERVING (the server a block expects to be running)."""
    ports = ports or doc.ports()
    doc.runs += 1
    rt_dir = doc.root / f"server-{doc.runs}"
    rt_dir.mkdir()
    env = doc.env(rt_dir, ports)
    env.update(SEEQ_GRPC_ADDR=f"127.0.0.1:{ports['grpc']}", SEEQ_METRICS_ADDR=f"127.0.0.1:{ports['metrics']}")
    log = rt_dir / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([str(SEEQ_BIN), "serve", *args], env=env, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        r = subprocess.run([str(doc.py), str(doc.helper), "wait-serving", f"127.0.0.1:{ports['grpc']}", str(proc.pid), str(log)],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stdout + r.stderr
        yield {"grpc": ports["grpc"], "metrics": ports["metrics"]}
    finally:
        kill_group(proc)


def model_info(doc: Doc, grpc_port: int) -> dict:
    r = subprocess.run([str(doc.py), str(doc.helper), "model-info", f"127.0.0.1:{grpc_port}"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def ensure_client_venv(venv: Path) -> None:
    """The clients' pinned test environment (grpcio, numpy, openpi-client, ...), reused across runs while its
    requirements are unchanged; without seeq-client, which the README's pip block must install."""
    key = hashlib.sha256(CLIENT_REQUIREMENTS.read_bytes() + sys.version.encode()).hexdigest()
    marker = venv / ".readme-doctest-key"
    if not (marker.exists() and marker.read_text() == key and (venv / "bin" / "python").exists()):
        shutil.rmtree(venv, ignore_errors=True)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
        r = subprocess.run([str(venv / "bin" / "pip"), "install", "--quiet", "--disable-pip-version-check", "-r",
                            str(CLIENT_REQUIREMENTS)], capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, f"installing {CLIENT_REQUIREMENTS} into {venv} failed:\n{r.stderr[-4000:]}"
        marker.write_text(key)
    r = subprocess.run([str(venv / "bin" / "pip"), "uninstall", "--quiet", "--yes", "seeq-client"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    gone = subprocess.run([str(venv / "bin" / "python"), "-c", "import seeq_client"], capture_output=True, cwd="/")
    assert gone.returncode != 0, "seeq-client is still importable in the doc-test venv after uninstalling it"


@pytest.fixture(scope="session")
def doc(tmp_path_factory) -> Doc:
    if not SEEQ_BIN.exists():
        pytest.fail(f"the seeq binary is missing at {SEEQ_BIN}: run `cargo build` first (or set SEEQ_BIN)")
    DOCTEST_DIR.mkdir(parents=True, exist_ok=True)
    # One doc-test at a time per work tree: it shares the cached venv.
    with open(DOCTEST_DIR / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        d = Doc(tmp_path_factory.mktemp("readme"))
        ensure_client_venv(d.venv)
        yield d


@pytest.fixture(scope="session")
def demo_checkpoint(doc: Doc) -> Path:
    out = doc.root / "demo-checkpoint"
    subprocess.run([str(SEEQ_BIN), "demo-checkpoint", "--out", str(out)], check=True, capture_output=True, timeout=300)
    return out


@pytest.fixture(scope="session")
def hub_cache(doc: Doc, demo_checkpoint: Path) -> Path:
    """HF_HOME with `your-org/seeq-3b-converted` cached (the demo checkpoint's files), as hf-hub lays it out."""
    repo = doc.tmp / "hf" / "hub" / "models--your-org--seeq-3b-converted"
    commit = "0123456789abcdef0123456789abcdef01234567"
    shutil.copytree(demo_checkpoint, repo / "snapshots" / commit)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    return doc.tmp / "hf"


@pytest.fixture(scope="session")
def installed_client(doc: Doc) -> Path:
    """The README's pip block, run into the doc-test venv."""
    with run_sh(doc, block("pip_install")) as ran:
        pass
    r = subprocess.run([str(doc.py), "-c", "import seeq_client, sys; print(seeq_client.__file__)"], capture_output=True,
                       text=True, cwd="/")
    assert r.returncode == 0 and str(doc.venv) in r.stdout, f"the pip block did not install seeq-client into {doc.venv}:\n{ran.output}"
    assert (doc.venv / "bin" / "seeq-steer-proxy").exists(), "the pip block did not install the seeq-steer-proxy script"
    return doc.venv


@pytest.fixture(scope="session")
def demo_server(doc: Doc, installed_client):
    """The server the README's calling examples expect: `cargo run --release -- serve` (the demo critic)."""
    with background_server(doc) as ports:
        yield ports


@pytest.fixture(scope="session")
def converted(doc: Doc, tiny) -> Path:  # noqa: F811
    """The converter block, run on the tiny Orbax checkpoint, with a SentencePiece model as paligemma_tokenizer.model."""
    doc.values["orbax"] = str(tiny.repo)
    doc.values["norm"] = str(tiny.openpi_norm)
    train_sentencepiece(doc.view / "paligemma_tokenizer.model")
    with run_sh(doc, block("converter")):
        pass
    out = doc.tmp / "models" / "seeq-3b"
    assert (out / "model.safetensors").exists() and (out / "config.json").exists(), list(out.iterdir())
    return out


# ----------------------------------------------------------------------------------------------------------------
# 1. Every block is run or excepted; the tables are not stale
# ----------------------------------------------------------------------------------------------------------------
def test_every_block_is_run_or_excepted():
    problems = []
    for b in BLOCKS_IN_README:
        if b.lang not in ("sh", "python", "json"):
            problems.append(f"{b.where()}: label shell commands ```sh and Python ```python (both are run here) and file "
                            f"formats ```json (checked here); ```{b.lang or '(none)'} is neither run nor checked")
            continue
        keys = [k for k, (lang, marker) in BLOCKS.items() if lang == b.lang and marker in b.text]
        if len(keys) != 1:
            problems.append(f"{b.where()}: claimed by {keys or 'no entry'} of BLOCKS (want exactly one): add an entry "
                            f"and a test that runs it")
    for key in BLOCKS:
        try:
            block(key)
        except AssertionError as e:
            problems.append(str(e))
    assert not problems, "\n".join(problems)


def test_exceptions_are_in_the_readme_and_what_the_suite_does():
    text = "\n".join(b.text for b in BLOCKS_IN_README if b.lang == "sh")
    lines = [line.strip() for line in text.splitlines()]
    for line in EXCEPTIONS:
        assert lines.count(line) == 1, f"EXCEPTIONS entry {line!r} is not exactly one line of the README's sh blocks"
    suite = (REPO / "tools" / "test-all.sh").read_text()
    assert "python3 -m venv .venv-test" in suite and "-r tools/requirements-test.txt" in suite, \
        "tools/test-all.sh no longer sets up .venv-test as the README's converter set-up line does"



def test_embodiment_names_agree(demo_checkpoint):
    """The examples name one embodiment, the demo critic's (the key of its norm_stats.json)."""
    demo = set(json.loads((demo_checkpoint / "norm_stats.json").read_text()))
    assert demo == {DEMO_EMBODIMENT}, demo
    code = "\n".join(b.text for b in BLOCKS_IN_README)
    names = set(re.findall(r"--norm-stats\s+(\w+)=", code)) | set(re.findall(r"embodiment=[\"'](\w+)[\"']", code)) \
        | set(re.findall(r"--embodiment\s+(\w+)", code)) | set(re.findall(r"\"embodiment\":\s*\"(\w+)\"", code))
    assert names == demo, f"the README's examples name embodiments {sorted(names)}; the demo critic has {sorted(demo)}"


def markdown_anchors(path: Path) -> set[str]:
    anchors = set()
    for line in path.read_text().splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*$", line)
        if m:
            slug = re.sub(r"[^\w\- ]", "", m.group(1).lower().replace("`", "")).replace(" ", "-")
            anchors.add(slug)
    return anchors


def test_links_point_into_the_repository():
    """README.md and docs/ link only to files in the repository (and to headings that exist)."""
    problems = []
    for md in [README, *sorted((REPO / "docs").glob("*.md"))]:
        text = md.read_text()
        rel = md.relative_to(REPO)
        if "../shared" in text:
            problems.append(f"{rel}: refers to ../shared, which is outside the repository")
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"^[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (md.parent / path).resolve() if path else md
            if not dest.exists() or REPO.resolve() not in [dest, *dest.parents]:
                problems.append(f"{rel}: link to {target}: no such file in the repository")
            elif anchor and dest.suffix == ".md" and anchor not in markdown_anchors(dest):
                problems.append(f"{rel}: link to {target}: no such heading in {dest.name}")
    assert not problems, "\n".join(problems)


def test_repository_paths_in_the_readme_exist():
    """Paths the README names in backticks (`src/...`, `tools/...`) exist."""
    tops = ("src/", "tools/", "tests/", "config/", "proto/", "clients/", "docs/", "benches/", "docker/", "deploy/", "crates/", "assets/")
    # Made by the set-up, not committed: absent on a fresh clone until tools/buf/lint.sh has run.
    generated = {"tools/buf/node_modules"}
    missing = []
    for token in re.findall(r"`([^`\s]+)`", README.read_text()):
        token = token.rstrip(".,:;")
        if token in generated:
            continue
        if token.startswith(tops) and not any(ch in token for ch in "*{<$"):
            if not (REPO / token).exists():
                missing.append(token)
    assert not missing, f"the README names paths that do not exist: {sorted(set(missing))}"


def test_limits_table_matches_the_config():
    """### Limits and memory: every key's default is config/seeq.toml's (which a Rust test keeps equal to the code)."""
    text = README.read_text()
    section = text.split("### Limits and memory", 1)[1].split("\n#", 1)[0]
    rows = re.findall(r"^\| `(\w+)` \| (\S+) \|", section, flags=re.M)
    config = tomllib.loads((REPO / "config" / "seeq.toml").read_text())
    assert rows, "no table in ### Limits and memory"
    for key, default in rows:
        assert key in config, f"Limits table: {key} is not a key of config/seeq.toml"
        assert str(config[key]) == default, f"Limits table: {key} defaults to {config[key]}, the README says {default}"
    keys = {k for k, _ in rows}
    for required in ("max_queue", "max_batch_size", "max_request_bytes", "max_image_pixels", "max_concurrent_preprocess",
                     "max_concurrent_streams", "max_connections", "request_timeout_s", "idle_timeout_s",
                     "max_connection_age_s", "http2_keepalive_interval_s", "http2_keepalive_timeout_s",
                     "upload_timeout_s", "verify_timeout_s", "max_checkpoint_bytes", "drain_timeout_s"):
        assert required in keys, f"Limits table: {required} is missing"


# ----------------------------------------------------------------------------------------------------------------
# 2. The blocks, run
# ----------------------------------------------------------------------------------------------------------------
def test_setup_block(doc):
    with run_sh(doc, block("setup")) as ran:
        assert ran.served() == ["seeq serve"], ran.output
    RAN.add("setup")


def test_serving_block(doc, converted, hub_cache):
    with run_sh(doc, block("serving")) as ran:
        assert ran.served() == [
            "seeq serve",
            f"seeq serve --checkpoint {converted}",
            "seeq serve --checkpoint your-org/seeq-3b-converted",
            "seeq serve --config config/seeq.toml --max-batch-size 32",
        ], ran.output
    RAN.add("serving")


def test_buf_curl_block(doc, demo_server):
    buf = REPO / "tools" / "buf" / "node_modules" / ".bin" / "buf"
    pinned = json.loads((REPO / "tools" / "buf" / "package.json").read_text())["devDependencies"]["@bufbuild/buf"]
    installed = subprocess.run([str(buf), "--version"], capture_output=True, text=True).stdout.strip() if buf.exists() else ""
    if installed != pinned:  # tools/test-all.sh runs the buf lint (which installs buf) after the Python tests
        subprocess.run(["bash", str(REPO / "tools" / "buf" / "lint.sh")], check=True, capture_output=True, timeout=600)
    with run_sh(doc, block("buf_curl"), ports=doc.ports(**demo_server)) as ran:
        replies = [json.loads(m) for m in re.findall(r"^\{\n.*?^\}$", ran.output, flags=re.M | re.S)]
    assert len(replies) == 2, ran.output
    info, score = replies
    assert info["embodiments"] == [DEMO_EMBODIMENT] and info["demo"] is True, info
    # --emit-defaults: a best_index of 0 and subtask_decoded false still show
    assert score["bestIndex"] == 0 and len(score["qValues"]) == 1 and "subtaskDecoded" in score, score
    RAN.add("buf_curl")


def test_bench_block(doc, demo_server):
    with run_sh(doc, block("bench"), ports=doc.ports(**demo_server)) as ran:
        pass
    rows = re.findall(r"^(\S+) +(\d+) +(\d+) +[\d.]+ +[\d.]+ +[\d.]+ +[\d.]+ +(\S+)$", ran.output, flags=re.M)
    # in process: batched and unbatched; then --target (labelled with its address), whose mean batch is read from
    # --metrics-url
    assert [r[0] for r in rows] == ["batched", "unbatched", f"127.0.0.1:{demo_server['grpc']}"], ran.output
    assert all(int(req) > 0 and int(err) == 0 for _, req, err, _b in rows), ran.output
    assert "first error" not in ran.output, ran.output
    assert re.fullmatch(r"\d+\.\d\d", rows[2][3]), f"no mean batch from --metrics-url: {rows[2]}"
    RAN.add("bench")


def test_pip_install_block(installed_client):
    RAN.add("pip_install")


def run_python(doc: Doc, b: Block, ports: dict[str, int]) -> str:
    doc.runs += 1
    rt_dir = doc.root / f"run-{doc.runs}"
    rt_dir.mkdir()
    script = rt_dir / "block.py"
    script.write_text(doc.substitute(b.text, ports))
    r = subprocess.run([str(doc.py), str(script)], cwd=doc.view, env=doc.env(rt_dir, ports), capture_output=True,
                       text=True, timeout=BLOCK_TIMEOUT)
    assert r.returncode == 0, f"{b.where()} failed (exit {r.returncode}); script {script}\n{r.stdout}\n{r.stderr}"
    return r.stdout


def test_python_block(doc, demo_server):
    out = run_python(doc, block("python_score"), doc.ports(**demo_server))
    assert out.strip().startswith("["), out  # print(result.q_values, result.subtask)
    RAN.add("python_score")


def test_python_block_against_a_converted_checkpoint(doc, installed_client, converted):
    """The same snippet against the converter's output: the embodiment it names is the converter's."""
    with background_server(doc, "--checkpoint", str(converted)) as ports:
        run_python(doc, block("python_score"), doc.ports(**ports))


def test_proxy_block(doc, demo_server):
    rt = doc.root / "policy"
    rt.mkdir()
    port_file = rt / "port"
    env = doc.env(rt, doc.ports(**demo_server))
    policy = subprocess.Popen([str(doc.py), str(doc.helper), "policy", str(port_file), "60"], env=env,
                              stdout=open(rt / "policy.log", "wb"), stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not port_file.exists():
            assert policy.poll() is None and time.monotonic() < deadline, tail(rt / "policy.log")
            time.sleep(0.1)
        ports = doc.ports(**demo_server, policy=int(port_file.read_text()))
        with run_sh(doc, block("proxy"), ports=ports) as ran:
            assert len(ran.served()) == 1, ran.output
    finally:
        kill_group(policy)
    RAN.add("proxy")


def test_train_block(doc):
    with run_sh(doc, block("train")) as ran:
        # the server started with `&` is still up: the pushes landed, staged; the demo critic still serves
        info = model_info(doc, ran.ports["grpc"])
    assert info["model_version"].startswith("demo-") and "-step-" not in info["model_version"], info
    # versions are <run>-step-NNNNNN, <run> = `out`'s name and a random suffix (src/train/trainer.rs); the list
    # shows both as staged
    staged = re.findall(r"^(demo-[0-9a-f]{8}-step-0000[12]0)\s+staged\b", ran.output, re.M)
    assert len(staged) == 2 and staged[0][:13] == staged[1][:13], ran.output[-4000:]
    runs = doc.view / "runs" / "demo" / "checkpoints"
    assert sorted(p.name for p in runs.iterdir()) == ["last", "step-000010", "step-000020"], ran.output[-4000:]
    assert "pushed checkpoint" in ran.output, ran.output[-4000:]
    report = json.loads((doc.view / "runs" / "demo-eval" / "eval.json").read_text())
    assert report["episodes"] == [3] and report["frames"] > 0, report
    assert (doc.view / "runs" / "demo-eval" / "plots" / "episode_000003.png").is_file()
    RAN.add("train")


def test_sim_block(doc, installed_client):
    with run_sh(doc, block("sim")) as ran:
        info = model_info(doc, ran.ports["grpc"])
    # the built-in sim critic served, then base and steered evaluated on the same episodes
    assert info["model_version"].startswith("sim-"), info
    rows = {line.split()[0]: line.split() for line in ran.output.splitlines() if line.split()[:1] in (["base"], ["steered"])}
    assert set(rows) == {"base", "steered"} and rows["base"][1] == rows["steered"][1] == "4", ran.output[-4000:]
    assert (doc.view / "sim-eval" / "success.png").is_file() and (doc.view / "sim-eval" / "value-curve.png").is_file()
    RAN.add("sim")


def test_score_cli_block(doc):
    with run_sh(doc, block("score_cli")) as ran:
        pass
    out = json.loads([line for line in ran.output.splitlines() if line.startswith("{")][-1])
    assert len(out["q_values"]) == 4 and 0 <= out["best_index"] < 4, out
    RAN.add("score_cli")


def test_converter_block(converted):
    stats = json.loads((converted / "norm_stats.json").read_text())
    assert set(stats) == {DEMO_EMBODIMENT}, stats
    RAN.add("converter")


def test_request_json_block(doc):
    """The request file format: the README's example is a real request, accepted by `seeq score`."""
    b = block("request_json")
    body = json.loads(b.text)
    d = doc.root / "request-json"
    d.mkdir()
    fixtures = REPO / "tests" / "fixtures" / "requests"
    for name, src in (("base.png", "base.png"), ("left.png", "left.png"), ("right.png", "left.png")):
        shutil.copy(fixtures / src, d / name)
    assert set(body["images"].values()) == {"base.png", "left.png", "right.png"}, body["images"]
    (d / "request.json").write_text(b.text)
    ckpt = d / "demo"
    subprocess.run([str(SEEQ_BIN), "demo-checkpoint", "--out", str(ckpt)], check=True, capture_output=True, timeout=300)
    r = subprocess.run([str(SEEQ_BIN), "score", "--checkpoint", str(ckpt), "--request", str(d / "request.json")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert len(out["q_values"]) == len(body["candidates"]) and out["subtask"] == body["subtask"], out
    assert out["subtask_decoded"] is False, out
    # every key the fixture request uses is documented by the example
    fixture_keys = set(json.loads((fixtures / "demo_request.json").read_text()))
    assert fixture_keys <= set(body), fixture_keys - set(body)
    RAN.add("request_json")


def test_zz_all_blocks_ran_and_tables_are_current():
    """Last in this file: every block's test ran (and passed), and no table entry is stale."""
    missing = set(BLOCKS) - RAN
    if missing:
        pytest.fail(f"blocks whose test did not pass in this session: {sorted(missing)}")
    unused = [p for p, _r, _w in SUBSTITUTIONS if p not in USED_SUBSTITUTIONS]
    assert not unused, f"SUBSTITUTIONS entries that match no block (stale): {unused}"
    assert USED_EXCEPTIONS == set(EXCEPTIONS), f"EXCEPTIONS never met: {set(EXCEPTIONS) - USED_EXCEPTIONS}"
