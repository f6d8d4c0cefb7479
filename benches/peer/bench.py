#!/usr/bin/env python3
"""seeq-serve against the Python peer, side by side, in one command (issue 9).

    python3 benches/peer/bench.py PRESET [--runs K] [--threads T] [--json OUT.json]

PRESET is a `seeq demo-checkpoint --preset` name: demo (tiny), small (165M), seeq3b (2.92B, ~12 GB of f32).

What it measures, on one random checkpoint of that preset, with one set of raw inputs (three random 224x224
uint8 camera images, the task "fold the towel", N=8 random candidate chunks of H x 14 raw actions drawn inside
the norm stats' q01..q99, all H steps valid):

  project  `seeq serve` (release build, f32, CPU, every other setting at its default but request_timeout_s),
           called through the project's Python client (clients/python, CriticClient.score) over real gRPC on
           localhost: (a) the subtask given, (b) the subtask decoded. One warm-up call, then K timed calls per
           case. "whole call" is the client's wall time (proto encoding, gRPC, preprocessing, the batcher's
           max_batch_delay_ms wait, the passes, the answer). The per-pass split comes from the server's
           Prometheus histograms seeq_pass_duration_seconds{pass="prefix"|"decode"|"suffix"}: /metrics is
           scraped before and after each call and the _sum delta is that call's pass time.
  peer     benches/peer/peer.py (PyTorch + transformers, f32, CPU, sdpa) on REQ.npz files built from the SAME
           raw inputs the way the server preprocesses them (check_parity.request_from_raw: the images at the
           model's size, x/255*2-1; tokenization with the checkpoint's tokenizer.json; quantile normalization
           with its norm_stats.json), same K, same thread count. Its stages are timed inside the model (inputs
           already preprocessed), so its "whole call" has no transport or preprocessing in it.
  parity   max|q_peer - q_project| / max|q_project| <= 1e-3 (f32) for (a) and (b), and for (b) the decoded
           subtask: the peer's ids decoded the server's way (skip special tokens, trimmed) must equal the text
           the server returned, and their count the server's seeq_subtask_tokens_decoded_total delta per call.
           Any mismatch: the table is still printed, then the script exits 1.
  roofline the best f32 GEMM rate that torch (MKL) or candle (benches/gemm.rs, the project's own GEMMs)
           reaches at the same thread count on the model's main shapes: the Gemma MLP over the prefix, the
           SigLIP MLP over 3 x 256 image tokens, the Gemma MLP over the suffix (N x (H+1) rows); and the
           decode step's LM-head GEMV (1 x hidden x vocab, memory-bound).
  FLOPs    counted from the checkpoint's config.json and the token counts: 2*m*n*k per matmul, attention's two
           matmuls counted over the keys each query may see (the prefix's ar-mask, each candidate's own
           segment + the prefix); SigLIP with its patch embedding and the projector; decode steps with their
           LM head; norms, softmax and activations not counted.

It prints one table (prefix, decode (case b), suffix, whole call (a), whole call (b); project ms, peer ms,
ratio, GFLOP/s of each, % of roofline), the machine, the versions and the parameter count; `--json` writes every
number (each run, both sides).

Steps: the peer venv (.venv-peer: benches/peer/requirements.txt + requirements-bench.txt, --no-deps; the client
put on its path by a .pth file) is made if missing and this script re-runs itself in it; `cargo build --locked
--release --bin seeq` (skipped with --seeq-bin); `seeq demo-checkpoint --preset PRESET`; `seeq serve` on free
localhost ports until it logs SERVING; the project's calls; the server stopped (before the peer runs, so the two
never share the machine or its memory; also on any failure); the peer; the GEMMs. Everything from the build on
runs holding /tmp/seeq-cpu.lock (fcntl.flock), the lock this machine's builds and benchmarks share.
"""

import argparse
import contextlib
import fcntl
import hashlib
import json
import os
import platform
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
LOCK_PATH = "/tmp/seeq-cpu.lock"
PRESETS = ("demo", "small", "seeq3b")
DEFAULT_RUNS = {"demo": 5, "small": 5, "seeq3b": 2}
REQUIREMENTS = [os.path.join(HERE, "requirements.txt"), os.path.join(HERE, "requirements-bench.txt")]
CLIENT_DIR = os.path.join(REPO, "clients", "python")
IN_VENV_ENV = "SEEQ_BENCH_IN_VENV"

N_CANDIDATES = 8
TASK = "fold the towel"
SUBTASK = "grasp the left corner"
Q_REL_TOL = 1e-3  # f32 on both sides; measured parity against transformers is ~1e-6
SERVING_LINE = "model loaded and warmed up: SERVING"
# The server's only non-default setting: a seeq3b call on a small CPU takes longer than the default 30 s.
REQUEST_TIMEOUT_S = 3600
CASES = ("a", "b")
CASE_NAMES = {"a": "subtask given", "b": "subtask decoded"}


def log(msg):
    print(f"[bench] {msg}", file=sys.stderr, flush=True)


class BenchError(SystemExit):
    """A failure that ends the run with a message (exit status 1)."""

    def __init__(self, msg):
        super().__init__(f"bench: FAILED: {msg}")


