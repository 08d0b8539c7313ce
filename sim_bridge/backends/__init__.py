"""Simulator backends behind :class:`SimBackend`, chosen by name. Heavy imports happen lazily."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, cast

from sim_bridge.backends.base import BackendError, NetworkBackend, SimBackend, StepResult
from sim_bridge.backends.options import (
    OPTIONS,
    FakeOptions,
    GymOptions,
    HighwayOptions,
    Options,
    SumoOptions,
    options_class,
    options_for,
)
from sim_bridge.backends.sumo_features import DETECTIONS, OBSERVATIONS, REWARDS

if TYPE_CHECKING:
    from sim_bridge.backends.sumo import SumoConfig


def _fake(o: Any) -> SimBackend:
    from sim_bridge.backends.fake import FakeBackend

    f = cast(FakeOptions, o)
    return FakeBackend(episode_steps=f.episode_steps, fail_at_step=f.fail_at_step)


def _gym(name: str) -> Callable[[Any], SimBackend]:
    def make(o: Any) -> SimBackend:
        from sim_bridge.backends.gym import GymBackend

        return GymBackend(name, max_episode_steps=cast(GymOptions, o).episode_steps)

    return make


def _sumo_config(o: SumoOptions) -> SumoConfig:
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
        scenario=o.scenario,
        **{**o.task_fields(), "detection_m": float(o.detection_m)},
        min_phase=o.min_phase or 0,  # SumoConfig: 0 = yellow + min green, no limit
        max_green_s=o.max_green_s or 0,
        max_red_s=o.max_red_s or 0,
    )


def _sumo(o: Any) -> SimBackend:
    from sim_bridge.backends.sumo import SumoBackend

    if cast(SumoOptions, o).signals != "one":
        raise ValueError("signals 'all' makes a network of entities: make_network_backend builds it")
    return SumoBackend(_sumo_config(cast(SumoOptions, o)))


def _highway(o: Any) -> SimBackend:
    from sim_bridge.backends.highway import HighwayBackend

    return HighwayBackend(episode_steps=cast(HighwayOptions, o).episode_steps)


BACKENDS: dict[str, Callable[[Any], SimBackend]] = {
    "fake": _fake,
    "cartpole": _gym("cartpole"),
    "pendulum": _gym("pendulum"),
    "lunar": _gym("lunar"),
    "sumo": _sumo,
    "highway": _highway,
}
"""Env name -> factory (taking that env's options, :data:`OPTIONS`). The names are the valid values
of ``--env``."""
assert set(BACKENDS) == set(OPTIONS), "every backend has its options class"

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


def check_backend(env: str, options: Options | dict[str, Any] | None = None) -> None:
    """Validate ``env`` and its options cheaply, without starting a simulator (ValueError, one line).

    For sumo this checks the scenario files (generating the project's intersection if needed).
    """
    if env not in BACKENDS:
        raise ValueError(f"unknown env {env!r}; valid: {', '.join(ENV_NAMES)}")
    o = options_for(env, options)
    if isinstance(o, SumoOptions):
        from sim_bridge.backends.sumo import check_scenario_files

        cfg = _sumo_config(o)
        check_scenario_files(cfg)
        cfg.safety_rules(n_phases=2)  # the rules a signal of two phases could keep (more: when it starts)


def make_backend(env: str, options: Options | dict[str, Any] | None = None) -> SimBackend:
    """Create the backend for ``env`` from its options (an instance, overrides or None); raises
    ValueError listing the valid names."""
    if env not in BACKENDS:
        raise ValueError(f"unknown env {env!r}; valid: {', '.join(ENV_NAMES)}")
    return BACKENDS[env](options_for(env, options))


def make_network_backend(env: str, options: Options | dict[str, Any] | None = None) -> NetworkBackend:
    """The network backend of ``env`` (sumo with ``signals`` ``all``: every signal of its net);
    ValueError, one line, for an env or options that make no network."""
    o = options_for(env, options)
    if not isinstance(o, SumoOptions) or o.signals != "all":
        raise ValueError(f"a network needs --env sumo with --signals all (every signal of the net), not --env {env}")
    from sim_bridge.backends.sumo.network import SumoNetworkBackend

    return SumoNetworkBackend(_sumo_config(o))


__all__ = [
    "BACKENDS",
    "DEFAULT_NS",
    "ENV_NAMES",
    "DETECTIONS",
    "OBSERVATIONS",
    "OPTIONS",
    "REWARDS",
    "BackendError",
    "FakeOptions",
    "GymOptions",
    "HighwayOptions",
    "NetworkBackend",
    "Options",
    "SumoOptions",
    "SimBackend",
    "StepResult",
    "check_backend",
    "make_backend",
    "make_network_backend",
    "options_class",
    "options_for",
]
