"""The agent node: decode -> :class:`~cea_ros.agent_session.AgentSession` -> encode -> publish.

It builds its agent from the bridge's latched spec (no hard-coded sizes), answers each
observation with an action for the same (episode, step) and reports stats; the pairing, learning
and checkpoint logic is the session's. No filesystem access.
"""

from __future__ import annotations

import array
import sys
import threading
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.publisher import Publisher
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
from std_srvs.srv import Trigger

from cea_ros.agent_session import AgentSession
from cea_ros.nodes.agent_config import (
    AgentFactory,
    AgentNodeConfig,
    check_algo,
    default_agent_factory,
    imports_torch_ahead,
)
from msgs_py import codecs
from msgs_py.codecs import Action
from msgs_py.errors import ContractError
from msgs_py.seal import RunSeal
from msgs_py.topics import HOT_QOS, REWARD_QOS, SPEC_READER_QOS, STATE_QOS, STATS_QOS, Topics
from node_common.logs import KeyedLog
from node_common.params import declare_config
from node_common.roles import RoleWatch
from node_common.runtime import run_node_main

__all__ = ["AgentFactory", "AgentNode", "AgentNodeConfig", "check_algo", "default_agent_factory", "main"]


def _prewarm_torch_optim() -> None:
    """Import what torch's optimisers import on their first use (``torch._dynamo``)."""
    import torch._dynamo  # noqa: F401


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
        if self.cfg.torch_threads:
            import torch

            torch.set_num_threads(self.cfg.torch_threads)  # process-wide: this is the process's edge
        self._prewarm: threading.Thread | None = None
        if imports_torch_ahead(self.cfg.algo) and "torch._dynamo" not in sys.modules:
            # torch's first optimiser imports torch._dynamo (1-2 s): do it now, while the bridge
            # starts its simulator, rather than once the spec has come
            self._prewarm = threading.Thread(target=_prewarm_torch_optim, name="torch-prewarm")
            self._prewarm.start()
        self.topics = Topics.of(self.cfg.ns)
        log = self.get_logger()
        # Throttled here, before rclpy's logger: its own throttle finds the caller's source line
        # first (~1 ms a call), which under a flood of bad messages is most of the node's time.
        keyed = KeyedLog(log)
        self.session = AgentSession(
            self.cfg,
            send=self._send,
            warn=lambda m: keyed("warning", m, throttle="warning"),
            error=lambda m: keyed("error", m, throttle="error"),
            info=log.info,
            factory=agent_factory,
            spec_topic=self.topics.spec,
            restore_topic=self.topics.agent_restore,
            seal=RunSeal.from_file(self.cfg.run_token_file, self.topics.ns, self.cfg.stream),
        )
        self.create_subscription(String, self.topics.spec, self._on_spec, SPEC_READER_QOS)
        self.create_subscription(Float64MultiArray, self.topics.observation, self._on_observation, HOT_QOS)
        self.create_subscription(Float64MultiArray, self.topics.reward, self._on_reward, REWARD_QOS)
        self._act_pub: Publisher | None = None  # created once the agent is built: a lockstep bridge
        # starts when it sees an action publisher, so it never waits on an agent still building
        self._stats_pub = self.create_publisher(DiagnosticArray, self.topics.stats, STATS_QOS)
        self.roles = RoleWatch(
            self, [self.topics.spec, self.topics.observation, self.topics.reward], fatal=self.cfg.exclusive_roles
        )
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(self.cfg.stats_period_s, self.publish_stats, clock=steady)
        self._state_pub = self.create_publisher(UInt8MultiArray, self.topics.agent_state, STATE_QOS)
        self.create_service(Trigger, self.topics.agent_save, self._on_save)
        self.create_subscription(UInt8MultiArray, self.topics.agent_restore, self._on_restore, STATE_QOS)
        log.info(f"agent ({self.cfg.algo}) waiting for {self.topics.spec}")

    def _send(self, action: Action) -> None:
        assert self._act_pub is not None and self.session.spec is not None  # made with the agent
        self._act_pub.publish(codecs.encode_action(action, self.session.spec.stream))

    def _on_spec(self, msg: String) -> None:
        try:
            spec = codecs.decode_spec(msg)
        except ContractError as exc:
            self.session.drop(exc.kind, f"spec: {exc.reason}")
            return
        if self.session.on_spec(spec):
            self._act_pub = self.create_publisher(Float64MultiArray, self.topics.action, HOT_QOS)

    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.session.agent is None:
            response.success, response.message = False, f"no agent yet: waiting for {self.topics.spec}"
            return response
        data = self.session.pack()
        msg = UInt8MultiArray()
        msg.data = array.array("B", data)  # bulk copy
        self._state_pub.publish(msg)
        response.success, response.message = True, f"{len(data)} bytes on {self.topics.agent_state}"
        return response

    def _on_restore(self, msg: UInt8MultiArray) -> None:
        self.session.restore(bytes(msg.data))

    def _on_observation(self, msg: Float64MultiArray) -> None:
        if self.role_failure:
            return  # exclusive_roles: another publisher is on a topic the agent reads; it stopped
        if not self.session.ready():
            return
        assert self.session.spec is not None
        try:
            codecs.check_stream_tag(msg, self.session.spec.stream, "observation")
            obs = codecs.decode_observation(msg, self.session.spec)
        except ContractError as exc:
            self.session.drop(exc.kind, f"observation: {exc.reason}")
            return
        self.session.on_observation(obs)

    def _on_reward(self, msg: Float64MultiArray) -> None:
        if self.session.spec is None:
            self.session.drops_no_spec += 1
            return
        try:
            codecs.check_stream_tag(msg, self.session.spec.stream, "reward")
            rew = codecs.decode_reward(msg, self.session.spec)
        except ContractError as exc:
            self.session.drop(exc.kind, f"reward: {exc.reason}")
            return
        self.session.on_reward(rew)

    def destroy_node(self) -> None:
        """Finish the learning in flight and stop the learner thread, then the node."""
        self.session.close()
        if self._prewarm is not None:
            self._prewarm.join()
        super().destroy_node()

    def stats(self) -> dict[str, float | int | str]:
        """Current counters (the content of the stats topic)."""
        return {**self.session.stats(), **self.roles.stats()}

    @property
    def role_failure(self) -> str:
        """With ``exclusive_roles``: the second publisher that stopped the agent ("" if none)."""
        return self.roles.conflict if self.roles.fatal else ""

    def publish_stats(self) -> None:
        """Publish the stats topic now (after a look at who else publishes what the agent reads)."""
        self.roles.check()
        level = 0 if self.session.spec is not None else 1
        now = self.get_clock().now().to_msg()
        self._stats_pub.publish(codecs.encode_stats("agent", self.stats(), now, level=level))


def main(args: list[str] | None = None) -> int:
    """Run an agent node alone: ``cea-agent --ros-args -p ns:=fake``."""
    return run_node_main("cea-agent", AgentNode, args, failure=lambda n: n.role_failure)


if __name__ == "__main__":
    raise SystemExit(main())
