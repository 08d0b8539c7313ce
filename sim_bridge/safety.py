"""The signal-logic unit: rules a signal keeps whatever its controller asks (no ROS, no SUMO).

Each decision asks for a green phase for the next ``decision_s`` seconds. The unit holds the
current green until it has shown ``min_green_s``, ends it after ``max_green_s`` (switching to the
phase that has waited longest), and serves a phase that would otherwise stay red longer than
``max_red_s`` while a vehicle waits for it. A change always starts with the ``yellow_s``
intergreen, which counts towards the new phase's time (as SUMO and sumo-rl count it). Every
override is counted by rule. Property tests in tests/unit/test_safety.py.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field


@dataclass(frozen=True)
class SafetyConfig:
    """The rules, in seconds; 0 turns max green or the longest-red guarantee off."""

    min_green_s: float = 5.0
    """Shortest green before a change is accepted."""
    max_green_s: float = 0.0
    """Longest green (0: none): then the phase that has waited longest is served."""
    max_red_s: float = 0.0
    """Longest a phase may wait for its green (0: none): no approach is starved past it."""
    yellow_s: float = 2.0
    """Intergreen shown at every change, counted in the new phase's time."""
    decision_s: float = 5.0
    """Seconds between two decisions."""
    n_phases: int = 2
    """Green phases of the signal."""

    @property
    def shortest_phase_s(self) -> float:
        """The shortest a phase can be shown (yellow + min green, at least one decision) on the grid."""
        return self.decision_s * max(1, -(-(self.yellow_s + self.min_green_s) // self.decision_s))

    def __post_init__(self) -> None:
        if self.n_phases < 1 or self.decision_s <= 0 or self.yellow_s < 0 or self.min_green_s < 0:
            raise ValueError("safety: n_phases >= 1, decision_s > 0, yellow_s >= 0 and min_green_s >= 0 are needed")
        shortest = self.yellow_s + self.min_green_s
        if self.max_green_s and self.max_green_s < shortest + self.decision_s:
            raise ValueError(
                f"safety: max_green_s ({self.max_green_s}) must be >= yellow + min green + one decision "
                f"({shortest + self.decision_s} s), or 0 for none"
            )
        # Serving every other phase once, each for its shortest phase on the decision grid.
        cycle = (self.n_phases - 1) * self.shortest_phase_s
        if self.max_red_s and self.max_red_s < cycle + self.decision_s:
            raise ValueError(
                f"safety: max_red_s ({self.max_red_s}) cannot be kept with {self.n_phases} phases: it must be >= "
                f"{cycle + self.decision_s} s (the others' shortest phases plus one decision), or 0 for none"
            )


@dataclass
class SignalSafety:
    """Filters each requested phase into the one the signal shows; ``overrides`` counts by rule."""

    cfg: SafetyConfig
    phase: int = 0
    shown_s: float = 0.0  # seconds since the current phase was selected (its yellow included)
    red_s: list[float] = field(default_factory=list)  # per phase, seconds since its green ended
    overrides: dict[str, int] = field(default_factory=lambda: {"min_green": 0, "max_green": 0, "max_red": 0})

    def __post_init__(self) -> None:
        self.reset(self.phase)

    def reset(self, phase: int = 0) -> None:
        """A new episode starts in ``phase`` (its green just began; the others have not waited)."""
        self.phase, self.shown_s = phase, self.cfg.yellow_s
        self.red_s = [0.0] * self.cfg.n_phases

    @property
    def green_s(self) -> float:
        """Seconds the current phase has been green."""
        return max(0.0, self.shown_s - self.cfg.yellow_s)

    def decide(self, requested: int) -> int:
        """The phase for the next decision period, given the controller's ``requested`` phase;
        call :meth:`advance` with the phase actually shown afterwards."""
        cfg, cur = self.cfg, self.phase
        if self.shown_s < cfg.yellow_s + cfg.min_green_s:  # its yellow and min green are not over
            if requested != cur:
                self.overrides["min_green"] += 1
            return cur
        target = requested
        if target == cur and cfg.max_green_s and self.shown_s + cfg.decision_s > cfg.max_green_s:
            target = self._most_waiting()
            self.overrides["max_green"] += int(target != cur)
        if cfg.max_red_s and not self._keeps_every_wait(target):
            urgent = self._most_waiting()
            self.overrides["max_red"] += int(urgent != target)
            target = urgent
        return target

    def _most_waiting(self) -> int:
        others = [q for q in range(self.cfg.n_phases) if q != self.phase]
        return max(others, key=lambda q: self.red_s[q]) if others else self.phase

    def _keeps_every_wait(self, target: int) -> bool:
        """Showing ``target`` next (held for one decision, or a new phase for its shortest time)
        still lets every other phase be served, longest waiting first, within ``max_red_s``."""
        cur, lock = self.phase, self.cfg.decision_s if target == self.phase else self.cfg.shortest_phase_s
        waits = sorted(
            (0.0 if q == cur else self.red_s[q] for q in range(self.cfg.n_phases) if q != target), reverse=True
        )
        return all(w + lock + j * self.cfg.shortest_phase_s <= self.cfg.max_red_s for j, w in enumerate(waits))

    def advance(self, shown: int, calls: Sequence[bool] | None = None) -> None:
        """One decision period passed with phase ``shown`` (a change to it began at its start).
        ``calls``: per phase, whether a vehicle waits for it now; a phase nobody waits for is not
        kept waiting (its clock restarts), so the longest-red rule never serves an empty phase.
        None: every phase counts as called."""
        d = self.cfg.decision_s
        if shown != self.phase:
            self.red_s[self.phase] = 0.0
            self.phase, self.shown_s = shown, 0.0
        self.shown_s += d
        for q in range(self.cfg.n_phases):
            if q != self.phase:
                self.red_s[q] = self.red_s[q] + d if calls is None or calls[q] else 0.0
