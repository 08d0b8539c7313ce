"""Each backend's options, one frozen dataclass per backend: the bridge's ROS parameters for it.

A field whose default is ``None`` means "the scenario's own" (its docstring says what that is); as a
ROS parameter it is declared typed but unset, so ``ros2 param get`` shows it as not set.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from sim_bridge.backends.sumo_features import DETECTIONS, OBSERVATIONS, REWARDS

SIGNALS = ("one", "all")
"""Which signals of a SUMO net the bridge controls: ``one`` (a net with exactly one traffic light;
its entity is the bridge's namespace) or ``all`` (every traffic light of the net, each in its own
namespace: a network)."""

HIGHWAY_DURATION = 100
"""Decisions per highway episode in the paper's configuration (``duration``)."""


def _at_least(name: str, value: int | float | None, low: float, unit: str, unset: str) -> None:
    if value is not None and not value >= low:
        raise ValueError(f"{name} must be >= {low:g}{unit} (leave it out for {unset}), got {value}")


@dataclass(frozen=True)
class FakeOptions:
    """The fake backend (a stand-in for tests)."""

    episode_steps: int = 20
    """Decisions per episode."""
    fail_at_step: int | None = None
    """Raise a simulator fault once at this step (tests); None: never."""

    def __post_init__(self) -> None:
        _at_least("episode_steps", self.episode_steps, 1, "", "20")
        _at_least("fail_at_step", self.fail_at_step, 1, "", "never")


@dataclass(frozen=True)
class GymOptions:
    """A gymnasium task (cartpole, pendulum, lunar)."""

    episode_steps: int | None = None
    """Decisions per episode; None: the env's own limit (cartpole 500, pendulum 200, lunar 1000)."""

    def __post_init__(self) -> None:
        _at_least("episode_steps", self.episode_steps, 1, "", "the env's own limit")


@dataclass(frozen=True)
class HighwayOptions:
    """highway-env's highway-fast-v0 in the paper's configuration."""

    episode_steps: int = HIGHWAY_DURATION
    """Decisions per episode (the paper's duration: 100, one decision a second)."""

    def __post_init__(self) -> None:
        _at_least("episode_steps", self.episode_steps, 1, "", f"{HIGHWAY_DURATION}")


