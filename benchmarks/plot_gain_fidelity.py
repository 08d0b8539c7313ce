"""CEA's gain over its backbone against the fidelity of its counterfactual rows, one point per task and protocol.

    python benchmarks/plot_gain_fidelity.py --out docs/figures/gain_vs_fidelity.png \\
        --point "Highway paper:4.3:41.9" --point "Highway default:1.7:-13.0" ...

Each ``--point LABEL:RATIO:GAIN`` is one measured pair: RATIO is the STA's next-state error over
the taken action's own effect on the next state (``bench_cf_gym.py`` / ``cea-cf-fidelity``: below
1, a counterfactual row says more than the real one; above, its error is larger than what it could
tell), GAIN is CEA's relative gain over its backbone in % on the task's own quality figure (the
Final return; for SUMO, minus the relative change of the greedy trip delay). The values and the
commands that measured them are in docs/paper_protocol.md ("Across tasks").
"""

from __future__ import annotations

import sys

from cea_app.cli import OneLineParser


def parse_point(text: str) -> tuple[str, float, float]:
    """``LABEL:RATIO:GAIN`` -> its parts (ValueError naming the form)."""
    label, _, rest = text.rpartition(":")
    label, _, ratio = label.rpartition(":")
    try:
        return label, float(ratio), float(rest)
    except ValueError:
        raise ValueError(f"--point takes LABEL:RATIO:GAIN (e.g. 'Highway paper:4.3:41.9'), got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments."""
    p = OneLineParser(prog="plot_gain_fidelity.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--out", required=True, help="the PNG file")
    p.add_argument("--point", action="append", default=[], help="LABEL:RATIO:GAIN (repeatable)")
    args = p.parse_args(argv)
    try:
        points = [parse_point(t) for t in args.point]
    except ValueError as exc:
        p.error(str(exc))
    if not points:
        p.error("give at least one --point")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.axvline(1.0, color="grey", lw=0.8, ls=":")
    for label, ratio, gain in points:
        ax.scatter([ratio], [gain], s=40)
        ax.annotate(label, (ratio, gain), textcoords="offset points", xytext=(6, 4), fontsize=8)
    ax.set_xlim(0.0, max(r for _, r, _ in points) * 1.45)
    ax.set_xlabel("STA next-state error / the taken action's own effect\n(1: no better than the real row)")
    ax.set_ylabel("CEA's gain over its backbone (%)")
    ax.set_title("CEA's gain against the fidelity of its counterfactual rows")
    fig.tight_layout()
    fig.savefig(args.out, dpi=120, bbox_inches="tight")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
