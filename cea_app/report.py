"""Tables and figures of an experiment grid, from its run folders alone.

    cea-report --grid runs/grid [--out runs/grid/report]

Reads every ``<task>/<algo>/seed-<S>`` folder under the grid (``cea-grid``'s layout) and
writes into ``--out`` (default ``GRID/report``):

* ``report.md``: the paper's Table 2 for each task from our runs beside the paper's numbers, the
  ablation (backbone, +PER, +CEA, +CEA+PER), the figures, and the runs left out and why;
* ``table2.csv``; ``curves_<task>.png`` (episode return against steps: an exponential moving
  average with factor 0.05 per seed, the mean over seeds as a line, min-max shading);
  ``pool_<task>.png`` (real and counterfactual rows of the replay pool); and from each task's
  newest checkpoint of a CEA run ``priorities_<task>.png`` (density of the PER priorities, real
  against counterfactual rows), ``sta_<task>.png`` (the STA's sampled state changes against the
  real ones) and, for box actions, ``cf_actions_<task>.png``.

Per seed: Mean and Std of the episode returns over the whole training curve, Final the mean
return of the last 10 % of the episodes (at least one); a table cell is the mean over seeds with
the min-max in brackets and the number of seeds. Beside it, Table 2 as the paper most likely
computed it (:func:`smoothed_stats`: one curve, the mean over seeds by episode, smoothed as its
figures are; Final its last point). The report names the grid's protocol (``grid.json``: ours or
``--preset paper``). A folder without a readable metrics.csv and
summary.json, with fewer steps than its cell asked for, or interrupted before them, is listed as left out,
never fatal.
Needs matplotlib (the ``plot`` or ``test`` extra).
"""

from __future__ import annotations

import csv
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cea_app.cli import OneLineParser

FINAL_SHARE = 0.1
"""Final = the mean return of this last share of a run's episodes."""
EMA = 0.05
"""Smoothing factor of the curves (the paper's)."""
PAPER_TABLE2 = {
    "highway": {"CEA": (29.6, 17.2, 51.5), "MBPO": (4.7, 2.7, 3.7), "RDQN": (24.7, 14.4, 13.5),
                "SAC": (9.8, 6.75, 9.6), "PPO": (29.5, 9.1, 34.4)},
    "sumo": {"CEA": (-994.3, 1134.7, -185.5), "MBPO": (-2455.2, 719.1, -3009.6), "RDQN": (-1209.5, 1111.3, -280.7),
             "SAC": (-2603.1, 1554.3, -1327.5), "PPO": (-875.7, 524.7, -389.9)},
    "pendulum": {"CEA": (-677.8, 459.3, -197.8), "SAC": (-624.6, 401.7, -345.7), "PPO": (-1151.3, 171.3, -992.2),
                 "DDPG": (-516.7, 468.9, -146.5)},
    "lunar": {"CEA": (-157.1, 77.9, -94.3), "SAC": (-212.0, 62.5, -239.3), "PPO": (-157.3, 89.8, -112.7),
              "DDPG": (-143.2, 105.4, -113.0)},
}  # fmt: skip
"""The paper's Table 2 (Mean, Std, Final of the return), for comparison only."""
PAPER_NAME = {
    "rdqn": "RDQN",
    "ddpg": "DDPG",
    "sac": "SAC",
    "ppo": "PPO",
    "mbpo": "MBPO",
    "rdqn-cea": "CEA",
    "ddpg-cea": "CEA",
}
"""Our algo name -> the paper's row."""


@dataclass
class Run:
    """One seed's run folder, read."""

    task: str
    algo: str
    seed: int
    path: Path
    steps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    returns: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pool: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    summary: dict[str, Any] = field(default_factory=dict)

    def stats(self) -> tuple[float, float, float]:
        """Mean, Std (over the whole curve) and Final (the last 10 % of the episodes)."""
        r = self.returns
        k = max(1, math.ceil(FINAL_SHARE * len(r)))
        return float(r.mean()), float(r.std()), float(r[-k:].mean())


