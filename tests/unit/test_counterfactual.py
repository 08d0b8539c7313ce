"""Counterfactual actions: untaken discrete actions, KDE entropy estimators, max-entropy sampling."""

from __future__ import annotations

import math

import pytest
import torch

from cea_ros.core.counterfactual import (
    _grid_entropy_and_grad,
    _mc_entropy_and_grad,
    auto_grid_points,
    choose_estimator,
    discrete_counterfactuals,
    kde_entropy,
    kde_grid_entropy,
    kde_mc_entropy,
    max_entropy_actions,
    trapezoid_weights,
    uniform_points,
)

SQRT02 = math.sqrt(0.2)


pytestmark = pytest.mark.usefixtures("one_thread")


def gaussian_entropy(d: int, sigma: float) -> float:
    """Closed form: ``d/2 log(2 pi e sigma^2)``."""
    return 0.5 * d * math.log(2 * math.pi * math.e * sigma * sigma)


# --- discrete ----------------------------------------------------------------------------------
def test_discrete_counterfactuals_by_hand() -> None:
    rows, cf = discrete_counterfactuals(torch.tensor([0, 2]), 3)
    assert rows.tolist() == [0, 0, 1, 1]
    assert cf.tolist() == [1, 2, 0, 1]


def test_discrete_counterfactuals_edge_cases() -> None:
    rows, cf = discrete_counterfactuals(torch.tensor([0]), 1)  # a single action has no alternative
    assert rows.numel() == 0 and cf.numel() == 0
    with pytest.raises(ValueError, match=r"\[0, 3\)"):
        discrete_counterfactuals(torch.tensor([3]), 3)


# --- estimators ----------------------------------------------------------------------------------
def test_trapezoid_weights_by_hand() -> None:
    assert trapezoid_weights(3).tolist() == [0.5, 1.0, 0.5]
    assert trapezoid_weights(5, 0.0, 4.0).tolist() == [0.5, 1.0, 1.0, 1.0, 0.5]
    with pytest.raises(ValueError):
        trapezoid_weights(1)


@pytest.mark.parametrize(
    "d,sigma,points,low,high",
    [(1, 0.2, 100, -1.0, 1.0), (1, SQRT02, 100, -2.0, 2.0), (2, 0.2, 64, -1.0, 1.0), (3, 0.25, 24, -1.0, 1.0)],
)
def test_grid_entropy_matches_closed_form_gaussian(d: int, sigma: float, points: int, low: float, high: float) -> None:
    # one kernel in the middle of the box is a Gaussian; the box holds all but ~1e-4 of its mass
    h = kde_grid_entropy(torch.zeros(1, 1, d, dtype=torch.float64), sigma, points, low, high)
    assert float(h) == pytest.approx(gaussian_entropy(d, sigma), abs=3e-3)


@pytest.mark.parametrize("d", [4, 6])
def test_mc_entropy_matches_closed_form_gaussian(d: int) -> None:
    g = torch.Generator().manual_seed(0)
    pts = uniform_points(1 << 17, -torch.ones(d, dtype=torch.float64), torch.ones(d, dtype=torch.float64), g)
    h = kde_mc_entropy(torch.zeros(1, 1, d, dtype=torch.float64), 0.3, pts)
    true = gaussian_entropy(d, 0.3)
    assert abs(float(h) - true) < 0.05 * abs(true) + 0.02


def test_grid_and_mc_agree_on_a_mixture() -> None:
    g = torch.Generator().manual_seed(1)
    x = torch.rand(3, 4, 2, generator=g, dtype=torch.float64) * 2 - 1
    grid = kde_grid_entropy(x, 0.3, 64)
    pts = uniform_points(1 << 17, -torch.ones(2, dtype=torch.float64), torch.ones(2, dtype=torch.float64), g)
    mc = kde_mc_entropy(x, 0.3, pts)
    assert torch.allclose(grid, mc, atol=0.03)


