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
from cea_ros.core.buffers import PrioritizedReplayBuffer, ReplayBuffer
from cea_ros.core.config import DDPGConfig, config_to_dict
from cea_ros.core.networks import (
    Actor,
    AugmenterLike,
    Critic,
    UpdateSchedule,
    clone_state,
    derive_seeds,
    finite_rows,
    hard_update,
    load_optimizer_state,
    saveable,
    soft_update,
    transition_is_finite,
)
from cea_ros.core.spaces import SpaceSpec

_SHAPE_FIELDS = ("hidden", "hidden_layers", "buffer_size", "per")


class DDPGAgent:
    """DDPG implementing the :class:`~cea_ros.core.agent.Agent` protocol."""

    def __init__(
        self,
        space: SpaceSpec,
        config: DDPGConfig | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        if space.discrete:
            raise ValueError(
                "DDPG needs a box action space; this space is discrete: use an rdqn algo"
            )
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
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, foreach=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, foreach=True)
        self._rng = np.random.default_rng(s_act)
        self.buffer: ReplayBuffer
        a = space.action_size
        if cfg.per:
            self.buffer = PrioritizedReplayBuffer(
                cfg.buffer_size, space.obs_size, a, s_buf, cfg.alpha, cfg.beta, cfg.prior_eps
            )
        else:
            self.buffer = ReplayBuffer(cfg.buffer_size, space.obs_size, a, s_buf)
        self.schedule = UpdateSchedule(max(cfg.warmup, cfg.batch_size), cfg.train_every, cfg.gradient_steps)
        self.augmenter: AugmenterLike | None = None
        self.grad_steps = 0
        self.nonfinite_rows = 0
        self.skipped_steps = 0
        self.rejected_transitions = 0
        self.aug_info: dict[str, float] = {}
        """The augmenter's latest report (diagnostics only), merged into :meth:`update`'s result."""

    def attach_augmenter(self, augmenter: AugmenterLike) -> None:
        """Attach a CEA augmenter that writes counterfactual rows into :attr:`buffer`."""
        self.augmenter = augmenter

    @torch.no_grad()
    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """``mu(obs)``, plus exploration noise (or a uniform action during warm-up) if ``explore``."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device).view(1, -1)
        if x.shape[1] != self.space.obs_size or not torch.isfinite(x).all():
            raise ValueError(f"observation must be {self.space.obs_size} finite numbers, got {obs!r}")
        if explore and self.config.random_warmup and self.schedule.env_steps < self.config.warmup:
            return self._rng.uniform(self._low, self._high)
        a = self.actor(x)[0].cpu().numpy().astype(np.float64)
        if explore:
            a = np.clip(a + self._rng.normal(0.0, 1.0, a.shape) * self._noise_std, self._low, self._high)
        return a

    def observe(self, transition: Transition) -> None:
        """Store a real transition, then let the augmenter run."""
        t = transition
        if not transition_is_finite(t):
            self.rejected_transitions += 1
            return
        a = np.asarray(t.action, dtype=np.float32).reshape(-1)
        if a.shape != (self.space.action_size,):
            raise ValueError(f"action must have {self.space.action_size} components, got {a.shape}")
        self.buffer.add(t.obs, a, float(t.reward), t.next_obs, bool(t.terminated))
        self.schedule.observed()
        if self.augmenter is not None:
            self.aug_info = dict(self.augmenter.on_env_step(t))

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
        cfg = self.config
        per = isinstance(self.buffer, PrioritizedReplayBuffer)
        if per and cfg.beta_anneal_steps > 0:
            frac = min(1.0, self.grad_steps / cfg.beta_anneal_steps)
            self.buffer.beta = cfg.beta + frac * (1.0 - cfg.beta)
        b = self.buffer.sample(cfg.batch_size)
        ok = finite_rows(b.obs, b.action, b.reward, b.next_obs, b.done)
        if not ok.all():
            self.nonfinite_rows += int((~ok).sum())
            if per:
                self.buffer.update_priorities(b.indices[~ok], np.zeros(int((~ok).sum())))
            if not ok.any():
                self.skipped_steps += 1
                return {}
        dev = self.device

        def t(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(x[ok], device=dev)

        obs, act, rew, nxt, done, w = t(b.obs), t(b.action), t(b.reward), t(b.next_obs), t(b.done), t(b.weights)
        with torch.no_grad():
            y = rew + cfg.gamma * (1.0 - done) * self.critic_target(nxt, self.actor_target(nxt))
        q = self.critic(obs, act)
        td = q - y
        critic_loss = (w * td.pow(2)).mean()
        if not torch.isfinite(critic_loss):
            self.skipped_steps += 1
            return {}
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        if cfg.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
        self.critic_opt.step()

        actor_loss = -self.critic(obs, self.actor(obs)).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        if cfg.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
        self.actor_opt.step()

        soft_update(self.critic_target, self.critic, cfg.tau)
        soft_update(self.actor_target, self.actor, cfg.tau)
        if per:
            self.buffer.update_priorities(b.indices[ok], td.detach().abs().cpu().numpy())
        self.grad_steps += 1
        return {
            "critic_loss": float(critic_loss.item()),
            "actor_loss": float(actor_loss.item()),
            "q_mean": float(q.detach().mean().item()),
        }

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers, RNG, buffer, counters, augmenter (copies; tensors + plain Python)."""
        return {
            "kind": "ddpg",
            "obs_size": self.space.obs_size,
            "action_low": list(self.space.action_low),
            "action_high": list(self.space.action_high),
            "config": config_to_dict(self.config),
            "actor": clone_state(self.actor.state_dict()),
            "critic": clone_state(self.critic.state_dict()),
            "actor_target": clone_state(self.actor_target.state_dict()),
            "critic_target": clone_state(self.critic_target.state_dict()),
            "actor_opt": clone_state(self.actor_opt.state_dict()),
            "critic_opt": clone_state(self.critic_opt.state_dict()),
            "rng": self._rng.bit_generator.state,
            "buffer": self.buffer.state_dict(),
            "schedule": self.schedule.state_dict(),
            "counters": {
                "grad_steps": self.grad_steps,
                "nonfinite_rows": self.nonfinite_rows,
                "skipped_steps": self.skipped_steps,
                "rejected_transitions": self.rejected_transitions,
            },
            "augmenter": None if self.augmenter is None else saveable(self.augmenter.state_dict()),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`; refuses a state of another space or network shape."""
        if state.get("kind") != "ddpg":
            raise ValueError(f"state is of a {state.get('kind')!r} agent, not 'ddpg'")
        theirs = (state["obs_size"], [float(x) for x in state["action_low"]], [float(x) for x in state["action_high"]])
        mine = (self.space.obs_size, list(self.space.action_low), list(self.space.action_high))
        if theirs != mine:
            raise ValueError(
                f"state is for obs_size, low, high = {theirs}; this agent has {mine}"
            )
        cfg = config_to_dict(self.config)
        for k in _SHAPE_FIELDS:
            if state["config"][k] != cfg[k]:
                raise ValueError(f"state has {k}={state['config'][k]!r}, this agent {k}={cfg[k]!r}")
        if (state["augmenter"] is None) != (self.augmenter is None):
            raise ValueError("state and agent disagree on CEA: build the agent with the checkpoint's algo")
        for name in ("actor", "critic", "actor_target", "critic_target"):
            getattr(self, name).load_state_dict(state[name])
        load_optimizer_state(self.actor_opt, state["actor_opt"])
        load_optimizer_state(self.critic_opt, state["critic_opt"])
        self._rng.bit_generator.state = state["rng"]
        self.buffer.load_state_dict(state["buffer"])
        self.schedule.load_state_dict(state["schedule"])
        c = state["counters"]
        self.grad_steps = int(c["grad_steps"])
        self.nonfinite_rows = int(c["nonfinite_rows"])
        self.skipped_steps = int(c["skipped_steps"])
        self.rejected_transitions = int(c["rejected_transitions"])
        if self.augmenter is not None:
            self.augmenter.load_state_dict(state["augmenter"])
