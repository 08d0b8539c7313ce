"""The experiment grid: tiny cells complete, a second run skips them, an interrupted cell resumes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GRID = [sys.executable, "-m", "cea_app.grid"]


def states(out: Path) -> dict[str, dict]:
    return {c["name"]: c for c in json.loads((out / "grid.json").read_text())["cells"]}


def test_a_grid_of_two_tiny_cells_completes_and_is_then_skipped(tmp_path: Path) -> None:
    grid = tmp_path / "g.json"
    grid.write_text(
        json.dumps(
            [
                {"task": "cartpole", "algos": ["rdqn"], "seeds": [0], "steps": 200, "args": ["--set", "hidden=8"]},
                {
                    "task": "pendulum",
                    "algos": ["ppo"],
                    "seeds": [1],
                    "steps": 300,
                    "args": ["--set", "rollout_steps=64"],
                },
            ]
        )
    )
    out = tmp_path / "out"
    r = subprocess.run(
        [*GRID, "--out", str(out), "--grid", str(grid), "--direct"], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    s = states(out)
    assert {k: v["state"] for k, v in s.items()} == {"cartpole/rdqn/seed-0": "done", "pendulum/ppo/seed-1": "done"}
    assert json.loads((out / "pendulum/ppo/seed-1/summary.json").read_text())["steps"] == 300
    again = subprocess.run(
        [*GRID, "--out", str(out), "--grid", str(grid), "--direct"], capture_output=True, text=True, timeout=30
    )
    assert again.returncode == 0 and "2/2 done, 0 failed, 0 running" in again.stdout
    assert states(out)["cartpole/rdqn/seed-0"]["wall_s"] == s["cartpole/rdqn/seed-0"]["wall_s"]  # not run again
    part = subprocess.run(  # a sitting on a part of the grid keeps the other cells' records
        [*GRID, "--out", str(out), "--grid", str(grid), "--direct", "--tasks", "pendulum"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert part.returncode == 0 and "1/1 done" in part.stdout
    assert states(out)["cartpole/rdqn/seed-0"] == s["cartpole/rdqn/seed-0"]  # kept, unchanged


def test_an_interrupted_stack_cell_resumes_from_its_checkpoint(tmp_path: Path) -> None:
    grid = tmp_path / "g.json"
    steps = 3000
    grid.write_text(
        json.dumps(
            [{"task": "cartpole", "algos": ["rdqn"], "seeds": [3], "steps": steps, "args": ["--set", "hidden=8"]}]
        )
    )
    out, cell = tmp_path / "out", tmp_path / "out" / "cartpole/rdqn/seed-3"
    base = str(40 + os.getpid() % 50)
    cmd = [*GRID, "--out", str(out), "--grid", str(grid), "--domain-base", base]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list((cell / "checkpoints").glob("step-*.ckpt")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "run the same command again" in err
    assert states(out)["cartpole/rdqn/seed-3"]["state"] == "queued"
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    resumed_at = states(out)["cartpole/rdqn/seed-3"]["resumed_at"]
    assert 0 < resumed_at < steps  # it went on from the checkpoint, not from 0
    assert json.loads((cell / "summary.json").read_text())["steps"] == steps


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--tasks", "mars"], "valid: highway, sumo"),
        (["--algos", "dqn"], "valid: rdqn"),
        (["--seeds", "x"], "1-7, 42,43 or both"),
        (["--tasks", "pendulum", "--algos", "rdqn"], "no cell"),
    ],
)
def test_bad_names_get_one_line(tmp_path: Path, args: list[str], needle: str) -> None:
    r = subprocess.run([*GRID, "--out", str(tmp_path), *args], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_the_paper_protocol_is_one_switch_recorded_and_not_mixed(tmp_path: Path, monkeypatch, capsys) -> None:
    from cea_app import grid as g

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    cells = g.expand(g.PAPER_PROTOCOL_GRID)
    assert {(c.task, c.steps) for c in cells} == {("highway", 20_000), ("sumo", 60_000), ("pendulum", 60_000)}
    assert len(cells) == 16 + 16 + 28
    cmd = g.command(cells[0], tmp_path / "c", direct=True, protocol="paper")
    assert cmd[cmd.index("--preset") + 1] == "paper"
    sumo = g.Cell("sumo", "rdqn", 42, 100)
    ours = g.command(sumo, tmp_path / "s", direct=True)
    assert ours[ours.index("--preset") + 1] == "sumo-rl"  # ours: the paper's task, our protocol
    out = tmp_path / "out"
    # the -cea cells need the pre-trained STA: one line with the command that makes it
    with pytest.raises(SystemExit) as stop:
        g.main(["--out", str(out), "--preset", "paper", "--algos", "rdqn-cea"])
    err = capsys.readouterr().err
    assert stop.value.code == 2
    assert "cea-train-sta --env highway --preset paper" in err and len(err.strip().splitlines()) == 1  # the first
    # a folder of one protocol refuses the other
    g.Grid(g.expand(g.PAPER_PROTOCOL_GRID), out, 1, True, 60, "paper").save()
    assert json.loads((out / "grid.json").read_text())["protocol"] == "paper"
    with pytest.raises(ValueError, match="holds cells run under --preset paper, not our protocol"):
        g.Grid(cells, out, 1, True, 60, "")
    # a task the preset does not cover
    with pytest.raises(SystemExit):
        g.main(["--out", str(tmp_path / "o2"), "--preset", "paper", "--tasks", "cartpole"])
    assert "--preset paper covers highway, lunar, pendulum, sumo, not cartpole" in capsys.readouterr().err
