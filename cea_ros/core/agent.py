"""The Agent protocol: what the agent node (and the direct loop) drive. No ROS types."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Transition:
    """One real environment transition ``(s, a, r, s', terminated, truncated)``."""

    obs: np.ndarray
    """State the action was chosen in."""
    action: np.ndarray
    """The action actually executed (shape ``(action_size,)``; a discrete index as a float)."""
    reward: float
    """Reward received."""
    next_obs: np.ndarray
    """Next state (the final observation when the episode ended)."""
    terminated: bool
    """The MDP reached a terminal state: no bootstrapping from ``next_obs``."""
    truncated: bool
    """The episode was cut short: bootstrap from ``next_obs`` but start a new n-step chain."""


@runtime_checkable
class Agent(Protocol):
    """A learning (or fixed) controller. Implementations: random stand-in, Rainbow, DDPG (+CEA)."""

    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """Choose an action for ``obs``: shape ``(action_size,)``, float64."""
        ...

    def observe(self, transition: Transition) -> None:
        """Record a real transition (it may be stored, augmented, or ignored)."""
        ...

    def update(self) -> dict[str, float]:
        """Run the learning work due now (may be none); return named losses/diagnostics."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: networks, optimisers, RNG states, counters."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`."""
        ...


@runtime_checkable
class AugmenterLike(Protocol):
    """What an agent needs of a counterfactual augmenter (``cea_ros.core.augmenter``)."""

    def on_env_step(self, transition: Transition) -> dict[str, float]:
        """Called once per real env step after the real row was stored; may add counterfactual rows."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """The augmenter's state."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`."""
        ...