@dataclass(frozen=True)
class SumoTask:
    """What a SUMO learner sees, is rewarded for and may ask: the fields the request
    (:class:`SumoOptions`) and the resolved scenario (``sim_bridge.backends.sumo.SumoConfig``)
    share, described and checked once."""

    reward: str = "diff-waiting-time"
    """Reward, one of diff-waiting-time, queue, pressure, average-speed (sumo-rl's), halting, wait,
    delay (level rewards, see sim_bridge.backends.sumo_features)."""
    observation: str = "default"
    """Observation, ``default`` (sumo-rl's) or ``traffic`` (time in phase; queue, approaching
    vehicles and wait per lane within detection_m)."""
    detection_m: float = 150.0
    """Metres before the stop line the ``traffic`` observation sees."""
    detection: str = "upstream"
    """What a detector covers: ``upstream`` (the incoming lane and the lanes leading into it, up to
    detection_m; also what the level rewards count) or ``lane`` (the incoming lane alone)."""
    action_mask: bool = False
    """Declare which phases are feasible (``mask:<k>`` components, named in the spec's action mask):
    agents then never ask for a change the minimum phase refuses."""
    controller_obs: bool = False
    """Append the classical controllers' features (ctl:*) to the observation; keep False for
    learning agents."""
    use_libsumo: bool = True
    """libsumo in the worker process (fast); False: a sumo subprocess over TraCI."""
    signals: str = "one"
    """``one`` (the net's only traffic light) or ``all`` (every traffic light: a network, one
    namespace per signal)."""

    def __post_init__(self) -> None:
        if self.signals not in SIGNALS:
            raise ValueError(f"signals {self.signals!r} is not one of {', '.join(SIGNALS)}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward {self.reward!r} is not one of {', '.join(REWARDS)}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation {self.observation!r} is not one of {', '.join(OBSERVATIONS)}")
        if not (
            isinstance(self.detection_m, (int, float)) and math.isfinite(self.detection_m) and self.detection_m > 0
        ):
            raise ValueError(f"detection_m must be > 0 m, got {self.detection_m!r}")
        if self.detection not in DETECTIONS:
            raise ValueError(f"detection {self.detection!r} is not one of {', '.join(DETECTIONS)}")
        for name in ("action_mask", "controller_obs", "use_libsumo"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")

    def task_fields(self) -> dict[str, Any]:
        """The shared fields' values (to build the other form from this one)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(SumoTask)}


@dataclass(frozen=True)
class SumoOptions(SumoTask):
    """A SUMO scenario (the project's intersection, or a net by path) and how it is controlled: the
    request, where None means the scenario's own (the bridge's parameters, the flags, the presets)."""

    episode_steps: int | None = None
    """Decisions per episode (5 s each); None: seconds / 5."""
    net: str = ""
    """Network file (.net.xml, one traffic light); empty = the project's 4-arm intersection."""
    route: str = ""
    """Route file(s) (.rou.xml, comma-separated); required with ``net``."""
    begin: int | None = None
    """Simulated second each episode starts at; None: 1000 for the project's intersection, 0 for a
    net given by path."""
    seconds: int | None = None
    """Simulated seconds per episode, a multiple of 5; None: episode_steps x 5, else 2000."""
    min_phase: int | None = None
    """Minimum seconds a phase is shown, its yellow included; None: yellow 2 + min green 5."""
    max_green_s: int | None = None
    """Safety layer: longest green, yellow included (None: no limit); then the phase that has
    waited longest is served, whatever the agent asks."""
    max_red_s: int | None = None
    """Safety layer: longest a phase may wait for its green (None: no limit): no approach starves."""
    demand_scale: float = 1.0
    """The project's intersection: multiplies its 4000 vehicles (congested demand: > 1)."""
    demand_per_episode: bool = False
    """The project's intersection: each episode's demand is drawn from its seed (else one demand,
    ``scenario_seed``, for every episode)."""
    scenario_dir: str = ""
    """Cache folder of generated scenarios; empty = ~/.cache/cea-ros/scenarios
    ($XDG_CACHE_HOME/cea-ros/scenarios)."""
    scenario_seed: int = 0
    """Seed of the generated intersection's demand (the episode seed drives SUMO itself)."""
    scenario: str = "project"
    """The generated intersection's variant: ``project`` (ours) or ``paper`` (the CEA authors'
    congested one: slow vehicles, random lanes, a 100 s program; sim_bridge/scenarios)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        from sim_bridge.scenarios.intersection import SCENARIOS

        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {', '.join(SCENARIOS)}, got {self.scenario!r}")
        _at_least("episode_steps", self.episode_steps, 1, "", "seconds / 5")
        if bool(self.net) != bool(self.route):
            raise ValueError("a SUMO scenario by path needs both net and route (--net F --route F)")
        _at_least("begin", self.begin, 0, " s", "the scenario's start")
        if self.seconds is not None and (self.seconds < 5 or self.seconds % 5):
            raise ValueError(f"seconds must be a positive multiple of 5 s (leave it out for 2000), got {self.seconds}")
        _at_least("min_phase", self.min_phase, 1, " s", "yellow + min green")
        _at_least("max_green_s", self.max_green_s, 1, " s", "no limit")
        _at_least("max_red_s", self.max_red_s, 1, " s", "no limit")
        if not self.demand_scale > 0:
            raise ValueError(f"demand_scale must be > 0, got {self.demand_scale}")


Options = FakeOptions | GymOptions | HighwayOptions | SumoOptions
"""Any backend's options."""

OPTIONS: dict[str, type[Options]] = {
    "fake": FakeOptions,
    "cartpole": GymOptions,
    "pendulum": GymOptions,
    "lunar": GymOptions,
    "sumo": SumoOptions,
    "highway": HighwayOptions,
}
"""Env name -> its options class."""


def options_class(env: str) -> type[Options]:
    """The options dataclass of ``env`` (ValueError listing the valid names)."""
    if env not in OPTIONS:
        raise ValueError(f"unknown env {env!r}; valid: {', '.join(OPTIONS)}")
    return OPTIONS[env]


def options_for(env: str, options: Options | dict[str, Any] | None = None) -> Options:
    """``env``'s options from an instance, a dict of overrides or None (its defaults).

    ValueError, one line, for an option ``env`` does not take (naming those it takes) or a bad value.
    """
    cls = options_class(env)
    if options is None:
        return cls()
    if isinstance(options, dict):
        valid = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(options) - set(valid))
        if unknown:
            raise ValueError(f"--env {env} takes no option {unknown[0]!r}; its options: {', '.join(valid)}")
        return cls(**{k: v for k, v in options.items() if v is not None})
    if not isinstance(options, cls):
        raise ValueError(f"--env {env} takes {cls.__name__}, got {type(options).__name__}")
    return options
