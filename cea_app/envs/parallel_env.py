"""A PettingZoo ParallelEnv over the topic contract: one agent per namespace, each its own bridge.

    env = ContractParallelEnv.with_bridges("sumo", ["tl_a", "tl_b"], backend_options={...})
    env = ContractParallelEnv(["/tl_a", "/tl_b"])      # bridges already running (episode_start request)
    obs, infos = env.reset(seed=0)
    obs, rewards, terminations, truncations, infos = env.step({a: env.action_space(a).sample() for a in env.agents})

Each agent is a :class:`~cea_app.envs.gym_env.ContractEnv`; a step sends every agent's action
first and then waits for every reply, so bridges in other processes step at the same time. An
agent whose episode ended leaves ``agents`` until the next ``reset``; ``reset(seed=s)`` resets
agent i with ``s + i``. Agents' spaces may differ (their own specs).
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

    def __init__(self, namespaces: list[str] | None = None, timeout_s: float = 30.0, _envs: list | None = None) -> None:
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

    def observation_space(self, agent: str) -> Any:
        """The agent's observation space (its spec's)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> Any:
        """The agent's action space (its spec's)."""
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Reset every agent's bridge (agent i with ``seed + i``); the first observations and infos."""
        for i, env in enumerate(self._envs.values()):
            env._send_reset(None if seed is None else seed + i)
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

    def _wait(self, replies: dict[str, Any], what: str) -> None:
        deadline = time.monotonic() + self.timeout_s
        waiting = dict(replies)
        while waiting:
            for a in list(waiting):
                if waiting[a]() is not None:
                    del waiting[a]
                else:
                    self._envs[a]._executor.spin_once(timeout_sec=0.0 if len(waiting) > 1 else 0.05)
            if waiting and time.monotonic() > deadline:
                raise TimeoutError(f"no {what} from {sorted(waiting)} within {self.timeout_s:g} s")
