"""Soft actor-critic for discrete (SAC-discrete) and box actions; PER and CEA optional.

* Twin critics ``Q1, Q2`` with soft-updated targets; the target of a row is
  ``r + gamma (1 - done) V'(s')`` with the soft value ``V'(s') = E_{a'~pi}[min Q'(s', a') - alpha log pi(a'|s')]``
  (discrete: the exact expectation over the actions feasible in ``s'``; box: one sampled action).
* Actor loss ``E_{a~pi}[alpha log pi(a|s) - min Q(s, a)]``; the temperature ``alpha = exp(log_alpha)``
  is tuned so that the policy's entropy tracks the target entropy (see :class:`SACConfig`).
* Discrete acting samples from the softmax policy over the feasible actions (greedy: its argmax);
  box acting samples the squashed Gaussian (greedy: its mean), rescaled to the action box.
* NaN/inf rows are dropped with a counter, as in the other backbones (:class:`OffPolicyAgent`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cea_ros.core.agent import Transition
from cea_ros.core.backbone import OffPolicyAgent
from cea_ros.core.config import SACConfig
from cea_ros.core.flat_adam import FlatAdam
from cea_ros.core.networks import BoxModule, mlp
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.state_utils import clone_state, derive_seeds, load_optimizer_state
from cea_ros.core.updates import hard_update, soft_update

_SHAPE_FIELDS: tuple[str, ...] = ("hidden", "hidden_layers", "buffer_size", "per")
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
"""Clamp of the Gaussian policy's log standard deviation (the SAC paper's code)."""


class GaussianActor(BoxModule):
    """``a = mid + half * tanh(u)``, ``u ~ N(mu(s), sigma(s)^2)``; returns the action and its log-density."""

    def __init__(
        self, obs_size: int, low: np.ndarray, high: np.ndarray, hidden: int, layers: int, generator: torch.Generator
    ) -> None:
        super().__init__(low, high)
        self.body = mlp([obs_size] + [hidden] * layers + [2 * len(low)], generator, last_bound=3e-3)

    def forward(
        self, obs: torch.Tensor, deterministic: bool = False, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Actions within the box, shape ``(B, dim)``, and ``log pi(a|s)``, shape ``(B,)``."""
        mu, log_std = self.body(obs).chunk(2, dim=-1)
        std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp()
        if deterministic:
            u = mu
        else:
            noise = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
            u = mu + std * noise
        t = torch.tanh(u)
        log_n = (-0.5 * ((u - mu) / std).pow(2) - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
        # change of variables through tanh (the stable form of log(1 - tanh(u)^2)) and the box scale
        log_jac = (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1) + self.half_width.log().sum()
        return self.center + self.half_width * t, log_n - log_jac


class _TwinQ(nn.Module):
    """Two critics: ``s -> Q(s, .)`` over the discrete actions, or ``(s, a) -> Q(s, a)`` for a box."""

    def __init__(self, space: SpaceSpec, hidden: int, layers: int, generator: torch.Generator) -> None:
        super().__init__()
        self.discrete = space.discrete
        if space.discrete:
            sizes = [space.obs_size] + [hidden] * layers + [space.action_n]
        else:
            sizes = [space.obs_size + space.action_size] + [hidden] * layers + [1]
            self.box = BoxModule(space.low_array(), space.high_array())
        self.q1 = mlp(sizes, generator, last_bound=3e-3)
        self.q2 = mlp(sizes, generator, last_bound=3e-3)

    def forward(self, obs: torch.Tensor, action: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Discrete: ``(B, n)`` each; box: ``(B,)`` each for the given actions."""
        if self.discrete:
            return self.q1(obs), self.q2(obs)
        assert action is not None
        x = torch.cat([obs, (action - self.box.center) / self.box.half_width], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class SACAgent(OffPolicyAgent):
    """SAC implementing the :class:`~cea_ros.core.agent.Agent` protocol (discrete or box actions)."""

    kind = "sac"
    _SHAPE_FIELDS = _SHAPE_FIELDS
    config: SACConfig

    def __init__(
        self,
        space: SpaceSpec,
        config: SACConfig | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        self.space = space
        self.config = cfg = config or SACConfig()
        self.device = torch.device(device)
        s_init, s_act, s_buf = derive_seeds(seed, 3)
        gen = torch.Generator().manual_seed(s_init)
        self._gen = torch.Generator().manual_seed(s_act)
        sizes = [space.obs_size] + [cfg.hidden] * cfg.hidden_layers
        self.actor: nn.Module
        if space.discrete:
            self.actor = mlp(sizes + [space.action_n], gen, last_bound=3e-3).to(self.device)
            self.target_entropy = cfg.target_entropy_ratio * math.log(space.action_n)
        else:
            low, high = space.low_array(), space.high_array()
            self.actor = GaussianActor(space.obs_size, low, high, cfg.hidden, cfg.hidden_layers, gen).to(self.device)
            self.target_entropy = -float(space.action_size)
        self.critic = _TwinQ(space, cfg.hidden, cfg.hidden_layers, gen).to(self.device)
        self.critic_target = _TwinQ(space, cfg.hidden, cfg.hidden_layers, gen).to(self.device)
        hard_update(self.critic_target, self.critic)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), device=self.device, requires_grad=True)
        self.actor_opt = FlatAdam(self.actor, lr=cfg.actor_lr)
        self.critic_opt = FlatAdam(self.critic, lr=cfg.critic_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr, foreach=True)
        self._init_replay(cfg.buffer_size, space.action_size, s_buf)
        self._init_learner()

    # ----------------------------------------------------------------- acting and recording
    def _policy(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Discrete: probabilities and log-probabilities over the feasible actions, ``(B, n)``
        (infeasible actions get probability 0 and log-probability 0, so products with them vanish)."""
        logits = self.actor(obs)
        feasible = None
        if self.space.action_mask:
            feasible = torch.as_tensor(self.space.feasible(obs.detach().cpu().numpy()), device=self.device)
            logits = logits.masked_fill(~feasible, -torch.inf)
        logp = F.log_softmax(logits, dim=-1)
        probs = logp.exp()
        if feasible is not None:
            logp = logp.masked_fill(~feasible, 0.0)
        return probs, logp

    @torch.no_grad()
    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """A sample of the policy (``explore``) or its mode; discrete: shape ``(1,)``."""
        x = self._obs_tensor(obs)
        if self.space.discrete:
            probs, _ = self._policy(x)
            if explore:
                a = torch.multinomial(probs, 1, generator=self._gen)[0, 0]
            else:
                a = probs.argmax(dim=1)[0]
            return np.array([float(a.item())])
        action, _ = self.actor(x, deterministic=not explore, generator=self._gen)
        return action[0].cpu().numpy().astype(np.float64)

    def _check_action(self, action: np.ndarray) -> Any:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if self.space.discrete:
            k = float(a[0]) if a.size == 1 else math.nan
            if not (k == int(k) and 0 <= int(k) < self.space.action_n):
                raise ValueError(f"discrete action must be an index in [0, {self.space.action_n}), got {action!r}")
            return np.array([k], dtype=np.float32)
        if a.shape != (self.space.action_size,):
            raise ValueError(f"action must have {self.space.action_size} components, got {a.shape}")
        return a.astype(np.float32)

    def _store(self, t: Transition, action: np.ndarray) -> None:
        self.buffer.add(t.obs, action, float(t.reward), t.next_obs, bool(t.terminated))

    # ----------------------------------------------------------------------------- learning
    @property
    def alpha(self) -> float:
        """The current temperature."""
        return float(self.log_alpha.exp().item())

    def _gradient_step(self) -> dict[str, float]:
        cfg = self.config
        b, per = self._sample()
        good = self._finite_rows(b, per, b.obs, b.action, b.reward, b.next_obs, b.done)
        if good is None:
            return {}
        ok, t = good
        obs, rew, nxt, done, w = t(b.obs), t(b.reward), t(b.next_obs), t(b.done), t(b.weights)
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            if self.space.discrete:
                p_next, logp_next = self._policy(nxt)
                q1n, q2n = self.critic_target(nxt)
                v_next = (p_next * (torch.min(q1n, q2n) - alpha * logp_next)).sum(-1)
            else:
                a_next, logp_next = self.actor(nxt, generator=self._gen)
                q1n, q2n = self.critic_target(nxt, a_next)
                v_next = torch.min(q1n, q2n) - alpha * logp_next
            y = rew + cfg.gamma * (1.0 - done) * v_next
        if self.space.discrete:
            idx = t(b.action[:, 0].astype(np.int64)).unsqueeze(1)
            q1_all, q2_all = self.critic(obs)
            q1, q2 = q1_all.gather(1, idx).squeeze(1), q2_all.gather(1, idx).squeeze(1)
        else:
            q1, q2 = self.critic(obs, t(b.action))
        td1, td2 = q1 - y, q2 - y
        critic_loss = (w * (td1.pow(2) + td2.pow(2))).mean()
        if not torch.isfinite(critic_loss):
            self.skipped_steps += 1
            return {}
        self._optimize(self.critic_opt, critic_loss, self.critic)

        if self.space.discrete:
            probs, logp = self._policy(obs)
            with torch.no_grad():
                q1p, q2p = self.critic(obs)
            actor_loss = (probs * (alpha * logp - torch.min(q1p, q2p))).sum(-1).mean()
            entropy = -(probs * logp).sum(-1).detach()
        else:
            a_new, logp_new = self.actor(obs, generator=self._gen)
            q1p, q2p = self.critic(obs, a_new)
            actor_loss = (alpha * logp_new - torch.min(q1p, q2p)).mean()
            entropy = -logp_new.detach()
        self._optimize(self.actor_opt, actor_loss, self.actor)  # (the critics' gradients from this
        # loss are cleared by their optimiser's next zero_grad)

        alpha_loss = (self.log_alpha.exp() * (entropy - self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()

        soft_update(self.critic_target, self.critic, cfg.tau)
        if per:
            prio = 0.5 * (td1.detach().abs() + td2.detach().abs())
            self._prioritized().update_priorities(b.indices[ok], prio.cpu().numpy())
        self.grad_steps += 1
        return {
            "critic_loss": float(critic_loss.item()),
            "actor_loss": float(actor_loss.item()),
            "alpha": self.alpha,
            "entropy": float(entropy.mean().item()),
            "q_mean": float(q1.detach().mean().item()),
        }

    # ------------------------------------------------------------------------- persistence
    def _space_state(self) -> dict[str, Any]:
        return {
            "obs_size": self.space.obs_size,
            "action_kind": self.space.action_kind,
            "action_n": self.space.action_n,
            "action_low": list(self.space.action_low),
            "action_high": list(self.space.action_high),
        }

    def _check_space(self, state: dict[str, Any]) -> None:
        keys = ("obs_size", "action_kind", "action_n")
        theirs = tuple(state[k] for k in keys) + ([float(x) for x in state["action_low"]],)
        mine = tuple(getattr(self.space, k) for k in keys) + (list(self.space.action_low),)
        if theirs != mine or [float(x) for x in state["action_high"]] != list(self.space.action_high):
            raise ValueError(f"state is for the space {theirs}; this agent has {mine}")

    def _learner_state(self) -> dict[str, Any]:
        return {
            "actor": clone_state(self.actor.state_dict()),
            "critic": clone_state(self.critic.state_dict()),
            "critic_target": clone_state(self.critic_target.state_dict()),
            "log_alpha": self.log_alpha.detach().cpu().clone(),
            "actor_opt": clone_state(self.actor_opt.state_dict()),
            "critic_opt": clone_state(self.critic_opt.state_dict()),
            "alpha_opt": clone_state(self.alpha_opt.state_dict()),
            "rng": self._gen.get_state(),
            "buffer": self.buffer.state_dict(),
        }

    def _load_learner_state(self, state: dict[str, Any]) -> None:
        for name in ("actor", "critic", "critic_target"):
            getattr(self, name).load_state_dict(state[name])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        load_optimizer_state(self.actor_opt, state["actor_opt"])
        load_optimizer_state(self.critic_opt, state["critic_opt"])
        load_optimizer_state(self.alpha_opt, state["alpha_opt"])
        self._gen.set_state(state["rng"])
        self.buffer.load_state_dict(state["buffer"])
