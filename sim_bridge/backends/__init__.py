"""Simulator backends behind :class:`SimBackend`, chosen by name. Heavy imports happen lazily."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sim_bridge.backends.base import BackendError, SimBackend, StepResult
from sim_bridge.backends.sumo_features import OBSERVATIONS, REWARDS

if TYPE_CHECKING:
    from sim_bridge.backends.sumo import SumoConfig


@dataclass(frozen=True)
class BackendOptions:
    """Options shared by all backends (each backend ignores what it does not use)."""

    episode_steps: int = 0
    """Decisions per episode; 0 keeps the env's own limit (fake: 20)."""
    fake_fail_at_step: int = 0
    """fake only: raise a simulator fault once at this step (tests)."""
    net: str = ""
    """sumo: network file (.net.xml, one traffic light); empty = the project's 4-arm intersection."""
    route: str = ""
    """sumo: route file(s) (.rou.xml, comma-separated); required with ``net``."""
    begin: int = -1
    """sumo: simulated second each episode starts at; -1 = default (1000 for the project's
    intersection, 0 for a net given by path)."""
    seconds: int = 0
    """sumo: simulated seconds per episode, a multiple of 5; 0 = 2000 (or episode_steps x 5)."""
    reward: str = "diff-waiting-time"
    """sumo: reward, one of diff-waiting-time, queue, pressure, average-speed (sumo-rl's), halting,
    wait (level rewards, see sim_bridge.backends.sumo_features)."""
    observation: str = "default"
    """sumo: observation, ``default`` (sumo-rl's) or ``traffic`` (time in phase; queue, approaching
    vehicles and wait per lane within detection_m)."""
    detection_m: float = 150.0
    """sumo: metres before the stop line the ``traffic`` observation sees."""
    action_mask: bool = False
    """sumo: declare which phases are feasible (``mask:<k>`` components, the spec's action_mask)."""
    min_phase: int = 0
    """sumo: minimum seconds a phase is shown, its yellow included (0 = yellow 2 + min green 5)."""
    max_green_s: int = 0
    """sumo, safety layer: longest green, yellow included (0 = none); then the phase that has waited
    longest is served, whatever the agent asks."""
    max_red_s: int = 0
    """sumo, safety layer: longest a phase may wait for its green (0 = none): no approach starves."""
    demand_scale: float = 1.0
    """sumo, the project's intersection: multiplies its 4000 vehicles (congested demand: > 1)."""
    demand_per_episode: bool = False
    """sumo, the project's intersection: each episode's demand is drawn from its seed (else one
    demand, ``scenario_seed``, for every episode)."""
    use_libsumo: bool = True
    """sumo: libsumo in the worker process (fast); False: a sumo subprocess over TraCI."""
    controller_obs: bool = False
    """sumo: append the classical controllers' features (ctl:*) to the observation; keep False
    for learning agents."""
    scenario_dir: str = ""
    """sumo: cache folder of generated scenarios; empty = ~/.cache/cea-ros/scenarios
    ($XDG_CACHE_HOME/cea-ros/scenarios)."""
    scenario_seed: int = 0
    """sumo: seed of the generated intersection's demand (the episode seed drives SUMO itself)."""

    def __post_init__(self) -> None:
        if self.episode_steps < 0:
            raise ValueError(f"episode_steps must be >= 0 (0 = the env's default), got {self.episode_steps}")
        if bool(self.net) != bool(self.route):
            raise ValueError("a SUMO scenario by path needs both net and route (--net F --route F)")
        if self.begin < -1:
            raise ValueError(f"begin must be >= 0 s (-1 = the scenario's default), got {self.begin}")
        if self.seconds < 0 or self.seconds % 5:
            raise ValueError(f"seconds must be a multiple of 5 s (0 = default 2000), got {self.seconds}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward {self.reward!r} is not one of {', '.join(REWARDS)}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation {self.observation!r} is not one of {', '.join(OBSERVATIONS)}")
        if not self.detection_m > 0:
            raise ValueError(f"detection_m must be > 0 m, got {self.detection_m}")
        if self.min_phase < 0:
            raise ValueError(f"min_phase must be >= 0 s (0 = yellow + min green), got {self.min_phase}")
        if self.max_green_s < 0 or self.max_red_s < 0:
            raise ValueError(
                f"max_green_s and max_red_s must be >= 0 s (0 = none), got {self.max_green_s}, {self.max_red_s}"
            )
        if not self.demand_scale > 0:
            raise ValueError(f"demand_scale must be > 0, got {self.demand_scale}")


