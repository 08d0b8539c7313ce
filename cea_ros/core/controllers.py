"""Classical traffic-signal controllers as :class:`Agent` implementations (pure: no ROS, no files).

They run through the same bridge as the learning agents and read everything from the
observation, by label (``SpaceSpec.obs_labels``), so they need the SUMO backend's observation
with ``controller_obs`` on:

- ``phase:<k>``: one-hot of the current green phase; ``min_green``: 1 when a change is allowed
  (yellow + min green have elapsed since the last change);
- ``ctl:elapsed``: seconds since the current green was selected (its yellow included);
- ``ctl:program``: the phase the signal's own program shows now (the bridge's fallback action);
- ``ctl:queue:<k>``: halting vehicles on the incoming lanes green phase k serves;
- ``ctl:pressure:<k>``: the sum over the movements phase k serves of the queue on the incoming lane
  minus the queue on the outgoing lane.

Every controller except ``program`` asks for a change only when ``min_green`` is 1 and otherwise
answers with the current phase, so each action it sends is the phase that will actually be shown
(sumo-rl adds the yellow on a change and would hold the phase itself before min green).
``program`` answers with ``ctl:program``, which already respects both: the signal's program
therefore runs through the bridge exactly as the fallback would run it.

All controllers are stateless functions of the observation (``random`` keeps only its RNG), so
episode boundaries need no signal.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cea_ros.core.agent import Agent, Transition
from cea_ros.core.spaces import SpaceSpec

CONTROLLER_NAMES = ("program", "cycle", "max-pressure", "longest-queue", "random")
"""Valid names for :func:`build_controller`."""

DEFAULT_CYCLE_GREEN_S = 20.0
"""Seconds each phase keeps the signal in the fixed cycle (yellow included): 4 decisions of 5 s."""

DEFAULT_MIN_PHASE_S = 20.0
"""Seconds (yellow included) max-pressure and longest-queue keep a phase before they reconsider:
the best of 10-30 s on the project's intersection (docs/sumo_task.md has the sweep)."""


def _index(space: SpaceSpec, label: str, who: str) -> int:
    try:
        return space.obs_labels.index(label)
    except ValueError:
        raise ValueError(
            f"{who} needs the observation component {label!r}, which this space lacks; "
            "create the sumo backend with controller_obs=True (--controller-obs)"
        ) from None


class PhaseController:
    """Base of the controllers: locates the labelled components; holds the phase by default."""

    name = "hold"
    needs: tuple[str, ...] = ()
    """Label families (besides the phase one-hot and ``min_green``) the controller reads."""

    def __init__(self, space: SpaceSpec) -> None:
        if not space.discrete:
            raise ValueError(f"{self.name} controls a traffic signal: it needs a discrete action space")
        n = space.action_n
        self.space = space
        self.n = n
        self._phase = np.array([_index(space, f"phase:{k}", self.name) for k in range(n)])
        self._min_green = _index(space, "min_green", self.name)
        self._cols: dict[str, Any] = {}
        for family in self.needs:
            if family in ("ctl:elapsed", "ctl:program"):
                self._cols[family] = _index(space, family, self.name)
            else:
                self._cols[family] = np.array([_index(space, f"{family}:{k}", self.name) for k in range(n)])

    def phase(self, obs: np.ndarray) -> int:
        """The current green phase (argmax of the one-hot)."""
        return int(np.argmax(obs[self._phase]))

    def can_switch(self, obs: np.ndarray) -> bool:
        """True when a phase change would be accepted now."""
        return bool(obs[self._min_green] >= 0.5)

    def choose(self, obs: np.ndarray, current: int) -> int:
        """The phase to ask for when a change is allowed (subclasses decide)."""
        return current

    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """The next green phase; the current one until a change is allowed."""
        obs = np.asarray(obs, dtype=np.float64)
        current = self.phase(obs)
        k = self.choose(obs, current) if self.can_switch(obs) else current
        return np.array([float(k)])

    def observe(self, transition: Transition) -> None:
        """Controllers do not learn."""

    def update(self) -> dict[str, float]:
        """No learning: no losses."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        """Nothing to keep."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Nothing to restore."""