# ------------------------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------------------------
def default_threads():
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog="See the module docstring (and benches/peer/README.md) for what is measured.")
    p.add_argument("preset", choices=PRESETS, help="seeq demo-checkpoint --preset")
    p.add_argument("--runs", type=int, help="timed calls per case after one warm-up (default 5; seeq3b 2)")
    p.add_argument("--threads", type=int, default=default_threads(),
                   help="threads of the server (RAYON_NUM_THREADS), the peer and the GEMMs (default: the cores "
                        "this process may run on, %(default)s here)")
    p.add_argument("--json", help="write every number here")
    p.add_argument("--seeq-bin", help="use this seeq binary instead of building target/release/seeq")
    p.add_argument("--work", help="keep the checkpoint, requests, results and server log here (default: a "
                                  "temporary folder, removed at the end); a checkpoint already there, written "
                                  "by the same binary for the same preset, is reused")
    p.add_argument("--venv", default=os.path.join(REPO, ".venv-peer"), help="the peer venv (default %(default)s)")
    p.add_argument("--python", default=shutil.which("python3.11") or sys.executable,
                   help="the Python that makes the venv (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random inputs")
    p.add_argument("--serve-timeout", type=float, default=1800,
                   help="seconds to wait for the server to load and warm up")
    p.add_argument("--prepare", action="store_true",
                   help="only make the venv and build the binary (so that a later run finds the machine ready)")
    args = p.parse_args(argv)
    if args.runs is None:
        args.runs = DEFAULT_RUNS[args.preset]
    if args.runs < 1 or args.threads < 1:
        p.error("--runs and --threads must be at least 1")
    return args


# ------------------------------------------------------------------------------------------------------------
# The lock shared with the machine's builds and benchmarks
# ------------------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def machine_lock():
    """Holds /tmp/seeq-cpu.lock (flock(1)'s lock: the same one `flock /tmp/seeq-cpu.lock cmd` takes)."""
    with open(LOCK_PATH, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log(f"waiting for {LOCK_PATH} (another build or benchmark holds it)...")
            t = time.monotonic()
            fcntl.flock(f, fcntl.LOCK_EX)
            log(f"got {LOCK_PATH} after {time.monotonic() - t:.0f} s")
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def run_checked(cmd, what, **kw):
    log(f"{what}: {' '.join(cmd)}")
    r = subprocess.run(cmd, **kw)
    if r.returncode != 0:
        raise BenchError(f"{what} exited {r.returncode}")
    return r


# ------------------------------------------------------------------------------------------------------------
# Step 1: the peer venv (standard library only: runs before the venv exists)
# ------------------------------------------------------------------------------------------------------------
def venv_python(venv):
    return os.path.join(venv, "bin", "python")


def venv_stamp():
    """What the venv was made from: the requirement files and where the client lives."""
    h = hashlib.sha256()
    for path in REQUIREMENTS:
        with open(path, "rb") as f:
            h.update(f.read())
    h.update(CLIENT_DIR.encode())
    return h.hexdigest()


def ensure_venv(args):
    """Makes the peer venv if missing or made from other requirements; returns its python."""
    stamp_path = os.path.join(args.venv, ".seeq-bench-stamp")
    stamp = venv_stamp()
    py = venv_python(args.venv)
    if os.path.exists(py) and os.path.exists(stamp_path) and open(stamp_path).read().strip() == stamp:
        return py
    with machine_lock():
        t = time.monotonic()
        if not os.path.exists(py):
            run_checked([args.python, "-m", "venv", args.venv], "venv")
        # --no-deps: the pins are the whole environment (torch's CPU-usable subset of its CUDA dependencies;
        # benches/peer/README.md says why).
        cmd = [py, "-m", "pip", "install", "--disable-pip-version-check", "--no-deps"]
        for path in REQUIREMENTS:
            cmd += ["-r", path]
        run_checked(cmd, "pip install (about 4.3 GB, 1-2 minutes)")
        # The project's client from the source tree, as `pip install -e` would have it, without writing build
        # files into clients/python.
        site = subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                              capture_output=True, text=True, check=True).stdout.strip()
        with open(os.path.join(site, "seeq_client_source.pth"), "w") as f:
            f.write(CLIENT_DIR + "\n")
        run_checked([py, "-c", "import torch, transformers, tokenizers, safetensors, numpy, grpc, seeq_client"],
                    "venv import check")
        with open(stamp_path, "w") as f:
            f.write(stamp + "\n")
        log(f"venv ready in {time.monotonic() - t:.0f} s: {args.venv}")
    return py


def reexec_in_venv(py, argv):
    if os.environ.get(IN_VENV_ENV) == "1":
        raise BenchError(f"re-ran in {py} but sys.prefix is {sys.prefix}")
    os.environ[IN_VENV_ENV] = "1"
    os.execv(py, [py, os.path.abspath(__file__)] + argv)


def in_venv(venv):
    return os.path.realpath(sys.prefix) == os.path.realpath(venv)


