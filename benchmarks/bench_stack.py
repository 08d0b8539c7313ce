"""Benchmark: the same training work direct (no ROS) and through the ROS 2 stack.

    python benchmarks/bench_stack.py --env sumo --steps 2000 --json
    python benchmarks/bench_stack.py --env pendulum --steps 5000 --json

Both sides build the same agent (``--algo``, default the CEA one: rdqn-cea / ddpg-cea), seed and
config (``--set``; default ``warmup=500`` so that learning happens within the run), and do one
update per env step. Direct: the core's loop against the backend. Stack: bridge + agent + trainer
in lockstep, in one process (and with ``--processes`` also one process per node). The agent
learns from step t-1 on its own thread while the bridge steps the simulator for t, so the
simulator's time can hide the update. One JSON object per env and mode: env, mode, steps,
direct_s, stack_s, ratio (stack / direct), act_latency_ms_p50, act_latency_ms_p99 (agent:
observation in -> action out, learning wait included).
"""

from __future__ import annotations

import json
import tempfile
import time
from typing import Any

from cea_app.cli import OneLineParser, parse_set
from cea_app.stack import StackConfig, run_in_process, run_processes
from sim_bridge.backends import ENV_NAMES, make_backend

DEFAULT_SETS = ("warmup=500",)


def direct_seconds(env: str, algo: str, steps: int, seed: int, overrides: dict[str, Any]) -> float:
    """Wall seconds of ``steps`` learning steps of the core's direct loop."""
    from cea_ros.core.factory import build_agent
    from cea_ros.core.loop import train
    from cea_ros.nodes.convert import resolve_algo, space_from_spec, spec_overrides

    backend = make_backend(env)
    try:
        name = resolve_algo(algo, backend.spec)
        agent = build_agent(
            name, space_from_spec(backend.spec), seed, {**spec_overrides(name, backend.spec), **overrides}
        )
        t0 = time.perf_counter()
        train(agent, backend, steps, seed)
        return time.perf_counter() - t0
    finally:
        backend.close()


def stack_run(env: str, algo: str, steps: int, seed: int, overrides: dict[str, Any], processes: bool) -> dict[str, Any]:
    """Seconds from the first to the last step through the stack, and the agent's act latency."""
    with tempfile.TemporaryDirectory() as d:
        cfg = StackConfig(
            env=env, algo=algo, steps=steps, seed=seed, run_dir=d, overrides=overrides, processes=processes
        )
        summary = (run_processes if processes else run_in_process)(cfg, progress=False)
    stats = summary["node_stats"]
    run_s = float(stats["bridge"]["run_s"]) * steps / max(steps - 1, 1)  # run_s spans steps - 1 gaps
    return {
        "stack_s": run_s,
        "p50": float(stats["agent"]["act_latency_ms_p50"]),
        "p99": float(stats["agent"]["act_latency_ms_p99"]),
    }


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    p = OneLineParser(prog="bench_stack.py", description=__doc__.splitlines()[0] if __doc__ else "")
    p.add_argument("--env", action="append", choices=ENV_NAMES, help="repeatable; default: sumo and pendulum")
    p.add_argument("--steps", type=int, default=0, help="default: 2000 for sumo, 5000 otherwise")
    p.add_argument("--algo", default="", help="default: rdqn-cea, or ddpg-cea for box actions")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--set",
        action="append",
        default=None,
        metavar="KEY=VALUE",
        help=f"config override, repeatable (default: {' '.join(DEFAULT_SETS)})",
    )
    p.add_argument("--processes", action="store_true", help="also measure one process per node")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1, both sides)")
    p.add_argument("--json", action="store_true", help="JSON lines only")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    overrides = parse_set(args.set if args.set is not None else DEFAULT_SETS)
    for env in args.env or ["sumo", "pendulum"]:
        steps = args.steps or (2000 if env == "sumo" else 5000)
        algo = args.algo or ("ddpg-cea" if env in ("pendulum", "lunar") else "rdqn-cea")
        direct = direct_seconds(env, algo, steps, args.seed, overrides)
        for processes in [False, True] if args.processes else [False]:
            s = stack_run(env, algo, steps, args.seed, overrides, processes)
            row = {
                "env": env,
                "mode": "processes" if processes else "one-process",
                "steps": steps,
                "direct_s": round(direct, 3),
                "stack_s": round(s["stack_s"], 3),
                "ratio": round(s["stack_s"] / direct, 4),
                "act_latency_ms_p50": s["p50"],
                "act_latency_ms_p99": s["p99"],
            }
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
