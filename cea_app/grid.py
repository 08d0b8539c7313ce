"""Run an experiment grid (tasks x algorithms x seeds), each cell in its own process, resumably.

    cea-grid --out runs/grid                       # the paper's grid, 2 cells at a time
    cea-grid --out runs/grid --tasks pendulum --algos ddpg,sac --seeds 1-3 --steps 5000
    cea-grid --out runs/grid --grid my_grid.yaml --jobs 1 --direct
    cea-grid --out runs/grid-paper --preset paper  # the paper's experiment as its authors ran it

A grid is a list of entries ``{task, algos, seeds, steps, args}`` (``--grid`` FILE, YAML or JSON;
default: the paper's, :data:`PAPER_GRID`); ``--tasks``/``--algos``/``--seeds`` keep a part of it and
``--steps`` caps every cell. Cell ``OUT/<task>/<algo>/seed-<S>`` runs through the ROS stack
(``run_stack.py``, its own ``ROS_DOMAIN_ID``, a checkpoint every tenth of the run) or with
``--direct`` the plain loop (``train_direct.py``). A cell that finished is skipped; an interrupted
stack cell resumes from its newest checkpoint (a direct cell starts again). ``OUT/grid.json`` holds
every cell's state; ``--list`` prints it. Exit 0 when every cell is done, 1 if one failed, 130 on
Ctrl-C (run the same command again to go on).

The grid runs under one protocol: ours (the default: SUMO cells run the ``sumo-rl`` task preset)
or ``--preset NAME``, which every cell runs (``paper``: :data:`PAPER_PROTOCOL_GRID`, the tasks the
preset covers, the authors' run lengths). ``grid.json`` records it; a folder of another protocol is
refused.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from cea_app.cli import OneLineParser, parse_seeds
from cea_ros.core.algos import ALGOS, BOX_ALGOS, DISCRETE_ALGOS
from cea_ros.recording import write_json_atomic

TASKS = {"highway": "discrete", "sumo": "discrete", "cartpole": "discrete", "pendulum": "box", "lunar": "box"}
"""Tasks a grid may name, with their action kind."""
PAPER_GRID: list[dict[str, Any]] = [
    {
        "task": t,
        "algos": ["rdqn", "rdqn-per", "rdqn-cea", "rdqn-cea-per", "sac", "ppo", "mbpo"],
        "seeds": [42, 43, 44, 45],
    }
    for t in ("highway", "sumo")
] + [
    {"task": t, "algos": ["ddpg", "ddpg-per", "ddpg-cea", "ddpg-cea-per", "sac", "ppo"], "seeds": list(range(1, 8))}
    for t in ("pendulum", "lunar")
]
"""The paper's comparison (its algorithms per task and its seeds), 20 000 steps per cell: the
paper's step counts (SUMO 60 000, Highway 20 000, DDPG 300 episodes) or 20k, whichever is smaller."""
PAPER_STEPS = 20_000
PAPER_PROTOCOL_GRID: list[dict[str, Any]] = [
    {"task": "highway", "algos": ["rdqn", "rdqn-per", "rdqn-cea", "rdqn-cea-per"], "seeds": [42, 43, 44, 45]},
    {
        "task": "sumo",
        "algos": ["rdqn", "rdqn-per", "rdqn-cea", "rdqn-cea-per"],
        "seeds": [42, 43, 44, 45],
        "steps": 60_000,
    },
    {
        "task": "pendulum",
        "algos": ["ddpg", "ddpg-per", "ddpg-cea", "ddpg-cea-per"],
        "seeds": [1, 2, 3, 4, 5, 6, 7],
        "steps": 60_000,
    },
]
"""The cells that decide whether CEA reproduces, under ``--preset paper``: the authors' seeds and
run lengths (Highway 20 000 steps, SUMO 60 000, Pendulum 300 episodes of 200 steps). Their
highway_RDQN.py always uses prioritised replay, so it compares with rdqn-per and rdqn-cea-per.
Lunar lander's 300 episodes vary in length, and a cell runs a number of steps: it is left out
(``cea-train --env lunar --preset paper --episodes 300`` runs one)."""
DEFAULT_TASK_PRESET = {"sumo": "sumo-rl"}
"""The task preset a task's cells run under our protocol (the paper's task)."""
DONE, FAILED, QUEUED, RUNNING = "done", "failed", "queued", "running"


