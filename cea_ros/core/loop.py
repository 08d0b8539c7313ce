"""The direct training loop: an agent against an env, no ROS in between. Writes no files.

It is the yardstick for what the ROS stack costs: per env step the agent acts, then observes the
previous transition and runs :meth:`~cea_ros.core.agent.Agent.update` once — the order the agent
node follows in lockstep (it learns from t-1 while the bridge steps the simulator for t).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from cea_ros.core.agent import Agent, Transition


class StepLike(Protocol):
    """What one env step returns (``sim_bridge``'s ``StepResult`` fits)."""

    @property
    def observation(self) -> np.ndarray: ...
    @property
    def reward(self) -> float: ...
    @property
    def terminated(self) -> bool: ...
    @property
    def truncated(self) -> bool: ...
    @property
    def metrics(self) -> dict[str, float]: ...


class EnvLike(Protocol):
    """The env seam of the loop (any ``SimBackend`` fits)."""

    def reset(self, seed: int) -> np.ndarray:
        """Start an episode deterministically from ``seed``; return the first observation."""
        ...

    def step(self, action: np.ndarray) -> StepLike:
        """Apply ``action`` for one decision."""
        ...


def _learn(agent: Agent, tr: Transition) -> dict[str, float]:
    agent.observe(tr)
    return agent.update()


def train(
    agent: Agent,
    env: EnvLike,
    steps: int,
    seed: int,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    env_errors: tuple[type[BaseException], ...] = (),
    fixed_seed: bool = False,
    episode_metrics: tuple[str, ...] = (),
) -> dict[str, Any]:
    """Run ``steps`` env steps of learning; episode ``k`` (from 0) is reset with ``seed + k``
    (``fixed_seed``: every episode with ``seed``, one scenario replayed).

    ``on_episode`` receives one dict per finished episode: ``episode`` (index from 0), ``step``
    (env steps so far, this episode included), ``return``, ``length``, ``wall_s`` (seconds since
    the loop started), ``fallbacks`` (always 0: nothing times out here) and the per-step mean of
    every step metric under its own name, except ``episode_metrics`` (the spec's), which take
    their last step's value, as the trainer records them. An episode still running at the end is
    not reported.

    An exception of a type in ``env_errors`` raised by ``env.step`` (a simulator crash) ends the
    episode there, as the bridge does: the failed step counts as a truncated step with reward 0
    and the same observation, and the next episode begins.

    Order (the agent node's, so that a lockstep stack run gives the same returns): act on s_t,
    then learn from transition t-1, then step; an episode's last transition is learned before
    the next episode's first act.

    Returns a summary: ``steps``, ``episodes``, ``wall_s``, ``steps_per_s``, ``mean_return``,
    ``mean_return_last10``, ``best_return``, ``returns`` (all episode returns), ``unfinished_steps``,
    ``env_errors`` (episodes ended by one) and ``last_update`` (the last non-empty ``update()`` dict).
    """
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    t0 = time.perf_counter()
    episode = 0
    obs = np.asarray(env.reset(seed), dtype=np.float64)
    ep_return, ep_len = 0.0, 0
    metric_sums: dict[str, float] = {}
    last_metrics: dict[str, float] = {}
    returns: list[float] = []
    last_update: dict[str, float] = {}
    errors = 0
    pending: Transition | None = None  # learned from right after the next act (as the agent node)
    for step in range(1, steps + 1):
        action = agent.act(obs, explore=True)
        if pending is not None:
            last_update = _learn(agent, pending) or last_update
            pending = None
        try:
            res = env.step(action)
            next_obs = np.asarray(res.observation, dtype=np.float64)
            reward, terminated, truncated = float(res.reward), bool(res.terminated), bool(res.truncated)
            metrics = res.metrics or {}
            executed = getattr(res, "executed_action", None)  # what the simulator really applied
            if executed is not None:
                action = np.asarray(executed, dtype=np.float64)
        except env_errors:  # as the bridge does: the step ends the episode, truncated, reward 0
            errors += 1
            next_obs, reward, terminated, truncated, metrics = obs, 0.0, False, True, {}
        tr = Transition(obs, action, reward, next_obs, terminated, truncated)
        ep_return += reward
        ep_len += 1
        for k, v in metrics.items():
            metric_sums[k] = metric_sums.get(k, 0.0) + float(v)
        last_metrics = metrics
        if terminated or truncated:
            last_update = _learn(agent, tr) or last_update  # learned before the next episode's act
            row: dict[str, Any] = {
                "episode": episode,
                "step": step,
                "return": ep_return,
                "length": ep_len,
                "wall_s": time.perf_counter() - t0,
                "fallbacks": 0,
            }
            row.update({k: v / max(ep_len, 1) for k, v in metric_sums.items()})
            row.update({k: float(last_metrics.get(k, math.nan)) for k in episode_metrics if k in metric_sums})
            pool = getattr(agent, "buffer", None)  # the replay pool, real and counterfactual rows
            if pool is not None:
                row.update(pool_real=pool.n_real, pool_cf=pool.n_cf)
            returns.append(ep_return)
            if on_episode is not None:
                on_episode(row)
            episode += 1
            obs = np.asarray(env.reset(seed if fixed_seed else seed + episode), dtype=np.float64)
            ep_return, ep_len, metric_sums = 0.0, 0, {}
        else:
            pending = tr
            obs = next_obs
    wall = time.perf_counter() - t0
    return {
        "steps": steps,
        "episodes": episode,
        "wall_s": wall,
        "steps_per_s": steps / wall if wall > 0 else math.inf,
        "mean_return": float(np.mean(returns)) if returns else math.nan,
        "mean_return_last10": float(np.mean(returns[-10:])) if returns else math.nan,
        "best_return": float(np.max(returns)) if returns else math.nan,
        "returns": returns,
        "unfinished_steps": ep_len,
        "env_errors": errors,
        "last_update": last_update,
    }
