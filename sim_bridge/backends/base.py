"""The seam between the bridge node and a simulator."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from msgs_py.spec import EnvSpec


@dataclass(frozen=True)
class StepResult:
    """What one decision step of a simulator produced."""

    observation: np.ndarray
    """The next observation, float64, of the spec's observation size."""
    reward: float
    """Reward for the step just taken."""
    terminated: bool
    """The episode reached a terminal state (the MDP ended)."""
    truncated: bool
    """The episode was cut (time limit, simulator fault); the state is not terminal."""
    metrics: dict[str, float] = field(default_factory=dict)
    """Per-step metrics, keyed by the spec's ``metric_names`` (missing ones are sent as 0)."""
    info: str = ""
    """Why the episode was truncated, when it was for a reason other than the time limit."""
    executed_action: np.ndarray | None = None
    """The action the simulator actually applied, when it can differ from the one asked for (SUMO
    holds the phase when a change comes before min green); None = the action asked for."""


class BackendError(RuntimeError):
    """The simulator failed (crashed, refused a step). The bridge ends the episode as truncated."""


@runtime_checkable
class SimBackend(Protocol):
    """A simulator the bridge can own. Only the bridge calls these methods.

    Optional attribute ``steps_out_of_process = True``: the simulator computes in another process,
    so waiting for a step releases the GIL (``run_stack.py`` then spins the bridge on its own thread).
    """

    @property
    def spec(self) -> EnvSpec:
        """The entity's spec; constant for the backend's lifetime."""
        ...

    def reset(self, seed: int) -> np.ndarray:
        """Start a new episode, deterministically from ``seed``; return the first observation."""
        ...

    def step(self, action: np.ndarray) -> StepResult:
        """Apply ``action`` (validated against the spec) for one decision period.

        Raises :class:`BackendError` when the simulator fails.
        """
        ...

    def fallback_action(self) -> np.ndarray:
        """The action applied when the agent does not answer in time (hold / own program)."""
        ...

    def sim_time(self) -> float:
        """Simulated seconds since the start of the current episode's simulation."""
        ...

    def close(self) -> None:
        """Free the simulator. Safe to call twice."""
        ...


@runtime_checkable
class SplitStepBackend(SimBackend, Protocol):
    """A backend whose step comes in parts, so that the bridge can hand over the next action and
    publish an observation while the simulator still does its per-step bookkeeping (SUMO's
    traffic metrics, computed after the observation was sent).

    ``start_step(a); r = step_result(); m = finish_step()`` is ``step(a)`` with ``r.metrics = m``.
    The calls may interleave across steps: ``start_step(a2)`` may come before the ``finish_step()``
    of the step before it (that finish must then come before ``step_result()``).
    """

    def start_step(self, action: np.ndarray) -> None:
        """Hand ``action`` over; returns at once. Raises :class:`BackendError` when the simulator is gone."""
        ...

    def step_result(self) -> StepResult:
        """The observation, reward and flags of the step started last (its ``metrics`` are empty).

        Raises :class:`BackendError` when the simulator fails.
        """
        ...

    def finish_step(self) -> dict[str, float]:
        """The metrics of the step whose result came last. Raises :class:`BackendError` when the
        simulator failed meanwhile (the episode is then over)."""
        ...


@runtime_checkable
class NetworkBackend(Protocol):
    """A simulator of several entities stepped together (every signal of a SUMO net): each entity
    has its own namespace and spec; one step takes one action from each. Only the bridge calls these."""

    @property
    def specs(self) -> dict[str, EnvSpec]:
        """Each entity's spec by its namespace (relative; the bridge puts its own before it)."""
        ...

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        """Start a new episode from ``seed``; each entity's first observation by namespace."""
        ...

    def step(self, actions: dict[str, np.ndarray]) -> dict[str, StepResult]:
        """Apply every entity's action (ValueError when one is missing) for one decision period;
        each entity's result by namespace. Raises :class:`BackendError` when the simulator fails."""
        ...

    def fallback_action(self, ns: str) -> np.ndarray:
        """The action entity ``ns`` gets when its agent does not answer in time."""
        ...

    def sim_time(self) -> float:
        """Simulated seconds since the start of the current episode's simulation."""
        ...

    def close(self) -> None:
        """Free the simulator. Safe to call twice."""
        ...
