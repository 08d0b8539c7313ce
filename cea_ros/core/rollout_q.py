"""A signal controller fitted to simulator rollouts (approximate policy iteration): ``rollout``.

For sampled states where every phase is feasible, the SUMO backend runs each phase in a forked
copy of the simulation and then longest-queue for the rest of a horizon, and reports the
vehicle-seconds halted on the incoming lanes (``SumoBackend.rollout_costs``). This agent
regresses those costs, centred per state, on the observation; it acts by the smallest predicted
cost among the feasible actions. The rollouts know the demand to come; the fitted network sees only
the observation, so it learns what each phase costs on average given what the detectors see.

It learns offline (``cea-train-rollout`` collects, fits and writes the checkpoint): its
``observe`` and ``update`` do nothing, and it does not explore. Pure torch, no ROS, no files.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
from torch import nn

from cea_ros.core.agent import Transition
from cea_ros.core.config import RolloutQConfig
from cea_ros.core.spaces import SpaceSpec


class RolloutQAgent:
    """Greedy controller on a network of per-action rollout costs (see the module docstring)."""

    def __init__(self, space: SpaceSpec, config: RolloutQConfig | None = None, seed: int = 0) -> None:
        if not space.discrete:
            raise ValueError("rollout chooses among discrete actions (signal phases); this space is a box")
        self.space = space
        self.config = config or RolloutQConfig()
        self.seed = int(seed)
        self._gen = torch.Generator().manual_seed(self.seed)
        h, n = self.config.hidden, space.action_n
        torch.manual_seed(self.seed)
        self.net = nn.Sequential(nn.Linear(space.obs_size, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, n))
        self.mean = torch.zeros(space.obs_size)
        self.std = torch.ones(space.obs_size)
        self.fitted_states = 0

    def costs(self, obs: np.ndarray) -> np.ndarray:
        """Predicted centred costs (vehicle-seconds) of each action for ``obs`` (``(..., obs_size)``)."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        with torch.no_grad():
            return self.net((x - self.mean) / self.std).numpy().astype(np.float64) * self.config.cost_scale

    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """The feasible action of least predicted cost (``explore`` is ignored: it never explores)."""
        obs = np.asarray(obs, dtype=np.float64)
        c = self.costs(obs)
        c[~self.space.feasible(obs)] = np.inf
        return np.array([float(int(np.argmin(c)))])

    def continuation(self) -> dict[str, Any]:
        """This controller as numpy arrays for ``SumoBackend.rollout_costs(continuation=...)``:
        ``layers`` [(W, b), ...] (ReLU between), input ``mean`` and ``std``."""
        linear = [m for m in self.net if isinstance(m, nn.Linear)]
        return {
            "layers": [
                (m.weight.detach().numpy().astype(np.float64), m.bias.detach().numpy().astype(np.float64))
                for m in linear
            ],
            "mean": self.mean.numpy().astype(np.float64),
            "std": self.std.numpy().astype(np.float64),
        }

    def observe(self, transition: Transition) -> None:
        """Nothing: it learns offline from rollouts (``fit``)."""

    def update(self) -> dict[str, float]:
        """Nothing: it learns offline from rollouts (``fit``)."""
        return {}

    def fit(self, obs: np.ndarray, costs: np.ndarray) -> dict[str, float]:
        """Fit the network afresh to ``costs`` (``(N, action_n)``, vehicle-seconds, every action
        feasible) at the states ``obs`` (``(N, obs_size)``). Returns the validation figures:
        loss, the share of states where the predicted best action is the rollouts' best, and
        the mean regret (vehicle-seconds the predicted best costs over the best)."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        y = torch.as_tensor(np.asarray(costs, dtype=np.float32))
        if x.ndim != 2 or x.shape[1] != self.space.obs_size or y.shape != (len(x), self.space.action_n):
            raise ValueError(
                f"fit wants obs (N, {self.space.obs_size}) and costs (N, {self.space.action_n}); "
                f"got {tuple(x.shape)} and {tuple(y.shape)}"
            )
        cfg = self.config
        n_val = int(len(x) * cfg.val_share)
        if n_val < 1 or len(x) - n_val < cfg.batch_size:
            raise ValueError(
                f"{len(x)} states are too few to fit (need > {cfg.batch_size} after a {cfg.val_share:g} hold-out)"
            )
        y = (y - y.mean(1, keepdim=True)) / cfg.cost_scale
        perm = torch.randperm(len(x), generator=self._gen)
        val, tr = perm[:n_val], perm[n_val:]
        self.mean = x[tr].mean(0)
        std = x[tr].std(0)
        self.std = torch.where(std > 1e-6, std, torch.ones_like(std))  # a constant input is not scaled
        xn = (x - self.mean) / self.std
        opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        best = (float("inf"), {k: v.clone() for k, v in self.net.state_dict().items()})
        for _ in range(cfg.epochs):
            order = tr[torch.randperm(len(tr), generator=self._gen)]
            for i in range(0, len(order), cfg.batch_size):
                b = order[i : i + cfg.batch_size]
                loss = ((self.net(xn[b]) - y[b]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
            with torch.no_grad():
                val_loss = float(((self.net(xn[val]) - y[val]) ** 2).mean())
            if val_loss < best[0]:
                best = (val_loss, {k: v.clone() for k, v in self.net.state_dict().items()})
        self.net.load_state_dict(best[1])
        self.fitted_states = len(x)
        with torch.no_grad():
            pred = self.net(xn[val])
            choice = pred.argmin(1, keepdim=True)
            regret = (y[val].gather(1, choice).squeeze(1) - y[val].min(1).values).mean() * cfg.cost_scale
            agree = (choice.squeeze(1) == y[val].argmin(1)).float().mean()
            spread = (y[val] ** 2).mean()
        return {
            "val_loss": best[0],
            "val_loss_of_zero": float(spread),
            "val_agree": float(agree),
            "val_regret_veh_s": float(regret),
            "train_states": float(len(tr)),
            "val_states": float(n_val),
        }

    def state_dict(self) -> dict[str, Any]:
        """Config, network, input scaling and the number of states fitted on."""
        return {
            "config": dataclasses.asdict(self.config),
            "net": {k: v.clone() for k, v in self.net.state_dict().items()},
            "mean": self.mean.clone(),
            "std": self.std.clone(),
            "fitted_states": self.fitted_states,
            "seed": self.seed,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`; the fit settings are taken from the state, the network's
        width must match this agent's."""
        config = RolloutQConfig(**dict(state["config"]))
        if config.hidden != self.config.hidden:
            raise ValueError(
                f"the state's network has hidden {config.hidden}, this agent's {self.config.hidden}: "
                f"build it with --set hidden={config.hidden}"
            )
        self.net.load_state_dict(state["net"])
        self.config = config
        self.mean = state["mean"].clone()
        self.std = state["std"].clone()
        self.fitted_states = int(state["fitted_states"])
