"""Real rclpy nodes in one executor, each test with its own Context: the lockstep protocol."""

from __future__ import annotations

import array
import dataclasses

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from cea_ros.core.agent import Transition
from cea_ros.core.spaces import SpaceSpec
from cea_ros.nodes.agent_node import AgentNode
from cea_ros.nodes.trainer_node import TrainerNode
from msgs_py import codecs
from msgs_py.topics import HOT_QOS, REWARD_QOS, STATS_QOS, Topics
from node_common import runtime
from sim_bridge.backends.base import SplitStepBackend
from sim_bridge.backends.fake import FakeBackend
from sim_bridge.node import BridgeNode
from tests.conftest import spin_for, spin_until
from tests.fakes import SplitFakeBackend

NS = "fake"
T = Topics.of(NS)


class GreedyL1Agent:
    """Deterministic test agent: the action is argmin of the first 3 components; records everything."""

    def __init__(self, space: SpaceSpec, seed: int) -> None:
        self.space = space
        self.seen: list[np.ndarray] = []
        self.transitions: list[Transition] = []

    @staticmethod
    def policy(obs: np.ndarray) -> int:
        return int(np.argmin(obs[:3]))

    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        self.seen.append(obs.copy())
        return np.array([float(self.policy(obs))])

    def observe(self, transition: Transition) -> None:
        self.transitions.append(transition)

    def update(self) -> dict[str, float]:
        return {"calls": float(len(self.transitions))}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


class Probe:
    """A plain node standing in for any other ROS 2 participant: records and publishes raw messages."""

    def __init__(self, ctx) -> None:
        import rclpy

        self.node = rclpy.create_node("probe", context=ctx)
        self.obs: list[list[float]] = []
        self.rewards: list[list[float]] = []
        self.stats: dict[str, dict[str, str]] = {}
        self.node.create_subscription(
            Float64MultiArray, T.observation, lambda m: self.obs.append(list(m.data)), HOT_QOS
        )
        self.node.create_subscription(
            Float64MultiArray, T.reward, lambda m: self.rewards.append(list(m.data)), REWARD_QOS
        )
        self.node.create_subscription(DiagnosticArray, T.stats, self._on_stats, STATS_QOS)
        self.act_pub = self.node.create_publisher(Float64MultiArray, T.action, HOT_QOS)
        self.obs_pub = self.node.create_publisher(Float64MultiArray, T.observation, HOT_QOS)

    def _on_stats(self, msg: DiagnosticArray) -> None:
        self.stats.update(codecs.decode_stats(msg))

    def send_action(self, values: list[float]) -> None:
        m = Float64MultiArray()
        m.data = array.array("d", values)
        self.act_pub.publish(m)


def make_executor(ctx, *nodes, kind: str = "single"):
    ex = SingleThreadedExecutor(context=ctx) if kind == "single" else runtime.make_executor(kind, context=ctx)
    for n in nodes:
        ex.add_node(n)
    return ex


def teardown(ex, *nodes) -> None:
    ex.shutdown()
    for n in nodes:
        n.destroy_node()


@pytest.mark.parametrize("executor, background", [("events", False), ("single", False), ("events", True)])
def test_lockstep_pairs_every_observation_with_its_action(
    ros_context, tmp_path, executor: str, background: bool
) -> None:
    agents: list[GreedyL1Agent] = []

    def factory(space: SpaceSpec, seed: int) -> GreedyL1Agent:
        agents.append(GreedyL1Agent(space, seed))
        return agents[-1]

    bridge = BridgeNode(
        FakeBackend(episode_steps=10),
        {"ns": NS, "max_steps": 60, "seed": 3, "min_reward_readers": 3},
        context=ros_context,
    )
    agent = AgentNode(factory, {"ns": NS, "learn_in_background": background}, context=ros_context)
    trainer = TrainerNode({"ns": NS, "run_dir": str(tmp_path)}, context=ros_context)
    probe = Probe(ros_context)
    ex = make_executor(ros_context, bridge, agent, trainer, probe.node, kind=executor)
    try:
        assert spin_until(ex, lambda: bridge.finished, 20)
        assert spin_until(ex, lambda: trainer.episodes == 6, 5)
        spin_for(ex, 0.2)
    finally:
        teardown(ex, bridge, agent, trainer, probe.node)
    assert bridge.stepper.total_steps == 60 and bridge.stepper.episodes == 6
    assert bridge.stepper.fallbacks == 0 and sum(bridge.stepper.drops.values()) == 0
    # Pairing: the executed action of step (e, t) is the policy of observation (e, t).
    obs_by_id = {(int(o[0]), int(o[1])): np.array(o[4:]) for o in probe.obs}
    assert len(probe.rewards) == 60
    for r in probe.rewards:
        e, t, executed = int(r[0]), int(r[1]), r[7]
        assert executed == GreedyL1Agent.policy(obs_by_id[(e, t)]), (e, t)
    # Transitions reach the core with s, a, r, s' of the same step (the last may still be in flight).
    tr = agents[0].transitions
    assert len(tr) >= 59
    for i, x in enumerate(tr[:10]):
        np.testing.assert_array_equal(x.obs, obs_by_id[(0, i)])
        np.testing.assert_array_equal(x.next_obs, obs_by_id[(0, i + 1)])
        assert x.action[0] == GreedyL1Agent.policy(x.obs)
    assert tr[9].truncated and not tr[8].truncated
    # Every episode is recorded, with the deterministic returns of the fake env.
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert lines[0] == "episode,step,return,length,wall_s,fallbacks,l1,pool_real,pool_cf" and len(lines) == 7
    assert [r["length"] for r in trainer.rows] == [10] * 6
    rewards_ep0 = [r[2] for r in probe.rewards if r[0] == 0]
    assert trainer.rows[0]["return"] == pytest.approx(sum(rewards_ep0))


