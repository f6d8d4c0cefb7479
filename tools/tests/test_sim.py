"""`seeq sim eval`'s numbers and the README's steering recipe, checked from outside:
- every arm's 95% interval is the Wilson score interval as scipy computes it (`binomtest(...).proportion_ci`);
- `tools/sim-recipe.sh` at a tiny scale (2 recorded episodes, 2 training steps per objective, 2 evaluated
  episodes) runs every step of the recipe: record, train SeeQ / subtask SARSA / task MC, serve all three,
  evaluate every arm; its eval.json has the contract's shape and its plots are PNGs.

Run: .venv-test/bin/python -m pytest -q tools/tests/test_sim.py   (needs the seeq binary: `cargo build`, or
SEEQ_BIN).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import scipy.stats

REPO = Path(__file__).resolve().parents[2]
SEEQ = os.environ.get("SEEQ_BIN", str(REPO / "target" / "debug" / "seeq"))
ARM_KEYS = {"episodes", "successes", "success_rate", "ci95", "mean_subtasks_completed"}


def wilson(successes: int, n: int) -> tuple[float, float]:
    ci = scipy.stats.binomtest(successes, n).proportion_ci(confidence_level=0.95, method="wilson")
    return ci.low, ci.high


def test_base_arm_interval_is_scipys_wilson_interval(tmp_path: Path) -> None:
    for episodes in (7, 40):
        out = subprocess.run(
            [SEEQ, "sim", "eval", "--episodes", str(episodes), "--seed", "11", "--json", "--plots", str(tmp_path)],
            check=True, capture_output=True, text=True, timeout=600,
        )
        arm = json.loads(out.stdout)["arms"]["base"]
        assert set(arm) == ARM_KEYS
        assert arm["episodes"] == episodes
        assert arm["success_rate"] == arm["successes"] / episodes
        lo, hi = wilson(arm["successes"], episodes)
        assert abs(arm["ci95"][0] - lo) < 1e-9 and abs(arm["ci95"][1] - hi) < 1e-9, (arm, lo, hi)


def test_the_recipe_runs_end_to_end_at_a_tiny_scale(tmp_path: Path) -> None:
    env = dict(os.environ, SEEQ_BIN=SEEQ, OUT=str(tmp_path / "sim"), RECORD_EPISODES="2", STEPS="2",
               BATCH_SIZE="4", EVAL_EPISODES="2", BASE_PORT=str(20000 + os.getpid() % 20000))
    out = subprocess.run(["bash", str(REPO / "tools" / "sim-recipe.sh")], env=env, check=True,
                         capture_output=True, text=True, timeout=1200)
    report = json.loads((tmp_path / "sim" / "eval.json").read_text())
    assert sorted(report["arms"]) == ["base", "mc", "sarsa", "seeq"]
    for name, arm in report["arms"].items():
        assert set(arm) == ARM_KEYS, name
        assert arm["episodes"] == 2, name
        assert all(abs(a - b) < 1e-9 for a, b in zip(arm["ci95"], wilson(arm["successes"], 2))), (name, arm)
    for name in ("base", "seeq", "sarsa", "mc"):
        assert any(line.split()[:1] == [name] for line in out.stdout.splitlines()), out.stdout
    for png in ("success.png", "value-curve.png"):
        assert (tmp_path / "sim" / "eval" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    # Each objective's run was trained with its objective.
    for objective in ("seeq-td-bon", "subtask-sarsa", "task-mc"):
        resolved = (tmp_path / "sim" / objective / "checkpoints" / "last" / "train.toml").read_text()
        assert f'objective = "{objective}"' in resolved, resolved
