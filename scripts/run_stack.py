"""Start the bridge, agent and trainer nodes and run them for N decisions.

    python scripts/run_stack.py --env fake --steps 500 --run-dir runs/demo [--processes]

Default: one process, one executor. ``--processes``: each node in its own OS process, talking
over DDS. Writes ``RUN_DIR/metrics.csv`` and ``RUN_DIR/summary.json``; Ctrl-C / SIGTERM stop
cleanly and still write them.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from cea_ros.core.algos import ALGOS
from node_common.runtime import EXECUTORS
from scripts.common import OneLineParser, add_sumo_args, backend_overrides, parse_set
from scripts.stack import (
    StackConfig,
    check_checkpoint_file,
    final_evaluation,
    mark_summary,
    recording_problem,
    role_conflicts,
    run_in_process,
    run_processes,
    start_episode,
)
from sim_bridge.backends import ENV_NAMES, check_backend


def build_parser() -> argparse.ArgumentParser:
    """The command line of run_stack."""
    d = StackConfig()  # the one set of defaults
    p = OneLineParser(prog="run_stack.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--env", default=d.env, choices=ENV_NAMES, help=f"simulator (default: {d.env})")
    p.add_argument(
        "--steps",
        type=int,
        default=d.steps,
        help=f"decisions to run in this sitting (default {d.steps}; with --resume: on top of the checkpoint's)",
    )
    p.add_argument("--episodes", type=int, default=d.episodes, help="stop after N episodes (0 = no limit)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--run-dir", default=d.run_dir, help="output folder (default runs/<env>-<time>)")
    p.add_argument("--ns", default=d.ns, help="entity namespace (default: the env's own)")
    p.add_argument(
        "--algo",
        default=d.algo,
        help=f"auto (default: rdqn-cea for discrete, ddpg-cea for box actions), {', '.join(ALGOS)}, "
        "or random (stand-in)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="algorithm config override, repeatable (cea.KEY for the augmenter)",
    )
    p.add_argument("--mode", default=d.mode, choices=("lockstep", "live"))
    p.add_argument("--episode-steps", type=int, default=None, help="decisions per episode (default: the env's own)")
    p.add_argument("--resume", metavar="DIR", default="", help="continue the run in DIR from its newest checkpoint")
    p.add_argument(
        "--checkpoint-every", type=int, default=d.checkpoint_every, help="checkpoint every N steps (0: final only)"
    )
    p.add_argument(
        "--keep-last",
        type=int,
        default=d.keep_last,
        help=f"step checkpoints kept (default {StackConfig.keep_last})",
    )
    p.add_argument(
        "--eval-every",
        type=int,
        default=d.eval_every,
        help="a greedy evaluation episode after every N training steps, logged to eval.csv (0: none)",
    )
    p.add_argument(
        "--final-eval",
        type=int,
        default=None,
        metavar="N",
        help="sumo: after training, evaluate the newest checkpoint greedily beside the signal's "
        "program on N evaluation seeds (default 2 with --env sumo, 0 otherwise)",
    )
    p.add_argument(
        "--live",
        action="store_true",
        help="no bridge: an inference-only agent from --checkpoint on existing topics of --ns",
    )
    p.add_argument("--checkpoint", default="", help="checkpoint file for --live (e.g. RUN/checkpoints/best.ckpt)")
    p.add_argument("--remap", action="append", default=[], metavar="OLD:=NEW", help="ROS topic remap (repeatable)")
    p.add_argument("--processes", action="store_true", help="each node in its own OS process")
    p.add_argument("--executor", default=d.executor, choices=EXECUTORS, help=f"rclpy executor (default: {d.executor})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--sim-time",
        action="store_true",
        help="agent and trainer use_sim_time (follow /clock; costs two callbacks per step)",
    )
    p.add_argument(
        "--exclusive-roles",
        action="store_true",
        help="stop and exit 1 when a second publisher appears on a role topic (another stack on the "
        "namespace); default: warn, name it, go on",
    )
    add_sumo_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; exit code 0 on success, 2 on bad arguments, 130/143 when interrupted."""
    from rclpy.utilities import remove_ros_args

    raw = list(sys.argv[1:] if argv is None else argv)
    ros_args: list[str] = []
    if "--ros-args" in raw:
        i = raw.index("--ros-args")
        ros_args = raw[i + 1 :]
        raw = remove_ros_args(["run_stack", *raw])[1:]
    args = build_parser().parse_args(raw)
    for r in args.remap:
        if ":=" not in r:
            print(f"run_stack.py: error: --remap wants OLD:=NEW, got {r!r}", file=sys.stderr)
            return 2
        ros_args += ["-r", r]
    if args.live != bool(args.checkpoint):
        print("run_stack.py: error: --live and --checkpoint F go together", file=sys.stderr)
        return 2
    if args.live and not args.ns:
        print("run_stack.py: error: --live needs --ns (the namespace of the controller's topics)", file=sys.stderr)
        return 2
    try:
        if args.final_eval is not None and args.final_eval < 0:
            raise ValueError(f"--final-eval must be >= 0, got {args.final_eval}")
        if args.resume and args.run_dir and args.run_dir != args.resume:
            raise ValueError("--resume DIR continues DIR: leave --run-dir out")
        cfg = StackConfig(
            env=args.env,
            steps=args.steps,
            episodes=args.episodes,
            seed=args.seed,
            run_dir=args.resume or args.run_dir,
            ns=args.ns,
            algo=args.algo,
            mode=args.mode,
            processes=args.processes,
            executor=args.executor,
            resume=bool(args.resume),
            checkpoint_every=args.checkpoint_every,
            keep_last=args.keep_last,
            overrides=parse_set(args.set),
            live_checkpoint=args.checkpoint,
            sim_time=args.sim_time,
            eval_every=args.eval_every,
            exclusive_roles=args.exclusive_roles,
            backend=backend_overrides(args),
        )
        from cea_ros.nodes.agent_config import check_algo

        check_algo(cfg.algo)  # a bad --algo fails here, before any node starts
        if cfg.live_checkpoint:
            check_checkpoint_file(Path(cfg.live_checkpoint))
        else:
            check_backend(cfg.env, cfg.backend)  # and missing scenario files
        if cfg.resume:
            start_episode(cfg, Path(cfg.run_dir))  # no usable checkpoint: say so now
    except ValueError as exc:
        print(f"run_stack.py: error: {exc}", file=sys.stderr)
        return 2
    if cfg.run_dir == "":
        cfg = dataclasses.replace(cfg, run_dir=str(cfg.resolved_run_dir()))
    runner = run_processes if cfg.processes else run_in_process
    try:
        summary = runner(cfg, progress=not args.no_progress, ros_args=ros_args)
    except RuntimeError as exc:
        print(f"run_stack.py: error: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:  # an option the simulator refuses once it has started (e.g. its phase count)
        print(f"run_stack.py: error: {exc}", file=sys.stderr)
        return 2
    mean = summary.get("mean_return")
    mean_s = "-" if mean is None else f"{mean:.3f}"
    state = f" (interrupted by {summary['interrupted']})" if summary.get("interrupted") else ""
    print(
        f"run_stack: {summary.get('steps', 0)} steps, {summary.get('episodes', 0)} episodes, "
        f"mean return {mean_s}{state}; run directory: {cfg.run_dir}"
    )
    conflicts = role_conflicts(summary)
    if conflicts:
        level = "error" if cfg.exclusive_roles else "warning"
        print(f"run_stack: {level}: another publisher on this run's topics: {conflicts}", file=sys.stderr)
        if cfg.exclusive_roles:
            return 1
    if summary.get("interrupted"):
        return 130 if summary["interrupted"] == "SIGINT" else 143
    bad = {n: c for n, c in summary.get("exit_codes", {}).items() if c not in (0, None)}
    if bad:
        print(f"run_stack: node processes failed: {bad}", file=sys.stderr)
        return 1
    problem = recording_problem(summary)
    if problem:
        mark_summary(Path(cfg.run_dir), {"recording_incomplete": problem})
        print(f"run_stack: error: {problem}", file=sys.stderr)
        return 1
    n_eval = args.final_eval if args.final_eval is not None else (2 if cfg.env == "sumo" else 0)
    if n_eval and not cfg.live_checkpoint and cfg.algo != "random":
        return final_evaluation(cfg, n_eval)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
