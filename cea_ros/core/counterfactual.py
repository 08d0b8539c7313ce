"""Counterfactual actions: every untaken action (discrete) or maximum-entropy sampling (continuous).

Continuous spaces follow the paper: the real action and ``n`` new samples form a Gaussian kernel
density estimate (KDE) over the action box; the new samples are moved by gradient ascent (Adam) on
the estimated entropy ``H = -∫_box p log p`` and clamped to the box, which spreads them over the
empty parts of the action space. Everything is vectorised over the batch and the samples; the
KDE lives in the action's own units (the paper's), with an isotropic kernel whose *standard
deviation* is the bandwidth.

Two estimators of ``H``:

* ``grid``: the trapezoid rule on a regular grid over the box (the paper's estimator). The
  Gaussian kernel is a product over dimensions, so the density on the grid is built from 1-D
  kernel tables and one batched matrix product; the cost is ``G^D`` per row, cheap up to 3-D.
* ``mc``: Monte Carlo over ``M`` uniform points in the box, ``H ≈ -vol · mean_u p(u) log p(u)``,
  fresh points each ascent step; the cost is ``M · (n + 1)`` per row whatever the dimension.

``auto`` picks the grid up to 3-D and Monte Carlo beyond. The gradient is the analytic gradient of
the estimate, written out (and tested against autograd).

Two options that are off by default (the paper's behaviour) and measured in the tests:
``normalize`` renormalises the KDE to a density on the box before taking its entropy (the plain
box integral rewards pushing kernels out of the box wherever ``p > 1/e``, which stacks samples on
the bounds of small boxes), and ``init="stratified"`` starts the new samples from a Latin
hypercube instead of independent uniform draws.
"""

from __future__ import annotations

import functools
import math

import torch

AUTO_GRID_LIMITS = {1: (100, 100), 2: (16, 64), 3: (12, 24)}
"""Per action dimension, the (least, most) grid points per dimension that ``grid_points=0`` picks."""
GRID_MAX_DIM = 3
"""``auto`` uses the grid estimator up to this action dimension, Monte Carlo beyond."""
INITS = ("uniform", "stratified", "grid")
_LETTERS = "xyzuvw"


