"""MBPO: SAC trained on real rows and short rollouts of a learned ensemble model.

* The model: ``ensemble_size`` MLPs, each mapping a standardised ``(s, a)`` to a Gaussian over the
  state change and the reward (a mean and a log-variance, soft-bounded by learned limits whose
  spread is penalised with ``model_alpha``) and a termination logit. Trained every ``model_every``
  env steps on the real pool (Gaussian negative log-likelihood plus the termination's cross-entropy),
  ``model_updates_per_step`` minibatch steps per env step, so that no decision waits for a round.
* A rollout round then starts ``rollout_batch`` real states, acts with the current policy and takes
  ``rollout_length`` steps through a randomly drawn member, sampling its Gaussian; the rows go to a
  model pool that keeps the last ``model_pool_rounds`` rounds (flagged ``is_cf``: they are not real).
* Each SAC gradient step draws ``real_ratio`` of its batch from the real pool, the rest from the
  model pool (all real until the first round).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cea_ros.core.buffers import Batch, ReplayBuffer
from cea_ros.core.config import MBPOConfig
from cea_ros.core.networks import mlp
from cea_ros.core.sac import SACAgent
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.state_utils import clone_state, derive_seeds, load_optimizer_state
from cea_ros.core.updates import optimizer_step


class EnsembleModel(nn.Module):
    """``N`` probabilistic models of ``(s, a) -> (Δs, r, done)``."""

    in_mean: torch.Tensor
    in_std: torch.Tensor
    out_mean: torch.Tensor
    out_std: torch.Tensor

    def __init__(self, space: SpaceSpec, cfg: MBPOConfig, generator: torch.Generator) -> None:
        super().__init__()
        self.space = space
        self.n_out = space.obs_size + 1  # the state change and the reward
        n_in = space.obs_size + (space.action_n if space.discrete else space.action_size)
        sizes = [n_in, cfg.model_hidden, cfg.model_hidden, cfg.model_hidden, 2 * self.n_out + 1]
        self.members = nn.ModuleList(
            mlp(sizes, generator, last_bound=1.0 / math.sqrt(cfg.model_hidden)) for _ in range(cfg.ensemble_size)
        )
        self.max_logvar = nn.Parameter(torch.full((self.n_out,), 0.5))
        self.min_logvar = nn.Parameter(torch.full((self.n_out,), -10.0))
        for name, size in (("in_mean", n_in), ("in_std", n_in), ("out_mean", self.n_out), ("out_std", self.n_out)):
            self.register_buffer(name, torch.zeros(size) if name.endswith("mean") else torch.ones(size))

    def inputs(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``(s, a)`` as the members' input (a discrete action one-hot), not yet standardised."""
        a = F.one_hot(action[:, 0].long(), self.space.action_n).float() if self.space.discrete else action
        return torch.cat([obs, a], dim=-1)

    def forward(self, x: torch.Tensor, member: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Standardised target mean and log-variance, and the termination logit, of one member."""
        out = self.members[member]((x - self.in_mean) / self.in_std)
        mean, raw, logit = out[:, : self.n_out], out[:, self.n_out : 2 * self.n_out], out[:, -1]
        logvar = self.max_logvar - F.softplus(self.max_logvar - raw)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar, logit


class MBPOAgent(SACAgent):
    """MBPO implementing the :class:`~cea_ros.core.agent.Agent` protocol (over SAC, either action kind)."""

    kind = "mbpo"
    _SHAPE_FIELDS: tuple[str, ...] = (
        *SACAgent._SHAPE_FIELDS, "ensemble_size", "model_hidden", "model_pool_rounds", "rollout_batch",
    )  # fmt: skip
    config: MBPOConfig

    def __init__(
        self, space: SpaceSpec, config: MBPOConfig | None = None, seed: int = 0, device: torch.device | str = "cpu"
    ) -> None:
        cfg = config or MBPOConfig()
        super().__init__(space, cfg, seed, device)
        s_model, s_pool, s_roll = derive_seeds(seed + 7919, 3)
        self.model = EnsembleModel(space, cfg, torch.Generator().manual_seed(s_model)).to(self.device)
        self.model_opt = torch.optim.Adam(self.model.parameters(), lr=cfg.model_lr, foreach=True)
        cap = cfg.model_pool_rounds * cfg.rollout_batch * cfg.rollout_length
        self.model_pool = ReplayBuffer(cap, space.obs_size, space.action_size, s_pool)
        self._roll_gen = torch.Generator().manual_seed(s_roll)
        self.model_rounds = 0
        self.model_loss = float("nan")
        self._since_model = 0
        self._model_left = 0  # minibatch steps left in the round that is training

    def observe(self, transition: Any) -> None:
        """Store the real transition (as SAC) and count towards the next model round."""
        before = self.schedule.env_steps
        super().observe(transition)
        self._since_model += self.schedule.env_steps - before

    def update(self) -> dict[str, float]:
        """A model round when one is due (training, then rollouts), then SAC's gradient steps."""
        cfg = self.config
        due = self.schedule.env_steps >= max(cfg.warmup, cfg.batch_size) and self._since_model >= cfg.model_every
        if due and not self._model_left:
            self._since_model = 0
            self._model_left = cfg.model_updates
        if self._model_left:
            n = min(self._model_left, cfg.model_updates_per_step or cfg.model_updates)
            self.model_loss = self._train_model(n, first=self._model_left == cfg.model_updates)
            self._model_left -= n
            if not self._model_left:
                self._rollout()
                self.model_rounds += 1
        info = super().update()
        if info:
            info.update(
                model_loss=self.model_loss, model_rounds=float(self.model_rounds), n_model=float(len(self.model_pool))
            )
        return info

    # ----------------------------------------------------------------------------- the model
    def _real(self, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        b = self.buffer.gather(idx)
        dev = self.device
        return (torch.as_tensor(b.obs, device=dev), torch.as_tensor(b.action, device=dev),
                torch.as_tensor(b.reward, device=dev), torch.as_tensor(b.next_obs, device=dev),
                torch.as_tensor(b.done, device=dev))  # fmt: skip

    def _train_model(self, updates: int, first: bool = True) -> float:
        """``updates`` minibatch steps of the ensemble on the real pool (the round's ``first`` slice
        sets the standardisation from the data seen so far); returns the last minibatch's loss."""
        cfg, m = self.config, self.model
        real = np.flatnonzero(~self.buffer.is_cf[: self.buffer.size])
        if len(real) < 2:
            return float("nan")
        if first:
            obs, act, rew, nxt, _ = self._real(real)
            with torch.no_grad():
                x, y = m.inputs(obs, act), torch.cat([nxt - obs, rew.unsqueeze(1)], dim=1)
                m.in_mean.copy_(x.mean(0))
                m.in_std.copy_(x.std(0).clamp_min(1e-6))
                m.out_mean.copy_(y.mean(0))
                m.out_std.copy_(y.std(0).clamp_min(1e-6))
        loss = torch.zeros(())
        rng = self.buffer.rng
        for _ in range(updates):
            total = torch.zeros(())
            for k in range(cfg.ensemble_size):  # each member its own bootstrap minibatch
                idx = real[rng.integers(0, len(real), size=min(cfg.model_batch, len(real)))]
                o, a, r, n, d = self._real(idx)
                target = (torch.cat([n - o, r.unsqueeze(1)], dim=1) - m.out_mean) / m.out_std
                mean, logvar, logit = m(m.inputs(o, a), k)
                nll = (((mean - target) ** 2) * torch.exp(-logvar) + logvar).mean()
                total = total + nll + F.binary_cross_entropy_with_logits(logit, d)
            loss = total / cfg.ensemble_size + cfg.model_alpha * (m.max_logvar.sum() - m.min_logvar.sum())
            optimizer_step(self.model_opt, loss, m, 0.0)
        return float(loss.item())

    @torch.no_grad()
    def _rollout(self) -> None:
        """``rollout_batch`` real states through ``rollout_length`` model steps into the model pool."""
        cfg, m = self.config, self.model
        real = np.flatnonzero(~self.buffer.is_cf[: self.buffer.size])
        obs = self._real(real[self.buffer.rng.integers(0, len(real), size=cfg.rollout_batch)])[0]
        for _ in range(cfg.rollout_length):
            act = self._policy_action(obs)
            member = int(torch.randint(cfg.ensemble_size, (1,), generator=self._roll_gen).item())
            mean, logvar, logit = m(m.inputs(obs, act), member)
            noise = torch.randn(mean.shape, generator=self._roll_gen)
            y = (mean + noise * (0.5 * logvar).exp()) * m.out_std + m.out_mean
            nxt, rew, done = obs + y[:, :-1], y[:, -1], torch.sigmoid(logit) > 0.5
            ok = torch.isfinite(nxt).all(1) & torch.isfinite(rew)
            self.model_pool.add_batch(
                obs[ok].numpy(), act[ok].numpy(), rew[ok].numpy(), nxt[ok].numpy(), done[ok].float().numpy(), is_cf=True
            )
            keep = ok & ~done
            if not keep.any():
                break
            obs = nxt[keep]

    def _policy_action(self, obs: torch.Tensor) -> torch.Tensor:
        """Sampled policy actions for a batch of states, ``(B, action_size)``."""
        if self.space.discrete:
            probs, _ = self._policy(obs)
            return torch.multinomial(probs, 1, generator=self._roll_gen).float()
        action, _ = self.actor(obs, generator=self._roll_gen)
        return action

    # ----------------------------------------------------------------------------- SAC's batches
    def _sample(self) -> tuple[Batch, bool]:
        """``real_ratio`` real rows, the rest from the model pool (all real before the first round)."""
        cfg = self.config
        n_model = round(cfg.batch_size * (1 - cfg.real_ratio)) if len(self.model_pool) else 0
        real = self.buffer.sample(cfg.batch_size - n_model)
        if n_model == 0:
            return real, False
        fake = self.model_pool.sample(n_model)
        o, a, r, n, d, cf, w = (np.concatenate([x, y]) for x, y in zip(real[:-1], fake[:-1]))
        return Batch(o, a, r, n, d, cf, w, np.concatenate([real.indices, np.full(n_model, -1)])), False

    # ------------------------------------------------------------------------- persistence
    def _learner_state(self) -> dict[str, Any]:
        return {
            **super()._learner_state(),
            "model": clone_state(self.model.state_dict()),
            "model_opt": clone_state(self.model_opt.state_dict()),
            "model_pool": self.model_pool.state_dict(),
            "roll_gen": self._roll_gen.get_state(),
            "model_counters": [self.model_rounds, self._since_model, self.model_loss, self._model_left],
        }

    def _load_learner_state(self, state: dict[str, Any]) -> None:
        super()._load_learner_state(state)
        self.model.load_state_dict(state["model"])
        load_optimizer_state(self.model_opt, state["model_opt"])
        self.model_pool.load_state_dict(state["model_pool"])
        self._roll_gen.set_state(state["roll_gen"])
        rounds, since, loss, *left = state["model_counters"]  # states saved before slicing have no left
        self.model_rounds, self._since_model, self.model_loss = int(rounds), int(since), float(loss)
        self._model_left = int(left[0]) if left else 0