# ------------------------------------------------------------------------------------------------------------
# Step 2-3: the binary and the checkpoint
# ------------------------------------------------------------------------------------------------------------
def build_seeq():
    """`cargo build --locked --release --bin seeq`, and the candle GEMM bench of the roofline (the caller holds
    the machine lock)."""
    t = time.monotonic()
    run_checked(["cargo", "build", "--locked", "--release", "--bin", "seeq"], "build", cwd=REPO)
    run_checked(["cargo", "bench", "--locked", "--bench", "gemm", "--no-run"], "build", cwd=REPO)
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(REPO, "target"))
    log(f"build done in {time.monotonic() - t:.0f} s")
    return os.path.join(target, "release", "seeq")


def file_sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_checkpoint(seeq, preset, work):
    """`seeq demo-checkpoint --preset` into work/checkpoint-PRESET, reused when the same binary wrote it."""
    out = os.path.join(work, f"checkpoint-{preset}")
    stamp_path = os.path.join(work, f"checkpoint-{preset}.stamp")
    stamp = f"{preset} {file_sha256(seeq)}"
    if os.path.exists(os.path.join(out, "config.json")) and os.path.exists(stamp_path) \
            and open(stamp_path).read().strip() == stamp:
        log(f"reusing {out}")
        return out
    shutil.rmtree(out, ignore_errors=True)
    t = time.monotonic()
    run_checked([seeq, "demo-checkpoint", "--out", out, "--preset", preset], "checkpoint")
    with open(stamp_path, "w") as f:
        f.write(stamp + "\n")
    log(f"checkpoint written in {time.monotonic() - t:.0f} s")
    return out


def parameter_count(ckpt):
    """Elements of every tensor in the checkpoint's safetensors files (read from their headers)."""
    index = os.path.join(ckpt, "model.safetensors.index.json")
    if os.path.exists(index):
        with open(index) as f:
            files = sorted(set(json.load(f)["weight_map"].values()))
    else:
        files = ["model.safetensors"]
    total = 0
    for fn in files:
        with open(os.path.join(ckpt, fn), "rb") as f:
            header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
        for name, t in header.items():
            if name != "__metadata__":
                n = 1
                for d in t["shape"]:
                    n *= d
                total += n
    return total


# ------------------------------------------------------------------------------------------------------------
# Step 4: the server
# ------------------------------------------------------------------------------------------------------------
def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """`seeq serve` on a checkpoint, on free localhost ports; stopped by stop() (SIGTERM, then SIGKILL)."""

    def __init__(self, seeq, ckpt, threads, log_path):
        self.grpc_port, self.metrics_port = free_port(), free_port()
        while self.metrics_port == self.grpc_port:
            self.metrics_port = free_port()
        self.log_path = log_path
        cmd = [seeq, "--log-format", "text", "serve", "--checkpoint", ckpt,
               "--grpc-addr", f"127.0.0.1:{self.grpc_port}", "--metrics-addr", f"127.0.0.1:{self.metrics_port}",
               "--request-timeout-s", str(REQUEST_TIMEOUT_S)]
        env = dict(os.environ, RAYON_NUM_THREADS=str(threads), RUST_LOG="info")
        log(f"server: RAYON_NUM_THREADS={threads} {' '.join(cmd)} (log: {log_path})")
        self.log_file = open(log_path, "wb")
        self.proc = subprocess.Popen(cmd, stdout=self.log_file, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True)

    @property
    def target(self):
        return f"127.0.0.1:{self.grpc_port}"

    def log_tail(self, lines=30):
        with open(self.log_path, errors="replace") as f:
            return "".join(f.readlines()[-lines:])

    def wait_serving(self, timeout):
        t = time.monotonic()
        while time.monotonic() - t < timeout:
            if self.proc.poll() is not None:
                raise BenchError(f"the server exited {self.proc.returncode} before SERVING:\n{self.log_tail()}")
            with open(self.log_path, errors="replace") as f:
                if SERVING_LINE in f.read():
                    log(f"server SERVING after {time.monotonic() - t:.1f} s")
                    return time.monotonic() - t
            time.sleep(0.2)
        raise BenchError(f"the server was not SERVING within {timeout} s:\n{self.log_tail()}")

    def metrics(self):
        with urllib.request.urlopen(f"http://127.0.0.1:{self.metrics_port}/metrics", timeout=30) as r:
            return parse_prometheus(r.read().decode())

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                log("server did not stop on SIGTERM within 60 s: SIGKILL")
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.log_file.close()


METRIC_LINE = re.compile(r"^([A-Za-z_:][A-Za-z0-9_:]*)(\{.*\})?\s+(\S+)")
LABEL = re.compile(r'([A-Za-z_][A-Za-z0-9_]*)="((?:[^"\\]|\\.)*)"')


def parse_prometheus(text):
    """{(name, ((label, value), ...)): float} of a Prometheus text exposition."""
    out = {}
    for line in text.splitlines():
        m = METRIC_LINE.match(line)
        if not m or line.startswith("#"):
            continue
        labels = tuple(sorted(LABEL.findall(m.group(2) or "")))
        try:
            out[(m.group(1), labels)] = float(m.group(3))
        except ValueError:
            pass
    return out


def metric_delta(before, after, name, **labels):
    """after - before of one series; the labels given must match, others (none expected) are summed."""
    want = set(labels.items())
    total = 0.0
    for (n, ls), v in after.items():
        if n == name and want <= set(ls):
            total += v - before.get((n, ls), 0.0)
    return total


