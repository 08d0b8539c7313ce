"""A deliberately plain implementation of the published method, kept only as a benchmark yardstick.

Written from the method's description (not from the authors' code): per-row Python loops, a
Gaussian built per kernel over a 100-points-per-dimension grid, 20 Adam steps at lr 0.08 with the
bandwidth used as the kernel *variance* 0.2; a full ``cdist`` against every real next state (all
``Q x N`` distances at once), a full sort of the nearest distances to pick the closest ratio, and a
Python loop storing each transition. ``benchmarks/bench_cea.py``
times it against :mod:`cea_ros.core.augmenter` in the same process. Never used for training.
"""

from __future__ import annotations

import numpy as np
import torch

from cea_ros.core.buffers.base import ReplayBuffer
from cea_ros.core.sta import StateTransitionAutoencoder

NAIVE_GRID_POINTS = 100
NAIVE_STEPS = 20
NAIVE_LR = 0.08
NAIVE_VARIANCE = 0.2


def naive_max_entropy_actions(
    real: torch.Tensor, low: torch.Tensor, high: torch.Tensor, n_new: int, generator: torch.Generator
) -> torch.Tensor:
    """``(B, n_new, D)`` new actions, one row at a time (the published procedure, unvectorised)."""
    b, d = real.shape
    axes = [torch.linspace(float(low[i]), float(high[i]), NAIVE_GRID_POINTS) for i in range(d)]
    mesh = torch.cartesian_prod(*axes).reshape(-1, d)
    cov = NAIVE_VARIANCE * torch.eye(d)
    out = []
    for row in range(b):
        new = (torch.rand(n_new, d, generator=generator) * (high - low) + low).requires_grad_(True)
        opt = torch.optim.Adam([new], lr=NAIVE_LR)
        for _ in range(NAIVE_STEPS):
            centres = torch.cat([real[row : row + 1], new], dim=0)
            dens = torch.zeros(mesh.shape[0])
            for c in centres:
                gauss = torch.distributions.MultivariateNormal(c, covariance_matrix=cov)
                dens = dens + gauss.log_prob(mesh).exp()
            dens = dens / centres.shape[0]
            integrand = (-dens * torch.log(dens + 1e-30)).reshape([NAIVE_GRID_POINTS] * d)
            for i in reversed(range(d)):
                integrand = torch.trapezoid(integrand, axes[i], dim=i)
            loss = -integrand
            opt.zero_grad()
            loss.backward()
            opt.step()
            with torch.no_grad():
                new.copy_(torch.maximum(torch.minimum(new, high), low))
        out.append(new.detach().clone())
    return torch.stack(out)


def naive_augment_discrete(
    buffer: ReplayBuffer,
    sta: StateTransitionAutoencoder,
    sources: np.ndarray,
    n_actions: int,
    threshold_ratio: float,
    generator: torch.Generator,
) -> int:
    """One discrete CTP round, plainly; returns the number of transitions stored."""
    obs = torch.from_numpy(buffer.obs[sources])
    taken = buffer.action[sources, 0].round().astype(np.int64)
    rows, acts = [], []
    for i, a in enumerate(taken):
        for cf in range(n_actions):
            if cf != a:
                rows.append(i)
                acts.append(cf)
    rows_t = torch.as_tensor(rows, dtype=torch.long)
    acts_t = torch.as_tensor(acts, dtype=torch.float32)[:, None]
    q_obs = obs[rows_t]
    cf_next = q_obs + sta.sample(q_obs, acts_t, generator)
    real_idx = buffer.real_indices()
    real_next = torch.from_numpy(buffer.next_obs[real_idx])
    dist = torch.cdist(cf_next, real_next)
    nn_d, nn_col = dist.min(dim=1)
    nn = real_idx[nn_col.numpy()]
    n_keep = int(np.floor(threshold_ratio * len(rows) + 1e-9))
    keep = torch.argsort(nn_d)[:n_keep].tolist()  # full sort of the pair distances
    for i in keep:
        j = int(nn[i])
        buffer.add(
            q_obs[i].numpy(),
            acts_t[i].numpy(),
            float(buffer.reward[j]),
            cf_next[i].numpy(),
            bool(buffer.done[j]),
            is_cf=True,
        )
    buffer.used_for_aug[sources] = True
    return len(keep)
