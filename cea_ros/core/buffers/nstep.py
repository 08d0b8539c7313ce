"""n-step returns over a stream of transitions, and a replay buffer that stores their discounts.

How the learner knows the discount of a row: every n-step row carries ``discount = gamma^k`` where
``k`` is the number of rewards summed into it (``k = n`` inside an episode, fewer at its end). The
TD target of a row is ``reward + discount * (1 - done) * V(next_obs)``: ``done`` (terminated) stops
the bootstrap, a truncated chain still bootstraps from its last next state with ``gamma^k``.
:class:`NStepReplayBuffer` keeps that value per slot in its ``discount`` array; rows added to it
without one (``add`` / ``add_batch`` with ``discount=None``, e.g. 1-step rows) get ``gamma``.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, NamedTuple

import numpy as np

from cea_ros.core.buffers.base import Batch, ReplayBuffer, to_numpy, to_tensor


class NStepTransition(NamedTuple):
    """One n-step row: ``(s_t, a_t, sum_{i<k} gamma^i r_{t+i}, s_{t+k}, terminated, gamma^k)``."""

    obs: np.ndarray
    action: np.ndarray
    reward: float
    next_obs: np.ndarray
    done: bool
    discount: float
    steps: int
    tag: int
    """Whatever the caller passed with ``s_t`` (e.g. the replay slot of its 1-step row)."""


class NStepAccumulator:
    """Turns a stream of 1-step transitions into n-step transitions (each emitted once).

    * Inside an episode, the transition of step ``t`` is emitted when step ``t + n - 1`` arrives,
      with ``k = n``.
    * On ``terminated``, every pending transition is emitted with its own ``k`` and ``done=True``.
    * On ``truncated``, likewise but ``done=False``: the learner bootstraps from the final next
      state with ``gamma^k``.
    * If a pushed ``obs`` is not the previous ``next_obs`` (a step was lost, or a new episode began
      without the last one ending), the pending chain is first ended as truncated at the previous
      ``next_obs``, so no n-step row ever spans a gap.
    """

    def __init__(self, n: int, gamma: float) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1 (1 = plain 1-step rows), got {n}")
        if not (math.isfinite(gamma) and 0.0 <= gamma <= 1.0):
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        self.n = int(n)
        self.gamma = float(gamma)
        self._obs: deque[np.ndarray] = deque()
        self._action: deque[np.ndarray] = deque()
        self._reward: deque[float] = deque()
        self._tag: deque[int] = deque()
        self._last_next_obs: np.ndarray | None = None

    @property
    def pending(self) -> int:
        """Transitions received but not yet emitted."""
        return len(self._obs)

    def push(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
        tag: int = -1,
    ) -> list[NStepTransition]:
        """Add one 1-step transition; return the n-step transitions completed by it (oldest first)."""
        obs = np.array(obs, dtype=np.float32)
        next_obs = np.array(next_obs, dtype=np.float32)
        out: list[NStepTransition] = []
        if self._obs and (self._last_next_obs is None or not np.array_equal(obs, self._last_next_obs)):
            out.extend(self.flush())
        self._obs.append(obs)
        self._action.append(np.array(action, dtype=np.float32).reshape(-1))
        self._reward.append(float(reward))
        self._tag.append(int(tag))
        self._last_next_obs = next_obs
        if terminated or truncated:
            out.extend(self._emit_all(done=bool(terminated)))
        elif len(self._obs) == self.n:
            out.append(self._emit_oldest(done=False))
        return out

    def flush(self) -> list[NStepTransition]:
        """End the pending chain as truncated at the last next state; return its rows."""
        return self._emit_all(done=False)

    def clear(self) -> None:
        """Drop pending transitions without emitting them."""
        self._obs.clear()
        self._action.clear()
        self._reward.clear()
        self._tag.clear()
        self._last_next_obs = None

    def _emit_oldest(self, done: bool) -> NStepTransition:
        k = len(self._reward)
        ret = 0.0
        for r in reversed(self._reward):
            ret = r + self.gamma * ret
        assert self._last_next_obs is not None
        row = NStepTransition(
            self._obs.popleft(),
            self._action.popleft(),
            ret,
            self._last_next_obs.copy(),
            done,
            self.gamma**k,
            k,
            self._tag.popleft(),
        )
        self._reward.popleft()
        return row

    def _emit_all(self, done: bool) -> list[NStepTransition]:
        out = []
        while self._obs:
            out.append(self._emit_oldest(done))
        self._last_next_obs = None
        return out

    def state_dict(self) -> dict[str, Any]:
        """Pending transitions as tensors and lists (saveable with ``torch.save``)."""
        return {
            "n": self.n,
            "gamma": self.gamma,
            "obs": [to_tensor(o) for o in self._obs],
            "action": [to_tensor(a) for a in self._action],
            "reward": list(self._reward),
            "tag": list(self._tag),
            "last_next_obs": None if self._last_next_obs is None else to_tensor(self._last_next_obs),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict` (``n`` and ``gamma`` must match)."""
        if int(state["n"]) != self.n or float(state["gamma"]) != self.gamma:
            raise ValueError(
                f"n-step state has n={state['n']}, gamma={state['gamma']}; this accumulator "
                f"n={self.n}, gamma={self.gamma}"
            )
        self.clear()
        self._obs.extend(to_numpy(o).astype(np.float32) for o in state["obs"])
        self._action.extend(to_numpy(a).astype(np.float32) for a in state["action"])
        self._reward.extend(float(r) for r in state["reward"])
        self._tag.extend(int(t) for t in state["tag"])
        last = state["last_next_obs"]
        self._last_next_obs = None if last is None else to_numpy(last).astype(np.float32)


