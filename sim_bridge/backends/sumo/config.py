"""The SUMO task's configuration: SumoConfig, its defaults and the scenario by path or the project's intersection."""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from sim_bridge.backends import sumo_features as features
from sim_bridge.backends.options import SumoTask
from sim_bridge.safety import SafetyConfig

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
    "switches_per_hour",
    "longest_green_s",
)
"""Per-step traffic metrics, in the order of every reward message. The last two are the episode's
so far, from the green shown after each decision (``program.GreenClock``): a learner that holds
one green for a whole episode shows 0 switches and a longest green as long as the episode."""

EPISODE_METRICS = ("departed_total", "arrived_total", "trip_delay", "switches_per_hour", "longest_green_s")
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
    except ImportError as exc:
        current = os.environ.get("SUMO_HOME", "")
        if current and (Path(current) / "bin").is_dir():
            return current
        # the import's own words too: once, with the wheel installed, this fired for a reason unknown
        raise RuntimeError(
            f"SUMO is not installed ({type(exc).__name__}: {exc}): pip install eclipse-sumo libsumo sumo-rl"
        ) from None
    os.environ["SUMO_HOME"] = str(sumo.SUMO_HOME)
    return os.environ["SUMO_HOME"]


@dataclass(frozen=True, kw_only=True)
class SumoConfig(SumoTask):
    """One SUMO scenario, resolved (its files, start and length known), and how it is controlled:
    what the workers run. The learner's side (reward, observation, ...) is :class:`SumoTask`'s,
    shared with the request, :class:`~sim_bridge.backends.options.SumoOptions`."""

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
    max_green_s: int = 0
    """Safety layer: longest green, yellow included (0: none); then the longest-waiting phase is served."""
    max_red_s: int = 0
    """Safety layer: longest a phase may wait for its green (0: none)."""
    route_per_episode: str = ""
    """JSON of an :class:`~sim_bridge.scenarios.intersection.IntersectionConfig`: each episode gets
    its own demand, generated with the episode's seed (empty: the ``route`` file every episode)."""
    sumo_warnings: bool = False
    """Let SUMO print its warnings (into the worker log)."""
    work_dir: str = ""
    """Folder for the workers' tripinfo files and logs; empty: a temporary folder removed at close."""
    timeout_s: float = 60.0
    """Seconds to wait for the worker to load, reset or step before declaring it hung."""
    prestart: bool = True
    """Start the next episode's worker while the current episode runs (hides its start-up)."""

    def __post_init__(self) -> None:
        super().__post_init__()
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

    def safety_rules(self, n_phases: int) -> SafetyConfig | None:
        """The safety layer's rules for a signal of ``n_phases`` green phases (None without
        max_green_s and max_red_s); ValueError when they cannot be kept."""
        if not (self.max_green_s or self.max_red_s):
            return None
        return SafetyConfig(
            min_green_s=float(self.sumo_rl_min_green),
            max_green_s=float(self.max_green_s),
            max_red_s=float(self.max_red_s),
            yellow_s=float(self.yellow_time),
            decision_s=float(self.delta_time),
            n_phases=n_phases,
        )

    @property
    def sumo_rl_min_green(self) -> int:
        """The ``min_green`` handed to sumo-rl: it accepts a change once yellow + that have passed."""
        return max(self.min_green, self.min_phase - self.yellow_time)


def scenario_config(
    net: str = "",
    route: str = "",
    begin: int | None = None,
    seconds: int | None = None,
    episode_steps: int | None = None,
    scenario_dir: str = "",
    scenario_seed: int = 0,
    demand_scale: float = 1.0,
    demand_per_episode: bool = False,
    scenario: str = "project",
    **options: Any,
) -> SumoConfig:
    """A :class:`SumoConfig` for a net given by path, or for the project's own intersection.

    ``net`` empty: the 4-arm intersection generated (once) into ``scenario_dir`` (default
    :func:`sim_bridge.scenarios.default_cache_dir`) from ``scenario_seed``, episodes from
    1000 s for 2000 s. ``begin`` and ``seconds`` None mean those defaults (begin 0 for a net
    given by path). ``episode_steps`` sets ``seconds = episode_steps * delta_time``.
    ``demand_scale`` multiplies the intersection's vehicles; ``demand_per_episode`` draws each
    episode's demand from its seed; ``scenario`` picks the intersection's variant (``SCENARIOS``:
    ``project`` or ``paper``); all three for the project's intersection only.
    ``options`` are the remaining :class:`SumoConfig` fields.
    """
    if bool(net) != bool(route):
        missing = "--route" if net else "--net"
        raise ValueError(f"a SUMO scenario by path needs both --net and --route; {missing} is missing")
    if (begin is not None and begin < 0) or (seconds is not None and seconds < 1):
        raise ValueError(
            f"begin must be >= 0 and seconds >= 1 (leave either out: the scenario's own); got {begin}, {seconds}"
        )
    if episode_steps is not None and episode_steps < 1:
        raise ValueError(f"episode_steps must be >= 1 (leave it out: seconds / delta_time), got {episode_steps}")
    delta = int(options.get("delta_time", 5))
    if episode_steps and seconds and seconds != episode_steps * delta:
        raise ValueError(f"episode_steps {episode_steps} x delta_time {delta} s != seconds {seconds}; give one of them")
    if not net:
        from sim_bridge.scenarios.intersection import (
            EPISODE_BEGIN_S,
            EPISODE_SECONDS,
            SCENARIOS,
            IntersectionConfig,
            build_intersection,
        )

        if not (math.isfinite(demand_scale) and demand_scale > 0):
            raise ValueError(f"demand_scale must be > 0, got {demand_scale}")
        if scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {', '.join(SCENARIOS)}, got {scenario!r}")
        variant: dict[str, Any] = dict(SCENARIOS[scenario])
        built = IntersectionConfig(seed=scenario_seed, vehicles=max(1, round(4000 * demand_scale)), **variant)
        files = build_intersection(built, scenario_dir or None)
        net, route = str(files.net), str(files.route)
        if demand_per_episode:
            options["route_per_episode"] = json.dumps({k: v for k, v in asdict(built).items() if k != "seed"})
        default_begin, default_seconds = EPISODE_BEGIN_S, EPISODE_SECONDS
    else:
        if demand_scale != 1.0 or demand_per_episode or scenario != "project":
            raise ValueError(
                "demand_scale, demand_per_episode and scenario apply to the project's intersection only; "
                "for a net given by path, scale or vary its route file"
            )
        net = str(Path(net).expanduser().resolve())
        route = ",".join(str(Path(r.strip()).expanduser().resolve()) for r in route.split(",") if r.strip())
        default_begin, default_seconds = 0, 2000
    if seconds is None:
        seconds = episode_steps * delta if episode_steps else default_seconds
    begin = default_begin if begin is None else begin
    return SumoConfig(net=net, route=route, begin=begin, seconds=seconds, **options)
