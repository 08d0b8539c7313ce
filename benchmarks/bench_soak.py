"""Soak run: a long run_stack run with its memory sampled, to show that nothing grows without bound.

    python benchmarks/bench_soak.py --env fake --steps 100000 --out runs/soak-fake
    python benchmarks/bench_soak.py --env sumo --steps 20000 --out runs/soak-sumo -- --observation traffic

Starts ``run_stack.py`` (arguments after ``--`` go to it) and samples, once a second, the resident
memory (RSS, from /proc) of its process tree and the steps recorded so far (metrics.csv). Memory
after warm-up is read at ``--warmup-share`` of the steps (by then the replay pool, 20 000 rows by
default, is full); growth = (the largest RSS while training after warm-up - RSS at warm-up) / RSS
at warm-up (what run_stack does after the last step, e.g. SUMO's final evaluation with its own
simulators, is reported apart). One JSON line; ``--samples`` writes every sample as CSV, and
``--from-samples CSV`` reads one back instead of running. Exit 1 when the run failed or recorded
fewer steps than asked.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from cea_app.cli import OneLineParser

ROOT = Path(__file__).resolve().parents[1]


def tree_rss_kib(pid: int) -> int:
    """Resident memory of ``pid`` and all its descendants, KiB (0 for a process that is gone)."""
    total, stack = 0, [pid]
    while stack:
        p = stack.pop()
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
            for task in Path(f"/proc/{p}/task").iterdir():
                stack += [int(c) for c in (task / "children").read_text().split()]
        except (OSError, ValueError):
            continue
    return total


def recorded_steps(run_dir: Path) -> int:
    """The step column of metrics.csv's last row (0 before the first episode)."""
    try:
        with (run_dir / "metrics.csv").open("rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 4096))
            last = f.read().decode(errors="replace").strip().splitlines()[-1]
        return int(last.split(",")[1])
    except (OSError, ValueError, IndexError):
        return 0


def summarise(samples: list[tuple[float, int, int]], steps: int, warmup_share: float) -> dict[str, Any] | None:
    """Memory figures of ``(t, steps, rss_kib)`` samples; None with fewer than two after warm-up."""
    training = [r for _, s, r in samples if warmup_share * steps <= s < steps and r > 0]
    after = [r for _, s, r in samples if s >= steps and r > 0]
    if len(training) < 2:
        return None
    return {
        "samples": len(samples),
        "rss_warm_mib": round(training[0] / 1024, 1),
        "rss_max_training_mib": round(max(training) / 1024, 1),
        "rss_last_training_mib": round(training[-1] / 1024, 1),
        "growth": round((max(training) - training[0]) / training[0], 4),
        "rss_max_after_training_mib": round(max(after) / 1024, 1) if after else None,
    }


def main(argv: list[str] | None = None) -> int:
    """Run and sample; print the result line."""
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    p = OneLineParser(prog="bench_soak.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--env", default="fake")
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--out", required=True, help="the run folder")
    p.add_argument("--warmup-share", type=float, default=0.25, help="share of the steps that is warm-up")
    p.add_argument("--samples", default="", help="CSV file for every (time, steps, RSS) sample")
    p.add_argument("--from-samples", default="", help="summarise this samples CSV instead of running")
    args = p.parse_args(own)
    if not 0 < args.warmup_share < 1 or args.steps < 1:
        p.error("--warmup-share must be in (0, 1) and --steps >= 1")
    if args.from_samples:
        rows = [line.split(",") for line in Path(args.from_samples).read_text().splitlines()[1:]]
        got = summarise([(float(t), int(s), int(r)) for t, s, r in rows], args.steps, args.warmup_share)
        print(json.dumps({"env": args.env, "steps": args.steps, **(got or {})}))
        return 0 if got else 1
    out = Path(args.out)
    cmd = [sys.executable, "-m", "cea_app.train", "--env", args.env, "--steps", str(args.steps)]
    cmd += ["--run-dir", str(out), "--no-progress", *extra]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT)
    samples: list[tuple[float, int, int]] = []
    while proc.poll() is None:
        samples.append((time.monotonic() - t0, recorded_steps(out), tree_rss_kib(proc.pid)))
        time.sleep(1.0)
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    wall = time.monotonic() - t0
    if args.samples:
        Path(args.samples).write_text("t_s,steps,rss_kib\n" + "".join(f"{t:.1f},{s},{r}\n" for t, s, r in samples))
    steps = recorded_steps(out)
    result = summarise(samples, args.steps, args.warmup_share)
    if proc.returncode != 0 or steps < args.steps or result is None:
        tail = err.strip().splitlines()[-1:] or ["(no stderr)"]
        print(f"bench_soak.py: run_stack exited {proc.returncode} with {steps} of {args.steps} steps: {tail[0]}",
              file=sys.stderr)  # fmt: skip
        return 1
    result = {"env": args.env, "steps": steps, "wall_s": round(wall, 1), **result, "cpu": os.uname().machine}
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