def discrete_counterfactuals(actions: torch.Tensor, n_actions: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Every untaken action of every row.

    ``actions``: shape ``(k,)`` integer indices. Returns ``(rows, cf_actions)``, each of shape
    ``(k * (n_actions - 1),)``, row-major: row ``i``'s counterfactual actions in increasing order.
    """
    actions = actions.reshape(-1).long()
    k = actions.shape[0]
    if n_actions < 2 or k == 0:
        empty = torch.zeros(0, dtype=torch.long, device=actions.device)
        return empty, empty.clone()
    bad = (actions < 0) | (actions >= n_actions)
    if bool(bad.any()):
        raise ValueError(f"discrete actions must be integers in [0, {n_actions}); got {actions[bad][:5].tolist()}")
    cf = _untaken_table(n_actions).to(actions.device)[actions]
    rows = torch.arange(k, device=actions.device).repeat_interleave(n_actions - 1)
    return rows, cf.reshape(-1)


@functools.lru_cache(maxsize=32)
def _untaken_table(n_actions: int) -> torch.Tensor:
    """Row ``a``: the actions other than ``a``, in increasing order (``(n, n - 1)`` long)."""
    return torch.tensor([[b for b in range(n_actions) if b != a] for a in range(n_actions)], dtype=torch.long)


def auto_grid_points(dim: int, bandwidth: float, width: float = 2.0) -> int:
    """Grid points per dimension for ``grid_points=0``: spacing <= bandwidth / 2 within limits.

    ``width`` is the widest side of the box. 1-D: 100 points (the paper's grid); 2-D: 16 to 64;
    3-D: 12 to 24; beyond: 8 (only when the grid is forced).
    """
    least, most = AUTO_GRID_LIMITS.get(dim, (8, 8))
    return int(min(most, max(least, math.ceil(2.0 * width / bandwidth) + 1)))


def choose_estimator(dim: int, estimator: str = "auto") -> str:
    """``grid`` or ``mc`` for an action dimension: ``auto`` = grid up to 3-D, Monte Carlo beyond."""
    if estimator == "auto":
        return "grid" if dim <= GRID_MAX_DIM else "mc"
    if estimator not in ("grid", "mc"):
        raise ValueError(f"estimator must be 'auto', 'grid' or 'mc', got {estimator!r}")
    return estimator


def trapezoid_weights(
    n: int, low: float = -1.0, high: float = 1.0, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """Trapezoid-rule weights of ``n >= 2`` equally spaced points on ``[low, high]``."""
    if n < 2:
        raise ValueError(f"the trapezoid rule needs >= 2 points, got {n}")
    w = torch.full((n,), (high - low) / (n - 1), dtype=dtype, device=device)
    w[0] *= 0.5
    w[-1] *= 0.5
    return w


def _box(
    low: torch.Tensor | float, high: torch.Tensor | float, d: int, like: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    lo = torch.as_tensor(low, dtype=like.dtype, device=like.device).reshape(-1).expand(d).contiguous()
    hi = torch.as_tensor(high, dtype=like.dtype, device=like.device).reshape(-1).expand(d).contiguous()
    if bool((hi <= lo).any()):
        raise ValueError("the action box needs low < high in every dimension")
    return lo, hi


def _grid(lo: torch.Tensor, hi: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension grid points ``(D, n)`` and trapezoid weights ``(D, n)``."""
    t = torch.linspace(0.0, 1.0, n, dtype=lo.dtype, device=lo.device)
    pts = lo[:, None] + (hi - lo)[:, None] * t[None, :]
    w = ((hi - lo) / (n - 1))[:, None].expand(-1, n).clone()
    w[:, 0] *= 0.5
    w[:, -1] *= 0.5
    return pts, w


def _outer(ws: list[torch.Tensor]) -> torch.Tensor:
    out = ws[0]
    for w in ws[1:]:
        out = out[..., None] * w
    return out


def _grid_density(k: torch.Tensor) -> torch.Tensor:
    """KDE on the tensor grid from kernel tables ``k (B, m, D, G)``: ``(B, G, ..., G)``."""
    b, m, d, _ = k.shape
    if d == 1:
        return k[:, :, 0, :].mean(1)
    if d == 2:
        return torch.bmm(k[:, :, 0, :].transpose(1, 2), k[:, :, 1, :]) * (1.0 / m)
    dims = _LETTERS[:d]
    return torch.einsum(",".join(f"bj{c}" for c in dims) + "->b" + dims, *k.unbind(2)) * (1.0 / m)


def _entropy_from_density(p: torch.Tensor, w: torch.Tensor, normalize: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``H`` per row and ``dH/dp`` for quadrature weights ``w`` (same trailing shape as ``p``).

    Plain: ``H = -Σ w p log p``, ``dH/dp = -w (log p + 1)``. Normalised (``q = p / Z``,
    ``Z = Σ w p``): ``H = -Σ w q log q``, ``dH/dp = (w / Z) (S / Z - log p)`` with ``S = Σ w p log p``.
    """
    b = p.shape[0]
    logp = torch.log(p.clamp_min(1e-30))
    s = (w * p * logp).reshape(b, -1).sum(1)
    shape = (b,) + (1,) * (p.dim() - 1)
    if not normalize:
        return -s, -(w * (logp + 1.0))
    z = (w * p).reshape(b, -1).sum(1).clamp_min(1e-30)
    h = -s / z + torch.log(z)
    return h, (w / z.view(shape)) * ((s / z).view(shape) - logp)


def kde_grid_entropy(
    samples: torch.Tensor,
    bandwidth: float,
    grid_points: int,
    low: torch.Tensor | float = -1.0,
    high: torch.Tensor | float = 1.0,
    normalize: bool = False,
) -> torch.Tensor:
    """Entropy over the box ``[low, high]`` of each row's Gaussian KDE, trapezoid rule on a grid.

    ``samples``: ``(B, m, D)`` kernel centres; ``bandwidth``: the kernel *standard deviation*, in
    action units; ``grid_points``: points per dimension. Returns ``(B,)``; differentiable.
    """
    return _grid_entropy_and_grad(samples, bandwidth, grid_points, low, high, normalize, need_grad=False)[0]


def _grid_entropy_and_grad(
    samples: torch.Tensor,
    bandwidth: float,
    grid_points: int,
    low: torch.Tensor | float = -1.0,
    high: torch.Tensor | float = 1.0,
    normalize: bool = False,
    need_grad: bool = True,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Grid/trapezoid entropy of each row's KDE and its analytic gradient w.r.t. the centres.

    With ``A = dH/dp`` on the grid, ``dH/dx_jd = (1/m) Σ_g A_g K'_d(g_d - x_jd) Π_{d' != d}
    K_d'(g_d' - x_jd')`` where ``K'(u) = K(u) u / h^2``. Every sum over the grid is a batched
    matrix product (1-D, 2-D) or an einsum (3-D and up) over per-dimension kernel tables.
    """
    b, m, d = samples.shape
    if d > len(_LETTERS):
        raise ValueError(f"the grid estimator supports at most {len(_LETTERS)} dimensions, got {d}")
    lo, hi = _box(low, high, d, samples)
    gpts, gw = _grid(lo, hi, grid_points)
    h2 = bandwidth * bandwidth
    diff = gpts - samples[..., None]  # (B, m, D, G)
    k = torch.exp(diff * diff * (-0.5 / h2)) * (1.0 / (math.sqrt(2.0 * math.pi) * bandwidth))
    p = _grid_density(k)
    h, a = _entropy_from_density(p, _outer(list(gw.unbind(0))), normalize)
    if not need_grad:
        return h, None
    a = a * (1.0 / m)
    kp = k * diff * (1.0 / h2)  # d/dx of K(g - x)
    if d == 1:
        grad = (kp[:, :, 0, :] * a[:, None, :]).sum(-1)[..., None]
    elif d == 2:
        t_y = torch.bmm(a, k[:, :, 1, :].transpose(1, 2))  # (B, Gx, m) = Σ_y A[x, y] K_y[j, y]
        t_x = torch.bmm(a.transpose(1, 2), k[:, :, 0, :].transpose(1, 2))  # (B, Gy, m)
        grad = torch.stack(
            [(kp[:, :, 0, :] * t_y.transpose(1, 2)).sum(-1), (kp[:, :, 1, :] * t_x.transpose(1, 2)).sum(-1)],
            dim=2,
        )
    else:
        dims = _LETTERS[:d]
        expr = "b" + dims + "," + ",".join(f"bj{c}" for c in dims) + "->bj"
        ks, kps = k.unbind(2), kp.unbind(2)
        grad = torch.stack(
            [torch.einsum(expr, a, *[kps[i] if i == j else ks[i] for i in range(d)]) for j in range(d)],
            dim=2,
        )
    return h, grad


def kde_mc_entropy(
    samples: torch.Tensor,
    bandwidth: float,
    points: torch.Tensor,
    low: torch.Tensor | float = -1.0,
    high: torch.Tensor | float = 1.0,
    normalize: bool = False,
) -> torch.Tensor:
    """Entropy over the box of each row's Gaussian KDE, Monte Carlo over ``points``.

    ``points``: ``(M, D)`` uniform points in ``[low, high]`` (shared by all rows); ``bandwidth``:
    the kernel *standard deviation*. ``H ≈ -vol · mean_u p(u) log p(u)``. Returns ``(B,)``;
    differentiable.
    """
    return _mc_entropy_and_grad(samples, bandwidth, points, low, high, normalize, need_grad=False)[0]


def _mc_entropy_and_grad(
    samples: torch.Tensor,
    bandwidth: float,
    points: torch.Tensor,
    low: torch.Tensor | float = -1.0,
    high: torch.Tensor | float = 1.0,
    normalize: bool = False,
    need_grad: bool = True,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Monte Carlo entropy (as :func:`kde_mc_entropy`) and its analytic gradient w.r.t. the centres."""
    _, m, d = samples.shape
    lo, hi = _box(low, high, d, samples)
    vol = float(torch.prod(hi - lo))
    h2 = bandwidth * bandwidth
    n_pts = points.shape[0]
    u2 = (points * points).sum(1)
    s2 = (samples * samples).sum(2)
    sq = (u2[None, :, None] - 2.0 * torch.einsum("ud,bjd->buj", points, samples) + s2[:, None, :]).clamp_min(0.0)
    log_norm = -0.5 * d * math.log(2.0 * math.pi * h2)
    e = torch.exp(sq * (-0.5 / h2) + log_norm) * (1.0 / m)  # (B, M, m)
    p = e.sum(2)
    w = torch.full((n_pts,), vol / n_pts, dtype=samples.dtype, device=samples.device)
    h, a = _entropy_from_density(p, w, normalize)
    if not need_grad:
        return h, None
    ae = a[..., None] * e  # (B, M, m)
    grad = (torch.einsum("buj,ud->bjd", ae, points) - samples * ae.sum(1)[..., None]) * (1.0 / h2)
    return h, grad


def uniform_points(n: int, low: torch.Tensor, high: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """``(n, D)`` points uniform in the box ``[low, high]``."""
    u = torch.rand(n, low.numel(), generator=generator, dtype=low.dtype, device=low.device)
    return low + (high - low) * u


def kde_entropy(
    samples: torch.Tensor,
    bandwidth: float,
    low: torch.Tensor | float = -1.0,
    high: torch.Tensor | float = 1.0,
    estimator: str = "auto",
    grid_points: int = 0,
    mc_points: int = 1024,
    generator: torch.Generator | None = None,
    normalize: bool = False,
) -> torch.Tensor:
    """Estimated entropy over the box of each row's KDE with the chosen estimator, ``(B,)``.

    ``bandwidth`` is the kernel standard deviation. Monte Carlo draws its points from ``generator``.
    """
    d = samples.shape[-1]
    lo, hi = _box(low, high, d, samples)
    if choose_estimator(d, estimator) == "grid":
        gp = grid_points or auto_grid_points(d, bandwidth, float((hi - lo).max()))
        return kde_grid_entropy(samples, bandwidth, gp, lo, hi, normalize)
    if generator is None:
        raise ValueError("the Monte Carlo estimator needs a torch.Generator")
    return kde_mc_entropy(samples, bandwidth, uniform_points(mc_points, lo, hi, generator), lo, hi, normalize)


def max_entropy_actions(
    real: torch.Tensor,
    low: torch.Tensor | float,
    high: torch.Tensor | float,
    n_new: int,
    generator: torch.Generator,
    bandwidth: float = math.sqrt(0.2),
    steps: int = 20,
    lr: float = 0.08,
    estimator: str = "auto",
    grid_points: int = 0,
    mc_points: int = 512,
    normalize: bool = False,
    init: str = "uniform",
) -> torch.Tensor:
    """Counterfactual continuous actions by maximum-entropy sampling.

    ``real``: ``(B, D)`` real actions (clamped into ``[low, high]``). For every row, ``n_new``
    samples start uniform in the box (``init="stratified"``: a Latin hypercube; ``"grid"``: the
    points of an evenly spaced grid with k values per dimension, ``n_new = k ** D``); with the fixed
    real action they form a Gaussian KDE whose kernel *standard deviation* is ``bandwidth``, in
    action units (paper: variance 0.2, i.e. ``sqrt(0.2)``). ``steps`` Adam steps at ``lr`` ascend
    the estimated entropy (``estimator``, ``normalize``: see the module docstring), each followed
    by clamping to the box. Returns ``(B, n_new, D)``. Deterministic given ``generator``.
    """
    if real.dim() != 2:
        raise ValueError(f"real actions must have shape (B, D), got {tuple(real.shape)}")
    if not bandwidth > 0:
        raise ValueError(f"bandwidth (a kernel standard deviation) must be > 0, got {bandwidth}")
    if init not in INITS:
        raise ValueError(f"init must be one of {INITS}, got {init!r}")
    b, d = real.shape
    lo, hi = _box(low, high, d, real)
    real_c = torch.maximum(torch.minimum(real, hi), lo)[:, None, :]  # (B, 1, D)
    if init == "uniform":
        u = torch.rand(b, n_new, d, generator=generator, dtype=real.dtype, device=real.device)
    elif init == "grid":
        k = round(n_new ** (1.0 / d)) if n_new else 0
        if k**d != n_new:
            raise ValueError(f"init grid needs n_new = k ** {d} (k values per dimension), got {n_new}")
        axis = torch.linspace(0.0, 1.0, k, dtype=real.dtype, device=real.device) if k > 1 else torch.full((k,), 0.5)
        mesh = torch.stack(torch.meshgrid(*[axis] * d, indexing="ij"), dim=-1).reshape(n_new, d)
        u = mesh.to(real.dtype)[None].expand(b, n_new, d).clone()
    else:
        strata = torch.argsort(torch.rand(b, n_new, d, generator=generator, device=real.device), dim=1)
        jitter = torch.rand(b, n_new, d, generator=generator, dtype=real.dtype, device=real.device)
        u = (strata.to(real.dtype) + jitter) / n_new
    x = lo + (hi - lo) * u
    if n_new == 0 or steps == 0:
        return x
    m1 = torch.zeros_like(x)
    m2 = torch.zeros_like(x)
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    kind = choose_estimator(d, estimator)
    gp = grid_points or auto_grid_points(d, bandwidth, float((hi - lo).max()))
    for t in range(1, steps + 1):
        allx = torch.cat([real_c, x], dim=1)
        if kind == "grid":
            _, grad = _grid_entropy_and_grad(allx, bandwidth, gp, lo, hi, normalize)
        else:
            pts = uniform_points(mc_points, lo, hi, generator)
            _, grad = _mc_entropy_and_grad(allx, bandwidth, pts, lo, hi, normalize)
        assert grad is not None
        grad = grad[:, 1:, :]  # the real action stays where it is
        # Adam, ascending; rows are independent because the batch entropy is a sum over rows
        m1.mul_(beta1).add_(grad, alpha=1 - beta1)
        m2.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        step = (m1 / (1 - beta1**t)) / ((m2 / (1 - beta2**t)).sqrt_().add_(eps))
        x = torch.maximum(torch.minimum(x.add_(step, alpha=lr), hi), lo)
    return x
