"""`seeq train`'s TensorBoard event files, read by TensorBoard's own reader (the `tensorboard` package's
EventAccumulator): every logged step's scalars are there, and equal to the run's metrics.jsonl.

Run: .venv-test/bin/python -m pytest -q tools/tests/test_tensorboard.py   (needs the seeq binary: `cargo build`,
or SEEQ_BIN).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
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
