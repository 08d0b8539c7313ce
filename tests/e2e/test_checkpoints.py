"""Checkpoints through the stack: resume continues the counters, a corrupt newest checkpoint falls
back to the previous one, kill -9 of the agent process is survived, a mismatched spec is refused."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cea_ros.core.checkpoint import pack_state, unpack_state
from cea_ros.recording import read_scalars

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = [sys.executable, str(ROOT / "scripts" / "run_stack.py")]


def run(args: list[str], timeout: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        SCRIPT + args + ["--no-progress"], capture_output=True, text=True, timeout=timeout, env=os.environ.copy()
    )


def summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def episodes(run_dir: Path) -> list[int]:
    with (run_dir / "metrics.csv").open() as f:
        return [int(r["episode"]) for r in csv.DictReader(f)]


@pytest.mark.parametrize("algo", ["random", "rdqn"])
def test_two_runs_with_resume_continue_the_counters(tmp_path: Path, algo: str) -> None:
    d = tmp_path / "run"
    r = run(["--env", "cartpole", "--algo", algo, "--steps", "400", "--run-dir", str(d), "--checkpoint-every", "150"])
    assert r.returncode == 0, r.stderr[-3000:]
    first = summary(d)
    assert first["steps"] == 400 and first["checkpoints_written"] == 3  # at 150, 300 and the final one
    ckpt = unpack_state((d / "checkpoints" / "step-000000400.ckpt").read_bytes())
    assert ckpt["trainer"]["steps"] == 400 and ckpt["algo"] == algo
    r = run(["--env", "cartpole", "--algo", algo, "--steps", "400", "--resume", str(d)])
    assert r.returncode == 0, r.stderr[-3000:]
    second = summary(d)
    assert second["steps"] == 800 and second["resumed_from"].endswith("step-000000400.ckpt")
    assert second["node_stats"]["agent"]["restored"] == "1"
    eps = episodes(d)
    assert eps == sorted(eps) and len(set(eps)) == len(eps)  # appended, no episode twice
    assert eps[-1] >= ckpt["trainer"]["next_episode"]
    assert (d / "checkpoints" / "step-000000800.ckpt").exists()
    tags = {t for f in (d / "tb").iterdir() for _, t, _ in read_scalars(f)}
    assert {"episode/return", "episode/length"} <= tags  # TensorBoard scalars beside metrics.csv
    if algo == "rdqn":
        assert {"agent/loss", "agent/n_real"} <= tags
        final = unpack_state((d / "checkpoints" / "step-000000800.ckpt").read_bytes())
        assert final["agent"]["counters"]["grad_steps"] > ckpt["agent"]["counters"]["grad_steps"]


def test_a_truncated_newest_checkpoint_is_refused_and_the_previous_one_used(tmp_path: Path) -> None:
    d = tmp_path / "run"
    assert (
        run(
            ["--env", "fake", "--algo", "random", "--steps", "300", "--run-dir", str(d), "--checkpoint-every", "100"]
        ).returncode
        == 0
    )
    newest = d / "checkpoints" / "step-000000300.ckpt"
    newest.write_bytes(newest.read_bytes()[:-7])
    r = run(["--env", "fake", "--algo", "random", "--steps", "100", "--resume", str(d)])
    assert r.returncode == 0, r.stderr[-3000:]
    assert "step-000000300.ckpt" in r.stderr and "truncated or corrupted" in r.stderr
    s = summary(d)
    assert s["resumed_from"].endswith("step-000000200.ckpt") and s["steps"] == 300


def test_resume_without_any_checkpoint_is_a_one_line_error(tmp_path: Path) -> None:
    r = run(["--env", "fake", "--resume", str(tmp_path)])
    assert r.returncode == 2 and "no usable checkpoint" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_checkpoint_of_another_env_is_refused(tmp_path: Path) -> None:
    d = tmp_path / "run"
    assert run(["--env", "fake", "--algo", "random", "--steps", "60", "--run-dir", str(d)]).returncode == 0
    # --resume on another env: refused up front, in one line.
    r = run(["--env", "cartpole", "--algo", "random", "--resume", str(d)])
    assert r.returncode == 2 and "--env cartpole contradicts the run's env (fake in" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    (d / "config.yaml").unlink()  # a run from before config.yaml: the checkpoint itself says it
    r = run(["--env", "cartpole", "--algo", "random", "--resume", str(d)])
    assert r.returncode == 2 and "checkpoint of env 'fake'" in r.stderr and "--env fake" in r.stderr
    # --live against a cartpole bridge: the agent refuses the fake checkpoint and never acts; the
    # bridge carries on with its fallback, and the run says why the agent waits.
    bridge = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_bridge.node",
            "--ros-args",
            "-p",
            "env:=cartpole",
            "-p",
            "mode:=live",
            "-p",
            "live_deadline_s:=0.05",
            "-p",
            "max_steps:=400",
            "-p",
            "wait_for_agent_s:=20.0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    try:
        r = run(
            [
                "--live",
                "--checkpoint",
                str(d / "checkpoints" / "step-000000060.ckpt"),
                "--ns",
                "cartpole",
                "--algo",
                "random",
                "--steps",
                "20",
                "--run-dir",
                str(tmp_path / "live"),
            ],
            timeout=120,
        )
    finally:
        bridge.kill()
        bridge.wait()
    assert r.returncode == 0, r.stderr[-3000:]
    assert "checkpoint refused" in r.stderr and "is for fake" in r.stderr and "cartpole" in r.stderr
    s = summary(tmp_path / "live")
    assert s["agent"]["restored"] == 0 and s["agent"]["actions"] == 0 and s["steps"] >= 20


def test_kill_9_of_the_agent_then_resume(tmp_path: Path) -> None:
    d = tmp_path / "run"
    proc = subprocess.Popen(
        SCRIPT
        + [
            "--env",
            "fake",
            "--steps",
            "1000000",
            "--run-dir",
            str(d),
            "--processes",
            "--checkpoint-every",
            "50",
            "--no-progress",
            "--ros-args",
            "-p",
            "fallback_after_s:=0.05",
            "-p",
            "resend_after_s:=0.02",
            "-p",
            "checkpoint_timeout_s:=2.0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (d / "checkpoints" / "step-000000050.ckpt").exists():
            time.sleep(0.05)
        os.kill(_child_pid(proc.pid, "cea_ros.nodes.agent_node"), signal.SIGKILL)
        time.sleep(3.0)  # the bridge goes on alone, on fallback actions
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err[-3000:]
    assert "the agent process exited with code -9; the bridge goes on" in err
    s = summary(d)
    assert s["node_stats"]["bridge"]["state"] == "stopped" and int(s["node_stats"]["bridge"]["fallbacks"]) > 10
    assert s["exit_codes"]["agent"] == -signal.SIGKILL and s["checkpoints_written"] >= 1
    r = run(["--env", "fake", "--steps", "100", "--resume", str(d)])
    assert r.returncode == 0, r.stderr[-3000:]
    after = summary(d)
    assert after["node_stats"]["agent"]["restored"] == "1" and after["resumed_from"].endswith(".ckpt")


def test_kill_9_of_the_bridge_keeps_the_state_and_resume_continues(tmp_path: Path) -> None:
    d = tmp_path / "run"
    args = ["--env", "fake", "--algo", "random", "--steps", "1000000", "--run-dir", str(d), "--processes"]
    proc = subprocess.Popen(
        SCRIPT + args + ["--checkpoint-every", "200", "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (d / "checkpoints" / "step-000000200.ckpt").exists():
            time.sleep(0.05)
        os.kill(_child_pid(proc.pid, "sim_bridge.node"), signal.SIGKILL)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=60)
        stopped_in = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1 and stopped_in < 20, err[-3000:]
    assert "the bridge process exited with code -9; the trainer keeps the state" in err
    s = summary(d)
    assert s["exit_codes"]["bridge"] == -signal.SIGKILL
    kept = s["steps"]
    assert (d / "checkpoints" / f"step-{kept:09d}.ckpt").exists()  # a final checkpoint at the recorded steps
    r = run(["--env", "fake", "--algo", "random", "--steps", "100", "--resume", str(d)])
    assert r.returncode == 0, r.stderr[-3000:]
    after = summary(d)
    assert after["steps"] == kept + 100 and after["node_stats"]["agent"]["restored"] == "1"
    eps = episodes(d)
    missing = sorted(set(range(eps[-1] + 1)) - set(eps))
    assert eps == sorted(set(eps)) and len(missing) <= 1  # ids go on; only the episode the kill cut is missing


def _child_pid(parent: int, module: str) -> int:
    """The pid of run_stack's child running ``python -m module``."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
            stat = (entry / "stat").read_text().split()
        except OSError:
            continue
        if int(stat[3]) == parent and module.encode() in cmd:
            return int(entry.name)
    raise AssertionError(f"no child {module} of {parent}")


def test_pack_state_of_a_stand_in_agent_round_trips() -> None:
    from cea_ros.core.random_agent import RandomAgent
    from cea_ros.core.spaces import SpaceSpec

    a = RandomAgent(SpaceSpec(obs_size=2, action_kind="discrete", action_n=3), seed=1)
    a.act(None)  # type: ignore[arg-type]
    b = RandomAgent(SpaceSpec(obs_size=2, action_kind="discrete", action_n=3), seed=99)
    b.load_state_dict(unpack_state(pack_state(a.state_dict())))
    assert [a.act(None)[0] for _ in range(5)] == [b.act(None)[0] for _ in range(5)]  # type: ignore[arg-type]