def test_timeout_resends_then_falls_back(ros_context) -> None:
    bridge = BridgeNode(
        FakeBackend(episode_steps=5),
        {"ns": NS, "wait_for_agent_s": 0.0, "resend_after_s": 0.1, "fallback_after_s": 0.45, "max_steps": 2},
        context=ros_context,
    )
    probe = Probe(ros_context)
    ex = make_executor(ros_context, bridge, probe.node)
    try:
        assert spin_until(ex, lambda: bridge.finished, 10)
        spin_for(ex, 0.2)
    finally:
        teardown(ex, bridge, probe.node)
    assert bridge.stepper.fallbacks == 2 and bridge.stepper.resends >= 4
    first_step = [o for o in probe.obs if (o[0], o[1]) == (0, 0)]
    assert len(first_step) >= 2  # the original and at least one re-send (late joiner may miss the first)
    fallback_rewards = {(r[0], r[1]) for r in probe.rewards if r[5] == 1.0}
    assert fallback_rewards == {(0, 0), (0, 1)}
    assert all(r[7] == 0.0 for r in probe.rewards)  # the fake's fallback action, reported as executed


def test_bad_actions_are_dropped_and_counted_and_the_run_goes_on(ros_context) -> None:
    bridge = BridgeNode(
        FakeBackend(episode_steps=5),
        {"ns": NS, "wait_for_agent_s": 0.0, "resend_after_s": 5.0, "fallback_after_s": 30.0},
        context=ros_context,
    )
    probe = Probe(ros_context)
    ex = make_executor(ros_context, bridge, probe.node)
    try:
        assert spin_until(ex, lambda: bridge.stepper.started and probe.act_pub.get_subscription_count() > 0, 10)
        for bad in ([0, 0], [0, 0, float("nan")], [0, 0, 7], [0, 0, 1.5], [0, 3, 1], [1, 0, 1]):
            probe.send_action(bad)
        assert spin_until(ex, lambda: sum(bridge.stepper.drops.values()) == 6, 5)
        assert bridge.stepper.total_steps == 0
        probe.send_action([0, 0, 2])  # the valid answer for (0, 0)
        assert spin_until(ex, lambda: bridge.stepper.total_steps == 1, 5)
        probe.send_action([0, 0, 1])  # the same step again
        probe.send_action([0, 2, 1])  # ahead of (0, 1)
        assert spin_until(ex, lambda: bridge.stepper.drops["duplicate"] == 1 and bridge.stepper.drops["ahead"] == 3, 5)
        probe.send_action([0, 1, 1])
        assert spin_until(ex, lambda: bridge.stepper.total_steps == 2, 5)
        bridge.publish_stats()
        assert spin_until(ex, lambda: probe.stats.get("bridge", {}).get("steps") == "2", 5)
    finally:
        teardown(ex, bridge, probe.node)
    assert (
        bridge.stepper.drops["malformed"] == 4
        and bridge.stepper.drops["duplicate"] == 1
        and bridge.stepper.drops["ahead"] == 3
    )
    assert probe.stats["bridge"]["dropped_malformed"] == "4"
    assert [r[7] for r in probe.rewards] == [2.0, 1.0]  # only the valid actions were executed


class MaskedFake(FakeBackend):
    """The fake env whose spec declares components 0..2 as its action mask (1.0 = feasible)."""

    def __init__(self) -> None:
        super().__init__(episode_steps=5)
        self._spec = dataclasses.replace(self._spec, action_mask=(0, 1, 2))


