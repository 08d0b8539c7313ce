"""Prioritised replay (Schaul et al. 2016, proportional variant) on sum and min segment trees."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cea_ros.core.buffers.base import Batch, ReplayBuffer, to_numpy, to_tensor
from cea_ros.core.buffers.segment_tree import MinSegmentTree, SumSegmentTree


class PrioritizedReplayBuffer(ReplayBuffer):
    """A :class:`ReplayBuffer` sampled in proportion to ``priority ** alpha``.

    * ``P(i) = p_i^alpha / sum_j p_j^alpha`` over the filled slots.
    * Importance weights ``w_i = (N * P(i))^-beta / max_j (N * P(j))^-beta``, ``N`` = filled slots,
      so the largest possible weight is 1.
    * :meth:`update_priorities` stores ``p = priority + prior_eps`` (pass ``|TD error|`` or the
      per-row loss); ``max_priority`` is the largest ``p`` seen so far (1.0 at the start).
    * Every new row, real or counterfactual (``add`` and ``add_batch`` alike), gets
      ``max_priority`` so it is sampled at least once soon.
    * :meth:`sample` is stratified: ``batch_size`` equal segments of the total priority, one
      uniform draw in each, all segments searched in one vectorised tree descent.
    """

    def __init__(
        self,
        capacity: int,
        obs_size: int,
        action_size: int,
        seed: int = 0,
        alpha: float = 0.2,
        beta: float = 0.6,
        prior_eps: float = 1e-6,
    ) -> None:
        if not (math.isfinite(alpha) and alpha >= 0):
            raise ValueError(f"alpha must be a finite number >= 0 (0 = uniform), got {alpha}")
        if not (math.isfinite(beta) and beta >= 0):
            raise ValueError(f"beta must be a finite number >= 0 (1 = full correction), got {beta}")
        if not (math.isfinite(prior_eps) and prior_eps > 0):
            raise ValueError(f"prior_eps must be > 0 so that no row has zero probability, got {prior_eps}")
        super().__init__(capacity, obs_size, action_size, seed)
        self.alpha = float(alpha)
        self.beta = float(beta)
        """Importance-sampling exponent used by :meth:`sample`; an agent may anneal it."""
        self.prior_eps = float(prior_eps)
        self.max_priority = 1.0
        self.sum_tree = SumSegmentTree(capacity)
        self.min_tree = MinSegmentTree(capacity)

    def _on_added(self, idx: np.ndarray) -> None:
        p = self.max_priority**self.alpha
        self.sum_tree[idx] = p
        self.min_tree[idx] = p

    def truncate(self, n: int) -> None:
        """Forget every row from slot ``n`` on (their priorities too)."""
        old = self.size
        super().truncate(n)
        if old > n:
            leaves = self.sum_tree.leaves()[:n].copy()
            self.sum_tree.reset()
            self.min_tree.reset()
            idx = np.arange(n)
            self.sum_tree[idx] = leaves
            self.min_tree[idx] = leaves

    def probabilities(self, indices: np.ndarray | None = None) -> np.ndarray:
        """Sampling probabilities ``P(i)`` of the given slots (default: every filled slot)."""
        idx = np.arange(self.size) if indices is None else np.asarray(indices, dtype=np.int64)
        if self.size == 0:
            raise ValueError("the buffer is empty; add transitions first")
        return self.sum_tree[idx] / self.sum_tree.sum()

    def importance_weights(self, indices: np.ndarray, beta: float | None = None) -> np.ndarray:
        """``(N P(i))^-beta`` divided by its maximum over the filled slots (float32)."""
        beta = self.beta if beta is None else float(beta)
        total = self.sum_tree.sum()
        p = self.sum_tree[np.asarray(indices, dtype=np.int64)] / total
        p_min = self.min_tree.min() / total
        w = (self.size * p) ** (-beta)
        w_max = (self.size * p_min) ** (-beta)
        return (w / w_max).astype(np.float32)

    def sample(self, batch_size: int, beta: float | None = None) -> Batch:
        """Stratified proportional sample with importance weights (``beta`` default: ``self.beta``)."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty buffer; add transitions first")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        total = self.sum_tree.sum()
        seg = total / batch_size
        u = (np.arange(batch_size) + self.rng.random(batch_size)) * seg
        idx = self.sum_tree.find_prefixsum_idx(np.minimum(u, np.nextafter(total, 0.0)))
        idx = np.minimum(idx, self.size - 1)
        return self.gather(idx, self.importance_weights(idx, beta))

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        """Set the priorities of ``indices`` to ``priorities + prior_eps`` (vectorised).

        ``priorities`` must be finite and >= 0 (e.g. ``|TD error|``); with repeated indices the
        last one wins.
        """
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        pr = np.asarray(priorities, dtype=np.float64).reshape(-1)
        if idx.shape != pr.shape:
            raise ValueError(f"{len(idx)} indices but {len(pr)} priorities")
        if idx.size == 0:
            return
        if idx.min() < 0 or idx.max() >= self.size:
            raise IndexError(f"priority index outside the filled slots [0, {self.size})")
        if not np.all(np.isfinite(pr)) or np.any(pr < 0):
            raise ValueError("priorities must be finite and >= 0; check the loss for NaN/inf")
        p = pr + self.prior_eps
        pa = p**self.alpha
        self.sum_tree[idx] = pa
        self.min_tree[idx] = pa
        self.max_priority = max(self.max_priority, float(p.max()))

    def state_dict(self) -> dict[str, Any]:
        """The base state plus the leaf priorities (``p^alpha``), ``max_priority``, ``alpha``, ``beta``."""
        state = super().state_dict()
        state["priorities"] = to_tensor(self.sum_tree.leaves()[: self.size])
        state["max_priority"] = self.max_priority
        state["alpha"] = self.alpha
        state["beta"] = self.beta
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`; ``alpha`` must match (the leaves are ``p^alpha``)."""
        if float(state["alpha"]) != self.alpha:
            raise ValueError(
                f"buffer state has alpha {state['alpha']}, this buffer {self.alpha}; "
                "build the buffer with the checkpoint's alpha"
            )
        super().load_state_dict(state)
        leaves = to_numpy(state["priorities"]).astype(np.float64)
        self.sum_tree.reset()
        self.min_tree.reset()
        idx = np.arange(self.size)
        self.sum_tree[idx] = leaves
        self.min_tree[idx] = leaves
        self.max_priority = float(state["max_priority"])
        self.beta = float(state["beta"])
