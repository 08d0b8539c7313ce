"""A lockstep stack run gives the same episode returns as the direct loop (same algo, seed, env)."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def returns(run_dir: Path) -> list[str]:
    with (run_dir / "metrics.csv").open() as f:
        return [r["return"] for r in csv.DictReader(f)]


@pytest.mark.parametrize(
    "env, algo, steps",
    [
        ("cartpole", "rdqn-cea", 700),
        ("pendulum", "ddpg", 800),
        ("cartpole", "sac", 700),
        ("pendulum", "sac-per", 800),
        ("cartpole", "ppo", 700),
        ("pendulum", "ppo", 800),
        ("cartpole", "mbpo", 700),
    ],
)
def test_stack_and_direct_loop_learn_the_same(tmp_path: Path, env: str, algo: str, steps: int) -> None:
    # learning starts inside the short run
    sets = ["--set", "rollout_steps=256"] if algo == "ppo" else ["--set", "warmup=100"]
    stack, direct = tmp_path / "stack", tmp_path / "direct"
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "run_stack.py"),
            "--env",
            env,
            "--algo",
            algo,
            "--steps",
            str(steps),
            "--seed",
            "5",
            "--run-dir",
            str(stack),
            "--no-progress",
            *sets,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=os.environ.copy(),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "cea_app.train_direct",
            "--env",
            env,
            "--algo",
            algo,
            "--steps",
            str(steps),
            "--seed",
            "5",
            "--run-dir",
            str(direct),
            *sets,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=os.environ.copy(),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    a, b = returns(stack), returns(direct)
    assert len(a) >= 3 and a == b
