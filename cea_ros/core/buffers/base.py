"""The uniform replay buffer: a ring of numpy arrays with real/counterfactual flags."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch


class Batch(NamedTuple):
    """A sampled batch; ``weights`` are importance weights (ones for uniform sampling)."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray
    is_cf: np.ndarray
    weights: np.ndarray
    indices: np.ndarray


class ReplayBuffer:
    """Fixed-capacity ring buffer of transitions; owns its RNG.

    Each slot holds ``(obs, action, reward, next_obs, done)`` plus two flags: ``is_cf`` (the row is
    a counterfactual transition made by the augmenter) and ``used_for_aug`` (a real row that was
    already the source of an augmentation round). ``done`` means *terminated* (no bootstrap).
    """

    def __init__(self, capacity: int, obs_size: int, action_size: int, seed: int = 0) -> None:
        if capacity < 1 or obs_size < 1 or action_size < 1:
            raise ValueError(
                f"capacity, obs_size and action_size must be >= 1 (got {capacity}, {obs_size}, {action_size})"
            )
        self.capacity = capacity
        self.obs_size = obs_size
        self.action_size = action_size
        self.obs = np.zeros((capacity, obs_size), dtype=np.float32)
        self.action = np.zeros((capacity, action_size), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_size), dtype=np.float32)
        self.done = np.zeros(capacity, dtype=np.float32)
        self.is_cf = np.zeros(capacity, dtype=bool)
        self.used_for_aug = np.zeros(capacity, dtype=bool)
        self.ptr = 0
        self.size = 0
        self.n_added = 0
        """Rows ever written (real and counterfactual); the row written ``w``-th lives in slot
        ``w % capacity`` until ``n_added`` exceeds ``w + capacity``."""
        self.generation = 0
        """Bumped whenever stored rows change other than by appending (:meth:`load_state_dict`,
        :meth:`truncate`): caches of row contents compare it."""
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.size

    @property
    def full(self) -> bool:
        """Every slot holds a transition."""
        return self.size == self.capacity

    @property
    def n_real(self) -> int:
        """Number of stored real transitions."""
        return int(self.size - self.is_cf[: self.size].sum())

    @property
    def n_cf(self) -> int:
        """Number of stored counterfactual transitions."""
        return int(self.is_cf[: self.size].sum())

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        done: bool,
        is_cf: bool = False,
    ) -> int:
        """Store one transition; returns its slot index."""
        idx = self.add_batch(
            np.asarray(obs, dtype=np.float32)[None],
            np.asarray(action, dtype=np.float32).reshape(1, self.action_size),
            np.asarray([reward], dtype=np.float32),
            np.asarray(next_obs, dtype=np.float32)[None],
            np.asarray([done], dtype=np.float32),
            is_cf=is_cf,
        )
        return int(idx[0])

    def add_batch(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        done: np.ndarray,
        is_cf: bool = False,
    ) -> np.ndarray:
        """Store ``k`` transitions at once (vectorised); returns their slot indices."""
        k = len(obs)
        if not (len(action) == len(reward) == len(next_obs) == len(done) == k):
            raise ValueError("add_batch: all arrays need the same first dimension")
        if k > self.capacity:
            raise ValueError(f"add_batch of {k} rows exceeds capacity {self.capacity}")
        obs = np.asarray(obs, dtype=np.float32)
        next_obs = np.asarray(next_obs, dtype=np.float32)
        if obs.shape != (k, self.obs_size) or next_obs.shape != (k, self.obs_size):
            raise ValueError(
                f"add_batch: obs and next_obs must have shape ({k}, {self.obs_size}), "
                f"got {obs.shape} and {next_obs.shape}"
            )
        idx = (self.ptr + np.arange(k)) % self.capacity
        self.obs[idx] = obs
        self.action[idx] = np.asarray(action, dtype=np.float32).reshape(k, self.action_size)
        self.reward[idx] = np.asarray(reward, dtype=np.float32).reshape(k)
        self.next_obs[idx] = next_obs
        self.done[idx] = np.asarray(done, dtype=np.float32).reshape(k)
        self.is_cf[idx] = is_cf
        self.used_for_aug[idx] = False
        self._on_added(idx)
        self.ptr = int((self.ptr + k) % self.capacity)
        self.size = int(min(self.size + k, self.capacity))
        self.n_added += k
        return idx

    def truncate(self, n: int) -> None:
        """Forget every row from slot ``n`` on (only before the ring wrapped: ``n_added <= capacity``)."""
        if not 0 <= n <= self.size or self.n_added > self.capacity:
            raise ValueError(f"truncate({n}) needs 0 <= n <= size ({self.size}) on a buffer that never wrapped")
        self.is_cf[n:] = False
        self.used_for_aug[n:] = False
        self.size = self.ptr = self.n_added = n
        self.generation += 1

    def _on_added(self, idx: np.ndarray) -> None:
        """Hook for subclasses (priorities) called with the slots just written."""

    def real_indices(self) -> np.ndarray:
        """Slots holding real transitions."""
        return np.flatnonzero(~self.is_cf[: self.size])

    def unused_real_indices(self) -> np.ndarray:
        """Slots holding real transitions not yet used as a source of augmentation."""
        filled = np.arange(self.size)
        mask = ~self.is_cf[: self.size] & ~self.used_for_aug[: self.size]
        return filled[mask]

    def gather(self, indices: np.ndarray, weights: np.ndarray | None = None) -> Batch:
        """Build a :class:`Batch` from slot indices."""
        w = np.ones(len(indices), dtype=np.float32) if weights is None else weights.astype(np.float32)
        return Batch(
            self.obs[indices],
            self.action[indices],
            self.reward[indices],
            self.next_obs[indices],
            self.done[indices],
            self.is_cf[indices],
            w,
            np.asarray(indices),
        )

    def sample(self, batch_size: int) -> Batch:
        """Uniform sample with replacement over the filled slots."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty buffer; add transitions first")
        return self.gather(self.rng.integers(0, self.size, size=batch_size))

    _ARRAYS: tuple[str, ...] = ("obs", "action", "reward", "next_obs", "done", "is_cf", "used_for_aug")
    """Names of the per-slot arrays saved by :meth:`state_dict` (subclasses extend it)."""

    def state_dict(self) -> dict[str, Any]:
        """Arrays (filled part only, as CPU tensors), pointers and RNG state (a dict of ints).

        Only tensors and plain Python values, so ``torch.save`` / ``torch.load(weights_only=True)``
        accept it.
        """
        n = self.size
        state: dict[str, Any] = {name: to_tensor(getattr(self, name)[:n]) for name in self._ARRAYS}
        state.update(
            capacity=self.capacity,
            ptr=self.ptr,
            size=self.size,
            n_added=self.n_added,
            rng=self.rng.bit_generator.state,
        )
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict` (the capacity must match); arrays may be tensors."""
        if int(state["capacity"]) != self.capacity:
            raise ValueError(
                f"buffer state has capacity {state['capacity']}, this buffer {self.capacity}; "
                "build the buffer with the checkpoint's capacity"
            )
        n = int(state["size"])
        for name in self._ARRAYS:
            arr = getattr(self, name)
            arr[:n] = to_numpy(state[name])
            arr[n:] = 0
        self.ptr = int(state["ptr"])
        self.size = n
        self.n_added = int(state.get("n_added", n))
        self.rng.bit_generator.state = state["rng"]
        self.generation += 1


def to_tensor(arr: np.ndarray) -> torch.Tensor:
    """A CPU tensor holding a copy of ``arr`` (for saveable state dicts)."""
    return torch.from_numpy(np.ascontiguousarray(arr).copy())


def to_numpy(x: Any) -> np.ndarray:
    """A numpy view of a CPU tensor (or ``np.asarray`` of anything else)."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)