# ------------------------------------------------------------------------------------------------------------
# Step 5: the project's calls
# ------------------------------------------------------------------------------------------------------------
def make_inputs(ckpt, info, seed):
    """The raw inputs of both cases: images {camera: HxWx3 uint8}, candidates N x H x D (raw actions, float32)."""
    import numpy as np

    with open(os.path.join(ckpt, "norm_stats.json")) as f:
        norm_stats = json.load(f)
    if len(info.embodiments) != 1:
        raise BenchError(f"the checkpoint has embodiments {info.embodiments}; the bench expects one")
    embodiment = info.embodiments[0]
    q = norm_stats[embodiment]["actions"]
    q01, q99 = np.asarray(q["q01"], np.float32), np.asarray(q["q99"], np.float32)
    if q01.ndim == 2:
        q01, q99 = q01[: info.action_horizon], q99[: info.action_horizon]
    rng = np.random.default_rng(seed)
    size = info.image_size
    images = {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in info.camera_names}
    # Mostly inside q01..q99, a few beyond (clipped by the normalization), as real chunks are.
    u = rng.uniform(-0.1, 1.1, (N_CANDIDATES, info.action_horizon, info.action_dim)).astype(np.float32)
    candidates = (q01 + (q99 - q01) * u).astype(np.float32)
    return {"images": images, "candidates": candidates, "embodiment": embodiment,
            "valid_steps": info.action_horizon, "task": TASK}


PASSES = ("prefix", "decode", "suffix")
SERVER_HISTOGRAMS = {  # mean per call over the timed calls, from the _sum/_count deltas
    "request": ("seeq_request_duration_seconds", {"rpc": "ScoreCandidates"}),
    "preprocess": ("seeq_preprocess_duration_seconds", {}),
    "queue": ("seeq_queue_duration_seconds", {}),
    "inference": ("seeq_inference_duration_seconds", {}),
}


def time_project(server, client, inputs, subtask, runs):
    """One warm-up call, then `runs` timed calls; /metrics scraped around each timed call."""
    kw = dict(task=inputs["task"], subtask=subtask, embodiment=inputs["embodiment"],
              valid_steps=inputs["valid_steps"], image_format="raw")
    client.score(inputs["images"], inputs["candidates"], **kw)  # warm-up
    time.sleep(0.3)  # the request histogram is recorded as the answer leaves
    first = server.metrics()
    walls, passes, results = [], {p: [] for p in PASSES}, []
    for _ in range(runs):
        before = server.metrics()
        t = time.perf_counter()
        r = client.score(inputs["images"], inputs["candidates"], **kw)
        walls.append((time.perf_counter() - t) * 1e3)
        # The passes are recorded before the answer is sent, so this scrape has them.
        after = server.metrics()
        for p in PASSES:
            n = metric_delta(before, after, "seeq_pass_duration_seconds_count", **{"pass": p})
            s = metric_delta(before, after, "seeq_pass_duration_seconds_sum", **{"pass": p})
            if n not in (0, 1):
                raise BenchError(f"{n:g} {p} passes recorded for one call: is another client using the server?")
            passes[p].append(s * 1e3 if n else 0.0)
        results.append(r)
    if not any(passes["prefix"]):
        raise BenchError("the server exported no seeq_pass_duration_seconds (a binary older than that metric?)")
    time.sleep(0.3)
    last = server.metrics()
    server_means = {}
    for key, (name, labels) in SERVER_HISTOGRAMS.items():
        n = metric_delta(first, last, name + "_count", **labels)
        s = metric_delta(first, last, name + "_sum", **labels)
        server_means[key] = s / n * 1e3 if n else None
    tokens = metric_delta(first, last, "seeq_subtask_tokens_decoded_total")
    q = [r.q_values for r in results]
    spread = max(float(abs(x - q[-1]).max()) for x in q)
    r = results[-1]
    return {
        "wall_ms": walls,
        "wall_median_ms": statistics.median(walls),
        "passes_ms": passes,
        "passes_median_ms": {p: statistics.median(v) for p, v in passes.items()},
        "server_mean_ms": server_means,
        "subtask_tokens_per_call": tokens / runs,
        "q_values": [float(x) for x in r.q_values],
        "q_spread_across_runs": spread,
        "subtask": r.subtask,
        "subtask_decoded": bool(r.subtask_decoded),
        "model_version": r.model_version,
    }


def run_project(seeq, ckpt, work, args):
    """Starts the server, times both cases, stops the server (also on failure)."""
    from seeq_client import CriticClient

    server = Server(seeq, ckpt, args.threads, os.path.join(work, "server.log"))
    try:
        ready_s = server.wait_serving(args.serve_timeout)
        with CriticClient(server.target, timeout=None, retries=0) as client:
            info = client.model_info()
            if N_CANDIDATES > info.max_candidates:
                raise BenchError(f"the server takes at most {info.max_candidates} candidates")
            inputs = make_inputs(ckpt, info, args.seed)
            out = {"ready_s": ready_s, "model_info": {k: getattr(info, k) for k in (
                "model_version", "camera_names", "action_dim", "action_horizon", "image_size",
                "max_subtask_tokens", "demo")}}
            for case, subtask in (("a", SUBTASK), ("b", None)):
                log(f"project ({case}) {CASE_NAMES[case]}: 1 warm-up + {args.runs} calls")
                out[case] = time_project(server, client, inputs, subtask, args.runs)
                if out[case]["subtask_decoded"] != (subtask is None):
                    raise BenchError(f"case ({case}): the server says subtask_decoded="
                                     f"{out[case]['subtask_decoded']}")
        return out, inputs
    finally:
        server.stop()
        log("server stopped")


