"""SUMO traffic-signal control through sumo-rl, one fresh SUMO worker process per episode.

:class:`SumoBackend` forks each episode's worker from a zygote process that imported sumo-rl once
(libsumo, or TraCI); the fallback is the signal's own program. How it works, what it observes and
measures, and why: docs/sumo_task.md ("How the backend runs SUMO").
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import weakref
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, replace
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from msgs_py.spec import EnvSpec
from sim_bridge.backends import sumo_features as features
from sim_bridge.backends.base import BackendError, StepResult

SUMO_RL_REWARDS = features.SUMO_RL_REWARDS
REWARDS = features.REWARDS

VALUE_RANGES: dict[str, tuple[float, float]] = {
    "diff-waiting-time": (-100.0, 100.0),
    "halting": (-100.0, 0.0),
    "wait": (-300.0, 0.0),
    "delay": (-100.0, 0.0),
}
"""Span of discounted returns (gamma 0.99) per reward; sets Rainbow's C51 support through
``spec.extra["value_range"]``. diff-waiting-time and halting from measured returns on the project's
intersection (docs/sumo_task.md); wait is an estimate, not yet measured."""

METRIC_NAMES = (
    "mean_waiting_time",
    "mean_speed",
    "total_stopped",
    "mean_stopped",
    "departed",
    "arrived",
    "departed_total",
    "arrived_total",
    "trip_delay",
)
"""Per-step traffic metrics, in the order of every reward message."""

EPISODE_METRICS = ("departed_total", "arrived_total", "trip_delay")
"""Metrics whose episode value is the value on the episode's last step."""

CONTROLLER_LABELS = ("ctl:elapsed", "ctl:program", "ctl:queue:<k>", "ctl:pressure:<k>")
"""Observation components appended with ``controller_obs`` (for classical controllers only):
seconds since the current green was selected (its yellow included); the signal program's phase
for now (= the fallback action); per green phase k, halting vehicles on the incoming lanes it
serves, and its pressure: the sum over the movements it serves (incoming lane, outgoing lane) of
the halting vehicles on the incoming lane minus those on the outgoing lane."""

HALTING_SPEED = features.HALTING_SPEED


def resolve_sumo_home() -> str:
    """Point ``SUMO_HOME`` at the installed eclipse-sumo package and return it.

    The package's SUMO matches the pip-installed libsumo/traci; an existing ``SUMO_HOME`` is
    kept only when the package is not installed (e.g. an apt-installed SUMO).
    """
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError:
        current = os.environ.get("SUMO_HOME", "")
        if current and (Path(current) / "bin").is_dir():
            return current
        raise RuntimeError("SUMO is not installed: pip install eclipse-sumo libsumo sumo-rl") from None
    os.environ["SUMO_HOME"] = str(sumo.SUMO_HOME)
    return os.environ["SUMO_HOME"]


