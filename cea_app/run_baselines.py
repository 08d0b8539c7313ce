"""Run a classical traffic-signal controller through the bridge and print its traffic metrics.

    cea-baselines --env sumo --controller max-pressure --episodes 3 --seed 0 --json

The controller is an Agent (cea_ros.core.controllers) served by the agent node, exactly as a
learning agent would be: bridge, agent and trainer run in one process (run_stack's
``run_in_process``), lockstep. Episode k is seeded ``seed + k``. The backend is created with
``controller_obs`` (the controllers read the ``ctl:*`` observation components). ``--direct``
runs the same controller against the backend in a plain loop, without ROS (a yardstick; in
lockstep it gives the same numbers).

One line per episode: with ``--json`` a JSON object with ``controller``, ``episode``, ``seed``,
``return``, ``length``, ``fallbacks``, ``trip_delay`` (s), ``mean_waiting_time`` (s),
``mean_speed`` (m/s), ``total_stopped``, ``mean_stopped``, ``departed``, ``arrived`` (per-step
means) and ``departed_total``, ``arrived_total`` (episode totals); otherwise a table row.
Bad arguments or scenario files: a one-line error and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from cea_app.cli import OneLineParser, add_sumo_args, sumo_backend_options
from cea_ros.core.controllers import CONTROLLER_NAMES, DEFAULT_MIN_PHASE_S
from sim_bridge.backends.sumo import METRIC_NAMES

REPORT_KEYS = ("trip_delay", *(m for m in METRIC_NAMES if m != "trip_delay"))
"""Traffic metrics printed for every episode (names of the SUMO backend's metrics)."""


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = OneLineParser(prog="cea-baselines", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--env", default="sumo", choices=("sumo",), help="simulator (signal control: sumo)")
    p.add_argument("--controller", required=True, choices=CONTROLLER_NAMES)
    p.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (episode k: seed + k)")
    p.add_argument(
        "--controller-min-phase-s",
        type=float,
        default=DEFAULT_MIN_PHASE_S,
        help=f"max-pressure / longest-queue: seconds a phase is kept before reconsidering "
        f"(default {DEFAULT_MIN_PHASE_S:g})",
    )
    add_sumo_args(p)
    p.add_argument("--run-dir", default="", help="bridge run folder (default runs/baseline-<controller>-<time>)")
    p.add_argument("--direct", action="store_true", help="no ROS: the controller drives the backend in a loop")
    p.add_argument("--json", action="store_true", help="one JSON object per episode")
    return p


def backend_options(args: argparse.Namespace) -> dict[str, Any]:
    """The env's option overrides for these arguments (the controllers read the ctl:* features)."""
    return sumo_backend_options(args, controller_obs=True)


def _row(
    controller: str, episode: int, seed: int, ret: float, length: int, fallbacks: int, metrics: dict[str, float]
) -> dict[str, Any]:
    return {
        "controller": controller,
        "episode": episode,
        "seed": seed,
        "return": ret,
        "length": length,
        "fallbacks": fallbacks,
        **{k: metrics.get(k, float("nan")) for k in REPORT_KEYS},
    }


def run_direct(
    env: str,
    controller: str,
    episodes: int,
    seed: int,
    options: dict[str, Any],
    min_phase_s: float = DEFAULT_MIN_PHASE_S,
) -> list[dict[str, Any]]:
    """The controller against the backend in a plain loop (no ROS); one row per episode."""
    from cea_ros.core.controllers import build_controller
    from cea_ros.nodes.convert import space_from_spec
    from sim_bridge.backends import make_backend

    backend = make_backend(env, options)
    try:
        s = backend.spec
        agent = build_controller(controller, space_from_spec(s), seed, min_phase_s=min_phase_s)
        rows = []
        for k in range(episodes):
            obs = backend.reset(seed + k)
            ret, sums, n, done = 0.0, {name: 0.0 for name in s.metric_names}, 0, False
            while not done:
                r = backend.step(agent.act(obs, explore=False))
                obs, ret, n, done = r.observation, ret + r.reward, n + 1, r.terminated or r.truncated
                for name in s.metric_names:
                    sums[name] += r.metrics.get(name, 0.0)
            metrics = {name: sums[name] / n for name in s.metric_names}
            metrics.update({name: r.metrics[name] for name in s.episode_metrics})
            rows.append(_row(controller, k, seed + k, ret, n, 0, metrics))
        return rows
    finally:
        backend.close()


def run_bridge(
    env: str,
    controller: str,
    episodes: int,
    seed: int,
    options: dict[str, Any],
    run_dir: str,
    min_phase_s: float = DEFAULT_MIN_PHASE_S,
) -> list[dict[str, Any]]:
    """The controller as the agent of the ROS stack (bridge, agent, trainer in one process)."""
    from cea_app.stack import StackConfig, run_in_process
    from cea_ros.core.controllers import build_controller

    cfg = StackConfig(env=env, steps=0, episodes=episodes, seed=seed, run_dir=run_dir, backend=options)
    summary = run_in_process(
        cfg, lambda space, s: build_controller(controller, space, s, min_phase_s=min_phase_s), progress=False
    )
    if summary.get("interrupted"):
        raise KeyboardInterrupt(summary["interrupted"])
    return [
        _row(
            controller,
            int(r["episode"]),
            seed + int(r["episode"]),
            float(r["return"]),
            int(r["length"]),
            int(r.get("fallbacks", 0)),
            r,
        )
        for r in summary.get("episodes_rows", [])
    ]


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments or scenario files."""
    args = build_parser().parse_args(argv)
    if args.episodes < 1:
        print("cea-baselines: error: --episodes must be >= 1", file=sys.stderr)
        return 2
    options = backend_options(args)
    try:
        from sim_bridge.backends import check_backend

        check_backend(args.env, options)
        if args.direct:
            rows = run_direct(args.env, args.controller, args.episodes, args.seed, options, args.controller_min_phase_s)
        else:
            run_dir = args.run_dir or str(Path("runs") / f"baseline-{args.controller}-{time.strftime('%Y%m%d-%H%M%S')}")
            rows = run_bridge(
                args.env, args.controller, args.episodes, args.seed, options, run_dir, args.controller_min_phase_s
            )
    except ValueError as exc:
        print(f"cea-baselines: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    for row in rows:
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(
                f"{row['controller']:>13s} ep {row['episode']:2d} seed {row['seed']:3d}  "
                f"delay {row['trip_delay']:7.2f} s  wait {row['mean_waiting_time']:6.2f} s  "
                f"speed {row['mean_speed']:5.2f} m/s  arrived {row['arrived_total']:5.0f}/"
                f"{row['departed_total']:5.0f}  return {row['return']:8.2f}  fallbacks {row['fallbacks']}"
            )
    if len(rows) < args.episodes:
        print(f"cea-baselines: only {len(rows)} of {args.episodes} episodes finished", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
