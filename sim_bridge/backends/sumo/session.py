"""One episode of sumo-rl inside the worker process (imports sumo-rl there, never in the parent)."""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Callable
from typing import Any

import numpy as np

from sim_bridge.backends import sumo_features as features
from sim_bridge.backends.sumo.config import HALTING_SPEED, SUMO_RL_REWARDS, SumoConfig
from sim_bridge.backends.sumo.program import program_action, program_slots
from sim_bridge.backends.sumo.scenario import read_program, trip_delay

ROLLOUT_COSTS = ("halted", "delay")
"""What a rollout counts, every simulated second: ``halted``, the vehicles halted on the signal's
incoming lanes; ``delay``, the time the vehicles on its incoming and outgoing lanes lose against
the speed limit (:func:`sumo_features.speed_deficit`; stops, slow starts and yellow included)."""


def network_costs(net: dict[str, Any], obs: np.ndarray) -> np.ndarray:
    """The per-phase costs a rollout continuation network (see :meth:`EpisodeSession.rollout_costs`)
    predicts for ``obs``: ``layers`` [(W, b), ...] with ReLU between, on ``(obs - mean) / std``."""
    x = (np.asarray(obs, dtype=np.float64) - net["mean"]) / net["std"]
    layers = net["layers"]
    for i, (w, b) in enumerate(layers):
        x = x @ np.asarray(w).T + b
        if i < len(layers) - 1:
            x = np.maximum(x, 0.0)
    return np.asarray(x)