class NStepReplayBuffer(ReplayBuffer):
    """A :class:`ReplayBuffer` whose rows also carry their bootstrap discount ``gamma^k``."""

    _ARRAYS = ReplayBuffer._ARRAYS + ("discount",)

    def __init__(self, capacity: int, obs_size: int, action_size: int, gamma: float, seed: int = 0) -> None:
        if not (math.isfinite(gamma) and 0.0 <= gamma <= 1.0):
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        super().__init__(capacity, obs_size, action_size, seed)
        self.gamma = float(gamma)
        self.discount = np.zeros(capacity, dtype=np.float32)
        """Per slot: the factor applied to the bootstrap value, ``gamma^k``."""

    def add_batch(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        done: np.ndarray,
        is_cf: bool = False,
        discount: np.ndarray | None = None,
    ) -> np.ndarray:
        """As :meth:`ReplayBuffer.add_batch`, plus each row's ``discount`` (default ``gamma``)."""
        k = len(obs)
        disc = (
            np.full(k, self.gamma, dtype=np.float32)
            if discount is None
            else np.asarray(discount, dtype=np.float32).reshape(-1)
        )
        if len(disc) != k:
            raise ValueError(f"add_batch: {len(disc)} discounts for {k} rows")
        idx = super().add_batch(obs, action, reward, next_obs, done, is_cf)
        self.discount[idx] = disc
        return idx

    def add_nstep(self, rows: list[NStepTransition]) -> np.ndarray:
        """Store rows from :class:`NStepAccumulator` (vectorised); returns their slots."""
        if not rows:
            return np.zeros(0, dtype=np.int64)
        return self.add_batch(
            np.stack([r.obs for r in rows]),
            np.stack([r.action for r in rows]),
            np.array([r.reward for r in rows], dtype=np.float32),
            np.stack([r.next_obs for r in rows]),
            np.array([r.done for r in rows], dtype=np.float32),
            discount=np.array([r.discount for r in rows], dtype=np.float32),
        )

    def gather_with_discount(self, indices: np.ndarray) -> tuple[Batch, np.ndarray]:
        """The rows at ``indices`` and their discounts."""
        return self.gather(indices), self.discount[indices]
