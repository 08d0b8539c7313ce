"""Exact L2 nearest neighbours with an Intel AMX filter (bf16 tiles) and a float32 finish.

The torch search (:func:`cea_ros.core.nn_search.nearest_real`) is a float32 matrix product that
runs at the core's float32 peak, and the naive method does the same product, so it cannot be much
faster than the naive one. AMX multiplies bf16 tiles about 16x faster; this module uses them as a
filter and keeps the result exact:

1. Targets and queries are centred on ``center`` and rounded to bf16; the tiles compute
   ``|t|^2 - 2 q.t`` (``|t|^2`` in two bf16 parts) for every pair and keep the smallest value of
   every block of 32 targets per query (``_native/nn_amx.c``, ``nn_amx_scan``).
2. :func:`error_bound` bounds the error of that value for a query norm and the largest target norm
   of the block (bf16 rounding ``2 (2u + u^2) |q| |t|`` with ``u = 2^-8``, float32 accumulation,
   and the float32 rounding of the direct distance it is compared with).
3. ``nn_amx_select`` keeps the blocks whose minimum minus the bound is not above the smallest
   (minimum plus bound) and finds the nearest row among their rows by direct float32
   ``|q - t|^2`` (first index on ties). No block that may hold the nearest row is dropped, so the
   result is the float32 nearest row, as an exhaustive direct search gives; on near-duplicate
   data more blocks pass the filter and the search only gets slower.

Built by ``scripts/build_native.py`` (``make install``); :func:`available` is False when the
library is missing, the CPU has no AMX or the kernel refuses the AMX state, and callers then use
the torch path.
"""

from __future__ import annotations

import ctypes
import math
from pathlib import Path
from typing import Any

import torch

LIBRARY = Path(__file__).parent / "_native" / "libnn_amx.so"
"""Where ``scripts/build_native.py`` puts the compiled kernel."""
BLOCK = 32
"""Targets (and queries) per scan block."""
ABI = 2
"""The interface version of ``_native/nn_amx.c`` this module calls (``nn_amx_abi``)."""
TAIL_ROWS = 8192
"""Target rows prepared at once for rows not held by a cache."""

_lib: Any = None
_state: str | None = None  # None = not tried, "" = usable, else the reason it is not


def unavailable_reason() -> str:
    """Empty when the AMX kernel can be used, else why not (one line)."""
    global _state
    if _state is None:
        _state = _load()
    return _state


def available() -> bool:
    """Whether :func:`nearest_real_amx` can run here."""
    return unavailable_reason() == ""


def _load() -> str:
    global _lib
    if not LIBRARY.exists():
        return f"{LIBRARY.name} is not built (run `make install` or `python scripts/build_native.py`)"
    try:
        lib = ctypes.CDLL(str(LIBRARY))
    except OSError as e:
        return f"cannot load {LIBRARY}: {e}"
    abi = lib.nn_amx_abi() if hasattr(lib, "nn_amx_abi") else 1
    if abi != ABI:
        return f"{LIBRARY.name} is out of date (interface {abi}, need {ABI}): rebuild it with `make install`"
    if not lib.nn_amx_supported():
        return "this CPU has no AMX-BF16 tiles or no AVX-512"
    if lib.nn_amx_init() != 0:
        return "the kernel refused the AMX tile state (arch_prctl ARCH_REQ_XCOMP_PERM)"
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.nn_amx_scan.argtypes = [p, i64, i64, p, i64, p]
    lib.nn_amx_scan.restype = None
    lib.nn_amx_queries.argtypes = [p, i64, i64, p, i64, i64, p, p]
    lib.nn_amx_queries.restype = None
    lib.nn_amx_bound.argtypes = [ctypes.c_double, ctypes.c_double, i64, i64]
    lib.nn_amx_bound.restype = ctypes.c_double
    lib.nn_amx_select.argtypes = [p, i64, i64, p, p, i64, i64, i64, p, p, i64, p, p, p, p]
    lib.nn_amx_select.restype = i64
    _lib = lib
    return ""