def test_an_infeasible_action_from_a_peer_is_counted_and_taken(ros_context) -> None:
    bridge = BridgeNode(
        MaskedFake(),
        {"ns": NS, "wait_for_agent_s": 0.0, "resend_after_s": 5.0, "fallback_after_s": 30.0},
        context=ros_context,
    )
    probe = Probe(ros_context)
    ex = make_executor(ros_context, bridge, probe.node)
    try:
        assert spin_until(ex, lambda: len(probe.obs) == 1 and probe.act_pub.get_subscription_count() > 0, 10)
        first = probe.obs[0][4:]
        bad = next(k for k in range(3) if first[k] < 0.5)  # the fake's start state has negative components
        probe.send_action([0, 0, bad])
        assert spin_until(ex, lambda: bridge.stepper.total_steps == 1 and len(probe.obs) == 2, 5)
        assert bridge.stepper.infeasible == 1
        s1 = probe.obs[-1][4:]
        feasible = [k for k in range(3) if s1[k] >= 0.5]  # s' = 0.5 s + e_a: the taken action is feasible now
        probe.send_action([0, 1, feasible[0]])
        assert spin_until(ex, lambda: bridge.stepper.total_steps == 2, 5)
        assert bridge.stepper.infeasible == 1
        bridge.publish_stats()
        assert spin_until(ex, lambda: probe.stats.get("bridge", {}).get("infeasible") == "1", 5)
    finally:
        teardown(ex, bridge, probe.node)


def test_agent_drops_bad_observations_and_answers_resends_with_the_same_action(ros_context) -> None:
    # A bridge that never starts (it waits for 99 reward readers): it only publishes the spec.
    bridge = BridgeNode(
        FakeBackend(),
        {"ns": NS, "wait_for_agent_s": 600.0, "min_reward_readers": 99, "stream": "run-1"},
        context=ros_context,
    )
    agent = AgentNode(None, {"ns": NS, "algo": "random"}, context=ros_context)
    probe = Probe(ros_context)
    actions: list[list[float]] = []
    probe.node.create_subscription(Float64MultiArray, T.action, lambda m: actions.append(list(m.data)), HOT_QOS)
    ex = make_executor(ros_context, bridge, agent, probe.node)

    def obs(values: list[float], stream: str | None = None) -> Float64MultiArray:
        m = Float64MultiArray()
        m.data = array.array("d", values)
        return codecs.tag_stream(m, bridge.spec.stream if stream is None else stream)  # as the bridge sends it

    try:
        assert spin_until(ex, lambda: agent.session.spec is not None and probe.obs_pub.get_subscription_count() > 0, 10)
        probe.obs_pub.publish(obs([5, 3, 0, 0, 1, 2, 3, 4], stream="another-run"))  # a second stack's
        probe.obs_pub.publish(obs([5, 3, 0, 0, 1, 2, 3, 4], stream=""))  # untagged, while the spec is tagged
        assert spin_until(ex, lambda: agent.session.drops["foreign"] == 2, 5) and not actions
        probe.obs_pub.publish(obs([0, 0, 0, 0, float("nan"), 0, 0, 0]))  # NaN
        probe.obs_pub.publish(obs([0, 0, 0, 0, 1, 2]))  # wrong size
        assert spin_until(ex, lambda: agent.session.drops["malformed"] == 2, 5)
        probe.obs_pub.publish(obs([5, 3, 0, 0, 1, 2, 3, 4]))
        assert spin_until(ex, lambda: len(actions) == 1, 5)
        probe.obs_pub.publish(obs([5, 3, 0, 0, 1, 2, 3, 4]))  # a re-send of the same step
        assert spin_until(ex, lambda: len(actions) == 2, 5)
        probe.obs_pub.publish(obs([5, 2, 0, 0, 1, 2, 3, 4]))  # older than the newest
        assert spin_until(ex, lambda: agent.session.drops["stale"] == 1, 5)
    finally:
        teardown(ex, bridge, agent, probe.node)
    assert actions[0] == actions[1] and actions[0][:2] == [5, 3]
    assert agent.session.answers_resent == 1 and agent.session.actions_sent == 1
    assert agent.stats()["dropped_malformed"] == 2


def test_simulator_fault_truncates_the_episode_and_the_run_continues(ros_context, tmp_path) -> None:
    bridge = BridgeNode(
        FakeBackend(episode_steps=10, fail_at_step=4),
        {"ns": NS, "max_steps": 25, "min_reward_readers": 2},
        context=ros_context,
    )
    agent = AgentNode(None, {"ns": NS, "algo": "random"}, context=ros_context)
    trainer = TrainerNode({"ns": NS, "run_dir": str(tmp_path)}, context=ros_context)
    ex = make_executor(ros_context, bridge, agent, trainer)
    try:
        assert spin_until(ex, lambda: bridge.finished, 20)
        spin_until(ex, lambda: trainer.steps == 25, 3)
    finally:
        teardown(ex, bridge, agent, trainer)
    assert bridge.stepper.sim_faults == 1 and bridge.stepper.total_steps == 25
    assert [r["length"] for r in trainer.rows] == [4, 10, 10]  # the faulty episode ended at its 4th step


