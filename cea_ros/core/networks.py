"""The networks of the learners (Rainbow's noisy dueling C51 net, the actor and critic MLPs), seeded layers.

Every layer is initialised from a ``torch.Generator`` passed in, never from the global RNG, so an
agent's weights follow from its seed alone (``nn.Linear`` would draw from the global RNG).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


class SeededLinear(nn.Module):
    """An affine layer initialised ``U(-b, b)`` from a generator, ``b = 1/sqrt(in)`` by default."""

    def __init__(
        self, in_features: int, out_features: int, generator: torch.Generator, bound: float | None = None
    ) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(out_features, in_features))
        self.bias = nn.Parameter(torch.empty(out_features))
        b = 1.0 / math.sqrt(in_features) if bound is None else float(bound)
        with torch.no_grad():
            self.weight.uniform_(-b, b, generator=generator)
            self.bias.uniform_(-b, b, generator=generator)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x W^T + b``."""
        return F.linear(x, self.weight, self.bias)


def _scale_noise(x: torch.Tensor) -> torch.Tensor:
    return x.sign() * x.abs().sqrt()


class NoisyLinear(nn.Module):
    """Factorised Gaussian noisy layer (Fortunato et al. 2018).

    ``W = mu_W + sigma_W * (f(e_out) f(e_in)^T)``, ``b = mu_b + sigma_b * f(e_out)`` with
    ``f(x) = sign(x) sqrt(|x|)`` and ``e ~ N(0, 1)``. The noise is held in buffers and redrawn only
    by :meth:`reset_noise`; ``forward(x, noisy=False)`` uses the means. (A flag rather than
    ``train()``/``eval()``, so that acting greedily never flips a mode another thread relies on.)
    """

    weight_epsilon: torch.Tensor
    bias_epsilon: torch.Tensor

    def __init__(self, in_features: int, out_features: int, std_init: float, generator: torch.Generator) -> None:
        super().__init__()
        self.in_features = in_features
        self.out_features = out_features
        self.weight_mu = nn.Parameter(torch.empty(out_features, in_features))
        self.weight_sigma = nn.Parameter(torch.full((out_features, in_features), std_init / math.sqrt(in_features)))
        self.bias_mu = nn.Parameter(torch.empty(out_features))
        self.bias_sigma = nn.Parameter(torch.full((out_features,), std_init / math.sqrt(out_features)))
        self.register_buffer("weight_epsilon", torch.zeros(out_features, in_features))
        self.register_buffer("bias_epsilon", torch.zeros(out_features))
        bound = 1.0 / math.sqrt(in_features)
        with torch.no_grad():
            self.weight_mu.uniform_(-bound, bound, generator=generator)
            self.bias_mu.uniform_(-bound, bound, generator=generator)

    @torch.no_grad()
    def reset_noise(self, generator: torch.Generator) -> None:
        """Draw new factorised noise from ``generator`` (which must live on the layer's device)."""
        dev = self.weight_mu.device
        e_in = _scale_noise(torch.randn(self.in_features, generator=generator, device=dev))
        e_out = _scale_noise(torch.randn(self.out_features, generator=generator, device=dev))
        torch.outer(e_out, e_in, out=self.weight_epsilon)
        self.bias_epsilon.copy_(e_out)

    def forward(self, x: torch.Tensor, noisy: bool = True) -> torch.Tensor:
        """The noisy affine map, or the mean map when ``noisy`` is False."""
        if noisy:
            w = self.weight_mu + self.weight_sigma * self.weight_epsilon
            b = self.bias_mu + self.bias_sigma * self.bias_epsilon
            return F.linear(x, w, b)
        return F.linear(x, self.weight_mu, self.bias_mu)


