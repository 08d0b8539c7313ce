"""The AMX nearest-neighbour search: its error bound holds and its result is the float32 nearest row."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cea_ros.core import nn_amx
from cea_ros.core.augmenter import build_augmenter
from cea_ros.core.buffers.base import ReplayBuffer
from cea_ros.core.nn_search import nearest_real, resolve_backend
from cea_ros.core.spaces import SpaceSpec

needs_amx = pytest.mark.skipif(not nn_amx.available(), reason=nn_amx.unavailable_reason() or "-")


def _block_minima(q: torch.Tensor, t: torch.Tensor, center: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The kernel's per-block minima, the query norms and the block norms, straight from the library."""
    o = q.shape[1]
    steps = nn_amx.steps_for(o)
    rows, btmax = nn_amx.prepare_targets(t, center, None)
    nb = btmax.shape[0]
    padded = torch.empty(nb * nn_amx.BLOCK, rows.shape[1], dtype=torch.bfloat16)
    padded[: len(t)] = rows
    nn_amx.fill_invalid(padded[len(t) :], o)
    n_pad = (len(q) + 31) // 32 * 32
    tiles = torch.empty(n_pad * 32 * steps, dtype=torch.bfloat16)
    qnorm = torch.empty(len(q))
    lib = nn_amx._lib
    lib.nn_amx_queries(q.data_ptr(), len(q), o, center.data_ptr(), steps, n_pad, tiles.data_ptr(), qnorm.data_ptr())
    bmin = torch.empty(nb, n_pad)
    lib.nn_amx_scan(padded.data_ptr(), nb * 32, steps, tiles.data_ptr(), n_pad, bmin.data_ptr())
    return bmin[:, : len(q)], qnorm, btmax


@needs_amx
@pytest.mark.parametrize("o,offset", [(1, 0.0), (7, 5.0), (37, 0.0), (64, 100.0), (100, 0.0)])
def test_the_error_bound_holds_for_every_block(o: int, offset: float) -> None:
    """|kernel minimum - exact minimum of |t|^2 - 2 q.t| <= bound, for every (query, block)."""
    g = torch.Generator().manual_seed(o)
    t = torch.rand(1000, o, generator=g) * 3 + offset
    q = torch.rand(70, o, generator=g) * 3 + offset
    center = q.mean(0)
    bmin, qnorm, btmax = _block_minima(q, t, center)
    tc = (t - center).double()
    qc = (q - center).double()
    exact = tc.square().sum(1)[None, :] - 2 * qc @ tc.T  # (Q, N)
    nb = btmax.shape[0]
    pad = torch.full((len(q), nb * 32), math.inf, dtype=torch.float64)
    pad[:, : len(t)] = exact
    exact_min = pad.view(len(q), nb, 32).amin(2).T  # (nb, Q)
    err = (bmin.double() - exact_min).abs()
    bound = torch.tensor([[nn_amx.error_bound(float(qn), float(bt), o) for qn in qnorm] for bt in btmax])
    assert bool((err <= bound).all()), float((err / bound).max())
    assert float((err / bound).max()) > 1e-4  # the bound is not vacuous: errors come near it


