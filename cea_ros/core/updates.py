"""How a learner steps: one optimiser step, target-network updates, and when gradient steps are due."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from cea_ros.core.flat_adam import FlatAdam


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``target <- (1 - tau) target + tau source`` over parameters (buffers are copied)."""
    for t, s in zip(target.parameters(), source.parameters()):
        t.lerp_(s, tau)
    for tb, sb in zip(target.buffers(), source.buffers()):
        tb.copy_(sb)


@torch.no_grad()
def hard_update(target: nn.Module, source: nn.Module) -> None:
    """Copy every parameter and buffer of ``source`` into ``target``."""
    target.load_state_dict(source.state_dict())


def optimizer_step(
    optimizer: torch.optim.Optimizer, loss: torch.Tensor, module: nn.Module, max_grad_norm: float
) -> None:
    """One optimiser step on ``loss``, the gradients of ``module`` clipped to ``max_grad_norm`` when > 0.

    A :class:`FlatAdam` clips the gradients of its own module (the one it was built over)."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if isinstance(optimizer, FlatAdam):
        optimizer.clip_and_step(max_grad_norm)
        return
    if max_grad_norm > 0:
        torch.nn.utils.clip_grad_norm_(module.parameters(), max_grad_norm)
    optimizer.step()


class UpdateSchedule:
    """When gradient steps are due: after ``warmup`` env steps, one round every ``train_every``.

    :meth:`observed` is called once per stored real transition; :meth:`take` returns the number of
    gradient steps to run now (``gradient_steps`` when a round is due, else 0) and consumes the
    round. Steps observed while nobody called :meth:`take` are not made up later: one call never
    does more than one round, so the work per ``update()`` is bounded.
    """

    def __init__(self, warmup: int, train_every: int, gradient_steps: int) -> None:
        self.warmup = warmup
        self.train_every = train_every
        self.gradient_steps = gradient_steps
        self.env_steps = 0
        self.since_round = 0
        self.rounds = 0

    def observed(self) -> None:
        """Count one real env step."""
        self.env_steps += 1
        if self.env_steps >= self.warmup:
            self.since_round += 1

    def take(self) -> int:
        """Gradient steps due now (consumes the round)."""
        if self.since_round >= self.train_every:
            self.since_round = 0
            self.rounds += 1
            return self.gradient_steps
        return 0

    def state_dict(self) -> dict[str, int]:
        """Counters."""
        return {"env_steps": self.env_steps, "since_round": self.since_round, "rounds": self.rounds}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the counters."""
        self.env_steps = int(state["env_steps"])
        self.since_round = int(state["since_round"])
        self.rounds = int(state["rounds"])
