"""Sum and min segment trees over a fixed number of slots, vectorised over batches of slots.

The tree is an implicit binary heap in one float64 array: the root is element 1, the children of
node ``i`` are ``2i`` and ``2i + 1``, and slot ``j`` is the leaf ``n + j`` where ``n`` is the
capacity rounded up to a power of two. Every internal node is recomputed from its two children on
update (never incremented), so sums do not drift however many updates are made.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np


class SegmentTree:
    """A binary tree of ``op`` over ``capacity`` slots; unused leaves hold ``neutral``."""

    def __init__(self, capacity: int, op: Callable[[Any, Any], Any], neutral: float) -> None:
        if capacity < 1:
            raise ValueError(f"segment tree capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        n = 1
        while n < self.capacity:
            n *= 2
        self._n = n
        self._depth = n.bit_length() - 1
        self._op = op
        self._neutral = float(neutral)
        self._tree = np.full(2 * n, self._neutral, dtype=np.float64)

    def __len__(self) -> int:
        return self.capacity

    def _check(self, idx: int | np.ndarray) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.capacity):
            raise IndexError(f"slot index out of range [0, {self.capacity}): {idx.min()}..{idx.max()}")
        return idx

    def __setitem__(self, idx: int | np.ndarray, value: float | np.ndarray) -> None:
        """Set leaves (vectorised); with repeated slots the last value given wins."""
        idx = self._check(idx)
        val = np.broadcast_to(np.asarray(value, dtype=np.float64), idx.shape)
        if idx.size == 0:
            return
        # keep the last occurrence of each slot (numpy leaves the winner of duplicates unspecified)
        rev_unique, rev_pos = np.unique(idx[::-1], return_index=True)
        last = len(idx) - 1 - rev_pos
        self._tree[rev_unique + self._n] = val[last]
        pos = np.unique((rev_unique + self._n) // 2)
        while pos[0] >= 1:
            self._tree[pos] = self._op(self._tree[2 * pos], self._tree[2 * pos + 1])
            if pos[0] == 1:
                break
            pos = np.unique(pos // 2)

    def __getitem__(self, idx: int | np.ndarray) -> np.ndarray:
        """Leaf values (a numpy array for array input, a 0-d array for an int)."""
        if np.ndim(idx) == 0:
            return self._tree[self._check(idx)[0] + self._n]
        return self._tree[self._check(idx) + self._n]

    def leaves(self) -> np.ndarray:
        """A copy of all ``capacity`` leaf values."""
        return self._tree[self._n : self._n + self.capacity].copy()

    def reduce(self, start: int = 0, end: int | None = None) -> float:
        """``op`` over the slots ``[start, end)`` (``end=None``: to the capacity) in O(log n)."""
        end = self.capacity if end is None else end
        if not 0 <= start <= end <= self.capacity:
            raise IndexError(f"range [{start}, {end}) is not within [0, {self.capacity}]")
        if start == 0 and end == self.capacity:
            return float(self._tree[1])
        res = self._neutral
        lo, hi = start + self._n, end + self._n
        while lo < hi:
            if lo & 1:
                res = float(self._op(np.float64(res), self._tree[lo]))
                lo += 1
            if hi & 1:
                hi -= 1
                res = float(self._op(np.float64(res), self._tree[hi]))
            lo //= 2
            hi //= 2
        return res

    def reset(self) -> None:
        """Set every leaf back to the neutral element."""
        self._tree[:] = self._neutral


class SumSegmentTree(SegmentTree):
    """Sums over slots, and the prefix-sum search used for proportional sampling."""

    def __init__(self, capacity: int) -> None:
        super().__init__(capacity, np.add, 0.0)

    def sum(self, start: int = 0, end: int | None = None) -> float:
        """Sum of the slots ``[start, end)``."""
        return self.reduce(start, end)

    def find_prefixsum_idx(self, prefixsum: float | np.ndarray) -> np.ndarray:
        """For each value ``v``, the smallest slot ``i`` with ``sum(0, i + 1) > v`` (vectorised).

        Values are expected in ``[0, sum())``; a value at or above the total lands on the last leaf
        reached, which may be an unused slot, so callers clamp to their filled range.
        """
        v = np.array(prefixsum, dtype=np.float64, ndmin=1)
        if np.any(v < 0):
            raise ValueError("prefix sums must be >= 0")
        node = np.ones(v.shape, dtype=np.int64)
        for _ in range(self._depth):
            left = 2 * node
            left_sum = self._tree[left]
            right = v >= left_sum
            v = np.where(right, v - left_sum, v)
            node = np.where(right, left + 1, left)
        return node - self._n


class MinSegmentTree(SegmentTree):
    """Minima over slots; unused slots hold ``+inf``."""

    def __init__(self, capacity: int) -> None:
        super().__init__(capacity, np.minimum, float("inf"))

    def min(self, start: int = 0, end: int | None = None) -> float:
        """Minimum of the slots ``[start, end)`` (``inf`` for an empty range)."""
        return self.reduce(start, end)
