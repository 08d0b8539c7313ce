"""Evaluate signal controllers greedily on fixed demand seeds, read the way a traffic engineer would.

    cea-evaluate --controller max-pressure --json
    cea-evaluate --checkpoint runs/rdqn-s0 --observation traffic --action-mask --json
    cea-evaluate --lookahead 48 --action-mask --min-phase-s 20 --demand-per-episode
    cea-evaluate --preset traffic --policy examples/sb3_policy.py:make --policy-arg sb3.pt   # your own

Each controller (a classical one, a checkpoint file, every ``checkpoints/step-*.ckpt`` of a run
folder, a policy of your own (``--policy``: SB3's, RLlib's, any callable), or the clairvoyant
``--lookahead`` reference, which plans on forked copies of the simulation and is not deployable)
drives the SUMO backend in a plain loop (no ROS; in lockstep the stack gives the same actions) for
one episode per evaluation seed: the same demand and SUMO seed for every controller,
so any two are compared on identical traffic. Learning agents act greedily (no exploration, no
learning). Per episode: ``trip_delay`` (s), ``mean_waiting_time`` (s, per-step mean),
``arrived_total`` / ``departed_total``, ``switches_per_hour``, ``mean_green_s`` and ``longest_green_s``; then the mean
over the seeds. For a run folder, ``eval_curve.csv`` (one row per checkpoint) is written into it
and ``best-delay.ckpt`` is a copy of the checkpoint with the lowest mean trip delay.
Bad arguments, a checkpoint whose observation differs from the backend's: one line, exit 2.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import shutil
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cea_app.cli import (
    OneLineParser,
    add_rollout_args,
    add_sumo_args,
    continuation_min_phase_s,
    parse_seeds,
    sumo_backend_options,
    take_task_from,
)
from cea_ros.core.controllers import CONTROLLER_NAMES, DEFAULT_MIN_PHASE_S
from cea_ros.episode_recorder import held_one_green

EVAL_SEEDS = tuple(range(10_000, 10_005))
"""Evaluation demand seeds: training runs seed episode k with ``seed + k`` for small seeds, so
these are never trained on (with ``--demand-per-episode`` each seed is also its own demand)."""

SUMMARY_KEYS = (
    "trip_delay",
    "mean_waiting_time",
    "arrived_total",
    "departed_total",
    "switches_per_hour",
    "mean_green_s",
    "longest_green_s",
    "return",
)
"""Per-episode figures, averaged over the seeds in the summary row."""


def traffic_summary(phases: Sequence[int], seconds: float, yellow_s: float) -> dict[str, float]:
    """Switches per hour and mean green time of an episode from the phase shown after each decision.

    ``phases[0]`` is the phase at the episode start; a change between consecutive entries is one
    switch (with ``yellow_s`` of yellow). Mean green = green seconds / green intervals."""
    p = np.asarray(phases, dtype=np.int64)
    switches = int((p[1:] != p[:-1]).sum()) if len(p) > 1 else 0
    green = max(0.0, seconds - switches * yellow_s)
    return {
        "switches_per_hour": switches * 3600.0 / seconds if seconds > 0 else 0.0,
        "mean_green_s": green / (switches + 1),
    }


def run_episode(backend: Any, act: Callable[[np.ndarray], np.ndarray], seed: int) -> dict[str, float]:
    """One greedy episode seeded ``seed``; returns the figures of :data:`SUMMARY_KEYS`."""
    spec = backend.spec
    n = spec.action_n
    obs = backend.reset(seed)
    phases = [int(np.argmax(obs[:n]))]
    ret, steps, wait_sum, done = 0.0, 0, 0.0, False
    metrics: dict[str, float] = {}
    while not done:
        r = backend.step(act(obs))
        obs, done = r.observation, r.terminated or r.truncated
        ret += r.reward
        steps += 1
        metrics = r.metrics
        wait_sum += metrics.get("mean_waiting_time", 0.0)
        phases.append(int(np.asarray(r.executed_action).reshape(-1)[0]))
    out = {
        "trip_delay": metrics["trip_delay"],
        "mean_waiting_time": wait_sum / max(1, steps),
        "arrived_total": metrics["arrived_total"],
        "departed_total": metrics["departed_total"],
        "return": ret,
    }
    out.update(traffic_summary(phases, steps * spec.decision_period_s, float(spec.extra.get("yellow_s", 2))))
    for key in ("switches_per_hour", "longest_green_s"):  # the backend's own count where it keeps one
        out[key] = float(metrics.get(key, out.get(key, float("nan"))))
    return out


def load_policy(target: str, spec: Any, arg: str = "") -> Callable[[np.ndarray], np.ndarray]:
    """A policy of the user's own: ``FILE.py:NAME`` or ``MODULE:NAME`` names a factory, called as
    ``NAME(spec, arg)`` with the task's :class:`~msgs_py.spec.EnvSpec`, that returns a callable from an
    observation (float64 vector) to an action (an index, or a box vector). ValueError, one line, for
    a target that cannot be loaded or a factory that does not return a callable."""
    import importlib
    import importlib.util

    where, _, name = target.rpartition(":")
    if not where or not name:
        raise ValueError(f"--policy {target}: want FILE.py:NAME or MODULE:NAME (NAME(spec, arg) returns the policy)")
    try:
        if where.endswith(".py"):
            spec_ = importlib.util.spec_from_file_location(Path(where).stem, where)
            if spec_ is None or spec_.loader is None or not Path(where).is_file():
                raise ValueError(f"--policy {target}: no such file {where}")
            module = importlib.util.module_from_spec(spec_)
            spec_.loader.exec_module(module)
        else:
            module = importlib.import_module(where)
        factory = getattr(module, name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"--policy {target}: {type(exc).__name__}: {exc}") from None
    try:
        policy = factory(spec, arg)
    except Exception as exc:  # the user's code: its own words, in one line
        raise ValueError(f"--policy {target}: {name}(spec, arg) failed: {type(exc).__name__}: {exc}") from None
    if not callable(policy):
        raise ValueError(f"--policy {target}: {name}(spec, arg) returned {type(policy).__name__}, not a callable")
    discrete = spec.action_kind == "discrete"

    def act(obs: np.ndarray) -> np.ndarray:
        a = np.asarray(policy(obs), dtype=np.float64).reshape(-1)
        return np.array([float(int(a[0]))]) if discrete else a

    return act


def load_checkpoint_policy(path: Path, spec: Any) -> Callable[[np.ndarray], np.ndarray]:
    """The greedy policy of a checkpoint file; ValueError if it was trained on another observation."""
    agent = load_checkpoint_agent(path, spec)
    return lambda obs: agent.act(obs, explore=False)


def load_checkpoint_agent(path: Path, spec: Any) -> Any:
    """The agent of a checkpoint file, restored whole (buffer and CEA augmenter included);
    ValueError if it was trained on another observation."""
    from cea_ros.core.checkpoint import Envelope
    from cea_ros.core.factory import build_agent
    from cea_ros.nodes.agent_config import detector_mismatch
    from cea_ros.nodes.convert import space_from_spec
    from msgs_py.spec import EnvSpec

    state = Envelope.unpack(path.read_bytes())
    theirs = EnvSpec.from_json(state.spec_json)
    if theirs.obs_labels != spec.obs_labels or theirs.action_mask != spec.action_mask:
        raise ValueError(
            f"{path} was trained on a {theirs.obs_size}-component observation "
            f"({theirs.extra.get('observation', 'default')}, mask {bool(theirs.action_mask)}) and the backend "
            f"gives {spec.obs_size} ({spec.extra.get('observation', 'default')}, mask {bool(spec.action_mask)}); "
            "pass the training run's --observation/--action-mask/--net flags"
        )
    why = detector_mismatch(theirs, spec)  # same labels, other lanes behind them
    if why:
        raise ValueError(f"{path}: {why}")
    agent_state = state.agent
    overrides = {k: v for k, v in agent_state["config"].items() if k != "per"}
    if agent_state.get("augmenter") is not None:  # the STA comes from the checkpoint, not its file
        overrides["cea"] = {**agent_state["augmenter"]["config"], "sta_file": ""}
    shared = agent_state.get("shared")
    if shared:  # one learner of --bridges N (the same task on each): this entity's view of it
        from cea_ros.core.shared import SharedLearner, padded_space

        spaces = {ns: space_from_spec(spec) for ns in shared["entities"]}
        learner = SharedLearner(build_agent(state.algo, padded_space(spaces), 0, overrides), spaces)
        view = learner.view(shared["entity"])
        view.load_state_dict(agent_state)
        return view
    agent = build_agent(state.algo, space_from_spec(spec), 0, overrides)
    agent.load_state_dict(agent_state)
    return agent


def checkpoints_of(target: Path) -> list[Path]:
    """A checkpoint file, or a run folder's step checkpoints in step order."""
    if target.is_file():
        return [target]
    files = sorted((target / "checkpoints").glob("step-*.ckpt"), key=lambda p: int(re.sub(r"\D", "", p.stem) or 0))
    if not files:
        raise ValueError(f"no checkpoint file or {target}/checkpoints/step-*.ckpt found")
    return files


