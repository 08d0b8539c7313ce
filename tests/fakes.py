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


class FakeNetworkBackend:
    """Test stand-in: a network of fake entities stepped together (``NetworkBackend``), each a
    :class:`FakeBackend` of its own episode length limit; entity ``k``'s fallback is action 0
    and it is seeded ``seed + k``. Records every step's actions; can fail once at a step."""

    def __init__(self, names: tuple[str, ...] = ("a", "b", "c"), episode_steps: int = 5, fail_at_step: int = 0) -> None:
        self._entities = {ns: FakeBackend(episode_steps=episode_steps) for ns in names}
        self.fail_at_step = fail_at_step
        self.steps: list[dict[str, int]] = []
        self._t = 0

    @property
    def specs(self) -> dict[str, object]:
        return {ns: e.spec for ns, e in self._entities.items()}

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        self._t = 0
        return {ns: e.reset(seed + k) for k, (ns, e) in enumerate(self._entities.items())}

    def step(self, actions: dict[str, np.ndarray]) -> dict[str, StepResult]:
        if set(actions) != set(self._entities):
            raise ValueError(f"one action per entity: {sorted(self._entities)}")
        self._t += 1
        self.steps.append({ns: int(a[0]) for ns, a in actions.items()})
        if self._t == self.fail_at_step:
            self.fail_at_step = 0
            raise BackendError(f"fake network fault injected at step {self._t}")
        return {ns: self._entities[ns].step(a) for ns, a in actions.items()}

    def fallback_action(self, ns: str) -> np.ndarray:
        return self._entities[ns].fallback_action()

    def sim_time(self) -> float:
        return float(self._t)

    def close(self) -> None:
        pass
