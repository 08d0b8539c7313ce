"""A signal's spec from what its worker describes (``SignalView.describe``): one signal or each of a network's."""

from __future__ import annotations

from typing import Any

from msgs_py.spec import EnvSpec
from sim_bridge.backends import sumo_features as features
from sim_bridge.backends.sumo.config import EPISODE_METRICS, METRIC_NAMES, VALUE_RANGES, SumoConfig


def signal_labels(cfg: SumoConfig, info: dict[str, Any]) -> list[str]:
    """The observation's labels, in order (see docs/sumo_task.md and sumo_features)."""
    n, lanes = len(info["green_states"]), info["lanes"]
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


def signal_spec(cfg: SumoConfig, info: dict[str, Any], namespace: str = "", **extra: Any) -> EnvSpec:
    """The spec of the signal ``info`` describes; its namespace (default: its id) and ``extra``
    (a network's: neighbours, ...) go into ``spec.extra``. ValueError for a signal with fewer
    than two green phases (nothing to control)."""
    n = len(info["green_states"])
    if n < 2:
        raise ValueError(
            f"traffic light {info['ts_id']!r} in {cfg.net!r} has {n} green phase(s); at least 2 are needed"
        )
    labels = signal_labels(cfg, info)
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
            "namespace": namespace or info["ts_id"],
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
            "detection": cfg.detection,
            "upstream_lanes": int(info.get("upstream_lanes", 0)),
            "demand": "per episode (seed = episode seed)" if cfg.route_per_episode else "the route file",
            "green_states": list(info["green_states"]),
            "program_slots_s": list(info["slots"]),
            "fallback": "the signal's own program (hold the green for its program slot, then the next)",
            "simulator": "libsumo" if cfg.use_libsumo else "traci",
            **extra,
        },
    )
