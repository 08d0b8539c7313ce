"""Train an agent directly against a simulator backend, without ROS (the yardstick of the stack).

    cea-train-direct --env cartpole --algo rdqn --steps 30000 --seed 0 --run-dir runs/x

Writes ``metrics.csv`` (one row per finished episode, the same columns the stack writes) and
``summary.json`` into the run directory and prints a one-line summary. ``--set KEY=VALUE``
overrides a field of the backbone's config (``cea.KEY=VALUE`` goes to the CEA augmenter); values
are parsed as JSON where they can be (``--set lr=5e-4 --set n_step=1``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cea_app.cli import OneLineParser, add_sumo_args, resolve_task
from cea_app.presets import check_sta_file
from cea_ros.nodes.convert import space_from_spec, spec_overrides

ENVS = ("cartpole", "highway", "pendulum", "lunar", "sumo")
"""Valid values of ``--env``."""


def _finite_or_none(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite_or_none(v) for v in x]
    return x


def main(argv: Sequence[str] | None = None) -> int:
    """Parse arguments, train, write metrics.csv and summary.json; returns the exit status."""
    from cea_ros.core.algos import ALGOS

    p = OneLineParser(prog="cea-train-direct", description=__doc__.splitlines()[0])
    p.add_argument("--env", required=True, choices=ENVS, help="simulator backend")
    p.add_argument("--algo", required=True, choices=ALGOS, help="backbone and variants")
    p.add_argument("--steps", required=True, type=int, help="env steps to train for (>= 1)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seeds torch, the agent and the env (episode k: seed + k; see --episode-seeds)",
    )
    p.add_argument("--run-dir", required=True, type=Path, help="where metrics.csv and summary.json go")
    p.add_argument("--episode-steps", type=int, default=None, help="decisions per episode (default: the env's own)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--device", default="cpu", help="torch device for the networks (default cpu)")
    add_sumo_args(p)
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")
    if args.threads < 1:
        p.error(f"--threads must be >= 1, got {args.threads}")

    import torch

    from cea_ros.core.factory import build_agent
    from cea_ros.core.loop import train
    from cea_ros.episode_recorder import held_one_green
    from cea_ros.recording import MetricsCsv, write_json_atomic
    from sim_bridge.backends import ENV_NAMES, BackendError, check_backend, make_backend

    # Seeding, in one place: the global torch RNG (for any library code that uses it), the agent's
    # own generators (from the same seed), and the env (episode k is reset with seed + k, or seed).
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)

    if args.env not in ENV_NAMES:
        p.error(f"env {args.env!r} has no backend in sim_bridge.backends yet; available: {', '.join(ENV_NAMES)}")
    try:
        task = resolve_task(args)
        options, overrides = task.options, task.overrides
        check_backend(args.env, options)
        check_sta_file(args.env, args.algo, overrides, task.preset)
    except ValueError as exc:
        p.error(str(exc))
    backend = make_backend(args.env, options)
    csv = None
    try:
        spec = backend.spec
        try:
            opts = {**spec_overrides(args.algo, spec), **overrides}  # the same as the agent node
            agent = build_agent(args.algo, space_from_spec(spec), args.seed, opts, device=args.device)
        except (ValueError, NotImplementedError) as exc:
            p.error(str(exc))
        csv = MetricsCsv(args.run_dir, tuple(spec.metric_names))
        fixed = task.episode_seeds == "fixed"
        unswitched, write_row = 0, csv.write

        def on_episode(row: dict[str, Any]) -> None:
            nonlocal unswitched
            write_row(row)
            stuck = held_one_green(row)
            if stuck:
                unswitched += 1
                print(f"cea-train-direct: warning: {stuck}", file=sys.stderr)

        summary = train(
            agent,
            backend,
            args.steps,
            args.seed,
            on_episode=on_episode,
            env_errors=(BackendError,),
            fixed_seed=fixed,
            episode_metrics=tuple(spec.episode_metrics),
        )
    finally:
        if csv is not None:
            csv.close()
        backend.close()

    config = getattr(agent, "config", None)
    summary.update(
        env=args.env,
        algo=args.algo,
        seed=args.seed,
        overrides=overrides,
        preset=task.preset,
        episode_seeds=task.episode_seeds,
        config=dataclasses.asdict(config) if config is not None else {},
        threads=args.threads,
        device=args.device,
        unswitched_episodes=unswitched,
    )
    write_json_atomic(args.run_dir / "summary.json", _finite_or_none(summary))
    print(
        f"{args.env} {args.algo} seed={args.seed} steps={summary['steps']} episodes={summary['episodes']} "
        f"mean_return_last10={summary['mean_return_last10']:.2f} best_return={summary['best_return']:.2f} "
        f"wall_s={summary['wall_s']:.1f} run_dir={args.run_dir}"
    )
    if summary["episodes"] == 0:  # nothing reached metrics.csv: a run that recorded nothing fails
        print(f"cea-train-direct: no episode finished in {summary['steps']} steps; raise --steps", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
