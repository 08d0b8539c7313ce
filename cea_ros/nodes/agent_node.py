"""The agent node: decode -> core -> encode -> publish.

It builds its agent from the bridge's latched spec (no hard-coded sizes), answers each
observation with an action for the same (episode, step), pairs observation, reward and next
observation by id into transitions for the core, and reports stats. No filesystem access.
"""

from __future__ import annotations

import array
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.publisher import Publisher
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
from std_srvs.srv import Trigger

from cea_ros.core.agent import Agent, Transition
from cea_ros.core.checkpoint import CheckpointError, Envelope
from cea_ros.nodes.agent_config import (
    AgentFactory,
    AgentNodeConfig,
    check_algo,
    check_restorable,
    default_agent_factory,
)
from cea_ros.nodes.convert import resolve_algo, space_from_spec
from cea_ros.pairing import ObservationGate, TransitionAssembler
from msgs_py import codecs
from msgs_py.codecs import Action
from msgs_py.errors import REJECT_KINDS, ContractError
from msgs_py.spec import EnvSpec
from msgs_py.topics import HOT_QOS, REWARD_QOS, SPEC_QOS, STATE_QOS, STATS_QOS, Topics
from node_common.params import declare_config
from node_common.roles import RoleWatch
from node_common.runtime import run_node_main

__all__ = ["AgentFactory", "AgentNode", "AgentNodeConfig", "check_algo", "default_agent_factory", "main"]


