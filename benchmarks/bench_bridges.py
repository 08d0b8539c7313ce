"""Decisions per second with N bridges feeding one learner, learning on, in one run.

    python -m benchmarks.bench_bridges --bridges 1,2 --steps 2000 --rounds 2

Each round runs ``cea-train --preset traffic --algo rdqn --bridges N --steps S`` (the project's
intersection, new demand every episode, one Rainbow shared by the N bridges, every transition
learned from) for each N, in turn. A run's rate is its decisions over its longest bridge's
``run_s`` (first reset to last step; the bridges run at the same time). One JSON line per run,
then the median rate per N and each N's ratio to the first (the networks issue's target: 2
bridges >= 1.3 x one).
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
from pathlib import Path

from cea_app.cli import OneLineParser


def run(n: int, steps: int, seed: int, run_dir: Path) -> dict[str, float]:
    """One training run with ``n`` bridges; its rate and fallbacks."""
    from cea_app.train import main as train

    argv = ["--preset", "traffic", "--algo", "rdqn", "--steps", str(steps), "--seed", str(seed)]
    argv += ["--run-dir", str(run_dir), "--no-progress", "--final-eval", "0"]
    if n > 1:
        argv += ["--bridges", str(n)]
    if train(argv) != 0:
        raise SystemExit(f"bench_bridges.py: error: the run with {n} bridge(s) failed")
    summary = json.loads((run_dir / "summary.json").read_text())
    parts = list(summary["entities"].values()) if "entities" in summary else [summary]
    run_s = max(float(p["bridge"]["run_s"]) for p in parts)
    fallbacks = sum(int(float(p["bridge"]["fallbacks"])) for p in parts)
    done = sum(int(p["steps"]) for p in parts)
    return {"bridges": n, "decisions": done, "run_s": run_s, "decisions_per_s": done / run_s, "fallbacks": fallbacks}


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments."""
    p = OneLineParser(prog="bench_bridges.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--bridges", default="1,2", help="the bridge counts, comma-separated (default 1,2)")
    p.add_argument("--steps", type=int, default=2000, help="decisions per run (default 2000)")
    p.add_argument("--rounds", type=int, default=2, help="runs per bridge count (default 2)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        counts = [int(x) for x in args.bridges.split(",")]
    except ValueError:
        p.error(f"--bridges takes counts like 1,2, got {args.bridges!r}")
    if args.steps < 1 or args.rounds < 1 or min(counts) < 1:
        p.error("--steps, --rounds and every bridge count must be >= 1")
    rates: dict[int, list[float]] = {n: [] for n in counts}
    with tempfile.TemporaryDirectory(prefix="bench-bridges-") as tmp:
        for r in range(args.rounds):
            for n in counts:
                res = run(n, args.steps, args.seed + r, Path(tmp) / f"r{r}-n{n}")
                rates[n].append(res["decisions_per_s"])
                print(json.dumps({"round": r, **{k: round(v, 3) for k, v in res.items()}}), flush=True)
    med = {n: statistics.median(v) for n, v in rates.items()}
    ratio = {n: round(med[n] / med[counts[0]], 3) for n in counts}
    print(json.dumps({"steps": args.steps, "rounds": args.rounds, "median_decisions_per_s": med, "ratio": ratio}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
