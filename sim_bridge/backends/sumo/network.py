"""SumoNetworkBackend: every traffic signal of a SUMO net, each an entity with its own spec.

Each signal gets a namespace made from its id (:func:`signal_namespaces`: a valid ROS name, unique
in the net), its own spec (observation, action count and mask differ between signals), its own
safety layer, green clock and fallback (its program). One decision steps the whole net with one
action per signal. The metrics of a signal's step are the net's (vehicles, trip delay over every
vehicle of the net at the episode's end) with the signal's own ``mean_stopped``,
``switches_per_hour`` and ``longest_green_s``. The spec names the signal's neighbours
(:func:`neighbours`: the signals a vehicle reaches next without passing another one).
"""

from __future__ import annotations

import hashlib
import re
from typing import Any

import numpy as np

from msgs_py.spec import EnvSpec
from sim_bridge.backends.base import BackendError, StepResult
from sim_bridge.backends.sumo.config import SumoConfig
from sim_bridge.backends.sumo.processes import SumoProcesses
from sim_bridge.backends.sumo.program import GreenClock
from sim_bridge.backends.sumo.spec import signal_labels, signal_spec
from sim_bridge.safety import SignalSafety

NAMESPACE_MAX = 40
"""Longest namespace made from a signal id; a longer id is cut and given a hash of the whole."""
NEIGHBOUR_REACH_M = 1000.0
"""How far downstream of a signal its neighbours are looked for (metres of road)."""


def signal_namespaces(ts_ids: list[str]) -> dict[str, str]:
    """Each signal id's namespace: its characters outside ``[A-Za-z0-9_]`` made ``_`` (no repeats),
    ``tl_`` before a leading digit, one longer than :data:`NAMESPACE_MAX` cut, with a hash of the
    id at its end. ValueError naming both when two ids give one name."""
    out: dict[str, str] = {}
    for ts in ts_ids:
        name = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", ts)).strip("_") or "tl"
        if name[0].isdigit():
            name = "tl_" + name
        if len(name) > NAMESPACE_MAX:
            digest = hashlib.sha1(ts.encode()).hexdigest()[:8]
            name = f"{name[: NAMESPACE_MAX - 9].rstrip('_')}_{digest}"
        clash = next((other for other, n in out.items() if n == name), None)
        if clash is not None:
            raise ValueError(
                f"traffic lights {clash!r} and {ts!r} both make the ROS name {name!r}; rename one of them in the net"
            )
        out[ts] = name
    return out


def neighbours(net_file: str, ts_ids: list[str], reach_m: float = NEIGHBOUR_REACH_M) -> dict[str, list[str]]:
    """Per signal, the signals next to it: those a vehicle leaving it reaches before any other
    signal within ``reach_m`` of road, and those that reach it so (symmetric, sorted)."""
    import sumolib

    net = sumolib.net.readNet(net_file)
    entering: dict[str, str] = {}  # edge id -> the signal whose incoming lanes it holds
    leaving: dict[str, set[str]] = {ts: set() for ts in ts_ids}
    for tls in net.getTrafficLights():
        if tls.getID() not in leaving:
            continue
        for lane_in, lane_out, _ in tls.getConnections():
            entering[lane_in.getEdge().getID()] = tls.getID()
            leaving[tls.getID()].add(lane_out.getEdge().getID())
    found: dict[str, set[str]] = {ts: set() for ts in ts_ids}
    for ts, starts in leaving.items():
        best: dict[str, float] = {}
        frontier = [(0.0, e) for e in starts]
        while frontier:
            frontier.sort()
            dist, edge_id = frontier.pop(0)
            if best.get(edge_id, float("inf")) <= dist or dist > reach_m:
                continue
            best[edge_id] = dist
            owner = entering.get(edge_id)
            if owner is not None and owner != ts:
                found[ts].add(owner)
                continue
            edge = net.getEdge(edge_id)
            for nxt in edge.getOutgoing():
                frontier.append((dist + edge.getLength(), nxt.getID()))
    for ts in ts_ids:
        for other in list(found[ts]):
            found[other].add(ts)
    return {ts: sorted(found[ts]) for ts in ts_ids}


