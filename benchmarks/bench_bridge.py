"""Benchmark: decisions per second of a backend in a plain loop vs through the ROS 2 bridge.

    python benchmarks/bench_bridge.py --env sumo --steps 2000 --json

Direct: the backend in a loop with the random stand-in choosing actions. Bridge: the same backend,
seed and random agent through the lockstep stack in one process (bridge + agent + trainer nodes,
one executor). Prints one JSON object per env: env, steps, repeats, direct_steps_per_s,
bridge_steps_per_s (best of the repeats), ratio (bridge / direct of those bests; 1.0 = no
overhead), ratio_of_medians, ratio_median_of_pairs (the median of bridge_i / direct_i over the
interleaved pairs), and every repeat's figure (direct_all, bridge_all).

The best of several runs is the figure least disturbed by the rest of the machine (SUMO's own
speed varied by +-15 % between identical back-to-back runs here), which is why ``ratio`` uses it;
the medians are printed so that a reader can see the spread. Use ``--repeats`` >= 8 for SUMO.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time

from cea_app.stack import StackConfig, run_in_process
from cea_ros.core.random_agent import RandomAgent
from cea_ros.nodes.convert import space_from_spec
from sim_bridge.backends import ENV_NAMES, make_backend


def direct_steps_per_s(env: str, steps: int, seed: int, backend: dict[str, object]) -> float:
    """Decisions per second of the backend in a loop (random actions), resets included."""
    b = make_backend(env, backend)
    agent = RandomAgent(space_from_spec(b.spec), seed)
    try:
        obs = b.reset(seed)
        episode = 0
        t0 = time.perf_counter()
        for _ in range(steps):
            res = b.step(agent.act(obs))
            obs = res.observation
            if res.terminated or res.truncated:
                episode += 1
                obs = b.reset(seed + episode)
        return steps / (time.perf_counter() - t0)
    finally:
        b.close()


def bridge_steps_per_s(env: str, steps: int, seed: int, backend: dict[str, object]) -> float:
    """Decisions per second through the lockstep stack in one process (from the first to the last step)."""
    with tempfile.TemporaryDirectory() as d:
        cfg = StackConfig(env=env, steps=steps, seed=seed, run_dir=d, backend=backend, algo="random")
        summary = run_in_process(cfg, progress=False)
    run_s = float(summary["bridge"]["run_s"])
    return (steps - 1) / run_s  # run_s spans the first to the last applied step


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    p = argparse.ArgumentParser(prog="bench_bridge.py", description=__doc__.splitlines()[0] if __doc__ else "")
    p.add_argument("--env", action="append", choices=ENV_NAMES, help="repeatable; default: sumo, highway, pendulum")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--repeats",
        type=int,
        default=5,
        help="best of R interleaved runs of each (default 5; SUMO's own speed varies by about 8 %% "
        "between identical runs, so fewer say little)",
    )
    p.add_argument("--json", action="store_true", help="print JSON objects only")
    args = p.parse_args(argv)
    if args.steps < 10:
        p.error("--steps must be >= 10")
    for env in args.env or ["sumo", "highway", "pendulum"]:
        if env not in ENV_NAMES:
            print(f"bench_bridge.py: env {env!r} is not in this build", file=sys.stderr)
            return 2
        directs, bridges = [], []
        for _ in range(args.repeats):  # interleaved, so that a slow spell of the machine hits both
            directs.append(direct_steps_per_s(env, args.steps, args.seed, {}))
            bridges.append(bridge_steps_per_s(env, args.steps, args.seed, {}))
        direct, bridge = max(directs), max(bridges)
        pairs = sorted(b / d for d, b in zip(directs, bridges))
        row = {
            "env": env,
            "steps": args.steps,
            "repeats": args.repeats,
            "direct_steps_per_s": round(direct, 2),
            "bridge_steps_per_s": round(bridge, 2),
            "ratio": round(bridge / direct, 4),
            "ratio_of_medians": round(statistics.median(bridges) / statistics.median(directs), 4),
            "ratio_median_of_pairs": round(statistics.median(pairs), 4),
            "direct_all": [round(x, 1) for x in directs],
            "bridge_all": [round(x, 1) for x in bridges],
        }
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
