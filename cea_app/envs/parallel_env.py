"""A PettingZoo ParallelEnv over the topic contract: one agent per namespace, each its own bridge.

    env = ContractParallelEnv.with_bridges("sumo", ["tl_a", "tl_b"], backend_options={...})
    env = ContractParallelEnv.with_network({"net": ..., "route": ..., "signals": "all"})  # every signal of a net
    env = ContractParallelEnv(["/tl_a", "/tl_b"])      # bridges already running (episode_start request)
    obs, infos = env.reset(seed=0)
    obs, rewards, terminations, truncations, infos = env.step({a: env.action_space(a).sample() for a in env.agents})

Each agent is a :class:`~cea_app.envs.gym_env.ContractEnv`; a step sends every agent's action
first and then waits for every reply, so bridges in other processes step at the same time. An
agent whose episode ended leaves ``agents`` until the next ``reset``; ``reset(seed=s)`` resets
agent i with ``s + i``. Agents' spaces may differ (their own specs). Over one network bridge
(``with_network``: every signal of a SUMO net, stepped together), ``reset(seed=s)`` resets the
whole net with ``s`` (one request, on the first agent's namespace).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from pettingzoo import ParallelEnv

from cea_app.envs.gym_env import ContractEnv


class ContractParallelEnv(ParallelEnv):
    """A ``pettingzoo.ParallelEnv`` with one agent per namespace (see the module's docstring).
    Agent names are the namespaces without their leading slash."""

    metadata: dict[str, Any] = {"render_modes": [], "name": "cea_ros_contract"}

    def __init__(
        self,
        namespaces: list[str] | None = None,
        timeout_s: float = 30.0,
        _envs: list | None = None,
        _hub: Any = None,
    ) -> None:
        self._hub = _hub  # a network bridge's (context, executor, node): one reset for every agent
        envs: list[ContractEnv] = list(_envs) if _envs is not None else []
        try:
            if _envs is None:
                if not namespaces:
                    raise ValueError("give at least one namespace (or use ContractParallelEnv.with_bridges)")
                for ns in namespaces:
                    envs.append(ContractEnv(ns, timeout_s=timeout_s))
        except BaseException:
            for e in envs:
                e.close()
            raise
        self.timeout_s = timeout_s
        self._envs = {e.topics.ns.lstrip("/"): e for e in envs}
        if len(self._envs) != len(envs):
            for e in envs:
                e.close()
            raise ValueError(f"namespaces must differ, got {[e.topics.ns for e in envs]}")
        self.possible_agents = list(self._envs)
        self.agents: list[str] = []
        self.observation_spaces = {a: e.observation_space for a, e in self._envs.items()}
        self.action_spaces = {a: e.action_space for a, e in self._envs.items()}

    @classmethod
    def with_bridges(
        cls,
        env: str,
        namespaces: list[str],
        backend_options: dict[str, Any] | None = None,
        timeout_s: float = 30.0,
        **bridge: Any,
    ) -> ContractParallelEnv:
        """One in-process bridge for ``env`` per namespace (each as ContractEnv.with_bridge makes it)."""
        envs: list[ContractEnv] = []
        try:
            for ns in namespaces:
                envs.append(ContractEnv.with_bridge(env, backend_options, timeout_s, ns=ns, **bridge))
        except BaseException:
            for e in envs:
                e.close()
            raise
        return cls(timeout_s=timeout_s, _envs=envs)

    @classmethod
    def with_network(
        cls, backend_options: dict[str, Any], timeout_s: float = 30.0, **bridge: Any
    ) -> ContractParallelEnv:
        """One in-process network bridge over every signal of a SUMO net (``backend_options``: the
        net, its route and the task, ``signals`` ``all``), an agent per signal. ``bridge``: more of
        the bridge's parameters (``ns``, ``episode_seeds``, ...); it never falls back or re-sends."""
        import uuid

        import rclpy

        from node_common.runtime import make_executor
        from sim_bridge.network_node import NetworkBridgeNode

        stream = f"gym-{uuid.uuid4().hex[:12]}"
        params = {**bridge, "env": "sumo", "episode_start": "request", "stream": stream, "wait_for_agent_s": 0.0,
                  "min_reward_readers": 0, "resend_after_s": 1e9, "fallback_after_s": 1e9}  # fmt: skip
        ctx = rclpy.Context()
        rclpy.init(context=ctx)
        node: Any = None
        envs: list[ContractEnv] = []
        try:
            node = NetworkBridgeNode(config=params, backend_options={**backend_options, "signals": "all"}, context=ctx)
            ex = make_executor("events", ctx)
            ex.add_node(node)
            for ns in node.specs:
                envs.append(ContractEnv(ns, stream=stream, timeout_s=timeout_s))
        except BaseException:
            for e in envs:
                e.close()
            if node is not None:
                node.destroy_node()
            rclpy.shutdown(context=ctx)
            raise
        return cls(timeout_s=timeout_s, _envs=envs, _hub=(ctx, ex, node))

    def observation_space(self, agent: str) -> Any:
        """The agent's observation space (its spec's)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> Any:
        """The agent's action space (its spec's)."""
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Reset every agent's bridge (agent i with ``seed + i``; a network: the net with ``seed``);
        the first observations and infos."""
        for i, env in enumerate(self._envs.values()):
            if self._hub is None:
                env._send_reset(None if seed is None else seed + i)
            elif i == 0:
                env._send_reset(seed)
            else:
                env._expect_reset()
        self._wait({a: e._reset_reply for a, e in self._envs.items()}, "a first observation")
        self.agents = list(self.possible_agents)
        return {a: e._first[0] for a, e in self._envs.items()}, {a: e._first[1] for a, e in self._envs.items()}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Every live agent's action out, then every reply in; agents whose episode ended leave."""
        missing = set(self.agents) - set(actions)
        if missing:
            raise ValueError(f"no action for agents {sorted(missing)}; every agent in env.agents needs one")
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ValueError(f"actions for agents not in play {sorted(unknown)}; in play: {self.agents}")
        for a in self.agents:
            self._envs[a]._send_action(actions[a])
        self._wait({a: self._envs[a]._step_reply for a in self.agents}, "a reward")
        obs, rew, term, trunc, info = {}, {}, {}, {}, {}
        for a in self.agents:
            reply = self._envs[a]._last_reply
            assert reply is not None
            obs[a], rew[a], term[a], trunc[a], info[a] = reply
        self.agents = [a for a in self.agents if not (term[a] or trunc[a])]
        return obs, rew, term, trunc, info

    def close(self) -> None:
        """Close every agent's env (and the bridges started here)."""
        for env in self._envs.values():
            env.close()
        if self._hub is not None:
            import rclpy

            ctx, ex, node = self._hub
            self._hub = None
            ex.shutdown(timeout_sec=1.0)
            node.destroy_node()
            if ctx.ok():
                rclpy.shutdown(context=ctx)

    def _wait(self, replies: dict[str, Any], what: str) -> None:
        deadline = time.monotonic() + self.timeout_s
        waiting = dict(replies)
        while waiting:
            for a in list(waiting):
                if waiting[a]() is not None:
                    del waiting[a]
                else:
                    alone = len(waiting) == 1 and self._hub is None
                    self._envs[a]._executor.spin_once(timeout_sec=0.05 if alone else 0.0)
            if self._hub is not None:  # the network bridge steps once every agent's action is in
                self._hub[1].spin_once(timeout_sec=0.0 if not waiting else 0.002)
            if waiting and time.monotonic() > deadline:
                raise TimeoutError(f"no {what} from {sorted(waiting)} within {self.timeout_s:g} s")
