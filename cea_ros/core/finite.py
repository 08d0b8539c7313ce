"""Finite-number checks of batches and transitions (non-finite input is counted and dropped, never learned)."""

from __future__ import annotations

import math

import numpy as np

from cea_ros.core.agent import Transition


def finite_rows(*arrays: np.ndarray) -> np.ndarray:
    """Boolean mask of the rows (first axis) where every value of every array is finite."""
    mask = np.ones(len(arrays[0]), dtype=bool)
    for a in arrays:
        a = np.asarray(a)
        mask &= np.isfinite(a.reshape(len(a), -1)).all(axis=1)
    return mask


def transition_is_finite(t: Transition) -> bool:
    """True when obs, action, reward and next_obs of ``t`` hold only finite numbers."""
    return bool(
        np.all(np.isfinite(t.obs))
        and np.all(np.isfinite(t.action))
        and math.isfinite(float(t.reward))
        and np.all(np.isfinite(t.next_obs))
    )
