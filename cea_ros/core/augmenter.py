"""CTP augmentation: counterfactual transitions matched to the closest real transition pair.

A round draws real transitions not yet used for augmentation, builds every counterfactual
``(s, â)`` (untaken discrete actions, or maximum-entropy continuous samples), predicts
``ŝ' = s + d̂`` with the STA, finds for each ``ŝ'`` the nearest real next state in the buffer
(L2 or L1; counterfactual rows are never matched), keeps the closest ``threshold_ratio`` of the
pairs, copies reward and done from the matched real transition and stores ``(s, â, r*, ŝ')``
flagged counterfactual. The nearest-neighbour search is exhaustive, with working memory
independent of the buffer size, in one of two backends (``CEAConfig.nn_backend``): ``torch``,
blocked float32 matrix products of the expanded distance (a first pass keeps each query's
smallest distance per block, a second finds the index for the kept queries), or ``amx``
(:mod:`cea_ros.core.nn_amx`), bf16 tiles as a filter and direct float32 distances for the rows
that pass it. The kept pairs are selected with ``torch.topk`` instead of a full sort.
"""

from __future__ import annotations

import math
import time
from typing import Any, NamedTuple

import numpy as np
import torch

from cea_ros.core import nn_amx
from cea_ros.core.agent import Transition
from cea_ros.core.buffers.base import ReplayBuffer
from cea_ros.core.cea_config import NN_BACKENDS, CEAConfig, cea_config_from_overrides, config_to_dict
from cea_ros.core.counterfactual import discrete_counterfactuals, max_entropy_actions
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.sta import ActionDeterminedMap, StateTransitionAutoencoder

DIAGNOSTIC_KEYS = (
    "aug_ms",
    "n_cf_added",
    "n_sources",
    "n_queries",
    "sta_loss",
    "sta_pretrained",
    "nan_rejected",
    "cf_fraction",
    "infeasible_dropped",
    "self_match_kept",
    "self_match_excluded",
)
"""Keys of the dict returned by :meth:`CounterfactualAugmenter.on_env_step` (always all of them)."""
STA_CHUNK = 4096
"""Rows per STA sampling call inside a round."""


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


