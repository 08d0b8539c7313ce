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
from sim_bridge.backends.sumo.program import is_green
from sim_bridge.backends.sumo.scenario import read_program, trip_delay
from sim_bridge.backends.sumo.signal import SignalView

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
    """One episode of sumo-rl inside the worker process: one signal (``signals`` ``one``), or
    every signal of a network (``all``; replies then carry each signal's part under ``signals``)."""

    def __init__(self, cfg: SumoConfig, tripinfo: str) -> None:
        from sumo_rl import SumoEnvironment  # imported by the zygote, with libsumo or TraCI chosen

        session = self

        class _CountingEnv(SumoEnvironment):
            def _sumo_step(self) -> None:
                super()._sumo_step()
                session._count_second()

        self.cfg = cfg
        self.tripinfo = tripinfo
        self.network = cfg.signals == "all"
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
            single_agent=not self.network,
            reward_fn=cfg.reward if cfg.reward in SUMO_RL_REWARDS else "queue",
            add_system_info=False,
            add_per_agent_info=False,
            sumo_warnings=cfg.sumo_warnings,
            additional_sumo_cmd=" ".join(extra),
        )
        self.uncontrolled: list[str] = []
        """A network's signals left on their own program: sumo-rl cannot drive one with fewer than two greens."""
        if self.network:
            keep = [ts for ts in self.env.ts_ids if sum(is_green(st) for st, _ in read_program(cfg.net, ts)) >= 2]
            if not keep:
                raise ValueError(f"no traffic light of {cfg.net!r} has two green phases; there is nothing to control")
            self.uncontrolled = [ts for ts in self.env.ts_ids if ts not in keep]
            self.env.ts_ids = keep  # sumo-rl then builds, steps and observes these only
            self.env.observations = {ts: None for ts in keep}
            self.env.rewards = {ts: None for ts in keep}
        ids = list(self.env.ts_ids) if self.network else [self.env.ts_ids[0]]
        self.views = {ts: SignalView(self.env, ts, cfg) for ts in ids}
        self.ts_id = ids[0]
        self.view = self.views[self.ts_id]
        """The signal of a single-signal episode (the first of a network)."""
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
        return self.view.ts

    def describe(self) -> dict[str, Any]:
        """Facts the parent needs for the spec of the (first) signal (valid after reset)."""
        return self.view.describe()

    def _single(self, what: str) -> None:
        if self.network:
            raise ValueError(f"{what} controls one signal; this episode runs every signal of the net")

    def reset(self, seed: int, route: str = "") -> dict[str, Any]:
        if route:
            self.env._route = route  # sumo-rl starts SUMO with this route file at reset
        reply = self.env.reset(seed=int(seed))
        raw = reply if self.network else {self.ts_id: reply[0]}
        for view in self.views.values():
            view.reset()
        self.departed = self.arrived = self.departed_total = self.arrived_total = 0
        signals = {
            ts: {
                "obs": v.observation(raw[ts]),
                "program": v.program_phase(),
                "describe": v.describe(),
                "calls": v.calls() if self.cfg.max_red_s else [],
            }
            for ts, v in self.views.items()
        }
        if self.network:
            return {"time": self.env.sim_step, "signals": signals, "uncontrolled": self.uncontrolled}
        return {**signals[self.ts_id], "time": self.env.sim_step}

    def _metrics(self) -> dict[str, float]:
        sumo = self.env.sumo
        vehicles = sumo.vehicle.getIDList()
        speeds = [sumo.vehicle.getSpeed(v) for v in vehicles]
        waits = [sumo.vehicle.getAccumulatedWaitingTime(v) for v in vehicles]
        return {
            "mean_waiting_time": float(np.mean(waits)) if waits else 0.0,
            "mean_speed": float(np.mean(speeds)) if speeds else 0.0,
            "total_stopped": float(sum(1 for s in speeds if s < HALTING_SPEED)),
            "mean_stopped": self.view.mean_stopped(),
            "departed": float(self.departed),
            "arrived": float(self.arrived),
            "departed_total": float(self.departed_total),
            "arrived_total": float(self.arrived_total),
            "trip_delay": 0.0,
        }

    def step(self, action: int | dict[str, int]) -> dict[str, Any]:
        """The first part of a step's reply: what the agents need (see :meth:`step_metrics`).
        ``action``: the signal's green phase, or (a network) each signal's by its id."""
        self.departed = self.arrived = 0
        if self.network:
            if not isinstance(action, dict) or set(action) != set(self.views):
                raise ValueError(f"a network step needs one action per signal: {', '.join(self.views)}")
            obs, rewards, dones, _ = self.env.step({ts: int(a) for ts, a in action.items()})
            truncated = bool(dones["__all__"])
        else:
            if isinstance(action, dict):
                raise ValueError("this episode controls one signal: step(action) takes its phase")
            one, reward, _terminated, truncated, _ = self.env.step(int(action))
            obs, rewards = {self.ts_id: one}, {self.ts_id: reward}
        self._truncated = bool(truncated)
        signals = {
            ts: {
                "obs": v.observation(obs[ts]),
                "reward": v.reward(float(rewards[ts])),
                "program": v.program_phase(),
                "calls": v.calls() if self.cfg.max_red_s else [],
            }
            for ts, v in self.views.items()
        }
        if self.network:
            return {"signals": signals, "truncated": bool(truncated), "time": float(self.env.sim_step)}
        return {**signals[self.ts_id], "truncated": bool(truncated), "time": float(self.env.sim_step)}

    def step_metrics(self) -> dict[str, Any]:
        """The second part: the traffic metrics of the step just taken (and at the episode's end
        the trip delay, which needs SUMO closed). Computed after the first part was sent, while
        the parent publishes the observation and the agent decides. A network's metrics are the
        whole net's; ``signals`` holds each signal's own (``mean_stopped``)."""
        metrics = self._metrics()
        per_signal = {ts: {"mean_stopped": v.mean_stopped()} for ts, v in self.views.items()} if self.network else {}
        if self._truncated:
            self.close()  # SUMO writes the tripinfo of unfinished/undeparted vehicles at close
            metrics["trip_delay"] = trip_delay(self.tripinfo)[0]
            try:
                os.unlink(self.tripinfo)
            except OSError:
                pass
        return {"metrics": metrics, "signals": per_signal} if self.network else {"metrics": metrics}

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

        self._single("probing outcomes")

        def probe(a: int) -> dict[str, Any]:
            reply = self.step(a)
            return {**reply, "obs": np.asarray(reply["obs"]).tolist()}

        return [self._in_fork(functools.partial(probe, a), f"the probe of action {a}") for a in actions]

    def _network_phase(self, obs: np.ndarray, net: dict[str, Any]) -> int:
        """The continuation network's phase for ``obs`` (see :meth:`rollout_costs`): where every
        phase is feasible, the least predicted cost; else the current phase."""
        current = int(self.ts.green_phase)
        if not self.view.feasible().all():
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
        self._single("a rollout")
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
                if depth > 1 and self.view.feasible().all():
                    rest = [branch(b, left, depth - 1) for b in range(self.ts.num_green_phases)]
                    return self.cost_s + min(rest)
                if continuation is None:
                    phase = self.view.longest_queue(min_phase_s)
                else:
                    phase = self._network_phase(self.view.observation(raw), continuation)
                raw = self.env.step(phase)[0]
            return self.cost_s

        def branch(a: int, left: int, depth: int) -> float:
            return float(self._in_fork(functools.partial(rollout, a, left, depth), f"the rollout of action {a}"))

        return [branch(a, horizon, depth) for a in actions]

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.env.close()
