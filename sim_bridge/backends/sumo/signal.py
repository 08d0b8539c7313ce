"""One controlled traffic signal inside the worker: what it observes, may ask and is rewarded for.

An episode (``session.EpisodeSession``) holds one :class:`SignalView` per controlled signal: one
for a single-signal net, every signal of a network. A view reads SUMO through sumo-rl's
``TrafficSignal`` of its id; it keeps no state of the episode beyond what :meth:`SignalView.reset`
reads from the net (program slots, phase lanes, movements, detectors).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sim_bridge.backends import sumo_features as features
from sim_bridge.backends.sumo.config import SumoConfig
from sim_bridge.backends.sumo.program import program_action, program_slots
from sim_bridge.backends.sumo.scenario import read_program


class SignalView:
    """One traffic signal of an episode (``env`` is sumo-rl's ``SumoEnvironment``)."""

    def __init__(self, env: Any, ts_id: str, cfg: SumoConfig) -> None:
        self.env = env
        self.ts_id = ts_id
        self.cfg = cfg
        self.program = read_program(cfg.net, ts_id)
        self.slots: tuple[int, ...] = ()
        self.phase_lanes: list[tuple[list[str], list[str]]] = []
        self.movements: list[list[tuple[str, str]]] = []
        self.segments: Any = None
        self.detected: list[str] = []

    @property
    def ts(self) -> Any:
        """sumo-rl's ``TrafficSignal`` of this signal (rebuilt by every reset)."""
        return self.env.traffic_signals[self.ts_id]

    def _links(self) -> list[list[tuple[str, str]]]:
        links = self.env.sumo.trafficlight.getControlledLinks(self.ts_id)
        return [[(c[0], c[1]) for c in link] for link in links]

    def reset(self) -> None:
        """Read what the net says of this signal (after sumo-rl's reset built its ``TrafficSignal``)."""
        cfg, ts = self.cfg, self.ts
        self.slots = program_slots(self.program, cfg.delta_time, cfg.yellow_time, cfg.sumo_rl_min_green)
        if len(self.slots) != ts.num_green_phases:
            self.slots = ()  # program and sumo-rl disagree on the greens: the fallback holds
        links = self._links()
        greens = [p.state for p in ts.green_phases]
        self.phase_lanes = []
        for state in greens:
            ins: dict[str, None] = {}
            outs: dict[str, None] = {}
            for i, link in enumerate(links):
                if i < len(state) and state[i] in "Gg":
                    for lane_in, lane_out in link:
                        ins[lane_in] = None
                        outs[lane_out] = None
            self.phase_lanes.append((list(ins), list(outs)))
        self.movements = features.phase_movements(links, greens)
        sumo = self.env.sumo
        signal_lanes = {l for tl in sumo.trafficlight.getIDList() for l in sumo.trafficlight.getControlledLanes(tl)}
        self.segments = features.detection_segments(
            sumo.lane, ts.lanes, cfg.detection_m, signal_lanes, upstream=cfg.detection == "upstream"
        )
        self.detected = features.detected_lanes(self.segments)

    def describe(self) -> dict[str, Any]:
        """Facts the parent needs for the signal's spec (valid after reset)."""
        ts = self.ts
        return {
            "ts_id": self.ts_id,
            "lanes": list(ts.lanes),
            "out_lanes": list(ts.out_lanes),
            "green_states": [p.state for p in ts.green_phases],
            "links": self._links(),
            "program": self.program,
            "slots": list(self.slots),
            "obs_size": int(ts.observation_space.shape[0]),
            "upstream_lanes": len(self.detected) - len(ts.lanes) if self.segments is not None else 0,
        }

    def program_phase(self) -> int:
        """The phase the signal's own program shows now (the fallback action)."""
        ts = self.ts
        return program_action(int(ts.green_phase), float(ts.time_since_last_phase_change), self.slots)

    def observation(self, obs: np.ndarray) -> np.ndarray:
        """The task's observation from sumo-rl's ``obs`` of this signal."""
        obs = np.asarray(obs, dtype=np.float64)
        cfg, ts = self.cfg, self.ts
        parts = [obs]
        if cfg.observation == "traffic":  # the one-hot and min-green flag of sumo-rl, then ours
            n = ts.num_green_phases
            elapsed = min(1.0, float(ts.time_since_last_phase_change) / features.ELAPSED_SCALE_S)
            parts = [
                obs[: n + 1],
                np.array([elapsed]),
                features.traffic_features(self.env.sumo, self.segments, cfg.detection_m),
            ]
        if cfg.action_mask:
            parts.append(self.feasible())
        if cfg.controller_obs:
            parts.append(self.controller_features())
        return np.concatenate(parts) if len(parts) > 1 else obs

    def reward(self, sumo_rl_reward: float) -> float:
        """The task's reward for the step just taken (sumo-rl's own, or a level reward)."""
        if self.cfg.reward in features.LEVEL_REWARDS:
            return float(features.level_reward(self.cfg.reward, self.env.sumo, self.detected, len(self.ts.lanes)))
        return float(sumo_rl_reward)

    def calls(self) -> list[bool]:
        """Per green phase: a vehicle halts on a lane it serves (the safety layer's call)."""
        lane = self.env.sumo.lane
        return [any(lane.getLastStepHaltingNumber(l) > 0 for l in ins) for ins, _ in self.phase_lanes]

    def feasible(self) -> np.ndarray:
        """1.0 for each phase that would be shown after the next decision if asked for."""
        ts = self.ts
        mask = np.zeros(ts.num_green_phases)
        if ts.time_since_last_phase_change < self.cfg.yellow_time + self.cfg.sumo_rl_min_green:
            mask[int(ts.green_phase)] = 1.0
        else:
            mask[:] = 1.0
        return mask

    def controller_features(self) -> np.ndarray:
        """The classical controllers' features (``CONTROLLER_LABELS``)."""
        lane = self.env.sumo.lane
        halting: dict[str, int] = {}

        def h(l: str) -> int:
            if l not in halting:
                halting[l] = lane.getLastStepHaltingNumber(l)
            return halting[l]

        queues = [float(sum(h(l) for l in ins)) for ins, _ in self.phase_lanes]
        pressures = features.movement_pressures(h, self.movements)
        extra = [float(self.ts.time_since_last_phase_change), float(self.program_phase())]
        return np.concatenate([extra, queues, pressures])

    def mean_stopped(self) -> float:
        """Halting vehicles per incoming lane of this signal, now."""
        lanes = self.ts.lanes
        lane = self.env.sumo.lane
        return float(sum(lane.getLastStepHaltingNumber(l) for l in lanes)) / max(1, len(lanes))

    def longest_queue(self, min_phase_s: float) -> int:
        """Longest-queue's phase for now (the rollouts' continuation)."""
        ts = self.ts
        current = int(ts.green_phase)
        if ts.time_since_last_phase_change < max(min_phase_s, self.cfg.yellow_time + self.cfg.sumo_rl_min_green):
            return current
        lane = self.env.sumo.lane
        queues = [sum(lane.getLastStepHaltingNumber(l) for l in ins) for ins, _ in self.phase_lanes]
        return current if queues[current] >= max(queues) else int(np.argmax(queues))