def self_matches(buffer: ReplayBuffer, sources: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Which pairs are trivial: the target is the source's own row, or its next state equals the
    source state (the source's predecessor, or a state that did not change). ``targets`` < 0: no."""
    ok = targets >= 0
    t = np.where(ok, targets, 0)
    same = (buffer.next_obs[t] == buffer.obs[sources]).all(1)
    return ok & ((t == sources) | same)


def _row_keys(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    return a.view(np.dtype((np.void, a.dtype.itemsize * a.shape[1]))).reshape(-1)


def trivial_targets(buffer: ReplayBuffer, sources: np.ndarray) -> np.ndarray:
    """``(size,)`` bool: the rows a round on ``sources`` may not match with ``exclude_self_match``:
    the sources themselves and every row whose next state equals a source state."""
    n = len(buffer)
    out = np.isin(_row_keys(buffer.next_obs[:n]), _row_keys(buffer.obs[sources]))
    out[sources] = True
    return out


def _finite_rows(*arrays: np.ndarray) -> np.ndarray:
    ok = np.ones(len(arrays[0]), dtype=bool)
    for a in arrays:
        ok &= np.isfinite(a).all(axis=tuple(range(1, a.ndim))) if a.ndim > 1 else np.isfinite(a)
    return ok


class CounterfactualAugmenter:
    """Adds counterfactual transitions to a :class:`ReplayBuffer` it wraps (it does not fork it).

    Call :meth:`on_env_step` once per real environment step, after the real transition was
    stored in the buffer: it pre-trains the STA on the first ``pretrain_transitions`` real
    transitions (unless a pre-trained STA was loaded with :meth:`load_sta`; at most
    ``pretrain_updates_per_step`` gradient steps per call, so acting is never held up long), fine-tunes it online
    when configured, and runs an augmentation round (:meth:`augment`) every ``interval_steps``
    steps until the buffer is full (or on, with ``augment_when_full``).
    """

    def __init__(
        self,
        space: SpaceSpec,
        buffer: ReplayBuffer,
        sta: StateTransitionAutoencoder,
        config: CEAConfig,
        generator: torch.Generator,
    ) -> None:
        if buffer.obs_size != space.obs_size:
            raise ValueError(f"buffer obs_size {buffer.obs_size} != spec obs_size {space.obs_size}")
        if buffer.action_size != space.action_size:
            raise ValueError(
                f"buffer action_size {buffer.action_size} != spec action dimension {space.action_size}; "
                "build the buffer with action_size=space.action_size"
            )
        if config.sta.set_action_determined and not space.discrete:
            raise ValueError("sta.set_action_determined needs a discrete action space; turn it off for box actions")
        self.space = space
        self.buffer = buffer
        self.sta = sta
        self.config = config
        self.generator = generator
        self.ad_map: ActionDeterminedMap | None = None
        if config.sta.set_action_determined and space.action_determined:
            self.ad_map = ActionDeterminedMap(space.action_determined, space.action_n)
        self.steps = 0
        self.real_seen = 0
        self.sta_ready = config.pretrain_transitions == 0
        self.rounds = 0
        self.cf_added_total = 0
        self.nan_rejected = 0
        self.infeasible_dropped = 0
        """Counterfactual actions not built because the source state marks them infeasible."""
        self.self_match_kept = 0
        """Kept pairs matched to their source's next state or to the source state itself."""
        self.reward_model_r2 = math.nan
        """R² of the last ``cf_reward="linear"`` fit on its rows."""
        self.self_match_excluded = 0
        """Real rows not matched in a round because ``exclude_self_match`` made them trivial there."""
        self._pretrain_rows: np.ndarray | None = None
        """Rows of the pre-training in progress (spread over steps); None when none is."""
        self._pretrain_left = 0
        self.last_sta_loss = 0.0
        self.nn_backend = resolve_backend(config.nn_backend, config.distance)
        self.target_cache = (
            TargetCache(space.obs_size, config.nn_cache_mb << 20, self.nn_backend)
            if config.distance == "l2" and config.nn_cache_mb
            else None
        )
        self._low = torch.as_tensor(space.action_low, dtype=torch.float32)
        self._high = torch.as_tensor(space.action_high, dtype=torch.float32)

    # --- the per-step entry point -------------------------------------------------------------
    def on_env_step(self, transition: Transition) -> dict[str, float]:
        """Account for one real step; train the STA / augment when due. Returns diagnostics."""
        self.steps += 1
        out = dict.fromkeys(DIAGNOSTIC_KEYS, 0.0)
        arrays = tuple(
            np.asarray(x, dtype=np.float64)
            for x in (transition.obs, transition.action, transition.next_obs, [transition.reward])
        )
        if all(np.isfinite(a).all() for a in arrays):
            self.real_seen += 1
            if self.ad_map is not None and self.sta_ready:  # before pre-training it learns from the buffer
                self.ad_map.update(torch.from_numpy(arrays[1]), torch.from_numpy(arrays[2])[None])
        else:
            self.nan_rejected += 1  # the buffer row is skipped by every round and by STA training
        if not self.sta_ready and (
            self._pretrain_rows is not None or self.real_seen >= self.config.pretrain_transitions
        ):
            if self._pretrain_rows is None and len(self._real_finite()):  # else nothing stored yet: next step
                self._begin_pretraining()
            if self._pretrain_rows is not None:
                out["sta_loss"] = self._pretrain_slice()
                out["sta_pretrained"] = float(self.sta_ready)
        elif self.sta_ready and self.config.finetune_every and self.steps % self.config.finetune_every == 0:
            out["sta_loss"] = self.finetune()
        if (
            self.sta_ready
            and self.steps % self.config.interval_steps == 0
            and (self.config.augment_when_full or not self.buffer.full)
        ):
            out.update(self.augment())
        out["sta_loss"] = out["sta_loss"] or self.last_sta_loss
        out["nan_rejected"] = float(self.nan_rejected)
        out["infeasible_dropped"] = float(self.infeasible_dropped)
        out["self_match_kept"] = float(self.self_match_kept)
        out["self_match_excluded"] = float(self.self_match_excluded)
        out["cf_fraction"] = self.buffer.n_cf / max(1, len(self.buffer))
        return out

    # --- STA training ---------------------------------------------------------------------------
    def _real_finite(self) -> np.ndarray:
        b = self.buffer
        idx = b.real_indices()
        return idx[_finite_rows(b.obs[idx], b.action[idx], b.next_obs[idx], b.reward[idx])]

    def _begin_pretraining(self) -> None:
        """Fix the pre-training rows (every real, finite row now) and the standardisation."""
        idx = self._real_finite()
        b = self.buffer
        self.sta.fit_standardization(torch.from_numpy(b.obs[idx]), torch.from_numpy(b.next_obs[idx]))
        self._pretrain_rows = idx
        self._pretrain_left = self.config.pretrain_updates

    def _pretrain_slice(self) -> float:
        """The next ``pretrain_updates_per_step`` pre-training steps; the last one makes the STA ready."""
        assert self._pretrain_rows is not None
        b, idx, c = self.buffer, self._pretrain_rows, self.config
        todo = (
            self._pretrain_left
            if c.pretrain_updates_per_step == 0
            else min(self._pretrain_left, c.pretrain_updates_per_step)
        )
        bs = min(c.sta.batch_size, len(idx))
        for _ in range(todo):
            rows = idx[torch.randint(0, len(idx), (bs,), generator=self.generator).numpy()]
            self.last_sta_loss = self.sta.train_step(
                torch.from_numpy(b.obs[rows]),
                torch.from_numpy(b.action[rows]),
                torch.from_numpy(b.next_obs[rows]),
                self.generator,
            )["sta_loss"]
        self._pretrain_left -= todo
        if self._pretrain_left == 0:
            if self.ad_map is not None:
                self.ad_map.update(torch.from_numpy(b.action[idx, 0]), torch.from_numpy(b.next_obs[idx]))
            self.sta_ready = True
            self._pretrain_rows = None
        return self.last_sta_loss

    def pretrain_from_buffer(self) -> float:
        """Pre-train the STA (and learn the action-determined map) on every real, finite transition
        in the buffer; returns the final loss."""
        idx = self._real_finite()
        if len(idx) == 0:
            raise ValueError("no finite real transition in the buffer to pre-train the STA on")
        b = self.buffer
        stats = self.sta.fit(
            torch.from_numpy(b.obs[idx]),
            torch.from_numpy(b.action[idx]),
            torch.from_numpy(b.next_obs[idx]),
            self.config.pretrain_updates,
            self.generator,
        )
        if self.ad_map is not None:
            self.ad_map.update(torch.from_numpy(b.action[idx, 0]), torch.from_numpy(b.next_obs[idx]))
        self.sta_ready = True
        self.last_sta_loss = stats["sta_loss"]
        return self.last_sta_loss

    def finetune(self) -> float:
        """``finetune_updates`` STA steps on minibatches of real, finite buffer rows."""
        b = self.buffer
        bs = self.config.sta.batch_size
        loss = self.last_sta_loss
        for _ in range(self.config.finetune_updates):
            cand = torch.randint(0, len(b), (4 * bs,), generator=self.generator).numpy()
            cand = cand[~b.is_cf[cand]]
            cand = cand[_finite_rows(b.obs[cand], b.action[cand], b.next_obs[cand], b.reward[cand])][:bs]
            if len(cand) == 0:
                break
            loss = self.sta.train_step(
                torch.from_numpy(b.obs[cand]),
                torch.from_numpy(b.action[cand]),
                torch.from_numpy(b.next_obs[cand]),
                self.generator,
            )["sta_loss"]
        self.last_sta_loss = loss
        return loss

    def load_sta(self, state_dict: dict[str, Any]) -> None:
        """Use a pre-trained STA (a ``to_payload`` dict or a bare module state dict); skips pre-training."""
        self.sta.load_payload(state_dict)
        self.sta_ready = True

    # --- one augmentation round -------------------------------------------------------------------
    def counterfactual_actions(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(rows, cf_actions)`` for source actions ``(k, action_size)``: source row of each query
        and its counterfactual action ``(Q, action_size)``."""
        if self.space.discrete:
            rows, cf = discrete_counterfactuals(actions[:, 0].round().long(), self.space.action_n)
            return rows, cf.to(torch.float32)[:, None]
        c = self.config
        new = max_entropy_actions(
            actions,
            self._low,
            self._high,
            c.n_new_actions,
            self.generator,
            bandwidth=c.bandwidth,
            steps=c.entropy_steps,
            lr=c.entropy_lr,
            estimator=c.entropy_estimator,
            grid_points=c.grid_points,
            mc_points=c.mc_points,
            normalize=c.entropy_normalize,
            init=c.entropy_init,
        )
        k = actions.shape[0]
        rows = torch.arange(k).repeat_interleave(c.n_new_actions)
        return rows, new.reshape(k * c.n_new_actions, self.space.action_size)

    def predict_next(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``ŝ' = s + d̂`` for ``(Q, O)`` states and ``(Q, action_size)`` actions: an STA sample,
        then the action-determined components set by rule when configured."""
        nxt = torch.empty_like(obs)
        for i in range(0, len(obs), STA_CHUNK):  # chunks keep the MLP's activations in cache
            nxt[i : i + STA_CHUNK] = obs[i : i + STA_CHUNK] + self.sta.sample(
                obs[i : i + STA_CHUNK], actions[i : i + STA_CHUNK], self.generator
            )
        if self.ad_map is not None:
            self.ad_map.apply(nxt, actions)
        return nxt

    def reward_model(self, max_rows: int = 8192) -> np.ndarray | None:
        """Least-squares ``reward ~ [s', 1]`` over (at most ``max_rows``, drawn at random, of) the
        buffer's real, finite rows: ``(obs_size + 1,)`` coefficients, or None with too few rows.
        Also sets :attr:`reward_model_r2` (on those rows)."""
        idx = self._real_finite()
        if len(idx) <= self.space.obs_size:
            return None
        if len(idx) > max_rows:
            idx = idx[torch.randperm(len(idx), generator=self.generator)[:max_rows].numpy()]
        b = self.buffer
        x = np.hstack([b.next_obs[idx].astype(np.float64), np.ones((len(idx), 1))])
        y = b.reward[idx].astype(np.float64)
        coef = np.linalg.lstsq(x, y, rcond=None)[0]
        var = float(np.var(y))
        self.reward_model_r2 = 1.0 - float(np.mean((y - x @ coef) ** 2)) / var if var > 0 else 1.0
        return coef

    def _budget(self, n_queries: int, n_sources: int) -> int:
        """How many pairs this round may keep: the ratio, the free slots (with ``augment_when_full``:
        the slots that are not the round's sources), the counterfactual cap."""
        b, c = self.buffer, self.config
        ratio = c.threshold_ratio * ((1.0 - b.n_real / b.capacity) if c.anneal else 1.0)
        k = int(math.floor(ratio * n_queries + 1e-9))
        k = min(k, b.capacity - n_sources) if c.augment_when_full else min(k, b.capacity - len(b))
        if c.max_cf_fraction < 1.0:
            allowed = (c.max_cf_fraction * len(b) - b.n_cf) / (1.0 - c.max_cf_fraction)
            k = min(k, int(math.floor(allowed + 1e-9)))
        return max(k, 0)

    def augment(self, sources: np.ndarray | None = None) -> dict[str, float]:
        """Run one round on ``sources`` (default: every real row not yet used; at most
        ``rows_per_round`` / ``max_rows_per_round``, drawn at random). Returns ``aug_ms``,
        ``n_cf_added``, ``n_sources``, ``n_queries``."""
        t0 = time.perf_counter()
        b, c = self.buffer, self.config
        res = {"aug_ms": 0.0, "n_cf_added": 0.0, "n_sources": 0.0, "n_queries": 0.0}
        if b.full and not c.augment_when_full:
            return res
        if sources is None:
            src = b.unused_real_indices()
        else:
            src = np.unique(np.asarray(sources, dtype=np.int64))
            if len(src) and (src.min() < 0 or src.max() >= len(b) or b.is_cf[src].any()):
                raise ValueError("augment sources must be filled, real rows of the buffer")
        ok = _finite_rows(b.obs[src], b.action[src], b.next_obs[src], b.reward[src])
        b.used_for_aug[src[~ok]] = True  # never a source: rows with NaN/inf
        src = src[ok]
        limit = min(c.rows_per_round or c.max_rows_per_round, c.max_rows_per_round)
        if len(src) > limit:
            pick = torch.randperm(len(src), generator=self.generator)[:limit].numpy()
            src = np.sort(src[pick])
        per_row = (self.space.action_n - 1) if self.space.discrete else c.n_new_actions
        keep = self._budget(len(src) * per_row, len(src))
        if len(src) == 0 or keep == 0:
            return res  # sources stay unused for a later round
        obs = torch.from_numpy(b.obs[src])
        rows, cf_act = self.counterfactual_actions(torch.from_numpy(b.action[src]))
        q_obs = obs[rows]
        cf_next = self.predict_next(q_obs, cf_act)
        finite = np.isfinite(cf_next.numpy()).all(1)  # numpy: ~10x faster than torch here
        if self.space.discrete and self.space.action_mask:  # an action the state refuses never ran
            feasible = self.space.feasible(b.obs[src])[rows.numpy(), cf_act[:, 0].long().numpy()]
            self.infeasible_dropped += int((~feasible).sum())
            finite &= feasible
        qrows = torch.from_numpy(np.flatnonzero(finite))
        n = len(b)
        queries = cf_next[qrows]
        if self.target_cache is not None and len(queries):
            self.target_cache.update(b, queries.mean(0))
        if c.exclude_self_match:  # one search without the round's trivial targets (not cached)
            valid = ~b.is_cf[:n] & ~trivial_targets(b, src)
            self.self_match_excluded += int((~b.is_cf[:n]).sum() - valid.sum())
            m = nearest_real(
                queries, b.next_obs[:n], valid, c.distance, keep, c.nn_block_elems, backend=self.nn_backend
            )
        else:
            m = nearest_real(
                queries,
                b.next_obs[:n],
                ~b.is_cf[:n],
                c.distance,
                keep,
                c.nn_block_elems,
                prepared=self.target_cache,
                backend=self.nn_backend,
            )
        q_src = src[rows.numpy()[qrows.numpy()[m.query.numpy()]]]
        self.self_match_kept += int(self_matches(b, q_src, m.target.numpy()).sum())
        kept = qrows[m.query].numpy()
        tgt = m.target.numpy()
        b.used_for_aug[src] = True
        if len(kept):
            reward = b.reward[tgt].copy()
            if c.cf_reward == "linear":
                coef = self.reward_model()
                if coef is not None:
                    nxt = cf_next.numpy()[kept].astype(np.float64)
                    reward = (nxt @ coef[:-1] + coef[-1]).astype(np.float32)
            b.add_batch(
                q_obs.numpy()[kept], cf_act.numpy()[kept], reward, cf_next.numpy()[kept], b.done[tgt].copy(), is_cf=True
            )
        self.rounds += 1
        self.cf_added_total += len(kept)
        res.update(
            aug_ms=(time.perf_counter() - t0) * 1e3,
            n_cf_added=float(len(kept)),
            n_sources=float(len(src)),
            n_queries=float(len(rows)),
        )
        return res

    # --- persistence ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """STA weights and optimiser, RNG, counters, learned action map (tensors/numbers/strings)."""
        return {
            "config": config_to_dict(self.config),
            "sta": self.sta.to_payload(),
            "sta_optimizer": self.sta.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "steps": self.steps,
            "real_seen": self.real_seen,
            "sta_ready": self.sta_ready,
            "rounds": self.rounds,
            "cf_added_total": self.cf_added_total,
            "nan_rejected": self.nan_rejected,
            "infeasible_dropped": self.infeasible_dropped,
            "self_match_kept": self.self_match_kept,
            "self_match_excluded": self.self_match_excluded,
            "pretrain_rows": None if self._pretrain_rows is None else torch.from_numpy(self._pretrain_rows.copy()),
            "pretrain_left": self._pretrain_left,
            "last_sta_loss": self.last_sta_loss,
            "ad_map": None if self.ad_map is None else self.ad_map.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict` (the buffer is restored separately, by its owner)."""
        self.sta.load_payload(state["sta"])
        self.sta.optimizer.load_state_dict(state["sta_optimizer"])
        self.generator.set_state(state["generator"])
        self.steps = int(state["steps"])
        self.real_seen = int(state["real_seen"])
        self.sta_ready = bool(state["sta_ready"])
        self.rounds = int(state["rounds"])
        self.cf_added_total = int(state["cf_added_total"])
        self.nan_rejected = int(state["nan_rejected"])
        self.infeasible_dropped = int(state.get("infeasible_dropped", 0))
        self.self_match_kept = int(state.get("self_match_kept", 0))
        self.self_match_excluded = int(state.get("self_match_excluded", 0))
        rows = state.get("pretrain_rows")
        self._pretrain_rows = None if rows is None else np.asarray(rows, dtype=np.int64)
        self._pretrain_left = int(state.get("pretrain_left", 0))
        self.last_sta_loss = float(state["last_sta_loss"])
        if self.ad_map is not None and state.get("ad_map") is not None:
            self.ad_map.load_state_dict(state["ad_map"])


def build_augmenter(
    space: SpaceSpec, buffer: ReplayBuffer, seed: int, overrides: dict[str, Any] | None = None
) -> CounterfactualAugmenter:
    """A :class:`CounterfactualAugmenter` with a fresh STA, configured by ``overrides``.

    ``overrides``: :class:`CEAConfig` field names (``"sta"``: a dict of STA options). The STA's
    weights and every random draw of the augmenter come from one ``torch.Generator`` seeded with
    ``seed``.
    """
    config = cea_config_from_overrides(overrides)
    gen = torch.Generator().manual_seed(int(seed))
    sta = StateTransitionAutoencoder(space, config.sta, gen)
    augmenter = CounterfactualAugmenter(space, buffer, sta, config, gen)
    if config.sta_file:
        augmenter.load_sta(read_sta_file(config.sta_file))
    return augmenter


def read_sta_file(path: str) -> dict[str, Any]:
    """The payload of a pre-trained STA file (``torch.load(weights_only=True)``); ValueError naming
    the file and the fix when it is missing or is not one."""
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise ValueError(f"sta_file {path!r} does not exist; write one with scripts/train_sta.py") from None
    except Exception as exc:  # a truncated file, another format, a pickle that needs code
        raise ValueError(
            f"sta_file {path!r} is not a readable STA file ({type(exc).__name__}: {exc}); "
            "write one with scripts/train_sta.py"
        ) from None
    if not isinstance(payload, dict) or "weights" not in payload:
        raise ValueError(f"sta_file {path!r} holds no STA weights; write one with scripts/train_sta.py")
    return payload