def test_split_backend_publishes_the_observation_before_the_reward_and_loses_none(ros_context, tmp_path) -> None:
    backend = SplitFakeBackend(episode_steps=10)
    assert isinstance(backend, SplitStepBackend) and not isinstance(FakeBackend(), SplitStepBackend)
    bridge = BridgeNode(backend, {"ns": NS, "max_steps": 30, "seed": 3, "min_reward_readers": 3}, context=ros_context)
    backend.expected = lambda: bridge.stepper.expected
    agents: list[GreedyL1Agent] = []
    agent = AgentNode(
        lambda space, seed: agents.append(GreedyL1Agent(space, seed)) or agents[-1], {"ns": NS}, context=ros_context
    )
    trainer = TrainerNode({"ns": NS, "run_dir": str(tmp_path)}, context=ros_context)
    probe = Probe(ros_context)
    ex = make_executor(ros_context, bridge, agent, trainer, probe.node, kind="events")
    try:
        assert spin_until(ex, lambda: bridge.finished, 20)
        assert spin_until(ex, lambda: trainer.episodes == 3 and len(probe.rewards) == 30, 5)
    finally:
        teardown(ex, bridge, agent, trainer, probe.node)
    assert bridge.stepper.total_steps == 30 and bridge.stepper.episodes == 3 and sum(bridge.stepper.drops.values()) == 0
    # Mid-episode, the metrics were collected once the agent had answered the next observation
    # and its action was handed to the simulator; at an episode's last step, right away.
    assert len(backend.finishes) == 30
    for t, expected, next_action_given in backend.finishes:
        assert expected is None, t  # no step awaited an action: it was being applied
        assert next_action_given == (t % 10 != 0), t
    # Every reward arrived once, with its metrics (l1 = 1 - reward for the fake env).
    ids = sorted((int(r[0]), int(r[1])) for r in probe.rewards)
    assert ids == [(e, t) for e in range(3) for t in range(10)]
    for r in probe.rewards:
        assert r[-1] == pytest.approx(1.0 - r[2])
    obs_by_id = {(int(o[0]), int(o[1])): np.array(o[4:]) for o in probe.obs}
    for r in probe.rewards:
        assert r[7] == GreedyL1Agent.policy(obs_by_id[(int(r[0]), int(r[1]))])
    assert len(agents[0].transitions) >= 29
    assert [r["length"] for r in trainer.rows] == [10, 10, 10]


def test_split_backend_fault_after_the_observation_ends_the_episode(ros_context, tmp_path) -> None:
    backend = SplitFakeBackend(episode_steps=10, fail_finish_at_step=4)
    bridge = BridgeNode(backend, {"ns": NS, "max_steps": 24, "min_reward_readers": 2}, context=ros_context)
    backend.expected = lambda: bridge.stepper.expected
    agent = AgentNode(None, {"ns": NS, "algo": "random"}, context=ros_context)
    trainer = TrainerNode({"ns": NS, "run_dir": str(tmp_path)}, context=ros_context)
    ex = make_executor(ros_context, bridge, agent, trainer, kind="events")
    try:
        assert spin_until(ex, lambda: bridge.finished, 20)
        spin_until(ex, lambda: trainer.steps == 24, 3)
        # The failed finish came with the next action (it is void, consumed) or from the watchdog
        # (the agent's answer to the void observation arrives later and is dropped as stale).
        with_action = next(given for t, _, given in backend.finishes if t == 4)
        stale = 0 if with_action else 1
        spin_until(ex, lambda: bridge.stepper.drops["stale"] == stale, 2)
    finally:
        teardown(ex, bridge, agent, trainer)
    assert bridge.stepper.sim_faults == 1 and bridge.stepper.total_steps == 24 and bridge.stepper.episodes == 3
    assert [r["length"] for r in trainer.rows] == [4, 10, 10]  # ended, truncated, at its 4th step
    assert bridge.stepper.drops["stale"] == stale and sum(bridge.stepper.drops.values()) == stale


def test_use_sim_time_follows_the_bridge_clock(ros_context) -> None:
    bridge = BridgeNode(FakeBackend(episode_steps=50), {"ns": NS, "max_steps": 30}, context=ros_context)
    agent = AgentNode(
        None,
        {"ns": NS, "algo": "random"},
        context=ros_context,
        parameter_overrides=[Parameter("use_sim_time", Parameter.Type.BOOL, True)],
    )
    ex = make_executor(ros_context, bridge, agent)
    try:
        assert spin_until(ex, lambda: bridge.finished, 20)
        assert spin_until(ex, lambda: agent.get_clock().now().nanoseconds == 30 * 10**9, 5)
    finally:
        teardown(ex, bridge, agent)


