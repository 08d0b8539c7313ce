"""The network bridge as real rclpy nodes: one namespace per entity, one agent node on each,
unchanged; the network steps once every entity's action is there; a silent entity falls back alone.
Then RESCO cologne3 in SUMO, every signal under its own agent."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import String

from cea_ros.core.random_agent import RandomAgent
from cea_ros.core.spaces import SpaceSpec
from cea_ros.nodes.agent_node import AgentNode
from cea_ros.nodes.trainer_node import TrainerNode
from msgs_py import codecs
from msgs_py.topics import SPEC_READER_QOS, STATS_QOS, Topics
from sim_bridge.network_node import NetworkBridgeNode, entity_namespace
from tests.conftest import spin_until
from tests.fakes import FakeNetworkBackend
from tests.ros.test_nodes import GreedyL1Agent


class Watch:
    """Reads every entity's spec and stats."""

    def __init__(self, ctx, namespaces: list[str]) -> None:
        import rclpy

        self.node = rclpy.create_node("watch", context=ctx)
        self.specs: dict[str, dict] = {}
        self.stats: dict[str, dict[str, str]] = {}
        for ns in namespaces:
            t = Topics.of(ns)
            self.node.create_subscription(String, t.spec, lambda m, ns=ns: self._spec(ns, m), SPEC_READER_QOS)
            self.node.create_subscription(DiagnosticArray, t.stats, lambda m, ns=ns: self._stats(ns, m), STATS_QOS)

    def _stats(self, ns: str, msg: DiagnosticArray) -> None:
        found = codecs.decode_stats(msg)
        if "bridge" in found:  # the agents and the trainer speak on the stats topic too
            self.stats[ns] = found["bridge"]

    def _spec(self, ns: str, msg: String) -> None:
        self.specs[ns] = codecs.decode_spec(msg).extra


def test_every_entity_has_its_own_topics_and_a_silent_one_falls_back_alone(ros_context, tmp_path: Path) -> None:
    backend = FakeNetworkBackend(names=("a", "b", "c"), episode_steps=5)
    bridge = NetworkBridgeNode(
        backend,
        {"ns": "net", "max_steps": 12, "seed": 3, "min_reward_readers": 1, "wait_for_agent_s": 3.0,
         "fallback_after_s": 0.4, "resend_after_s": 0.2},
        context=ros_context,
    )  # fmt: skip
    full = [entity_namespace("net", n) for n in ("a", "b", "c")]
    assert full == ["/net/a", "/net/b", "/net/c"] and list(bridge.specs) == full
    agents = [AgentNode(GreedyL1Agent, {"ns": ns}, context=ros_context, namespace=ns) for ns in full[:2]]  # none on c
    trainer = TrainerNode({"ns": full[0], "run_dir": str(tmp_path)}, context=ros_context)
    watch = Watch(ros_context, full)
    ex = SingleThreadedExecutor(context=ros_context)
    for n in (bridge, *agents, trainer, watch.node):
        ex.add_node(n)
    try:
        assert spin_until(ex, lambda: bridge.finished, timeout=30.0)
        spin_until(
            ex,
            lambda: (
                trainer.run_steps == 12 and len(watch.stats) == 3 and watch.stats[full[2]].get("state") == "finished"
            ),
            5.0,
        )
    finally:
        ex.shutdown()
        for n in (bridge, *agents, trainer, watch.node):
            n.destroy_node()
    assert len(backend.steps) == 12
    # a and b act greedily (argmin of their observation), c never answers: its program (action 0)
    counts = bridge.stepper.counts
    assert counts["c"].fallbacks == 12 and counts["a"].fallbacks == counts["b"].fallbacks == 0
    assert all(step["c"] == 0 for step in backend.steps)
    assert sorted(watch.specs) == full and all(watch.specs[ns]["namespace"] == ns for ns in full)
    assert watch.stats[full[2]]["fallbacks"] == "12" and watch.stats[full[0]]["fallbacks"] == "0"
    assert watch.stats[full[0]]["network_fallbacks"] == "12"
    assert trainer.run_steps == 12  # the trainer of entity a recorded every one of its steps


def _resco(net: str) -> tuple[str, str]:
    spec = importlib.util.find_spec("sumo_rl")
    assert spec is not None and spec.submodule_search_locations
    root = Path(list(spec.submodule_search_locations)[0], "nets", "RESCO", net)
    return str(root / f"{net}.net.xml"), str(root / f"{net}.rou.xml")


