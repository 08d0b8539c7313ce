"""Conversions between the contract (msgs_py) and the core's own types. No rclpy."""

from __future__ import annotations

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
        obs_labels=spec.obs_labels,
    )