def test_live_mode_without_agent_runs_on_fallbacks(ros_context) -> None:
    bridge = BridgeNode(
        FakeBackend(),
        {"ns": NS, "mode": "live", "live_deadline_s": 0.01, "wait_for_agent_s": 0.0, "max_steps": 15},
        context=ros_context,
    )
    ex = make_executor(ros_context, bridge)
    try:
        assert spin_until(ex, lambda: bridge.finished, 10)
    finally:
        teardown(ex, bridge)
    assert bridge.stepper.total_steps == 15 and bridge.stepper.fallbacks == 15 and bridge.stepper.timeouts == 15


def test_clean_shutdown_closes_the_backend(ros_context) -> None:
    closed: list[bool] = []

    class Closing(FakeBackend):
        def close(self) -> None:
            closed.append(True)

    bridge = BridgeNode(Closing(), {"ns": NS}, context=ros_context)
    agent = AgentNode(None, {"ns": NS, "algo": "random"}, context=ros_context)
    ex = make_executor(ros_context, bridge, agent)
    spin_until(ex, lambda: bridge.stepper.total_steps > 5, 10)
    teardown(ex, bridge, agent)
    ros_context.try_shutdown()
    assert closed == [True] and bridge.stepper.total_steps > 5


@pytest.mark.parametrize(
    "config, match",
    [
        ({"env": "nosuch"}, "choose one of: fake"),
        ({"mode": "turbo"}, "lockstep, live"),
        ({"resend_after_s": 2.0, "fallback_after_s": 1.0}, "fallback_after_s"),
    ],
)
def test_bad_bridge_parameters_say_what_is_valid(ros_context, config, match) -> None:
    with pytest.raises(ValueError, match=match):
        BridgeNode(FakeBackend(), config, context=ros_context)


def test_agent_and_trainer_need_a_namespace(ros_context) -> None:
    with pytest.raises(ValueError, match="ns is empty"):
        AgentNode(None, {}, context=ros_context)
    with pytest.raises(ValueError, match="ns is empty"):
        TrainerNode({}, context=ros_context)


def test_live_sumo_without_agent_keeps_the_signal_program(ros_context) -> None:
    """Live mode on SUMO, nobody answering: every decision is the backend's fallback (the signal's
    own program), counted, and reported as executed."""
    from sim_bridge.backends import SumoOptions, make_backend

    backend = make_backend("sumo", SumoOptions(seconds=100))
    bridge = BridgeNode(
        backend,
        {
            "env": "sumo",
            "ns": "center",
            "mode": "live",
            "live_deadline_s": 0.01,
            "wait_for_agent_s": 0.0,
            "max_steps": 12,
        },
        context=ros_context,
    )
    rewards: list[list[float]] = []
    import rclpy

    probe = rclpy.create_node("probe", context=ros_context)
    probe.create_subscription(Float64MultiArray, "/center/reward", lambda m: rewards.append(list(m.data)), REWARD_QOS)
    ex = make_executor(ros_context, bridge, probe)
    try:
        assert spin_until(ex, lambda: bridge.finished, 60)
        spin_until(ex, lambda: len(rewards) >= 12, 5)
    finally:
        teardown(ex, bridge, probe)
    assert bridge.stepper.total_steps == 12 and bridge.stepper.fallbacks == 12 and bridge.stepper.timeouts == 12
    assert all(r[5] == 1.0 for r in rewards) and len(rewards) >= 12
    # The first executed phases follow the program (35 s / 15 s greens on the 5 s grid: 7, 3, 7, 3).
    phases = [int(r[7]) for r in rewards[:12]]
    assert phases[:7] == [phases[0]] * 7 and phases[7] != phases[0], phases


def test_final_checkpoint_asked_while_a_periodic_one_is_in_flight_is_still_written(ros_context, tmp_path) -> None:
    # The periodic checkpoint at step 40 is asked for as the run finishes at step 40: the final
    # one, asked for while it is in flight, must follow it (it was once dropped: the run hung).
    bridge = BridgeNode(
        FakeBackend(episode_steps=10), {"ns": NS, "max_steps": 40, "min_reward_readers": 2}, context=ros_context
    )
    agent = AgentNode(None, {"ns": NS, "algo": "random"}, context=ros_context)
    trainer = TrainerNode({"ns": NS, "run_dir": str(tmp_path), "checkpoint_every": 40}, context=ros_context)
    ex = make_executor(ros_context, bridge, agent, trainer)
    try:
        assert spin_until(ex, lambda: bridge.finished, 20)
        assert spin_until(ex, lambda: trainer.done, 5), "the final checkpoint was never written"
    finally:
        teardown(ex, bridge, agent, trainer)
    # Two writes: the periodic one (due at the 40th reward), then the final one, which waits for
    # that reward whenever the bridge's "finished" comes first (the rule: test_checkpoint_schedule.py).
    assert trainer.session.checkpoints_written == 2 and trainer.session.checkpoint_errors == 0
    assert (tmp_path / "checkpoints" / "step-000000040.ckpt").exists()