@pytest.mark.parametrize("normalize", [False, True])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_grid_gradient_is_the_gradient_of_the_estimate(d: int, normalize: bool) -> None:
    g = torch.Generator().manual_seed(d)
    x = (torch.rand(2, 4, d, generator=g, dtype=torch.float64) * 3 - 1.5).requires_grad_(True)
    h = kde_grid_entropy(x, 0.4, 12, -1.5, 1.5, normalize)
    (auto,) = torch.autograd.grad(h.sum(), x)
    h2, manual = _grid_entropy_and_grad(x.detach(), 0.4, 12, -1.5, 1.5, normalize)
    assert torch.allclose(h, h2)
    assert torch.allclose(auto, manual, atol=1e-10)


@pytest.mark.parametrize("normalize", [False, True])
def test_mc_gradient_is_the_gradient_of_the_estimate(normalize: bool) -> None:
    g = torch.Generator().manual_seed(3)
    x = (torch.rand(2, 5, 4, generator=g, dtype=torch.float64) * 2 - 1).requires_grad_(True)
    pts = uniform_points(300, -torch.ones(4, dtype=torch.float64), torch.ones(4, dtype=torch.float64), g)
    h = kde_mc_entropy(x, 0.3, pts, normalize=normalize)
    (auto,) = torch.autograd.grad(h.sum(), x)
    _, manual = _mc_entropy_and_grad(x.detach(), 0.3, pts, normalize=normalize)
    assert torch.allclose(auto, manual, atol=1e-10)


def test_estimator_is_chosen_by_dimension() -> None:
    assert [choose_estimator(d) for d in range(1, 7)] == ["grid"] * 3 + ["mc"] * 3
    assert choose_estimator(5, "grid") == "grid"
    with pytest.raises(ValueError):
        choose_estimator(2, "kde")
    assert auto_grid_points(1, SQRT02) == 100  # the paper's grid
    assert 16 <= auto_grid_points(2, SQRT02) <= 64


def test_kde_entropy_mc_needs_a_generator() -> None:
    with pytest.raises(ValueError, match="Generator"):
        kde_entropy(torch.zeros(1, 1, 5), 0.3)


