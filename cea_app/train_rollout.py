"""Fit the ``rollout`` signal controller to SUMO rollouts (approximate policy iteration).

    cea-train-rollout --out runs/rollout-s0 --seed 0 --jobs 2 --observation traffic \
        --action-mask --reward halting --demand-per-episode --min-phase-s 20 --detection-m 300
    cea-evaluate --checkpoint runs/rollout-s0 --observation traffic --action-mask \
        --reward halting --demand-per-episode --min-phase-s 20 --detection-m 300

Each round drives training episodes (demand seeds ``--seeds``, split evenly over ``--rounds``; none
of them an evaluation seed). At every decision where all phases are feasible, the backend runs each
phase in a forked copy of the simulation and longest-queue after it for ``--horizon`` decisions, and
returns the vehicle-seconds halted on the incoming lanes (``SumoBackend.rollout_costs``); the state
and those costs are one labelled row. The episode then goes on with the least-cost phase (share
``--p-plan``), a random phase (``--p-random``), or, from the second round on, the controller fitted
so far (the rest), so that later rounds label the states the controller itself reaches. After each
round the controller is fitted afresh on every row so far and written as
``checkpoints/step-<rows>.ckpt``, which ``evaluate.py`` and the agent node (``run_stack.py --live``)
read like any checkpoint.

With ``--continuation policy`` the rollouts of later rounds go on with the controller fitted in the
round before instead of longest-queue, and each such round is fitted on its own rows: one step of
policy iteration over the last. ``--start-from CKPT`` gives the first round such a controller.
``--rollout-cost delay`` counts the time lost against the speed limit (what trip delay measures)
instead of the vehicle-seconds halted.

Rows are kept per episode in ``labels/seed-<S>.jsonl`` (written whole, then renamed): an interrupted
run started again with the same arguments labels only the episodes it lacks. ``summary.json`` holds
each round's fit figures. Bad arguments: one line, exit 2.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cea_app.cli import (
    OneLineParser,
    add_rollout_args,
    add_sumo_args,
    continuation_min_phase_s,
    flag_options,
    parse_seeds,
    parse_set,
    sumo_backend_options,
)

DEFAULT_SEEDS = "30000-30023"
"""Training demand seeds: apart from the evaluation seeds (10000-10004), the fidelity probes'
(20000+) and the seeds a training run gives its episodes (its seed + k)."""


def label_episode(job: dict[str, Any]) -> dict[str, Any]:
    """One training episode with a rollout label at every decision where all phases are feasible;
    runs in a worker process of its own. Writes ``labels/seed-<S>.jsonl`` and returns its figures."""
    import torch

    from cea_ros.core.checkpoint import Envelope
    from cea_ros.core.factory import build_agent
    from cea_ros.core.rollout_q import RolloutQAgent
    from cea_ros.nodes.convert import space_from_spec
    from sim_bridge.backends import make_backend
    from sim_bridge.backends.sumo import SumoBackend

    torch.set_num_threads(1)
    seed = int(job["seed"])
    backend = make_backend("sumo", job["options"])
    assert isinstance(backend, SumoBackend)
    try:
        spec = backend.spec
        space = space_from_spec(spec)
        policy: RolloutQAgent | None = None
        if job["policy"]:
            state = Envelope.unpack(job["policy"])
            built = build_agent("rollout", space, 0, job["config"])
            assert isinstance(built, RolloutQAgent)
            built.load_state_dict(state.agent)
            policy = built
        network = policy.continuation() if policy is not None and job["continuation"] == "policy" else None
        rng = np.random.default_rng([int(job["explore_seed"]), seed])
        n = spec.action_n
        rows: list[str] = []
        t0 = time.monotonic()
        obs = backend.reset(seed)
        done, metrics, step = False, {}, 0
        while not done:
            current = int(np.argmax(obs[:n]))
            if space.feasible(obs).all():
                costs = backend.rollout_costs(
                    np.arange(n), job["horizon"], job["min_phase_s"], network, job["rollout_cost"]
                )
                u = rng.random()
                if u < job["p_plan"] or policy is None and u >= job["p_plan"] + job["p_random"]:
                    best = int(np.argmin(costs))
                    action = current if costs[current] <= costs[best] else best
                elif u < job["p_plan"] + job["p_random"]:
                    action = int(rng.integers(n))
                else:
                    assert policy is not None
                    action = int(policy.act(obs, explore=False)[0])
                rows.append(json.dumps({"step": step, "obs": obs.tolist(), "costs": costs, "action": action}))
            else:
                action = current
            r = backend.step(np.array([float(action)]))
            step += 1
            obs, done, metrics = r.observation, r.terminated or r.truncated, r.metrics
    finally:
        backend.close()
    out = Path(job["labels"]) / f"seed-{seed}.jsonl"
    tmp = out.with_suffix(".tmp")
    tmp.write_text("".join(line + "\n" for line in rows))
    os.replace(tmp, out)
    return {
        "seed": seed,
        "rows": len(rows),
        "wall_s": round(time.monotonic() - t0, 1),
        "arrived": metrics.get("arrived_total", 0.0),
        "trip_delay": metrics.get("trip_delay", float("nan")),
    }


def read_rows(files: list[Path], obs_size: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The states and rollout costs of label files; ValueError naming a file of another task."""
    obs, costs = [], []
    for f in files:
        for i, line in enumerate(f.read_text().splitlines()):
            row = json.loads(line)
            if len(row["obs"]) != obs_size or len(row["costs"]) != n:
                raise ValueError(f"{f}:{i + 1} is of another task (obs {len(row['obs'])}, actions {len(row['costs'])})")
            obs.append(row["obs"])
            costs.append(row["costs"])
    return np.asarray(obs, dtype=np.float64), np.asarray(costs, dtype=np.float64)