@pytest.mark.parametrize(
    ("name", "env"), [("traffic", "sumo"), ("congested", "sumo"), ("sumo-rl", "sumo"), ("paper", "highway")]
)
def test_a_task_preset_is_a_ros_parameters_file_for_the_bridge(name: str, env: str) -> None:
    """``cea-bridge --ros-args --params-file <preset>.yaml`` gives the bridge the preset's task."""
    import rclpy
    from rclpy.context import Context

    from cea_app.presets import load_preset, preset_file
    from sim_bridge.backends import options_for

    ctx = Context()
    path = preset_file(name, env)
    rclpy.init(args=["--ros-args", "--params-file", str(path)], context=ctx)
    try:
        bridge = BridgeNode(None, {"ns": NS, "autostart": False}, context=ctx)  # nothing starts before configure
        try:
            preset = load_preset(name, env)
            assert bridge.cfg.env == env and bridge.cfg.episode_seeds == (preset.episode_seeds or "varied")
            assert bridge._options == options_for(env, preset.options)
        finally:
            bridge.destroy_node()
    finally:
        ctx.try_shutdown()


def test_a_shown_preset_starts_the_bridge_and_the_agent_with_its_settings(tmp_path, capsys) -> None:
    """``cea-presets show traffic --algo rdqn > f.yaml``: the task for the bridge, the algo and its
    tuned overrides for the agent, from one parameters file."""
    import json

    import rclpy
    from rclpy.context import Context

    from cea_app.presets import main

    assert main(["show", "traffic", "--algo", "rdqn"]) == 0
    path = tmp_path / "traffic.yaml"
    path.write_text(capsys.readouterr().out)
    ctx = Context()
    rclpy.init(args=["--ros-args", "--params-file", str(path)], context=ctx)
    try:
        bridge = BridgeNode(None, {"ns": NS, "autostart": False}, context=ctx)
        agent = AgentNode(None, {"ns": NS}, context=ctx)
        try:
            assert bridge._options.observation == "traffic" and bridge._options.min_phase == 20
            assert agent.cfg.algo == "rdqn"
            assert json.loads(agent.cfg.overrides) == {"gamma": 0.95, "v_min": -30.0, "v_max": 0.0}
        finally:
            agent.destroy_node()
            bridge.destroy_node()
    finally:
        ctx.try_shutdown()


def test_every_node_parameter_is_described_by_its_field_docstring(ros_context) -> None:
    from node_common.params import field_docs
    from sim_bridge.config import BridgeConfig

    docs = field_docs(BridgeConfig)
    assert docs["resend_after_s"].startswith("Lockstep: re-send reward + observation")
    bridge = BridgeNode(FakeBackend(), {"ns": NS}, context=ros_context)
    # a sumo bridge declares SumoOptions' parameters (nothing starts before configure)
    sumo = BridgeNode(None, {"ns": NS, "env": "sumo", "autostart": False}, {"seconds": 100}, context=ros_context)
    try:
        for name in ("env", "resend_after_s", "overlap_metrics", "episode_steps", "fail_at_step"):
            assert bridge.describe_parameter(name).description, name
        assert not bridge.has_parameter("reward")  # a fake bridge has no SUMO options
        assert bridge.describe_parameter("resend_after_s").description == docs["resend_after_s"]
        for name in ("reward", "min_phase", "begin", "seconds"):
            assert sumo.describe_parameter(name).description, name
        assert sumo.describe_parameter("begin").description.startswith("Simulated second each episode starts at")
        assert sumo.get_parameter_or("begin").type_ == Parameter.Type.NOT_SET  # the scenario's own
        assert sumo.get_parameter("seconds").value == 100
        assert sumo._options.begin is None and sumo._options.seconds == 100
    finally:
        bridge.destroy_node()
        sumo.destroy_node()


