"""Every bundled single-signal net x every controller: the classical ones, our learners, SB3's DQN.

    python benchmarks/bench_nets.py --out runs/nets --seeds 0,1,2 --steps 20000
    python benchmarks/bench_nets.py --out runs/nets --nets ingolstadt1 --learners rdqn --seeds 0
    python benchmarks/bench_nets.py --out runs/nets --report          # the Markdown table of docs/results.md

Nets: sumo-rl's ``single-intersection``, ``2way-single-intersection`` (its vhvh demand),
``RESCO/cologne1``, ``RESCO/ingolstadt1`` (from the installed sumo-rl wheel; nothing is copied) and
the project's intersection (new demand every episode). Per net, greedy evaluation with
``cea-evaluate`` on the evaluation seeds (default 10000-10002, never trained on):

- the signal's program as it was timed, and max-pressure and longest-queue at each minimum phase of
  ``--min-phases`` (the table shows each at its best, chosen on the evaluation seeds: the
  yardstick at its strongest);
- our learners (``--learners``: rdqn, rdqn-cea, any algo) trained with the ``traffic`` preset for
  ``--steps`` decisions per training seed through the stack (``cea-train``), every checkpoint
  evaluated (``eval_curve.csv``); the table reads the last one (no choice of the best);
- ``sb3-dqn``: Stable-Baselines3's DQN on sumo-rl's own env and task (``bench_peer.py``; needs
  ``pip install -e '.[bench]'``), the same number of decisions.

Every cell is one folder ``OUT/<net>/<controller>/seed-<S>`` with ``result.json``; a cell with one
is skipped, an unfinished training run is resumed from its newest checkpoint. Per learner cell the
result also counts the training episodes whose signal never switched (``switches_per_hour`` 0).
"""

from __future__ import annotations

import csv
import importlib.util
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cea_app.cli import OneLineParser, parse_seeds

CLASSICAL = ("program", "max-pressure", "longest-queue")
"""Classical controllers (``program`` runs as timed; the others at each ``--min-phases``)."""


@dataclass(frozen=True)
class NetCase:
    """A net of the benchmark: files under sumo-rl's ``nets/`` (empty: the project's intersection)."""

    net: str = ""
    route: str = ""
    begin: int = 0
    seconds: int = 3600

    def flags(self) -> list[str]:
        """The scenario's flags for cea-train / cea-evaluate / bench_peer.py."""
        if not self.net:  # the project's intersection, the traffic preset's demand per episode
            return ["--demand-per-episode"]
        root = _sumo_rl_nets()
        return [
            "--net",
            str(root / self.net),
            "--route",
            str(root / self.route),
            "--begin",
            str(self.begin),
            "--seconds",
            str(self.seconds),
        ]


NETS = {
    "single-intersection": NetCase(
        "single-intersection/single-intersection.net.xml", "single-intersection/single-intersection.rou.xml", 0, 2000
    ),
    "2way-single-intersection": NetCase(
        "2way-single-intersection/single-intersection.net.xml",
        "2way-single-intersection/single-intersection-vhvh.rou.xml",
        0,
        2000,
    ),
    "cologne1": NetCase("RESCO/cologne1/cologne1.net.xml", "RESCO/cologne1/cologne1.rou.xml", 25200, 3600),
    "ingolstadt1": NetCase(
        "RESCO/ingolstadt1/ingolstadt1.net.xml", "RESCO/ingolstadt1/ingolstadt1.rou.xml", 57600, 3600
    ),
    "project": NetCase(),
}
"""The benchmark's nets, by name."""


def _sumo_rl_nets() -> Path:
    spec = importlib.util.find_spec("sumo_rl")  # locating it does not import it (it needs SUMO_HOME)
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("bench_nets.py: error: sumo-rl is not installed; make install")
    return Path(list(spec.submodule_search_locations)[0], "nets")


