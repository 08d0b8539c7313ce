"""The network bridge as real rclpy nodes: one namespace per entity, one agent node on each,
unchanged; the network steps once every entity's action is there; a silent entity falls back alone.
Then RESCO cologne3 in SUMO, every signal under its own agent (the commands: test_network_stack.py)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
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
