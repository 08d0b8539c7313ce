"""The state transition autoencoder (STA): a conditional VAE over the state change ``d = s' - s``.

As in the paper: encoder ``q(z | d, c)``, decoder ``p(d | z, c)``, prior ``N(0, I)``, where the
condition ``c`` is the action one-hot (discrete) or the action scaled to ``[-1, 1]`` (box), with the
state appended when ``condition_on_state`` is set. The loss per row is

    ½ Σ_i (d̂_i - d_i)²  +  ½ Σ_k (μ_k² + σ_k² - log σ_k² - 1),

the negative ELBO of a unit-variance Gaussian likelihood (up to a constant), averaged over the
batch. A counterfactual state change is the decoder's output for ``z ~ N(0, I)`` and a
counterfactual action; ``ŝ' = s + d̂``.

:class:`ActionDeterminedMap` learns, from real transitions, the value the spec's
``action_determined`` components (e.g. SUMO's phase one-hot) take after each discrete action, so
that those components of ``ŝ'`` can be set from the counterfactual action instead of predicted.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from cea_ros.core.cea_config import STAConfig
from cea_ros.core.spaces import SpaceSpec

STA_FORMAT = "cea-sta-v1"
"""Tag of the plain dict written by :meth:`StateTransitionAutoencoder.to_payload`."""


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """``KL(N(μ, σ²) || N(0, I))`` per row: ``½ Σ (μ² + σ² - log σ² - 1)`` over the last dim."""
    return 0.5 * (mu * mu + logvar.exp() - logvar - 1.0).sum(-1)


def _linear(n_in: int, n_out: int, generator: torch.Generator) -> nn.Linear:
    """An ``nn.Linear`` initialised like PyTorch's default, but from ``generator`` (no global RNG)."""
    layer = nn.Linear(n_in, n_out, device="meta").to_empty(device="cpu")
    bound = 1.0 / math.sqrt(n_in)
    with torch.no_grad():
        layer.weight.uniform_(-bound, bound, generator=generator)
        layer.bias.uniform_(-bound, bound, generator=generator)
    return layer


