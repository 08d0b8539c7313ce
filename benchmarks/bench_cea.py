"""Benchmark CEA augmentation against the naive reference of the published method.

    python benchmarks/bench_cea.py --json            # every case, one JSON object per line
    python benchmarks/bench_cea.py --json --cases discrete_obs37_rows128_fill20k

Each case runs in its own fresh Python process (so one case's memory cannot hide another's);
ours and the naive method run in that same process, one thread each (``torch.set_num_threads(1)``),
on the same data, the same STA weights and the same random stream. Times are the median of
``--repeats`` calls (after one untimed warm-up call of each). ``peak_mb`` is the rise of the
process's peak resident set (Linux ``VmHWM``, reset through ``/proc/self/clear_refs``, over the
resident size just before the call, after ``malloc_trim``) during one call of ours that follows a
warm-up call; it sees torch's allocations, unlike tracemalloc, and excludes the buffer itself
and the augmenter's persistent cache of prepared target rows (``target_cache_mb``, at most
``nn_cache_mb``, filled by the warm-up; each later call prepares only the rows appended since,
as in training, except "all rows", which truncates the buffer and so rebuilds it every call).
``naive_peak_mb`` is the same for the naive call.

The naive method at "all rows, 20k" needs a ``Q x N`` distance matrix of several GB, so by default
it runs on a fraction of the rows and its time is extrapolated linearly (marked
``naive_extrapolated: true``; ``naive_peak_mb`` is then the fraction's peak and
``naive_peak_mb_extrapolated`` its linear extrapolation, an upper bound); ``--naive-full`` runs it
whole.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Case:
    """One benchmark case."""

    name: str
    kind: str  # "discrete" | "continuous"
    obs: int = 37
    n_actions: int = 4
    fill: int = 20000
    rows: int = 128  # 0 = all rows
    dim: int = 1
    n_new: int = 3
    low: float = -1.0
    high: float = 1.0
    naive_fraction: float = 1.0  # <1: the naive call runs on this share of the rows (extrapolated)


CASES: tuple[Case, ...] = (
    Case("discrete_obs37_rows128_fill1k", "discrete", obs=37, n_actions=4, fill=1000),
    Case("discrete_obs37_rows128_fill20k", "discrete", obs=37, n_actions=4, fill=20000),
    Case("discrete_obs37_rows128_fill200k", "discrete", obs=37, n_actions=4, fill=200000),
    Case("discrete_obs25_rows128_fill1k", "discrete", obs=25, n_actions=5, fill=1000),
    Case("discrete_obs25_rows128_fill20k", "discrete", obs=25, n_actions=5, fill=20000),
    Case("discrete_obs25_rows128_fill200k", "discrete", obs=25, n_actions=5, fill=200000),
    Case("discrete_obs37_allrows_fill20k", "discrete", obs=37, n_actions=4, fill=20000, rows=0, naive_fraction=1 / 16),
    Case("continuous_dim1_new3_batch128", "continuous", dim=1, n_new=3, low=-2.0, high=2.0),
    Case("continuous_dim2_new9_batch128", "continuous", dim=2, n_new=9, low=-1.0, high=1.0),
)
"""The default cases (SUMO-like obs 37 / 4 actions, highway-like obs 25 / 5 actions; the
continuous boxes of Pendulum and LunarLander)."""

EXTRA_CASES: tuple[Case, ...] = (
    Case("discrete_obs21_rows128_fill20k", "discrete", obs=21, n_actions=4, fill=20000),
    Case("discrete_obs37_rows128_fill1m", "discrete", obs=37, n_actions=4, fill=1000000, naive_fraction=1 / 8),
)
"""Optional cases (``--cases``): obs 21 is the authors' published timing; 1M shows bounded memory."""


# --- memory ------------------------------------------------------------------------------------
def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def _trim() -> None:
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        pass


def measure_peak(fn: Callable[[], Any]) -> tuple[Any, float, float, str]:
    """Run ``fn`` once; returns ``(result, seconds, peak_rise_mb, method)``."""
    _trim()
    method = "VmHWM-reset"
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        method = "VmHWM-since-start"
    base = _status_kb("VmRSS")
    t0 = time.perf_counter()
    out = fn()
    dt = time.perf_counter() - t0
    peak = _status_kb("VmHWM")
    return out, dt, max(0.0, (peak - base) / 1024.0), method


