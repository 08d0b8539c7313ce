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