def _mlp(sizes: list[int], generator: torch.Generator) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(_linear(sizes[i], sizes[i + 1], generator))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _forward_nograd(seq: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``seq(x)`` without autograd, ReLUs in place (fewer temporaries; sampling is called every round)."""
    for layer in seq:
        if isinstance(layer, nn.Linear):
            x = torch.addmm(layer.bias, x, layer.weight.t()) if layer.bias is not None else x @ layer.weight.t()
        elif isinstance(layer, nn.ReLU):
            x = x.relu_()
        else:
            x = layer(x)
    return x


class StateTransitionAutoencoder(nn.Module):
    """Conditional VAE over ``d = s' - s`` given the action (and optionally the state).

    Owns its Adam optimiser. Inputs are float tensors: ``obs``/``next_obs`` ``(k, obs_size)``,
    ``action`` ``(k, action_size)`` in the spec's units (a discrete index as a float).
    """

    d_mean: torch.Tensor
    d_std: torch.Tensor
    updates: torch.Tensor
    a_low: torch.Tensor
    a_high: torch.Tensor

    def __init__(self, space: SpaceSpec, config: STAConfig, generator: torch.Generator) -> None:
        super().__init__()
        self.space = space
        self.config = config
        self.obs_size = space.obs_size
        self.latent = config.latent or space.obs_size
        self.action_features = space.action_n if space.discrete else space.action_size
        self.cond_size = self.action_features + (space.obs_size if config.condition_on_state else 0)
        h = config.hidden
        self.encoder = _mlp([self.obs_size + self.cond_size, h, h, 2 * self.latent], generator)
        self.decoder = _mlp([self.latent + self.cond_size, h, h, self.obs_size], generator)
        self.register_buffer("d_mean", torch.zeros(self.obs_size))
        self.register_buffer("d_std", torch.ones(self.obs_size))
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        if not space.discrete:
            self.register_buffer("a_low", torch.as_tensor(space.action_low, dtype=torch.float32))
            self.register_buffer("a_high", torch.as_tensor(space.action_high, dtype=torch.float32))
        self.optimizer = torch.optim.Adam(self.parameters(), lr=config.lr)

    # --- conditioning -------------------------------------------------------------------------
    def encode_action(self, action: torch.Tensor) -> torch.Tensor:
        """Action features: one-hot of the index (discrete) or the action scaled to ``[-1, 1]``."""
        if self.space.discrete:
            idx = action.reshape(-1).round().long().clamp(0, self.space.action_n - 1)
            return nn.functional.one_hot(idx, self.space.action_n).to(torch.float32)
        a = action.reshape(-1, self.space.action_size).to(torch.float32)
        return (2.0 * (a - self.a_low) / (self.a_high - self.a_low) - 1.0).clamp(-1.0, 1.0)

    def condition(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The condition vector ``c`` (action features, then the state if configured)."""
        feats = self.encode_action(action)
        if self.config.condition_on_state:
            feats = torch.cat([feats, obs.to(torch.float32)], dim=1)
        return feats

    # --- model --------------------------------------------------------------------------------
    def encode(self, d_std: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(μ, log σ²)`` of ``q(z | d, c)`` for a standardised ``d``."""
        out = self.encoder(torch.cat([d_std, cond], dim=1))
        mu, logvar = out[:, : self.latent], out[:, self.latent :]
        return mu, logvar.clamp(-20.0, 10.0)

    def decode(self, z: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Mean of ``p(d | z, c)``, in the standardised units the STA trains in."""
        x = torch.cat([z, cond], dim=1)
        return self.decoder(x) if torch.is_grad_enabled() else _forward_nograd(self.decoder, x)

    def _standardize(self, d: torch.Tensor) -> torch.Tensor:
        return (d - self.d_mean) / self.d_std

    def _unstandardize(self, d: torch.Tensor) -> torch.Tensor:
        return d * self.d_std + self.d_mean

    def loss(
        self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(loss, reconstruction, kl)``, each averaged over the batch (see the module docstring)."""
        d = self._standardize((next_obs - obs).to(torch.float32))
        cond = self.condition(obs, action)
        mu, logvar = self.encode(d, cond)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        z = mu + eps * (0.5 * logvar).exp()
        recon = 0.5 * ((self.decode(z, cond) - d) ** 2).sum(1).mean()
        kl = kl_divergence(mu, logvar).mean()
        return recon + kl, recon, kl

    def fit_standardization(self, obs: torch.Tensor, next_obs: torch.Tensor) -> None:
        """Set the per-component mean/std of ``d`` (only when ``config.standardize``)."""
        if not self.config.standardize:
            return
        d = (next_obs - obs).to(torch.float32)
        self.d_mean.copy_(d.mean(0))
        self.d_std.copy_(d.std(0, unbiased=False).clamp_min(1e-6))

    def train_step(
        self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, generator: torch.Generator
    ) -> dict[str, float]:
        """One Adam step on a batch; returns ``sta_loss``, ``sta_recon``, ``sta_kl``."""
        self.train()
        loss, recon, kl = self.loss(obs, action, next_obs, generator)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        return {"sta_loss": float(loss.detach()), "sta_recon": float(recon.detach()), "sta_kl": float(kl.detach())}

    def fit(
        self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, updates: int, generator: torch.Generator
    ) -> dict[str, float]:
        """Pre-train: ``updates`` Adam steps on minibatches drawn (with ``generator``) from the data.

        Fits the standardisation first when configured. Returns the mean of the last 10% of losses.
        """
        n = obs.shape[0]
        if n == 0:
            raise ValueError("cannot fit the STA on zero transitions")
        self.fit_standardization(obs, next_obs)
        tail: list[float] = []
        for u in range(updates):
            idx = torch.randint(0, n, (min(self.config.batch_size, n),), generator=generator)
            out = self.train_step(obs[idx], action[idx], next_obs[idx], generator)
            if u >= updates - max(1, updates // 10):
                tail.append(out["sta_loss"])
        return {"sta_loss": sum(tail) / len(tail) if tail else float("nan")}

    @torch.no_grad()
    def sample(self, obs: torch.Tensor, action: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Counterfactual state changes ``d̂`` for ``(obs, action)`` rows, ``z ~ N(0, I)``."""
        if self.training:  # eval() walks every submodule: skip it when already set
            self.eval()
        cond = self.condition(obs, action)
        z = torch.randn(obs.shape[0], self.latent, generator=generator, device=cond.device)
        return self._unstandardize(self.decode(z, cond))

    @torch.no_grad()
    def reconstruct(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """``d`` through the encoder mean and the decoder (no sampling)."""
        self.eval()
        cond = self.condition(obs, action)
        mu, _ = self.encode(self._standardize((next_obs - obs).to(torch.float32)), cond)
        return self._unstandardize(self.decode(mu, cond))

    # --- persistence ----------------------------------------------------------------------------
    def _shape(self) -> dict[str, Any]:
        """What a saved STA must match to be loaded here."""
        return {
            "obs_size": self.obs_size,
            "action_kind": self.space.action_kind,
            "action_features": self.action_features,
            "latent": self.latent,
            "hidden": self.config.hidden,
            "condition_on_state": self.config.condition_on_state,
            "standardize": self.config.standardize,
        }

    def to_payload(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Plain dict (tensors, numbers, strings) for ``torch.save``; loads with ``weights_only=True``."""
        return {
            "format": STA_FORMAT,
            **self._shape(),
            "weights": {k: v.detach().clone() for k, v in self.state_dict().items()},
            **(extra or {}),
        }

    def load_payload(self, payload: dict[str, Any]) -> None:
        """Load weights from :meth:`to_payload` (or a bare module ``state_dict``); checks the shape."""
        weights = payload.get("weights", payload)
        if "format" in payload:
            if payload["format"] != STA_FORMAT:
                raise ValueError(f"STA payload format {payload['format']!r}, expected {STA_FORMAT!r}")
            diff = {
                k: (payload.get(k), v)
                for k, v in self._shape().items()
                if payload.get(k) != v and (k in payload or k != "standardize")
            }  # older files lack it
            if diff:
                raise ValueError(
                    "pre-trained STA does not fit this space/config (saved, here): "
                    + ", ".join(f"{k}={a!r}/{b!r}" for k, (a, b) in diff.items())
                    + "; pre-train it for this env with the same sta options"
                )
        self.load_state_dict(weights)


class ActionDeterminedMap:
    """Learned ``action -> value`` of the observation components set by the action (discrete).

    Keeps, per discrete action, the running sum and count of those components in real next
    states; :meth:`apply` overwrites them in counterfactual next states with the mean value seen
    after the counterfactual action (rows whose action was never seen keep their prediction).
    """

    def __init__(self, indices: tuple[int, ...], n_actions: int) -> None:
        self.indices = torch.as_tensor(indices, dtype=torch.long)
        self.sums = torch.zeros(n_actions, len(indices), dtype=torch.float64)
        self.counts = torch.zeros(n_actions, dtype=torch.float64)

    def update(self, action: torch.Tensor, next_obs: torch.Tensor) -> None:
        """Add real transitions: ``action`` ``(k,)`` indices, ``next_obs`` ``(k, obs_size)``."""
        if self.indices.numel() == 0:
            return
        a = action.reshape(-1).round().long()
        vals = next_obs[:, self.indices].to(torch.float64)
        self.sums.index_add_(0, a, vals)
        self.counts.index_add_(0, a, torch.ones_like(a, dtype=torch.float64))

    def table(self) -> torch.Tensor:
        """Mean value per action, ``(n_actions, len(indices))`` (NaN where never seen)."""
        return self.sums / self.counts[:, None]

    def apply(self, next_obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``next_obs`` with the action-determined components set from ``action`` (in place)."""
        if self.indices.numel() == 0 or next_obs.shape[0] == 0:
            return next_obs
        a = action.reshape(-1).round().long()
        seen = self.counts[a] > 0
        if not bool(seen.any()):
            return next_obs
        rows = torch.nonzero(seen).reshape(-1)
        vals = self.table()[a[rows]].to(next_obs.dtype)
        next_obs[rows[:, None], self.indices[None, :]] = vals
        return next_obs

    def state_dict(self) -> dict[str, Any]:
        """Sums and counts."""
        return {"indices": self.indices.clone(), "sums": self.sums.clone(), "counts": self.counts.clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`."""
        if not torch.equal(torch.as_tensor(state["indices"]), self.indices):
            raise ValueError("action-determined indices differ from the saved ones")
        self.sums.copy_(state["sums"])
        self.counts.copy_(state["counts"])


def silhouette_score(x: torch.Tensor, labels: torch.Tensor) -> float:
    """Mean silhouette coefficient of points ``x`` ``(n, D)`` grouped by integer ``labels``.

    For point ``i``: ``a`` = mean distance to the other points of its group, ``b`` = the smallest
    mean distance to the points of another group, ``s = (b - a) / max(a, b)``; ``s = 0`` for a
    point alone in its group (the usual convention). Euclidean distances; ``O(n^2)`` memory.
    """
    labels = labels.reshape(-1).long()
    uniq, inv = torch.unique(labels, return_inverse=True)
    if uniq.numel() < 2:
        raise ValueError("the silhouette needs at least two groups")
    x = x.to(torch.float64)
    dist = torch.cdist(x, x)
    onehot = nn.functional.one_hot(inv, uniq.numel()).to(torch.float64)  # (n, C)
    sums = dist @ onehot  # (n, C): total distance to each group
    counts = onehot.sum(0)  # (C,)
    own = counts[inv]
    a = sums.gather(1, inv[:, None]).squeeze(1) / (own - 1).clamp_min(1)
    means = sums / counts
    means = means.masked_fill(onehot.bool(), float("inf"))
    b = means.min(1).values
    s = (b - a) / torch.maximum(a, b).clamp_min(1e-300)
    s = torch.where(own > 1, s, torch.zeros_like(s))
    return float(s.mean())


def probe_actions(space: SpaceSpec, per_dim: int = 3) -> torch.Tensor:
    """The actions the quality measure groups by: every discrete action, or a grid of box actions."""
    if space.discrete:
        return torch.arange(space.action_n, dtype=torch.float32)[:, None]
    axes = [torch.linspace(lo, hi, per_dim) for lo, hi in zip(space.action_low, space.action_high)]
    return torch.cartesian_prod(*axes).reshape(-1, space.action_size).to(torch.float32)


def sta_quality(
    sta: StateTransitionAutoencoder,
    obs: torch.Tensor,
    action: torch.Tensor,
    next_obs: torch.Tensor,
    generator: torch.Generator,
    max_states: int = 200,
) -> dict[str, float]:
    """Held-out quality of an STA: reconstruction error and the silhouette of generated ``d``.

    ``recon_mse``: mean squared error per component of ``d`` reconstructed through the encoder
    mean. ``silhouette``: for up to ``max_states`` held-out states and every probe action
    (:func:`probe_actions`), one generated ``d̂``; the silhouette of those ``d̂`` grouped by action
    (the authors' measure: high when the STA separates the effects of different actions).
    """
    d = (next_obs - obs).to(torch.float32)
    recon = float(((sta.reconstruct(obs, action, next_obs) - d) ** 2).mean())
    states = obs[:max_states]
    acts = probe_actions(sta.space)
    n_s, n_a = states.shape[0], acts.shape[0]
    rep_s = states.repeat_interleave(n_a, dim=0)
    rep_a = acts.repeat(n_s, 1)
    labels = torch.arange(n_a).repeat(n_s)
    d_hat = sta.sample(rep_s, rep_a, generator)
    return {"recon_mse": recon, "silhouette": silhouette_score(d_hat, labels)}