def _argmax_keep(values: np.ndarray, current: int) -> int:
    """Index of the largest value; the current phase wins ties, then the lowest index."""
    best = float(np.max(values))
    return current if values[current] >= best else int(np.argmax(values))


class ProgramController(PhaseController):
    """The signal's own static program (the same rule as the bridge's fallback action)."""

    name = "program"
    needs = ("ctl:program",)

    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """The program's phase for now (``ctl:program``)."""
        return np.array([float(int(round(float(obs[self._cols["ctl:program"]]))))])


class CycleController(PhaseController):
    """Fixed cycle: phases 0, 1, ..., n-1 in turn, each for ``green_s`` seconds (yellow included)."""

    name = "cycle"
    needs = ("ctl:elapsed",)

    def __init__(self, space: SpaceSpec, green_s: float = DEFAULT_CYCLE_GREEN_S) -> None:
        if not green_s > 0:
            raise ValueError(f"cycle green_s must be > 0 s, got {green_s}")
        super().__init__(space)
        self.green_s = float(green_s)

    def choose(self, obs: np.ndarray, current: int) -> int:
        """The next phase once the current one has had its ``green_s``."""
        return (current + 1) % self.n if obs[self._cols["ctl:elapsed"]] >= self.green_s else current


class _AdaptiveController(PhaseController):
    """Re-decides once the phase has run ``min_phase_s`` (and min green allows a change)."""

    score = ""
    """Label family scored per phase; the largest score wins."""

    def __init__(self, space: SpaceSpec, min_phase_s: float = DEFAULT_MIN_PHASE_S) -> None:
        if not min_phase_s >= 0:
            raise ValueError(f"{self.name} min_phase_s must be >= 0 s, got {min_phase_s}")
        self.needs = ("ctl:elapsed", self.score)
        super().__init__(space)
        self.min_phase_s = float(min_phase_s)

    def choose(self, obs: np.ndarray, current: int) -> int:
        """Argmax of the phase scores (the current phase wins ties), after ``min_phase_s``."""
        if obs[self._cols["ctl:elapsed"]] < self.min_phase_s:
            return current
        return _argmax_keep(obs[self._cols[self.score]], current)


class MaxPressureController(_AdaptiveController):
    """Max-pressure: the phase whose served movements have the largest in-minus-out vehicle count."""

    name = "max-pressure"
    score = "ctl:pressure"


class LongestQueueController(_AdaptiveController):
    """Longest queue first: the phase serving the most halting vehicles."""

    name = "longest-queue"
    score = "ctl:queue"


class RandomController(PhaseController):
    """A uniformly random phase whenever a change is allowed; seeded, owns its RNG."""

    name = "random"

    def __init__(self, space: SpaceSpec, seed: int = 0) -> None:
        super().__init__(space)
        self._rng = np.random.default_rng(seed)

    def choose(self, obs: np.ndarray, current: int) -> int:
        """A uniform draw over the phases (the current one included)."""
        return int(self._rng.integers(self.n))

    def state_dict(self) -> dict[str, Any]:
        """The RNG state."""
        return {"rng": self._rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the RNG."""
        self._rng.bit_generator.state = state["rng"]


def build_controller(
    name: str,
    space: SpaceSpec,
    seed: int = 0,
    *,
    green_s: float = DEFAULT_CYCLE_GREEN_S,
    min_phase_s: float = DEFAULT_MIN_PHASE_S,
) -> Agent:
    """The controller called ``name`` (one of :data:`CONTROLLER_NAMES`) for ``space``.

    ``seed`` seeds ``random``; ``green_s`` is the ``cycle`` controller's phase time;
    ``min_phase_s`` the time max-pressure and longest-queue keep a phase before reconsidering.
    ValueError for an unknown name or a space without the labels the controller reads.
    """
    if name == "program":
        return ProgramController(space)
    if name == "cycle":
        return CycleController(space, green_s=green_s)
    if name == "max-pressure":
        return MaxPressureController(space, min_phase_s=min_phase_s)
    if name == "longest-queue":
        return LongestQueueController(space, min_phase_s=min_phase_s)
    if name == "random":
        return RandomController(space, seed=seed)
    raise ValueError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLER_NAMES)}")
