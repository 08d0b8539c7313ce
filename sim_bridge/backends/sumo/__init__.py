"""SUMO traffic-signal control through sumo-rl, one fresh SUMO worker process per episode.

:class:`SumoBackend` forks each episode's worker from a zygote process that imported sumo-rl once
(libsumo, or TraCI); the fallback is the signal's own program. How it works, what it observes and
measures, and why: docs/sumo_task.md ("How the backend runs SUMO").

Modules: ``config`` (SumoConfig, scenario_config, the reward and metric names), ``scenario`` (the
scenario files: XML checks, the signal's program, tripinfo), ``program`` (the program on the
decision grid), ``signal`` (one signal inside the worker), ``session`` (one episode inside the
worker), ``worker`` (the zygote and worker processes), ``processes`` (what the backends share),
``spec`` (a signal's spec), ``backend`` (SumoBackend: one signal), ``network`` (SumoNetworkBackend:
every signal of a net, one namespace each).
"""

from sim_bridge.backends.sumo.backend import SumoBackend
from sim_bridge.backends.sumo.config import (
    CONTROLLER_LABELS,
    EPISODE_METRICS,
    HALTING_SPEED,
    METRIC_NAMES,
    REWARDS,
    SUMO_RL_REWARDS,
    VALUE_RANGES,
    SumoConfig,
    resolve_sumo_home,
    scenario_config,
)
from sim_bridge.backends.sumo.network import SumoNetworkBackend, neighbours, signal_namespaces
from sim_bridge.backends.sumo.program import is_green, program_action, program_slots
from sim_bridge.backends.sumo.scenario import check_scenario_files, read_program, traffic_lights, trip_delay
from sim_bridge.backends.sumo.session import ROLLOUT_COSTS

__all__ = [
    "CONTROLLER_LABELS",
    "EPISODE_METRICS",
    "HALTING_SPEED",
    "METRIC_NAMES",
    "REWARDS",
    "ROLLOUT_COSTS",
    "SUMO_RL_REWARDS",
    "VALUE_RANGES",
    "SumoBackend",
    "SumoConfig",
    "SumoNetworkBackend",
    "check_scenario_files",
    "is_green",
    "neighbours",
    "program_action",
    "program_slots",
    "read_program",
    "resolve_sumo_home",
    "scenario_config",
    "signal_namespaces",
    "traffic_lights",
    "trip_delay",
]
