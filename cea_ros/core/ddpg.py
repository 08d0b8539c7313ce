"""DDPG for box actions: deterministic actor, Q critic, Gaussian exploration, soft targets; PER optional.

* Exploration: uniform random actions over the box for the first ``warmup`` transitions (when
  ``random_warmup``), then ``mu(s) + N(0, (sigma * half_width)^2)`` clipped to the box.
* Critic target ``r + gamma (1 - done) Q'(s', mu'(s'))`` (counterfactual rows are ordinary 1-step
  rows here); critic loss is the importance-weighted squared TD error, actor loss ``-Q(s, mu(s))``;
  both targets move by ``tau`` after every gradient step. With PER the new priority of a row is
  ``|TD error|``.
* NaN/inf in a sampled batch: the rows are **dropped with a counter** before the networks see
  them (``nonfinite_rows``; their PER priority is set to the minimum); a step with no good row is
  skipped (``skipped_steps``). Non-finite real transitions are not stored (``rejected_transitions``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from cea_ros.core.agent import Transition
from cea_ros.core.backbone import OffPolicyAgent
from cea_ros.core.config import DDPGConfig
from cea_ros.core.flat_adam import FlatAdam
from cea_ros.core.networks import Actor, Critic
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.state_utils import clone_state, derive_seeds, load_optimizer_state
from cea_ros.core.updates import hard_update, soft_update

_SHAPE_FIELDS = ("hidden", "hidden_layers", "buffer_size", "per")


class DDPGAgent(OffPolicyAgent):
    """DDPG implementing the :class:`~cea_ros.core.agent.Agent` protocol."""

    kind = "ddpg"
    _SHAPE_FIELDS = _SHAPE_FIELDS
    config: DDPGConfig

    def __init__(
        self,
        space: SpaceSpec,
        config: DDPGConfig | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        if space.discrete:
            raise ValueError("DDPG needs a box action space; this space is discrete: use an rdqn algo")
        self.space = space
        self.config = cfg = config or DDPGConfig()
        self.device = torch.device(device)
        s_init, s_act, s_buf = derive_seeds(seed, 3)
        gen = torch.Generator().manual_seed(s_init)
        low, high = space.low_array(), space.high_array()
        self._low, self._high = low.astype(np.float64), high.astype(np.float64)
        self._noise_std = cfg.sigma * (self._high - self._low) / 2.0
        self.actor = Actor(space.obs_size, low, high, cfg.hidden, cfg.hidden_layers, gen).to(self.device)
        self.critic = Critic(space.obs_size, low, high, cfg.hidden, cfg.hidden_layers, gen).to(self.device)
        self.actor_target = Actor(space.obs_size, low, high, cfg.hidden, cfg.hidden_layers, gen).to(self.device)
        self.critic_target = Critic(space.obs_size, low, high, cfg.hidden, cfg.hidden_layers, gen).to(self.device)
        hard_update(self.actor_target, self.actor)
        hard_update(self.critic_target, self.critic)
        self.actor_opt = FlatAdam(self.actor, lr=cfg.actor_lr)
        self.critic_opt = FlatAdam(self.critic, lr=cfg.critic_lr)
        self._rng = np.random.default_rng(s_act)
        self._init_replay(cfg.buffer_size, space.action_size, s_buf)
        self._init_learner()

    @torch.no_grad()
    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """``mu(obs)``, plus exploration noise (or a uniform action during warm-up) if ``explore``."""
        x = self._obs_tensor(obs)
        if explore and self.config.random_warmup and self.schedule.env_steps < self.config.warmup:
            return self._rng.uniform(self._low, self._high)
        a = self.actor(x)[0].cpu().numpy().astype(np.float64)
        if explore:
            a = np.clip(a + self._rng.normal(0.0, 1.0, a.shape) * self._noise_std, self._low, self._high)
        return a

    def _check_action(self, action: np.ndarray) -> np.ndarray:
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (self.space.action_size,):
            raise ValueError(f"action must have {self.space.action_size} components, got {a.shape}")
        return a

    def _store(self, t: Transition, action: np.ndarray) -> None:
        done = t.terminated or (t.truncated and self.config.truncation_is_terminal)
        self.buffer.add(t.obs, action, float(t.reward), t.next_obs, bool(done))

    def _gradient_step(self) -> dict[str, float]:
        cfg = self.config
        b, per = self._sample()
        good = self._finite_rows(b, per, b.obs, b.action, b.reward, b.next_obs, b.done)
        if good is None:
            return {}
        ok, t = good
        obs, act, rew, nxt, done, w = t(b.obs), t(b.action), t(b.reward), t(b.next_obs), t(b.done), t(b.weights)
        with torch.no_grad():
            y = rew + cfg.gamma * (1.0 - done) * self.critic_target(nxt, self.actor_target(nxt))
        q = self.critic(obs, act)
        td = q - y
        critic_loss = (w * td.pow(2)).mean()
        if not torch.isfinite(critic_loss):
            self.skipped_steps += 1
            return {}
        self._optimize(self.critic_opt, critic_loss, self.critic)

        actor_loss = -self.critic(obs, self.actor(obs)).mean()
        self._optimize(self.actor_opt, actor_loss, self.actor)

        soft_update(self.critic_target, self.critic, cfg.tau)
        soft_update(self.actor_target, self.actor, cfg.tau)
        if per:
            self._prioritized().update_priorities(b.indices[ok], td.detach().abs().cpu().numpy())
        self.grad_steps += 1
        return {
            "critic_loss": float(critic_loss.item()),
            "actor_loss": float(actor_loss.item()),
            "q_mean": float(q.detach().mean().item()),
        }

    # ------------------------------------------------------------------------- persistence
    def _space_state(self) -> dict[str, Any]:
        return {
            "obs_size": self.space.obs_size,
            "action_low": list(self.space.action_low),
            "action_high": list(self.space.action_high),
        }

    def _check_space(self, state: dict[str, Any]) -> None:
        theirs = (state["obs_size"], [float(x) for x in state["action_low"]], [float(x) for x in state["action_high"]])
        mine = (self.space.obs_size, list(self.space.action_low), list(self.space.action_high))
        if theirs != mine:
            raise ValueError(f"state is for obs_size, low, high = {theirs}; this agent has {mine}")

    def _learner_state(self) -> dict[str, Any]:
        return {
            "actor": clone_state(self.actor.state_dict()),
            "critic": clone_state(self.critic.state_dict()),
            "actor_target": clone_state(self.actor_target.state_dict()),
            "critic_target": clone_state(self.critic_target.state_dict()),
            "actor_opt": clone_state(self.actor_opt.state_dict()),
            "critic_opt": clone_state(self.critic_opt.state_dict()),
            "rng": self._rng.bit_generator.state,
            "buffer": self.buffer.state_dict(),
        }

    def _load_learner_state(self, state: dict[str, Any]) -> None:
        for name in ("actor", "critic", "actor_target", "critic_target"):
            getattr(self, name).load_state_dict(state[name])
        load_optimizer_state(self.actor_opt, state["actor_opt"])
        load_optimizer_state(self.critic_opt, state["critic_opt"])
        self._rng.bit_generator.state = state["rng"]
        self.buffer.load_state_dict(state["buffer"])
