"""cea-train-rollout end to end on short episodes: labels, rounds, checkpoints that
evaluate.py reads, a resume that labels nothing twice, and a folder of another task refused."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

TASK = (
    "--seconds", "200", "--observation", "traffic", "--action-mask", "--reward", "halting",
    "--demand-per-episode", "--min-phase-s", "20", "--detection-m", "300",
)  # fmt: skip


def _run(script: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", f"cea_app.{script.removesuffix('.py')}", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_two_rounds_resume_and_evaluate(tmp_path: Path) -> None:
    out = tmp_path / "run"
    fit = ("--seeds", "30100-30102", "--rounds", "2", "--horizon", "3", "--set", "batch_size=4", "--set", "epochs=2")
    r = _run("train_rollout.py", "--out", str(out), *fit, "--scenario-dir", str(tmp_path), *TASK)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = [json.loads(x) for x in r.stdout.splitlines() if x.startswith("{")]
    episodes = [x for x in lines if "seed" in x]
    assert sorted(x["seed"] for x in episodes) == [30100, 30101, 30102]
    assert [x["round"] for x in episodes] == [0, 0, 1]  # seeds split evenly over the rounds
    rows = sum(x["rows"] for x in episodes)
    assert rows > 0 and all(x["rows"] > 0 for x in episodes)
    for f in sorted((out / "labels").glob("seed-*.jsonl")):
        first = json.loads(f.read_text().splitlines()[0])
        assert len(first["costs"]) == 4 and min(first["costs"]) >= 0
    ckpts = sorted((out / "checkpoints").glob("step-*.ckpt"))
    assert len(ckpts) == 2 and ckpts[-1].name == f"step-{rows:09d}.ckpt"
    summary = json.loads((out / "summary.json").read_text())
    assert [x["rows"] for x in summary["rounds"]][-1] == rows

    again = _run("train_rollout.py", "--out", str(out), *fit, "--scenario-dir", str(tmp_path), *TASK)
    assert again.returncode == 0, again.stderr[-2000:]
    assert not [x for x in again.stdout.splitlines() if '"seed"' in x]  # every episode was labelled already

    ev = _run("evaluate.py", "--checkpoint", str(ckpts[-1]), "--seeds", "10000", "--json",
              "--scenario-dir", str(tmp_path), *TASK)  # fmt: skip
    assert ev.returncode == 0, ev.stderr[-2000:]
    summary_row = json.loads(ev.stdout.splitlines()[-1])
    assert summary_row["trip_delay"] > 0 and summary_row["arrived_total"] > 0

    other = _run("train_rollout.py", "--out", str(out), *fit, "--scenario-dir", str(tmp_path),
                 *TASK[:-2], "--detection-m", "200")  # fmt: skip
    assert other.returncode == 2 and "another task" in other.stderr
    policy = _run("train_rollout.py", "--out", str(out), *fit, "--continuation", "policy",
                  "--scenario-dir", str(tmp_path), *TASK)  # fmt: skip
    assert policy.returncode == 2 and "another task" in policy.stderr

    # one step of policy iteration over the fitted controller, counting time lost
    look = _run("evaluate.py", "--lookahead", "2", "--continuation", str(ckpts[-1]), "--rollout-cost", "delay",
                "--seeds", "10000", "--json", "--scenario-dir", str(tmp_path), *TASK)  # fmt: skip
    assert look.returncode == 0, look.stderr[-2000:]
    assert json.loads(look.stdout.splitlines()[-1])["trip_delay"] > 0


def test_policy_iteration_rounds_record_their_task(tmp_path: Path) -> None:
    out = tmp_path / "pi"
    r = _run("train_rollout.py", "--out", str(out), "--seeds", "30200-30201", "--rounds", "2", "--horizon", "3",
             "--continuation", "policy", "--rollout-cost", "delay", "--set", "batch_size=4", "--set", "epochs=2",
             "--scenario-dir", str(tmp_path), *TASK)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    task = json.loads((out / "task.json").read_text())
    assert task["continuation"] == "policy" and task["rollout_cost"] == "delay"
    ckpts = sorted((out / "checkpoints").glob("step-*.ckpt"))
    lines = [json.loads(x) for x in r.stdout.splitlines() if x.startswith("{")]
    episodes = {x["round"]: x["rows"] for x in lines if "seed" in x}
    fits = [x for x in lines if "val_loss" in x]
    # round 0 continues with longest-queue; round 1 with round 0's fit, and is fitted on its own rows
    assert len(ckpts) == 2 and [f["rows"] for f in fits] == [episodes[0], episodes[1]]

    more = _run("train_rollout.py", "--out", str(tmp_path / "pi2"), "--seeds", "30202", "--rounds", "1",
                "--horizon", "3", "--continuation", "policy", "--start-from", str(ckpts[-1]), "--set",
                "batch_size=4", "--set", "epochs=2", "--scenario-dir", str(tmp_path), *TASK)  # fmt: skip
    assert more.returncode == 0, more.stderr[-2000:]
    assert json.loads((tmp_path / "pi2" / "task.json").read_text())["start_from"] == str(ckpts[-1].resolve())
    bad = _run("train_rollout.py", "--out", str(tmp_path / "pi3"), "--start-from", str(out / "task.json"),
               "--scenario-dir", str(tmp_path), *TASK)  # fmt: skip
    assert bad.returncode == 2 and "--start-from" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_the_lookahead_reference_runs_and_names_what_it_needs(tmp_path: Path) -> None:
    ev = _run("evaluate.py", "--lookahead", "2", "--seeds", "10000", "--json", "--scenario-dir", str(tmp_path), *TASK)
    assert ev.returncode == 0, ev.stderr[-2000:]
    row = json.loads(ev.stdout.splitlines()[-1])
    assert row["controller"] == "lookahead-2" and row["trip_delay"] > 0 and row["switches_per_hour"] > 0
    bad = _run(
        "evaluate.py",
        "--lookahead",
        "2",
        "--seeds",
        "10000",
        "--scenario-dir",
        str(tmp_path),
        "--seconds",
        "200",
        "--preset",
        "sumo-rl",
    )
    assert bad.returncode == 2 and "--action-mask" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    alone = _run("evaluate.py", "--controller", "longest-queue", "--continuation", "x.ckpt", "--seconds", "200")
    assert alone.returncode == 2 and "--continuation goes with --lookahead" in alone.stderr
    missing = _run("evaluate.py", "--lookahead", "2", "--continuation", "no.ckpt", "--seconds", "200", "--action-mask")
    assert missing.returncode == 2 and "no such checkpoint file" in missing.stderr
    flat = _run("evaluate.py", "--lookahead", "2", "--lookahead-depth", "0", "--seconds", "200", "--action-mask")
    assert flat.returncode == 2 and "--lookahead-depth must be >= 1" in flat.stderr