def _reference(q: torch.Tensor, t: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Float64 exhaustive search: the nearest valid finite row (first on ties) and its distance^2."""
    ok = valid & torch.isfinite(t).all(1)
    d = (q.double()[:, None, :] - torch.nan_to_num(t.double())[None]).square().sum(-1)
    d[:, ~ok] = math.inf
    v, i = d.min(1)
    i[torch.isinf(v)] = -1
    return i, v


@needs_amx
@pytest.mark.parametrize("o", [1, 2, 5, 25, 37, 64, 100])
def test_nearest_row_equals_an_exhaustive_search(o: int) -> None:
    """Random rows plus NaN/inf rows, invalid rows, exact duplicates and near-ties, N and Q not
    multiples of the block sizes, data far from the origin: the float64 nearest row (ties: the
    first), or one whose float64 distance equals it to float32 rounding."""
    g = torch.Generator().manual_seed(100 + o)
    n, nq = 1037, 83
    t = torch.rand(n, o, generator=g) + 1000.0
    q = torch.rand(nq, o, generator=g) + 1000.0
    t[500:540] = t[100:140]  # exact duplicates: the first must win
    q[:10] = t[100:110]
    q[10:20] = t[200:210] + 1e-4 * torch.randn(10, o, generator=g)  # near-ties with row 200+
    t[600:610] = t[200:210] + 1e-4 * torch.randn(10, o, generator=g)
    t[7, 0] = math.nan
    t[8, -1] = math.inf
    q[20] = t[7].nan_to_num(1000.0)  # nearest to a NaN row: must not pick it
    valid = torch.rand(n, generator=g) > 0.1
    valid[100:110] = True
    ref_i, ref_d = _reference(q, t, valid)
    target, dist2, evals = nn_amx.nearest_real_amx(q, t, valid)
    got_d = (q.double() - t[target.clamp_min(0)].double()).square().sum(1)
    same = target == ref_i
    tie = torch.isclose(got_d, ref_d, rtol=1e-5, atol=1e-9)
    assert bool((same | tie).all()), (target[~(same | tie)], ref_i[~(same | tie)])
    assert target[:10].tolist() == list(range(100, 110))  # duplicates: the first index
    assert bool(valid[target].all()) and bool(torch.isfinite(t[target]).all())
    assert torch.allclose(dist2.double(), got_d, rtol=1e-5, atol=1e-6)
    assert evals >= nq


@needs_amx
def test_chunks_tails_and_a_partial_cache_give_the_same_rows(monkeypatch: pytest.MonkeyPatch) -> None:
    g = torch.Generator().manual_seed(5)
    t = torch.randn(3001, 37, generator=g)
    q = torch.randn(300, 37, generator=g)
    valid = torch.rand(3001, generator=g) > 0.2
    whole = nn_amx.nearest_real_amx(q, t, valid)[0]
    assert torch.equal(whole, _reference(q, t, valid)[0])
    monkeypatch.setattr(nn_amx, "QUERY_CHUNK_BYTES", 4 * 95 * 32)  # 32 queries per scan
    monkeypatch.setattr(nn_amx, "TAIL_ROWS", 256)  # 12 target segments
    center = q.mean(0)
    rows, bt = nn_amx.prepare_targets(t[:1000], center, valid[:1000])
    part = nn_amx.AmxTargets(rows, 1000, center, bt)  # holds the first 1000 rows only
    assert torch.equal(nn_amx.nearest_real_amx(q, t, valid)[0], whole)
    assert torch.equal(nn_amx.nearest_real_amx(q, t, valid, prepared=part)[0], whole)


@needs_amx
def test_the_filter_evaluates_few_blocks() -> None:
    """On spread-out data nearly every query's nearest block is found by the filter alone."""
    g = torch.Generator().manual_seed(6)
    t = torch.rand(20000, 37, generator=g)
    q = torch.rand(384, 37, generator=g)
    _, _, evals = nn_amx.nearest_real_amx(q, t, None)
    assert evals < 3 * 384  # of 625 blocks per query


def test_without_the_kernel_auto_means_torch_and_amx_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(nn_amx, "_state", "libnn_amx.so is not built (run `make install`)")
    assert not nn_amx.available()
    assert resolve_backend("auto", "l2") == "torch"
    with pytest.raises(ValueError, match="unavailable: libnn_amx.so is not built"):
        resolve_backend("amx", "l2")
    space = SpaceSpec(obs_size=3, action_kind="discrete", action_n=2)
    with pytest.raises(ValueError, match="use 'auto' or 'torch'"):
        build_augmenter(space, ReplayBuffer(10, 3, 1), seed=0, overrides={"nn_backend": "amx"})
    aug = build_augmenter(space, ReplayBuffer(10, 3, 1), seed=0)
    assert aug.nn_backend == "torch" and aug.target_cache is not None and aug.target_cache.kind == "torch"
    with pytest.raises(RuntimeError, match="unavailable"):
        nn_amx.nearest_real_amx(torch.zeros(1, 3), torch.zeros(1, 3), None)


def test_amx_is_l2_only_and_backend_names_are_checked() -> None:
    with pytest.raises(ValueError, match="L2 only"):
        resolve_backend("amx", "l1")
    assert resolve_backend("auto", "l1") == "torch"
    with pytest.raises(ValueError, match="nn_backend must be one of"):
        resolve_backend("gpu", "l2")
    with pytest.raises(ValueError, match="nn_backend must be one of"):
        build_augmenter(
            SpaceSpec(obs_size=3, action_kind="discrete", action_n=2),
            ReplayBuffer(10, 3, 1),
            seed=0,
            overrides={"nn_backend": "gpu"},
        )


@needs_amx
def test_nearest_real_with_amx_keeps_the_closest_pairs_in_order() -> None:
    rng = np.random.default_rng(7)
    t = rng.random((5000, 25), dtype=np.float32)
    q = torch.from_numpy(rng.random((512, 25), dtype=np.float32))
    valid = rng.random(5000) > 0.25
    a = nearest_real(q, t, valid, "l2", 51, backend="amx")
    b = nearest_real(q, t, valid, "l2", 51, backend="torch")
    assert a.query.tolist() == b.query.tolist() and a.target.tolist() == b.target.tolist()
    assert torch.allclose(a.dist, b.dist, rtol=1e-5) and bool((a.dist[1:] >= a.dist[:-1]).all())