@dataclass(frozen=True)
class SumoConfig:
    """One SUMO scenario and how it is controlled."""

    net: str
    """SUMO network (``.net.xml``) with exactly one traffic light."""
    route: str
    """SUMO route file(s) (``.rou.xml``; several separated by commas)."""
    begin: int = 0
    """Simulated second at which each episode starts (vehicles due earlier are dropped)."""
    seconds: int = 2000
    """Simulated seconds per episode; a positive multiple of ``delta_time``."""
    delta_time: int = 5
    """Simulated seconds per decision."""
    yellow_time: int = 2
    """Yellow seconds inserted on every phase change."""
    min_green: int = 5
    """Minimum green seconds after a change's yellow before the next change is accepted."""
    min_phase: int = 0
    """Minimum seconds a phase is shown (its yellow included) before a change is accepted; 0 =
    ``yellow_time + min_green``. Must be >= ``yellow_time + min_green``."""
    reward: str = "diff-waiting-time"
    """Reward: one of :data:`REWARDS`."""
    observation: str = "default"
    """Observation: one of :data:`sumo_features.OBSERVATIONS`."""
    detection_m: float = 150.0
    """``traffic`` observation: metres before the stop line in which vehicles are counted."""
    action_mask: bool = False
    """Append ``mask:<k>`` (1 = phase k would be shown after this decision) and declare them as the
    spec's ``action_mask``: agents then never ask for a change the minimum phase refuses."""
    route_per_episode: str = ""
    """JSON of an :class:`~sim_bridge.scenarios.intersection.IntersectionConfig`: each episode gets
    its own demand, generated with the episode's seed (empty: the ``route`` file every episode)."""
    use_libsumo: bool = True
    """True: libsumo inside the worker process (fast). False: a ``sumo`` subprocess over TraCI."""
    controller_obs: bool = False
    """Append the classical controllers' features (:data:`CONTROLLER_LABELS`) to the observation.
    Leave False for learning agents (the paper's observation)."""
    sumo_warnings: bool = False
    """Let SUMO print its warnings (into the worker log)."""
    work_dir: str = ""
    """Folder for the workers' tripinfo files and logs; empty: a temporary folder removed at close."""
    timeout_s: float = 60.0
    """Seconds to wait for the worker to load, reset or step before declaring it hung."""
    prestart: bool = True
    """Start the next episode's worker while the current episode runs (hides its start-up)."""

    def __post_init__(self) -> None:
        for name in ("begin", "seconds", "delta_time", "yellow_time", "min_green"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
                raise ValueError(f"{name} must be a whole number of seconds, got {value!r}")
        if self.begin < 0:
            raise ValueError(f"begin must be >= 0 s, got {self.begin}")
        if self.delta_time < 1:
            raise ValueError(f"delta_time must be >= 1 s, got {self.delta_time}")
        if not 1 <= self.yellow_time < self.delta_time:
            raise ValueError(
                f"yellow_time must be >= 1 s and < delta_time ({self.delta_time} s), got {self.yellow_time}"
            )
        if self.min_green < 1:
            raise ValueError(f"min_green must be >= 1 s, got {self.min_green}")
        if self.seconds < self.delta_time or self.seconds % self.delta_time:
            raise ValueError(
                f"seconds must be a positive multiple of delta_time ({self.delta_time} s), got {self.seconds}"
            )
        if self.reward not in REWARDS:
            raise ValueError(f"reward {self.reward!r} is not one of {', '.join(REWARDS)}")
        if self.observation not in features.OBSERVATIONS:
            raise ValueError(f"observation {self.observation!r} is not one of {', '.join(features.OBSERVATIONS)}")
        if not (
            isinstance(self.detection_m, (int, float)) and math.isfinite(self.detection_m) and self.detection_m > 0
        ):
            raise ValueError(f"detection_m must be > 0 m, got {self.detection_m!r}")
        if self.min_phase and self.min_phase < self.yellow_time + self.min_green:
            raise ValueError(
                f"min_phase must be 0 (= yellow_time + min_green) or >= yellow_time + min_green "
                f"({self.yellow_time} + {self.min_green} s), got {self.min_phase}"
            )
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")
        if any(c.isspace() for c in self.work_dir):
            raise ValueError(f"work_dir must not contain whitespace (SUMO options are split on it): {self.work_dir!r}")

    @property
    def route_files(self) -> tuple[str, ...]:
        """The route files, split on commas."""
        return tuple(p for p in (s.strip() for s in self.route.split(",")) if p)

    @property
    def episode_steps(self) -> int:
        """Decisions per episode."""
        return self.seconds // self.delta_time

    @property
    def sumo_rl_min_green(self) -> int:
        """The ``min_green`` handed to sumo-rl: it accepts a change once yellow + that have passed."""
        return max(self.min_green, self.min_phase - self.yellow_time)


def _xml_root_tag(path: str, what: str, flag: str, valid: str) -> str:
    """Check that ``path`` is a readable, well-formed XML file (parsing all of it); return its root tag."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{what} file {path!r} not found; pass {flag} an existing {valid}")
    root_tag = ""
    try:
        for _, elem in ET.iterparse(str(p), events=("start",)):
            root_tag = root_tag or str(elem.tag)
    except ET.ParseError as exc:
        raise ValueError(f"{what} file {path!r} is not well-formed XML ({exc}); pass {flag} a valid {valid}") from None
    except OSError as exc:
        raise ValueError(
            f"{what} file {path!r} cannot be read ({exc.strerror}); pass {flag} a readable {valid}"
        ) from None
    return root_tag


def read_program(net: str, ts_id: str) -> list[tuple[str, float]]:
    """The first static program of ``ts_id`` in ``net`` as ``(state, duration_s)`` phases."""
    for _, elem in ET.iterparse(net, events=("end",)):
        if elem.tag == "tlLogic" and elem.get("id") == ts_id:
            return [(ph.get("state", ""), float(ph.get("duration", "0"))) for ph in elem.findall("phase")]
    return []


def traffic_lights(net: str) -> list[str]:
    """Ids of the traffic lights defined in ``net`` (in file order, no duplicates)."""
    ids: list[str] = []
    for _, elem in ET.iterparse(net, events=("end",)):
        if elem.tag == "tlLogic" and elem.get("id") not in ids:
            ids.append(str(elem.get("id")))
        elif elem.tag in ("edge", "lane", "junction", "connection"):
            elem.clear()
    return ids


def check_scenario_files(config: SumoConfig) -> str:
    """Validate the net and route files; return the traffic light's id. ValueError on bad input."""
    tag = _xml_root_tag(config.net, "net", "--net", "SUMO network (.net.xml)")
    if tag != "net":
        raise ValueError(f"net file {config.net!r} has root <{tag}>, not <net>; pass --net a SUMO .net.xml file")
    if not config.route_files:
        raise ValueError("no route file given; pass --route a SUMO route file (.rou.xml)")
    for route in config.route_files:
        tag = _xml_root_tag(route, "route", "--route", "SUMO route file (.rou.xml)")
        if tag not in ("routes", "additional"):
            raise ValueError(f"route file {route!r} has root <{tag}>, not <routes>; pass --route a SUMO .rou.xml file")
    lights = traffic_lights(config.net)
    if len(lights) != 1:
        raise ValueError(
            f"net file {config.net!r} has {len(lights)} traffic lights ({', '.join(lights[:5]) or 'none'}); "
            "this backend controls exactly one signal"
        )
    return lights[0]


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


def trip_delay(tripinfo: str | Path) -> tuple[float, int]:
    """Average ``timeLoss + departDelay`` over every ``tripinfo`` row, and the number of rows.

    With ``--tripinfo-output.write-unfinished`` and ``write-undeparted`` SUMO writes a row for
    every vehicle that was due: arrived, still running (delay so far) and never inserted
    (departDelay = end - scheduled departure, timeLoss 0).
    """
    total, count = 0.0, 0
    for _, elem in ET.iterparse(str(tripinfo), events=("end",)):
        if elem.tag == "tripinfo":
            depart_delay = float(elem.get("departDelay", "0"))
            if depart_delay >= 0.0:  # a negative delay would be a vehicle not yet due: not counted
                total += float(elem.get("timeLoss", "0")) + depart_delay
                count += 1
            elem.clear()
    return (total / count if count else 0.0), count


def scenario_config(
    net: str = "",
    route: str = "",
    begin: int = -1,
    seconds: int = 0,
    episode_steps: int = 0,
    scenario_dir: str = "",
    scenario_seed: int = 0,
    demand_scale: float = 1.0,
    demand_per_episode: bool = False,
    **options: Any,
) -> SumoConfig:
    """A :class:`SumoConfig` for a net given by path, or for the project's own intersection.

    ``net`` empty: the 4-arm intersection generated (once) into ``scenario_dir`` (default
    :func:`sim_bridge.scenarios.default_cache_dir`) from ``scenario_seed``, episodes from
    1000 s for 2000 s. ``begin`` -1 and ``seconds`` 0 mean those defaults (begin 0 for a net
    given by path). ``episode_steps`` > 0 sets ``seconds = episode_steps * delta_time``.
    ``demand_scale`` multiplies the intersection's vehicles; ``demand_per_episode`` draws each
    episode's demand from its seed (both for the project's intersection only).
    ``options`` are the remaining :class:`SumoConfig` fields.
    """
    if bool(net) != bool(route):
        missing = "--route" if net else "--net"
        raise ValueError(f"a SUMO scenario by path needs both --net and --route; {missing} is missing")
    if begin < -1 or seconds < 0 or episode_steps < 0:
        raise ValueError(
            f"begin must be >= 0 (-1: default), seconds >= 0 (0: default); got begin {begin}, seconds {seconds}"
        )
    delta = int(options.get("delta_time", 5))
    if episode_steps and seconds and seconds != episode_steps * delta:
        raise ValueError(f"episode_steps {episode_steps} x delta_time {delta} s != seconds {seconds}; give one of them")
    if not net:
        from sim_bridge.scenarios.intersection import (
            EPISODE_BEGIN_S,
            EPISODE_SECONDS,
            IntersectionConfig,
            build_intersection,
        )

        if not (math.isfinite(demand_scale) and demand_scale > 0):
            raise ValueError(f"demand_scale must be > 0, got {demand_scale}")
        scenario = IntersectionConfig(seed=scenario_seed, vehicles=max(1, round(4000 * demand_scale)))
        files = build_intersection(scenario, scenario_dir or None)
        net, route = str(files.net), str(files.route)
        if demand_per_episode:
            options["route_per_episode"] = json.dumps({k: v for k, v in asdict(scenario).items() if k != "seed"})
        default_begin, default_seconds = EPISODE_BEGIN_S, EPISODE_SECONDS
    else:
        if demand_scale != 1.0 or demand_per_episode:
            raise ValueError(
                "demand_scale and demand_per_episode apply to the project's intersection only; "
                "for a net given by path, scale or vary its route file"
            )
        net = str(Path(net).expanduser().resolve())
        route = ",".join(str(Path(r.strip()).expanduser().resolve()) for r in route.split(",") if r.strip())
        default_begin, default_seconds = 0, 2000
    seconds = seconds or (episode_steps * delta if episode_steps else default_seconds)
    return SumoConfig(net=net, route=route, begin=default_begin if begin == -1 else begin, seconds=seconds, **options)


# --------------------------------------------------------------------------------------------
# Worker side (runs in the child process; imports sumo-rl there, never in the parent).


class _EpisodeSession:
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
        self.probed = False
        """:meth:`outcomes` ran: SUMO's tripinfo may then hold trips of the probes too."""

    def _count_second(self) -> None:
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
        self.lane_lengths = [float(self.env.sumo.lane.getLength(l)) for l in self.ts.lanes]
        self.departed = self.arrived = self.departed_total = self.arrived_total = 0
        return {
            "obs": self._observation(obs),
            "program": self._program(),
            "time": self.env.sim_step,
            "describe": self.describe(),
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
                features.traffic_features(self.env.sumo, ts.lanes, self.lane_lengths, cfg.detection_m),
            ]
        if cfg.action_mask:
            parts.append(self._feasible())
        if cfg.controller_obs:
            parts.append(self._controller_features())
        return np.concatenate(parts) if len(parts) > 1 else obs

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
            reward = features.level_reward(self.cfg.reward, self.env.sumo, self.ts.lanes)
        return {
            "obs": self._observation(obs),
            "reward": float(reward),
            "truncated": bool(truncated),
            "program": self._program(),
            "time": float(self.env.sim_step),
        }

    def step_metrics(self) -> dict[str, Any]:
        """The second part: the traffic metrics of the step just taken (and at the episode's end
        the trip delay, which needs SUMO closed). Computed after the first part was sent, while
        the parent publishes the observation and the agent decides."""
        metrics = self._metrics()
        if self._truncated:
            self.close()  # SUMO writes the tripinfo of unfinished/undeparted vehicles at close
            metrics["trip_delay"] = math.nan if self.probed else trip_delay(self.tripinfo)[0]
            try:
                os.unlink(self.tripinfo)
            except OSError:
                pass
        return {"metrics": metrics}

    def outcomes(self, actions: list[int]) -> list[dict[str, Any]]:
        """What each action would give from now: the reply of :meth:`step` for each, computed in a
        forked copy of this process (SUMO runs in-process with libsumo: the copy holds its whole
        state, random state included), so the episode itself is untouched. (SUMO's own
        saveState / loadState was tried first: each reload added vehicles, 348 -> 830 after 60.)"""
        if not self.cfg.use_libsumo:
            raise ValueError("outcomes() needs libsumo (SUMO in this process); TraCI runs it apart")
        out = []
        for a in actions:
            rfd, wfd = os.pipe()
            pid = os.fork()
            if pid == 0:  # the copy: one step, its reply down the pipe, then gone without cleanup
                code = 1
                try:
                    os.close(rfd)
                    reply = self.step(int(a))
                    data = json.dumps({**reply, "obs": np.asarray(reply["obs"]).tolist()}).encode()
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
                raise RuntimeError(f"the probe of action {a} failed (exit status {status})")
            out.append(json.loads(data))
        self.probed = True
        return out

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.env.close()


def _worker_main(conn: Connection, payload: dict[str, Any]) -> None:
    """Serve one episode over ``conn``; return on close, EOF or any error."""
    session: _EpisodeSession | None = None
    try:
        try:
            session = _EpisodeSession(SumoConfig(**payload["config"]), payload["tripinfo"])
        except BaseException as exc:  # report the load failure, then exit
            conn.send(("error", _one_line(exc)))
            return
        conn.send(("ready", None))
        while True:
            try:
                request = conn.recv()
            except EOFError:
                return
            if request[0] == "close":
                return
            try:
                if request[0] == "reset":
                    reply = session.reset(request[1], request[2] if len(request) > 2 else "")
                elif request[0] == "step":  # two replies: the observation first, then the metrics
                    conn.send(("ok", session.step(request[1])))
                    reply = session.step_metrics()
                elif request[0] == "outcomes":
                    reply = {"outcomes": session.outcomes(list(request[1]))}
                else:
                    raise ValueError(f"unknown request {request[0]!r}")
            except BaseException as exc:
                conn.send(("error", _one_line(exc)))
                return
            conn.send(("ok", reply))
    except (EOFError, BrokenPipeError, ConnectionResetError):
        return
    finally:
        if session is not None:
            try:
                session.close()
            except BaseException:
                pass


def _zygote_main(fd: int, use_libsumo: bool) -> None:
    """Import sumo-rl once, then fork one fresh worker per request (never simulating itself).

    A forked child starts from a process in which no simulation ever ran, which is what makes
    episodes repeat (measured: identical to a new interpreter), at ~10 ms instead of ~0.7 s.
    """
    from multiprocessing.reduction import recv_handle

    resolve_sumo_home()
    if use_libsumo:
        os.environ["LIBSUMO_AS_TRACI"] = "1"
    else:
        os.environ.pop("LIBSUMO_AS_TRACI", None)
    import sumo_rl  # noqa: F401  (needs SUMO_HOME; decides libsumo/TraCI at import)

    control = Connection(fd)
    finished: dict[int, int] = {}

    def reap() -> None:
        while True:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            finished[pid] = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)

    control.send(("ready", os.getpid()))
    while True:
        reap()
        try:
            if not control.poll(1.0):
                continue
            request = control.recv()
        except (EOFError, OSError):
            return
        if request[0] == "fork":
            child_fd = recv_handle(control)
            pid = os.fork()
            if pid == 0:  # the worker
                code = 0
                try:
                    control.close()
                    log = os.open(request[1]["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
                    os.dup2(log, 1)
                    os.dup2(log, 2)
                    os.close(log)
                    _worker_main(Connection(child_fd), request[1])
                except BaseException:
                    code = 1
                finally:
                    os._exit(code)
            os.close(child_fd)
            control.send(("forked", pid))
        elif request[0] == "status":
            pid, deadline = int(request[1]), float(request[2])
            waited = 0.0
            while pid not in finished and waited < deadline:
                time.sleep(0.05)
                waited += 0.05
                reap()
            control.send(("status", finished.pop(pid, None)))
        elif request[0] == "close":
            return


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return f"{type(exc).__name__}: {text}"


# --------------------------------------------------------------------------------------------
# Parent side.


def _child_env(cfg: SumoConfig) -> dict[str, str]:
    env = dict(os.environ)  # keeps LD_LIBRARY_PATH and the rest (ROS2_NOTES: pass os.environ on)
    env["SUMO_HOME"] = resolve_sumo_home()
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


class _Zygote:
    """The process that imports sumo-rl once and forks the per-episode workers."""

    def __init__(self, cfg: SumoConfig, work_dir: Path) -> None:
        self.log_path = work_dir / "zygote.log"
        parent_sock, child_sock = socket.socketpair()
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "sim_bridge.backends.sumo",
                    "--zygote",
                    str(child_sock.fileno()),
                    "libsumo" if cfg.use_libsumo else "traci",
                ],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                pass_fds=(child_sock.fileno(),),
                cwd=str(work_dir),
                env=_child_env(cfg),
            )
        child_sock.close()
        self.conn = Connection(parent_sock.detach())
        self.ready = False
        self.timeout_s = cfg.timeout_s

    def alive(self) -> bool:
        """True while the zygote runs."""
        return self.proc.poll() is None

    def _call(self, message: tuple[Any, ...], handle: int | None = None) -> Any:
        from multiprocessing.reduction import send_handle

        try:
            if not self.ready:
                if not self.conn.poll(self.timeout_s):
                    raise BackendError(f"the SUMO zygote did not start within {self.timeout_s:.0f} s")
                self.conn.recv()
                self.ready = True
            self.conn.send(message)
            if handle is not None:
                send_handle(self.conn, handle, self.proc.pid)
            if not self.conn.poll(self.timeout_s):
                raise BackendError(f"the SUMO zygote did not answer within {self.timeout_s:.0f} s")
            return self.conn.recv()[1]
        except (EOFError, OSError) as exc:
            tail = ""
            try:
                tail = " ".join(self.log_path.read_text(errors="replace").split()[-30:])
            except OSError:
                pass
            raise BackendError(f"the SUMO zygote died ({exc!r}): {tail}") from None

    def fork(self, payload: dict[str, Any]) -> tuple[int, Connection]:
        """A new worker process; returns its pid and the connection to it."""
        parent_sock, child_sock = socket.socketpair()
        try:
            pid = int(self._call(("fork", payload), child_sock.fileno()))
        finally:
            child_sock.close()
        return pid, Connection(parent_sock.detach())

    def status(self, pid: int, wait_s: float = 2.0) -> int | None:
        """Exit status of a finished worker (negative: killed by that signal); None if unknown."""
        try:
            return self._call(("status", pid, wait_s))
        except BackendError:
            return None

    def stop(self) -> None:
        """Ask the zygote to exit (kill it after 2 s)."""
        if self.proc.poll() is None:
            try:
                self.conn.send(("close",))
                self.proc.wait(timeout=2.0)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        self.conn.close()