def _median_ms(fn: Callable[[int], Any], repeats: int, start: int) -> float:
    ts = []
    for r in range(repeats):
        t0 = time.perf_counter()
        fn(start + r)
        ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    return ts[len(ts) // 2]


# --- cases -----------------------------------------------------------------------------------
def _filled_buffer(case: Case, capacity: int, seed: int) -> Any:
    import numpy as np

    from cea_ros.core.buffers.base import ReplayBuffer

    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(capacity, case.obs, 1, seed=seed)
    chunk = 100000
    for i in range(0, case.fill, chunk):
        k = min(chunk, case.fill - i)
        obs = rng.random((k, case.obs), dtype=np.float32)
        act = rng.integers(0, case.n_actions, (k, 1)).astype(np.float32)
        nxt = np.clip(obs + 0.1 * rng.standard_normal((k, case.obs), dtype=np.float32), 0, 1)
        buf.add_batch(obs, act, rng.random(k, dtype=np.float32), nxt, np.zeros(k, np.float32))
    return buf


def _reset(buf: Any, fill: int) -> None:
    """Forget the counterfactual rows and the used flags of a bench buffer (bench only)."""
    buf.truncate(fill)
    buf.used_for_aug[:] = False


def run_discrete(case: Case, repeats: int, naive_full: bool, nn_backend: str = "auto") -> dict[str, Any]:
    import numpy as np
    import torch

    from cea_ros.core.augmenter import build_augmenter
    from cea_ros.core.naive_reference import naive_augment_discrete
    from cea_ros.core.spaces import SpaceSpec

    space = SpaceSpec(obs_size=case.obs, action_kind="discrete", action_n=case.n_actions)
    all_rows = case.rows == 0
    room = case.fill * case.n_actions if all_rows else 128 * (case.n_actions - 1) * (repeats + 2)
    ours_buf = _filled_buffer(case, case.fill + room, seed=1)
    naive_buf = _filled_buffer(case, case.fill + room, seed=1)
    aug = build_augmenter(space, ours_buf, seed=0, overrides={"pretrain_transitions": 0, "nn_backend": nn_backend})

    def sources(r: int) -> np.ndarray:
        if all_rows:
            return np.arange(case.fill)
        return (np.arange(case.rows) + r * case.rows) % case.fill

    def ours(r: int) -> dict[str, float]:
        if all_rows:
            _reset(ours_buf, case.fill)
        aug.generator.manual_seed(1000 + r)
        return aug.augment(None if all_rows else sources(r))

    fraction = 1.0 if naive_full else case.naive_fraction

    def naive(r: int) -> int:
        if all_rows:
            _reset(naive_buf, case.fill)
        src = sources(r)
        if fraction < 1.0:
            src = src[: max(1, int(round(len(src) * fraction)))]
        return naive_augment_discrete(
            naive_buf, aug.sta, src, case.n_actions, aug.config.threshold_ratio, torch.Generator().manual_seed(1000 + r)
        )

    ours(-1)  # warm-up of both (code pages, library workspaces), so peaks measure allocations
    naive(-1)
    res_ours, _, peak, method = measure_peak(lambda: ours(0))
    _, _, naive_peak, _ = measure_peak(lambda: naive(0))
    same = None
    if fraction == 1.0:  # both stored the same counterfactual transitions (as sets)?

        def stored(b: Any) -> np.ndarray:
            new = slice(case.fill, b.size)
            return np.sort(np.concatenate([b.obs[new], b.next_obs[new], b.reward[new, None]], 1), axis=0)

        a, b = stored(ours_buf), stored(naive_buf)
        same = bool(a.shape == b.shape and np.allclose(a, b))
    reps = repeats if not all_rows else max(1, repeats // 2)
    ours_ms = _median_ms(ours, reps, 1)
    naive_ms = _median_ms(naive, reps, 1) / fraction
    out = {
        "name": case.name,
        "ours_ms": round(ours_ms, 3),
        "naive_ms": round(naive_ms, 3),
        "ratio": round(naive_ms / ours_ms, 2),
        "peak_mb": round(peak, 1),
        "naive_peak_mb": round(naive_peak, 1),
        "naive_extrapolated": fraction < 1.0,
        "n_queries": int(res_ours["n_queries"]),
        "n_cf_added": int(res_ours["n_cf_added"]),
        "buffer_fill": case.fill,
        "same_pairs_as_naive": same,
        "peak_method": method,
        "target_cache_mb": round(
            0.0
            if aug.target_cache is None
            else aug.target_cache.rows.numel() * aug.target_cache.rows.element_size() / 2**20,
            1,
        ),
        "nn_backend": aug.nn_backend,
    }
    if fraction < 1.0:  # the naive peak above is that of the fraction; its distance matrix scales linearly
        out["naive_fraction"] = fraction
        out["naive_peak_mb_extrapolated"] = round(naive_peak / fraction, 1)
    return out


def run_continuous(case: Case, repeats: int, naive_full: bool) -> dict[str, Any]:
    import torch

    from cea_ros.core.counterfactual import max_entropy_actions
    from cea_ros.core.naive_reference import naive_max_entropy_actions

    batch = 128
    g = torch.Generator().manual_seed(0)
    low = torch.full((case.dim,), case.low)
    high = torch.full((case.dim,), case.high)
    real = low + (high - low) * torch.rand(batch, case.dim, generator=g)

    def ours(r: int) -> torch.Tensor:
        return max_entropy_actions(real, low, high, case.n_new, torch.Generator().manual_seed(r))

    ours(-1)  # warm-up
    _, _, peak, method = measure_peak(lambda: ours(0))
    ours_ms = _median_ms(ours, repeats, 1)
    naive_max_entropy_actions(real[:2], low, high, case.n_new, torch.Generator().manual_seed(1))  # warm-up
    _, naive_s, naive_peak, _ = measure_peak(
        lambda: naive_max_entropy_actions(real, low, high, case.n_new, torch.Generator().manual_seed(0))
    )
    naive_ms = naive_s * 1e3  # one call: it takes seconds
    return {
        "name": case.name,
        "ours_ms": round(ours_ms, 3),
        "naive_ms": round(naive_ms, 3),
        "ratio": round(naive_ms / ours_ms, 1),
        "peak_mb": round(peak, 1),
        "naive_peak_mb": round(naive_peak, 1),
        "naive_extrapolated": False,
        "batch": batch,
        "action_dim": case.dim,
        "n_new": case.n_new,
        "peak_method": method,
    }


def run_case(case: Case, repeats: int, naive_full: bool, nn_backend: str = "auto") -> dict[str, Any]:
    """Run one case in this process."""
    import torch

    torch.set_num_threads(1)
    if case.kind == "discrete":
        return run_discrete(case, repeats, naive_full, nn_backend)
    return run_continuous(case, repeats, naive_full)


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    all_cases = {c.name: c for c in CASES + EXTRA_CASES}
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object per case (the default output)")
    p.add_argument("--cases", default="", help="comma-separated case names (default: the standard set)")
    p.add_argument("--repeats", type=int, default=7, help="timed calls per case (median)")
    p.add_argument("--naive-full", action="store_true", help="never extrapolate the naive method")
    p.add_argument(
        "--nn-backend",
        default="auto",
        choices=("auto", "torch", "amx"),
        help="our nearest-neighbour search (CEAConfig.nn_backend; default auto = amx where it runs)",
    )
    p.add_argument("--case", default="", help=argparse.SUPPRESS)  # internal: run one case here
    args = p.parse_args(argv)
    if args.repeats < 1:
        print("bench_cea: --repeats must be >= 1", file=sys.stderr)
        return 2
    if args.case:
        if args.case not in all_cases:
            print(f"bench_cea: unknown case {args.case!r}", file=sys.stderr)
            return 2
        print(json.dumps(run_case(all_cases[args.case], args.repeats, args.naive_full, args.nn_backend)), flush=True)
        return 0
    names = [n for n in args.cases.split(",") if n] or [c.name for c in CASES]
    bad = [n for n in names if n not in all_cases]
    if bad:
        print(f"bench_cea: unknown case(s) {bad}; valid: {sorted(all_cases)}", file=sys.stderr)
        return 2
    rc = 0
    for name in names:
        cmd = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--case",
            name,
            "--repeats",
            str(args.repeats),
            "--nn-backend",
            args.nn_backend,
        ]
        if args.naive_full:
            cmd.append("--naive-full")
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=str(ROOT))
        line = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
        if proc.returncode != 0 or not line:
            err = (proc.stderr.strip().splitlines() or ["failed"])[-1]
            print(json.dumps({"name": name, "error": err}), flush=True)
            rc = 1
            continue
        print(line, flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
