"""highway-env ``highway-fast-v0`` with the paper's configuration, behind the SimBackend protocol.

Configuration: 4 lanes, vehicles_density 2, duration 100 decisions (policy frequency 1 Hz, so
the decision period is 1 s); ``episode_steps`` replaces the duration. Observation:
Kinematics, 5 vehicles (the ego first) x 5 features (presence, x, y, vx, vy; highway-env's
normalised, ego-relative values) flattened row by row to 25 components labelled
``v<i>:<feature>``. Actions: Discrete(5), highway-env's meta-actions LANE_LEFT, IDLE,
LANE_RIGHT, FASTER, SLOWER; the fallback is IDLE (keep lane and speed).

Metrics: ``speed`` (the ego's speed after the step, m/s), ``mean_speed`` (its running mean over
the episode), ``collision`` (1 once the ego has crashed) and ``episode_length`` (decisions so
far; not ``length``, a column the trainer already writes); the last three are episode metrics
(the episode value is the last step's). Episodes are repeatable: highway-env draws all its
randomness from the generator seeded by ``reset(seed)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from msgs_py.spec import EnvSpec
from sim_bridge.backends.base import BackendError, StepResult
from sim_bridge.backends.options import HIGHWAY_DURATION

HIGHWAY_ID = "highway-fast-v0"
"""The gymnasium id."""

HIGHWAY_CONFIG: dict[str, Any] = {"lanes_count": 4, "vehicles_density": 2, "duration": HIGHWAY_DURATION}
"""The paper's configuration (other keys keep highway-fast-v0's defaults)."""

ACTION_NAMES = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
"""Meaning of each discrete action."""

IDLE = 1
"""Index of the IDLE meta-action (the fallback)."""

METRIC_NAMES = ("speed", "mean_speed", "collision", "episode_length")
"""Per-step metrics, in message order."""

EPISODE_METRICS = ("mean_speed", "collision", "episode_length")
"""Metrics whose episode value is the last step's."""


class HighwayBackend:
    """highway-fast-v0 (paper configuration); the controlled entity is the ego vehicle."""

    def __init__(self, episode_steps: int = HIGHWAY_DURATION) -> None:
        if episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1 (the paper's: {HIGHWAY_DURATION}), got {episode_steps}")
        import gymnasium as gym  # heavy; imported when the backend is created
        import highway_env  # noqa: F401  (registers the highway-* ids)

        config = {**HIGHWAY_CONFIG, "duration": episode_steps}
        self._env = gym.make(HIGHWAY_ID, config=config)
        unwrapped: Any = self._env.unwrapped
        obs_type = unwrapped.observation_type
        features = list(obs_type.features)
        labels = tuple(f"v{i}:{f}" for i in range(int(obs_type.vehicles_count)) for f in features)
        actions = unwrapped.action_type.actions_indexes
        if tuple(sorted(actions, key=actions.get)) != ACTION_NAMES:
            raise RuntimeError(f"unexpected highway-env meta-actions {actions}; expected {ACTION_NAMES}")
        self._frequency = float(unwrapped.config["policy_frequency"])
        self._spec = EnvSpec(
            env="highway",
            obs_labels=labels,
            action_kind="discrete",
            action_n=len(ACTION_NAMES),
            reward_name="highway-env",
            metric_names=METRIC_NAMES,
            episode_metrics=EPISODE_METRICS,
            decision_period_s=1.0 / self._frequency,
            extra={
                "namespace": "ego",
                "gym_id": HIGHWAY_ID,
                "config": {**HIGHWAY_CONFIG, **config},
                "actions": list(ACTION_NAMES),
                "fallback": "IDLE",
            },
        )
        self._t = 0
        self._speed_sum = 0.0
        self._crashed = False

    @property
    def spec(self) -> EnvSpec:
        """Spec of the ego vehicle."""
        return self._spec

    def reset(self, seed: int) -> np.ndarray:
        """A new episode; traffic and the ego's start follow from ``seed``."""
        obs, _ = self._env.reset(seed=int(seed))
        self._t = 0
        self._speed_sum = 0.0
        self._crashed = False
        return np.asarray(obs, dtype=np.float64).reshape(-1)

    def step(self, action: np.ndarray) -> StepResult:
        """One meta-action (1 s)."""
        a = int(np.asarray(action).reshape(-1)[0])
        if not 0 <= a < len(ACTION_NAMES):
            raise ValueError(f"action {a} is outside [0, {len(ACTION_NAMES)})")
        try:
            obs, reward, terminated, truncated, info = self._env.step(a)
        except Exception as exc:  # the simulator's own failure, reported to the bridge
            raise BackendError(f"highway step failed: {exc!r}") from exc
        self._t += 1
        speed = float(info.get("speed", 0.0))
        self._speed_sum += speed
        self._crashed = self._crashed or bool(info.get("crashed", False))
        return StepResult(
            observation=np.asarray(obs, dtype=np.float64).reshape(-1),
            reward=float(reward),
            terminated=bool(terminated),
            truncated=bool(truncated) and not bool(terminated),
            metrics={
                "speed": speed,
                "mean_speed": self._speed_sum / self._t,
                "collision": float(self._crashed),
                "episode_length": float(self._t),
            },
        )

    def fallback_action(self) -> np.ndarray:
        """IDLE: keep the lane and the speed."""
        return np.array([float(IDLE)])

    def sim_time(self) -> float:
        """Decisions so far times the decision period."""
        return self._t / self._frequency

    def close(self) -> None:
        """Close the env."""
        self._env.close()
