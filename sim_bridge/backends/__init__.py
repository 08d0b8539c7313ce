"""Simulator backends behind :class:`SimBackend`, chosen by name. Heavy imports happen lazily."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from sim_bridge.backends.base import BackendError, SimBackend, StepResult


@dataclass(frozen=True)
class BackendOptions:
    """Options shared by all backends (each backend ignores what it does not use)."""

    episode_steps: int = 0
    """Decisions per episode; 0 keeps the env's own limit (fake: 20)."""
    fake_fail_at_step: int = 0
    """fake only: raise a simulator fault once at this step (tests)."""

    def __post_init__(self) -> None:
        if self.episode_steps < 0:
            raise ValueError(f"episode_steps must be >= 0 (0 = the env's default), got {self.episode_steps}")


def _fake(o: BackendOptions) -> SimBackend:
    from sim_bridge.backends.fake import FakeBackend

    return FakeBackend(episode_steps=o.episode_steps or 20, fail_at_step=o.fake_fail_at_step)


def _gym(name: str) -> Callable[[BackendOptions], SimBackend]:
    def make(o: BackendOptions) -> SimBackend:
        from sim_bridge.backends.gym import GymBackend

        return GymBackend(name, max_episode_steps=o.episode_steps)

    return make


BACKENDS: dict[str, Callable[[BackendOptions], SimBackend]] = {
    "fake": _fake,
    "cartpole": _gym("cartpole"),
    "pendulum": _gym("pendulum"),
    "lunar": _gym("lunar"),
}
"""Env name -> factory. The names are the valid values of ``--env``."""

ENV_NAMES: tuple[str, ...] = tuple(BACKENDS)

DEFAULT_NS: dict[str, str] = {"fake": "fake", "cartpole": "cartpole", "pendulum": "pendulum", "lunar": "lunar"}
"""Env name -> the namespace its entity gets when none is given (``/<ns>/observation`` ...)."""


def make_backend(env: str, options: BackendOptions | None = None) -> SimBackend:
    """Create the backend for ``env``; raises ValueError listing the valid names."""
    if env not in BACKENDS:
        raise ValueError(f"unknown env {env!r}; valid: {', '.join(ENV_NAMES)}")
    return BACKENDS[env](options or BackendOptions())


__all__ = ["BACKENDS", "DEFAULT_NS", "ENV_NAMES", "BackendError", "BackendOptions", "SimBackend", "StepResult", "make_backend"]
