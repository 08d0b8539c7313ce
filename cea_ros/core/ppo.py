"""PPO (clipped surrogate, GAE) for discrete and box actions, on-policy, behind the Agent protocol.

* :meth:`PPOAgent.observe` appends a transition to the rollout; :meth:`PPOAgent.update` learns
  once ``rollout_steps`` are in (``epochs`` passes of minibatches) and starts a new rollout. The
  old log-probabilities are those of the policy when the update starts, so nothing has to travel
  with the action. The update's minibatch steps are spread over the next env steps
  (``minibatches_per_step``; 0 does the whole update in one call). The first transitions of the
  next rollout (10 of 2048 with the defaults) are then acted by the policy being updated, while
  their old log-probabilities come from the policy at the next update's start: a small
  approximation, the price of never holding a decision for the whole update.
* Advantages: GAE over each chain of consecutive transitions; the chain is cut where an episode
  ends or where a transition's next state is not the following transition's state (a step the
  stack skipped), and it bootstraps from ``V(s')`` unless the episode terminated.
* Discrete: a softmax over the feasible actions (the spec's action mask). Box: a tanh-squashed
  Gaussian with a state-independent spread, so the exact log-density of any executed action in
  the box is known.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cea_ros.core.agent import Transition
from cea_ros.core.config import PPOConfig, config_to_dict
from cea_ros.core.finite import transition_is_finite
from cea_ros.core.flat_adam import FlatAdam
from cea_ros.core.networks import BoxModule, mlp
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.state_utils import clone_state, derive_seeds, load_optimizer_state
from cea_ros.core.updates import optimizer_step

_SHAPE_FIELDS = ("hidden", "hidden_layers", "rollout_steps")
_EDGE = 1e-6
"""How far inside the box an executed action is taken before the inverse squash."""


class SquashedGaussian(BoxModule):
    """``a = mid + half * tanh(u)``, ``u ~ N(mu(s), exp(log_std)^2)`` with one learned ``log_std``."""

    def __init__(
        self, obs_size: int, low: np.ndarray, high: np.ndarray, hidden: int, layers: int, init_log_std: float,
        generator: torch.Generator,
    ) -> None:  # fmt: skip
        super().__init__(low, high)
        self.body = mlp([obs_size] + [hidden] * layers + [len(low)], generator, last_bound=3e-3)
        self.log_std = nn.Parameter(torch.full((len(low),), float(init_log_std)))

    def sample(self, obs: torch.Tensor, deterministic: bool, generator: torch.Generator) -> torch.Tensor:
        """Actions within the box, ``(B, dim)``."""
        mu = self.body(obs)
        u = mu if deterministic else mu + self.log_std.exp() * torch.randn(mu.shape, generator=generator)
        return self.center + self.half_width * torch.tanh(u)

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``log pi(a|s)`` of executed actions, ``(B,)``, and the Gaussian's entropy before the squash."""
        mu, std = self.body(obs), self.log_std.exp()
        y = ((action - self.center) / self.half_width).clamp(-1 + _EDGE, 1 - _EDGE)
        u = torch.atanh(y)
        log_n = (-0.5 * ((u - mu) / std).pow(2) - self.log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_jac = (torch.log1p(-y.pow(2)) + self.half_width.log()).sum(-1)
        entropy = (0.5 + 0.5 * math.log(2 * math.pi) + self.log_std).sum().expand(len(obs))
        return log_n - log_jac, entropy


class PPOAgent:
    """PPO implementing the :class:`~cea_ros.core.agent.Agent` protocol (discrete or box actions)."""

    kind = "ppo"

    def __init__(
        self, space: SpaceSpec, config: PPOConfig | None = None, seed: int = 0, device: torch.device | str = "cpu"
    ) -> None:
        self.space = space
        self.config = cfg = config or PPOConfig()
        self.device = torch.device(device)
        s_init, s_act, s_batch = derive_seeds(seed, 3)
        gen = torch.Generator().manual_seed(s_init)
        self._gen = torch.Generator().manual_seed(s_act)
        self._rng = np.random.default_rng(s_batch)
        body = [space.obs_size] + [cfg.hidden] * cfg.hidden_layers
        self.actor: nn.Module
        if space.discrete:
            self.actor = mlp(body + [space.action_n], gen, last_bound=3e-3).to(self.device)
        else:
            low, high = space.low_array(), space.high_array()
            self.actor = SquashedGaussian(
                space.obs_size, low, high, cfg.hidden, cfg.hidden_layers, cfg.init_log_std, gen
            ).to(self.device)
        self.critic = mlp(body + [1], gen, last_bound=1.0 / math.sqrt(cfg.hidden)).to(self.device)
        self.actor_opt = FlatAdam(self.actor, lr=cfg.actor_lr)
        self.critic_opt = FlatAdam(self.critic, lr=cfg.critic_lr)
        self.rollout: list[Transition] = []
        self._pending: dict[str, Any] | None = None  # the rollout update in progress
        self.updates = 0
        self.grad_steps = 0
        self.rejected_transitions = 0

    # ----------------------------------------------------------------- acting and recording
    def _obs_tensor(self, obs: np.ndarray) -> torch.Tensor:
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device).view(-1, self.space.obs_size)
        if not torch.isfinite(x).all():
            raise ValueError(f"observation must be {self.space.obs_size} finite numbers, got {obs!r}")
        return x

    def _logits(self, obs: torch.Tensor) -> torch.Tensor:
        logits = self.actor(obs)
        if self.space.action_mask:
            feasible = torch.as_tensor(self.space.feasible(obs.cpu().numpy()), device=self.device)
            logits = logits.masked_fill(~feasible, -torch.inf)
        return logits

    @torch.no_grad()
    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """A sample of the policy (``explore``) or its mode; discrete: shape ``(1,)``."""
        x = self._obs_tensor(obs)
        if x.shape[0] != 1:
            raise ValueError(f"observation must be {self.space.obs_size} finite numbers, got {obs!r}")
        if self.space.discrete:
            probs = F.softmax(self._logits(x), dim=-1)
            a = torch.multinomial(probs, 1, generator=self._gen)[0, 0] if explore else probs.argmax(dim=1)[0]
            return np.array([float(a.item())])
        return self._gaussian().sample(x, not explore, self._gen)[0].cpu().numpy().astype(np.float64)

    def observe(self, transition: Transition) -> None:
        """Append a (finite) transition to the rollout; a non-finite one is counted and dropped."""
        if not transition_is_finite(transition):
            self.rejected_transitions += 1
            return
        a = np.asarray(transition.action, dtype=np.float64).reshape(-1)
        if self.space.discrete:
            if not (a.size == 1 and a[0] == int(a[0]) and 0 <= int(a[0]) < self.space.action_n):
                raise ValueError(f"discrete action must be an index in [0, {self.space.action_n}), got {a}")
        elif a.shape != (self.space.action_size,):
            raise ValueError(f"action must have {self.space.action_size} components, got {a.shape}")
        self.rollout.append(transition)

    # ----------------------------------------------------------------------------- learning
    def _log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.space.discrete:
            logp_all = F.log_softmax(self._logits(obs), dim=-1)
            probs = logp_all.exp()
            entropy = -(probs * logp_all.masked_fill(probs == 0, 0.0)).sum(-1)
            return logp_all.gather(1, act.long().view(-1, 1)).squeeze(1), entropy
        return self._gaussian().log_prob(obs, act)

    def _gaussian(self) -> SquashedGaussian:
        assert isinstance(self.actor, SquashedGaussian), "a box agent's actor"
        return self.actor

    def _advantages(self, obs: np.ndarray, nxt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """GAE advantages and the critic's return targets of the rollout."""
        cfg = self.config
        with torch.no_grad():
            v = self.critic(torch.as_tensor(obs, device=self.device)).squeeze(-1).cpu().numpy()
            v_next = self.critic(torch.as_tensor(nxt, device=self.device)).squeeze(-1).cpu().numpy()
        n = len(self.rollout)
        rew = np.array([t.reward for t in self.rollout], dtype=np.float32)
        term = np.array([t.terminated for t in self.rollout], dtype=np.float32)
        cut = np.array([t.terminated or t.truncated for t in self.rollout])
        cut[:-1] |= ~np.all(nxt[:-1] == obs[1:], axis=1)  # not consecutive: a step is missing
        delta = rew + cfg.gamma * (1.0 - term) * v_next - v
        adv = np.zeros(n, dtype=np.float32)
        running = 0.0
        for i in range(n - 1, -1, -1):
            running = delta[i] + (0.0 if cut[i] else cfg.gamma * cfg.gae_lambda * running)
            adv[i] = running
        return adv, adv + v

    def update(self) -> dict[str, float]:
        """Learn from the rollout once it holds ``rollout_steps`` transitions, up to
        ``minibatches_per_step`` minibatch steps per call; else do nothing."""
        cfg = self.config
        info: dict[str, float] = {}
        if self._pending is not None and len(self.rollout) >= cfg.rollout_steps:
            info = self._continue_update(math.inf)  # the next rollout is full: never fall behind
        if self._pending is None and len(self.rollout) >= cfg.rollout_steps:
            self._pending = self._start_update()
        if self._pending is not None:
            info = self._continue_update(cfg.minibatches_per_step or math.inf) or info
        if not info:
            return {}
        return {**info, "updates": float(self.updates), "grad_steps": float(self.grad_steps)}

    def _start_update(self) -> dict[str, Any]:
        """Freeze the full rollout into an update (advantages, targets, old log-probabilities) and
        start the next rollout."""
        obs = np.stack([t.obs for t in self.rollout]).astype(np.float32)
        nxt = np.stack([t.next_obs for t in self.rollout]).astype(np.float32)
        act = np.stack([np.asarray(t.action, dtype=np.float32).reshape(-1) for t in self.rollout])
        adv, ret = self._advantages(obs, nxt)
        dev = self.device
        obs_t, act_t = torch.as_tensor(obs, device=dev), torch.as_tensor(act, device=dev)
        if self.space.discrete:
            act_t = act_t[:, 0]
        with torch.no_grad():
            old_logp, _ = self._log_prob(obs_t, act_t)
        self.rollout = []
        return {
            "obs": obs_t,
            "act": act_t,
            "adv": torch.as_tensor(adv, device=dev),
            "ret": torch.as_tensor(ret, device=dev),
            "old_logp": old_logp,
            "epoch": 0,
            "start": 0,
            "order": self._rng.permutation(len(obs)),
        }

    def _continue_update(self, budget: float) -> dict[str, float]:
        """Up to ``budget`` minibatch steps of the update in progress; the last step's stats."""
        cfg, u = self.config, self._pending
        assert u is not None
        n = len(u["obs"])
        info: dict[str, float] = {}
        done = 0
        while done < budget:
            idx = torch.as_tensor(u["order"][u["start"] : u["start"] + cfg.minibatch_size], device=self.device)
            u["start"] += cfg.minibatch_size
            info = self._minibatch_step(u, idx)
            done += 1
            if u["start"] + cfg.minibatch_size > n:  # the epoch is over
                u["epoch"] += 1
                if u["epoch"] >= cfg.epochs:
                    self._pending = None
                    self.updates += 1
                    return info
                u["start"], u["order"] = 0, self._rng.permutation(n)
        return info

    def _minibatch_step(self, u: dict[str, Any], idx: torch.Tensor) -> dict[str, float]:
        cfg = self.config
        a = u["adv"][idx]
        a = (a - a.mean()) / (a.std() + 1e-8)
        logp, entropy = self._log_prob(u["obs"][idx], u["act"][idx])
        ratio = (logp - u["old_logp"][idx]).exp()
        surrogate = torch.min(ratio * a, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a)
        actor_loss = -surrogate.mean() - cfg.entropy_coef * entropy.mean()
        critic_loss = F.mse_loss(self.critic(u["obs"][idx]).squeeze(-1), u["ret"][idx])
        optimizer_step(self.actor_opt, actor_loss, self.actor, cfg.max_grad_norm)
        optimizer_step(self.critic_opt, critic_loss, self.critic, cfg.max_grad_norm)
        self.grad_steps += 1
        return {
            "actor_loss": float(actor_loss.item()),
            "critic_loss": float(critic_loss.item()),
            "entropy": float(entropy.mean().item()),
            "clip_fraction": float(((ratio - 1).abs() > cfg.clip).float().mean().item()),
        }

    # ------------------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers, RNG states, counters and the rollout in progress (copies)."""
        roll = self.rollout
        return {
            "kind": self.kind,
            "space": [self.space.obs_size, self.space.action_kind, self.space.action_n],
            "config": config_to_dict(self.config),
            "actor": clone_state(self.actor.state_dict()),
            "critic": clone_state(self.critic.state_dict()),
            "actor_opt": clone_state(self.actor_opt.state_dict()),
            "critic_opt": clone_state(self.critic_opt.state_dict()),
            "gen": self._gen.get_state(),
            "rng": self._rng.bit_generator.state,
            "counters": [self.updates, self.grad_steps, self.rejected_transitions],
            "pending": None if self._pending is None else _pending_state(self._pending),
            "rollout": {
                "obs": torch.as_tensor(np.array([t.obs for t in roll], dtype=np.float64)),
                "action": torch.as_tensor(np.array([np.asarray(t.action).reshape(-1) for t in roll], dtype=np.float64)),
                "reward": [float(t.reward) for t in roll],
                "next_obs": torch.as_tensor(np.array([t.next_obs for t in roll], dtype=np.float64)),
                "terminated": [bool(t.terminated) for t in roll],
                "truncated": [bool(t.truncated) for t in roll],
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`; refuses a state of another space or network shape."""
        if state.get("kind") != self.kind:
            raise ValueError(f"state is of a {state.get('kind')!r} agent, not {self.kind!r}")
        mine = [self.space.obs_size, self.space.action_kind, self.space.action_n]
        if list(state["space"]) != mine:
            raise ValueError(f"state is for the space {list(state['space'])}; this agent has {mine}")
        for k in _SHAPE_FIELDS:
            if state["config"][k] != getattr(self.config, k):
                raise ValueError(f"state has {k}={state['config'][k]!r}, this agent {k}={getattr(self.config, k)!r}")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        load_optimizer_state(self.actor_opt, state["actor_opt"])
        load_optimizer_state(self.critic_opt, state["critic_opt"])
        self._gen.set_state(state["gen"])
        self._rng.bit_generator.state = state["rng"]
        self.updates, self.grad_steps, self.rejected_transitions = (int(x) for x in state["counters"])
        pending = state.get("pending")  # states saved before updates were spread have none
        self._pending = None if pending is None else _load_pending(pending, self.device)
        r = state["rollout"]
        self.rollout = [
            Transition(o.numpy(), a.numpy(), rew, n.numpy(), term, trunc)
            for o, a, rew, n, term, trunc in zip(
                r["obs"], r["action"], r["reward"], r["next_obs"], r["terminated"], r["truncated"]
            )
        ]


def _pending_state(u: dict[str, Any]) -> dict[str, Any]:
    """An update in progress as a checkpoint holds it (tensors and ints; copies)."""
    return {
        **{k: u[k].detach().cpu().clone() for k in ("obs", "act", "adv", "ret", "old_logp")},
        "order": torch.as_tensor(u["order"]),
        "position": [int(u["epoch"]), int(u["start"])],
    }


def _load_pending(state: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """The update in progress from :func:`_pending_state`."""
    u: dict[str, Any] = {k: state[k].to(device) for k in ("obs", "act", "adv", "ret", "old_logp")}
    u["order"] = state["order"].numpy()
    u["epoch"], u["start"] = (int(x) for x in state["position"])
    return u
