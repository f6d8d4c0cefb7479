"""What `seeq train` and `seeq eval` leave behind, read by independent tools:
- the TensorBoard event files, by TensorBoard's own reader (the `tensorboard` package's EventAccumulator): every
  logged step's scalars are there, and equal to the run's metrics.jsonl;
- `seeq eval`'s summary, recomputed from its per-frame output with numpy and scipy.

Run: .venv-test/bin/python -m pytest -q tools/tests/test_training_outputs.py   (needs the seeq binary: `cargo
build`, or SEEQ_BIN).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

REPO = Path(__file__).resolve().parents[2]
SEEQ = os.environ.get("SEEQ_BIN", str(REPO / "target" / "debug" / "seeq"))

TAGS = {
    "loss/total": "loss",
    "loss/td": "td_loss",
    "loss/ntp": "ntp_loss",
    "optim/lr": "lr",
    "optim/grad_norm": "grad_norm",
    "q/td_target_mean": "td_target_mean",
    "q/mean": "q_mean",
    "q/std": "q_std",
    "perf/steps_per_s": "steps_per_s",
}


def run(*args: str) -> None:
    subprocess.run([SEEQ, *args], check=True, timeout=600, stdin=subprocess.DEVNULL)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("tensorboard")
    run("demo-dataset", "--out", str(work / "ds"), "--episodes", "2")
    out = work / "run"
    run("train", "--dataset", str(work / "ds"), "--out", str(out), "--steps", "4", "--batch-size", "2",
        "--trainable", "heads", "--log-every", "1")
    return out


def test_tensorboard_reads_every_logged_step_with_the_values_of_metrics_jsonl(trained: Path) -> None:
    records = [json.loads(line) for line in (trained / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3, 4]
    runs = list((trained / "tensorboard").iterdir())
    assert len(runs) == 1 and runs[0].name.startswith("events.out.tfevents.")
    events = EventAccumulator(str(trained / "tensorboard"))
    events.Reload()
    assert set(events.Tags()["scalars"]) == set(TAGS)
    for tag, key in TAGS.items():
        scalars = events.Scalars(tag)
        assert [s.step for s in scalars] == [1, 2, 3, 4], tag
        for scalar, record in zip(scalars, records):
            # Event files hold float32.
            assert scalar.value == pytest.approx(record[key], rel=1e-6, abs=1e-30), (tag, scalar, record)
    assert all(s.value > 0 for s in events.Scalars("loss/td"))
    for plot in ("loss.png", "q.png"):
        assert (trained / "plots" / plot).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", plot


def test_the_eval_summary_is_what_its_frames_say(trained: Path) -> None:
    out = trained.parent / "eval"
    run("eval", "--checkpoint", str(trained / "checkpoints" / "last"), "--dataset", str(trained.parent / "ds"),
        "--episodes", "1", "--stride", "4", "--out", str(out))
    report = json.loads((out / "eval.json").read_text())
    frames = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert report["episodes"] == [1] and report["frames"] == len(frames) > 2
    assert all(f["episode_index"] == 1 and f["frame"] % 4 == 0 for f in frames)
    q = np.array([f["q"] for f in frames])
    target = np.array([f["target"] for f in frames])
    returns = np.array([f["mc_return"] for f in frames])
    assert report["td_mse"] == pytest.approx(float(np.mean((q - target) ** 2)), rel=1e-9)
    assert report["q_return_correlation"] == pytest.approx(scipy.stats.pearsonr(q, returns).statistic, rel=1e-9)
    assert report["q_mean"] == pytest.approx(float(q.mean()), rel=1e-9)
    assert report["q_std"] == pytest.approx(float(q.std()), rel=1e-9)
    exact = [f["decoded"].strip() == f["annotated"].strip() for f in frames]
    assert report["subtask"]["frames"] == len(frames)
    assert report["subtask"]["exact_match"] == pytest.approx(sum(exact) / len(exact))
    # The demo dataset caches 8 candidates per frame: the demonstration against them.
    versus = [f["versus"] for f in frames]
    assert report["candidates"]["candidates"] == 8 and all(v[2] == 8 for v in versus)
    assert report["candidates"]["demo_beats_all"] == pytest.approx(np.mean([v[0] for v in versus]))
    assert report["candidates"]["demo_beats_fraction"] == pytest.approx(np.mean([v[1] for v in versus]))
    # The discounted return: gamma^(150 Hz * seconds to the subtask's end), in (0, 1].
    assert np.all((returns > 0) & (returns <= 1))
    for plot in ("episode_000001.png", "q_vs_return.png"):
        assert (out / "plots" / plot).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", plot