@dataclass
class Cell:
    """One run of the grid."""

    task: str
    algo: str
    seed: int
    steps: int
    args: list[str] = field(default_factory=list)
    state: str = QUEUED
    rc: int | None = None
    resumed_at: int = 0
    wall_s: float = 0.0

    @property
    def name(self) -> str:
        """``task/algo/seed-S``: the cell's folder under the grid's."""
        return f"{self.task}/{self.algo}/seed-{self.seed}"


def expand(grid: list[dict[str, Any]], steps_cap: int = 0) -> list[Cell]:
    """The cells of a grid, checked: ValueError naming the valid tasks or algorithms."""
    cells: list[Cell] = []
    for entry in grid:
        task = entry.get("task")
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; valid: {', '.join(TASKS)}")
        fits = DISCRETE_ALGOS if TASKS[task] == "discrete" else BOX_ALGOS
        for algo in entry.get("algos", []):
            if algo not in ALGOS:
                raise ValueError(f"unknown algo {algo!r}; valid: {', '.join(ALGOS)}")
            if algo not in fits:
                raise ValueError(f"{algo} cannot act on {task} ({TASKS[task]} actions); valid: {', '.join(fits)}")
        seeds = entry.get("seeds", [])
        if not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
            raise ValueError(f"{task}: seeds must be a non-empty list of integers >= 0, got {seeds!r}")
        steps = int(entry.get("steps", PAPER_STEPS))
        steps = min(steps, steps_cap) if steps_cap else steps
        cells += [Cell(task, a, s, steps, list(entry.get("args", []))) for a in entry["algos"] for s in seeds]
    if not cells:
        raise ValueError("the grid has no cell: give tasks with algos and seeds")
    return cells


def checkpoint_steps(run_dir: Path) -> int:
    """Steps in the newest usable checkpoint of a run folder (0 if none)."""
    from cea_ros.core.checkpoint import Envelope
    from cea_ros.recording import resume_point

    try:
        _, env, _, _ = resume_point(run_dir, Envelope.unpack)
    except ValueError:
        return 0
    return int(env.trainer.get("steps", 0))