class _Worker:
    """Handle on one worker process (one episode), forked by the zygote."""

    def __init__(self, cfg: SumoConfig, zygote: _Zygote, work_dir: Path, index: int) -> None:
        self.index = index
        self.zygote = zygote
        self.log_path = work_dir / f"worker-{index}.log"
        self.tripinfo = work_dir / f"tripinfo-{index}.xml"
        self.pid, self.conn = zygote.fork(
            {"config": asdict(cfg), "tripinfo": str(self.tripinfo), "log": str(self.log_path)}
        )
        self.ready = False
        self.gone = False

    def _log_errors(self) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        errors = [ln.strip() for ln in lines if ln.strip().startswith("Error:")]
        return " ".join(errors[:2])

    def receive(self, timeout_s: float, doing: str) -> Any:
        """The payload of the worker's next reply; BackendError on any failure."""
        try:
            if not self.conn.poll(timeout_s):
                self.kill()
                raise BackendError(f"SUMO worker (pid {self.pid}) did not answer {doing} within {timeout_s:.0f} s")
            kind, payload = self.conn.recv()
        except (EOFError, OSError):
            self.gone = True
            code = self.zygote.status(self.pid)
            how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
            detail = self._log_errors()
            raise BackendError(
                f"SUMO worker (pid {self.pid}) died {doing} ({how})" + (f": {detail}" if detail else "")
            ) from None
        if kind == "error":
            detail = self._log_errors()
            self.kill()
            extra = f" [{detail}]" if detail and detail not in payload else ""
            raise BackendError(f"SUMO failed {doing}: {payload}{extra}")
        return payload

    def wait_ready(self, timeout_s: float) -> None:
        """Block until the worker has loaded the net."""
        if not self.ready:
            self.receive(timeout_s, "while loading the scenario")
            self.ready = True

    def send(self, message: tuple[Any, ...], doing: str) -> None:
        """Send one request; BackendError when the worker is gone."""
        try:
            self.conn.send(message)
        except OSError as exc:
            self.gone = True
            raise BackendError(f"SUMO worker (pid {self.pid}) is gone {doing}: {exc}") from None

    def request(self, message: tuple[Any, ...], timeout_s: float, doing: str) -> Any:
        """Send one request and return the reply's payload; BackendError on any failure."""
        self.send(message, doing)
        return self.receive(timeout_s, doing)

    def kill(self) -> None:
        """Kill the process (it holds only one finished or broken episode)."""
        if not self.gone:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.gone = True

    def stop(self) -> None:
        """Ask the worker to exit (kill it if it has not within 2 s); remove its files."""
        if not self.gone:
            try:
                self.conn.send(("close",))
                if self.conn.poll(2.0):  # EOF once it has exited
                    self.conn.recv()
            except (EOFError, OSError):
                pass
            else:
                self.kill()
            self.gone = True
        self.conn.close()
        for path in (self.log_path, self.tripinfo):
            try:
                path.unlink()
            except OSError:
                pass