class SumoNetworkBackend(SumoProcesses):
    """Every traffic signal of a SUMO net (``signals`` ``all``): see the module docstring."""

    def __init__(self, config: SumoConfig) -> None:
        if config.signals != "all":
            raise ValueError("SumoNetworkBackend controls every signal of a net: signals must be 'all'")
        super().__init__(config)
        try:
            reply = self._probe()
            infos: dict[str, dict[str, Any]] = {ts: dict(r["describe"]) for ts, r in reply["signals"].items()}
            self.ts_ids = list(infos)
            self.uncontrolled = list(reply.get("uncontrolled", []))
            """Signals of the net left on their own program (fewer than two green phases)."""
            self.names = signal_namespaces(self.ts_ids)
            """Signal id -> its namespace (relative: the bridge puts its own before it)."""
            near = neighbours(config.net, self.ts_ids)
            self._specs: dict[str, EnvSpec] = {}
            for ts, info in infos.items():
                if len(signal_labels(config, info)) != len(reply["signals"][ts]["obs"]):
                    raise ValueError(f"unexpected observation size from sumo-rl for signal {ts!r} of {config.net!r}")
                self._specs[self.names[ts]] = signal_spec(
                    config,
                    info,
                    namespace=self.names[ts],
                    neighbours=[self.names[n] for n in near[ts]],
                    network_signals=len(infos),
                    uncontrolled_signals=self.uncontrolled,
                    metrics_scope="the net's, but mean_stopped, switches_per_hour, longest_green_s: the signal's",
                )
            self._safety: dict[str, SignalSafety] = {}
            for ts in self.ts_ids:
                rules = config.safety_rules(int(self._specs[self.names[ts]].action_n))
                if rules is not None:
                    self._safety[ts] = SignalSafety(rules)
        except BaseException:
            self.close()
            raise
        self._clocks = {ts: GreenClock(config.yellow_time) for ts in self.ts_ids}
        self._program = {ts: 0 for ts in self.ts_ids}
        self._time = float(config.begin)
        if config.prestart:
            self._spare = self._spawn()

    @property
    def specs(self) -> dict[str, EnvSpec]:
        """Each signal's spec, by its namespace (constant)."""
        return dict(self._specs)

    @property
    def namespaces(self) -> list[str]:
        """The signals' namespaces, in the net's order."""
        return [self.names[ts] for ts in self.ts_ids]

    def _shown(self, ts: str, obs: np.ndarray) -> int:
        return int(np.argmax(obs[: self._specs[self.names[ts]].action_n]))

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        """Start a new episode in a fresh worker process, SUMO seeded with ``seed``; each signal's
        first observation by namespace."""
        reply = self._new_episode(seed)
        self._time = float(reply["time"])
        out = {}
        for ts, part in reply["signals"].items():
            obs = np.asarray(part["obs"], dtype=np.float64)
            self._program[ts] = int(part["program"])
            self._clocks[ts].reset(self._shown(ts, obs), self._time)
            if ts in self._safety:
                self._safety[ts].reset(self._shown(ts, obs))
            out[self.names[ts]] = obs
        return out

    def step(self, actions: dict[str, np.ndarray]) -> dict[str, StepResult]:
        """One decision of the whole net: each signal's green phase ``actions[ns][0]`` for
        ``delta_time`` simulated seconds; each signal's result by namespace."""
        missing = [ns for ns in self._specs if ns not in actions]
        if missing or len(actions) != len(self._specs):
            raise ValueError(f"a network step needs one action per signal; missing: {', '.join(missing) or 'none'}")
        if self._current is None or self._done:
            raise BackendError("no episode is running (it ended or failed); call reset(seed)")
        asked: dict[str, int] = {}
        for ts in self.ts_ids:
            ns = self.names[ts]
            a = int(np.asarray(actions[ns]).reshape(-1)[0])
            if not 0 <= a < self._specs[ns].action_n:
                raise ValueError(f"action {a} of {ns} is outside [0, {self._specs[ns].action_n})")
            asked[ts] = self._safety[ts].decide(a) if ts in self._safety else a
        doing = f"at t={self._time:.0f} s"
        try:
            self._current.send(("step", asked), doing)
        except BackendError:
            self._lose_worker()
            raise
        reply = self._receive_worker(doing)
        extra = self._receive_worker(doing + " (metrics)")
        self._time = float(reply["time"])
        truncated = bool(reply["truncated"])
        self._done = truncated
        if truncated:
            self._end_worker()
        out = {}
        for ts, part in reply["signals"].items():
            obs = np.asarray(part["obs"], dtype=np.float64)
            shown = self._shown(ts, obs)
            self._program[ts] = int(part["program"])
            self._clocks[ts].advance(shown, self._time)
            if ts in self._safety:
                self._safety[ts].advance(shown, list(part.get("calls", [])) or None)
            metrics = {**extra["metrics"], **extra["signals"][ts], **self._clocks[ts].metrics()}
            out[self.names[ts]] = StepResult(
                observation=obs,
                reward=float(part["reward"]),
                terminated=False,
                truncated=truncated,
                metrics=metrics,
                executed_action=np.array([float(shown)]),
            )
        return out

    @property
    def safety_overrides(self) -> dict[str, dict[str, int]]:
        """Per namespace, the decisions its safety layer changed, by rule (empty without one)."""
        return {self.names[ts]: dict(s.overrides) for ts, s in self._safety.items()}

    def fallback_action(self, ns: str) -> np.ndarray:
        """The phase signal ``ns``'s own program shows now."""
        ts = next((t for t, n in self.names.items() if n == ns), None)
        if ts is None:
            raise ValueError(f"no signal has namespace {ns!r}; the net's: {', '.join(self.namespaces)}")
        return np.array([float(self._program[ts])])

    def sim_time(self) -> float:
        """Simulated seconds since the episode began (SUMO's clock minus ``begin``)."""
        return self._time - self.config.begin