def read_run(task: str, algo: str, seed: int, path: Path, want_steps: int) -> Run:
    """A run folder's curve and summary; ValueError saying why it cannot be used."""
    try:
        summary = json.loads((path / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"no readable summary.json ({exc.__class__.__name__})") from None
    try:
        with (path / "metrics.csv").open(newline="") as f:
            rows = list(csv.DictReader(f))
        steps = np.array([int(r["step"]) for r in rows])
        returns = np.array([float(r["return"]) for r in rows])
        pool = np.array([[float(r.get("pool_real") or "nan"), float(r.get("pool_cf") or "nan")] for r in rows])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"metrics.csv unreadable ({exc.__class__.__name__}: {exc})") from None
    if len(returns) == 0 or not np.isfinite(returns).all():
        raise ValueError("metrics.csv holds no finished episode (or a non-finite return)")
    done = int(summary.get("steps", 0))
    if summary.get("interrupted") and (not want_steps or done < want_steps):
        raise ValueError(f"interrupted ({summary['interrupted']}) at {done} steps: run the grid again to resume it")
    if want_steps and done < want_steps:
        raise ValueError(f"incomplete: {done} of {want_steps} steps")
    try:  # run_stack's greedy evaluation of the newest checkpoint (SUMO): the learned controller first
        summary["final_evaluation"] = json.loads((path / "final_eval.json").read_text())["controllers"][0]
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        pass
    return Run(task, algo, seed, path, steps, returns, pool.reshape(-1, 2), summary)


def collect(grid: Path) -> tuple[list[Run], list[str]]:
    """Every usable run under the grid folder, and a line per folder left out."""
    wanted: dict[str, int] = {}
    try:
        for c in json.loads((grid / "grid.json").read_text())["cells"]:
            wanted[c["name"]] = int(c["steps"])
    except (OSError, ValueError, KeyError, TypeError):
        pass  # no grid.json: every folder with a summary counts as complete
    runs, left = [], []
    for path in sorted(grid.glob("*/*/seed-*")):
        task, algo, name = path.parts[-3], path.parts[-2], path.name
        try:
            seed = int(name.removeprefix("seed-"))
            runs.append(read_run(task, algo, seed, path, wanted.get(f"{task}/{algo}/{name}", 0)))
        except ValueError as exc:
            left.append(f"{task}/{algo}/{name}: {exc}")
    return runs, left


def ema(x: np.ndarray, factor: float = EMA) -> np.ndarray:
    """Exponential moving average ``y_t = (1 - factor) y_{t-1} + factor x_t``, ``y_0 = x_0``."""
    y = np.empty(len(x))
    acc = float(x[0]) if len(x) else 0.0
    for i, v in enumerate(x):
        acc = (1 - factor) * acc + factor * float(v) if i else float(v)
        y[i] = acc
    return y


def cell(values: list[float]) -> str:
    """``mean (min-max) n=k`` of per-seed values."""
    if not values:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.1f} (n=1)"
    return f"{np.mean(values):.1f} ({min(values):.1f} to {max(values):.1f}, n={len(values)})"


def smoothed_stats(group: list[Run]) -> tuple[float, float, float]:
    """Mean, Std and Final of one curve: the mean over the seeds' returns by episode index (up to
    the shortest run's episodes), smoothed with :data:`EMA` as the paper's figures are; Final is the
    smoothed curve's last point. How the paper computed Table 2 is not published: this is the most
    likely reading of its curves."""
    n = min(len(r.returns) for r in group)
    curve = ema(np.mean([r.returns[:n] for r in group], axis=0))
    return float(curve.mean()), float(curve.std()), float(curve[-1])