def test_a_second_publisher_on_a_role_topic_is_named(ros_context, tmp_path) -> None:
    # A stranger publishes on the bridge's action topic and the agent's observation topic: each node
    # names it on its stats; with exclusive_roles the bridge stops and says why.
    bridge = BridgeNode(FakeBackend(episode_steps=10), {"ns": NS, "max_steps": 40}, context=ros_context)
    agent = AgentNode(None, {"ns": NS, "algo": "random"}, context=ros_context)
    probe = Probe(ros_context)  # it has publishers on the action and observation topics
    ex = make_executor(ros_context, bridge, agent, probe.node)
    try:
        assert spin_until(ex, lambda: bridge.finished, 20)
        assert spin_until(ex, lambda: "2 publishers" in str(agent.stats()["role_conflict"]), 5)
        bridge.publish_stats()
    finally:
        teardown(ex, bridge, agent, probe.node)
    assert f"2 publishers on {T.action}" in str(bridge.stats()["role_conflict"])  # the agent and the probe
    assert "/probe" in str(bridge.stats()["role_conflict"]) and "/agent" in str(bridge.stats()["role_conflict"])
    assert f"on {T.observation}" in str(agent.stats()["role_conflict"]) and int(agent.stats()["role_conflicts"]) >= 1
    assert bridge.stepper.total_steps == 40  # warned, not stopped

    bridge = BridgeNode(FakeBackend(), {"ns": NS, "exclusive_roles": True}, context=ros_context)
    probe = Probe(ros_context)
    agent = AgentNode(None, {"ns": NS, "algo": "random"}, context=ros_context)
    ex = make_executor(ros_context, bridge, agent, probe.node)
    try:
        assert spin_until(ex, lambda: bool(bridge.role_failure), 10)
        steps = bridge.stepper.total_steps
        spin_for(ex, 0.5)
    finally:
        teardown(ex, bridge, agent, probe.node)
    assert bridge.stepper.halted and bridge.stepper.total_steps == steps and bridge.stats()["state"] == "stopped"


def test_managed_bridge_and_trainer_wait_for_their_lifecycle_transitions(ros_context, tmp_path) -> None:
    """autostart false: nothing is opened or published until configure (here over the ROS
    change_state service for the bridge), nothing is stepped or recorded until activate."""
    from lifecycle_msgs.msg import Transition as LcTransition
    from lifecycle_msgs.srv import ChangeState
    from rclpy.lifecycle import TransitionCallbackReturn

    closed: list[bool] = []

    class ClosingFake(FakeBackend):
        def close(self) -> None:
            closed.append(True)

    bridge = BridgeNode(
        ClosingFake(episode_steps=5), {"ns": NS, "max_steps": 10, "autostart": False}, context=ros_context
    )
    trainer = TrainerNode({"ns": NS, "run_dir": str(tmp_path / "run"), "autostart": False}, context=ros_context)
    agent = AgentNode(None, {"ns": NS, "algo": "random"}, context=ros_context)
    probe = Probe(ros_context)
    change = probe.node.create_client(ChangeState, "/bridge/change_state")
    ex = make_executor(ros_context, bridge, agent, trainer, probe.node)
    try:
        spin_for(ex, 1.0)
        assert agent.session.spec is None and not (tmp_path / "run").exists() and probe.obs == []
        assert not bridge.finished and bridge.role_failure == "" and not trainer.done
        assert "never configured" in trainer.record_problem()
        # Service discovery went past 5 s once in CI (1 in many runs); 20 s, and the graph if not.
        assert change.wait_for_service(timeout_sec=20.0), probe.node.get_service_names_and_types()
        req = ChangeState.Request()
        req.transition.id = LcTransition.TRANSITION_CONFIGURE
        fut = change.call_async(req)
        assert spin_until(ex, lambda: fut.done(), 5) and fut.result().success
        assert spin_until(ex, lambda: agent.session.spec is not None, 5)  # the spec is out
        assert trainer.trigger_configure() == TransitionCallbackReturn.SUCCESS
        spin_for(ex, 1.0)
        for _ in range(5):  # actions while inactive are dropped and start nothing
            probe.send_action([0, 0, 1])
        spin_for(ex, 0.5)
        assert probe.obs == [] and bridge.stepper.total_steps == 0 and "inactive" in str(bridge.stats()["state"])
        assert not bridge.stepper.started and bridge.stepper.drops["ahead"] >= 1
        assert bridge.trigger_activate() == TransitionCallbackReturn.SUCCESS
        assert spin_until(ex, lambda: bridge.finished, 10)
        spin_for(ex, 0.5)
        assert trainer.steps == 0  # not active: the rewards are held, not recorded
        assert trainer.trigger_activate() == TransitionCallbackReturn.SUCCESS
        assert spin_until(ex, lambda: trainer.steps == 10 and trainer.episodes == 2, 5)
    finally:
        teardown(ex, bridge, agent, trainer, probe.node)
    assert closed == [True]  # once, by destroy_node


def test_a_failed_configure_is_refused_and_kept(ros_context, tmp_path) -> None:
    from rclpy.lifecycle import TransitionCallbackReturn

    trainer = TrainerNode({"ns": NS, "run_dir": str(tmp_path), "resume": True, "autostart": False}, context=ros_context)
    try:
        assert trainer.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert "no usable checkpoint" in str(trainer.configure_error)
    finally:
        trainer.destroy_node()
    with pytest.raises(ValueError, match="no usable checkpoint"):  # autostart raises it
        TrainerNode({"ns": NS, "run_dir": str(tmp_path), "resume": True}, context=ros_context)


