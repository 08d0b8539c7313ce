"""Test stand-ins shared by the unit and node tests (never the product)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sim_bridge.backends.base import BackendError, StepResult
from sim_bridge.backends.fake import FakeBackend


class SplitFakeBackend(FakeBackend):
    """Test stand-in: the fake env stepping in parts like SUMO (metrics in ``finish_step``).

    Records, at every ``finish_step``, the step number and the step the bridge then waited for
    and whether the next action had already been handed over; can fail in ``finish_step`` once
    (``fail_finish_at_step``), like a SUMO worker dying after sending its observation.
    """

    def __init__(self, episode_steps: int, fail_finish_at_step: int = 0) -> None:
        super().__init__(episode_steps=episode_steps)
        self.fail_finish_at_step = fail_finish_at_step
        self.expected: Callable[[], object] = lambda: None  # the step the bridge awaits now
        self.finishes: list[tuple[int, object, bool]] = []
        self._action: np.ndarray | None = None
        self._metrics: dict[str, float] | None = None
        self._metrics_t = 0

    def reset(self, seed: int) -> np.ndarray:
        self._action = self._metrics = None  # a new episode forgets a step in flight (as SUMO's)
        return super().reset(seed)

    def start_step(self, action: np.ndarray) -> None:
        assert self._action is None, "start_step twice without step_result"
        self._action = action

    def step_result(self) -> StepResult:
        assert self._action is not None and self._metrics is None, "step_result out of order"
        res = super().step(self._action)
        self._action = None
        self._metrics, self._metrics_t = res.metrics, self._t
        return StepResult(res.observation, res.reward, res.terminated, res.truncated, {})

    def finish_step(self) -> dict[str, float]:
        assert self._metrics is not None, "finish_step without step_result"
        metrics, self._metrics = self._metrics, None
        self.finishes.append((self._metrics_t, self.expected(), self._action is not None))
        if self._metrics_t == self.fail_finish_at_step:
            self.fail_finish_at_step = 0
            raise BackendError(f"fake fault while computing the metrics of step {self._metrics_t}")
        return metrics
