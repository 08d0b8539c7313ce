"""The network bridge node: one simulator of many entities (every signal of a SUMO net), each
entity on its own namespace with the single-entity contract's topics (spec, observation, reward,
action, reset, stats), so a single-signal peer of the contract works unchanged on any of them.

Entity ``k``'s namespace is ``/<ns>/<name>`` (``ns`` the bridge's, empty: ``/<name>``; ``name``
from the signal's id, ``sumo.network.signal_namespaces``); its spec's ``extra`` names it
(``namespace``, ``ts_id``) and its neighbours by namespace. The step protocol is
:class:`sim_bridge.network_stepper.NetworkStepper`.
"""

from __future__ import annotations

import dataclasses
import functools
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
from sim_bridge.backends import NetworkBackend, make_network_backend
from sim_bridge.bridge_base import BridgeBase
from sim_bridge.network_stepper import NetworkStepper

__all__ = ["NetworkBridgeNode", "entity_namespace", "wants_network"]


def entity_namespace(base: str, name: str) -> str:
    """The full namespace of entity ``name`` under the bridge's namespace ``base`` ('' = the root)."""
    base = base.strip("/")
    return f"/{base}/{name}" if base else f"/{name}"


class NetworkBridgeNode(BridgeBase):
    """Owns a network simulator through its :class:`NetworkStepper` (``self.stepper``); a lifecycle
    node as :class:`sim_bridge.node.BridgeNode` is."""

    backend: NetworkBackend
    stepper: NetworkStepper

    def __init__(
        self,
        backend: NetworkBackend | None = None,
        config: dict[str, Any] | None = None,
        backend_options: dict[str, Any] | None = None,
        **node_kwargs: Any,
    ) -> None:
        super().__init__(backend, config, backend_options, **node_kwargs)
        self.specs: dict[str, EnvSpec] = {}
        """Each entity's spec as published, by its full namespace."""
        self.topics: dict[str, Topics] = {}
        self._full: dict[str, str] = {}  # the backend's entity name -> its full namespace
        self._obs_msg: dict[str, Float64MultiArray] = {}
        self._rew_msg: dict[str, Float64MultiArray] = {}
        if self.cfg.autostart:
            self.start()

    def configure(self) -> None:
        """Start the simulator, publish every entity's spec and make the topics and timers."""
        given, self._given_backend = self._given_backend, None
        self.backend = given if given is not None else make_network_backend(self.cfg.env, self._options)
        names = list(self.backend.specs)
        self._full = {n: entity_namespace(self.cfg.ns, n) for n in names}
        self._pubs: dict[str, dict[str, Any]] = {}
        for name, spec in self.backend.specs.items():
            full = self._full[name]
            extra = {**spec.extra, "namespace": full}
            if "neighbours" in extra:
                extra["neighbours"] = [self._full.get(n, n) for n in extra["neighbours"]]
            if self.cfg.episode_start == "request":
                extra["episode_start"] = "request"
            self.specs[full] = dataclasses.replace(spec, stream=self.cfg.stream, extra=extra)
            t = self.topics[full] = Topics.of(full)
            self._pubs[full] = {
                "spec": self.create_publisher(String, t.spec, SPEC_QOS),
                "obs": self.create_publisher(Float64MultiArray, t.observation, HOT_QOS),
                "rew": self.create_publisher(Float64MultiArray, t.reward, REWARD_QOS),
                "stats": self.create_publisher(DiagnosticArray, t.stats, STATS_QOS),
            }
            self.create_subscription(Float64MultiArray, t.action, functools.partial(self._on_action, name), HOT_QOS)
            if self.cfg.episode_start == "request":
                self.create_subscription(Float64MultiArray, t.reset, functools.partial(self._on_reset, name), HOT_QOS)
        self._clock_pub = self.create_publisher(ClockMsg, CLOCK_TOPIC, CLOCK_QOS)
        self.stepper = NetworkStepper(
            self.backend,
            self.cfg,
            self,
            self._agents_present,
            absent=f"not every entity has an agent (or {self.cfg.min_reward_readers} reward readers)",
        )
        self.roles = RoleWatch(self, [t.action for t in self.topics.values()], fatal=self.cfg.exclusive_roles)
        for full, spec in self.specs.items():
            self._pubs[full]["spec"].publish(codecs.encode_spec(spec))
        self._publish_clock()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(self.stepper.tick_s, self._on_tick, clock=steady)
        self.create_timer(self.cfg.stats_period_s, self.publish_stats, clock=steady)
        self.get_logger().info(
            f"network bridge for env {self.cfg.env!r} ({self.cfg.mode}): {len(self.specs)} entities, "
            f"{', '.join(self.specs)}"
        )
        left = list(getattr(self.backend, "uncontrolled", []))
        if left:
            self.get_logger().warning(
                f"{len(left)} traffic light(s) run their own program, uncontrolled (fewer than two green "
                f"phases): {', '.join(left)}"
            )

    def _agents_present(self) -> bool:
        for full, t in self.topics.items():
            p = self._pubs[full]
            if (
                p["obs"].get_subscription_count() == 0
                or self.count_publishers(t.action) == 0
                or p["rew"].get_subscription_count() < self.cfg.min_reward_readers
            ):
                return False
        return True

    # ------------------------------------------------------------ the stepper's port

    def ask(self, ns: str, obs: Observation) -> None:
        """Publish entity ``ns``'s observation whose action is awaited."""
        full = self._full[ns]
        self._obs_msg[full] = codecs.encode_observation(obs, self.cfg.stream)
        self._pubs[full]["obs"].publish(self._obs_msg[full])

    def closing(self, ns: str, obs: Observation) -> None:
        """Publish entity ``ns``'s closing observation."""
        self._pubs[self._full[ns]]["obs"].publish(codecs.encode_observation(obs, self.cfg.stream))

    def reward(self, ns: str, rew: Reward) -> None:
        """Publish entity ``ns``'s reward of a step (the clock once the last entity's is out)."""
        full = self._full[ns]
        self._rew_msg[full] = codecs.encode_reward(rew, self.specs[full])
        self._pubs[full]["rew"].publish(self._rew_msg[full])
        if ns == self.stepper.namespaces[-1]:
            self._publish_clock()

    def resend(self, ns: str) -> None:
        """Publish entity ``ns``'s last reward and asked observation again."""
        full = self._full[ns]
        if full in self._rew_msg:
            self._pubs[full]["rew"].publish(self._rew_msg[full])
        if full in self._obs_msg:
            self._pubs[full]["obs"].publish(self._obs_msg[full])

    # ------------------------------------------------------------ callbacks

    def _on_action(self, ns: str, msg: Float64MultiArray) -> None:
        s = self.stepper
        if not self.active:
            s.drop(ns, "ahead", "the bridge is not active (lifecycle): no action is awaited")
            return
        if s.halted:
            return
        if s.expected is None:
            s.drop(ns, "stale" if s.previous is not None else "ahead", "no action is awaited now")
            return
        try:
            codecs.check_stream_tag(msg, self.cfg.stream, "action")
            act = codecs.decode_action(
                msg, self.specs[self._full[ns]], s.expected, s.previous, clip=self.cfg.clip_actions
            )
        except ContractError as exc:
            s.drop(ns, exc.kind, exc.reason)
            s.tick_if_late()
            return
        s.on_action(ns, act)

    def _on_reset(self, ns: str, msg: Float64MultiArray) -> None:
        s = self.stepper
        if not self.active:
            s.drop_reset(ns, "ahead", "the bridge is not active (lifecycle)")
            return
        try:
            codecs.check_stream_tag(msg, self.cfg.stream, "reset")
            req = codecs.decode_reset(msg)
        except ContractError as exc:
            s.drop_reset(ns, exc.kind, exc.reason)
            return
        s.on_reset(ns, req)

    def stats(self) -> dict[str, float | int | str]:
        """The network's counters, and the fallbacks per entity (the summary's view)."""
        first = self.stepper.namespaces[0]
        out: dict[str, float | int | str] = {
            k: v for k, v in self.stepper.stats(first).items() if not k.startswith(("dropped", "safety"))
        }
        for name in self.stepper.namespaces:
            c = self.stepper.counts[name]
            out[f"fallbacks:{self._full[name]}"] = c.fallbacks
            out[f"dropped:{self._full[name]}"] = sum(c.drops.values())
        out.update(self.roles.stats())
        out["stream"] = self.cfg.stream
        if not self.active and not self.stepper.finished:
            out["state"] = "inactive (lifecycle: activate to step)"
        return out

    def publish_stats(self) -> None:
        """Publish every entity's stats topic now."""
        if self.roles.check() and self.roles.fatal and not self.stepper.halted:
            self.stepper.halt()
            self.stepper.stopped = True
        stamp = self.get_clock().now().to_msg()
        role = self.roles.stats()
        for name in self.stepper.namespaces:
            full = self._full[name]
            values = {**self.stepper.stats(name), **role, "stream": self.cfg.stream}
            if not self.active and not self.stepper.finished:
                values["state"] = "inactive (lifecycle: activate to step)"
            self._pubs[full]["stats"].publish(codecs.encode_stats("bridge", values, stamp))

    def finish_pending(self) -> None:
        """Nothing is pending: a network step publishes its rewards at once."""


def wants_network(**node_kwargs: Any) -> bool:
    """Whether this process's parameters for the bridge (``--ros-args -p``, a parameters file) ask
    for a network (``signals:=all``): read by a throw-away node of the bridge's name."""
    from rclpy.node import Node

    probe = Node(
        "bridge",
        allow_undeclared_parameters=True,
        automatically_declare_parameters_from_overrides=True,
        **node_kwargs,
    )
    try:
        return bool(probe.has_parameter("signals") and probe.get_parameter("signals").value == "all")
    finally:
        probe.destroy_node()