def steps_for(obs_size: int) -> int:
    """K steps of 32 bf16 per prepared row: the state and two ``|t|^2`` parts."""
    return (obs_size + 2 + 31) // 32


def prepare_targets(
    block: torch.Tensor, center: torch.Tensor, valid: torch.Tensor | None, out: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rows, block_tmax)``: the AMX rows of ``block`` (``(n, 32 * steps)`` bf16) and, per block of
    :data:`BLOCK` rows (counted from the first), the largest ``|t - c|`` among its valid rows.
    Invalid or non-finite rows never match (zeros and ``|t|^2 = +inf``)."""
    n, o = block.shape
    kp = 32 * steps_for(o)
    rows = torch.empty(n, kp, dtype=torch.bfloat16) if out is None else out
    nb = (n + BLOCK - 1) // BLOCK
    if valid is not None and not bool(valid.any()):  # e.g. a round's counterfactual rows
        fill_invalid(rows, o)
        return rows, torch.zeros(nb)
    t = block.to(torch.float32) - center
    t2 = (t * t).sum(1)
    ok = torch.isfinite(t2)
    if valid is not None:
        ok &= valid
    all_ok = bool(ok.all())
    if not all_ok:
        t = t.masked_fill(~ok[:, None], 0.0)
        t2 = t2.masked_fill(~ok, 0.0)
    rows[:, :o] = t
    hi = t2.to(torch.bfloat16)
    rows[:, o] = hi
    rows[:, o + 1] = t2 - hi.to(torch.float32)
    rows[:, o + 2 :] = 0
    if not all_ok:
        rows[~ok, o] = math.inf
    pad = torch.zeros(nb * BLOCK)
    pad[:n] = t2
    return rows, pad.view(nb, BLOCK).amax(1).sqrt()


def fill_invalid(rows: torch.Tensor, obs_size: int) -> None:
    """Make prepared ``rows`` rows that never match (zeros and ``|t|^2 = +inf``)."""
    rows.zero_()
    rows[:, obs_size] = math.inf


def error_bound(qnorm: float, tmax: float, obs_size: int) -> float:
    """Upper bound of the filter's error on ``|t|^2 - 2 q.t`` (plus the float32 rounding of a direct
    distance, twice) for a centred query norm ``qnorm`` and target norms up to ``tmax``; its terms
    are derived in ``nn_amx_bound`` (_native/nn_amx.c)."""
    if not available():
        raise RuntimeError(f"the AMX nearest-neighbour kernel is unavailable: {unavailable_reason()}")
    return float(_lib.nn_amx_bound(float(qnorm), float(tmax), obs_size, steps_for(obs_size)))


class AmxTargets:
    """Prepared AMX rows of a target array: ``rows[:n]`` hold targets ``[0, n)`` centred on
    ``center``, ``block_tmax[b]`` the largest norm of block ``b``; the rows after ``n`` up to the
    next multiple of :data:`BLOCK` (when ``rows`` has them) never match (:func:`fill_invalid`)."""

    def __init__(self, rows: torch.Tensor, n: int, center: torch.Tensor, block_tmax: torch.Tensor) -> None:
        self.rows, self.n, self.center, self.block_tmax = rows, n, center, block_tmax


QUERY_CHUNK_BYTES = 16 << 20
"""Bound of the per-block minima table (queries x target blocks x 4 bytes) of one scan."""


def nearest_real_amx(
    queries: torch.Tensor,
    targets: torch.Tensor,
    valid: torch.Tensor | None,
    center: torch.Tensor | None = None,
    prepared: AmxTargets | None = None,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """``(target, dist2, evaluations)``: per query the float32 nearest valid target row (``-1``
    where none) and its squared distance, plus how many (query, block of 32) pairs the exact
    finish evaluated.

    ``targets``: ``(N, O)`` float32; ``valid``: ``(N,)`` bool or None. ``prepared``: rows already
    prepared for ``targets[:prepared.n]`` with the same validity (its centre is used); the other
    rows are prepared here, ``TAIL_ROWS`` at a time (again for every chunk of queries). Working
    memory: a table of at most ``QUERY_CHUNK_BYTES`` plus ``TAIL_ROWS`` prepared rows.
    """
    if not available():
        raise RuntimeError(f"the AMX nearest-neighbour kernel is unavailable: {unavailable_reason()}")
    n_q, o = queries.shape
    n_t = targets.shape[0]
    if prepared is not None:
        center = prepared.center
    elif center is None:
        center = queries.mean(0)
    steps = steps_for(o)
    queries = queries.to(torch.float32).contiguous()
    center = center.to(torch.float32).contiguous()
    tgt = targets.to(torch.float32).contiguous()
    vmask = None if valid is None else valid.to(torch.bool).contiguous()
    n_blocks = (n_t + BLOCK - 1) // BLOCK
    btmax = torch.zeros(max(1, n_blocks))
    cached = 0  # whole blocks taken from the cache; the rows after them are prepared per scan
    if prepared is not None and prepared.n:
        cached = min(prepared.n, n_t) // BLOCK
        if prepared.n == n_t and prepared.rows.shape[0] >= n_blocks * BLOCK:
            cached = n_blocks  # its last block is padded with rows that never match
        btmax[:cached] = prepared.block_tmax[:cached]
    tail = (
        torch.empty(
            min(TAIL_ROWS, (n_t - cached * BLOCK + BLOCK - 1) // BLOCK * BLOCK), 32 * steps, dtype=torch.bfloat16
        )
        if cached * BLOCK < n_t
        else None
    )

    def scan(qtiles: torch.Tensor, n_pad: int, bmin: torch.Tensor) -> None:
        """Every block's minimum for one chunk of queries; rows past the cache prepared in turn
        into one reused ``tail`` buffer (memory independent of N)."""
        if cached:
            assert prepared is not None
            _lib.nn_amx_scan(prepared.rows.data_ptr(), cached * BLOCK, steps, qtiles.data_ptr(), n_pad, bmin.data_ptr())
        for j in range(cached * BLOCK, n_t, TAIL_ROWS):
            k = min(TAIL_ROWS, n_t - j)
            kb = (k + BLOCK - 1) // BLOCK
            assert tail is not None  # rows past the cache exist
            v = None if vmask is None else vmask[j : j + k]
            _, bt = prepare_targets(tgt[j : j + k], center, v, out=tail[:k])
            fill_invalid(tail[k : kb * BLOCK], o)
            btmax[j // BLOCK : j // BLOCK + kb] = bt
            _lib.nn_amx_scan(tail.data_ptr(), kb * BLOCK, steps, qtiles.data_ptr(), n_pad, bmin[j // BLOCK].data_ptr())

    target = torch.full((n_q,), -1, dtype=torch.long)
    dist2 = torch.full((n_q,), math.inf)
    chunk = max(BLOCK, QUERY_CHUNK_BYTES // (4 * max(1, n_blocks)) // BLOCK * BLOCK)
    evals = 0
    for q0 in range(0, n_q, chunk):
        q = queries[q0 : q0 + chunk]
        nq = q.shape[0]
        n_pad = (nq + BLOCK - 1) // BLOCK * BLOCK
        qtiles = torch.empty(n_pad * 32 * steps, dtype=torch.bfloat16)
        qnorm = torch.empty(nq)
        _lib.nn_amx_queries(q.data_ptr(), nq, o, center.data_ptr(), steps, n_pad, qtiles.data_ptr(), qnorm.data_ptr())
        bmin = torch.empty(max(1, n_blocks), n_pad)
        scan(qtiles, n_pad, bmin)
        work = torch.empty(2 * nq)
        evals += _lib.nn_amx_select(
            bmin.data_ptr(),
            n_blocks,
            n_pad,
            btmax.data_ptr(),
            qnorm.data_ptr(),
            nq,
            o,
            steps,
            tgt.data_ptr(),
            None if vmask is None else vmask.data_ptr(),
            n_t,
            q.data_ptr(),
            target[q0:].data_ptr(),
            dist2[q0:].data_ptr(),
            work.data_ptr(),
        )
    return target, dist2, int(evals)
