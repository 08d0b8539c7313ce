"""Exact L2 nearest neighbours on Intel AMX: a bf16 tile scan, certified, with an fp32 fallback.

The torch search (:func:`cea_ros.core.augmenter.nearest_real`) is a float32 matrix product that
runs at the core's float32 peak; the naive method does the same product, so it cannot be much
faster than the naive one. AMX multiplies bf16 tiles about 8x faster. This module keeps the
result exact:

1. Each value ``x`` (targets and queries centred on ``center``) is split into two bf16 parts
   ``x = h + l + r`` with ``|r| <= u^2 |x|`` (``u = 2^-8``, bf16's unit roundoff), and
   ``|t|^2 - 2 q.t`` is computed as ``th.qh + tl.qh + th.ql`` plus ``|t|^2`` in three bf16 parts,
   accumulated in float32 by the tiles (``_native/nn_amx.c``). Its error is at most
   :func:`error_bound` (``~3.1 u^2 |q| |t|`` plus float32 accumulation), a few 1e-5 of the
   squared distances.
2. The scan keeps, per query, the block of 32 targets holding the smallest approximation (``m1``)
   and the smallest approximation in any other block (``m2``). When ``m2 - m1 > 2 E`` no target
   outside that block can be nearer than its best, so the exact nearest row is found among its 32
   rows in float32 (``|q - t|^2`` directly). Queries that fail the test (near ties, duplicated
   rows) are searched again by the float32 path: the result is the float32 nearest row either way.

Built by ``scripts/build_native.py`` (``make install``); :func:`available` is False when the
library is missing, the CPU has no AMX or the kernel refuses the AMX state, and callers then use
the torch path.
"""

from __future__ import annotations

import ctypes
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

LIBRARY = Path(__file__).parent / "_native" / "libnn_amx.so"
"""Where ``scripts/build_native.py`` puts the compiled kernel."""
BLOCK = 32
"""Targets (and queries) per scan block."""
BF16_U = 2.0 ** -8
"""Unit roundoff of bf16 (8 significant bits, round to nearest)."""
F32_U = 2.0 ** -24
"""Unit roundoff of float32."""
TAIL_ROWS = 8192
"""Target rows prepared at once for rows not held by a cache."""

_lib: Any = None
_state: str | None = None  # None = not tried, "" = usable, else the reason it is not


def unavailable_reason() -> str:
    """Empty when the AMX kernel can be used, else why not (one line)."""
    global _lib, _state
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
    if not lib.nn_amx_supported():
        return "this CPU has no AMX-BF16 tiles or no AVX-512"
    if lib.nn_amx_init() != 0:
        return "the kernel refused the AMX tile state (arch_prctl ARCH_REQ_XCOMP_PERM)"
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.nn_amx_scan.argtypes = [p, i64, i64, i64, p, i64, p, p, p]
    lib.nn_amx_scan.restype = None
    lib.nn_amx_queries.argtypes = [p, i64, i64, p, i64, i64, p, p]
    lib.nn_amx_queries.restype = None
    lib.nn_amx_bound.argtypes = [ctypes.c_double, ctypes.c_double, i64, i64]
    lib.nn_amx_bound.restype = ctypes.c_double
    lib.nn_amx_finish.argtypes = [p, p, i64, i64, p, p, ctypes.c_double, i64, p, p, p, i64, p, p]
    lib.nn_amx_finish.restype = i64
    _lib = lib
    return ""


def steps_for(obs_size: int) -> int:
    """K steps of 32 bf16 per prepared row: three copies of the state and three ``|t|^2`` parts."""
    return (3 * obs_size + 3 + 31) // 32


