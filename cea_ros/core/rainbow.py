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
import torch.nn.functional as F

from cea_ros.core.agent import Transition
from cea_ros.core.backbone import OffPolicyAgent
from cea_ros.core.buffers import NStepAccumulator, NStepReplayBuffer, NStepTransition
from cea_ros.core.config import RainbowConfig
from cea_ros.core.flat_adam import FlatAdam
from cea_ros.core.networks import RainbowNet
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.state_utils import clone_state, derive_seeds, load_optimizer_state
from cea_ros.core.updates import hard_update

_SHAPE_FIELDS = ("hidden", "atoms", "n_step", "memory_size", "per")
"""Config fields a saved state must share with the agent loading it."""


@torch.no_grad()
def project_distribution(
    next_p: torch.Tensor,
    reward: torch.Tensor,
    done: torch.Tensor,
    discount: torch.Tensor,
    v_min: float,
    v_max: float,
    drops_exact: bool = False,
) -> torch.Tensor:
    """Project ``r + discount (1 - done) z`` (``z`` the atoms, with probabilities ``next_p``) onto
    the atoms (C51, Bellemare et al. 2017): each shifted atom's mass is split between its two
    neighbours in proportion to closeness, after clamping to ``[v_min, v_max]``. ``drops_exact``:
    a shifted atom landing exactly on an atom loses its mass (``RainbowConfig.projection_drops_exact``).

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
    if not drops_exact:  # a shifted atom that lands exactly on an atom would get no mass (hi - pos = pos - lo = 0)
        same = lo == hi
        down = same & (hi > 0)
        lo = lo - down.long()
        hi = hi + (same & ~down & (lo < atoms - 1)).long()
    proj = torch.zeros(n * atoms, device=dev)
    offset = (torch.arange(n, device=dev) * atoms)[:, None]
    proj.index_add_(0, (lo + offset).view(-1), (next_p * (hi.float() - pos)).view(-1))
    proj.index_add_(0, (hi + offset).view(-1), (next_p * (pos - lo.float())).view(-1))
    return proj.view(n, atoms)


class RainbowAgent(OffPolicyAgent):
    """Rainbow DQN implementing the :class:`~cea_ros.core.agent.Agent` protocol."""

    kind = "rainbow"
    _SHAPE_FIELDS = _SHAPE_FIELDS
    config: RainbowConfig

    def __init__(
        self,
        space: SpaceSpec,
        config: RainbowConfig | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        if not space.discrete:
            raise ValueError("Rainbow DQN needs a discrete action space; this space is a box: use a ddpg algo")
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
        self.optimizer = FlatAdam(self.online, lr=cfg.lr)
        self.support = torch.linspace(cfg.v_min, cfg.v_max, cfg.atoms, device=self.device)

        self._init_replay(cfg.memory_size, 1, s_buf)
        self.nstep: NStepAccumulator | None = None
        self.nstep_buffer: NStepReplayBuffer | None = None
        self.nstep_link = np.full(cfg.memory_size, -1, dtype=np.int64)
        if cfg.n_step > 1:
            self.nstep = NStepAccumulator(cfg.n_step, cfg.gamma)
            self.nstep_buffer = NStepReplayBuffer(cfg.memory_size, space.obs_size, 1, cfg.gamma, s_nbuf)

        self._init_learner()

    # ----------------------------------------------------------------- acting and recording
    def _q_values(self, obs: torch.Tensor, noisy: bool = True) -> torch.Tensor:
        return (self._log_probs(self.online, obs, noisy).exp() * self.support).sum(-1)

    def _log_probs(self, net: RainbowNet, obs: torch.Tensor, noisy: bool = True) -> torch.Tensor:
        """``net``'s log-probabilities of every action's atoms, ``(B, actions, atoms)``, floored at
        ``prob_floor`` when it is set (then not normalised)."""
        if not self.config.prob_floor:
            return net(obs, noisy)
        return torch.log(F.softmax(net.logits(obs, noisy), dim=-1).clamp(min=self.config.prob_floor))

    def _log_probs_of(self, net: RainbowNet, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The same for one action per row, ``(B, atoms)``."""
        if not self.config.prob_floor:
            return net.log_probs_of(obs, actions)
        z = net.logits(obs)[torch.arange(len(obs), device=obs.device), actions]
        return torch.log(F.softmax(z, dim=-1).clamp(min=self.config.prob_floor))

    @torch.no_grad()
    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """Greedy action of the noisy network (``explore``) or of its mean weights; shape ``(1,)``.

        Only actions the space's ``action_mask`` marks feasible in ``obs`` are chosen."""
        q = self._q_values(self._obs_tensor(obs), noisy=explore)
        if self.space.action_mask:
            feasible = torch.as_tensor(self.space.feasible(np.asarray(obs, dtype=np.float32).reshape(1, -1)))
            q = q.masked_fill(~feasible, -torch.inf)
        return np.array([float(q.argmax(dim=1).item())])

    def _on_rejected(self) -> None:
        """A non-finite transition breaks the n-step chain: flush what is pending."""
        if self.nstep is not None:
            self._store_nstep(self.nstep.flush())

    def _check_action(self, action: np.ndarray) -> float:
        a = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        if not (a == int(a) and 0 <= int(a) < self.space.action_n):
            raise ValueError(f"discrete action must be an index in [0, {self.space.action_n}), got {a}")
        return a

    def _store(self, t: Transition, a: float) -> None:
        """Store the 1-step and n-step views of a real transition."""
        done = bool(t.terminated or (t.truncated and self.config.truncation_is_terminal))
        slot = self.buffer.add(t.obs, np.array([a]), float(t.reward), t.next_obs, done)
        self.nstep_link[slot] = -1
        if self.nstep is not None:
            write = self.buffer.n_added - 1
            rows = self.nstep.push(
                t.obs, np.array([a]), t.reward, t.next_obs, done, t.truncated and not done, tag=write
            )
            self._store_nstep(rows)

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
        b, per = self._sample()
        views = [(b.reward, b.next_obs, b.done, np.full(len(b.reward), cfg.gamma, dtype=np.float32))]
        if self.nstep_buffer is not None:
            views.append(self._nstep_view(b.indices, b.reward, b.next_obs, b.done, b.is_cf))
        good = self._finite_rows(b, per, b.obs, b.action, *[a for v in views for a in v])
        if good is None:
            return {}
        ok, t = good
        dev = self.device
        obs = t(b.obs)
        act = t(b.action[:, 0].astype(np.int64))
        weights = t(b.weights)
        rew = torch.cat([t(v[0]) for v in views])
        nxt = torch.cat([t(v[1]) for v in views])
        done = torch.cat([t(v[2]) for v in views])
        disc = torch.cat([t(v[3]) for v in views])
        proj = self._projected_target(rew, nxt, done, disc)
        m = len(obs)
        logp = self._log_probs_of(self.online, obs, act)
        elem = torch.zeros(m, device=dev)
        for k in range(len(views)):
            elem = elem - (proj[k * m : (k + 1) * m] * logp).sum(-1)
        loss = weights.mean() * elem.mean() if cfg.per_weights_batch_mean else (weights * elem).mean()
        if not torch.isfinite(loss):
            self.skipped_steps += 1
            return {}
        self._optimize(self.optimizer, loss, self.online)
        if per:
            self._prioritized().update_priorities(b.indices[ok], elem.detach().cpu().numpy())
        self.grad_steps += 1
        if self.grad_steps % cfg.target_update == 0:
            hard_update(self.target, self.online)
        self.online.reset_noise(self._noise_gen)
        self.target.reset_noise(self._noise_gen)
        q_taken = (logp.detach().exp() * self.support).sum(-1).mean()
        return {"loss": float(loss.item()), "q_mean": float(q_taken.item())}

    @torch.no_grad()
    def _projected_target(
        self, rew: torch.Tensor, nxt: torch.Tensor, done: torch.Tensor, disc: torch.Tensor
    ) -> torch.Tensor:
        """Double-Q C51 target: next action by the online net (among the actions feasible in the
        next state), its distribution by the target net."""
        cfg = self.config
        q_next = self._q_values(nxt)
        if self.space.action_mask:  # the argmax ranges over the actions feasible in s' only
            q_next = q_next.masked_fill(~torch.as_tensor(self.space.feasible(nxt.cpu().numpy())), -torch.inf)
        next_action = q_next.argmax(dim=1)
        next_p = self._log_probs_of(self.target, nxt, next_action).exp()
        return project_distribution(next_p, rew, done, disc, cfg.v_min, cfg.v_max, cfg.projection_drops_exact)

    # ------------------------------------------------------------------------- persistence
    def _space_state(self) -> dict[str, Any]:
        return {"obs_size": self.space.obs_size, "action_n": self.space.action_n}

    def _check_space(self, state: dict[str, Any]) -> None:
        if (state["obs_size"], state["action_n"]) != (self.space.obs_size, self.space.action_n):
            raise ValueError(
                f"state is for obs_size={state['obs_size']}, action_n={state['action_n']}; this agent "
                f"has obs_size={self.space.obs_size}, action_n={self.space.action_n}"
            )

    def _learner_state(self) -> dict[str, Any]:
        """Networks, optimiser, noise RNG, buffers, n-step chain (copies)."""
        return {
            "online": clone_state(self.online.state_dict()),
            "target": clone_state(self.target.state_dict()),
            "optimizer": clone_state(self.optimizer.state_dict()),
            "noise_rng": self._noise_gen.get_state().clone(),
            "buffer": self.buffer.state_dict(),
            "nstep": None if self.nstep is None else self.nstep.state_dict(),
            "nstep_buffer": None if self.nstep_buffer is None else self.nstep_buffer.state_dict(),
            "nstep_link": torch.from_numpy(self.nstep_link.copy()),
        }

    def _load_learner_state(self, state: dict[str, Any]) -> None:
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        load_optimizer_state(self.optimizer, state["optimizer"])
        self._noise_gen.set_state(state["noise_rng"])
        self.buffer.load_state_dict(state["buffer"])
        if self.nstep is not None and self.nstep_buffer is not None:
            self.nstep.load_state_dict(state["nstep"])
            self.nstep_buffer.load_state_dict(state["nstep_buffer"])
        self.nstep_link[:] = np.asarray(state["nstep_link"])
