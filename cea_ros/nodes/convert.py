"""Conversions between the contract (msgs_py) and the core's own types. No rclpy."""

from __future__ import annotations

from typing import Any

from cea_ros.core.spaces import SpaceSpec
from msgs_py.spec import EnvSpec


def space_from_spec(spec: EnvSpec) -> SpaceSpec:
    """The core's space description of a contract spec."""
    return SpaceSpec(
        obs_size=spec.obs_size,
        action_kind=spec.action_kind,
        action_n=spec.action_n,
        action_low=spec.action_low,
        action_high=spec.action_high,
        action_determined=spec.action_determined,
        action_mask=spec.action_mask,
        obs_labels=spec.obs_labels,
    )


AUTO_ALGO = {"discrete": "rdqn", "box": "ddpg"}
"""What ``--algo auto`` (the default) means for each action kind: CEA's backbone, without CEA.
CEA has not beaten its backbone on any task measured with new traffic every episode (Highway,
Pendulum, Lunar lander, SUMO; docs/results.md); ``--algo rdqn-cea`` / ``ddpg-cea`` run it."""
AUTO_WHY = "CEA has not beaten its backbone with new traffic every episode on any task measured (docs/results.md)"
"""The one line that says why ``auto`` runs no CEA."""


def resolve_algo(algo: str, spec: EnvSpec) -> str:
    """``auto`` -> the backbone for the spec's action kind (:data:`AUTO_ALGO`); any other name unchanged."""
    return AUTO_ALGO[spec.action_kind] if algo == "auto" else algo


def spec_overrides(algo: str, spec: EnvSpec) -> dict[str, Any]:
    """Config overrides an env asks for through its spec (``extra["value_range"]``: the span of
    discounted returns, which sets Rainbow's C51 support ``v_min``/``v_max``)."""
    vr = spec.extra.get("value_range")
    if algo.startswith("rdqn") and isinstance(vr, (list, tuple)) and len(vr) == 2:
        return {"v_min": float(vr[0]), "v_max": float(vr[1])}
    return {}
