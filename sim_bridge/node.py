"""The bridge node: owns one simulator and speaks the topic contract for its entity.

The step protocol (lockstep, live, the overlapped split step) is :class:`sim_bridge.stepper.Stepper`;
this node decodes actions for it, publishes what it asks to, and drives its watchdog.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64MultiArray, String

from msgs_py import codecs
from msgs_py.codecs import Observation, Reward
from msgs_py.errors import ContractError
from msgs_py.spec import EnvSpec
from msgs_py.topics import CLOCK_QOS, CLOCK_TOPIC, HOT_QOS, REWARD_QOS, SPEC_QOS, STATS_QOS, Topics
from node_common.roles import RoleWatch
from node_common.runtime import run_node_main
from sim_bridge.backends import SimBackend, make_backend
from sim_bridge.bridge_base import BridgeBase
from sim_bridge.config import MODES, BridgeConfig
from sim_bridge.stepper import Stepper

__all__ = ["MODES", "BridgeConfig", "BridgeNode", "main"]


class BridgeNode(BridgeBase):
    """Owns the simulator through its :class:`Stepper` (``self.stepper``: the counters). A
    lifecycle node: the simulator and the topics are made on configure, stepping starts on activate
    (both at construction with ``autostart``)."""

    backend: SimBackend
    spec: EnvSpec
    stepper: Stepper

    def __init__(
        self,
        backend: SimBackend | None = None,
        config: dict[str, Any] | None = None,
        backend_options: dict[str, Any] | None = None,
        **node_kwargs: Any,
    ) -> None:
        super().__init__(backend, config, backend_options, **node_kwargs)
        self.topics = Topics.of(self.cfg.namespace)
        self._obs_msg: Float64MultiArray | None = None  # the asked observation, for re-sends
        self._rew_msg: Float64MultiArray | None = None
        if self.cfg.autostart:
            self.start()

    def configure(self) -> None:
        """Start the simulator, publish the spec and make the topics and timers."""
        given, self._given_backend = self._given_backend, None
        self.backend = given if given is not None else make_backend(self.cfg.env, self._options)
        spec = self.backend.spec
        extra = {**spec.extra, "episode_start": "request"} if self.cfg.episode_start == "request" else spec.extra
        self.spec = dataclasses.replace(spec, stream=self.cfg.stream, extra=extra)
        self._spec_pub = self.create_publisher(String, self.topics.spec, SPEC_QOS)
        self._obs_pub = self.create_publisher(Float64MultiArray, self.topics.observation, HOT_QOS)
        self._rew_pub = self.create_publisher(Float64MultiArray, self.topics.reward, REWARD_QOS)
        self._stats_pub = self.create_publisher(DiagnosticArray, self.topics.stats, STATS_QOS)
        self._clock_pub = self.create_publisher(ClockMsg, CLOCK_TOPIC, CLOCK_QOS)
        self.create_subscription(Float64MultiArray, self.topics.action, self._on_action, HOT_QOS)
        if self.cfg.episode_start == "request":
            self.create_subscription(Float64MultiArray, self.topics.reset, self._on_reset, HOT_QOS)
        absent = (
            f"no agent on {self.topics.action} (or fewer than {self.cfg.min_reward_readers} "
            f"readers of {self.topics.reward})"
        )
        self.stepper = Stepper(self.backend, self.cfg, self, self._agent_present, absent=absent)
        self.roles = RoleWatch(self, [self.topics.action], fatal=self.cfg.exclusive_roles)
        self._spec_pub.publish(codecs.encode_spec(self.spec))
        self._publish_clock()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(self.stepper.tick_s, self._on_tick, clock=steady)
        self.create_timer(self.cfg.stats_period_s, self.publish_stats, clock=steady)
        self.get_logger().info(
            f"bridge for env {self.cfg.env!r} on {self.topics.ns} ({self.cfg.mode}); "
            f"obs {self.spec.obs_size}, action {self.spec.action_kind} "
            f"{self.spec.action_n or list(zip(self.spec.action_low, self.spec.action_high))}"
        )

    def _agent_present(self) -> bool:
        return (
            self._obs_pub.get_subscription_count() > 0
            and self.count_publishers(self.topics.action) > 0
            and self._rew_pub.get_subscription_count() >= self.cfg.min_reward_readers
        )

    # ------------------------------------------------------------ the stepper's port

    def ask(self, obs: Observation) -> None:
        """Publish the observation whose action is awaited."""
        self._obs_msg = codecs.encode_observation(obs, self.spec.stream)
        self._obs_pub.publish(self._obs_msg)

    def closing(self, obs: Observation) -> None:
        """Publish an episode's closing observation."""
        self._obs_pub.publish(codecs.encode_observation(obs, self.spec.stream))

    def reward(self, rew: Reward) -> None:
        """Publish a step's reward and the clock."""
        self._rew_msg = codecs.encode_reward(rew, self.spec)
        self._rew_pub.publish(self._rew_msg)
        self._publish_clock()

    def resend(self) -> None:
        """Publish the last reward and the asked observation again (receivers drop duplicates)."""
        if self._rew_msg is not None:
            self._rew_pub.publish(self._rew_msg)
        if self._obs_msg is not None:
            self._obs_pub.publish(self._obs_msg)

    # ------------------------------------------------------------ callbacks

    def _on_action(self, msg: Float64MultiArray) -> None:
        s = self.stepper
        if not self.active:
            s.drop("ahead", "the bridge is not active (lifecycle): no action is awaited")
            return
        if s.halted:
            return
        if s.expected is None:
            s.drop("stale" if s.previous is not None else "ahead", "no action is awaited now")
            return
        try:
            codecs.check_stream_tag(msg, self.spec.stream, "action")
            act = codecs.decode_action(msg, self.spec, s.expected, s.previous, clip=self.cfg.clip_actions)
        except ContractError as exc:
            s.drop(exc.kind, exc.reason)
            s.tick_if_late()
            return
        s.on_action(act)

    def _on_reset(self, msg: Float64MultiArray) -> None:
        s = self.stepper
        if not self.active:
            s.drop_reset("ahead", "the bridge is not active (lifecycle)")
            return
        try:
            codecs.check_stream_tag(msg, self.spec.stream, "reset")
            req = codecs.decode_reset(msg)
        except ContractError as exc:
            s.drop_reset(exc.kind, exc.reason)
            return
        s.on_reset(req)

    def stats(self) -> dict[str, float | int | str]:
        """Current counters (the content of the stats topic)."""
        out = {**self.stepper.stats(), **self.roles.stats(), "stream": self.spec.stream}
        if not self.active and not self.stepper.finished:
            out["state"] = "inactive (lifecycle: activate to step)"
        return out

    def publish_stats(self) -> None:
        """Publish the stats topic now (after a look at who else publishes actions)."""
        if self.roles.check() and self.roles.fatal and not self.stepper.halted:
            self.stepper.halt()
            self.stepper.stopped = True
        self._stats_pub.publish(codecs.encode_stats("bridge", self.stats(), self.get_clock().now().to_msg()))

    def finish_pending(self) -> None:
        """Publish the reward of the last step if it is still pending (before a shutdown)."""
        try:
            self.stepper.finish_pending()
        except Exception as exc:  # the context may be going down: the reward is lost, say so
            self.get_logger().warning(f"could not publish the last reward: {exc}")


def main(args: list[str] | None = None) -> int:
    """Run a bridge node alone: ``cea-bridge --ros-args -p env:=cartpole``; exits when finished.
    With ``-p env:=sumo -p signals:=all`` it is a network bridge (``network_node``), one namespace
    per signal."""

    def on_exit(node: BridgeNode, spin_until: Any) -> None:
        if node.configured and not node.finished:  # tell the trainer, which then takes its final checkpoint
            node.halt()
            node.finish_pending()
            node.stepper.stopped = True
            node.publish_stats()
            spin_until(lambda: False, 0.5)

    def build() -> Any:
        from sim_bridge.network_node import NetworkBridgeNode, wants_network

        return NetworkBridgeNode() if wants_network() else BridgeNode()

    return run_node_main(
        "cea-bridge",
        build,
        args,
        finished=lambda n: n.finished,
        on_exit=on_exit,
        failure=lambda n: n.role_failure,
    )


if __name__ == "__main__":
    raise SystemExit(main())