class SumoBackend:
    """A single SUMO traffic light behind the SimBackend protocol (see the module docstring)."""

    steps_out_of_process = True
    """SUMO runs in a worker process: waiting for it releases the GIL (run_stack gives the bridge
    its own thread then)."""

    def __init__(self, config: SumoConfig) -> None:
        resolve_sumo_home()
        self.config = config
        check_scenario_files(config)
        self._own_work_dir = not config.work_dir
        if config.work_dir:
            Path(config.work_dir).mkdir(parents=True, exist_ok=True)
        self._work_dir = Path(config.work_dir or tempfile.mkdtemp(prefix="cea-sumo-"))
        if self._own_work_dir:  # removed even if close() is never called
            weakref.finalize(self, shutil.rmtree, str(self._work_dir), True)
        self._next_index = 0
        self._zygote: _Zygote | None = None
        self._current: _Worker | None = None
        self._spare: _Worker | None = None
        self._done = True
        self._result_due = False  # start_step() ran, step_result() not yet
        self._metrics_due = False  # step_result() ran, finish_step() not yet
        self._time = float(config.begin)
        self._program = 0
        try:
            info = self._probe()
        except BaseException:
            self.close()
            raise
        self._info = info
        self._spec = self._build_spec(info)
        if config.prestart:
            self._spare = self._spawn()

    # -- construction -------------------------------------------------------------------------
    def _spawn(self) -> _Worker:
        if self._zygote is None or not self._zygote.alive():
            if self._zygote is not None:
                self._zygote.stop()
            self._zygote = _Zygote(self.config, self._work_dir)
        worker = _Worker(self.config, self._zygote, self._work_dir, self._next_index)
        self._next_index += 1
        return worker

    def _probe(self) -> dict[str, Any]:
        """Load the scenario once in a throw-away worker: catches what only SUMO can check."""
        worker = self._spawn()
        try:
            worker.wait_ready(self.config.timeout_s)
            reply = worker.request(("reset", 0), self.config.timeout_s, "loading the scenario")
        except BackendError as exc:
            raise ValueError(
                f"SUMO cannot load net {self.config.net!r} with route {self.config.route!r}: "
                f"{str(exc).split(': ', 1)[-1]}"
            ) from None
        finally:
            worker.stop()
        info = dict(reply["describe"])
        if len(self._labels(info)) != len(reply["obs"]):
            raise ValueError(
                f"unexpected observation size {len(reply['obs'])} from sumo-rl for net {self.config.net!r}"
            )
        return info

    def _labels(self, info: dict[str, Any]) -> list[str]:
        """The observation's labels, in order (see the module docstring and sumo_features)."""
        n, lanes, cfg = len(info["green_states"]), info["lanes"], self.config
        labels = [f"phase:{k}" for k in range(n)] + ["min_green"]
        if cfg.observation == "traffic":
            labels += ["elapsed"] + features.traffic_labels(lanes)
        else:
            labels += [f"density:{lane}" for lane in lanes] + [f"queue:{lane}" for lane in lanes]
        if cfg.action_mask:
            labels += [f"mask:{k}" for k in range(n)]
        if cfg.controller_obs:
            labels += ["ctl:elapsed", "ctl:program"]
            labels += [f"ctl:queue:{k}" for k in range(n)] + [f"ctl:pressure:{k}" for k in range(n)]
        return labels

    def _build_spec(self, info: dict[str, Any]) -> EnvSpec:
        n = len(info["green_states"])
        if n < 2:
            raise ValueError(
                f"traffic light {info['ts_id']!r} in {self.config.net!r} has {n} green phase(s); at least 2 are needed"
            )
        labels = self._labels(info)
        cfg = self.config
        mask = tuple(labels.index(f"mask:{k}") for k in range(n)) if cfg.action_mask else ()
        return EnvSpec(
            env="sumo",
            obs_labels=tuple(labels),
            action_kind="discrete",
            action_n=n,
            action_determined=tuple(range(n)),
            action_mask=mask,
            reward_name=cfg.reward,
            metric_names=METRIC_NAMES,
            episode_metrics=EPISODE_METRICS,
            decision_period_s=float(cfg.delta_time),
            extra={
                "namespace": info["ts_id"],
                "ts_id": info["ts_id"],
                "value_range": list(VALUE_RANGES.get(cfg.reward, (-100.0, 100.0))),
                "net": cfg.net,
                "route": cfg.route,
                "begin_s": cfg.begin,
                "seconds": cfg.seconds,
                "yellow_s": cfg.yellow_time,
                "min_green_s": cfg.min_green,
                "min_phase_s": cfg.yellow_time + cfg.sumo_rl_min_green,
                "observation": cfg.observation,
                "detection_m": cfg.detection_m,
                "demand": "per episode (seed = episode seed)" if cfg.route_per_episode else "the route file",
                "green_states": list(info["green_states"]),
                "program_slots_s": list(info["slots"]),
                "fallback": "the signal's own program (hold the green for its program slot, then the next)",
                "simulator": "libsumo" if cfg.use_libsumo else "traci",
            },
        )

    # -- protocol ------------------------------------------------------------------------------
    @property
    def spec(self) -> EnvSpec:
        """The traffic light's spec (constant)."""
        return self._spec

    @property
    def ts_id(self) -> str:
        """Id of the controlled traffic light (the entity's namespace)."""
        return str(self._info["ts_id"])

    @property
    def worker_pid(self) -> int | None:
        """Process id of the worker running the current episode (diagnostics, fault tests)."""
        return self._current.pid if self._current is not None else None

    def reset(self, seed: int) -> np.ndarray:
        """Start a new episode in a fresh worker process, SUMO seeded with ``seed``."""
        if self._current is not None:
            self._current.stop()
            self._current = None
        spare, self._spare = self._spare, None
        try:
            reply = self._start(spare, seed) if spare is not None else None
        except BackendError:  # the spare died while waiting (e.g. killed): use a new worker
            reply = None
        if reply is None:
            reply = self._start(self._spawn(), seed)

        if self.config.prestart:
            self._spare = self._spawn()
        self._done = False
        self._metrics_due = self._result_due = False
        self._time = float(reply["time"])
        self._program = int(reply["program"])
        return np.asarray(reply["obs"], dtype=np.float64)

    def _episode_route(self, seed: int) -> str:
        """With ``route_per_episode``: write this episode's demand (seeded ``seed``); else ''."""
        if not self.config.route_per_episode:
            return ""
        from sim_bridge.scenarios.intersection import IntersectionConfig, write_routes

        scenario = IntersectionConfig(**{**json.loads(self.config.route_per_episode), "seed": int(seed)})
        return str(write_routes(scenario, self._work_dir / f"route-{self._next_index}-{int(seed)}.rou.xml"))

    def _start(self, worker: _Worker, seed: int) -> dict[str, Any]:
        self._current = worker
        for old in self._work_dir.glob("route-*.rou.xml"):  # the previous episodes' demand
            old.unlink(missing_ok=True)
        route = self._episode_route(seed)
        try:
            worker.wait_ready(self.config.timeout_s)
            return worker.request(("reset", int(seed), route), self.config.timeout_s, "while resetting")
        except BackendError:
            worker.stop()
            self._current = None
            raise

    def step(self, action: np.ndarray) -> StepResult:
        """One decision: ``delta_time`` simulated seconds with green phase ``action[0]``."""
        if self._metrics_due:
            raise BackendError("finish_step() is due before step()")
        self.start_step(action)
        res = self.step_result()
        return replace(res, metrics=self.finish_step())

    def start_step(self, action: np.ndarray) -> None:
        """Send the action of the next decision to the worker (which reads it once it has sent the
        metrics of the step before); then :meth:`finish_step` if due, then :meth:`step_result`."""
        a = int(np.asarray(action).reshape(-1)[0])
        if not 0 <= a < self._spec.action_n:
            raise ValueError(f"action {a} is outside [0, {self._spec.action_n})")
        if self._current is None or self._done:
            raise BackendError("no episode is running (it ended or failed); call reset(seed)")
        if self._result_due:
            raise BackendError("step_result() was not called after the previous start_step()")
        try:
            self._current.send(("step", a), f"at t={self._time:.0f} s")
        except BackendError:
            self._lose_worker()
            raise
        self._result_due = True

    def step_result(self) -> StepResult:
        """Observation, reward and flags of the decision :meth:`start_step` began (no metrics)."""
        if not self._result_due or self._metrics_due:
            raise BackendError("step_result() needs a start_step() before it and no finish_step() due")
        self._result_due = False
        reply = self._receive_worker(f"at t={self._time:.0f} s")
        self._metrics_due = True
        self._time = float(reply["time"])
        self._program = int(reply["program"])
        truncated = bool(reply["truncated"])
        self._done = truncated
        obs = np.asarray(reply["obs"], dtype=np.float64)
        n = self._spec.action_n
        return StepResult(
            observation=obs,
            reward=float(reply["reward"]),
            terminated=False,
            truncated=truncated,
            # The green shown now (the phase one-hot leads the observation): the asked-for phase,
            # or the old one when sumo-rl held it because min green had not passed.
            executed_action=np.array([float(np.argmax(obs[:n]))]),
        )

    def finish_step(self) -> dict[str, float]:
        """The metrics of the decision whose result came last (at the episode's end with the trip
        delay); the worker of a finished episode is stopped here."""
        if not self._metrics_due:
            raise BackendError("finish_step() without a step_result() before it")
        self._metrics_due = False
        reply = self._receive_worker(f"at t={self._time:.0f} s (metrics)")
        if self._done and self._current is not None:
            self._current.stop()
            self._current = None
        return dict(reply["metrics"])

    def _receive_worker(self, doing: str) -> Any:
        if self._current is None:
            raise BackendError(f"the SUMO worker is gone {doing}")
        try:
            return self._current.receive(self.config.timeout_s, doing)
        except BackendError:
            self._lose_worker()
            raise

    def _lose_worker(self) -> None:
        self._done = True
        self._metrics_due = self._result_due = False
        if self._current is not None:
            self._current.stop()
            self._current = None

    def outcomes(self, actions: np.ndarray) -> list[StepResult]:
        """Ground truth for counterfactuals: the result each action would have from the current
        state, each simulated in a forked copy of the worker (libsumo only), so the episode goes on
        untouched. Between steps only. The episode's trip delay is then NaN (a probe may have
        written trips into SUMO's tripinfo)."""
        if self._current is None or self._done or self._result_due or self._metrics_due:
            raise BackendError("outcomes() needs a running episode between two steps")
        acts = [int(a) for a in np.asarray(actions).reshape(-1)]
        if any(not 0 <= a < self._spec.action_n for a in acts):
            raise ValueError(f"actions {acts} must lie in [0, {self._spec.action_n})")
        try:
            reply = self._current.request(
                ("outcomes", acts), self.config.timeout_s * max(1, len(acts)), f"probing at t={self._time:.0f} s"
            )
        except BackendError:
            self._lose_worker()
            raise
        n = self._spec.action_n
        results = []
        for r in reply["outcomes"]:
            obs = np.asarray(r["obs"], dtype=np.float64)
            results.append(
                StepResult(
                    observation=obs,
                    reward=float(r["reward"]),
                    terminated=False,
                    truncated=bool(r["truncated"]),
                    executed_action=np.array([float(np.argmax(obs[:n]))]),
                )
            )
        return results

    def fallback_action(self) -> np.ndarray:
        """The phase the signal's own program shows now (see the module docstring)."""
        return np.array([float(self._program)])

    def sim_time(self) -> float:
        """Simulated seconds since the episode began (SUMO's clock minus ``begin``)."""
        return self._time - self.config.begin

    def close(self) -> None:
        """Stop the workers and remove the temporary work folder. Safe to call twice."""
        for worker in (self._current, self._spare):
            if worker is not None:
                worker.stop()
        self._current = self._spare = None
        if self._zygote is not None:
            self._zygote.stop()
            self._zygote = None
        if self._own_work_dir and self._work_dir.exists():
            shutil.rmtree(self._work_dir, ignore_errors=True)


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--zygote":
        _zygote_main(int(sys.argv[2]), sys.argv[3] == "libsumo")
    else:
        sys.exit("usage: python -m sim_bridge.backends.sumo --zygote FD libsumo|traci (started by SumoBackend)")