def test_cologne3_every_signal_under_its_own_agent(ros_context) -> None:
    net, route = _resco("cologne3")
    options = {"net": net, "route": route, "begin": 25200, "seconds": 100, "signals": "all",
               "observation": "traffic", "action_mask": True, "reward": "halting"}  # fmt: skip
    bridge = NetworkBridgeNode(
        config={"env": "sumo", "max_episodes": 1, "seed": 1, "wait_for_agent_s": 5.0},
        backend_options=options,
        context=ros_context,
    )
    seen: dict[str, SpaceSpec] = {}

    def random_agent(ns: str):
        def make(space: SpaceSpec, seed: int):
            seen[ns] = space
            return RandomAgent(space, seed)

        return make

    namespaces = list(bridge.specs)
    agents = [AgentNode(random_agent(ns), {"ns": ns}, context=ros_context, namespace=ns) for ns in namespaces]
    ex = SingleThreadedExecutor(context=ros_context)
    for n in (bridge, *agents):
        ex.add_node(n)
    try:
        assert spin_until(ex, lambda: bridge.finished, timeout=60.0)
    finally:
        ex.shutdown()
        for n in (bridge, *agents):
            n.destroy_node()
    assert len(namespaces) == 3 and sorted(s.action_n for s in seen.values()) == [3, 4, 4]
    assert bridge.stepper.total_steps == 20 and bridge.stepper.episodes == 1
    assert sum(c.fallbacks for c in bridge.stepper.counts.values()) == 0
    neighbours = {ns: bridge.specs[ns].extra["neighbours"] for ns in namespaces}
    assert all(n.startswith("/") and n in namespaces for ns in namespaces for n in neighbours[ns])
    assert all(np.isfinite(c.last_return or np.nan) for c in bridge.stepper.counts.values())


def test_the_stack_trains_one_learner_per_signal_and_resumes_them(tmp_path: Path) -> None:
    """run_stack over a network: an agent and a trainer per signal, each recording into its own
    folder; a resume continues every one of them and the episode ids."""
    import csv

    from cea_app.stack import StackConfig, run_in_process

    net, route = _resco("cologne3")
    backend = {"net": net, "route": route, "begin": 25200, "seconds": 60, "signals": "all", "reward": "halting"}
    run = tmp_path / "net"
    cfg = StackConfig(env="sumo", algo="random", steps=24, seed=4, run_dir=str(run), backend=backend)
    summary = run_in_process(cfg, progress=False)
    assert len(summary["network"]) == 3 and summary["steps"] == 24 and summary["episodes"] == 2
    folders = {ns: Path(e["run_dir"]) for ns, e in summary["entities"].items()}
    assert sorted(p.name for p in folders.values()) == sorted(ns.strip("/") for ns in summary["network"])
    run_in_process(StackConfig(**{**cfg.__dict__, "resume": True, "steps": 12}), progress=False)
    returns = set()
    for folder in folders.values():
        rows = list(csv.DictReader((folder / "metrics.csv").open()))
        assert [int(r["episode"]) for r in rows] == [0, 1, 2]  # the resumed sitting continued the ids
        assert all(float(r["trip_delay"]) > 0 for r in rows) and len({r["trip_delay"] for r in rows}) == 3
        returns.add(tuple(r["return"] for r in rows))
    assert len(returns) == 3  # each signal's own reward
    assert (
        len({tuple(r["trip_delay"] for r in csv.DictReader((f / "metrics.csv").open())) for f in folders.values()}) == 1
    )


@pytest.mark.parametrize("learners", ["independent", "shared"])
def test_evaluate_runs_a_classical_controller_and_a_network_runs_learners_on_every_signal(
    tmp_path: Path, capfd, learners: str
) -> None:
    import json

    from cea_app.evaluate import main as evaluate
    from cea_app.train import main as train

    net, route = _resco("cologne3")
    flags = ["--signals", "all", "--net", net, "--route", route, "--begin", "25200", "--seconds", "60"]
    assert evaluate([*flags, "--controller", "max-pressure", "--seeds", "10000", "--json"]) == 0
    lines = [json.loads(x) for x in capfd.readouterr().out.splitlines()]
    episode, summary = lines[0], lines[-1]
    assert summary["summary"] and summary["trip_delay"] > 0 and len(episode["signals"]) == 3
    assert summary["min_switches_per_hour"] <= summary["switches_per_hour"]

    run = tmp_path / "idqn"
    argv = ["--preset", "traffic", "--algo", "rdqn", *flags, "--steps", "24", "--checkpoint-every", "12"]
    assert train([*argv, "--learners", learners, "--run-dir", str(run), "--no-progress"]) == 0
    from cea_ros.core.checkpoint import Envelope

    ckpt = next(run.glob("*/checkpoints/step-000000024.ckpt"))
    record = Envelope.unpack(ckpt.read_bytes()).agent.get("shared")
    assert (record is not None) == (learners == "shared")
    if record:
        assert len(record["entities"]) == 3
    capfd.readouterr()
    assert evaluate(["--checkpoint", str(run), *flags, "--seeds", "10000"]) == 0
    out = capfd.readouterr().out
    assert "step-000000012.ckpt: network delay" in out and "step-000000024.ckpt: network delay" in out
    curve = (run / "eval_curve.csv").read_text().splitlines()
    assert curve[0].startswith("checkpoint,step,trip_delay") and len(curve) == 3
    assert evaluate(["--checkpoint", str(tmp_path), *flags]) == 2
    assert "has no summary.json" in capfd.readouterr().err


