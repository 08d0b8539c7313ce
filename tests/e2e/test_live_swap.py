"""Live swap: a trained agent drives a stand-alone signal controller (examples/signal_controller_sim.py)
through its own topics, under its namespace or through remaps; alone, the controller keeps its program.

The controller imports nothing from this project; these tests check it speaks the contract (the
project's decoders accept its messages), that the live agent's actions are applied and counted,
and that without an agent every decision is a counted fallback to its own program.
"""

from __future__ import annotations

import ast
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
SIM = ROOT / "examples" / "signal_controller_sim.py"
STACK = ROOT / "scripts" / "run_stack.py"


def _kill(proc: subprocess.Popen[Any]) -> None:
    """Stop a child for good (SIGTERM, then SIGKILL)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _last_json(text: str) -> dict[str, Any]:
    """The last stdout line that is a JSON object."""
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            return dict(json.loads(line))
    raise AssertionError(f"no JSON line in the controller's output: {text[-2000:]!r}")


@pytest.fixture(scope="module")
def scenario() -> dict[str, Any]:
    """The project's default intersection (net/route paths), as make_scenario.py prints them."""
    r = subprocess.run(
        [sys.executable, "-m", "cea_app.make_scenario", "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    return dict(json.loads(r.stdout))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small rdqn-cea checkpoint trained through the stack on the paper's task (the example
    controller speaks sumo-rl's default observation; 150 s episodes), then evaluated beside the
    program and max-pressure on one evaluation seed (``--final-eval 1``)."""
    run_dir = tmp_path_factory.mktemp("live") / "train"
    r = subprocess.run(
        [
            sys.executable,
            str(STACK),
            "--env",
            "sumo",
            "--preset",
            "sumo-rl",
            "--algo",
            "rdqn-cea",
            "--steps",
            "60",
            "--seconds",
            "150",
            "--final-eval",
            "1",
            "--run-dir",
            str(run_dir),
            "--no-progress",
            "--set",
            "warmup=16",
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "greedy evaluation on demand seeds 10000..10000" in r.stdout, r.stdout[-2000:]
    best = run_dir / "checkpoints" / "best.ckpt"
    if best.exists():
        return best
    steps = sorted((run_dir / "checkpoints").glob("step-*.ckpt"))  # no finished episode: no "best" yet
    assert steps, f"no checkpoint in {run_dir}"
    return steps[-1]


def test_training_ends_with_a_greedy_evaluation_beside_the_program(checkpoint: Path) -> None:
    report = json.loads((checkpoint.parents[1] / "final_eval.json").read_text())
    assert report["seeds"] == [10000]
    names = [c["controller"] for c in report["controllers"]]
    assert names[0].startswith("learned (step-") and names[1:] == ["program", "max-pressure"]
    for c in report["controllers"]:
        assert c["episodes"] == 1 and c["trip_delay"] > 0 and c["departed_total"] > 0
        assert 0 < c["arrived_total"] <= c["departed_total"]


def start_sim(scenario: dict[str, Any], ns: str, decisions: int, log: Path, *extra: str) -> subprocess.Popen[str]:
    """Start the stand-alone controller (stdout piped; stderr into ``log``)."""
    cmd = [
        sys.executable,
        str(SIM),
        "--net",
        scenario["net"],
        "--route",
        scenario["route"],
        "--ns",
        ns,
        "--decisions",
        str(decisions),
        *extra,
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log.open("w"), text=True, env=os.environ.copy())


def run_live(
    sim: subprocess.Popen[str], stack_args: list[str], run_dir: Path, sim_timeout: float = 75
) -> dict[str, Any]:
    """Run ``run_stack.py --live`` beside the running controller; return the controller's exit JSON.

    The stack exits by itself after its ``--steps``; if the controller stopped first, it is
    stopped with SIGTERM (it writes summary.json either way).
    """
    log = run_dir.parent / f"{run_dir.name}.stack.log"
    stack = subprocess.Popen(
        [sys.executable, str(STACK), "--live", *stack_args, "--run-dir", str(run_dir), "--no-progress"],
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        text=True,
        env=os.environ.copy(),
    )
    try:
        deadline = time.monotonic() + sim_timeout
        while sim.poll() is None and time.monotonic() < deadline:
            if stack.poll() not in (None, 0):
                pytest.fail(f"run_stack --live failed ({stack.returncode}): {log.read_text()[-3000:]}")
            time.sleep(0.2)
        assert sim.poll() is not None, f"the controller did not finish in {sim_timeout} s"
        out, _ = sim.communicate(timeout=10)
        assert sim.returncode == 0, out
        try:
            stack.wait(timeout=20)
        except subprocess.TimeoutExpired:
            stack.send_signal(signal.SIGTERM)  # the controller ran out before --steps: stop the stack
            stack.wait(timeout=30)
        return _last_json(out)
    finally:
        _kill(stack)
        _kill(sim)


def check_applied(result: dict[str, Any], decisions: int, run_dir: Path) -> dict[str, Any]:
    """The agent's actions were applied and counted; the trainer recorded the live rewards."""
    assert result["decisions"] == decisions, result
    assert result["applied"] > 0, result
    assert result["applied"] + result["fallbacks"] == result["decisions"], result
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["steps"] > 0, summary
    return dict(summary)


def test_live_agent_drives_the_controller_in_its_namespace(
    tmp_path: Path, scenario: dict[str, Any], checkpoint: Path
) -> None:
    sim = start_sim(scenario, "junction7", 40, tmp_path / "sim.log", "--wait-peers", "60")
    try:
        result = run_live(
            sim, ["--checkpoint", str(checkpoint), "--ns", "junction7", "--steps", "30"], tmp_path / "live"
        )
    finally:
        _kill(sim)
    summary = check_applied(result, 40, tmp_path / "live")
    assert summary["ns"] == "/junction7"


def test_a_remap_points_the_agent_at_another_namespace(
    tmp_path: Path, scenario: dict[str, Any], checkpoint: Path
) -> None:
    remaps = []
    for topic in ("spec", "observation", "reward", "action", "stats"):  # agent/* stay under /center
        remaps += ["--remap", f"/center/{topic}:=/junction9/{topic}"]
    sim = start_sim(scenario, "junction9", 40, tmp_path / "sim.log", "--wait-peers", "60")
    try:
        result = run_live(
            sim, ["--checkpoint", str(checkpoint), "--ns", "center", "--steps", "30", *remaps], tmp_path / "live"
        )
    finally:
        _kill(sim)
    summary = check_applied(result, 40, tmp_path / "live")
    assert summary["ns"] == "/center"
    assert "controller" in summary["node_stats"], summary["node_stats"]  # /center/stats reached /junction9/stats


def test_alone_the_controller_keeps_its_program(tmp_path: Path, scenario: dict[str, Any]) -> None:
    sim = start_sim(scenario, "junction7", 10, tmp_path / "sim.log")
    try:
        out, _ = sim.communicate(timeout=60)
    finally:
        _kill(sim)
    assert sim.returncode == 0, (tmp_path / "sim.log").read_text()[-2000:]
    result = _last_json(out)
    assert (result["decisions"], result["applied"], result["fallbacks"]) == (10, 0, 10), result


def test_sigterm_stops_the_controller_cleanly(tmp_path: Path, scenario: dict[str, Any]) -> None:
    sim = start_sim(scenario, "junction7", 0, tmp_path / "sim.log")
    try:
        time.sleep(4.0)
        assert sim.poll() is None, (tmp_path / "sim.log").read_text()[-2000:]
        sim.send_signal(signal.SIGTERM)
        out, _ = sim.communicate(timeout=20)
    finally:
        _kill(sim)
    assert sim.returncode == 143
    result = _last_json(out)
    assert result["stopped_by"] == "SIGTERM" and result["applied"] + result["fallbacks"] == result["decisions"]


@pytest.fixture
def listener(ros_context: object) -> Iterator[Any]:
    """A node of this project's side that records the controller's messages on /junction5."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray, String

    from msgs_py.topics import HOT_QOS, REWARD_QOS, SPEC_QOS, STATS_QOS, Topics

    topics = Topics.of("junction5")
    node = Node("listener", context=ros_context)
    got: dict[str, list[Any]] = {"spec": [], "observation": [], "reward": [], "stats": []}
    node.create_subscription(String, topics.spec, got["spec"].append, SPEC_QOS)
    node.create_subscription(Float64MultiArray, topics.observation, got["observation"].append, HOT_QOS)
    node.create_subscription(Float64MultiArray, topics.reward, got["reward"].append, REWARD_QOS)
    node.create_subscription(DiagnosticArray, topics.stats, got["stats"].append, STATS_QOS)
    node.action_pub = node.create_publisher(Float64MultiArray, topics.action, HOT_QOS)  # type: ignore[attr-defined]
    node.got = got  # type: ignore[attr-defined]
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    node.ex = ex  # type: ignore[attr-defined]
    try:
        yield node
    finally:
        ex.shutdown()
        node.destroy_node()


def test_it_speaks_the_contract_and_drops_bad_actions(
    tmp_path: Path, scenario: dict[str, Any], checkpoint: Path, listener: Any
) -> None:
    """The project's decoders accept every message; bad actions are dropped; the fallback is the
    net's program (33 + 2 s, 13 + 2 s greens: 7 decisions of phase 0, 3 of phase 1, then phase 2)."""
    import numpy as np
    from std_msgs.msg import Float64MultiArray

    from cea_ros.core.checkpoint import unpack_state
    from msgs_py import codecs
    from msgs_py.spec import EnvSpec

    sim = start_sim(scenario, "junction5", 12, tmp_path / "sim.log", "--wait-peers", "30")
    answered: set[int] = set()
    try:
        deadline = time.monotonic() + 60
        while sim.poll() is None and time.monotonic() < deadline:
            listener.ex.spin_once(timeout_sec=0.02)
            for msg in listener.got["observation"]:
                e, t = int(msg.data[0]), int(msg.data[1])
                if t in answered:
                    continue
                answered.add(t)
                for data in ([e, t, float("nan")], [e, t + 3, 0.0], [e, t, 9.0], [e, t]):  # all invalid
                    out = Float64MultiArray()
                    out.data = [float(x) for x in data]
                    listener.action_pub.publish(out)
        out, _ = sim.communicate(timeout=10)
    finally:
        _kill(sim)
    for _ in range(20):
        listener.ex.spin_once(timeout_sec=0.02)
    assert sim.returncode == 0, (tmp_path / "sim.log").read_text()[-2000:]
    result = _last_json(out)
    assert (result["decisions"], result["applied"], result["fallbacks"]) == (12, 0, 12), result
    assert result["dropped"] >= 4, result

    spec = codecs.decode_spec(listener.got["spec"][-1])
    trained = EnvSpec.from_json(unpack_state(checkpoint.read_bytes())["spec"])
    assert spec.obs_labels == trained.obs_labels and spec.action_n == trained.action_n
    assert spec.action_determined == trained.action_determined and spec.contract_version == 1
    observations = [codecs.decode_observation(m, spec) for m in listener.got["observation"]]
    rewards = [codecs.decode_reward(m, spec) for m in listener.got["reward"]]
    assert [o.step for o in observations] == list(range(12))
    assert [r.step for r in rewards] == list(range(12)) and all(r.fallback for r in rewards)
    assert [int(r.action[0]) for r in rewards] == [0] * 7 + [1] * 3 + [2] * 2
    assert all(np.isfinite(r.reward) for r in rewards)
    stats = codecs.decode_stats(listener.got["stats"][-1])["controller"]
    assert {"decisions", "applied", "fallbacks", "dropped"} <= set(stats)


def test_the_controller_imports_nothing_from_the_project() -> None:
    tree = ast.parse(SIM.read_text())
    modules = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    modules |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not modules & {"msgs_py", "sim_bridge", "cea_ros", "cea_app", "tests"}, modules