def test_under_a_run_token_a_stranger_cannot_read_the_state_or_restore_its_own(ros_context, tmp_path) -> None:
    # issue 13 C: the agent and the trainer share a run token; a third node on the domain calls
    # agent/save, reads agent/state and publishes a well-formed checkpoint on agent/restore.
    import rclpy
    from std_msgs.msg import UInt8MultiArray
    from std_srvs.srv import Trigger

    from cea_ros.core.checkpoint import CheckpointError, Envelope
    from msgs_py.seal import is_sealed, write_token_file
    from msgs_py.topics import STATE_QOS

    token = tmp_path / "run_token"
    write_token_file(token)
    sealed = {"ns": NS, "run_token_file": str(token)}
    bridge = BridgeNode(
        FakeBackend(episode_steps=10), {"ns": NS, "max_steps": 40, "min_reward_readers": 2}, context=ros_context
    )
    agent = AgentNode(None, {**sealed, "algo": "random"}, context=ros_context)
    trainer = TrainerNode({**sealed, "run_dir": str(tmp_path / "run")}, context=ros_context)
    stranger = rclpy.create_node("stranger", context=ros_context)
    heard: list[bytes] = []
    stranger.create_subscription(UInt8MultiArray, T.agent_state, lambda m: heard.append(bytes(m.data)), STATE_QOS)
    save = stranger.create_client(Trigger, T.agent_save)
    ex = make_executor(ros_context, bridge, agent, trainer, stranger)
    try:
        assert spin_until(ex, lambda: agent.session.agent is not None and save.service_is_ready(), 10)
        save.call_async(Trigger.Request())  # the agent answers anyone, but what it publishes is sealed
        assert spin_until(ex, lambda: bridge.finished and trainer.done, 30)
    finally:
        teardown(ex, bridge, agent, trainer, stranger)
    assert heard and all(is_sealed(h) for h in heard)
    with pytest.raises(CheckpointError):
        Envelope.unpack(heard[0])
    assert trainer.session.checkpoints_written == 1 and trainer.session.refused_state == 0
    (ckpt,) = (tmp_path / "run" / "checkpoints").glob("step-*.ckpt")
    forged = Envelope.unpack(ckpt.read_bytes())  # a well-formed checkpoint, published in plain
    forged = dataclasses.replace(forged, node={"actions": 999, "transitions": 999})

    # A deployment: the stranger's checkpoint is there first (latched); the trainer's sealed one wins.
    stranger = rclpy.create_node("stranger", context=ros_context)
    pub = stranger.create_publisher(UInt8MultiArray, T.agent_restore, STATE_QOS)
    pub.publish(UInt8MultiArray(data=array.array("B", forged.pack())))
    agent = AgentNode(None, {**sealed, "algo": "random", "wait_for_restore": True}, context=ros_context)
    ex = make_executor(ros_context, agent, stranger)
    try:
        assert spin_until(ex, lambda: agent.session.refused_restore == 1, 10)
        trainer = TrainerNode(
            {**sealed, "run_dir": str(tmp_path / "live"), "checkpoint_file": str(ckpt), "final_checkpoint": False},
            context=ros_context,
        )
        ex.add_node(trainer)
        bridge = BridgeNode(FakeBackend(episode_steps=10), {"ns": NS, "max_steps": 10}, context=ros_context)
        ex.add_node(bridge)
        assert spin_until(ex, lambda: agent.session.restored, 10)
    finally:
        teardown(ex, agent, stranger, trainer, bridge)
    assert agent.session.transitions != 999 and agent.stats()["refused_restore"] == 1


def test_a_late_agent_hears_its_own_spec_among_other_stacks_latched_specs(ros_context) -> None:
    # Five other stacks' bridges latch their specs on the namespace: a late joiner receives all six
    # at once. With a reader history of 1 they pushed each other out and the agent, bound to its
    # stream, could miss its own for good (the run then hung: the intermittent e2e failure).
    bridges = [
        BridgeNode(
            FakeBackend(),
            {"ns": NS, "wait_for_agent_s": 600.0, "min_reward_readers": 99, "stream": s},
            context=ros_context,
        )  # fmt: skip
        for s in ("other-1", "other-2", "mine", "other-3", "other-4", "other-5")
    ]
    ex = make_executor(ros_context, *bridges)
    try:
        spin_for(ex, 0.5)
        for _ in range(5):
            agent = AgentNode(None, {"ns": NS, "algo": "random", "stream": "mine"}, context=ros_context)
            ex.add_node(agent)
            try:
                assert spin_until(ex, lambda a=agent: a.session.spec is not None, 5), "the agent never heard its spec"
                assert agent.session.spec.stream == "mine"
            finally:
                ex.remove_node(agent)
                agent.destroy_node()
    finally:
        teardown(ex, *bridges)
