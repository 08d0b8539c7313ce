"""End-to-end runs of cea-train (through scripts/run_stack.py) as a user starts it (separate OS processes)."""

from __future__ import annotations

import array
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = [sys.executable, str(ROOT / "scripts" / "run_stack.py")]


def run(args: list[str], timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(SCRIPT + args, capture_output=True, text=True, timeout=timeout, env=os.environ.copy())


def read_rows(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def test_processes_mode_runs_and_matches_one_process(tmp_path: Path) -> None:
    one, many = tmp_path / "one", tmp_path / "many"
    r1 = run(["--env", "fake", "--steps", "200", "--seed", "4", "--run-dir", str(one), "--no-progress"])
    assert r1.returncode == 0, r1.stderr[-2000:]
    r2 = run(["--env", "fake", "--steps", "200", "--seed", "4", "--run-dir", str(many), "--processes", "--no-progress"])
    assert r2.returncode == 0, r2.stderr[-2000:]
    assert f"run directory: {many}" in r2.stdout
    rows1, rows2 = read_rows(one), read_rows(many)
    assert len(rows1) == len(rows2) == 10
    # Same seed, same episodes: the default agent (rdqn-cea, learning on its own thread) and the fake
    # env are seeded, and learning is ordered the same way in both modes.
    assert [r["return"] for r in rows1] == [r["return"] for r in rows2]
    s = json.loads((many / "summary.json").read_text())
    assert s["steps"] == 200 and s["episodes"] == 10 and s["exit_codes"] == {"trainer": 0, "agent": 0, "bridge": 0}


def test_unknown_env_and_bad_flags_exit_2_with_one_line(tmp_path: Path) -> None:
    r = run(["--env", "nosuch"])
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "'fake'" in r.stderr and "'pendulum'" in r.stderr
    r = run(["--steps", "many"])
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    r = run(["--env", "fake", "--algo", "nosuch", "--run-dir", str(tmp_path)])
    assert r.returncode == 2 and "random" in r.stderr
    # A safety rule the intersection's four phases cannot keep: refused once SUMO says how many
    r = run(["--env", "sumo", "--max-red-s", "30", "--steps", "5", "--run-dir", str(tmp_path / "s"), "--no-progress"])
    err = [line for line in r.stderr.splitlines() if "[INFO]" not in line]
    assert r.returncode == 2 and len(err) == 1 and "max_red_s (30.0) cannot be kept with 4 phases" in err[0], r.stderr


def _publish_garbage_until_dropped(ns: str, timeout: float) -> dict[str, dict[str, str]]:
    """Act as a separate, hostile participant: publish a NaN observation and an action for a wrong
    step until the stack's stats show both were dropped (or ``timeout``); returns the last stats."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64MultiArray

    from msgs_py.codecs import decode_stats, tag_stream
    from msgs_py.topics import HOT_QOS, STATS_QOS, Topics

    t = Topics.of(ns)
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("intruder", context=ctx)
    stats: dict[str, dict[str, str]] = {}
    node.create_subscription(DiagnosticArray, t.stats, lambda m: stats.update(decode_stats(m)), STATS_QOS)
    obs_pub = node.create_publisher(Float64MultiArray, t.observation, HOT_QOS)
    act_pub = node.create_publisher(Float64MultiArray, t.action, HOT_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)

    def moved() -> bool:
        return (
            int(stats.get("bridge", {}).get("dropped_ahead", 0)) > 0
            and int(stats.get("bridge", {}).get("dropped_foreign", 0)) > 0
            and int(stats.get("agent", {}).get("dropped_malformed", 0)) > 0
            and int(stats.get("agent", {}).get("dropped_foreign", 0)) > 0
        )

    try:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not moved():
            nan = Float64MultiArray()
            nan.data = array.array("d", [0, 0, 0, 0, float("nan"), 0, 0, 0])
            wrong = Float64MultiArray()
            wrong.data = array.array("d", [999, 0, 1])
            stream = stats.get("bridge", {}).get("stream", "")
            obs_pub.publish(nan)  # untagged: foreign to the run's stream
            act_pub.publish(wrong)
            obs_pub.publish(tag_stream(nan, stream))  # the tag copied off the stats: malformed
            act_pub.publish(tag_stream(wrong, stream))  # for a wrong step: ahead
            ex.spin_once(timeout_sec=0.05)
    finally:
        ex.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
    return stats


def test_hostile_messages_move_drop_counters_and_the_run_finishes(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        SCRIPT
        + [
            "--env",
            "fake",
            "--algo",
            "random",
            "--steps",
            "10000",
            "--run-dir",
            str(run_dir),
            "--processes",
            "--no-progress",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    try:
        seen = _publish_garbage_until_dropped("fake", timeout=30.0)
        assert proc.poll() is None, "the run ended before the hostile messages were seen"
        out, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert int(seen["bridge"]["dropped_ahead"]) > 0 and int(seen["agent"]["dropped_malformed"]) > 0, seen
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["steps"] == 10000 and s["partial_episodes_skipped"] == 0
    bridge, agent = s["node_stats"]["bridge"], s["node_stats"]["agent"]
    assert int(bridge["dropped_ahead"]) > 0 and int(agent["dropped_malformed"]) > 0
    assert int(bridge["fallbacks"]) == 0  # the hostile traffic did not stall the real pairing


def test_sigterm_stops_cleanly_and_writes_metrics(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        SCRIPT
        + ["--env", "fake", "--algo", "random", "--steps", "10000000", "--run-dir", str(run_dir), "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (run_dir / "metrics.csv").exists():
            time.sleep(0.2)
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err[-2000:]
    assert "interrupted by SIGTERM" in out
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["interrupted"] == "SIGTERM" and s["episodes"] >= 1
    assert len(read_rows(run_dir)) == s["episodes"]
    # SIGTERM also took a final checkpoint, at the last recorded step.
    assert s["checkpoints_written"] == 1
    assert (run_dir / "checkpoints" / f"step-{s['steps']:09d}.ckpt").exists()


@pytest.mark.parametrize("env", ["cartpole", "pendulum"])
def test_gym_envs_run_through_the_stack(tmp_path: Path, env: str) -> None:
    r = run(["--env", env, "--steps", "300", "--run-dir", str(tmp_path), "--no-progress"])
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["steps"] == 300 and s["env"] == env and s["bridge"]["fallbacks"] == 0


@pytest.mark.parametrize(
    "entry, args, needle",
    [
        ("sim_bridge.node", ["-p", "env:=nosuch"], "choose one of: fake"),
        ("cea_ros.nodes.agent_node", ["-p", "seed:=abc", "-p", "ns:=x"], "expecting type 'INTEGER'"),
        ("cea_ros.nodes.trainer_node", [], "ns is empty"),
        ("cea_ros.nodes.agent_node", ["-p", "ns:="], "bad ROS arguments"),
    ],
)
def test_node_entry_points_reject_bad_parameters_with_exit_2(entry: str, args: list[str], needle: str) -> None:
    r = subprocess.run(
        [sys.executable, "-m", entry, "--ros-args", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=os.environ.copy(),
    )
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_eval_every_runs_greedy_episodes_logged_apart(tmp_path: Path) -> None:
    r = run(
        [
            "--env",
            "cartpole",
            "--algo",
            "rdqn",
            "--steps",
            "600",
            "--eval-every",
            "200",
            "--run-dir",
            str(tmp_path),
            "--no-progress",
            "--set",
            "warmup=100",
        ]
    )
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((tmp_path / "summary.json").read_text())
    with (tmp_path / "eval.csv").open() as f:
        evals = list(csv.DictReader(f))
    assert len(evals) == len(s["eval_episodes"]) >= 2
    eval_steps = sum(int(e["length"]) for e in evals)
    agent = s["node_stats"]["agent"]
    # The agent and the trainer agree on which episodes were evaluations, without talking.
    assert int(agent["eval_actions"]) == eval_steps
    train_ids = {r["episode"] for r in read_rows(tmp_path)}
    assert train_ids.isdisjoint({e["episode"] for e in evals})
    # Nothing was learned from the evaluation steps (the last transition may still be pending).
    assert s["steps"] - eval_steps - 2 <= int(agent["transitions"]) <= s["steps"] - eval_steps


def test_an_incomplete_record_is_named() -> None:
    from cea_app.stack import RECORD_TAIL, recording_problem

    assert recording_problem({"bridge": {"steps": 200}, "run_steps": 200}) == ""
    assert recording_problem({"bridge": {"steps": 200}, "run_steps": 200 - RECORD_TAIL}) == ""
    assert "recorded none of the 200 steps" in recording_problem({"bridge": {"steps": 200}, "run_steps": 0})
    assert "recorded 150 of the 200" in recording_problem(
        {"node_stats": {"bridge": {"steps": "200"}}, "run_steps": 150}
    )
    assert recording_problem({"run_steps": 0}) == ""  # no bridge (live mode)


def test_a_second_bridge_on_the_namespace_stops_an_exclusive_run(tmp_path: Path) -> None:
    # An operator launches a second bridge on the run's namespace: with --exclusive-roles the run
    # stops at once and exits 1 naming the two publishers.
    other = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.node", "--ros-args", "-p", "env:=fake", "-p", "wait_for_agent_s:=600.0"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        time.sleep(2.0)
        base = SCRIPT + ["--env", "fake", "--no-progress", "--final-eval", "0"]
        out = subprocess.run(
            base + ["--steps", "200000", "--exclusive-roles", "--run-dir", str(tmp_path / "x")],
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        other.terminate()
        other.wait(timeout=15)
    assert out.returncode == 1, out.stderr[-2000:]
    assert "another publisher on this run's topics" in out.stderr and "publishers on /fake/spec" in out.stderr
    summary = json.loads((tmp_path / "x" / "summary.json").read_text())
    assert summary["steps"] < 200000
    # Without the flag the run only warns (how soon DDS discovery shows the other bridge varies,
    # so a short run may end first: the naming is checked in tests/ros, the wording here).
    from cea_app.stack import role_conflicts

    assert role_conflicts({"bridge": {}, "agent": {"role_conflict": "2 publishers on /fake/spec: /bridge, /bridge"}})
    assert role_conflicts({"node_stats": {"bridge": {"role_conflict": ""}}, "role_conflict": ""}) == ""


def test_a_trainer_that_recorded_nothing_exits_1(tmp_path: Path) -> None:
    # a name of its own: a "trainer" of an earlier test, killed, stays in the graph until its lease
    # runs out, and SIGTERM sent before rclpy's handler is in place just kills (returncode -15)
    name = f"trainer_{os.getpid()}_{time.monotonic_ns() % 1_000_000}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cea_ros.nodes.trainer_node", "--ros-args", "-p", "ns:=nobody_here"]
        + ["-p", f"run_dir:={tmp_path / 'r'}", "-p", "final_checkpoint:=false", "-r", f"__node:={name}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    watcher = rclpy.create_node("watcher", context=ctx)
    try:  # SIGTERM once the trainer is up (before, Python's default handler would just kill it)
        deadline = time.monotonic() + 60
        while name not in watcher.get_node_names() and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        watcher.destroy_node()
        rclpy.shutdown(context=ctx)
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 1, err[-1000:]
    assert "recorded no step: no reward came on /nobody_here/reward" in err
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["steps"] == 0


def test_a_flood_of_malformed_messages_costs_no_fallback(tmp_path: Path) -> None:
    # issue 13 F, short: 2000 bad messages a second into the one-process stack. Before the drop
    # path's logging was throttled ahead of rclpy's logger (~0.5 ms a call), this starved the
    # EventsExecutor's timers and the run hung.
    domain = os.environ.get("ROS_DOMAIN_ID", "0")
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_flood.py"), "--rates", "2000", "--modes", "composed"]
    cmd += ["--steps", "3000", "--out", str(tmp_path), "--domain", domain, "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=os.environ.copy(), cwd=ROOT)
    assert r.returncode == 0, (r.stdout + r.stderr)[-2000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["recorded_all"] and res["steps"] == 3000 and res["exit"] == 0, res
    assert res["rate_reached"] >= 1500 and res["dropped_counted"] >= res["sent"] // 2, res
    assert res["fallbacks"] == 0, res


def test_a_second_bridge_and_a_forged_spec_are_not_heard(tmp_path: Path) -> None:
    # issue 13, cases 1 and 2: a forged spec latched on the run's spec topic and a second bridge
    # stepping live on its namespace. The run's nodes share a stream id: what is not of it is dropped
    # as foreign, so the returns equal a clean run's with the same seed.
    import rclpy
    from std_msgs.msg import String

    from msgs_py.topics import SPEC_QOS

    base = SCRIPT + ["--env", "fake", "--algo", "random", "--seed", "3", "--steps", "3000", "--processes"]
    base += ["--final-eval", "0"]
    clean = subprocess.run(
        base + ["--no-progress", "--run-dir", str(tmp_path / "clean")], capture_output=True, text=True, timeout=120
    )
    assert clean.returncode == 0, clean.stderr[-2000:]

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    forger = rclpy.create_node("forger", context=ctx)
    forged = '{"contract_version": 1, "env": "evil", "observation": {"size": 3, "labels": ["x", "y", "z"]}, '
    forged += '"action": {"kind": "discrete", "n": 2}}'
    forger.create_publisher(String, "/fake/spec", SPEC_QOS).publish(String(data=forged))
    other = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.node", "--ros-args", "-p", "env:=fake", "-p", "mode:=live"]
        + ["-p", "wait_for_agent_s:=0.0", "-p", "min_reward_readers:=0", "-p", "seed:=99"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        time.sleep(3.0)
        try:  # with its progress lines: where it stood, should it not end
            out = subprocess.run(base + ["--run-dir", str(tmp_path / "x")], capture_output=True, text=True, timeout=180)
        except subprocess.TimeoutExpired as exc:  # once in CI (a clean run takes 8 s): say where it stood
            err = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) else str(exc.stderr)
            pytest.fail(f"the run beside a second bridge did not end in 180 s; its stderr ends:\n{err[-3000:]}")
    finally:
        other.terminate()
        other.wait(timeout=15)
        forger.destroy_node()
        rclpy.shutdown(context=ctx)
    assert out.returncode == 0, out.stderr[-2000:]
    assert [r["return"] for r in read_rows(tmp_path / "x")] == [r["return"] for r in read_rows(tmp_path / "clean")]
    summary = json.loads((tmp_path / "x" / "summary.json").read_text())
    assert summary["steps"] == 3000 and summary["trainer_drops"]["foreign"] >= 2  # the forged and the other spec
    assert int(summary["node_stats"]["agent"]["dropped_foreign"]) >= 2  # and the other bridge's observations
    assert summary["node_stats"]["bridge"]["stream"] == summary["node_stats"]["agent"]["stream"] != ""
    assert "another publisher on this run's topics" in out.stderr and "publishers on /fake/spec" in out.stderr


def _children(parent: int) -> dict[int, str]:
    """pid -> command line of the processes whose parent is ``parent``."""
    out: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, IndexError):
            continue
        if int(stat[1]) == parent:
            out[int(entry.name)] = cmd
    return out


def _running(pid: int) -> bool:
    """Alive and not a zombie (an exited orphan waits for its new parent to reap it)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl(PR_SET_PDEATHSIG) is Linux's")
def test_a_kill_9_of_run_stack_stops_its_node_processes(tmp_path: Path) -> None:
    """The node processes of --processes get SIGTERM when run_stack dies (no orphan stays on the
    domain, where it would take a later run's messages)."""
    run_dir = tmp_path / "run"
    args = ["--env", "fake", "--algo", "random", "--steps", "10000000", "--run-dir", str(run_dir)]
    proc = subprocess.Popen(
        SCRIPT + args + ["--processes", "--no-progress"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=os.environ.copy(),
    )
    nodes: dict[int, str] = {}
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (run_dir / "metrics.csv").exists():
            time.sleep(0.2)
        nodes = {p: c for p, c in _children(proc.pid).items() if "_node" in c or "sim_bridge.node" in c}
        assert len(nodes) == 3, nodes
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and any(_running(p) for p in nodes):
            time.sleep(0.2)
        left = [c for p, c in nodes.items() if _running(p)]
        assert not left, f"still running after run_stack's kill -9: {left}"
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in nodes:
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