def _run(cmd: list[str], log: Path) -> None:
    """Run ``cmd`` with its output in ``log``; SystemExit naming the log if it fails."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT)
    if rc != 0:
        raise SystemExit(f"bench_nets.py: error: exit {rc} from {cmd[2] if cmd[1] == '-m' else cmd[1]}; see {log}")


def _summary_lines(log_text: str) -> list[dict[str, Any]]:
    """The ``{"summary": true, ...}`` JSON lines cea-evaluate printed."""
    out = []
    for line in log_text.splitlines():
        if line.startswith("{") and '"summary": true' in line:
            out.append(json.loads(line))
    return out


def classical_cell(name: str, case: NetCase, controller: str, min_phase: int, seeds: str, out: Path) -> None:
    """One classical controller at one minimum phase: ``result.json`` from cea-evaluate's summary."""
    cell = out / name / (controller if controller == "program" else f"{controller}-{min_phase}s")
    if (cell / "result.json").exists():
        return
    cmd = [sys.executable, "-m", "cea_app.evaluate", "--controller", controller, "--seeds", seeds, "--json"]
    if controller != "program":  # the task's own minimum phase too: the controller cannot go below it
        cmd += ["--controller-min-phase-s", str(min_phase), "--min-phase-s", str(min_phase)]
    else:  # as the signal was timed: not held to the preset's minimum phase (yellow + min green only)
        from sim_bridge.backends.sumo.config import SumoConfig

        cmd += ["--min-phase-s", str(SumoConfig.yellow_time + SumoConfig.min_green)]
    log = cell / "eval.log"
    log.unlink(missing_ok=True)
    _run(cmd + case.flags(), log)
    summary = _summary_lines(log.read_text())[-1]
    result = {"net": name, "controller": controller, "min_phase_s": min_phase if controller != "program" else None}
    _write(cell / "result.json", {**result, **summary})


