"""A deterministic fake simulator for tests and for the foundation stack. Never the product.

Dynamics: ``s' = 0.5 s + e_a`` (the chosen action's unit vector in the first ``n`` components)
plus a deterministic, seed-dependent drift in the last component. Reward ``-|s'|_1 + 1``; each
episode is truncated after ``episode_steps`` decisions.
"""

from __future__ import annotations

import numpy as np

from msgs_py.spec import EnvSpec
from sim_bridge.backends.base import BackendError, StepResult

FAKE_OBS_SIZE = 4
FAKE_ACTIONS = 3


class FakeBackend:
    """Deterministic toy env: obs size 4, Discrete(3), fixed-length episodes."""

    def __init__(
        self, episode_steps: int = 20, decision_period_s: float = 1.0, fail_at_step: int | None = None
    ) -> None:
        if episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {episode_steps}")
        self.episode_steps = episode_steps
        self.fail_at_step = fail_at_step
        """When > 0, :meth:`step` raises :class:`BackendError` once at this step (fault tests)."""
        self._spec = EnvSpec(
            env="fake",
            obs_labels=tuple(f"x{i}" for i in range(FAKE_OBS_SIZE)),
            action_kind="discrete",
            action_n=FAKE_ACTIONS,
            reward_name="neg-l1",
            metric_names=("l1",),
            decision_period_s=decision_period_s,
        )
        self._state = np.zeros(FAKE_OBS_SIZE)
        self._t = 0
        self._drift = 0.0
        self._failed = False

    @property
    def spec(self) -> EnvSpec:
        """Spec of the fake entity."""
        return self._spec

    def reset(self, seed: int) -> np.ndarray:
        """Start an episode; the seed sets the initial state and the drift."""
        rng = np.random.default_rng(seed)
        self._state = rng.uniform(-1.0, 1.0, FAKE_OBS_SIZE)
        self._drift = float(rng.uniform(-0.1, 0.1))
        self._t = 0
        return self._state.copy()

    def step(self, action: np.ndarray) -> StepResult:
        """Advance one decision."""
        a = int(action[0])
        self._t += 1
        if self.fail_at_step is not None and self._t == self.fail_at_step and not self._failed:
            self._failed = True
            raise BackendError(f"fake simulator fault injected at step {self._t}")
        s = 0.5 * self._state
        s[a] += 1.0
        s[-1] += self._drift
        self._state = s
        l1 = float(np.abs(s).sum())
        return StepResult(
            observation=s.copy(),
            reward=1.0 - l1,
            terminated=False,
            truncated=self._t >= self.episode_steps,
            metrics={"l1": l1},
        )

    def fallback_action(self) -> np.ndarray:
        """Action 0."""
        return np.array([0.0])

    def sim_time(self) -> float:
        """Decisions so far times the decision period."""
        return self._t * self._spec.decision_period_s

    def close(self) -> None:
        """Nothing to free."""
