"""Exact nearest real next state of each counterfactual query: the search behind CTP.

Exhaustive, with working memory independent of the buffer size, in one of two backends
(``CEAConfig.nn_backend``): ``torch``, blocked float32 matrix products of the expanded distance (a
first pass keeps each query's smallest distance per block, a second finds the index for the kept
queries), or ``amx`` (:mod:`cea_ros.core.nn_amx`), bf16 tiles as a filter and direct float32
distances for the rows that pass it. The kept pairs are selected with ``torch.topk`` instead of a
full sort. :class:`TargetCache` keeps a buffer's prepared rows between rounds.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch

from cea_ros.core import nn_amx
from cea_ros.core.buffers.base import ReplayBuffer
from cea_ros.core.cea_config import NN_BACKENDS


class Matches(NamedTuple):
    """Nearest real next states of a set of queries."""

    query: torch.Tensor
    """Query rows, ``(k,)`` long."""
    target: torch.Tensor
    """Matched target rows (indices into the target array), ``(k,)`` long; -1 where none."""
    dist: torch.Tensor
    """Distance of each pair in the chosen metric, ``(k,)`` float32; inf where none."""


class _L2Blocks:
    """Squared-L2 distances up to a per-query constant, as one matrix product per block.

    With queries and targets centred on the queries' mean ``c``, ``|q - t|^2 = |q|^2 + (|t|^2 - 2 q.t)``;
    the bracket is ``[q, 1, 0..] . [-2 t, |t|^2, 0..]`` (padded to a multiple of 8 columns). A target
    is invalid (``[0, +inf]``, distance inf) when ``valid`` says so or its row holds NaN/inf.
    """

    def __init__(self, queries: torch.Tensor, center: torch.Tensor | None = None) -> None:
        self.o = queries.shape[1]
        self.k = padded_width(self.o)
        self.center = queries.mean(0) if center is None else center
        qc = queries - self.center
        self.q2 = (qc * qc).sum(1)
        self.qa = torch.zeros(queries.shape[0], self.k, dtype=torch.float32)
        self.qa[:, : self.o] = qc
        self.qa[:, self.o] = 1.0

    def prepare(self, block: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
        ta = torch.empty(block.shape[0], self.k, dtype=torch.float32)
        t = ta[:, : self.o]
        torch.sub(block, self.center, out=t)
        t2 = ta[:, self.o]
        torch.sum(t * t, dim=1, out=t2)
        t.mul_(-2.0)
        ta[:, self.o + 1 :] = 0.0
        ok = torch.isfinite(t2)
        if valid is not None:
            ok &= valid
        if not bool(ok.all()):
            bad = ~ok
            ta.masked_fill_(bad[:, None], 0.0)
            t2.masked_fill_(bad, math.inf)
        return ta

    def dist(self, rows: torch.Tensor | slice, ta: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        if out is None:
            return torch.mm(self.qa[rows], ta.T)
        return torch.mm(self.qa[rows], ta.T, out=out)

    @staticmethod
    def nbytes(prepared: torch.Tensor) -> int:
        return prepared.numel() * 4


def padded_width(obs_size: int) -> int:
    """Columns of a prepared L2 row: the state, one for ``|t|^2``, zeros up to a multiple of 8."""
    return ((obs_size + 1 + 7) // 8) * 8


def resolve_backend(backend: str, metric: str) -> str:
    """The backend ``backend`` means here: ``torch`` or ``amx`` (ValueError if ``amx`` cannot run).

    ``torch``: float32 matrix products; ``amx``: a bf16 tile filter with an exact float32 finish,
    :mod:`cea_ros.core.nn_amx` (L2 only); ``auto``: amx where it runs, else torch."""
    if backend not in NN_BACKENDS:
        raise ValueError(f"nn_backend must be one of {NN_BACKENDS}, got {backend!r}")
    if backend == "amx":
        if metric != "l2":
            raise ValueError("nn_backend 'amx' searches L2 only; use 'torch' or 'auto' with distance 'l1'")
        if not nn_amx.available():
            raise ValueError(f"nn_backend 'amx' is unavailable: {nn_amx.unavailable_reason()}; use 'auto' or 'torch'")
        return "amx"
    if backend == "auto" and metric == "l2" and nn_amx.available():
        return "amx"
    return "torch"


class TargetCache:
    """A buffer's next states prepared for the L2 distance product, kept between rounds.

    ``kind="torch"`` holds float32 rows for :class:`_L2Blocks`, ``kind="amx"`` the bf16 rows of
    :func:`cea_ros.core.nn_amx.prepare_targets` (and each block's largest row norm, for the error
    bound).

    A torch row ``i`` holds ``[-2 (t_i - c), |t_i - c|^2, 0 ..]`` for slot ``i`` of the buffer, or
    ``[0 .., +inf, 0 ..]`` when the row may not be matched (counterfactual, or not finite), for the
    slots ``[0, n)``. It stays valid while the buffer only appends (the same buffer and
    ``generation``, never wrapped). The centre ``c`` is the queries' mean when the cache is built
    (as each round without a cache centres on its own queries: the expansion loses precision far
    from its centre); it is rebuilt when a round's queries' mean is further from ``c`` than the
    rows' RMS distance from ``c``. At most ``max_bytes`` of rows; later slots are prepared by each
    round as without a cache.
    """

    def __init__(self, obs_size: int, max_bytes: int, kind: str = "torch") -> None:
        if kind not in NN_BACKENDS[1:]:
            raise ValueError(f"TargetCache kind must be 'torch' or 'amx', got {kind!r}")
        self.obs_size = obs_size
        self.kind = kind
        self.k = padded_width(obs_size) if kind == "torch" else 32 * nn_amx.steps_for(obs_size)
        self.dtype = torch.float32 if kind == "torch" else torch.bfloat16
        self.max_rows = max(0, int(max_bytes) // (self.k * self.dtype.itemsize))
        self.rows = torch.empty(0, self.k, dtype=self.dtype)
        self.n = 0
        self.center: torch.Tensor | None = None
        self.spread = 0.0
        self.block_tmax = torch.zeros(0)
        self.rebuilds = 0
        self._key: tuple[int, int, int] | None = None

    def amx_targets(self) -> nn_amx.AmxTargets:
        """The cached rows as the AMX search takes them (``kind="amx"``)."""
        assert self.center is not None and self.kind == "amx"
        return nn_amx.AmxTargets(self.rows, self.n, self.center, self.block_tmax)

    def update(self, buffer: ReplayBuffer, query_mean: torch.Tensor) -> None:
        """Bring the cache up to date with ``buffer`` (prepares the rows appended since)."""
        key = (id(buffer), buffer.generation, buffer.capacity)
        stale = key != self._key or buffer.n_added > buffer.capacity or buffer.size < self.n
        if not stale and self.center is not None:
            stale = float(torch.linalg.vector_norm(query_mean - self.center)) > self.spread
        if stale:
            self._key, self.n, self.center = key, 0, None
            self.rebuilds += 1
            want = min(self.max_rows, buffer.capacity) + (nn_amx.BLOCK if self.kind == "amx" else 0)
            if self.rows.shape[0] < want:  # amx: a spare block, so the last one can be scanned whole
                self.rows = torch.empty(want, self.k, dtype=self.dtype)
            if self.kind == "amx":  # rows past n must never match (the scan reads whole blocks)
                nn_amx.fill_invalid(self.rows, self.obs_size)
                self.block_tmax = torch.zeros((self.rows.shape[0] + nn_amx.BLOCK - 1) // nn_amx.BLOCK)
        upto = min(buffer.size, self.rows.shape[0])
        if upto <= self.n:
            return
        if self.center is None:  # centred on the queries, as a round without a cache is
            t = torch.from_numpy(buffer.next_obs[:upto]).to(torch.float64)
            t = t[torch.isfinite(t).all(1)]
            self.center = query_mean.to(torch.float32).clone()
            rms = float((t - self.center.double()).square().sum(1).mean().sqrt()) if len(t) else 0.0
            self.spread = max(rms, 1e-6)
        if self.kind == "amx":  # from the start of n's block, so the block norms stay aligned
            a0 = self.n // nn_amx.BLOCK * nn_amx.BLOCK
            valid = torch.from_numpy(~buffer.is_cf[a0:upto])
            _, bt = nn_amx.prepare_targets(
                torch.from_numpy(buffer.next_obs[a0:upto]), self.center, valid, out=self.rows[a0:upto]
            )
            self.block_tmax[a0 // nn_amx.BLOCK : a0 // nn_amx.BLOCK + len(bt)] = bt
        else:
            valid = torch.from_numpy(~buffer.is_cf[self.n : upto])
            block = torch.from_numpy(buffer.next_obs[self.n : upto])
            blocks = _L2Blocks(torch.zeros(1, self.obs_size), self.center)
            self.rows[self.n : upto] = blocks.prepare(block, valid)
        self.n = upto


class _L1Blocks:
    """L1 distances per block (``torch.cdist`` with p=1); invalid (or non-finite) targets at inf."""

    def __init__(self, queries: torch.Tensor) -> None:
        self.queries = queries
        self.q2 = torch.zeros(queries.shape[0])

    def prepare(self, block: torch.Tensor, valid: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        ok = torch.isfinite(block.sum(1))
        if valid is not None:
            ok &= valid
        return torch.nan_to_num(block, nan=0.0, posinf=0.0, neginf=0.0), ~ok

    def dist(
        self, rows: torch.Tensor | slice, prepared: tuple[torch.Tensor, torch.Tensor], out: torch.Tensor | None = None
    ) -> torch.Tensor:
        block, invalid = prepared
        d = torch.cdist(self.queries[rows], block, p=1.0)
        return d.masked_fill_(invalid[None, :], math.inf)

    @staticmethod
    def nbytes(prepared: tuple[torch.Tensor, torch.Tensor]) -> int:
        return prepared[0].numel() * 4 + prepared[1].numel()


def nearest_real(
    queries: torch.Tensor,
    targets: np.ndarray | torch.Tensor,
    valid: np.ndarray | torch.Tensor | None = None,
    metric: str = "l2",
    keep: int | None = None,
    block_elems: int = 1 << 19,
    cache_bytes: int = 32 << 20,
    prepared: TargetCache | None = None,
    backend: str = "torch",
) -> Matches:
    """Exact nearest target row of every query, or only of the ``keep`` closest queries.

    ``queries``: ``(Q, O)`` finite float32; ``targets``: ``(N, O)`` (a numpy array is used without a
    copy); ``valid``: ``(N,)`` bool, the rows that may be matched (non-finite rows never are).
    ``keep=None`` returns every query in order (``target = -1``, ``dist = inf`` when no row is
    valid); ``keep=k`` returns the ``k`` pairs with the smallest distance, closest first.
    Memory: about ``block_elems`` distances at a time plus ``O(Q)``, plus at most ``cache_bytes``
    of prepared target blocks kept between the two passes; independent of ``N``.
    ``prepared`` (L2 only): a :class:`TargetCache` up to date for these ``targets``, whose baked-in
    validity is ``valid``; the rows it holds are not prepared again; its ``kind`` picks the backend.
    ``backend``: ``torch``, ``amx`` or ``auto`` (:func:`resolve_backend`): amx gives the float32
    nearest row (:mod:`cea_ros.core.nn_amx` says how), torch the nearest up to the rounding of the
    expanded distance (~1e-7 of ``|q - c|^2 + |t - c|^2``).
    """
    if metric not in ("l2", "l1"):
        raise ValueError(f"metric must be 'l2' or 'l1', got {metric!r}")
    queries = queries.to(torch.float32)
    tgt = torch.from_numpy(targets) if isinstance(targets, np.ndarray) else targets
    tgt_valid = None
    if valid is not None:
        tgt_valid = torch.from_numpy(np.asarray(valid, dtype=bool)) if isinstance(valid, np.ndarray) else valid
    n_q, n_t = queries.shape[0], tgt.shape[0]
    empty = torch.zeros(0, dtype=torch.long)
    if n_q == 0 or (keep is not None and keep <= 0):
        return Matches(empty, empty.clone(), torch.zeros(0))
    if prepared is not None and (metric != "l2" or prepared.center is None):
        prepared = None
    if prepared is not None:
        backend = prepared.kind
    if resolve_backend(backend, metric) == "amx":
        return _nearest_amx(queries, tgt, tgt_valid, keep, prepared)
    if metric == "l2":
        blocks: Any = _L2Blocks(queries, None if prepared is None else prepared.center)
    else:
        blocks = _L1Blocks(queries)
    qb = min(n_q, 512)
    tb = max(256, block_elems // qb)
    n_tb = (n_t + tb - 1) // tb
    best = torch.full((n_q,), math.inf)
    best_blk = torch.zeros(n_q, dtype=torch.long)
    buf = torch.empty(qb * tb)
    cache: dict[int, Any] = {}
    cached = 0

    def prepared_block(jb: int) -> Any:
        if jb in cache:
            return cache[jb]
        j = jb * tb
        if prepared is not None and min(j + tb, n_t) <= prepared.n:
            return prepared.rows[j : min(j + tb, n_t)]
        block_valid = None if tgt_valid is None else tgt_valid[j : j + tb]
        block = blocks.prepare(tgt[j : j + tb].to(torch.float32), block_valid)
        nonlocal cached
        if cached + blocks.nbytes(block) <= cache_bytes:
            cache[jb] = block
            cached += blocks.nbytes(block)
        return block

    # pass 1: per query, the smallest (shifted) distance and the target block that holds it.
    # Block minima go to a (target blocks x queries) table, at most 8 Mi entries at a time.
    span = max(qb, ((8 << 20) // max(1, n_tb)) // qb * qb)
    for s0 in range(0, n_q, span):
        s1 = min(n_q, s0 + span)
        table = torch.empty(n_tb, s1 - s0)
        for jb in range(n_tb):
            block = prepared_block(jb)
            nt = min(tb, n_t - jb * tb)
            for i in range(s0, s1, qb):
                nq = min(qb, s1 - i)
                d = blocks.dist(slice(i, i + nq), block, out=buf[: nq * nt].view(nq, nt))
                torch.amin(d, 1, out=table[jb, i - s0 : i - s0 + nq])
        torch.min(table, 0, out=(best[s0:s1], best_blk[s0:s1]))
    approx = best + blocks.q2
    found = torch.isfinite(approx)
    if keep is None:
        sel = torch.nonzero(found).reshape(-1)
    else:
        k = min(int(keep), int(found.sum()))
        sel = torch.topk(approx.masked_fill(~found, math.inf), k, largest=False).indices
    # pass 2: the index of the nearest row, searching only the winning block of each query
    target = torch.full((sel.shape[0],), -1, dtype=torch.long)
    if sel.numel():
        order = torch.argsort(best_blk[sel], stable=True)
        sel_sorted = sel[order]
        blk_ids, counts = torch.unique_consecutive(best_blk[sel_sorted], return_counts=True)
        start = 0
        for jb, c in zip(blk_ids.tolist(), counts.tolist()):
            rows = sel_sorted[start : start + c]
            target[order[start : start + c]] = blocks.dist(rows, prepared_block(jb)).argmin(1) + jb * tb
            start += c
    diff = queries[sel] - tgt[target.clamp_min(0)].to(torch.float32)
    dist = diff.norm(dim=1) if metric == "l2" else diff.abs().sum(1)
    if keep is None:
        all_t = torch.full((n_q,), -1, dtype=torch.long)
        all_d = torch.full((n_q,), math.inf)
        all_t[sel] = target
        all_d[sel] = dist
        return Matches(torch.arange(n_q), all_t, all_d)
    order = torch.argsort(dist, stable=True)
    return Matches(sel[order], target[order], dist[order])


def _nearest_amx(
    queries: torch.Tensor, tgt: torch.Tensor, valid: torch.Tensor | None, keep: int | None, prepared: TargetCache | None
) -> Matches:
    """:func:`nearest_real` by :func:`cea_ros.core.nn_amx.nearest_real_amx` (exact float32 result)."""
    tgt = tgt if tgt.dtype == torch.float32 else tgt.to(torch.float32)
    amx_rows = prepared.amx_targets() if prepared is not None else None
    target, dist2, _ = nn_amx.nearest_real_amx(queries, tgt, valid, prepared=amx_rows)
    dist = dist2.sqrt()
    n_q = queries.shape[0]
    if keep is None:
        return Matches(torch.arange(n_q), target, dist)
    found = torch.nonzero(target >= 0).reshape(-1)
    k = min(int(keep), found.numel())
    sel = found[torch.topk(dist[found], k, largest=False).indices]
    order = torch.argsort(dist[sel], stable=True)
    sel = sel[order]
    return Matches(sel, target[sel], dist[sel])
