"""Start the bridge, agent and trainer nodes and run them for N decisions.

    cea-train --env fake --steps 500 --run-dir runs/demo [--processes]

Default: one process, one executor. ``--processes``: each node in its own OS process, talking
over DDS. Writes ``RUN_DIR/metrics.csv`` and ``RUN_DIR/summary.json``; Ctrl-C / SIGTERM stop
cleanly and still write them.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path

from cea_app.cli import (
    STACK_FLAGS,
    SUMO_FLAGS,
    OneLineParser,
    ResolvedTask,
    add_field_flags,
    add_sumo_args,
    flag_options,
    parse_set,
    resolve_task,
)
from cea_app.presets import RUN_CONFIG, check_sta_file, merge
from cea_app.stack import (
    StackConfig,
    check_checkpoint_file,
    final_evaluation,
    mark_summary,
    network_checkpoints,
    recording_problem,
    role_conflicts,
    run_in_process,
    run_processes,
    stack_entities,
    start_episode,
)
from cea_app.stack.config import LEARNERS
from cea_ros.core.algos import ALGOS
from node_common.runtime import EXECUTORS
from sim_bridge.backends import ENV_NAMES, check_backend, options_for
from sim_bridge.config import MODES


def build_parser() -> argparse.ArgumentParser:
    """The command line of run_stack."""
    d = StackConfig()  # the one set of defaults
    p = OneLineParser(prog="cea-train", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument(
        "--env", default=None, choices=ENV_NAMES, help=f"simulator (default: the preset's or --config's, else {d.env})"
    )
    p.add_argument(
        "--algo",
        default=None,
        help=f"auto (default: rdqn for discrete, ddpg for box actions, CEA's backbones), {', '.join(ALGOS)}, "
        "or random (stand-in); with a task preset it gets that preset's tuned settings (presets/algos/)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="algorithm config override, repeatable (cea.KEY for the augmenter); on top of the preset's",
    )
    p.add_argument("--episode-steps", type=int, default=None, help="decisions per episode (default: the env's own)")
    p.add_argument("--resume", metavar="DIR", default="", help="continue the run in DIR from its newest checkpoint")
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
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    choices: dict[str, Sequence[str]] = {"mode": MODES, "executor": EXECUTORS, "learners": LEARNERS}
    add_field_flags(p.add_argument_group("run"), StackConfig, STACK_FLAGS, choices)
    add_sumo_args(p)
    return p


def resolve_run_task(args: argparse.Namespace) -> ResolvedTask:
    """The run's task and agent settings. A new run: from ``--preset`` / ``--config`` / the flags.
    ``--resume DIR``: from ``DIR/config.yaml`` (runs older than it: the flags, as given); a flag
    that contradicts it, or a ``--preset`` / ``--config`` beside it, is refused in one line."""
    recorded = Path(args.resume) / RUN_CONFIG if args.resume else None
    if recorded is None or not recorded.is_file():
        return resolve_task(args)
    if args.preset or args.config:
        raise ValueError(f"--resume {args.resume} reuses its {RUN_CONFIG}; leave --preset and --config out")
    given = {**flag_options(args), **({"episode_steps": args.episode_steps} if args.episode_steps else {})}
    bare = argparse.Namespace(
        **{**vars(args), "config": str(recorded), "env": None, "algo": None, "set": [], "episode_seeds": None}
    )
    for name in (*SUMO_FLAGS, "episode_steps"):
        setattr(bare, name, None)
    task = resolve_task(bare)
    full = options_for(task.env, task.options)  # the defaults too: a flag may restate one
    for name, value in given.items():
        theirs = getattr(full, name, None)
        if theirs != value:
            flag = SUMO_FLAGS.get(name, "--episode-steps")
            raise ValueError(f"{flag} {value} contradicts the run's task ({name} {theirs} in {recorded}); leave it out")
    for name, value in (("--env", args.env), ("--algo", args.algo), ("--episode-seeds", args.episode_seeds)):
        if value and value != getattr(task, name[2:]):
            field = name[2:].replace("-", "_")
            theirs = getattr(task, field)
            raise ValueError(f"{name} {value} contradicts the run's {field} ({theirs} in {recorded}); leave it out")
    return dataclasses.replace(task, overrides=merge(task.overrides, parse_set(args.set)))


def checkpoint_algo(cfg: StackConfig, given: str | None) -> str:
    """The algo of the checkpoint a ``--live`` run serves or a ``--resume`` continues (a run recorded
    with ``auto`` before ``auto`` meant the backbone); ValueError, one line, for a ``--algo`` that
    contradicts it."""
    from cea_ros.core.checkpoint import Envelope
    from cea_ros.recording import read_checkpoint_file, resume_point

    if cfg.live_checkpoint:
        live = Path(cfg.live_checkpoint)
        file = next(iter(network_checkpoints(live).values())) if live.is_dir() else live
        path, theirs = str(file), Envelope.unpack(read_checkpoint_file(file)).algo
    else:
        info, envelope, _, _ = resume_point(Path(cfg.run_dir), Envelope.unpack)
        path, theirs = str(info.path), envelope.algo
    if given and given not in ("auto", theirs):
        raise ValueError(f"--algo {given} contradicts the checkpoint's algo ({theirs} in {path}); leave it out")
    return theirs


def write_run_config(cfg: StackConfig, argv: list[str]) -> None:
    """RUN_DIR/config.yaml: the run's resolved task and agent settings (a ``--config`` file and a
    ROS 2 parameters file); ``--resume`` reads it back."""
    from cea_app.presets import config_yaml, resolve_auto

    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    header = (
        f"The resolved configuration of this run (preset: {cfg.preset or 'none'}).\n"
        f"cea-train {' '.join(argv)}\n"
        "Give it back with --config; --resume reads it; cea-bridge and cea-agent take it as --params-file."
    )
    algo = resolve_auto(cfg.algo, cfg.env)  # recorded as what it runs
    text = config_yaml(cfg.env, cfg.backend, algo, cfg.overrides, header, cfg.episode_seeds)
    (run_dir / RUN_CONFIG).write_text(text)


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
            print(f"cea-train: error: --remap wants OLD:=NEW, got {r!r}", file=sys.stderr)
            return 2
        ros_args += ["-r", r]
    if args.live != bool(args.checkpoint):
        print("cea-train: error: --live and --checkpoint F go together", file=sys.stderr)
        return 2
    if args.live and not args.ns and not Path(args.checkpoint).is_dir():
        print("cea-train: error: --live needs --ns (the namespace of the controller's topics)", file=sys.stderr)
        return 2
    try:
        if args.final_eval is not None and args.final_eval < 0:
            raise ValueError(f"--final-eval must be >= 0, got {args.final_eval}")
        if args.resume and args.run_dir and args.run_dir != args.resume:
            raise ValueError("--resume DIR continues DIR: leave --run-dir out")
        task = resolve_run_task(args)
        cfg = StackConfig(
            **{name: getattr(args, name) for name in STACK_FLAGS if name != "run_dir"},
            run_dir=args.resume or args.run_dir,
            env=task.env,
            algo=task.algo,
            resume=bool(args.resume),
            overrides=task.overrides,
            live_checkpoint=args.checkpoint,
            backend=task.options,
            preset=task.preset,
            episode_seeds=task.episode_seeds,
        )
        from cea_ros.nodes.agent_config import check_algo

        check_algo(cfg.algo)  # a bad --algo fails here, before any node starts
        if not cfg.live_checkpoint:
            check_sta_file(cfg.env, cfg.algo, cfg.overrides, cfg.preset)
        if cfg.live_checkpoint or (cfg.resume and cfg.algo == "auto"):  # the checkpoint's algo
            cfg = dataclasses.replace(cfg, algo=checkpoint_algo(cfg, args.algo))
        if cfg.live_checkpoint:
            check_checkpoint_file(Path(cfg.live_checkpoint))
        else:
            check_backend(cfg.env, cfg.backend)  # and missing scenario files
        if cfg.resume:  # no usable checkpoint: say so now (a network: its first entity's)
            start_episode(cfg, stack_entities(cfg, Path(cfg.run_dir))[0][1])
    except ValueError as exc:
        print(f"cea-train: error: {exc}", file=sys.stderr)
        return 2
    if cfg.run_dir == "":
        cfg = dataclasses.replace(cfg, run_dir=str(cfg.resolved_run_dir()))
    if not cfg.live_checkpoint:  # a resume writes it again: its --set may have added to it
        write_run_config(cfg, raw)
    runner = run_processes if cfg.processes else run_in_process
    try:
        summary = runner(cfg, progress=not args.no_progress, ros_args=ros_args)
    except RuntimeError as exc:
        print(f"cea-train: error: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:  # an option the simulator refuses once it has started (e.g. its phase count)
        print(f"cea-train: error: {exc}", file=sys.stderr)
        return 2
    mean = summary.get("mean_return")
    mean_s = "-" if mean is None else f"{mean:.3f}"
    state = f" (interrupted by {summary['interrupted']})" if summary.get("interrupted") else ""
    print(
        f"cea-train: {summary.get('steps', 0)} steps, {summary.get('episodes', 0)} episodes, "
        f"mean return {mean_s}{state}; run directory: {cfg.run_dir}"
    )
    conflicts = role_conflicts(summary)
    if conflicts:
        level = "error" if cfg.exclusive_roles else "warning"
        print(f"cea-train: {level}: another publisher on this run's topics: {conflicts}", file=sys.stderr)
        if cfg.exclusive_roles:
            return 1
    if summary.get("interrupted"):
        return 130 if summary["interrupted"] == "SIGINT" else 143
    bad = {n: c for n, c in summary.get("exit_codes", {}).items() if c not in (0, None)}
    if bad:
        print(f"cea-train: node processes failed: {bad}", file=sys.stderr)
        return 1
    problem = recording_problem(summary)
    if problem:
        mark_summary(Path(cfg.run_dir), {"recording_incomplete": problem})
        print(f"cea-train: error: {problem}", file=sys.stderr)
        return 1
    n_eval = args.final_eval if args.final_eval is not None else (2 if cfg.env == "sumo" and not cfg.is_network else 0)
    if n_eval and not cfg.live_checkpoint and cfg.algo != "random":
        return final_evaluation(cfg, n_eval)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
