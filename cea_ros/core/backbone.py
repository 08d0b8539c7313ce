"""What the off-policy backbones (Rainbow, DDPG) share: replay, update schedule, NaN guards,
counters, the CEA augmenter hook and the frame of their saved state.

A subclass builds its networks and calls :meth:`OffPolicyAgent._init_replay` and
:meth:`OffPolicyAgent._init_learner`; it overrides only what differs: how an action is checked
and stored, one gradient step, and the algorithm's own part of the saved state.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from cea_ros.core.agent import AugmenterLike, Transition
from cea_ros.core.buffers import Batch, PrioritizedReplayBuffer, ReplayBuffer
from cea_ros.core.config import config_to_dict
from cea_ros.core.finite import finite_rows, transition_is_finite
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.state_utils import saveable
from cea_ros.core.updates import UpdateSchedule, optimizer_step

_COUNTERS = ("grad_steps", "nonfinite_rows", "skipped_steps", "rejected_transitions")


class OffPolicyAgent:
    """Base of the replay-buffer agents; implements the :class:`~cea_ros.core.agent.Agent` protocol
    together with a subclass's ``act``, :meth:`_check_action`, :meth:`_store` and
    :meth:`_gradient_step`."""

    kind: str = ""
    """The ``"kind"`` of the saved state."""
    _SHAPE_FIELDS: tuple[str, ...] = ()
    """Config fields a saved state must share with the agent loading it."""

    space: SpaceSpec
    config: Any
    device: torch.device
    buffer: ReplayBuffer

    # ------------------------------------------------------------------------ construction
    def _init_replay(self, capacity: int, action_size: int, seed: int) -> None:
        """:attr:`buffer`: prioritised when ``config.per``, else uniform."""
        cfg = self.config
        if cfg.per:
            self.buffer = PrioritizedReplayBuffer(
                capacity, self.space.obs_size, action_size, seed, cfg.alpha, cfg.beta, cfg.prior_eps
            )
        else:
            self.buffer = ReplayBuffer(capacity, self.space.obs_size, action_size, seed)

    def _init_learner(self) -> None:
        """Update schedule, augmenter slot, counters."""
        cfg = self.config
        self.schedule = UpdateSchedule(max(cfg.warmup, cfg.batch_size), cfg.train_every, cfg.gradient_steps)
        self.augmenter: AugmenterLike | None = None
        self.grad_steps = 0
        self.nonfinite_rows = 0
        self.skipped_steps = 0
        self.rejected_transitions = 0
        self.aug_info: dict[str, float] = {}
        """The augmenter's latest report (diagnostics only), merged into :meth:`update`'s result."""

    # ----------------------------------------------------------------- acting and recording
    def attach_augmenter(self, augmenter: AugmenterLike) -> None:
        """Attach a CEA augmenter that writes counterfactual rows into :attr:`buffer`."""
        self.augmenter = augmenter

    def _obs_tensor(self, obs: np.ndarray) -> torch.Tensor:
        """``obs`` as a ``(1, obs_size)`` tensor; refuses a wrong size or a non-finite value."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device).view(1, -1)
        if x.shape[1] != self.space.obs_size or not torch.isfinite(x).all():
            raise ValueError(f"observation must be {self.space.obs_size} finite numbers, got {obs!r}")
        return x

    def observe(self, transition: Transition) -> None:
        """Store a real transition, then let the augmenter run."""
        t = transition
        if not transition_is_finite(t):
            self.rejected_transitions += 1
            self._on_rejected()
            return
        self._store(t, self._check_action(t.action))
        self.schedule.observed()
        if self.augmenter is not None:
            self.aug_info = dict(self.augmenter.on_env_step(t))

    def _on_rejected(self) -> None:
        """Called after a non-finite transition was refused."""

    def _check_action(self, action: np.ndarray) -> Any:
        """The action of a transition as stored; raises ``ValueError`` if it is not one."""
        raise NotImplementedError

    def _store(self, t: Transition, action: Any) -> None:
        """Write a (finite) real transition with the checked action."""
        raise NotImplementedError

    # ----------------------------------------------------------------------------- learning
    def update(self) -> dict[str, float]:
        """Run the gradient steps due now (0 or ``gradient_steps``); return losses and counters."""
        n = self.schedule.take()
        if n == 0 or len(self.buffer) < self.config.batch_size:
            return {}
        info: dict[str, float] = {}
        for _ in range(n):
            info = self._gradient_step()
        info.update(
            grad_steps=float(self.grad_steps),
            nonfinite_rows=float(self.nonfinite_rows),
            skipped_steps=float(self.skipped_steps),
            n_real=float(self.buffer.n_real),
            n_cf=float(self.buffer.n_cf),
        )
        info.update({f"cea_{k}": float(v) for k, v in self.aug_info.items()})
        return info

    def _gradient_step(self) -> dict[str, float]:
        raise NotImplementedError

    def _sample(self) -> tuple[Batch, bool]:
        """A batch (after annealing PER's ``beta``) and whether the buffer is prioritised."""
        cfg = self.config
        per = isinstance(self.buffer, PrioritizedReplayBuffer)
        if per and cfg.beta_anneal_steps > 0:
            frac = min(1.0, self.grad_steps / cfg.beta_anneal_steps)
            self._prioritized().beta = cfg.beta + frac * (1.0 - cfg.beta)
        return self.buffer.sample(cfg.batch_size), per

    def _prioritized(self) -> PrioritizedReplayBuffer:
        assert isinstance(self.buffer, PrioritizedReplayBuffer), "PER is off for this agent"
        return self.buffer

    def _finite_rows(
        self, b: Batch, per: bool, *arrays: np.ndarray
    ) -> tuple[np.ndarray, Callable[[np.ndarray], torch.Tensor]] | None:
        """Drop the rows of ``arrays`` holding NaN/inf (counted; PER priority set to the minimum).

        Returns ``None`` if no row is left (the step is counted as skipped), else the mask of good
        rows and a function turning an array of the batch into a tensor of its good rows.
        """
        ok = finite_rows(*arrays)
        if not ok.all():
            self.nonfinite_rows += int((~ok).sum())
            if per:
                self._prioritized().update_priorities(b.indices[~ok], np.zeros(int((~ok).sum())))
            if not ok.any():
                self.skipped_steps += 1
                return None
        dev = self.device

        def t(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(x[ok], device=dev)

        return ok, t

    def _optimize(self, optimizer: torch.optim.Optimizer, loss: torch.Tensor, module: torch.nn.Module) -> None:
        """One optimiser step on ``loss``, gradients clipped to ``max_grad_norm`` when that is > 0."""
        optimizer_step(optimizer, loss, module, self.config.max_grad_norm)

    # ------------------------------------------------------------------------- persistence
    def _space_state(self) -> dict[str, Any]:
        """The space fields of the saved state."""
        raise NotImplementedError

    def _check_space(self, state: dict[str, Any]) -> None:
        """Refuse a state saved for another space."""
        raise NotImplementedError

    def _learner_state(self) -> dict[str, Any]:
        """Networks, optimisers, RNG, buffers of the saved state (copies)."""
        raise NotImplementedError

    def _load_learner_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`_learner_state` saved."""
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers, RNG, buffers, counters, augmenter (copies).

        Holds only tensors and plain Python values: ``torch.load(weights_only=True)`` accepts it.
        """
        return {
            "kind": self.kind,
            **self._space_state(),
            "config": config_to_dict(self.config),
            **self._learner_state(),
            "schedule": self.schedule.state_dict(),
            "counters": {k: getattr(self, k) for k in _COUNTERS},
            "augmenter": None if self.augmenter is None else saveable(self.augmenter.state_dict()),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`; refuses a state of another space or network shape."""
        if state.get("kind") != self.kind:
            raise ValueError(f"state is of a {state.get('kind')!r} agent, not {self.kind!r}")
        self._check_space(state)
        mine = config_to_dict(self.config)
        for k in self._SHAPE_FIELDS:
            if state["config"][k] != mine[k]:
                raise ValueError(f"state has {k}={state['config'][k]!r}, this agent {k}={mine[k]!r}")
        if (state["augmenter"] is None) != (self.augmenter is None):
            raise ValueError("state and agent disagree on CEA: build the agent with the checkpoint's algo")
        self._load_learner_state(state)
        self.schedule.load_state_dict(state["schedule"])
        c = state["counters"]
        for k in _COUNTERS:
            setattr(self, k, int(c[k]))
        if self.augmenter is not None:
            self.augmenter.load_state_dict(state["augmenter"])
