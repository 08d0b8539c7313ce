"""Decisions per second of the Gymnasium env over the topic contract against sumo-rl's own env.

    python -m benchmarks.bench_gym_env --steps 1000 --rounds 3
    python -m benchmarks.bench_gym_env --steps 1000 --rounds 3 --net 2way-single-intersection

Both run the same random policy (uniform over the actions, one seeded generator per round) on the
same sumo-rl net (``benchmarks.bench_nets.NETS``) with sumo-rl's task: its observation, the
diff-waiting-time reward, a decision every 5 s, yellow 2 s, min green 5 s. Ours is
``ContractEnv.with_bridge("sumo", ...)``: the bridge node in this process, SUMO (libsumo) in the
bridge's worker process, every step a message each way over loopback DDS. sumo-rl's is
``sumo_rl.SumoEnvironment(single_agent=True)`` with libsumo in this process. Rounds alternate, ours
first, so both see the same load; an episode's reset counts in its time. One JSON line per round
and a last one with the medians and their ratio (the issue's target: ours >= 0.8 x theirs).
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from typing import Any

import numpy as np

from benchmarks.bench_nets import NETS, _sumo_rl_nets
from cea_app.cli import OneLineParser


def run_random(env: Any, steps: int, seed: int) -> dict[str, float]:
    """``steps`` random decisions on a gymnasium env (reset when an episode ends): rate and episodes."""
    rng = np.random.default_rng(seed)
    n = int(env.action_space.n)
    t0 = time.perf_counter()
    env.reset(seed=seed)
    episodes = 0
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(n)))
        if term or trunc:
            episodes += 1
            env.reset()
    wall = time.perf_counter() - t0
    return {"decisions_per_s": steps / wall, "wall_s": wall, "episodes": episodes}


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments."""
    p = OneLineParser(prog="bench_gym_env.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--steps", type=int, default=1000, help="decisions per env per round (default 1000)")
    p.add_argument("--rounds", type=int, default=3, help="rounds, each env once per round (default 3)")
    p.add_argument("--net", default="single-intersection", choices=[n for n in NETS if NETS[n].net])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.steps < 1 or args.rounds < 1:
        p.error("--steps and --rounds must be >= 1")
    case = NETS[args.net]
    root = _sumo_rl_nets()
    net, route = str(root / case.net), str(root / case.route)

    from cea_app.envs import ContractEnv
    from sim_bridge.backends.sumo.config import resolve_sumo_home

    resolve_sumo_home()
    os.environ["LIBSUMO_AS_TRACI"] = "1"  # sumo-rl on libsumo, as ours
    from sumo_rl import SumoEnvironment

    options = {"net": net, "route": route, "begin": case.begin, "seconds": case.seconds}
    options.update(observation="default", reward="diff-waiting-time", action_mask=False)
    ours = ContractEnv.with_bridge("sumo", backend_options=options)
    theirs = SumoEnvironment(
        net_file=net,
        route_file=route,
        begin_time=case.begin,
        num_seconds=case.seconds,
        delta_time=5,
        yellow_time=2,
        min_green=5,
        single_agent=True,
        sumo_warnings=False,
        add_system_info=False,
        add_per_agent_info=False,
    )
    rows: dict[str, list[float]] = {"ours": [], "sumo-rl": []}
    try:
        if ours.action_space != theirs.action_space or ours.observation_space.shape != theirs.observation_space.shape:
            raise SystemExit(
                f"bench_gym_env.py: error: the envs differ: ours {ours.observation_space.shape} "
                f"{ours.action_space}, sumo-rl's {theirs.observation_space.shape} {theirs.action_space}"
            )
        for r in range(args.rounds):
            for name, env in (("ours", ours), ("sumo-rl", theirs)):
                res = run_random(env, args.steps, args.seed + r)
                rows[name].append(res["decisions_per_s"])
                print(json.dumps({"round": r, "env": name, **{k: round(v, 3) for k, v in res.items()}}), flush=True)
    finally:
        ours.close()
        theirs.close()
    med = {k: statistics.median(v) for k, v in rows.items()}
    summary = {"net": args.net, "steps": args.steps, "rounds": args.rounds, "median_decisions_per_s": med}
    summary["ratio"] = round(med["ours"] / med["sumo-rl"], 3)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