def _split(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    hi = x.to(torch.bfloat16)
    return hi, (x - hi.to(torch.float32)).to(torch.bfloat16)


def prepare_targets(block: torch.Tensor, center: torch.Tensor, valid: torch.Tensor | None,
                    out: torch.Tensor | None = None) -> tuple[torch.Tensor, float]:
    """``(rows, max |t - c|)``: the AMX rows of ``block`` (``(n, 32 * steps)`` bf16) and the largest
    norm among its valid rows. Invalid or non-finite rows get ``|t|^2 = +inf`` and zeros."""
    n, o = block.shape
    kp = 32 * steps_for(o)
    rows = torch.zeros(n, kp, dtype=torch.bfloat16) if out is None else out
    if valid is not None and not bool(valid.any()):  # e.g. a round's counterfactual rows
        fill_invalid(rows, o)
        return rows, 0.0
    if out is not None:
        rows[:, 3 * o + 3:] = 0
    t = block.to(torch.float32) - center
    t2 = (t * t).sum(1)
    ok = torch.isfinite(t2)
    if valid is not None:
        ok &= valid
    if not bool(ok.all()):
        t = t.masked_fill(~ok[:, None], 0.0)
        t2 = t2.masked_fill(~ok, 0.0)
    th, tl = _split(t)
    rows[:, :o] = th
    rows[:, o: 2 * o] = tl
    rows[:, 2 * o: 3 * o] = th
    h, m = _split(t2)
    rows[:, 3 * o] = h
    rows[:, 3 * o + 1] = m
    rows[:, 3 * o + 2] = (t2 - h.to(torch.float32) - m.to(torch.float32)).to(torch.bfloat16)
    if not bool(ok.all()):
        rows[~ok, 3 * o] = math.inf
    tmax = float(t2.max().sqrt()) if n else 0.0
    return rows, tmax


def fill_invalid(rows: torch.Tensor, obs_size: int) -> None:
    """Make prepared ``rows`` rows that never match (zeros and ``|t|^2 = +inf``)."""
    rows.zero_()
    rows[:, 3 * obs_size] = math.inf


def error_bound(qnorm: float, tmax: float, obs_size: int) -> float:
    """Upper bound of ``|approx - (|t|^2 - 2 q.t)|`` for a centred query norm ``qnorm`` and target
    norms up to ``tmax`` (``nn_amx_bound`` in _native/nn_amx.c): the bf16 split (``3.1 u^2 |q| |t|`` on the
    dot product, doubled), float32 accumulation over ``2 K`` roundings, float32 ``|t|^2``, and a
    relative slack of 1e-6 for the float32 rounding of the centring and of the direct distances."""
    if not available():
        raise RuntimeError(f"the AMX nearest-neighbour kernel is unavailable: {unavailable_reason()}")
    return float(_lib.nn_amx_bound(float(qnorm), float(tmax), obs_size, steps_for(obs_size)))


class AmxTargets:
    """Prepared AMX rows of a target array: ``rows[:n]`` hold targets ``[0, n)``, centred on
    ``center``; the rows after ``n`` up to the next multiple of :data:`BLOCK` (when ``rows`` has
    them) never match (:func:`fill_invalid`)."""

    def __init__(self, rows: torch.Tensor, n: int, center: torch.Tensor, tmax: float) -> None:
        self.rows, self.n, self.center, self.tmax = rows, n, center, tmax


def nearest_real_amx(queries: torch.Tensor, targets: torch.Tensor, valid: torch.Tensor | None,
                     center: torch.Tensor | None = None, prepared: AmxTargets | None = None,
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(target, dist2, certified)`` per query: the float32 nearest valid target row (``-1`` where
    none), its squared distance, and whether the scan certified it. Uncertified queries are
    returned with ``target = -1`` for the caller to search by float32 (their ``dist2`` is inf).

    ``targets``: ``(N, O)`` float32; ``valid``: ``(N,)`` bool or None. ``prepared``: rows already
    prepared for ``targets[:prepared.n]`` with the same validity (its centre is used); the
    remaining rows are prepared ``TAIL_ROWS`` at a time.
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
    queries = queries.contiguous()
    center = center.to(torch.float32).contiguous()
    nq = (n_q + BLOCK - 1) // BLOCK * BLOCK
    qtiles = torch.empty(nq * 32 * steps, dtype=torch.bfloat16)
    qnorm = torch.empty(n_q)
    _lib.nn_amx_queries(queries.data_ptr(), n_q, o, center.data_ptr(), steps, nq, qtiles.data_ptr(),
                        qnorm.data_ptr())
    m1 = torch.full((nq,), math.inf)
    m2 = torch.full((nq,), math.inf)
    bi = torch.zeros(nq, dtype=torch.int32)
    args = (qtiles.data_ptr(), nq, m1.data_ptr(), bi.data_ptr(), m2.data_ptr())
    tmax = 0.0
    start = 0
    if prepared is not None and prepared.n:
        # whole blocks from the cache; the rest as a tail. Rows past prepared.n are kept invalid
        # by the cache (AmxTargets), so when it holds every target its last block is scanned too.
        full = prepared.n // BLOCK * BLOCK
        if prepared.n == n_t and prepared.rows.shape[0] >= (n_t + BLOCK - 1) // BLOCK * BLOCK:
            full = (n_t + BLOCK - 1) // BLOCK * BLOCK
        if full:
            _lib.nn_amx_scan(prepared.rows.data_ptr(), full, steps, 0, *args)
        tmax, start = prepared.tmax, min(full, n_t)
    if start < n_t:
        tail = torch.empty(min(TAIL_ROWS, (n_t - start + BLOCK - 1) // BLOCK * BLOCK), 32 * steps,
                           dtype=torch.bfloat16)
        for j in range(start, n_t, TAIL_ROWS):
            k = min(TAIL_ROWS, n_t - j)
            kb = (k + BLOCK - 1) // BLOCK * BLOCK
            v = None if valid is None else valid[j: j + k]
            _, tm = prepare_targets(targets[j: j + k], center, v, out=tail[:k])
            fill_invalid(tail[k:kb], o)
            tmax = max(tmax, tm)
            _lib.nn_amx_scan(tail.data_ptr(), kb, steps, j, *args)
    tgt = targets.contiguous()
    vmask = None if valid is None else valid.to(torch.bool).contiguous()
    target = torch.empty(n_q, dtype=torch.long)
    dist2 = torch.empty(n_q)
    redo = _lib.nn_amx_finish(tgt.data_ptr(), None if vmask is None else vmask.data_ptr(), n_t, o,
                              queries.data_ptr(), qnorm.data_ptr(), tmax, steps, m1.data_ptr(),
                              m2.data_ptr(), bi.data_ptr(), n_q, target.data_ptr(), dist2.data_ptr())
    if redo == 0:
        return target, dist2, torch.ones(n_q, dtype=torch.bool)
    none = (m1[:n_q] == math.inf) & (m2[:n_q] == math.inf)  # every block empty: no valid target
    return target, dist2, (target >= 0) | none


def as_tensor(a: np.ndarray | torch.Tensor) -> torch.Tensor:
    """A float32 tensor view of ``a`` (no copy for a float32 numpy array)."""
    t = torch.from_numpy(a) if isinstance(a, np.ndarray) else a
    return t if t.dtype == torch.float32 else t.to(torch.float32)
