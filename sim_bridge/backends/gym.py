"""gymnasium control tasks (CartPole-v1, Pendulum-v1, LunarLander-v3 continuous) as backends."""

from __future__ import annotations

from typing import Any

import numpy as np

from msgs_py.spec import EnvSpec
from sim_bridge.backends.base import BackendError, StepResult

GYM_TASKS: dict[str, tuple[str, dict[str, Any], tuple[str, ...]]] = {
    "cartpole": ("CartPole-v1", {}, ("x", "x_dot", "theta", "theta_dot")),
    "pendulum": ("Pendulum-v1", {}, ("cos_theta", "sin_theta", "theta_dot")),
    "lunar": (
        "LunarLander-v3",
        {"continuous": True},
        ("x", "y", "vx", "vy", "angle", "angular_velocity", "left_leg", "right_leg"),
    ),
}
"""Our env name -> (gymnasium id, make kwargs, observation labels)."""


class GymBackend:
    """A gymnasium env behind the SimBackend protocol; Discrete or Box actions."""

    def __init__(self, name: str, max_episode_steps: int | None = None) -> None:
        import gymnasium as gym  # heavy; imported when the backend is created

        if name not in GYM_TASKS:
            raise ValueError(f"unknown gym task {name!r}; valid: {sorted(GYM_TASKS)}")
        env_id, kwargs, labels = GYM_TASKS[name]
        if max_episode_steps is not None:
            kwargs = {**kwargs, "max_episode_steps": max_episode_steps}
        self._env = gym.make(env_id, **kwargs)
        space = self._env.action_space
        unwrapped = self._env.unwrapped
        period = float(getattr(unwrapped, "tau", getattr(unwrapped, "dt", 1.0 / 50)))
        if not isinstance(space, gym.spaces.Discrete | gym.spaces.Box):
            raise ValueError(f"gym task {name!r} has a {type(space).__name__} action space; Discrete or Box only")
        if isinstance(space, gym.spaces.Discrete):
            self._spec = EnvSpec(
                env=name,
                obs_labels=labels,
                action_kind="discrete",
                action_n=int(space.n),
                reward_name="env",
                decision_period_s=period,
            )
        else:
            self._spec = EnvSpec(
                env=name,
                obs_labels=labels,
                action_kind="box",
                action_low=tuple(float(x) for x in space.low),
                action_high=tuple(float(x) for x in space.high),
                reward_name="env",
                decision_period_s=period,
            )
        self._t = 0

    @property
    def spec(self) -> EnvSpec:
        """Spec derived from the gymnasium spaces."""
        return self._spec

    def reset(self, seed: int) -> np.ndarray:
        """gymnasium reset with this seed."""
        obs, _ = self._env.reset(seed=int(seed))
        self._t = 0
        return np.asarray(obs, dtype=np.float64)

    def step(self, action: np.ndarray) -> StepResult:
        """One gymnasium step."""
        a: Any = int(action[0]) if self._spec.action_kind == "discrete" else np.asarray(action, dtype=np.float32)
        try:
            obs, reward, terminated, truncated, _ = self._env.step(a)
        except Exception as exc:  # the simulator's own failure, reported to the bridge
            raise BackendError(f"{self._spec.env} step failed: {exc!r}") from exc
        self._t += 1
        return StepResult(np.asarray(obs, dtype=np.float64), float(reward), bool(terminated), bool(truncated))

    def fallback_action(self) -> np.ndarray:
        """Discrete: action 0; Box: the middle of the box (zero torque / engines off)."""
        if self._spec.action_kind == "discrete":
            return np.array([0.0])
        low, high = np.array(self._spec.action_low), np.array(self._spec.action_high)
        return (low + high) / 2.0

    def sim_time(self) -> float:
        """Steps times the env's time step."""
        return self._t * self._spec.decision_period_s

    def close(self) -> None:
        """Close the gymnasium env."""
        self._env.close()