def test_two_bridges_feed_one_shared_learner_and_its_checkpoint_evaluates(tmp_path: Path, capfd) -> None:
    """--bridges 2: two SUMO bridges of the project's intersection, one learner; the decisions are
    split between them, each bridge has its own episodes and seeds; a bridge's checkpoint is the
    shared learner's and evaluates as any single-signal checkpoint."""
    import json

    from cea_app.evaluate import main as evaluate
    from cea_app.train import main as train
    from cea_ros.core.checkpoint import Envelope

    run = tmp_path / "b2"
    task = ["--preset", "traffic", "--episode-steps", "24"]
    assert train([*task, "--algo", "rdqn", "--bridges", "2", "--steps", "96", "--run-dir", str(run), "--no-progress",
                  "--final-eval", "0"]) == 0  # fmt: skip
    summary = json.loads((run / "summary.json").read_text())
    assert summary["network"] == ["/center/b0", "/center/b1"] and summary["steps"] == 96
    assert [e["steps"] for e in summary["entities"].values()] == [48, 48]
    rows = {b: (run / b / "metrics.csv").read_text().splitlines()[1:] for b in ("b0", "b1")}
    assert len(rows["b0"]) == len(rows["b1"]) == 2 and rows["b0"] != rows["b1"]  # their own traffic
    ckpt = sorted((run / "b1" / "checkpoints").glob("step-*.ckpt"))[-1]
    record = Envelope.unpack(ckpt.read_bytes()).agent["shared"]
    assert record["entities"] == ["/center/b0", "/center/b1"] and record["entity"] == "/center/b1"
    capfd.readouterr()
    assert evaluate(["--preset", "traffic", "--seconds", "120", "--checkpoint", str(ckpt), "--seeds", "10000"]) == 0
    assert "delay" in capfd.readouterr().out


@pytest.mark.parametrize("LEARNERS", ["independent", "shared"])
def test_a_network_checkpoint_drives_every_signal_live(tmp_path: Path, LEARNERS: str) -> None:
    """--live --checkpoint RUN of a network run: an inference-only agent per signal, each restored
    from its own checkpoint (one shared learner rebuilt for them), on a running network bridge's
    topics (cea-bridge in another process, no stream: someone else's controller)."""
    import json
    import os
    import subprocess
    import sys

    from cea_app.train import main as train

    net, route = _resco("cologne3")
    flags = ["--signals", "all", "--net", net, "--route", route, "--begin", "25200", "--seconds", "60"]
    run = tmp_path / "shared"
    base = ["--preset", "traffic", "--algo", "rdqn", *flags, "--learners", LEARNERS, "--no-progress"]
    assert train([*base, "--steps", "24", "--checkpoint-every", "12", "--run-dir", str(run)]) == 0
    params = {"env": "sumo", "signals": "all", "net": net, "route": route, "begin": 25200, "seconds": 60,
              "observation": "traffic", "action_mask": True, "reward": "halting", "min_phase": 20,
              "detection_m": 300.0, "max_steps": 36, "wait_for_agent_s": 20.0, "min_reward_readers": 1}  # fmt: skip
    ros = [x for k, v in params.items() for x in ("-p", f"{k}:={json.dumps(v) if isinstance(v, str) else v}")]
    bridge = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.node", "--ros-args", *ros],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ},
    )  # fmt: skip
    try:
        live = tmp_path / "live"
        code = train(["--live", "--checkpoint", str(run), "--steps", "24", "--run-dir", str(live), "--no-progress"])
        assert code == 0
    finally:
        bridge.terminate()
        out = bridge.communicate(timeout=20)[0]
    summary = json.loads((live / "summary.json").read_text())
    assert len(summary["network"]) == 3 and summary["live"]
    assert all(e["steps"] >= 24 for e in summary["entities"].values()), out[-3000:]