def build_parser() -> OneLineParser:
    """The command line."""
    p = OneLineParser(prog="cea-train-rollout", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--out", required=True, help="run folder (labels/, checkpoints/, summary.json)")
    p.add_argument(
        "--seeds", default=DEFAULT_SEEDS, help=f"training demand seeds, A-B, a,b,c or both (default {DEFAULT_SEEDS})"
    )
    p.add_argument("--rounds", type=int, default=2, help="label-and-fit rounds (default 2)")
    p.add_argument("--horizon", type=int, default=48, help="decisions per rollout (default 48: 240 s at 5 s)")
    p.add_argument(
        "--p-plan",
        type=float,
        default=0.3,
        help="from the second round: share of labelled decisions that take the least-cost phase "
        "(default 0.3; the first round takes it wherever it does not explore)",
    )
    p.add_argument(
        "--continuation",
        choices=("longest-queue", "policy"),
        default="longest-queue",
        help="what the rollouts go on with after their first decision: longest-queue, or from the "
        "second round on (from the first with --start-from) the controller fitted before, each such "
        "round then fitted on its own rows (policy iteration); default longest-queue",
    )
    p.add_argument(
        "--start-from",
        metavar="CKPT",
        help="a rollout checkpoint of this task that acts as the controller fitted before the first "
        "round: the first round then mixes as later rounds do and, with --continuation policy, "
        "continues its rollouts with it",
    )
    p.add_argument("--p-random", type=float, default=0.2, help="share that take a random phase (default 0.2)")
    p.add_argument("--jobs", type=int, default=1, help="episodes labelled at once, each in its own process (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the exploration and of the fit (default 0)")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="a RolloutQConfig field (repeatable)"
    )
    add_rollout_args(p)
    add_sumo_args(p)
    return p