def command(cell: Cell, run_dir: Path, direct: bool, protocol: str = "") -> list[str]:
    """The command line of a cell (a resume of its checkpoint where it has one) under ``protocol``
    (a task preset every cell runs; "" = ours)."""
    py = sys.executable
    base = ["--env", cell.task, "--algo", cell.algo, "--seed", str(cell.seed), *cell.args]
    # the cell's task preset (a resume takes it from the run's config.yaml)
    name = protocol or DEFAULT_TASK_PRESET.get(cell.task, "")
    preset = ["--preset", name] if name and not {"--preset", "--config"} & set(cell.args) else []
    if direct:
        return [
            py,
            "-m",
            "cea_app.train_direct",
            *base,
            *preset,
            "--steps",
            str(cell.steps),
            "--run-dir",
            str(run_dir),
        ]
    every = max(1, cell.steps // 10)
    stack = [py, "-m", "cea_app.train", *base, "--no-progress", "--checkpoint-every", str(every)]
    cell.resumed_at = checkpoint_steps(run_dir)
    if cell.resumed_at:
        return stack + ["--resume", str(run_dir), "--steps", str(max(1, cell.steps - cell.resumed_at))]
    return stack + [*preset, "--steps", str(cell.steps), "--run-dir", str(run_dir)]


def summary_steps(run_dir: Path) -> int:
    """Steps in a finished run's summary.json (0 if there is none)."""
    try:
        return int(json.loads((run_dir / "summary.json").read_text()).get("steps", 0))
    except (OSError, ValueError, TypeError, AttributeError):
        return 0


def progress(cell: Cell, run_dir: Path) -> int:
    """Steps recorded so far by a running cell (the last metrics.csv row's)."""
    try:
        lines = (run_dir / "metrics.csv").read_text().splitlines()
        return int(lines[-1].split(",")[1]) if len(lines) > 1 else cell.resumed_at
    except (OSError, ValueError, IndexError):
        return cell.resumed_at


class Grid:
    """Runs the cells ``jobs`` at a time and keeps ``OUT/grid.json`` up to date."""

    def __init__(
        self, cells: list[Cell], out: Path, jobs: int, direct: bool, domain_base: int, protocol: str = ""
    ) -> None:
        self.cells, self.out, self.jobs, self.direct, self.domain_base = cells, out, jobs, direct, domain_base
        self.protocol = protocol
        recorded = self._read_protocol()
        if recorded is not None and recorded != protocol:
            theirs = f"--preset {recorded}" if recorded else "our protocol"
            mine = f"--preset {protocol}" if protocol else "our protocol"
            raise ValueError(f"{out} holds cells run under {theirs}, not {mine}; give that grid another --out")
        known = self._read_states()
        for c in cells:
            before = known.get(c.name, {})
            if before.get("steps") == c.steps:  # the same cell in an earlier sitting: its record goes on
                c.rc, c.wall_s, c.resumed_at = (
                    before.get("rc"),
                    float(before.get("wall_s", 0.0)),
                    before.get("resumed_at", 0),
                )
            if before.get("state") == DONE and before.get("steps") == c.steps or summary_steps(out / c.name) >= c.steps:
                c.state = DONE
        self.running: dict[str, tuple[Cell, subprocess.Popen[bytes], int, float]] = {}
        self.stopping = False
        self._signalled: set[str] = set()

    def _read_protocol(self) -> str | None:
        """The protocol ``grid.json`` records ("" = ours; a grid.json older than the record: ours),
        None when there is no grid.json."""
        try:
            doc = json.loads((self.out / "grid.json").read_text())
        except (OSError, ValueError):
            return None
        return str(doc.get("protocol", "")) if isinstance(doc, dict) else None

    def _read_states(self) -> dict[str, dict[str, Any]]:
        try:
            return {c["name"]: c for c in json.loads((self.out / "grid.json").read_text())["cells"]}
        except (OSError, ValueError, KeyError, TypeError):
            return {}

    def save(self) -> None:
        """Write every cell's state to ``OUT/grid.json``, keeping (as they are in the file now) the
        cells other sittings asked for."""
        mine = {c.name for c in self.cells}
        others = [row for name, row in self._read_states().items() if name not in mine]
        rows = others + [{"name": c.name, **asdict(c)} for c in self.cells]
        write_json_atomic(self.out / "grid.json", {"direct": self.direct, "protocol": self.protocol, "cells": rows})

    def _start(self, cell: Cell) -> None:
        run_dir = self.out / cell.name
        run_dir.mkdir(parents=True, exist_ok=True)
        slot = next(i for i in range(self.jobs) if i not in {s for _, _, s, _ in self.running.values()})
        env = {**os.environ, "ROS_DOMAIN_ID": str(self.domain_base + slot), "OMP_NUM_THREADS": "1"}
        env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        cmd = command(cell, run_dir, self.direct, self.protocol)
        if cell.resumed_at >= cell.steps:  # stopped after its last checkpoint: nothing left to run
            cell.state = DONE
            return
        log = (run_dir / "cell.log").open("ab")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        log.close()
        cell.state, cell.rc = RUNNING, None
        self.running[cell.name] = (cell, proc, slot, time.monotonic())

    def _reap(self) -> None:
        for name, (cell, proc, _, t0) in list(self.running.items()):
            rc = proc.poll()
            if rc is None:
                continue
            del self.running[name]
            cell.rc, cell.wall_s = rc, cell.wall_s + time.monotonic() - t0
            complete = rc == 0 and summary_steps(self.out / cell.name) >= cell.steps
            cell.state = DONE if complete else (QUEUED if self.stopping else FAILED)

    def status(self) -> str:
        """One line: cells done / failed / running (with their steps) / queued."""
        count = {s: sum(c.state == s for c in self.cells) for s in (DONE, FAILED, QUEUED)}
        runs = ", ".join(f"{c.name} {progress(c, self.out / c.name)}/{c.steps}" for c, _, _, _ in self.running.values())
        return (
            f"grid: {count[DONE]}/{len(self.cells)} done, {count[FAILED]} failed, {len(self.running)} running"
            + (f" ({runs})" if runs else "")
            + f", {count[QUEUED]} queued"
        )

    def run(self, poll_s: float = 1.0, report_s: float = 30.0) -> int:
        """Run until every cell is done or failed (or a signal stops the grid)."""

        def stop(signum: int, frame: Any) -> None:
            self.stopping = True

        old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
        last = 0.0
        try:
            while True:
                self._reap()
                if not self.stopping:
                    for cell in [c for c in self.cells if c.state == QUEUED][: self.jobs - len(self.running)]:
                        self._start(cell)
                self.save()
                if time.monotonic() - last >= report_s:
                    print(self.status(), flush=True)
                    last = time.monotonic()
                if not self.running and (self.stopping or not any(c.state == QUEUED for c in self.cells)):
                    break
                if self.stopping:
                    for name, (_, proc, _, _) in self.running.items():
                        if name not in self._signalled:  # once: each stack cell checkpoints and exits
                            proc.send_signal(signal.SIGINT)
                            self._signalled.add(name)
                time.sleep(poll_s)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        self.save()
        print(self.status(), flush=True)
        if self.stopping:
            print("cea-grid: interrupted; run the same command again to go on", file=sys.stderr)
            return 130
        failed = [c.name for c in self.cells if c.state == FAILED]
        if failed:
            print(f"cea-grid: {len(failed)} cell(s) failed (see their cell.log): {', '.join(failed)}", file=sys.stderr)
            return 1
        return 0


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = OneLineParser(prog="cea-grid", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--out", required=True, help="the grid's folder (cells in OUT/<task>/<algo>/seed-<S>)")
    p.add_argument("--grid", default="", help="a YAML or JSON list of {task, algos, seeds, steps, args}")
    p.add_argument("--tasks", default="", help=f"keep these tasks (comma-separated; valid: {', '.join(TASKS)})")
    p.add_argument("--algos", default="", help=f"keep these algos (valid: {', '.join(ALGOS)})")
    p.add_argument("--seeds", default="", help="keep these seeds (1-7, 42,43)")
    p.add_argument("--steps", type=int, default=0, help="cap every cell's steps (0: the grid's)")
    p.add_argument("--jobs", "-j", type=int, default=2, help="cells at a time (default 2)")
    p.add_argument("--direct", action="store_true", help="the plain loop instead of the ROS stack")
    p.add_argument("--domain-base", type=int, default=60, help="ROS_DOMAIN_ID of the first slot (default 60)")
    p.add_argument("--list", action="store_true", help="print the cells and their states, run nothing")
    p.add_argument(
        "--preset",
        default="",
        metavar="NAME",
        help="run every cell under this task preset (paper: the authors' experiment; default: our protocol)",
    )
    return p


def select(args: argparse.Namespace) -> list[Cell]:
    """The cells the flags ask for (ValueError with the valid values when a name is wrong)."""
    if args.grid:
        import yaml

        grid = yaml.safe_load(Path(args.grid).read_text())
        if not isinstance(grid, list):
            raise ValueError(f"{args.grid} must hold a list of {{task, algos, seeds, steps, args}}")
    elif args.preset == "paper":
        grid = PAPER_PROTOCOL_GRID
    else:
        grid = PAPER_GRID
    if args.preset:
        from cea_app.presets import preset_envs

        covered = preset_envs(args.preset)
        asked = set(args.tasks.split(",")) if args.tasks else {str(e.get("task")) for e in grid}
        outside = sorted(asked - set(covered))
        if outside:
            raise ValueError(f"--preset {args.preset} covers {', '.join(covered)}, not {', '.join(map(str, outside))}")
    if args.tasks:
        wanted = args.tasks.split(",")
        bad = [t for t in wanted if t not in TASKS]
        if bad:
            raise ValueError(f"unknown task {bad[0]!r}; valid: {', '.join(TASKS)}")
        grid = [e for e in grid if e.get("task") in wanted]
    if args.algos:
        wanted = args.algos.split(",")
        bad = [a for a in wanted if a not in ALGOS]
        if bad:
            raise ValueError(f"unknown algo {bad[0]!r}; valid: {', '.join(ALGOS)}")
        grid = [{**e, "algos": [a for a in e.get("algos", []) if a in wanted]} for e in grid]
    if args.seeds:
        keep = set(parse_seeds(args.seeds))
        grid = [{**e, "seeds": [s for s in e.get("seeds", []) if s in keep]} for e in grid]
    grid = [e for e in grid if e.get("algos") and e.get("seeds")]
    return expand(grid, args.steps)


def check_sta_files(cells: list[Cell], protocol: str) -> None:
    """ValueError, one line with the command that makes it, when a cell's pre-trained STA is missing."""
    if not protocol:
        return
    from cea_app.presets import check_sta_file, hyperparameters

    for c in cells:
        check_sta_file(c.task, c.algo, hyperparameters(c.algo, protocol, c.task), protocol)


def main(argv: list[str] | None = None) -> int:
    """Run (or ``--list``) the grid."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.jobs < 1 or args.steps < 0:
        p.error("--jobs must be >= 1 and --steps >= 0")
    try:
        cells = select(args)
    except (ValueError, OSError) as exc:
        p.error(str(exc))
    out = Path(args.out).resolve()
    try:
        grid = Grid(cells, out, args.jobs, args.direct, args.domain_base, args.preset)
        if not args.list:
            check_sta_files(cells, args.preset)
    except ValueError as exc:
        p.error(str(exc))
    if args.list:
        for c in grid.cells:
            print(f"{c.name:40s} {c.steps:>7d} steps  {c.state}")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    return grid.run()


if __name__ == "__main__":
    raise SystemExit(main())
