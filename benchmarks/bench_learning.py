"""Learning sanity of a core algorithm: train in the direct loop, evaluate greedily along the way.

    python benchmarks/bench_learning.py --env cartpole --algo ppo --steps 50000 --seed 0 [--checks 4]

Trains ``--steps`` env steps in ``--checks`` equal parts (``cea_ros.core.loop.train``; part k's
episodes are seeded ``seed + 1000 k``) and after each part runs ``--episodes`` greedy episodes
(no exploration) on the evaluation seeds 50000, 50001, ...; one JSON line per check: the mean return
of the last 10 training episodes (the exploring policy) and the greedy mean, min and max.
"""

from __future__ import annotations

import json
import time

import numpy as np

from cea_app.cli import OneLineParser, parse_set

EVAL_SEED = 50_000
"""First greedy evaluation seed (training episodes use small seeds)."""


def main(argv: list[str] | None = None) -> int:
    """Train and print a line per check."""
    from cea_ros.core.algos import ALGOS

    p = OneLineParser(prog="bench_learning.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--env", required=True, choices=("cartpole", "pendulum", "lunar", "highway"))
    p.add_argument("--algo", required=True, choices=ALGOS)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checks", type=int, default=4, help="greedy evaluations along the run (default 4)")
    p.add_argument("--episodes", type=int, default=10, help="greedy episodes per check (default 10)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    args = p.parse_args(argv)
    if args.steps < args.checks or args.checks < 1 or args.episodes < 1:
        p.error("--steps must be >= --checks >= 1 and --episodes >= 1")
    try:
        overrides = parse_set(args.set)
    except ValueError as exc:
        p.error(str(exc))
    import torch

    from cea_ros.core.factory import build_agent
    from cea_ros.core.loop import train
    from cea_ros.nodes.convert import space_from_spec
    from sim_bridge.backends import make_backend

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    env = make_backend(args.env)
    try:
        agent = build_agent(args.algo, space_from_spec(env.spec), args.seed, overrides)
    except ValueError as exc:
        env.close()
        p.error(str(exc))
    t0 = time.perf_counter()
    try:
        for k in range(args.checks):
            s = train(agent, env, args.steps // args.checks, args.seed + 1000 * k)
            wall = time.perf_counter() - t0
            returns = []
            for e in range(args.episodes):
                obs, done, ret = env.reset(EVAL_SEED + e), False, 0.0
                while not done:
                    r = env.step(agent.act(obs, explore=False))
                    obs, ret, done = r.observation, ret + r.reward, r.terminated or r.truncated
                returns.append(ret)
            row = {
                "env": args.env,
                "algo": args.algo,
                "seed": args.seed,
                "steps": (k + 1) * (args.steps // args.checks),
                "train_last10": round(float(s["mean_return_last10"]), 2),
                "greedy_mean": round(float(np.mean(returns)), 2),
                "greedy_min": round(float(np.min(returns)), 2),
                "greedy_max": round(float(np.max(returns)), 2),
                "train_wall_s": round(wall, 1),
            }
            print(json.dumps(row), flush=True)
    finally:
        env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
