"""The algo names (backbone, then ``-cea`` and/or ``-per``) and what they mean; no torch, so a
command line can list them without loading the learners."""

from __future__ import annotations

from typing import NamedTuple

ALGOS: tuple[str, ...] = (
    "rdqn",
    "rdqn-per",
    "rdqn-cea",
    "rdqn-cea-per",
    "ddpg",
    "ddpg-per",
    "ddpg-cea",
    "ddpg-cea-per",
    "sac",
    "sac-per",
    "sac-cea",
    "sac-cea-per",
    "ppo",
    "mbpo",
    "rollout",
)
"""Valid algo names: backbone (``rdqn`` = Rainbow DQN, ``ddpg``, ``sac``), then ``-cea`` and/or
``-per``; ``ppo`` (on-policy: no replay, so neither), ``mbpo`` (SAC on model rollouts) and ``rollout``
(a signal controller fitted offline to SUMO rollouts by ``cea-train-rollout``; it does not
learn online)."""

OFFLINE_ALGOS = ("rollout",)
"""Algos trained by a script of their own, not by the agent node: the node only runs their checkpoints."""

DISCRETE_ALGOS = tuple(a for a in ALGOS if a.startswith(("rdqn", "sac", "ppo", "mbpo", "rollout")))
BOX_ALGOS = tuple(a for a in ALGOS if a.startswith(("ddpg", "sac", "ppo", "mbpo")))


class AlgoParts(NamedTuple):
    """What an algo name means."""

    backbone: str
    """``rdqn``, ``ddpg``, ``sac``, ``ppo``, ``mbpo`` (these three take either action kind) or ``rollout``."""
    cea: bool
    """Counterfactual experience augmentation attached to the replay buffer."""
    per: bool
    """Prioritised replay."""


def parse_algo(algo: str) -> AlgoParts:
    """Split an algo name; raises ValueError listing :data:`ALGOS` for an unknown one."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algo {algo!r}; valid: {', '.join(ALGOS)}")
    parts = algo.split("-")
    return AlgoParts(parts[0], "cea" in parts, "per" in parts)


def uses_torch_adam(algo: str) -> bool:
    """Whether ``algo`` builds one of torch's own optimisers (the STA's, SAC's temperature, MBPO's
    model), whose first use imports ``torch._dynamo`` (1-2 s); the rest use only ``FlatAdam``,
    which does not. The agent node imports it ahead, on a thread, for the former only."""
    parts = parse_algo(algo)
    return parts.cea or parts.backbone in ("sac", "mbpo")