# ------------------------------------------------------------------------------------------------------------
# Step 6: the peer
# ------------------------------------------------------------------------------------------------------------
def write_requests(ckpt, inputs, work):
    """REQ.npz of both cases, from the raw inputs, preprocessed as the server does it."""
    import numpy as np

    sys.path.insert(0, HERE)
    import check_parity

    paths = {}
    for case, subtask in (("a", SUBTASK), ("b", None)):
        req = check_parity.request_from_raw(ckpt, inputs["images"], inputs["task"], subtask,
                                            inputs["candidates"], inputs["valid_steps"], inputs["embodiment"])
        paths[case] = os.path.join(work, f"req-{case}.npz")
        np.savez(paths[case], **req)
    return paths


def run_peer(ckpt, requests, work, args):
    out = {}
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    for case in CASES:
        result = os.path.join(work, f"peer-{case}.json")
        log(f"peer ({case}) {CASE_NAMES[case]}: 1 warm-up + {args.runs} runs")
        run_checked([sys.executable, os.path.join(HERE, "peer.py"), "--checkpoint", ckpt, "--request",
                     requests[case], "--runs", str(args.runs), "--threads", str(args.threads), "--out", result],
                    f"peer ({case})", env=env, stdout=subprocess.DEVNULL)
        with open(result) as f:
            out[case] = json.load(f)
    return out


# ------------------------------------------------------------------------------------------------------------
# Step 7: parity
# ------------------------------------------------------------------------------------------------------------
def compare(ckpt, project, peer):
    """Q-values of both cases within Q_REL_TOL of each other; the decoded subtask the same on both sides."""
    import numpy as np
    from tokenizers import Tokenizer

    out, failures = {}, []
    for case in CASES:
        qp = np.asarray(project[case]["q_values"], np.float64)
        qr = np.asarray(peer[case]["q_values"], np.float64)
        if qp.shape != qr.shape:
            failures.append(f"({case}): {qr.size} peer Q-values, {qp.size} project Q-values")
            out[case] = {"ok": False}
            continue
        rel = float(np.max(np.abs(qp - qr)) / np.max(np.abs(qp)))
        ok = rel <= Q_REL_TOL
        out[case] = {"max_abs_dq": float(np.max(np.abs(qp - qr))), "max_abs_q": float(np.max(np.abs(qp))),
                     "rel": rel, "ok": ok}
        if not ok:
            failures.append(f"({case}): max|dq|/max|q| = {rel:.3e} > {Q_REL_TOL:g}")
    ids = peer["b"]["decoded_ids"] or []
    text = Tokenizer.from_file(os.path.join(ckpt, "tokenizer.json")).decode(ids, skip_special_tokens=True).strip()
    served = project["b"]["subtask"]
    count = project["b"]["subtask_tokens_per_call"]
    out["b"].update({"peer_ids": ids, "peer_text": text, "project_text": served,
                     "project_tokens_per_call": count,
                     "subtask_ok": text == served and count == len(ids)})
    if text != served:
        failures.append(f"(b): decoded subtask {text!r} (peer) != {served!r} (project)")
    if count != len(ids):
        failures.append(f"(b): {len(ids)} subtask tokens decoded by the peer, {count:g} by the project")
    return out, failures


