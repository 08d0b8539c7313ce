"""Plot evaluation trip delay against training decisions, mean over seeds with min/max shading.

    python benchmarks/plot_eval_curves.py --out docs/figures/eval_delay_normal.png \
        --group rdqn=runs/rdqn-s0,runs/rdqn-s1,runs/rdqn-s2 --group rdqn-cea=runs/cea-s0,... \
        --line longest-queue=49.0 --line max-pressure=50.0

Each run folder needs the ``eval_curve.csv`` that ``cea-evaluate --checkpoint RUN`` writes.
Needs matplotlib (``pip install -e '.[plot]'``). Prints the table it drew (final and curve mean).
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

from cea_app.cli import OneLineParser


def read_curve(run: Path) -> tuple[np.ndarray, np.ndarray]:
    """Steps and mean evaluation trip delay of one run's ``eval_curve.csv``."""
    path = run / "eval_curve.csv"
    if not path.is_file():
        raise ValueError(f"{path} not found; run cea-evaluate --checkpoint {run} first")
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["checkpoint"].startswith("step-")]
    rows.sort(key=lambda r: int(r["step"]))
    return np.array([int(r["step"]) for r in rows]), np.array([float(r["trip_delay"]) for r in rows])


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments or missing curves."""
    p = OneLineParser(prog="plot_eval_curves.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--group", action="append", default=[], metavar="LABEL=RUN,RUN", help="runs of one controller")
    p.add_argument("--line", action="append", default=[], metavar="LABEL=DELAY", help="a horizontal reference")
    p.add_argument(
        "--early",
        type=int,
        default=10000,
        help="also print each seed's mean over the checkpoints up to this step (default 10000)",
    )
    p.add_argument("--title", default="evaluation trip delay (5 evaluation seeds, greedy)")
    args = p.parse_args(argv)
    try:
        groups = []
        for g in args.group:
            label, _, runs = g.partition("=")
            curves = [read_curve(Path(r)) for r in runs.split(",") if r]
            if not label or not curves:
                raise ValueError(f"--group wants LABEL=RUN[,RUN...], got {g!r}")
            n = min(len(c[0]) for c in curves)
            steps = curves[0][0][:n]
            groups.append((label, steps, np.stack([c[1][:n] for c in curves])))
        lines = [(lab, float(v)) for lab, _, v in (x.partition("=") for x in args.line)]
    except ValueError as exc:
        print(f"plot_eval_curves.py: error: {exc}", file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
    for label, steps, d in groups:
        mean = d.mean(0)
        ax.plot(steps, mean, label=f"{label} (mean of {len(d)} seeds)")
        ax.fill_between(steps, d.min(0), d.max(0), alpha=0.25)
        early = d[:, steps <= args.early].mean(1)
        print(
            f"{label}: final {mean[-1]:.1f} s (seeds {', '.join(f'{x:.1f}' for x in d[:, -1])}), "
            f"curve mean {d.mean():.1f} s, mean up to {args.early}: {early.mean():.1f} s "
            f"(seeds {', '.join(f'{x:.1f}' for x in early)})"
        )
    for i, (label, v) in enumerate(sorted(lines, key=lambda lv: lv[1])):
        ax.axhline(v, linestyle="--", linewidth=1, color="gray")
        ax.annotate(
            f"{label} {v:.1f} s",
            (1.0, v),
            xycoords=("axes fraction", "data"),
            xytext=(4, 6 * i - 3),
            textcoords="offset points",
            fontsize=7,
            color="dimgray",
            va="center",
        )
    ax.set_xlabel("training decisions")
    ax.set_ylabel("trip delay (s)")
    ax.set_title(args.title, fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
