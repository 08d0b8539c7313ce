"""The grid report: Table 2 by hand on a synthetic folder, bad folders left out, every figure drawn."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cea_app.report import ema

ROOT = Path(__file__).resolve().parents[2]


def fake_run(path: Path, returns: list[float], steps_each: int = 10, interrupted: str = "") -> None:
    path.mkdir(parents=True)
    with (path / "metrics.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "step", "return", "length", "wall_s", "fallbacks", "pool_real", "pool_cf"])
        for i, r in enumerate(returns):
            w.writerow([i, (i + 1) * steps_each, r, steps_each, 0.1, 0, (i + 1) * steps_each, i])
    (path / "summary.json").write_text(json.dumps({"steps": len(returns) * steps_each, "interrupted": interrupted}))


def test_table2_by_hand_and_bad_folders_left_out(tmp_path: Path) -> None:
    grid = tmp_path / "grid"
    fake_run(grid / "pendulum/sac/seed-1", [float(x) for x in range(1, 21)])  # 20 episodes
    fake_run(grid / "pendulum/sac/seed-2", [10.0] * 10)
    fake_run(grid / "pendulum/ppo/seed-1", [1.0, 2.0])  # asked for 100 steps below: incomplete
    fake_run(grid / "pendulum/ppo/seed-2", [1.0, 2.0], interrupted="SIGINT")  # not in grid.json: by its summary
    bad = grid / "pendulum/ddpg/seed-1"
    bad.mkdir(parents=True)
    (bad / "metrics.csv").write_text("episode,step,return\n0,oops,1\n")
    (bad / "summary.json").write_text("{}")
    cells = [{"name": "pendulum/ppo/seed-1", "steps": 100}, {"name": "pendulum/sac/seed-1", "steps": 200}]
    (grid / "grid.json").write_text(json.dumps({"cells": cells}))
    r = subprocess.run(
        [sys.executable, "-m", "cea_app.report", "--grid", str(grid)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    rows = {row["algo"]: row for row in csv.DictReader((grid / "report" / "table2.csv").open())}
    assert set(rows) == {"sac"}
    means, stds, finals = (json.loads(rows["sac"][k]) for k in ("mean", "std", "final"))
    one = np.arange(1.0, 21.0)
    assert means == pytest.approx([10.5, 10.0]) and stds == pytest.approx([one.std(), 0.0])
    assert finals == pytest.approx([19.5, 10.0])  # the last 10 %: 2 of 20 episodes, 1 of 10
    # smoothed: the mean over the two seeds for the first 10 episodes (the shorter run's), then EMA 0.05
    curve = ema((np.arange(1.0, 11.0) + 10.0) / 2)
    smoothed = [float(rows["sac"][k]) for k in ("smoothed_mean", "smoothed_std", "smoothed_final")]
    assert smoothed == pytest.approx([curve.mean(), curve.std(), curve[-1]], rel=1e-5)
    md = (grid / "report" / "report.md").read_text()
    assert "| sac | 10.2 (10.0 to 10.5, n=2) |" in md and "-624.6 / 401.7 / -345.7" in md  # beside the paper's
    assert f"| {curve.mean():.1f} / {curve.std():.1f} / {curve[-1]:.1f} |" in md
    assert "Protocol: **ours**" in md  # grid.json records no other protocol
    assert "pendulum/ppo/seed-1: incomplete: 20 of 100 steps" in md
    assert "pendulum/ppo/seed-2: interrupted (SIGINT) at 20 steps" in md
    assert "pendulum/ddpg/seed-1: metrics.csv unreadable" in md
    assert (grid / "report" / "curves_pendulum.png").stat().st_size > 0
    assert (grid / "report" / "pool_pendulum.png").stat().st_size > 0


def test_ema_by_hand() -> None:
    np.testing.assert_allclose(ema(np.array([0.0, 1.0, 1.0]), 0.5), [0.0, 0.5, 0.75])


def test_an_empty_grid_exits_1(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "cea_app.report", "--grid", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1 and "no usable run" in r.stderr


def test_every_figure_from_a_tiny_grid(tmp_path: Path) -> None:
    """Real cells through the stack: CEA with PER on a discrete task, CEA on a box task."""
    common = ["--set", "hidden=16", "--set", "cea.pretrain_updates=5"]
    grid = [
        {"task": "cartpole", "algos": ["rdqn-cea-per"], "seeds": [0], "steps": 400,
         "args": [*common, "--set", "warmup=32", "--set", "memory_size=1000", "--set", "cea.pretrain_transitions=60",
                  "--set", "cea.interval_steps=20"]},
        {"task": "pendulum", "algos": ["ddpg-cea"], "seeds": [0], "steps": 600,
         "args": [*common, "--set", "warmup=64", "--set", "buffer_size=2000", "--set", "cea.pretrain_transitions=100",
                  "--set", "cea.interval_steps=50"]},
    ]  # fmt: skip
    (tmp_path / "g.json").write_text(json.dumps(grid))
    out = tmp_path / "out"
    base = str(20 + os.getpid() % 40)
    g = subprocess.run(
        [sys.executable, "-m", "cea_app.grid", "--out", str(out), "--grid", str(tmp_path / "g.json"),
         "--domain-base", base],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert g.returncode == 0, g.stderr
    r = subprocess.run(
        [sys.executable, "-m", "cea_app.report", "--grid", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    want = {"curves", "pool", "priorities", "sta"}
    made = {p.name for p in (out / "report").glob("*.png")}
    assert {f"{k}_cartpole.png" for k in want} <= made
    assert {f"{k}_pendulum.png" for k in ("curves", "pool", "sta", "cf_actions")} <= made