# ------------------------------------------------------------------------------------------------------------
# Step 8: the roofline
# ------------------------------------------------------------------------------------------------------------
def roofline_worker():
    """In a fresh interpreter of the venv: argv = [shapes JSON, threads, out path]."""
    import torch

    shapes, threads, out = json.loads(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    results = []
    with torch.inference_mode():
        for s in shapes:
            a, b = torch.randn(s["m"], s["k"]), torch.randn(s["k"], s["n"])
            c = torch.empty(s["m"], s["n"])
            for _ in range(2):
                torch.matmul(a, b, out=c)
            times, start = [], time.perf_counter()
            while len(times) < 3 or time.perf_counter() - start < 1.0:
                t = time.perf_counter()
                torch.matmul(a, b, out=c)
                times.append(time.perf_counter() - t)
            best = min(times)
            flops = 2 * s["m"] * s["n"] * s["k"]
            results.append(dict(s, best_ms=best * 1e3, median_ms=statistics.median(times) * 1e3,
                                reps=len(times), gflops=flops / best / 1e9))
    with open(out, "w") as f:
        json.dump({"threads": threads, "torch": torch.__version__,
                   "mkl": torch.backends.mkl.is_available(), "shapes": results}, f, indent=2)


def gemm_shapes(cfg, tokens):
    t, v = cfg["text_config"], cfg["vision_config"]
    return [
        {"name": "gemma mlp (prefix)", "m": tokens["prefix_a"], "k": t["hidden_size"], "n": t["intermediate_size"]},
        {"name": "siglip mlp", "m": tokens["image"], "k": v["hidden_size"], "n": v["intermediate_size"]},
        {"name": "gemma mlp (suffix)", "m": tokens["suffix"], "k": t["hidden_size"], "n": t["intermediate_size"]},
        {"name": "lm head gemv (decode)", "m": 1, "k": t["hidden_size"], "n": t["vocab_size"]},
    ]


def run_roofline(shapes, work, args):
    """The best rate of torch's GEMMs and of candle's (the project's own, `cargo bench --bench gemm`) on the
    same shapes and threads: either library may be the faster on a given CPU."""
    out = os.path.join(work, "roofline.json")
    code = f"import sys; sys.path.insert(0, {HERE!r}); import bench; bench.roofline_worker()"
    log(f"roofline: {len(shapes)} GEMM shapes, {args.threads} threads, torch")
    run_checked([sys.executable, "-c", code, json.dumps(shapes), str(args.threads), out], "roofline")
    with open(out) as f:
        r = json.load(f)
    candle_out = os.path.join(work, "roofline-candle.json")
    log("roofline: the same shapes through candle (cargo bench --bench gemm)")
    run_checked(["cargo", "bench", "--locked", "--bench", "gemm", "--", json.dumps(shapes), candle_out],
                "roofline (candle)", cwd=REPO, env=dict(os.environ, RAYON_NUM_THREADS=str(args.threads)))
    with open(candle_out) as f:
        r["candle_shapes"] = json.load(f)["shapes"]
    r["best_gflops"] = max(s["gflops"] for s in r["shapes"] + r["candle_shapes"])
    return r


# ------------------------------------------------------------------------------------------------------------
# Step 9: FLOPs
# ------------------------------------------------------------------------------------------------------------
def token_counts(cfg, requests, peer):
    """The sequence lengths the FLOPs follow, from the requests the peer scored (identical to the server's)."""
    import numpy as np

    v, seeq = cfg["vision_config"], cfg["seeq"]
    with np.load(requests["a"]) as a, np.load(requests["b"]) as b:
        cams = int(a["pixels"].shape[0])
        task = int(a["task_len"])
        subtask = int(a["text_ids"].size) - task
        n, _, _ = a["actions"].shape
        valid = int(a["valid_steps"])
        assert int(b["text_ids"].size) == task
    per_image = (v["image_size"] // v["patch_size"]) ** 2
    image = cams * per_image
    decoded = len(peer["b"]["decoded_ids"] or [])
    return {
        "cameras": cams, "per_image": per_image, "image": image, "task": task, "subtask_given": subtask,
        "decoded": decoded, "budget_stop": decoded == seeq["max_subtask_tokens"],
        "prefix_a": image + task + subtask + 1,  # + "\n"
        "prefix_b": image + task,
        "candidates": int(n), "valid_steps": valid, "suffix": int(n) * (valid + 1),
    }


def stage_flops(cfg, tokens):
    """FLOPs of each stage (2*m*n*k per matmul; attention over the keys each query may see)."""
    t, v = cfg["text_config"], cfg["vision_config"]
    D, I, L = t["hidden_size"], t["intermediate_size"], t["num_hidden_layers"]
    H, Hkv, hd, V = t["num_attention_heads"], t["num_key_value_heads"], t["head_dim"], t["vocab_size"]
    dv, iv, Lv = v["hidden_size"], v["intermediate_size"], v["num_hidden_layers"]
    P, patch, ch = tokens["per_image"], v["patch_size"], v.get("num_channels", 3)
    A = cfg["seeq"]["action_dim"]

    per_token = 2 * D * H * hd + 2 * 2 * D * Hkv * hd + 2 * H * hd * D + 3 * 2 * D * I  # q, k, v, o; gate, up, down

    def gemma(n_tokens, sum_keys):
        return L * (n_tokens * per_token + 4 * H * hd * sum_keys)  # QK^T and AV

    def prefix_keys(bidirectional, causal):  # bidirectional tokens see each other; causal token i sees B + i
        return bidirectional * bidirectional + causal * bidirectional + causal * (causal + 1) // 2

    siglip_image = (2 * P * ch * patch * patch * dv  # patch embedding
                    + Lv * (4 * 2 * P * dv * dv + 2 * 2 * P * dv * iv + 4 * P * P * dv)
                    + 2 * P * dv * D)  # projector
    vision = tokens["cameras"] * siglip_image
    bi = tokens["image"] + tokens["task"]
    prefix_a = vision + gemma(tokens["prefix_a"], prefix_keys(bi, tokens["subtask_given"] + 1))
    prefix_b = vision + gemma(tokens["prefix_b"], prefix_keys(bi, 0))
    m = tokens["decoded"]
    fed = m + 1  # every decoded token, then "\n"
    decode_keys = fed * tokens["prefix_b"] + fed * (fed + 1) // 2
    logits = m if tokens["budget_stop"] else m + 1  # the budget-stopped last token's logits are never needed
    decode = gemma(fed, decode_keys) + logits * 2 * D * V

    def suffix(ctx):
        n, s = tokens["candidates"], tokens["valid_steps"]
        keys = n * (s * (ctx + s) + (ctx + s + 1))  # actions see the prefix and the action block; CLS also itself
        return gemma(n * (s + 1), keys) + 2 * n * s * A * D + 2 * n * D  # + action_proj, q_head

    suffix_a = suffix(tokens["prefix_a"])
    suffix_b = suffix(tokens["prefix_b"] + fed)
    return {"vision": vision, "prefix_a": prefix_a, "prefix_b": prefix_b, "decode": decode,
            "suffix_a": suffix_a, "suffix_b": suffix_b,
            "call_a": prefix_a + suffix_a, "call_b": prefix_b + decode + suffix_b}


# ------------------------------------------------------------------------------------------------------------
# Step 9: the table
# ------------------------------------------------------------------------------------------------------------
def table_rows(project, peer, flops, roofline):
    pa, pb = project["a"], project["b"]
    ra, rb = peer["a"]["median_ms"], peer["b"]["median_ms"]
    rows = [
        ("prefix (a)", pa["passes_median_ms"]["prefix"], ra["prefix"], flops["prefix_a"]),
        ("decode (b)", pb["passes_median_ms"]["decode"], rb["decode"], flops["decode"]),
        ("suffix (a)", pa["passes_median_ms"]["suffix"], ra["suffix"], flops["suffix_a"]),
        ("whole call (a)", pa["wall_median_ms"], ra["total"], flops["call_a"]),
        ("whole call (b)", pb["wall_median_ms"], rb["total"], flops["call_b"]),
    ]
    out = []
    for name, proj_ms, peer_ms, f in rows:
        g = lambda ms: f / (ms * 1e6) if ms > 0 else float("nan")
        out.append({"stage": name, "project_ms": proj_ms, "peer_ms": peer_ms,
                    "ratio": proj_ms / peer_ms if peer_ms > 0 else float("nan"), "gflop": f / 1e9,
                    "project_gflops": g(proj_ms), "peer_gflops": g(peer_ms),
                    "project_pct_roofline": 100 * g(proj_ms) / roofline["best_gflops"],
                    "peer_pct_roofline": 100 * g(peer_ms) / roofline["best_gflops"]})
    return out


def format_report(r):
    lines = []
    m, v = r["machine"], r["versions"]
    lines.append(f"seeq-serve vs the Python peer: preset {r['preset']} ({r['parameters']:,} parameters), "
                 f"f32, CPU, {r['threads']} threads, N={r['candidates']} candidates x {r['valid_steps']} steps, "
                 f"3 raw {r['image_size']}x{r['image_size']} images, medians of {r['runs']} runs after 1 warm-up")
    lines.append(f"machine: {m['cpu']}, {m['cores']} cores ({m['usable_cores']} usable), {m['mem_gib']:.0f} GiB; "
                 f"load average before timing {m['loadavg_before']}")
    lines.append(f"versions: {v['seeq']} (git {v['git_sha'][:12]}{' + uncommitted changes' if v['git_dirty'] else ''}),"
                 f" torch {v['torch']}, transformers {v['transformers']}, python {v['python']}")
    lines.append("")
    hdr = f"{'stage':16s} {'project ms':>11s} {'peer ms':>10s} {'ratio':>7s} {'GFLOP':>9s} " \
          f"{'proj GFLOP/s':>12s} {'peer GFLOP/s':>12s} {'proj % roof':>11s} {'peer % roof':>11s}"
    lines.append(hdr)
    lines.append("-" * len(hdr))
    for row in r["table"]:
        lines.append(f"{row['stage']:16s} {row['project_ms']:11.2f} {row['peer_ms']:10.2f} {row['ratio']:7.2f} "
                     f"{row['gflop']:9.3f} {row['project_gflops']:12.2f} {row['peer_gflops']:12.2f} "
                     f"{row['project_pct_roofline']:10.1f}% {row['peer_pct_roofline']:10.1f}%")
    lines.append("")
    rf = r["roofline"]
    lines.append(f"roofline: {rf['best_gflops']:.1f} GFLOP/s (best f32 GEMM of torch {rf['torch']} with MKL "
                 f"{'on' if rf['mkl'] else 'off'} and of candle, {rf['threads']} threads); per shape, torch / candle:")
    for s, c in zip(rf["shapes"], rf["candle_shapes"]):
        lines.append(f"  {s['name']:24s} [{s['m']} x {s['k']}] @ [{s['k']} x {s['n']}]: {s['gflops']:8.2f} / "
                     f"{c['gflops']:8.2f} GFLOP/s ({s['best_ms']:.3f} / {c['best_ms']:.3f} ms best of {s['reps']} / "
                     f"{c['reps']})")
    tk = r["tokens"]
    lines.append(f"tokens: prefix (a) {tk['prefix_a']} = {tk['image']} image + {tk['task']} task + "
                 f"{tk['subtask_given']} subtask + 1; prefix (b) {tk['prefix_b']}; decoded {tk['decoded']}"
                 f"{' (budget stop)' if tk['budget_stop'] else ''} + 1; suffix {tk['suffix']} = "
                 f"{tk['candidates']} x ({tk['valid_steps']} + 1)")
    for case in CASES:
        p = r["project"][case]
        passes = sum(p["passes_median_ms"].values())
        sm = p["server_mean_ms"]
        fmt = lambda x: "n/a" if x is None else f"{x:.2f}"
        lines.append(f"project ({case}): whole call {p['wall_median_ms']:.2f} ms at the client = passes "
                     f"{passes:.2f} + {p['wall_median_ms'] - passes:.2f} ms rest (server means: request "
                     f"{fmt(sm['request'])}, preprocess {fmt(sm['preprocess'])}, queue {fmt(sm['queue'])} incl. the "
                     f"batch delay, inference {fmt(sm['inference'])}); peer ({case}) whole call = its model stages")
    pr = r["parity"]
    lines.append(f"parity (f32, limit {Q_REL_TOL:g}): max|dq|/max|q| (a) {pr['a'].get('rel', float('nan')):.2e}, "
                 f"(b) {pr['b'].get('rel', float('nan')):.2e}; decoded subtask "
                 f"{'equal' if pr['b'].get('subtask_ok') else 'DIFFERENT'}: {pr['b'].get('project_text')!r} "
                 f"({len(pr['b'].get('peer_ids', []))} tokens)")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------------------
# Machine and versions
# ------------------------------------------------------------------------------------------------------------
def machine_info():
    cpu = platform.processor() or "unknown"
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    mem = 0.0
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/meminfo") as f:
            mem = int(f.readline().split()[1]) / 2**20
    return {"cpu": cpu, "cores": os.cpu_count(), "usable_cores": default_threads(), "mem_gib": mem,
            "kernel": platform.release()}


def loadavg():
    with contextlib.suppress(OSError):
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    return "unknown"


def seeq_versions(seeq):
    env = dict(os.environ, GIT_OPTIONAL_LOCKS="0")  # read-only: no index refresh
    git = lambda *a: subprocess.run(["git", "-C", REPO, *a], capture_output=True, text=True, env=env)
    sha = git("rev-parse", "HEAD").stdout.strip() or "unknown"
    dirty = git("diff", "--quiet", "HEAD", "--").returncode != 0
    version = subprocess.run([seeq, "--version"], capture_output=True, text=True).stdout.strip()
    return {"seeq": version, "git_sha": sha, "git_dirty": dirty, "seeq_bin": os.path.abspath(seeq)}


# ------------------------------------------------------------------------------------------------------------
# Main
# ------------------------------------------------------------------------------------------------------------
def bench(args, work):
    with machine_lock():
        seeq = args.seeq_bin or build_seeq()
        if not os.access(seeq, os.X_OK):
            raise BenchError(f"no seeq binary at {seeq}")
        if args.prepare:
            log("prepared: venv and binary ready")
            return 0
        versions = seeq_versions(seeq)
        ckpt = write_checkpoint(seeq, args.preset, work)
        with open(os.path.join(ckpt, "config.json")) as f:
            cfg = json.load(f)
        load_before = loadavg()
        if load_before != "unknown" and float(load_before.split()[0]) > 1.0:
            log(f"WARNING: load average {load_before} before timing (the build's own load decays slowly; "
                "if nothing else runs, this is harmless)")
        project, inputs = run_project(seeq, ckpt, work, args)
        requests = write_requests(ckpt, inputs, work)
        # transformers loads the project's checkpoint as written (src/demo.rs tests what it needs).
        peer = run_peer(ckpt, requests, work, args)
        tokens = token_counts(cfg, requests, peer)
        roofline = run_roofline(gemm_shapes(cfg, tokens), work, args)
        load_after = loadavg()

    parity, failures = compare(ckpt, project, peer)
    flops = stage_flops(cfg, tokens)
    versions.update({k: peer["a"]["versions"][k] for k in ("torch", "transformers", "python", "numpy")})
    report = {
        "preset": args.preset, "runs": args.runs, "threads": args.threads, "candidates": N_CANDIDATES,
        "valid_steps": inputs["valid_steps"], "image_size": cfg["vision_config"]["image_size"],
        "task": TASK, "subtask": SUBTASK, "seed": args.seed,
        "parameters": parameter_count(ckpt),
        "machine": dict(machine_info(), loadavg_before=load_before, loadavg_after=load_after),
        "versions": versions,
        "server_settings": {"request_timeout_s": REQUEST_TIMEOUT_S, "RAYON_NUM_THREADS": args.threads,
                            "other": "defaults (f32, cpu)"},
        "tokens": tokens, "flops": flops, "roofline": roofline,
        "project": project, "peer": peer, "parity": parity, "parity_failures": failures,
    }
    report["table"] = table_rows(project, peer, flops, roofline)
    print(format_report(report), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
            f.write("\n")
        log(f"wrote {args.json}")
    if failures:
        for msg in failures:
            print(f"PARITY FAILED {msg}", file=sys.stderr)
        return 1
    return 0


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    py = ensure_venv(args)
    if not in_venv(args.venv):
        reexec_in_venv(py, argv)
    # From here on: the venv's interpreter. SIGTERM / SIGHUP unwind like Ctrl-C, so the server is stopped.
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda s, _f: sys.exit(128 + s))
    work = args.work or tempfile.mkdtemp(prefix="seeq-bench-")
    os.makedirs(work, exist_ok=True)
    try:
        return bench(args, work)
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
