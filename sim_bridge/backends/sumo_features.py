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
``halting`` = minus the halting vehicles on the incoming lanes (with ``detection: upstream``, and on
the lanes leading into them within ``detection_m``: :func:`detected_lanes`), / 10 per incoming
lane; ``wait`` = minus the waiting seconds of the vehicles on those lanes, / 100 per incoming lane;
``delay`` = minus the vehicles' speed deficit on those lanes, the sum of 1 - v / (the lane's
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


DETECTIONS = ("upstream", "lane")
"""What the ``traffic`` observation and the level rewards see of each incoming lane: ``upstream``,
the lane and the lanes leading into it, up to ``detection_m`` from the stop line (never past another
signal's lane or the net's edge); ``lane``, the signal's incoming lane alone (a lane of 9 m then
shows one queued vehicle however long the queue behind it)."""

Segment = tuple[str, float, float]
"""A stretch a detector sees: ``(lane, metres from the stop line to the lane's end, lane length)``."""


def detection_segments(
    lane_api: Any, lanes: Sequence[str], detection_m: float, signal_lanes: set[str], upstream: bool = True
) -> list[list[Segment]]:
    """Per incoming lane, the lanes a detector of ``detection_m`` covers: the lane itself, then (with
    ``upstream``) its predecessors, walked against the traffic while the stretch behind them is
    shorter than ``detection_m``. A lane in ``signal_lanes`` (another signal's approach) ends the
    walk; internal junction lanes are stepped over. ``lane_api``: libsumo's or TraCI's ``lane``."""
    pred: dict[str, list[str]] = {}
    if upstream:
        for lane in lane_api.getIDList():
            if not lane.startswith(":"):
                for link in lane_api.getLinks(lane):
                    pred.setdefault(link[0], []).append(lane)
    out = []
    for start in lanes:
        segments: list[Segment] = []
        todo, seen = [(start, 0.0)], {start}
        while todo:
            lane, offset = todo.pop(0)
            length = float(lane_api.getLength(lane))
            segments.append((lane, offset, length))
            if offset + length < detection_m:
                for p in pred.get(lane, ()):
                    if p not in seen and p not in signal_lanes:
                        seen.add(p)
                        todo.append((p, offset + length))
        out.append(segments)
    return out


def detected_lanes(segments: Sequence[Sequence[Segment]]) -> list[str]:
    """Every lane some detector covers, each once, in order (the level rewards' lanes)."""
    return list(dict.fromkeys(lane for per_lane in segments for lane, _, _ in per_lane))


def traffic_features(sumo: Any, segments: Sequence[Sequence[Segment]], detection_m: float) -> np.ndarray:
    """Per incoming lane, over the vehicles within ``detection_m`` of its stop line on the lanes
    :func:`detection_segments` gave it: halting vehicles, moving vehicles (both / the range's
    capacity) and their summed waiting time (/ capacity / :data:`WAIT_SCALE_S`). The range is
    ``detection_m`` or the longest stretch the lanes cover, if shorter. Returns queue[], approach[],
    wait[] concatenated."""
    n = len(segments)
    out = np.zeros(3 * n, dtype=np.float64)
    lane_api, veh = sumo.lane, sumo.vehicle
    for i, per_lane in enumerate(segments):
        reach = min(float(detection_m), max(offset + length for _, offset, length in per_lane))
        cap = max(1.0, reach / VEHICLE_SPACE_M)
        halting = moving = 0
        wait = 0.0
        for lane, offset, length in per_lane:
            for v in lane_api.getLastStepVehicleIDs(lane):
                if offset + length - veh.getLanePosition(v) > reach:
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


def level_reward(name: str, sumo: Any, lanes: Sequence[str], per_lanes: int = 0) -> float:
    """The :data:`LEVEL_REWARDS` reward ``name`` now (see there), over ``lanes`` (the incoming lanes,
    or every :func:`detected_lanes`), per ``per_lanes`` lanes (0: ``len(lanes)``; the signal's
    incoming lanes, so that upstream lanes add vehicles, not a divisor)."""
    n = max(1, per_lanes or len(lanes))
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