class AgentNode(Node):
    """Holds the policy; subscribes to spec, observation and reward; publishes actions."""

    def __init__(
        self,
        agent_factory: AgentFactory | None = None,
        config: dict[str, Any] | None = None,
        **node_kwargs: Any,
    ) -> None:
        super().__init__("agent", **node_kwargs)
        self.cfg = declare_config(self, AgentNodeConfig, config)
        self._factory = agent_factory
        if self.cfg.torch_threads:
            import torch

            torch.set_num_threads(self.cfg.torch_threads)  # process-wide: this is the process's edge
        self.topics = Topics.of(self.cfg.ns)
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.spec: EnvSpec | None = None
        self.agent: Agent | None = None
        self.algo_name = self.cfg.algo  # resolved ("auto" -> the CEA algo) when the spec arrives

        self.create_subscription(String, self.topics.spec, self._on_spec, SPEC_QOS)
        self.create_subscription(Float64MultiArray, self.topics.observation, self._on_observation, HOT_QOS)
        self.create_subscription(Float64MultiArray, self.topics.reward, self._on_reward, REWARD_QOS)
        self._act_pub: Publisher | None = None  # created once the agent is built: a lockstep bridge
        # starts when it sees an action publisher, so it never waits on an agent still building
        self._stats_pub = self.create_publisher(DiagnosticArray, self.topics.stats, STATS_QOS)
        self.roles = RoleWatch(
            self, [self.topics.spec, self.topics.observation, self.topics.reward], fatal=self.cfg.exclusive_roles
        )
        self.create_timer(self.cfg.stats_period_s, self.publish_stats, clock=self._steady)
        self._state_pub = self.create_publisher(UInt8MultiArray, self.topics.agent_state, STATE_QOS)
        self.create_service(Trigger, self.topics.agent_save, self._on_save)
        self.create_subscription(UInt8MultiArray, self.topics.agent_restore, self._on_restore, STATE_QOS)
        self._restore_bytes: bytes | None = None  # a checkpoint that came before the spec
        self.restored = False
        self.restore_error = ""

        self.actions_sent = 0
        self.answers_resent = 0
        self.transitions = 0
        self.drops: dict[str, int] = {k: 0 for k in REJECT_KINDS}
        self.drops_no_spec = 0
        self.drops_waiting_restore = 0
        self.spec_mismatch = 0
        self.last_losses: dict[str, float] = {}
        self.gate = ObservationGate(self.cfg.eval_every)
        self._answer: Float64MultiArray | None = None  # the last action sent (for a re-sent observation)
        self.pairing = TransitionAssembler(self.cfg.learn_from_fallback)
        self._latency_ms: deque[float] = deque(maxlen=1000)
        self._created_at = time.monotonic()
        self.eval_actions = 0
        self._learner = ThreadPoolExecutor(1, thread_name_prefix="learner") if self.cfg.learn_in_background else None
        self._learning: Future[None] | None = None
        self.learn_errors = 0
        self.get_logger().info(f"agent ({self.cfg.algo}) waiting for {self.topics.spec}")

    # ------------------------------------------------------------ callbacks

    def _on_spec(self, msg: String) -> None:
        try:
            spec = codecs.decode_spec(msg)
        except ContractError as exc:
            self._drop(exc.kind, f"spec: {exc.reason}")
            return
        if self.spec is not None:
            if spec != self.spec:
                self.spec_mismatch += 1
                self.get_logger().error(
                    f"a different spec arrived on {self.topics.spec} ({spec.env}, obs {spec.obs_size}) "
                    f"while the agent is built for ({self.spec.env}, obs {self.spec.obs_size}); ignored"
                )
            return
        factory = self._factory or default_agent_factory(self.cfg.algo, spec, self.cfg.override_dict())
        try:
            agent = factory(space_from_spec(spec), self.cfg.seed)
        except (ValueError, NotImplementedError) as exc:
            self.spec_mismatch += 1
            self.get_logger().error(f"cannot build {self.cfg.algo!r} for {spec.env}: {exc}")
            return
        self.spec = spec
        self.agent = agent
        self._act_pub = self.create_publisher(Float64MultiArray, self.topics.action, HOT_QOS)
        self.algo_name = resolve_algo(self.cfg.algo, spec) if self._factory is None else self.cfg.algo
        backend = getattr(getattr(agent, "augmenter", None), "nn_backend", None)
        search = f"; CEA nearest-neighbour search: {backend}" if backend else ""
        self.get_logger().info(
            f"spec received: env {spec.env}, obs {spec.obs_size}, action {spec.action_kind}; agent ready{search}"
        )
        if self._restore_bytes is not None:
            self._restore(self._restore_bytes)

    # ------------------------------------------------------------ checkpoints

    def pack(self) -> bytes:
        """The agent's whole state, serialised (the learning in flight is finished first)."""
        assert self.agent is not None and self.spec is not None
        self.wait_for_learning()
        node = {"actions": self.actions_sent, "transitions": self.transitions}
        return Envelope(self.algo_name, self.spec.to_json(), self.agent.state_dict(), node).pack()

    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.agent is None or self.spec is None:
            response.success, response.message = False, f"no agent yet: waiting for {self.topics.spec}"
            return response
        data = self.pack()
        msg = UInt8MultiArray()
        msg.data = array.array("B", data)  # bulk copy
        self._state_pub.publish(msg)
        response.success, response.message = True, f"{len(data)} bytes on {self.topics.agent_state}"
        return response

    def _on_restore(self, msg: UInt8MultiArray) -> None:
        data = bytes(msg.data)
        if self.agent is None:
            self._restore_bytes = data  # applied when the spec arrives
            return
        self._restore(data)

    def _restore(self, data: bytes) -> None:
        self._restore_bytes = None
        assert self.agent is not None and self.spec is not None
        try:
            env = Envelope.unpack(data)
            check_restorable(env, self.spec, self.algo_name)
            self.wait_for_learning()
            self.agent.load_state_dict(env.agent)
        except (CheckpointError, ContractError, KeyError, ValueError) as exc:
            self.restore_error = str(exc)
            self.get_logger().error(f"checkpoint refused: {exc}")
            return
        self.actions_sent = env.node.get("actions", 0)
        self.transitions = env.node.get("transitions", 0)
        self.restored, self.restore_error = True, ""
        self.get_logger().info(f"restored from a checkpoint ({len(data)} bytes, {self.transitions} transitions)")

    def _on_observation(self, msg: Float64MultiArray) -> None:
        t0 = time.perf_counter()
        if self.role_failure:
            return  # exclusive_roles: another publisher is on a topic the agent reads; it stopped
        if self.spec is None or self.agent is None:
            self.drops_no_spec += 1
            self.get_logger().warning(
                f"observation before the spec: waiting for {self.topics.spec}", throttle_duration_sec=2.0
            )
            return
        if self.cfg.wait_for_restore and not self.restored:
            self.drops_waiting_restore += 1
            self.get_logger().warning(
                f"not acting: waiting for a checkpoint on {self.topics.agent_restore}"
                + (f" (last one refused: {self.restore_error})" if self.restore_error else ""),
                throttle_duration_sec=2.0,
            )
            return
        try:
            obs = codecs.decode_observation(msg, self.spec)
        except ContractError as exc:
            self._drop(exc.kind, f"observation: {exc.reason}")
            return
        newest = self.gate.latest
        kind, evaluating = self.gate.classify(obs)
        if kind == "resend":
            self.answers_resent += 1  # the bridge re-sent: our action may have been lost
            assert self._act_pub is not None and self._answer is not None
            self._act_pub.publish(self._answer)
            return
        if kind != "act":
            self._drop(kind, f"observation {obs.id} is not newer than {newest}")
            return
        learn = self.cfg.learn and not evaluating
        if not obs.final:
            self.wait_for_learning()
            values = self.agent.act(obs.values, explore=self.cfg.explore and not evaluating)
            self.eval_actions += int(evaluating)
            out = codecs.encode_action(Action(obs.episode, obs.step, np.asarray(values, dtype=np.float64)))
            assert self._act_pub is not None  # made with the agent
            self._act_pub.publish(out)
            self._answer, self.gate.answered = out, obs.id
            self.actions_sent += 1
            self._latency_ms.append((time.perf_counter() - t0) * 1e3)
        if learn:
            for tr in self.pairing.observation(obs):
                self._learn_from(tr)

    def _on_reward(self, msg: Float64MultiArray) -> None:
        if self.spec is None:
            self.drops_no_spec += 1
            return
        try:
            rew = codecs.decode_reward(msg, self.spec)
        except ContractError as exc:
            self._drop(exc.kind, f"reward: {exc.reason}")
            return
        if not self.cfg.learn or self.gate.is_eval_episode(rew.episode):
            return
        dropped, tr = self.pairing.reward(rew, self.gate.latest)
        if dropped:
            self._drop(dropped, f"reward {rew.id} already handled")
            return
        self._learn_from(tr)

    # ------------------------------------------------------------ learning

    def _learn_from(self, tr: Transition | None) -> None:
        """Learn from a transition the pairing completed (on the learner thread if there is one)."""
        if tr is None:
            return
        self.transitions += 1
        if self._learner is None:
            self._learn(tr)
        else:
            self.wait_for_learning()
            self._learning = self._learner.submit(self._learn, tr)

    def _learn(self, tr: Transition) -> None:
        """observe + update: on the learner thread, or inline without one."""
        assert self.agent is not None
        self.agent.observe(tr)
        losses = self.agent.update()
        if losses:
            self.last_losses = losses

    def wait_for_learning(self) -> None:
        """Block until the learning submitted so far is done (errors are logged and counted)."""
        fut, self._learning = self._learning, None
        if fut is None:
            return
        try:
            fut.result()
        except Exception as exc:  # a learning failure must not take the acting path down
            self.learn_errors += 1
            self.get_logger().error(f"learning step failed: {exc!r}", throttle_duration_sec=5.0)

    def destroy_node(self) -> None:
        """Finish the learning in flight and stop the learner thread, then the node."""
        self.wait_for_learning()
        if self._learner is not None:
            self._learner.shutdown(wait=True)
        super().destroy_node()

    # ------------------------------------------------------------ stats

    def _drop(self, kind: str, reason: str) -> None:
        self.drops[kind] += 1
        self.get_logger().warning(f"dropped ({kind}): {reason}", throttle_duration_sec=1.0)

    def latency_ms(self, q: float) -> float:
        """Quantile ``q`` of the recent observation -> action latencies (ms); NaN if none."""
        return float(np.quantile(np.asarray(self._latency_ms), q)) if self._latency_ms else float("nan")

    def stats(self) -> dict[str, float | int | str]:
        """Current counters (the content of the stats topic)."""
        if self.spec is None:
            state = f"waiting for {self.topics.spec} ({time.monotonic() - self._created_at:.0f} s)"
        elif self.cfg.wait_for_restore and not self.restored:
            state = f"waiting for {self.topics.agent_restore}" + (
                f" (refused: {self.restore_error})" if self.restore_error else ""
            )
        else:
            state = "running"
        d: dict[str, float | int | str] = {
            "state": state,
            "algo": self.algo_name,
            "actions": self.actions_sent,
            "answers_resent": self.answers_resent,
            "transitions": self.transitions,
            "skipped_fallback": self.pairing.skipped_fallback,
            "learn_errors": self.learn_errors,
            "eval_actions": self.eval_actions,
            "dropped_no_spec": self.drops_no_spec,
            "dropped_waiting_restore": self.drops_waiting_restore,
            "restored": int(self.restored),
            **self.roles.stats(),
            "spec_mismatch": self.spec_mismatch,
            "act_latency_ms_p50": round(self.latency_ms(0.5), 4),
            "act_latency_ms_p99": round(self.latency_ms(0.99), 4),
        }
        d.update({f"dropped_{k}": v for k, v in self.drops.items()})
        d.update({f"loss_{k}": v for k, v in self.last_losses.items()})
        return d

    @property
    def role_failure(self) -> str:
        """With ``exclusive_roles``: the second publisher that stopped the agent ("" if none)."""
        return self.roles.conflict if self.roles.fatal else ""

    def publish_stats(self) -> None:
        """Publish the stats topic now (after a look at who else publishes what the agent reads)."""
        self.roles.check()
        msg = codecs.encode_stats(
            "agent", self.stats(), self.get_clock().now().to_msg(), level=0 if self.spec is not None else 1
        )
        self._stats_pub.publish(msg)


def main(args: list[str] | None = None) -> int:
    """Run an agent node alone: ``cea-agent --ros-args -p ns:=fake``."""
    return run_node_main("cea-agent", AgentNode, args, failure=lambda n: n.role_failure)


if __name__ == "__main__":
    raise SystemExit(main())
