"""The signal's own program on the decision grid (the fallback action)."""

from __future__ import annotations

import math


def is_green(state: str) -> bool:
    """sumo-rl's notion of a green phase: no yellow and not all red."""
    return "y" not in state and state.count("r") + state.count("s") != len(state)


def program_slots(
    program: list[tuple[str, float]], delta_time: int, yellow_time: int, min_green: int
) -> tuple[int, ...]:
    """Seconds each green phase keeps the signal in the static program, on the decision grid.

    A green's slot is its duration plus the non-green phases after it (up to the next green,
    cyclically), rounded up to whole decisions and to at least ``yellow_time + min_green``.
    """
    greens = [i for i, (state, _) in enumerate(program) if is_green(state)]
    if not greens:
        return ()
    floor_s = math.ceil((yellow_time + min_green) / delta_time) * delta_time
    slots = []
    for n, i in enumerate(greens):
        end = greens[(n + 1) % len(greens)]
        total, j = program[i][1], (i + 1) % len(program)
        while j != end:
            total += program[j][1]
            j = (j + 1) % len(program)
        slots.append(max(floor_s, math.ceil(total / delta_time - 1e-9) * delta_time))
    return tuple(int(s) for s in slots)


def program_action(phase: int, elapsed_s: float, slots: tuple[int, ...]) -> int:
    """The program's phase now: hold ``phase`` until its slot has elapsed, then the next one."""
    if not slots:
        return phase
    return (phase + 1) % len(slots) if elapsed_s >= slots[phase] else phase


class GreenClock:
    """Per episode, how often the signal switched and the longest time one green was held.

    Fed with the green shown after each decision (``shown``) and the simulation time at its end;
    a change of the shown green is one switch, whose yellow (``yellow_s``) opens the step it
    happened in. A green's hold runs from its first second of green to the start of the step that
    switched away from it (or to now, for the green still shown), so an episode whose signal never
    switches has one hold as long as the episode."""

    def __init__(self, yellow_s: float) -> None:
        self.yellow_s = float(yellow_s)
        self.reset(0, 0.0)

    def reset(self, shown: int, time_s: float) -> None:
        """A new episode starts at ``time_s`` with green ``shown``."""
        self._begin = self._step_start = self._green_from = float(time_s)
        self._time = float(time_s)
        self._shown = int(shown)
        self.switches = 0
        self._longest = 0.0

    def advance(self, shown: int, time_s: float) -> None:
        """The decision that ended at ``time_s`` left green ``shown``."""
        self._step_start, self._time = self._time, float(time_s)
        if int(shown) != self._shown:
            self.switches += 1
            self._longest = max(self._longest, self._step_start - self._green_from)
            self._green_from = self._step_start + self.yellow_s
            self._shown = int(shown)

    @property
    def longest_green_s(self) -> float:
        """The longest hold so far, the green shown now included."""
        return max(self._longest, self._time - self._green_from)

    @property
    def switches_per_hour(self) -> float:
        """Switches per hour of simulated time so far (0 before the first decision)."""
        span = self._time - self._begin
        return self.switches * 3600.0 / span if span > 0 else 0.0

    def metrics(self) -> dict[str, float]:
        """The two figures as the backend reports them."""
        return {"switches_per_hour": self.switches_per_hour, "longest_green_s": self.longest_green_s}