def summarise(name: str, rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Mean (and min/max of the trip delay) over the seeds."""
    out: dict[str, Any] = {"controller": name, "episodes": len(rows)}
    for k in SUMMARY_KEYS:
        out[k] = float(np.mean([r[k] for r in rows]))
    delays = [r["trip_delay"] for r in rows]
    out["trip_delay_min"], out["trip_delay_max"] = float(min(delays)), float(max(delays))
    return out


def evaluate_run_beside_program(run_dir: Path, options: dict[str, Any], seeds: Sequence[int]) -> list[dict[str, Any]]:
    """Greedy evaluation of a run's newest step checkpoint, the signal's own program and
    max-pressure on the same ``seeds``: their summaries (see :func:`summarise`), the checkpoint's
    first. ``options``: the run's SumoOptions overrides (the program runs as timed: without
    ``min_phase`` or the safety layer; max-pressure keeps a phase the task's minimum, else 20 s)."""
    import torch

    from cea_ros.core.controllers import build_controller
    from cea_ros.nodes.convert import space_from_spec
    from sim_bridge.backends import make_backend

    torch.set_num_threads(1)
    newest = checkpoints_of(run_dir)[-1]

    def run(
        name: str, opts: dict[str, Any], policy: Callable[[Any], Callable[[np.ndarray], np.ndarray]]
    ) -> dict[str, Any]:
        backend = make_backend("sumo", opts)
        try:
            act = policy(backend.spec)
            return summarise(name, [run_episode(backend, act, seed) for seed in seeds])
        finally:
            backend.close()

    def classical(name: str, min_phase_s: float) -> Callable[[Any], Callable[[np.ndarray], np.ndarray]]:
        def policy(spec: Any) -> Callable[[np.ndarray], np.ndarray]:
            agent = build_controller(name, space_from_spec(spec), 0, min_phase_s=min_phase_s)
            return lambda o: agent.act(o, explore=False)

        return policy

    # the program runs as the signal was timed: without the learner's minimum phase
    as_timed = {k: v for k, v in options.items() if k not in ("min_phase", "max_green_s", "max_red_s")}
    return [
        run(
            f"learned ({newest.name})",
            {**options, "controller_obs": False},
            lambda spec: load_checkpoint_policy(newest, spec),
        ),
        run("program", {**as_timed, "controller_obs": True}, classical("program", DEFAULT_MIN_PHASE_S)),
        run(
            "max-pressure",
            {**options, "controller_obs": True},
            classical("max-pressure", float(options.get("min_phase") or DEFAULT_MIN_PHASE_S)),
        ),
    ]


def lookahead_policy(
    backend: Any,
    horizon: int,
    min_phase_s: float,
    continuation: dict[str, Any] | None = None,
    cost: str = "halted",
    depth: int = 1,
) -> Callable[[np.ndarray], np.ndarray]:
    """The clairvoyant reference of ``--lookahead``: where every phase is feasible, the phase of
    least rollout ``cost`` (``SumoBackend.rollout_costs``, its longest-queue continuation keeping a
    phase ``min_phase_s``, or the network ``continuation``; a search ``depth`` choices deep; the
    current one on ties), else hold."""
    from cea_ros.nodes.convert import space_from_spec

    space = space_from_spec(backend.spec)
    n = space.action_n

    def act(obs: np.ndarray) -> np.ndarray:
        current = int(np.argmax(obs[:n]))
        if not space.feasible(obs).all():
            return np.array([float(current)])
        costs = backend.rollout_costs(np.arange(n), horizon, min_phase_s, continuation, cost, depth)
        best = int(np.argmin(costs))
        return np.array([float(current if costs[current] <= costs[best] else best)])

    return act


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = OneLineParser(prog="cea-evaluate", description=__doc__.splitlines()[0] if __doc__ else None)
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--controller", choices=CONTROLLER_NAMES, help="a classical controller")
    who.add_argument("--checkpoint", help="a checkpoint file, or a run folder (every step checkpoint)")
    who.add_argument(
        "--policy",
        metavar="FILE.py:NAME",
        help="a policy of your own: NAME(spec, arg) returns a callable from an observation to an action "
        "(FILE.py or MODULE; an SB3 policy: examples/sb3_policy.py:make)",
    )
    who.add_argument(
        "--lookahead",
        type=int,
        metavar="H",
        help="the clairvoyant reference: at each decision where every phase is feasible, the phase "
        "whose rollout of H decisions (then longest-queue, see --continuation-min-phase-s) costs "
        "the fewest vehicle-seconds (--rollout-cost); it knows the demand to come, so it bounds "
        "what a deployable controller of this kind reaches",
    )
    p.add_argument(
        "--controller-min-phase-s",
        type=float,
        default=DEFAULT_MIN_PHASE_S,
        help="max-pressure / longest-queue: seconds a phase is kept before reconsidering "
        f"(default {DEFAULT_MIN_PHASE_S:g})",
    )
    p.add_argument(
        "--seeds",
        default=",".join(map(str, EVAL_SEEDS)),
        help="evaluation seeds, 1-7, 42,43 or both (default the fixed evaluation seeds 10000-10004)",
    )
    p.add_argument("--policy-arg", default="", help="the string --policy's factory gets (e.g. a weights file)")
    add_rollout_args(p)
    p.add_argument(
        "--lookahead-depth",
        type=int,
        default=1,
        metavar="D",
        help="--lookahead: choose again at each of the rollout's next D-1 decisions where every phase "
        "is feasible, keeping the least cost (a search of 4**D rollouts per decision; default 1)",
    )
    p.add_argument(
        "--continuation",
        metavar="CKPT",
        help="--lookahead: continue the rollouts with this rollout checkpoint's controller instead of "
        "longest-queue (one step of policy iteration over it)",
    )
    add_sumo_args(p)
    p.add_argument("--json", action="store_true", help="JSON lines: every episode, then the summary")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments."""
    args = build_parser().parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as exc:
        print(f"cea-evaluate: error: {exc}", file=sys.stderr)
        return 2
    import torch

    from cea_ros.core.controllers import build_controller
    from cea_ros.nodes.convert import space_from_spec
    from sim_bridge.backends import make_backend

    torch.set_num_threads(1)  # one decision at a time: more threads only spin beside the SUMO worker
    try:
        if args.checkpoint:
            take_task_from(args, Path(args.checkpoint))
        options = sumo_backend_options(args, controller_obs=args.controller is not None)
        continuation_s = continuation_min_phase_s(args, options)
        feasible = options.get("action_mask") and options.get("use_libsumo", True)
        if args.lookahead is not None and not (args.lookahead >= 1 and feasible):
            raise ValueError("--lookahead H needs H >= 1, --action-mask (where a change is allowed) and libsumo")
        if args.continuation and args.lookahead is None:
            raise ValueError("--continuation goes with --lookahead H")
        if args.continuation and not Path(args.continuation).is_file():
            raise ValueError(f"--continuation {args.continuation}: no such checkpoint file")
        if args.lookahead_depth < 1:
            raise ValueError(f"--lookahead-depth must be >= 1, got {args.lookahead_depth}")
        if options.get("signals") == "all":
            from cea_app.evaluate_network import evaluate_network

            return evaluate_network(args, options, seeds)
        backend = make_backend("sumo", options)
    except ValueError as exc:
        print(f"cea-evaluate: error: {exc}", file=sys.stderr)
        return 2
    summaries: list[tuple[Path | None, dict[str, Any]]] = []
    policies: list[tuple[str, Path | None, Callable[[np.ndarray], np.ndarray]]]
    try:
        if args.lookahead is not None:
            net = None
            if args.continuation:
                cont = load_checkpoint_agent(Path(args.continuation), backend.spec)
                if not hasattr(cont, "continuation"):
                    raise ValueError(f"--continuation {args.continuation} is not a rollout checkpoint")
                net = cont.continuation()
            act = lookahead_policy(
                backend, args.lookahead, continuation_s, net, args.rollout_cost, args.lookahead_depth
            )
            depth = f"x{args.lookahead_depth}" if args.lookahead_depth > 1 else ""
            policies = [(f"lookahead-{args.lookahead}{depth}", None, act)]
        elif args.policy:
            policies = [(args.policy, None, load_policy(args.policy, backend.spec, args.policy_arg))]
        elif args.controller:
            agent = build_controller(
                args.controller, space_from_spec(backend.spec), 0, min_phase_s=args.controller_min_phase_s
            )
            policies = [(args.controller, None, lambda o: agent.act(o, explore=False))]
        else:
            files = checkpoints_of(Path(args.checkpoint))
            policies = [(str(f), f, load_checkpoint_policy(f, backend.spec)) for f in files]
        for name, path, act in policies:
            rows: list[dict[str, Any]] = []
            for seed in seeds:
                row = {"controller": name, "seed": seed, **run_episode(backend, act, seed)}
                rows.append(row)
                stuck = held_one_green(row, f"{name}: evaluation")
                if stuck:
                    print(f"cea-evaluate: warning: {stuck}", file=sys.stderr)
                if args.json:
                    print(json.dumps(row), flush=True)
            summary = summarise(name, rows)
            summaries.append((path, summary))
            print(
                json.dumps({"summary": True, **summary})
                if args.json
                else f"{name}: delay {summary['trip_delay']:.2f} s ({summary['trip_delay_min']:.1f}-"
                f"{summary['trip_delay_max']:.1f})  wait {summary['mean_waiting_time']:.2f} s  arrived "
                f"{summary['arrived_total']:.0f}/{summary['departed_total']:.0f}  switches/h "
                f"{summary['switches_per_hour']:.0f}  green {summary['mean_green_s']:.1f} s "
                f"(longest {summary['longest_green_s']:.0f} s)",
                flush=True,
            )
    except (ValueError, KeyError) as exc:
        print(f"cea-evaluate: error: {exc}", file=sys.stderr)
        return 2
    finally:
        backend.close()
    if args.checkpoint and Path(args.checkpoint).is_dir():
        run = Path(args.checkpoint)
        with open(run / "eval_curve.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["checkpoint", "step", *SUMMARY_KEYS, "trip_delay_min", "trip_delay_max"])
            w.writeheader()
            for path, s in summaries:
                assert path is not None
                w.writerow(
                    {
                        "checkpoint": path.name,
                        "step": int(re.sub(r"\D", "", path.stem) or 0),
                        **{k: s[k] for k in w.fieldnames if k in s},
                    }
                )
        best = min(summaries, key=lambda ps: ps[1]["trip_delay"])[0]
        assert best is not None
        shutil.copyfile(best, run / "checkpoints" / "best-delay.ckpt")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
