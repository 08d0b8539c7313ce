"""What the SUMO worker measures for a learner and for the classical controllers (runs in the worker).

Pure functions over a TraCI-like module (``libsumo`` or ``traci``) and the signal's lanes; the
labels and scales are documented in ``docs/sumo_task.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

OBSERVATIONS = ("default", "traffic")
"""``default``: sumo-rl's observation (phase one-hot, min-green flag, density and queue per incoming
lane, normalised by the whole lane). ``traffic``: phase one-hot, min-green flag, time in the phase,
and per incoming lane the queue, the approaching vehicles and their waiting time within
``detection_m`` of the stop line (:func:`traffic_features`)."""

LEVEL_REWARDS = ("halting", "wait", "delay")
"""Rewards of the traffic level (Markov in the ``traffic`` observation), computed by the worker:
``halting`` = minus the halting vehicles on the incoming lanes, / 10 per incoming lane; ``wait`` =
minus the waiting seconds of the vehicles on the incoming lanes, / 100 per incoming lane;
``delay`` = minus the vehicles' speed deficit on the incoming lanes, the sum of 1 - v / (the lane's
speed limit), / 10 per incoming lane: the rate at which they accrue time loss (a halted vehicle
counts 1, as in ``halting``; a slowed one its share)."""

VEHICLE_SPACE_M = 7.5
"""Road length one queued vehicle takes (5 m car + 2.5 m gap): a detection range holds
``detection_m / VEHICLE_SPACE_M`` vehicles per lane."""

ELAPSED_SCALE_S = 60.0
"""The time in the current phase enters the ``traffic`` observation as ``min(1, elapsed / 60 s)``."""

HALTING_SCALE = 10.0
"""Halting vehicles per incoming lane that make a ``halting`` reward of -1."""

WAIT_SCALE_S = 100.0
"""Waiting seconds per lane slot that map to 1.0 in the ``wait:<lane>`` features."""

SUMO_RL_REWARDS = ("diff-waiting-time", "queue", "pressure", "average-speed")
"""Reward functions of sumo-rl that the backend offers (the first is the paper's)."""

REWARDS = SUMO_RL_REWARDS + LEVEL_REWARDS
"""Every valid SUMO ``reward``: sumo-rl's, then the level rewards the worker computes itself."""

HALTING_SPEED = 0.1
"""SUMO's halting threshold (m/s)."""


def traffic_labels(lanes: Sequence[str]) -> list[str]:
    """Labels of the per-lane part of the ``traffic`` observation, in order."""
    return (
        [f"queue:{lane}" for lane in lanes]
        + [f"approach:{lane}" for lane in lanes]
        + [f"wait:{lane}" for lane in lanes]
    )


def traffic_features(sumo: Any, lanes: Sequence[str], lengths: Sequence[float], detection_m: float) -> np.ndarray:
    """Per incoming lane, over the vehicles within ``detection_m`` of the stop line: halting vehicles,
    moving vehicles (both / the range's capacity) and their summed waiting time
    (/ capacity / :data:`WAIT_SCALE_S`). Returns queue[], approach[], wait[] concatenated."""
    n = len(lanes)
    out = np.zeros(3 * n, dtype=np.float64)
    lane_api, veh = sumo.lane, sumo.vehicle
    for i, (lane, length) in enumerate(zip(lanes, lengths)):
        reach = min(float(detection_m), float(length))
        cap = max(1.0, reach / VEHICLE_SPACE_M)
        halting = moving = 0
        wait = 0.0
        for v in lane_api.getLastStepVehicleIDs(lane):
            if length - veh.getLanePosition(v) > reach:
                continue
            if veh.getSpeed(v) < HALTING_SPEED:
                halting += 1
                wait += veh.getWaitingTime(v)
            else:
                moving += 1
        out[i] = halting / cap
        out[n + i] = moving / cap
        out[2 * n + i] = wait / cap / WAIT_SCALE_S
    return out


def speed_deficit(sumo: Any, lanes: Sequence[str]) -> float:
    """Over ``lanes`` now: the sum per vehicle of 1 - speed / the lane's speed limit (the rate at
    which they lose time, in vehicle-seconds per second), from each lane's count and mean speed."""
    lane_api = sumo.lane
    deficit = 0.0
    for lane in lanes:
        count = lane_api.getLastStepVehicleNumber(lane)
        if count:
            limit = max(0.1, float(lane_api.getMaxSpeed(lane)))
            deficit += count * max(0.0, 1.0 - float(lane_api.getLastStepMeanSpeed(lane)) / limit)
    return deficit


def level_reward(name: str, sumo: Any, lanes: Sequence[str]) -> float:
    """The :data:`LEVEL_REWARDS` reward ``name`` now (see there)."""
    n = max(1, len(lanes))
    if name == "halting":
        return -float(sum(sumo.lane.getLastStepHaltingNumber(lane) for lane in lanes)) / n / HALTING_SCALE
    if name == "wait":
        return -float(sum(sumo.lane.getWaitingTime(lane) for lane in lanes)) / n / WAIT_SCALE_S
    if name == "delay":
        return -speed_deficit(sumo, lanes) / n / HALTING_SCALE
    raise ValueError(f"unknown level reward {name!r}; valid: {', '.join(LEVEL_REWARDS)}")


def phase_movements(
    links: Sequence[Sequence[tuple[str, str]]], green_states: Sequence[str]
) -> list[list[tuple[str, str]]]:
    """Per green phase, the movements it serves: distinct ``(incoming lane, outgoing lane)`` pairs
    of the signal links that are green (``G``/``g``) in it."""
    out = []
    for state in green_states:
        moves: dict[tuple[str, str], None] = {}
        for i, link in enumerate(links):
            if i < len(state) and state[i] in "Gg":
                for conn in link:
                    moves[(conn[0], conn[1])] = None
        out.append(list(moves))
    return out


def movement_pressures(halting: Any, movements: Sequence[Sequence[tuple[str, str]]]) -> list[float]:
    """Max-pressure's phase scores: per phase, the sum over its movements of the queue on the
    incoming lane minus the queue on the outgoing lane (``halting(lane)`` gives a lane's queue)."""
    return [float(sum(halting(a) - halting(b) for a, b in moves)) for moves in movements]
