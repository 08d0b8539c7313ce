"""Rainbow DQN for discrete actions: dueling, noisy nets, C51, n-step, double Q; PER optional.

Replay layout (how counterfactual 1-step rows coexist with n-step returns):

* ``buffer`` (uniform or prioritised) holds **1-step** rows: every real transition as soon as it
  is observed, and the counterfactual rows the CEA augmenter writes into it. This is the buffer
  the augmenter sees; sampling (and PER) runs over it.
* ``nstep_buffer`` (when ``n_step > 1``) holds the **n-step** view of real rows only, each with its
  discount ``gamma^k`` (see :mod:`cea_ros.core.buffers.nstep`); ``nstep_link[slot]`` is the slot
  of the n-step row that belongs to the 1-step row in ``slot`` (-1: none).
* A sampled row's loss is the 1-step C51 loss plus the n-step C51 loss (as in the Rainbow code
  the CEA authors build on). A counterfactual row, or a real row whose n-step row is not complete
  yet, has no n-step view: its n-step target is its own 1-step target (discount ``gamma``).

Exploration is by the noisy layers only (no epsilon): ``act(explore=True)`` uses the current
noise, ``act(explore=False)`` the mean weights. The noise is redrawn after every gradient step.
Batches are checked before they reach the networks: rows holding NaN/inf are **dropped with a
counter** (``nonfinite_rows``; their PER priority is set to the minimum) and a step whose rows are
all bad is skipped (``skipped_steps``); real transitions that are not finite are not stored
(``rejected_transitions``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from cea_ros.core.agent import Transition
from cea_ros.core.buffers import (
    NStepAccumulator,
    NStepReplayBuffer,
    NStepTransition,
    PrioritizedReplayBuffer,
    ReplayBuffer,
)
from cea_ros.core.config import RainbowConfig, config_to_dict
from cea_ros.core.networks import (
    AugmenterLike,
    RainbowNet,
    UpdateSchedule,
    clone_state,
    derive_seeds,
    finite_rows,
    hard_update,
    load_optimizer_state,
    saveable,
    transition_is_finite,
)
from cea_ros.core.spaces import SpaceSpec

_SHAPE_FIELDS = ("hidden", "atoms", "n_step", "memory_size", "per")
"""Config fields a saved state must share with the agent loading it."""


@torch.no_grad()
def project_distribution(
    next_p: torch.Tensor, reward: torch.Tensor, done: torch.Tensor, discount: torch.Tensor, v_min: float, v_max: float
) -> torch.Tensor:
    """Project ``r + discount (1 - done) z`` (``z`` the atoms, with probabilities ``next_p``) onto
    the atoms (C51, Bellemare et al. 2017): each shifted atom's mass is split between its two
    neighbours in proportion to closeness, after clamping to ``[v_min, v_max]``.

    ``next_p`` is ``(B, atoms)``; ``reward``, ``done``, ``discount`` are ``(B,)``. Returns ``(B, atoms)``.
    """
    n, atoms = next_p.shape
    dev = next_p.device
    support = torch.linspace(v_min, v_max, atoms, device=dev)
    dz = (v_max - v_min) / (atoms - 1)
    tz = reward[:, None] + (1.0 - done[:, None]) * discount[:, None] * support[None, :]
    pos = (tz.clamp(v_min, v_max) - v_min) / dz
    lo = pos.floor().long()
    hi = pos.ceil().long()
    # a shifted atom that lands exactly on an atom would get no mass (hi - pos = pos - lo = 0)
    lo[(hi > 0) & (lo == hi)] -= 1
    hi[(lo < atoms - 1) & (lo == hi)] += 1
    proj = torch.zeros(n * atoms, device=dev)
    offset = (torch.arange(n, device=dev) * atoms)[:, None]
    proj.index_add_(0, (lo + offset).view(-1), (next_p * (hi.float() - pos)).view(-1))
    proj.index_add_(0, (hi + offset).view(-1), (next_p * (pos - lo.float())).view(-1))
    return proj.view(n, atoms)


class RainbowAgent:
    """Rainbow DQN implementing the :class:`~cea_ros.core.agent.Agent` protocol."""

    def __init__(
        self,
        space: SpaceSpec,
        config: RainbowConfig | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        if not space.discrete:
            raise ValueError(
                "Rainbow DQN needs a discrete action space; this space is a box: use a ddpg algo"
            )
        self.space = space
        self.config = cfg = config or RainbowConfig()
        self.device = torch.device(device)
        s_init, s_noise, s_buf, s_nbuf = derive_seeds(seed, 4)
        init_gen = torch.Generator().manual_seed(s_init)
        self._noise_gen = torch.Generator(device=self.device).manual_seed(s_noise)
        self.online = RainbowNet(space.obs_size, space.action_n, cfg.atoms, cfg.hidden, cfg.noisy_std, init_gen)
        self.target = RainbowNet(space.obs_size, space.action_n, cfg.atoms, cfg.hidden, cfg.noisy_std, init_gen)
        self.online.to(self.device)
        self.target.to(self.device)
        hard_update(self.target, self.online)
        self.online.reset_noise(self._noise_gen)
        self.target.reset_noise(self._noise_gen)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.lr, foreach=True)
        self.support = torch.linspace(cfg.v_min, cfg.v_max, cfg.atoms, device=self.device)

        self.buffer: ReplayBuffer
        if cfg.per:
            self.buffer = PrioritizedReplayBuffer(
                cfg.memory_size, space.obs_size, 1, s_buf, cfg.alpha, cfg.beta, cfg.prior_eps
            )
        else:
            self.buffer = ReplayBuffer(cfg.memory_size, space.obs_size, 1, s_buf)
        self.nstep: NStepAccumulator | None = None
        self.nstep_buffer: NStepReplayBuffer | None = None
        self.nstep_link = np.full(cfg.memory_size, -1, dtype=np.int64)
        if cfg.n_step > 1:
            self.nstep = NStepAccumulator(cfg.n_step, cfg.gamma)
            self.nstep_buffer = NStepReplayBuffer(cfg.memory_size, space.obs_size, 1, cfg.gamma, s_nbuf)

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

    def _q_values(self, obs: torch.Tensor, noisy: bool = True) -> torch.Tensor:
        return (self.online(obs, noisy).exp() * self.support).sum(-1)

    @torch.no_grad()
    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """Greedy action of the noisy network (``explore``) or of its mean weights; shape ``(1,)``."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device).view(1, -1)
        if x.shape[1] != self.space.obs_size or not torch.isfinite(x).all():
            raise ValueError(f"observation must be {self.space.obs_size} finite numbers, got {obs!r}")
        q = self._q_values(x, noisy=explore)
        return np.array([float(q.argmax(dim=1).item())])

    def observe(self, transition: Transition) -> None:
        """Store a real transition (1-step and n-step views), then let the augmenter run."""
        t = transition
        if not transition_is_finite(t):
            self.rejected_transitions += 1
            if self.nstep is not None:
                self._store_nstep(self.nstep.flush())
            return
        a = float(np.asarray(t.action, dtype=np.float64).reshape(-1)[0])
        if not (a == int(a) and 0 <= int(a) < self.space.action_n):
            raise ValueError(f"discrete action must be an index in [0, {self.space.action_n}), got {a}")
        slot = self.buffer.add(t.obs, np.array([a]), float(t.reward), t.next_obs, bool(t.terminated))
        self.nstep_link[slot] = -1
        if self.nstep is not None:
            write = self.buffer.n_added - 1
            rows = self.nstep.push(t.obs, [a], t.reward, t.next_obs, t.terminated, t.truncated, tag=write)
            self._store_nstep(rows)
        self.schedule.observed()
        if self.augmenter is not None:
            self.aug_info = dict(self.augmenter.on_env_step(t))

    def _store_nstep(self, rows: list[NStepTransition]) -> None:
        assert self.nstep_buffer is not None
        cap = self.buffer.capacity
        alive = [r for r in rows if self.buffer.n_added - r.tag <= cap]
        if not alive:
            return
        slots = self.nstep_buffer.add_nstep(alive)
        for r, s in zip(alive, slots):
            self.nstep_link[r.tag % cap] = s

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

    def _nstep_view(
        self, idx: np.ndarray, reward: np.ndarray, next_obs: np.ndarray, done: np.ndarray, is_cf: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Reward, next state, done and discount of the n-step view of the sampled 1-step rows."""
        n_reward, n_next, n_done = reward.copy(), next_obs.copy(), done.copy()
        n_disc = np.full(len(idx), self.config.gamma, dtype=np.float32)
        assert self.nstep_buffer is not None
        link = self.nstep_link[idx]
        has = (link >= 0) & ~is_cf
        if has.any():
            nb, disc = self.nstep_buffer.gather_with_discount(link[has])
            n_reward[has], n_next[has], n_done[has], n_disc[has] = nb.reward, nb.next_obs, nb.done, disc
        return n_reward, n_next, n_done, n_disc

    def _gradient_step(self) -> dict[str, float]:
        cfg = self.config
        per = isinstance(self.buffer, PrioritizedReplayBuffer)
        if per and cfg.beta_anneal_steps > 0:
            frac = min(1.0, self.grad_steps / cfg.beta_anneal_steps)
            self.buffer.beta = cfg.beta + frac * (1.0 - cfg.beta)
        b = self.buffer.sample(cfg.batch_size)
        views = [(b.reward, b.next_obs, b.done, np.full(len(b.reward), cfg.gamma, dtype=np.float32))]
        if self.nstep_buffer is not None:
            views.append(self._nstep_view(b.indices, b.reward, b.next_obs, b.done, b.is_cf))
        ok = finite_rows(b.obs, b.action, *[a for v in views for a in v])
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

        obs = t(b.obs)
        act = t(b.action[:, 0].astype(np.int64))
        weights = t(b.weights)
        rew = torch.cat([t(v[0]) for v in views])
        nxt = torch.cat([t(v[1]) for v in views])
        done = torch.cat([t(v[2]) for v in views])
        disc = torch.cat([t(v[3]) for v in views])
        proj = self._projected_target(rew, nxt, done, disc)
        m = len(obs)
        logp = self.online(obs)[torch.arange(m, device=dev), act]
        elem = torch.zeros(m, device=dev)
        for k in range(len(views)):
            elem = elem - (proj[k * m : (k + 1) * m] * logp).sum(-1)
        loss = (weights * elem).mean()
        if not torch.isfinite(loss):
            self.skipped_steps += 1
            return {}
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.online.parameters(), cfg.max_grad_norm)
        self.optimizer.step()
        if per:
            self.buffer.update_priorities(b.indices[ok], elem.detach().cpu().numpy())
        self.grad_steps += 1
        if self.grad_steps % cfg.target_update == 0:
            hard_update(self.target, self.online)
        self.online.reset_noise(self._noise_gen)
        self.target.reset_noise(self._noise_gen)
        q_taken = (logp.detach().exp() * self.support).sum(-1).mean()
        return {"loss": float(loss.item()), "q_mean": float(q_taken.item())}

    @torch.no_grad()
    def _projected_target(self, rew: torch.Tensor, nxt: torch.Tensor, done: torch.Tensor, disc: torch.Tensor) -> torch.Tensor:
        """Double-Q C51 target: next action by the online net, its distribution by the target net."""
        n = len(rew)
        next_action = (self.online(nxt).exp() * self.support).sum(-1).argmax(dim=1)
        next_p = self.target(nxt).exp()[torch.arange(n, device=self.device), next_action]
        return project_distribution(next_p, rew, done, disc, self.config.v_min, self.config.v_max)

    # ------------------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        """Networks, optimiser, noise RNG, buffers, n-step chain, counters, augmenter (copies).

        Holds only tensors and plain Python values: ``torch.load(weights_only=True)`` accepts it.
        """
        return {
            "kind": "rainbow",
            "obs_size": self.space.obs_size,
            "action_n": self.space.action_n,
            "config": config_to_dict(self.config),
            "online": clone_state(self.online.state_dict()),
            "target": clone_state(self.target.state_dict()),
            "optimizer": clone_state(self.optimizer.state_dict()),
            "noise_rng": self._noise_gen.get_state().clone(),
            "buffer": self.buffer.state_dict(),
            "nstep": None if self.nstep is None else self.nstep.state_dict(),
            "nstep_buffer": None if self.nstep_buffer is None else self.nstep_buffer.state_dict(),
            "nstep_link": torch.from_numpy(self.nstep_link.copy()),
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
        if state.get("kind") != "rainbow":
            raise ValueError(f"state is of a {state.get('kind')!r} agent, not 'rainbow'")
        if (state["obs_size"], state["action_n"]) != (self.space.obs_size, self.space.action_n):
            raise ValueError(
                f"state is for obs_size={state['obs_size']}, action_n={state['action_n']}; this agent "
                f"has obs_size={self.space.obs_size}, action_n={self.space.action_n}"
            )
        mine = config_to_dict(self.config)
        for k in _SHAPE_FIELDS:
            if state["config"][k] != mine[k]:
                raise ValueError(f"state has {k}={state['config'][k]!r}, this agent {k}={mine[k]!r}")
        if (state["augmenter"] is None) != (self.augmenter is None):
            raise ValueError("state and agent disagree on CEA: build the agent with the checkpoint's algo")
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        load_optimizer_state(self.optimizer, state["optimizer"])
        self._noise_gen.set_state(state["noise_rng"])
        self.buffer.load_state_dict(state["buffer"])
        if self.nstep is not None and self.nstep_buffer is not None:
            self.nstep.load_state_dict(state["nstep"])
            self.nstep_buffer.load_state_dict(state["nstep_buffer"])
        self.nstep_link[:] = np.asarray(state["nstep_link"])
        self.schedule.load_state_dict(state["schedule"])
        c = state["counters"]
        self.grad_steps = int(c["grad_steps"])
        self.nonfinite_rows = int(c["nonfinite_rows"])
        self.skipped_steps = int(c["skipped_steps"])
        self.rejected_transitions = int(c["rejected_transitions"])
        if self.augmenter is not None:
            self.augmenter.load_state_dict(state["augmenter"])
