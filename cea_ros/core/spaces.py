"""The core's own description of observation and action spaces (no ROS types)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SpaceSpec:
    """Observation and action spaces an agent is built for."""

    obs_size: int
    """Number of observation components."""
    action_kind: str
    """``discrete`` or ``box``."""
    action_n: int = 0
    """Number of discrete actions (``discrete`` only)."""
    action_low: tuple[float, ...] = ()
    """Lower bounds of a box action."""
    action_high: tuple[float, ...] = ()
    """Upper bounds of a box action."""
    action_determined: tuple[int, ...] = ()
    """Observation indices that follow from the action by construction (e.g. SUMO's phase one-hot)."""
    obs_labels: tuple[str, ...] = ()
    """Optional label per observation component (empty, or exactly ``obs_size`` labels)."""
    action_mask: tuple[int, ...] = ()
    """Discrete only: ``action_n`` observation indices, 1.0 where that action is feasible in the
    observed state (empty = always feasible)."""

    def __post_init__(self) -> None:
        if self.obs_size < 1:
            raise ValueError(f"obs_size must be >= 1, got {self.obs_size}")
        if self.obs_labels and len(self.obs_labels) != self.obs_size:
            raise ValueError(f"{len(self.obs_labels)} obs_labels for obs_size {self.obs_size}")
        if self.action_kind == "discrete":
            if self.action_n < 1:
                raise ValueError(f"discrete action_n must be >= 1, got {self.action_n}")
        elif self.action_kind == "box":
            if not self.action_low or len(self.action_low) != len(self.action_high):
                raise ValueError("box action_low and action_high must be non-empty and of equal length")
            if any(lo >= hi for lo, hi in zip(self.action_low, self.action_high)):
                raise ValueError("box bounds need low < high in every dimension")
        else:
            raise ValueError(f"action_kind must be 'discrete' or 'box', got {self.action_kind!r}")
        if self.action_mask and (
            self.action_kind != "discrete"
            or len(self.action_mask) != self.action_n
            or not all(0 <= i < self.obs_size for i in self.action_mask)
        ):
            raise ValueError(
                f"action_mask must hold one observation index in [0, {self.obs_size}) per discrete action, "
                f"got {self.action_mask}"
            )

    @property
    def discrete(self) -> bool:
        """True for a discrete action space."""
        return self.action_kind == "discrete"

    @property
    def action_size(self) -> int:
        """Floats per stored action: 1 for discrete (the index), the box dimension otherwise."""
        return 1 if self.discrete else len(self.action_low)

    def feasible(self, obs: np.ndarray) -> np.ndarray:
        """Boolean ``(..., action_n)`` mask of the actions feasible in ``obs`` (``(..., obs_size)``).

        All True without an ``action_mask``; a state that marks no action feasible is treated as
        all feasible (the simulator then decides)."""
        obs = np.asarray(obs)
        if not self.action_mask:
            return np.ones(obs.shape[:-1] + (self.action_n,), dtype=bool)
        m = obs[..., list(self.action_mask)] >= 0.5
        return m | ~m.any(axis=-1, keepdims=True)

    def low_array(self) -> np.ndarray:
        """Box lower bounds as float32 (discrete: empty)."""
        return np.asarray(self.action_low, dtype=np.float32)

    def high_array(self) -> np.ndarray:
        """Box upper bounds as float32 (discrete: empty)."""
        return np.asarray(self.action_high, dtype=np.float32)