# --- the sampler ---------------------------------------------------------------------------------
def _spread(real: torch.Tensor, new: torch.Tensor, low: float, high: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per row: the smallest pairwise distance of real + new, and the coverage radius of the box
    (the largest distance from a point of a 41^D grid to its nearest sample)."""
    a = torch.cat([real[:, None, :], new], dim=1)
    pair = torch.cdist(a, a) + torch.eye(a.shape[1]) * 1e9
    d = a.shape[2]
    g = torch.linspace(low, high, 41)
    pts = g[:, None] if d == 1 else torch.cartesian_prod(g, g)
    cover = torch.cdist(pts[None].expand(a.shape[0], -1, -1), a).amin(2).amax(1)
    return pair.amin((1, 2)), cover


def _run(
    d: int, n: int, low: float, high: float, steps: int = 20, **kw: object
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    rows = 200  # independent trials of the same figure, one per batch row
    real = torch.zeros(rows, d)
    before = max_entropy_actions(real, low, high, n, torch.Generator().manual_seed(7), steps=0, **kw)
    after = max_entropy_actions(real, low, high, n, torch.Generator().manual_seed(7), steps=steps, **kw)
    return real, before, after


def test_sampler_spreads_one_real_and_three_new_in_1d() -> None:
    # the paper's 1-D figure: Pendulum's box [-2, 2], kernel variance 0.2, one real action
    real, before, after = _run(1, 3, -2.0, 2.0)
    h0 = kde_entropy(torch.cat([real[:, None], before], 1), SQRT02, -2.0, 2.0)
    h1 = kde_entropy(torch.cat([real[:, None], after], 1), SQRT02, -2.0, 2.0)
    assert bool((h1 > h0).all())  # every row's estimated entropy went up
    gap0, cover0 = _spread(real, before, -2.0, 2.0)
    gap1, cover1 = _spread(real, after, -2.0, 2.0)
    assert float(cover1.median()) < 0.8 < float(cover0.median())  # ideal for 4 points on [-2, 2]: 0.5
    assert float((cover1 < cover0).float().mean()) > 0.9
    assert float(gap1.median()) > 0.6 > float(gap0.median())
    assert bool(((after >= -2.0) & (after <= 2.0)).all())


def test_stratified_start_avoids_collapsed_pairs_in_1d() -> None:
    _, _, plain = _run(1, 3, -2.0, 2.0)
    real, _, strat = _run(1, 3, -2.0, 2.0, init="stratified")
    assert float(_spread(real, strat, -2.0, 2.0)[0].quantile(0.1)) > 0.5
    assert float(_spread(real, plain, -2.0, 2.0)[0].quantile(0.1)) < 0.5  # measured: ~0.23


def test_sampler_spreads_one_real_and_nine_new_in_2d() -> None:
    # the paper's 2-D figure: LunarLander's box [-1, 1]^2, one real action and 9 new
    real, before, after = _run(2, 9, -1.0, 1.0)
    h0 = kde_entropy(torch.cat([real[:, None], before], 1), SQRT02)
    h1 = kde_entropy(torch.cat([real[:, None], after], 1), SQRT02)
    assert bool((h1 > h0).all())
    _, cover0 = _spread(real, before, -1.0, 1.0)
    _, cover1 = _spread(real, after, -1.0, 1.0)
    assert float(cover1.median()) < 0.85 < float(cover0.median())
    # every quadrant of the box holds a new sample in most rows
    quads = torch.stack(
        [((after[..., 0] * sx > 0) & (after[..., 1] * sy > 0)).any(1) for sx in (-1, 1) for sy in (-1, 1)], 1
    )
    assert float(quads.all(1).float().mean()) > 0.9


def test_normalised_entropy_separates_samples_the_plain_one_stacks_in_2d() -> None:
    # with a wide kernel the plain box integral rewards stacking samples (measured weak point);
    # renormalising the KDE to the box removes that reward
    real, _, plain = _run(2, 9, -1.0, 1.0)
    _, _, norm = _run(2, 9, -1.0, 1.0, normalize=True, init="stratified")
    gap_plain, _ = _spread(real, plain, -1.0, 1.0)
    gap_norm, cover_norm = _spread(real, norm, -1.0, 1.0)
    assert float(gap_norm.median()) > 0.45 > 0.2 > float(gap_plain.median())
    assert float(cover_norm.median()) < 0.7


@pytest.mark.parametrize("d", [1, 2, 3, 4, 6])
def test_sampler_works_for_dims_1_to_6(d: int) -> None:
    g = torch.Generator().manual_seed(d)
    low, high = -torch.ones(d), torch.ones(d) * 2
    real = low + (high - low) * torch.rand(16, d, generator=g)
    real[0] = 5.0  # out of the box: clamped, not an error
    out = max_entropy_actions(real, low, high, 4, g, steps=10, mc_points=256)
    assert out.shape == (16, 4, d)
    assert bool(((out >= low) & (out <= high)).all())
    gen = torch.Generator().manual_seed(11)
    before = max_entropy_actions(real, low, high, 4, torch.Generator().manual_seed(0), steps=0)
    after = max_entropy_actions(real, low, high, 4, torch.Generator().manual_seed(0), steps=10, mc_points=256)
    realc = torch.minimum(torch.maximum(real, low), high)[:, None]
    kw = {"estimator": "auto", "mc_points": 4096, "generator": gen}
    h0 = kde_entropy(torch.cat([realc, before], 1), SQRT02, low, high, **kw)
    h1 = kde_entropy(torch.cat([realc, after], 1), SQRT02, low, high, **kw)
    assert float((h1 > h0).float().mean()) >= 0.75


def test_sampler_is_deterministic_given_the_generator() -> None:
    real = torch.zeros(4, 2)
    a = max_entropy_actions(real, -1.0, 1.0, 3, torch.Generator().manual_seed(5))
    b = max_entropy_actions(real, -1.0, 1.0, 3, torch.Generator().manual_seed(5))
    c = max_entropy_actions(real, -1.0, 1.0, 3, torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_sampler_rejects_bad_arguments() -> None:
    g = torch.Generator()
    with pytest.raises(ValueError, match="standard deviation"):
        max_entropy_actions(torch.zeros(2, 1), -1.0, 1.0, 3, g, bandwidth=0.0)
    with pytest.raises(ValueError, match="init"):
        max_entropy_actions(torch.zeros(2, 1), -1.0, 1.0, 3, g, init="lattice")
    with pytest.raises(ValueError, match="low < high"):
        max_entropy_actions(torch.zeros(2, 1), 1.0, 1.0, 3, g)