class RainbowNet(nn.Module):
    """Dueling C51 network with noisy streams: returns log-probabilities ``(B, actions, atoms)``."""

    def __init__(
        self, obs_size: int, n_actions: int, atoms: int, hidden: int, noisy_std: float, generator: torch.Generator
    ) -> None:
        super().__init__()
        self.n_actions = n_actions
        self.atoms = atoms
        self.feature = SeededLinear(obs_size, hidden, generator)
        self.adv_hidden = NoisyLinear(hidden, hidden, noisy_std, generator)
        self.adv = NoisyLinear(hidden, n_actions * atoms, noisy_std, generator)
        self.val_hidden = NoisyLinear(hidden, hidden, noisy_std, generator)
        self.val = NoisyLinear(hidden, atoms, noisy_std, generator)

    def logits(self, x: torch.Tensor, noisy: bool = True) -> torch.Tensor:
        """Unnormalised return-atom scores ``(B, actions, atoms)``: ``val + adv - mean(adv)``."""
        h = F.relu(self.feature(x))
        adv = self.adv(F.relu(self.adv_hidden(h, noisy)), noisy).view(-1, self.n_actions, self.atoms)
        val = self.val(F.relu(self.val_hidden(h, noisy)), noisy).view(-1, 1, self.atoms)
        return val + adv - adv.mean(dim=1, keepdim=True)

    def forward(self, x: torch.Tensor, noisy: bool = True) -> torch.Tensor:
        """Log-probabilities of the return atoms for every action (mean weights if not ``noisy``)."""
        return F.log_softmax(self.logits(x, noisy), dim=-1)

    def log_probs_of(self, x: torch.Tensor, actions: torch.Tensor, noisy: bool = True) -> torch.Tensor:
        """``forward(x)[i, actions[i]]``, ``(B, atoms)``, normalising only the chosen rows."""
        z = self.logits(x, noisy)
        return F.log_softmax(z[torch.arange(len(z), device=z.device), actions], dim=-1)

    def reset_noise(self, generator: torch.Generator) -> None:
        """Redraw the noise of every noisy layer."""
        for layer in (self.adv_hidden, self.adv, self.val_hidden, self.val):
            layer.reset_noise(generator)


def mlp(sizes: Sequence[int], generator: torch.Generator, last_bound: float) -> nn.Sequential:
    """ReLU MLP through ``sizes``, seeded from ``generator``; the last layer drawn ``U(-last_bound, last_bound)``."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        last = i == len(sizes) - 2
        layers.append(SeededLinear(sizes[i], sizes[i + 1], generator, bound=last_bound if last else None))
        if not last:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class BoxModule(nn.Module):
    """Holds the action box's middle and half-width as buffers ``center``, ``half_width``."""

    center: torch.Tensor
    half_width: torch.Tensor

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        low_t = torch.as_tensor(low, dtype=torch.float32)
        high_t = torch.as_tensor(high, dtype=torch.float32)
        self.register_buffer("center", (low_t + high_t) / 2)
        self.register_buffer("half_width", (high_t - low_t) / 2)


class Actor(BoxModule):
    """Deterministic policy ``mu(s) = mid + half * tanh(MLP(s))`` inside the action box."""

    def __init__(
        self, obs_size: int, low: np.ndarray, high: np.ndarray, hidden: int, layers: int, generator: torch.Generator
    ) -> None:
        super().__init__(low, high)
        # the DDPG paper's small uniform init of the output layer keeps early actions near the middle
        self.body = mlp([obs_size] + [hidden] * layers + [len(low)], generator, last_bound=3e-3)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Actions within ``[low, high]``."""
        return self.center + self.half_width * torch.tanh(self.body(obs))


class Critic(BoxModule):
    """``Q(s, a)``; the action enters scaled to ``[-1, 1]`` by the box's middle and half-width."""

    def __init__(
        self, obs_size: int, low: np.ndarray, high: np.ndarray, hidden: int, layers: int, generator: torch.Generator
    ) -> None:
        super().__init__(low, high)
        self.body = mlp([obs_size + len(low)] + [hidden] * layers + [1], generator, last_bound=3e-3)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q-values, shape ``(B,)``."""
        a = (action - self.center) / self.half_width
        return self.body(torch.cat([obs, a], dim=-1)).squeeze(-1)