def run_task(args: argparse.Namespace) -> dict[str, Any]:
    """The SUMO options of the run: those its ``--out`` folder was labelled with (``task.json``)
    when nothing on the command line names a task, else the preset's, ``--config``'s and the flags'."""
    task_file = Path(args.out) / "task.json"
    if task_file.is_file() and not (args.preset or args.config or flag_options(args)):
        return dict(json.loads(task_file.read_text())["options"])
    return sumo_backend_options(args)


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 1 when no row was labelled, 2 on bad arguments."""
    args = build_parser().parse_args(argv)

    def fail(message: str) -> int:
        print(f"cea-train-rollout: error: {message}", file=sys.stderr)
        return 2

    try:
        seeds = parse_seeds(args.seeds)
        overrides = parse_set(args.set)
        options = run_task(args)
        min_phase_s = continuation_min_phase_s(args, options)
    except ValueError as exc:
        return fail(str(exc))
    if args.rounds < 1 or args.rounds > len(seeds):
        return fail(f"--rounds must lie in [1, {len(seeds)}] (one seed per round at least), got {args.rounds}")
    if args.horizon < 1 or args.jobs < 1:
        return fail("--horizon and --jobs must be >= 1")
    if not (0 <= args.p_plan and 0 <= args.p_random and args.p_plan + args.p_random <= 1):
        return fail("--p-plan and --p-random must be >= 0 with a sum <= 1")
    if not options.get("use_libsumo", True):
        return fail("rollouts fork the simulation in-process: they need libsumo (drop --traci)")
    import torch

    from cea_ros.core.checkpoint import Envelope
    from cea_ros.core.factory import build_agent
    from cea_ros.core.rollout_q import RolloutQAgent
    from cea_ros.nodes.convert import space_from_spec
    from msgs_py.spec import EnvSpec
    from sim_bridge.backends import make_backend

    try:
        probe = make_backend("sumo", options)
    except ValueError as exc:
        return fail(str(exc))
    spec = probe.spec
    probe.close()
    space = space_from_spec(spec)
    try:
        agent = build_agent("rollout", space, args.seed, overrides)
    except ValueError as exc:
        return fail(str(exc))
    assert isinstance(agent, RolloutQAgent)
    if not space.action_mask:
        return fail("the controller needs the phases' feasibility in the observation: add --action-mask")
    run = Path(args.out)
    labels = run / "labels"
    labels.mkdir(parents=True, exist_ok=True)
    (run / "checkpoints").mkdir(exist_ok=True)
    task: dict[str, Any] = {
        "obs_labels": list(spec.obs_labels),
        "horizon": args.horizon,
        "min_phase_s": min_phase_s,
        "options": options,
    }
    # written only where not the default, so that folders labelled before these flags still match
    if args.rollout_cost != "halted":
        task["rollout_cost"] = args.rollout_cost
    if args.continuation != "longest-queue":
        task["continuation"] = args.continuation
    policy_bytes = b""
    if args.start_from:
        try:
            policy_bytes = Path(args.start_from).read_bytes()
            start = Envelope.unpack(policy_bytes)
        except (OSError, ValueError) as exc:
            return fail(f"--start-from {args.start_from}: {exc}")
        if start.algo != "rollout" or EnvSpec.from_json(start.spec_json).obs_labels != spec.obs_labels:
            return fail(f"--start-from {args.start_from} is not a rollout checkpoint of this task")
        task["start_from"] = str(Path(args.start_from).resolve())
    task_file = run / "task.json"
    if task_file.exists() and json.loads(task_file.read_text()) != json.loads(json.dumps(task)):
        return fail(f"{run} holds labels of another task or horizon ({task_file}); give a new --out")
    task_file.write_text(json.dumps(task, indent=1))
    torch.set_num_threads(1)
    per_round = np.array_split(np.asarray(seeds), args.rounds)
    summary: dict[str, Any] = {"rounds": [], "seeds": seeds, "horizon": args.horizon}
    ctx = multiprocessing.get_context("spawn")  # each job starts its own SUMO zygote
    for k, round_seeds in enumerate(per_round):
        todo = [int(s) for s in round_seeds if not (labels / f"seed-{int(s)}.jsonl").exists()]
        base = {
            "options": options,
            "labels": str(labels),
            "horizon": args.horizon,
            "min_phase_s": min_phase_s,
            "rollout_cost": args.rollout_cost,
            "continuation": args.continuation,
            "p_plan": args.p_plan if policy_bytes else 1.0 - args.p_random,
            "p_random": args.p_random,
            "explore_seed": args.seed,
            "policy": policy_bytes,
            "config": overrides,
        }
        t0 = time.monotonic()
        jobs = [{**base, "seed": s} for s in todo]
        if args.jobs > 1 and len(jobs) > 1:
            with ctx.Pool(min(args.jobs, len(jobs))) as pool:
                done = pool.map(label_episode, jobs, chunksize=1)
        else:
            done = [label_episode(j) for j in jobs]
        for d in done:
            print(json.dumps({"round": k, **d}), flush=True)
        files = sorted(labels.glob("seed-*.jsonl"), key=lambda f: int(f.stem.split("-")[1]))
        # policy iteration fits each round on its own rows (the value of the controller before);
        # with longest-queue's one continuation every row so far estimates the same thing
        pooled = per_round[k : k + 1] if args.continuation == "policy" and policy_bytes else per_round[: k + 1]
        files = [f for f in files if int(f.stem.split("-")[1]) in {int(s) for r in pooled for s in r}]
        obs, costs = read_rows(files, spec.obs_size, spec.action_n)
        if len(obs) == 0:
            print("cea-train-rollout: no decision was labelled (no state with every phase feasible)", file=sys.stderr)
            return 1
        fit = agent.fit(obs, costs)
        envelope = Envelope(
            algo="rollout", spec_json=spec.to_json(), agent=agent.state_dict(), trainer={"steps": len(obs)}
        )
        path = run / "checkpoints" / f"step-{len(obs):09d}.ckpt"
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(envelope.pack())
        os.replace(tmp, path)
        policy_bytes = envelope.pack()
        entry = {
            "round": k,
            "rows": len(obs),
            "episodes": len(files),
            "label_wall_s": round(time.monotonic() - t0, 1),
            **fit,
        }
        summary["rounds"].append(entry)
        print(json.dumps(entry), flush=True)
        (run / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"cea-train-rollout: {summary['rounds'][-1]['rows']} labelled states, checkpoint {path}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