def _fake(o: BackendOptions) -> SimBackend:
    from sim_bridge.backends.fake import FakeBackend

    return FakeBackend(episode_steps=o.episode_steps or 20, fail_at_step=o.fake_fail_at_step)


def _gym(name: str) -> Callable[[BackendOptions], SimBackend]:
    def make(o: BackendOptions) -> SimBackend:
        from sim_bridge.backends.gym import GymBackend

        return GymBackend(name, max_episode_steps=o.episode_steps)

    return make


def _sumo_config(o: BackendOptions) -> SumoConfig:
    """The SumoConfig these options describe (ValueError naming a bad one)."""
    from sim_bridge.backends.sumo import scenario_config

    return scenario_config(
        net=o.net,
        route=o.route,
        begin=o.begin,
        seconds=o.seconds,
        episode_steps=o.episode_steps,
        scenario_dir=o.scenario_dir,
        scenario_seed=o.scenario_seed,
        demand_scale=o.demand_scale,
        demand_per_episode=o.demand_per_episode,
        reward=o.reward,
        use_libsumo=o.use_libsumo,
        controller_obs=o.controller_obs,
        observation=o.observation,
        detection_m=float(o.detection_m),
        action_mask=o.action_mask,
        min_phase=o.min_phase,
        max_green_s=o.max_green_s,
        max_red_s=o.max_red_s,
    )


def _sumo(o: BackendOptions) -> SimBackend:
    from sim_bridge.backends.sumo import SumoBackend

    return SumoBackend(_sumo_config(o))


def _highway(o: BackendOptions) -> SimBackend:
    from sim_bridge.backends.highway import HighwayBackend

    return HighwayBackend(episode_steps=o.episode_steps)


BACKENDS: dict[str, Callable[[BackendOptions], SimBackend]] = {
    "fake": _fake,
    "cartpole": _gym("cartpole"),
    "pendulum": _gym("pendulum"),
    "lunar": _gym("lunar"),
    "sumo": _sumo,
    "highway": _highway,
}
"""Env name -> factory. The names are the valid values of ``--env``."""

ENV_NAMES: tuple[str, ...] = tuple(BACKENDS)

DEFAULT_NS: dict[str, str] = {
    "fake": "fake",
    "cartpole": "cartpole",
    "pendulum": "pendulum",
    "lunar": "lunar",
    "sumo": "center",  # the project's intersection; a net by path: its light's id, spec.extra["ts_id"]
    "highway": "ego",
}
"""Env name -> the namespace its entity gets when none is given (``/<ns>/observation`` ...)."""


def check_backend(env: str, options: BackendOptions | None = None) -> None:
    """Validate ``env`` and its options cheaply, without starting a simulator (ValueError, one line).

    For sumo this checks the scenario files (generating the project's intersection if needed).
    """
    if env not in BACKENDS:
        raise ValueError(f"unknown env {env!r}; valid: {', '.join(ENV_NAMES)}")
    o = options or BackendOptions()
    if env == "sumo":
        from sim_bridge.backends.sumo import check_scenario_files

        cfg = _sumo_config(o)
        check_scenario_files(cfg)
        cfg.safety_rules(n_phases=2)  # the rules a signal of two phases could keep (more: when it starts)


def make_backend(env: str, options: BackendOptions | None = None) -> SimBackend:
    """Create the backend for ``env``; raises ValueError listing the valid names."""
    if env not in BACKENDS:
        raise ValueError(f"unknown env {env!r}; valid: {', '.join(ENV_NAMES)}")
    return BACKENDS[env](options or BackendOptions())


__all__ = [
    "BACKENDS",
    "DEFAULT_NS",
    "ENV_NAMES",
    "BackendError",
    "BackendOptions",
    "SimBackend",
    "StepResult",
    "check_backend",
    "make_backend",
]
