"""Our ``paper`` protocol beside the CEA authors' own script: Table 2's statistics per seed and both
ways, the replayed-episode count, and the curves in one figure.

    python benchmarks/paper_vs_authors.py --out docs/figures/paper_vs_authors_highway.png \
        --authors rainbow=AUTHORS/data/plot_data/highway/RDQN_plain \
        --authors rainbow+cea=AUTHORS/data/plot_data/highway/RDQN_cea \
        --ours rdqn-per=runs/grid-paper/highway/rdqn-per --ours rdqn-cea-per=runs/grid-paper/highway/rdqn-cea-per

``--authors LABEL=DIR``: the folder of the authors' ``<seed>_linux.csv`` files (their script's
return log: one row per episode, column ``Return``). ``--ours LABEL=DIR``: a grid folder of
``seed-<S>/metrics.csv``. Only seeds found on both sides of a pair are compared when ``--seeds`` is
given. Prints a Markdown table: per group the episodes, Mean, Final (the mean of the last 10 % of
the episodes), the smoothed Mean / Final (the mean over seeds by episode, EMA 0.05, its last point)
and the share of episodes that repeat the episode before them exactly (same return, a replayed
scenario whose policy did not change). Needs matplotlib for the figure.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np

from cea_app.cli import OneLineParser, parse_seeds
from cea_app.report import EMA, FINAL_SHARE, ema


def authors_returns(folder: Path) -> dict[int, np.ndarray]:
    """Seed -> episode returns of the authors' return logs in ``folder``."""
    out: dict[int, np.ndarray] = {}
    for f in sorted(folder.glob("*_*.csv")):
        seed = int(f.name.split("_")[0])
        with f.open(newline="", encoding="utf-8-sig") as fh:
            out[seed] = np.array([float(r["Return"]) for r in csv.DictReader(fh)])
    return out


def our_returns(folder: Path) -> dict[int, np.ndarray]:
    """Seed -> episode returns of a grid folder's ``seed-<S>/metrics.csv``, finished runs only (a
    ``summary.json`` beside it; a run still going or interrupted has none or says so)."""
    out: dict[int, np.ndarray] = {}
    for f in sorted(folder.glob("seed-*/metrics.csv")):
        try:
            if json.loads((f.parent / "summary.json").read_text()).get("interrupted"):
                continue
        except (OSError, ValueError):
            continue
        with f.open(newline="") as fh:
            out[int(f.parent.name.removeprefix("seed-"))] = np.array([float(r["return"]) for r in csv.DictReader(fh)])
    return out


def repeated_share(r: np.ndarray) -> float:
    """Share of episodes whose return equals the one before exactly (a replayed scenario, same policy)."""
    return float(np.mean(r[1:] == r[:-1])) if len(r) > 1 else 0.0


def row(label: str, runs: dict[int, np.ndarray]) -> str:
    """One Markdown row of a group of seeds."""
    finals = [float(r[-max(1, int(np.ceil(FINAL_SHARE * len(r)))) :].mean()) for r in runs.values()]
    means = [float(r.mean()) for r in runs.values()]
    n = min(len(r) for r in runs.values())
    curve = ema(np.mean([r[:n] for r in runs.values()], axis=0), EMA)
    eps = "/".join(str(len(r)) for r in runs.values())
    rep = "/".join(f"{repeated_share(r):.0%}" for r in runs.values())
    rng = f"{min(finals):.1f} to {max(finals):.1f}"
    return (
        f"| {label} | {','.join(map(str, runs))} | {eps} | {np.mean(means):.1f} | {np.mean(finals):.1f} ({rng}) | "
        f"{curve.mean():.1f} / {curve[-1]:.1f} | {rep} |"
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments or missing runs."""
    p = OneLineParser(prog="paper_vs_authors.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--out", default="", help="PNG file of the curves (none when empty)")
    p.add_argument("--authors", action="append", default=[], metavar="LABEL=DIR", help="the authors' return logs")
    p.add_argument("--ours", action="append", default=[], metavar="LABEL=DIR", help="a grid folder of ours")
    p.add_argument("--seeds", default="", help="keep these seeds (42-45)")
    args = p.parse_args(argv)
    groups: list[tuple[str, dict[int, np.ndarray]]] = []
    for kind, items, read in (("authors", args.authors, authors_returns), ("ours", args.ours, our_returns)):
        for item in items:
            label, sep, folder = item.partition("=")
            if not sep:
                p.error(f"--{kind} wants LABEL=DIR, got {item!r}")
            runs = read(Path(folder))
            if args.seeds:
                keep = set(parse_seeds(args.seeds))
                runs = {s: r for s, r in runs.items() if s in keep}
            if not runs:
                p.error(f"--{kind} {item}: no run found")
            groups.append((f"{label} ({kind})", runs))
    print("| group | seeds | episodes | Mean | Final (range) | smoothed Mean / Final | repeated episodes |")
    print("|---|---|---|---|---|---|---|")
    for label, runs in groups:
        print(row(label, runs))
    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4.5))
        for label, runs in groups:
            n = min(len(r) for r in runs.values())
            curves = np.array([ema(r[:n], EMA) for r in runs.values()])
            x = np.arange(n) / max(n - 1, 1)
            (line,) = ax.plot(x, curves.mean(0), label=f"{label}, {len(runs)} seeds")
            ax.fill_between(x, curves.min(0), curves.max(0), color=line.get_color(), alpha=0.15)
        ax.set_xlabel("share of the run's episodes (runs differ in episode count)")
        ax.set_ylabel(f"episode return (EMA {EMA}; min-max over seeds)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.out, dpi=110)
        print(f"figure: {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