def table2(runs: list[Run]) -> list[dict[str, Any]]:
    """One row per (task, algo): per-seed Mean, Std, Final and their summary over seeds."""
    rows = []
    for task, algo in sorted({(r.task, r.algo) for r in runs}):
        group = sorted((r for r in runs if r.task == task and r.algo == algo), key=lambda r: r.seed)
        stats = np.array([r.stats() for r in group])
        row: dict[str, Any] = {"task": task, "algo": algo, "seeds": [r.seed for r in group]}
        for i, k in enumerate(("mean", "std", "final")):
            row[k] = stats[:, i].tolist()
        row["smoothed"] = list(smoothed_stats(group))
        evals = [r.summary["final_evaluation"] for r in group if "final_evaluation" in r.summary]
        for key in ("trip_delay", "mean_waiting_time", "arrived_total"):
            row[f"eval_{key}"] = [float(e[key]) for e in evals if key in e]
        rows.append(row)
    return rows


def protocol_line(protocol: str | None) -> str:
    """What the report says of the grid's protocol (``grid.json``'s; None: no grid.json)."""
    if protocol is None:
        return "Protocol: not recorded (no grid.json)."
    if protocol == "paper":
        return (
            "Protocol: **paper** (`cea-grid --preset paper`): the authors' experiment as their scripts run it, "
            "every episode replaying the run's seed (docs/paper_protocol.md)."
        )
    if protocol:
        return f"Protocol: every cell under `--preset {protocol}`."
    return "Protocol: **ours** (new traffic every episode; SUMO cells run the sumo-rl task)."


def markdown(rows: list[dict[str, Any]], left: list[str], figures: list[str], protocol: str | None = "") -> str:
    """report.md's text."""
    out = [
        "# Experiment grid report",
        "",
        protocol_line(protocol),
        "",
        f"Over raw episodes: Final = mean return of the last {FINAL_SHARE:.0%} of each run's episodes; each "
        "cell: the mean over seeds (min to max, number of seeds). Smoothed: Table 2 as the paper most likely "
        f"computed it, over one curve (the mean over seeds by episode, EMA {EMA}; Final its last point). The "
        "paper's numbers are its Table 2.",
        "",
    ]
    for task in sorted({r["task"] for r in rows}):
        out += [
            f"## {task}",
            "",
            "| algo | Mean | Std | Final | smoothed: Mean / Std / Final | paper (Mean / Std / Final) |",
            "|---|---|---|---|---|---|",
        ]
        for r in (r for r in rows if r["task"] == task):
            paper = PAPER_TABLE2.get(task, {}).get(PAPER_NAME.get(r["algo"], ""), None)
            ref = " / ".join(f"{v:g}" for v in paper) if paper else "–"
            smooth = " / ".join(f"{v:.1f}" for v in r["smoothed"])
            out.append(
                f"| {r['algo']} | {cell(r['mean'])} | {cell(r['std'])} | {cell(r['final'])} | {smooth} | {ref} |"
            )
        traffic = [r for r in rows if r["task"] == task and r["eval_trip_delay"]]
        if traffic:
            out += ["", "Greedy evaluation of the newest checkpoint (run_stack's final_eval.json):", "",
                    "| algo | trip delay (s) | mean wait (s) | arrived |", "|---|---|---|---|"]  # fmt: skip
            for r in traffic:
                out.append(
                    f"| {r['algo']} | {cell(r['eval_trip_delay'])} | {cell(r['eval_mean_waiting_time'])} | "
                    f"{cell(r['eval_arrived_total'])} |"
                )
        family = [r for r in rows if r["task"] == task and r["algo"].split("-")[0] in ("rdqn", "ddpg", "sac")]
        variants = {r["algo"]: r for r in family}
        for base in sorted({a.split("-")[0] for a in variants}):
            names = [base, f"{base}-per", f"{base}-cea", f"{base}-cea-per"]
            if sum(n in variants for n in names) > 1:
                out += ["", f"Ablation ({base}):", "", "| variant | Mean | Final |", "|---|---|---|"]
                for label, n in zip(("backbone", "+PER", "+CEA", "+CEA+PER"), names):
                    if n in variants:
                        out.append(f"| {label} ({n}) | {cell(variants[n]['mean'])} | {cell(variants[n]['final'])} |")
        out.append("")
    out += ["## Figures", ""] + [f"![{f}]({f})" for f in figures]
    out += ["", "## Runs left out", ""] + ([f"- {x}" for x in left] or ["none"])
    return "\n".join(out) + "\n"


