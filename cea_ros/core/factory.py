"""One place that turns an algo name into an agent: backbone, PER on/off, CEA on/off (the names:
:mod:`cea_ros.core.algos`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from cea_ros.core.agent import Agent
from cea_ros.core.algos import BOX_ALGOS, DISCRETE_ALGOS, parse_algo
from cea_ros.core.config import (
    DDPGConfig,
    MBPOConfig,
    PPOConfig,
    RainbowConfig,
    RolloutQConfig,
    SACConfig,
    config_with_overrides,
)
from cea_ros.core.ddpg import DDPGAgent
from cea_ros.core.mbpo import MBPOAgent
from cea_ros.core.ppo import PPOAgent
from cea_ros.core.rainbow import RainbowAgent
from cea_ros.core.rollout_q import RolloutQAgent
from cea_ros.core.sac import SACAgent
from cea_ros.core.spaces import SpaceSpec


def _augmenter_builder() -> Callable[..., Any]:
    try:
        from cea_ros.core.augmenter import build_augmenter
    except ImportError as exc:
        missing = getattr(exc, "name", None) in ("cea_ros.core.augmenter", "cea_ros.core.sta", None)
        if isinstance(exc, ModuleNotFoundError) and not missing:
            raise
        raise NotImplementedError(
            "the -cea algos need cea_ros.core.augmenter.build_augmenter, which is not available "
            f"in this build ({exc}); use the algo without -cea"
        ) from exc
    return build_augmenter


def build_agent(
    algo: str,
    space: SpaceSpec,
    seed: int,
    overrides: dict[str, Any] | None = None,
    device: torch.device | str = "cpu",
) -> Agent:
    """Build the agent for ``algo`` on ``space``.

    ``overrides`` holds fields of the backbone's config (:class:`RainbowConfig`,
    :class:`DDPGConfig`, :class:`SACConfig`, :class:`PPOConfig`, :class:`MBPOConfig` or
    :class:`~cea_ros.core.rollout_q.RolloutQConfig`) and, for the ``-cea`` algos, an
    optional ``"cea"`` dict handed to ``build_augmenter``. ``per`` is chosen by the algo name and cannot be overridden.
    """
    parts = parse_algo(algo)
    if parts.backbone == "rdqn" and not space.discrete:
        raise ValueError(f"{algo} needs a discrete action space; for this box space use one of {', '.join(BOX_ALGOS)}")
    if parts.backbone == "ddpg" and space.discrete:
        raise ValueError(
            f"{algo} needs a box action space; for this discrete space use one of {', '.join(DISCRETE_ALGOS)}"
        )
    opts = dict(overrides or {})
    cea_opts = opts.pop("cea", None)
    if cea_opts is not None and not parts.cea:
        raise ValueError(f"'cea' options given but {algo} has no CEA; use {parts.backbone}-cea")
    if "per" in opts:
        raise ValueError("per is chosen by the algo name; use the -per variant instead of overriding it")
    if parts.backbone == "rollout":
        return RolloutQAgent(space, config_with_overrides(RolloutQConfig(), opts), seed)
    if parts.backbone == "ppo":
        return PPOAgent(space, config_with_overrides(PPOConfig(), opts), seed, device)
    opts["per"] = parts.per
    agent: RainbowAgent | DDPGAgent | SACAgent
    if parts.backbone == "rdqn":
        agent = RainbowAgent(space, config_with_overrides(RainbowConfig(), opts), seed, device)
    elif parts.backbone == "sac":
        agent = SACAgent(space, config_with_overrides(SACConfig(), opts), seed, device)
    elif parts.backbone == "mbpo":
        agent = MBPOAgent(space, config_with_overrides(MBPOConfig(), opts), seed, device)
    else:
        agent = DDPGAgent(space, config_with_overrides(DDPGConfig(), opts), seed, device)
    if parts.cea:
        build_augmenter = _augmenter_builder()
        agent.attach_augmenter(build_augmenter(space, agent.buffer, seed, cea_opts))
    return agent