def learner_cell(name: str, case: NetCase, algo: str, seed: int, steps: int, seeds: str, out: Path) -> None:
    """Train ``algo`` with the traffic preset (or SB3's DQN) and evaluate every checkpoint."""
    cell = out / name / algo / f"seed-{seed}"
    if (cell / "result.json").exists():
        return
    every = max(1, steps // 5)
    if algo == "sb3-dqn":
        peer = Path(__file__).with_name("bench_peer.py")
        cmd = [sys.executable, str(peer), "--steps", str(steps), "--seed", str(seed), "--out", str(cell)]
        cmd += ["--checkpoint-every", str(every), "--seeds", seeds]
        _run(cmd + case.flags(), cell.parent / f"seed-{seed}.log")
    else:
        done = _checkpoint_steps(cell)
        train = [sys.executable, "-m", "cea_app.train", "--final-eval", "0", "--no-progress"]
        if done is None:
            train += ["--preset", "traffic", "--algo", algo, "--seed", str(seed), "--run-dir", str(cell)]
            train += ["--steps", str(steps), "--checkpoint-every", str(every), "--keep-last", "10"] + case.flags()
        else:
            train += ["--resume", str(cell), "--steps", str(steps - done)]
        if done is None or done < steps:
            _run(train, cell.parent / f"seed-{seed}.log")
        evaluate = [sys.executable, "-m", "cea_app.evaluate", "--checkpoint", str(cell), "--seeds", seeds, "--json"]
        _run(evaluate + case.flags(), cell.parent / f"seed-{seed}.log")
    with (cell / "eval_curve.csv").open(newline="") as f:
        curve = list(csv.DictReader(f))
    result: dict[str, Any] = {"net": name, "controller": algo, "seed": seed, "steps": steps}
    result.update({k: _number(v) for k, v in curve[-1].items()})
    result["curve"] = [{"step": int(float(r["step"])), "trip_delay": float(r["trip_delay"])} for r in curve]
    metrics = cell / "metrics.csv"
    if metrics.exists():
        with metrics.open(newline="") as f:
            rows = list(csv.DictReader(f))
        result["training_episodes"] = len(rows)
        if rows and "switches_per_hour" in rows[0]:
            result["unswitched_training_episodes"] = sum(float(r["switches_per_hour"] or 0) == 0 for r in rows)
    _write(cell / "result.json", result)


def _checkpoint_steps(run: Path) -> int | None:
    """Steps of a run folder's newest checkpoint; None when it has none."""
    try:
        manifest = json.loads((run / "checkpoints" / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    steps = [int(c.get("steps", 0)) for c in manifest.get("checkpoints", {}).values()]
    return max(steps) if steps else None


def _number(v: str) -> Any:
    try:
        return float(v)
    except (TypeError, ValueError):
        return v


def _write(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)


def report(out: Path) -> str:
    """The Markdown table: per net, each controller's mean trip delay over the evaluation seeds
    (learners: mean over training seeds, min-max beside it; classical: at its best minimum phase),
    and the learners' ratio to max-pressure."""
    results = [json.loads(p.read_text()) for p in sorted(out.glob("*/*/**/result.json"))]
    if not results:
        return f"no result.json under {out}"
    learners = sorted({r["controller"] for r in results if "seed" in r})
    head = ["net", "program", "max-pressure", "longest-queue", *learners]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in NETS:
        rows = [r for r in results if r["net"] == name]
        if not rows:
            continue
        cells = [f"`{name}`"]
        best_mp = None
        for ctl in CLASSICAL:
            mine = [r for r in rows if r["controller"] == ctl]
            if not mine:
                cells.append("")
                continue
            best = min(mine, key=lambda r: r["trip_delay"])
            if ctl == "max-pressure":
                best_mp = best["trip_delay"]
            at = f" ({best['min_phase_s']:.0f} s)" if best.get("min_phase_s") else ""
            cells.append(f"{best['trip_delay']:.1f}{at}")
        for algo in learners:
            mine = [r for r in rows if r["controller"] == algo]
            if not mine:
                cells.append("")
                continue
            d = np.array([r["trip_delay"] for r in mine])
            ratio = f", {d.mean() / best_mp:.2f} ×" if best_mp else ""
            stuck = sum(int(r.get("unswitched_training_episodes", 0)) for r in mine)
            note = f", {stuck} unswitched episodes" if stuck else ""
            cells.append(f"{d.mean():.1f} ({d.min():.1f}-{d.max():.1f}; {len(d)} seeds{ratio}{note})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the missing cells (or print the report); 0 on success, 2 on bad arguments."""
    p = OneLineParser(prog="bench_nets.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--out", type=Path, required=True, help="the benchmark's folder (cells are kept and skipped)")
    p.add_argument("--nets", default=",".join(NETS), help=f"comma-separated, of {', '.join(NETS)}")
    p.add_argument("--learners", default="rdqn,rdqn-cea,sb3-dqn", help="algos of cea-train, and sb3-dqn")
    p.add_argument("--seeds", default="0,1,2", help="training seeds of the learners (default 0,1,2)")
    p.add_argument("--eval-seeds", default="10000-10002", help="evaluation seeds (default 10000-10002)")
    p.add_argument("--steps", type=int, default=20_000, help="training decisions per learner cell")
    p.add_argument("--min-phases", default="10,15,20", help="max-pressure / longest-queue minimum phases, s")
    p.add_argument("--no-classical", action="store_true", help="skip the classical controllers")
    p.add_argument("--report", action="store_true", help="print the table of what is there and stop")
    args = p.parse_args(argv)
    if args.report:
        print(report(args.out))
        return 0
    nets = [n for n in args.nets.split(",") if n]
    unknown = [n for n in nets if n not in NETS]
    if unknown:
        p.error(f"--nets {','.join(unknown)}: valid are {', '.join(NETS)}")
    if args.steps < 5:
        p.error(f"--steps must be >= 5, got {args.steps}")
    seeds = parse_seeds(args.seeds)
    eval_seeds = ",".join(str(s) for s in parse_seeds(args.eval_seeds))
    min_phases = [int(x) for x in args.min_phases.split(",") if x]
    for name in nets:
        case = NETS[name]
        if not args.no_classical:
            classical_cell(name, case, "program", 0, eval_seeds, args.out)
            for ctl in CLASSICAL[1:]:
                for mp in min_phases:
                    classical_cell(name, case, ctl, mp, eval_seeds, args.out)
        for algo in [a for a in args.learners.split(",") if a]:
            for seed in seeds:
                learner_cell(name, case, algo, seed, args.steps, eval_seeds, args.out)
                print(f"bench_nets.py: {name} {algo} seed {seed} done", flush=True)
    print(report(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