def _newest_checkpoint(runs: list[Run]) -> tuple[Run, Path] | None:
    for r in sorted(runs, key=lambda r: (r.seed, r.algo)):
        files = sorted((r.path / "checkpoints").glob("step-*.ckpt"))
        if files:
            return r, files[-1]
    return None


def _kde(x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Gaussian kernel density of ``x`` on ``grid`` (Scott's bandwidth)."""
    bw = max(1e-6, 1.06 * float(np.std(x)) * len(x) ** -0.2)
    z = (grid[:, None] - x[None, :]) / bw
    return np.exp(-0.5 * z * z).sum(1) / (len(x) * bw * math.sqrt(2 * math.pi))


def figures(runs: list[Run], out: Path) -> list[str]:
    """Draw every figure the runs allow; returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    for task in sorted({r.task for r in runs}):
        fig, ax = plt.subplots(figsize=(7, 4))
        for algo in sorted({r.algo for r in runs if r.task == task}):
            group = [r for r in runs if r.task == task and r.algo == algo]
            end = min(int(r.steps[-1]) for r in group)
            x = np.linspace(min(int(r.steps[0]) for r in group), end, 100)
            ys = np.stack([np.interp(x, r.steps, ema(r.returns)) for r in group])
            ax.plot(x, ys.mean(0), label=f"{algo} ({len(group)})")
            ax.fill_between(x, ys.min(0), ys.max(0), alpha=0.2)
        ax.set(xlabel="steps", ylabel="episode return (EMA 0.05)", title=task)
        ax.legend(fontsize=8)
        made.append(_save(fig, out, f"curves_{task}.png"))
        pooled = [r for r in runs if r.task == task and np.isfinite(r.pool).all(axis=1).any()]
        if pooled:
            fig, ax = plt.subplots(figsize=(7, 4))
            for algo in sorted({r.algo for r in pooled}):
                for r in (r for r in pooled if r.algo == algo):
                    ok = np.isfinite(r.pool).all(axis=1)  # rows before the first update have none
                    ax.plot(r.steps[ok], r.pool[ok, 0], color="C0", alpha=0.5)
                    ax.plot(r.steps[ok], r.pool[ok, 1], color="C1", alpha=0.5, ls="-" if "cea" in algo else "--")
            ax.plot([], [], color="C0", label="real rows")
            ax.plot([], [], color="C1", label="counterfactual rows")
            ax.set(xlabel="steps", ylabel="rows in the replay pool", title=f"{task}: experience pool")
            ax.legend(fontsize=8)
            made.append(_save(fig, out, f"pool_{task}.png"))
        made += _checkpoint_figures([r for r in runs if r.task == task], task, out, plt)
    return made


def _checkpoint_figures(runs: list[Run], task: str, out: Path, plt: Any) -> list[str]:
    import torch

    from cea_ros.core.checkpoint import Envelope
    from msgs_py.spec import EnvSpec

    made = []
    found = _newest_checkpoint([r for r in runs if "cea-per" in r.algo])
    if found:
        buf = Envelope.unpack(found[1].read_bytes()).agent["buffer"]
        prio, is_cf = np.asarray(buf["priorities"], dtype=np.float64), np.asarray(buf["is_cf"], dtype=bool)
        fig, ax = plt.subplots(figsize=(6, 4))
        logp = np.log10(np.maximum(prio, 1e-12))
        grid = np.linspace(logp.min(), logp.max(), 200)
        for mask, label in ((~is_cf, "real"), (is_cf, "counterfactual")):
            if mask.sum() > 1:
                ax.plot(grid, _kde(logp[mask], grid), label=f"{label} ({int(mask.sum())})")
        ax.set(xlabel="log10 PER priority", ylabel="density", title=f"{task}: {found[0].algo} seed {found[0].seed}")
        ax.legend(fontsize=8)
        made.append(_save(fig, out, f"priorities_{task}.png"))
    found = _newest_checkpoint([r for r in runs if "cea" in r.algo])
    if not found:
        return made
    from cea_app.evaluate import load_checkpoint_agent

    env = Envelope.unpack(found[1].read_bytes())
    agent = load_checkpoint_agent(found[1], EnvSpec.from_json(env.spec_json))
    b = agent.buffer
    real = np.flatnonzero(~np.asarray(b.is_cf[: b.size], dtype=bool))[-2000:]
    obs, act, nxt = (torch.as_tensor(np.asarray(a[real], dtype=np.float32)) for a in (b.obs, b.action, b.next_obs))
    d_hat = agent.augmenter.sta.sample(obs, act, torch.Generator().manual_seed(0)).numpy()
    d = (nxt - obs).numpy()
    fig, ax = plt.subplots(figsize=(5, 4.5))
    lim = np.nanpercentile(np.abs(np.concatenate([d.ravel(), d_hat.ravel()])), 99) or 1.0
    h = ax.hist2d(d.ravel(), d_hat.ravel(), bins=60, range=[[-lim, lim], [-lim, lim]], cmap="viridis", cmin=1)
    fig.colorbar(h[3], ax=ax)
    ax.set(xlabel="real state change", ylabel="STA sample", title=f"{task}: {found[0].algo} seed {found[0].seed}")
    made.append(_save(fig, out, f"sta_{task}.png"))
    if not agent.space.discrete:
        cf = np.asarray(b.is_cf[: b.size], dtype=bool)
        acts = np.asarray(b.action[: b.size])
        fig, ax = plt.subplots(figsize=(5, 4))
        if acts.shape[1] == 1:
            ax.hist([acts[~cf, 0], acts[cf, 0]], bins=40, label=["real", "counterfactual"])
            ax.set(xlabel="action", ylabel="rows")
        else:
            ax.scatter(acts[~cf, 0], acts[~cf, 1], s=2, label="real")
            ax.scatter(acts[cf, 0], acts[cf, 1], s=2, label="counterfactual")
            ax.set(xlabel="action 0", ylabel="action 1")
        ax.set_title(f"{task}: actions in the pool")
        ax.legend(fontsize=8)
        made.append(_save(fig, out, f"cf_actions_{task}.png"))
    return made


def _save(fig: Any, out: Path, name: str) -> str:
    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    fig.clf()
    import matplotlib.pyplot as plt

    plt.close(fig)
    return name


def main(argv: list[str] | None = None) -> int:
    """Write the report; 0 when at least one run was usable, 1 when none was, 2 on bad flags."""
    p = OneLineParser(prog="cea-report", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--grid", required=True, help="the grid folder (cea-grid --out)")
    p.add_argument("--out", default="", help="where the report goes (default GRID/report)")
    args = p.parse_args(argv)
    grid = Path(args.grid)
    if not grid.is_dir():
        p.error(f"{grid} is not a folder")
    out = Path(args.out) if args.out else grid / "report"
    out.mkdir(parents=True, exist_ok=True)
    runs, left = collect(grid)
    for line in left:
        print(f"left out: {line}", file=sys.stderr)
    if not runs:
        print(f"cea-report: no usable run under {grid}", file=sys.stderr)
        return 1
    rows = table2(runs)
    with (out / "table2.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "algo", "seeds", "mean", "std", "final", "mean_over_seeds", "final_over_seeds",
                    "smoothed_mean", "smoothed_std", "smoothed_final"])  # fmt: skip
        for r in rows:
            w.writerow([r["task"], r["algo"], len(r["seeds"]), *(json.dumps(r[k]) for k in ("mean", "std", "final")),
                        f"{np.mean(r['mean']):.6g}", f"{np.mean(r['final']):.6g}",
                        *(f"{v:.6g}" for v in r["smoothed"])])  # fmt: skip
    made = figures(runs, out)
    try:
        protocol: str | None = str(json.loads((grid / "grid.json").read_text()).get("protocol", ""))
    except (OSError, ValueError, AttributeError):
        protocol = None
    (out / "report.md").write_text(markdown(rows, left, made, protocol))
    print(f"cea-report: {len(runs)} runs, {len(left)} left out, {len(made)} figures -> {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
