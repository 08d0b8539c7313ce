"""A random policy: the stand-in agent for tests and for the foundation stack. Never the product."""

from __future__ import annotations

from typing import Any

import numpy as np

from cea_ros.core.agent import Transition
from cea_ros.core.spaces import SpaceSpec


class RandomAgent:
    """Uniformly random actions over the space; learns nothing. Seeded, owns its RNG."""

    def __init__(self, space: SpaceSpec, seed: int = 0) -> None:
        self.space = space
        self._rng = np.random.default_rng(seed)
        self.transitions_seen = 0

    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """A uniform random action, among the feasible ones under an ``action_mask`` (``explore`` is ignored)."""
        if self.space.discrete and self.space.action_mask:  # uniform over the feasible actions
            choices = np.flatnonzero(self.space.feasible(np.asarray(obs, dtype=np.float64)))
            return np.array([float(choices[self._rng.integers(len(choices))])])
        if self.space.discrete:
            return np.array([float(self._rng.integers(self.space.action_n))])
        low, high = self.space.low_array(), self.space.high_array()
        return self._rng.uniform(low, high).astype(np.float64)

    def observe(self, transition: Transition) -> None:
        """Count the transition; nothing is stored."""
        self.transitions_seen += 1

    def update(self) -> dict[str, float]:
        """No learning: returns no losses."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        """RNG state and the transition counter."""
        return {"rng": self._rng.bit_generator.state, "transitions_seen": self.transitions_seen}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the RNG and the counter."""
        self._rng.bit_generator.state = state["rng"]
        self.transitions_seen = int(state["transitions_seen"])