class EpisodeSession:
    """One episode of sumo-rl inside the worker process."""

    def __init__(self, cfg: SumoConfig, tripinfo: str) -> None:
        from sumo_rl import SumoEnvironment  # imported by the zygote, with libsumo or TraCI chosen

        session = self

        class _CountingEnv(SumoEnvironment):
            def _sumo_step(self) -> None:
                super()._sumo_step()
                session._count_second()

        self.cfg = cfg
        self.tripinfo = tripinfo
        extra = [
            "--tripinfo-output",
            tripinfo,
            "--tripinfo-output.write-unfinished",
            "true",
            "--tripinfo-output.write-undeparted",
            "true",
            "--no-step-log",
            "true",
        ]
        self.env = _CountingEnv(
            net_file=cfg.net,
            route_file=",".join(cfg.route_files),
            begin_time=cfg.begin,
            num_seconds=cfg.seconds,
            delta_time=cfg.delta_time,
            yellow_time=cfg.yellow_time,
            min_green=cfg.sumo_rl_min_green,
            single_agent=True,
            reward_fn=cfg.reward if cfg.reward in SUMO_RL_REWARDS else "queue",
            add_system_info=False,
            add_per_agent_info=False,
            sumo_warnings=cfg.sumo_warnings,
            additional_sumo_cmd=" ".join(extra),
        )
        self.ts_id = self.env.ts_ids[0]
        self.program = read_program(cfg.net, self.ts_id)
        self.slots: tuple[int, ...] = ()
        self.departed = self.arrived = self.departed_total = self.arrived_total = 0
        self.closed = False
        self._truncated = False
        self._cost_lanes: list[str] = []
        self._cost = "halted"
        self.cost_s = 0.0
        """The rollout cost (:data:`ROLLOUT_COSTS`) so far, counted only inside :meth:`rollout_costs`."""

    def _count_second(self) -> None:
        if self._cost_lanes:
            if self._cost == "delay":
                self.cost_s += features.speed_deficit(self.env.sumo, self._cost_lanes)
            else:
                lane = self.env.sumo.lane
                self.cost_s += sum(lane.getLastStepHaltingNumber(l) for l in self._cost_lanes)
        sim = self.env.sumo.simulation
        d, a = sim.getDepartedNumber(), sim.getArrivedNumber()
        self.departed += d
        self.arrived += a
        self.departed_total += d
        self.arrived_total += a

    @property
    def ts(self) -> Any:
        return self.env.traffic_signals[self.ts_id]

    def describe(self) -> dict[str, Any]:
        """Facts the parent needs for the spec (valid after reset)."""
        ts = self.ts
        links = self.env.sumo.trafficlight.getControlledLinks(self.ts_id)
        return {
            "ts_id": self.ts_id,
            "lanes": list(ts.lanes),
            "out_lanes": list(ts.out_lanes),
            "green_states": [p.state for p in ts.green_phases],
            "links": [[(c[0], c[1]) for c in link] for link in links],
            "program": self.program,
            "slots": list(self.slots),
            "obs_size": int(ts.observation_space.shape[0]),
            "upstream_lanes": len(getattr(self, "detected", ts.lanes)) - len(ts.lanes),
        }

    def _phase_lanes(self) -> list[tuple[list[str], list[str]]]:
        links = self.env.sumo.trafficlight.getControlledLinks(self.ts_id)
        out = []
        for p in self.ts.green_phases:
            ins: dict[str, None] = {}
            outs: dict[str, None] = {}
            for i, link in enumerate(links):
                if i < len(p.state) and p.state[i] in "Gg":
                    for conn in link:
                        ins[conn[0]] = None
                        outs[conn[1]] = None
            out.append((list(ins), list(outs)))
        return out

    def reset(self, seed: int, route: str = "") -> dict[str, Any]:
        if route:
            self.env._route = route  # sumo-rl starts SUMO with this route file at reset
        obs, _ = self.env.reset(seed=int(seed))
        self.slots = program_slots(self.program, self.cfg.delta_time, self.cfg.yellow_time, self.cfg.sumo_rl_min_green)
        if len(self.slots) != self.ts.num_green_phases:
            self.slots = ()  # program and sumo-rl disagree on the greens: the fallback holds
        self.phase_lanes = self._phase_lanes()
        links = self.env.sumo.trafficlight.getControlledLinks(self.ts_id)
        self.movements = features.phase_movements(
            [[(c[0], c[1]) for c in link] for link in links], [p.state for p in self.ts.green_phases]
        )
        sumo = self.env.sumo
        signal_lanes = {l for tl in sumo.trafficlight.getIDList() for l in sumo.trafficlight.getControlledLanes(tl)}
        self.segments = features.detection_segments(
            sumo.lane, self.ts.lanes, self.cfg.detection_m, signal_lanes, upstream=self.cfg.detection == "upstream"
        )
        self.detected = features.detected_lanes(self.segments)
        self.departed = self.arrived = self.departed_total = self.arrived_total = 0
        return {
            "obs": self._observation(obs),
            "program": self._program(),
            "time": self.env.sim_step,
            "describe": self.describe(),
            "calls": self._calls() if self.cfg.max_red_s else [],
        }

    def _program(self) -> int:
        ts = self.ts
        return program_action(int(ts.green_phase), float(ts.time_since_last_phase_change), self.slots)

    def _observation(self, obs: np.ndarray) -> np.ndarray:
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
            parts.append(self._feasible())
        if cfg.controller_obs:
            parts.append(self._controller_features())
        return np.concatenate(parts) if len(parts) > 1 else obs

    def _calls(self) -> list[bool]:
        """Per green phase: a vehicle halts on a lane it serves (the safety layer's call)."""
        lane = self.env.sumo.lane
        return [any(lane.getLastStepHaltingNumber(l) > 0 for l in ins) for ins, _ in self.phase_lanes]

    def _feasible(self) -> np.ndarray:
        """1.0 for each phase that would be shown after the next decision if asked for."""
        ts = self.ts
        mask = np.zeros(ts.num_green_phases)
        if ts.time_since_last_phase_change < self.cfg.yellow_time + self.cfg.sumo_rl_min_green:
            mask[int(ts.green_phase)] = 1.0
        else:
            mask[:] = 1.0
        return mask

    def _controller_features(self) -> np.ndarray:
        lane = self.env.sumo.lane
        halting: dict[str, int] = {}

        def h(l: str) -> int:
            if l not in halting:
                halting[l] = lane.getLastStepHaltingNumber(l)
            return halting[l]

        queues = [float(sum(h(l) for l in ins)) for ins, _ in self.phase_lanes]
        pressures = features.movement_pressures(h, self.movements)
        extra = [float(self.ts.time_since_last_phase_change), float(self._program())]
        return np.concatenate([extra, queues, pressures])

    def _metrics(self) -> dict[str, float]:
        sumo = self.env.sumo
        vehicles = sumo.vehicle.getIDList()
        speeds = [sumo.vehicle.getSpeed(v) for v in vehicles]
        waits = [sumo.vehicle.getAccumulatedWaitingTime(v) for v in vehicles]
        lanes = self.ts.lanes
        lane_halting = sum(sumo.lane.getLastStepHaltingNumber(l) for l in lanes)
        return {
            "mean_waiting_time": float(np.mean(waits)) if waits else 0.0,
            "mean_speed": float(np.mean(speeds)) if speeds else 0.0,
            "total_stopped": float(sum(1 for s in speeds if s < HALTING_SPEED)),
            "mean_stopped": float(lane_halting) / max(1, len(lanes)),
            "departed": float(self.departed),
            "arrived": float(self.arrived),
            "departed_total": float(self.departed_total),
            "arrived_total": float(self.arrived_total),
            "trip_delay": 0.0,
        }

    def step(self, action: int) -> dict[str, Any]:
        """The first part of a step's reply: what the agent needs (see :meth:`step_metrics`)."""
        self.departed = self.arrived = 0
        obs, reward, _terminated, truncated, _ = self.env.step(int(action))
        self._truncated = bool(truncated)
        if self.cfg.reward in features.LEVEL_REWARDS:
            reward = features.level_reward(self.cfg.reward, self.env.sumo, self.detected, len(self.ts.lanes))
        return {
            "obs": self._observation(obs),
            "reward": float(reward),
            "truncated": bool(truncated),
            "program": self._program(),
            "time": float(self.env.sim_step),
            "calls": self._calls() if self.cfg.max_red_s else [],
        }

    def step_metrics(self) -> dict[str, Any]:
        """The second part: the traffic metrics of the step just taken (and at the episode's end
        the trip delay, which needs SUMO closed). Computed after the first part was sent, while
        the parent publishes the observation and the agent decides."""
        metrics = self._metrics()
        if self._truncated:
            self.close()  # SUMO writes the tripinfo of unfinished/undeparted vehicles at close
            metrics["trip_delay"] = trip_delay(self.tripinfo)[0]
            try:
                os.unlink(self.tripinfo)
            except OSError:
                pass
        return {"metrics": metrics}

    def _in_fork(self, work: Callable[[], Any], what: str) -> Any:
        """``work()`` run in a forked copy of this process (SUMO runs in-process with libsumo: the
        copy holds its whole state, random state included), its JSON result sent back down a pipe;
        the episode itself is untouched. The copy's tripinfo output goes to /dev/null, so the
        episode's trip delay stays its own."""
        if not self.cfg.use_libsumo:
            raise ValueError(f"{what} needs libsumo (SUMO in this process); TraCI runs it apart")
        rfd, wfd = os.pipe()
        pid = os.fork()
        if pid == 0:  # the copy: the work, its reply down the pipe, then gone without cleanup
            code = 1
            try:
                os.close(rfd)
                self._mute_outputs()
                data = json.dumps(work()).encode()
                with os.fdopen(wfd, "wb") as f:
                    f.write(data)
                code = 0
            finally:
                os._exit(code)
        os.close(wfd)
        with os.fdopen(rfd, "rb") as f:
            data = f.read()
        _, status = os.waitpid(pid, 0)
        if status != 0 or not data:
            raise RuntimeError(f"{what} failed in its forked copy (exit status {status})")
        return json.loads(data)

    def _mute_outputs(self) -> None:
        """In a forked copy: point the descriptors of SUMO's tripinfo file at /dev/null (after a
        fork the copy shares the file and its offset with the episode)."""
        target = os.path.realpath(self.tripinfo)
        null = os.open(os.devnull, os.O_WRONLY)
        for name in os.listdir("/proc/self/fd"):
            try:
                if os.path.realpath(f"/proc/self/fd/{name}") == target:
                    os.dup2(null, int(name))
            except OSError:
                pass

    def outcomes(self, actions: list[int]) -> list[dict[str, Any]]:
        """What each action would give from now: the reply of :meth:`step` for each, each in a
        forked copy (:meth:`_in_fork`). (SUMO's own saveState / loadState was tried first: each
        reload added vehicles, 348 -> 830 after 60.)"""

        def probe(a: int) -> dict[str, Any]:
            reply = self.step(a)
            return {**reply, "obs": np.asarray(reply["obs"]).tolist()}

        return [self._in_fork(functools.partial(probe, a), f"the probe of action {a}") for a in actions]

    def _longest_queue(self, min_phase_s: float) -> int:
        """Longest-queue's phase for now (the rollouts' continuation)."""
        ts = self.ts
        current = int(ts.green_phase)
        if ts.time_since_last_phase_change < max(min_phase_s, self.cfg.yellow_time + self.cfg.sumo_rl_min_green):
            return current
        lane = self.env.sumo.lane
        queues = [sum(lane.getLastStepHaltingNumber(l) for l in ins) for ins, _ in self.phase_lanes]
        return current if queues[current] >= max(queues) else int(np.argmax(queues))

    def _network_phase(self, obs: np.ndarray, net: dict[str, Any]) -> int:
        """The continuation network's phase for ``obs`` (see :meth:`rollout_costs`): where every
        phase is feasible, the least predicted cost; else the current phase."""
        current = int(self.ts.green_phase)
        if not self._feasible().all():
            return current
        return int(np.argmin(network_costs(net, obs)))

    def rollout_costs(
        self,
        actions: list[int],
        horizon: int,
        min_phase_s: float,
        continuation: dict[str, Any] | None = None,
        cost: str = "halted",
        depth: int = 1,
    ) -> list[float]:
        """For each action: the ``cost`` (:data:`ROLLOUT_COSTS`, vehicle-seconds) over ``horizon``
        decisions that start with it and go on with longest-queue (``min_phase_s``), or with
        ``continuation`` where given (a ReLU network of per-phase costs on this task's
        observation: ``layers`` [(W, b), ...], input ``mean`` and ``std``), each in a forked
        copy (:meth:`_in_fork`). With ``depth`` > 1 the rollout searches: at the next decision
        where every phase is feasible it forks again for each phase and keeps the least cost
        (a tree of ``depth`` choices, ``action_n ** depth`` rollouts). The copies know the demand
        to come."""
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1 decision, got {horizon}")
        if depth < 1:
            raise ValueError(f"depth must be >= 1 choice, got {depth}")
        if cost not in ROLLOUT_COSTS:
            raise ValueError(f"unknown rollout cost {cost!r}; valid: {', '.join(ROLLOUT_COSTS)}")
        if continuation is not None and not self.cfg.action_mask:
            raise ValueError("a network continuation reads the phases' feasibility: the task needs --action-mask")
        end = self.cfg.begin + self.cfg.seconds

        def rollout(a: int, steps: int, depth: int) -> float:
            self._cost = cost
            self._cost_lanes = list(self.ts.lanes) + (list(self.ts.out_lanes) if cost == "delay" else [])
            self.cost_s = 0.0
            raw = self.env.step(a)[0]
            for left in range(steps - 1, 0, -1):
                if self.env.sim_step >= end:
                    break
                if depth > 1 and self._feasible().all():
                    rest = [branch(b, left, depth - 1) for b in range(self.ts.num_green_phases)]
                    return self.cost_s + min(rest)
                if continuation is None:
                    phase = self._longest_queue(min_phase_s)
                else:
                    phase = self._network_phase(self._observation(raw), continuation)
                raw = self.env.step(phase)[0]
            return self.cost_s

        def branch(a: int, left: int, depth: int) -> float:
            return float(self._in_fork(functools.partial(rollout, a, left, depth), f"the rollout of action {a}"))

        return [branch(a, horizon, depth) for a in actions]

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.env.close()
