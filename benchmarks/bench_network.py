"""Decisions per second on a network: the stack over every signal against sumo-rl's own multi-agent env.

    python -m benchmarks.bench_network --net grid4x4 --steps 720 --rounds 3

Both run a random policy (uniform over each signal's phases) on the same RESCO net from the
sumo-rl wheel with sumo-rl's task: its observation, the diff-waiting-time reward, a decision every
5 s, yellow 2 s, min green 5 s. A decision is one step of the whole net (every signal's action).
Ours is the stack in one process (``run_in_process``): the network bridge (SUMO, libsumo, in its
worker process) and, per signal, a random agent node and a trainer node recording every step, each
message over loopback DDS; its rate is the bridge's steps over its ``run_s`` (first reset to last
step). sumo-rl's is its multi-agent ``SumoEnvironment`` (``single_agent=False``: what its PettingZoo
env wraps; ``sumo_rl.parallel_env`` itself fails with PettingZoo 1.25, whose ``agent_selector`` is
a module now) with libsumo in this process, timed the same way (resets included). Rounds
alternate, ours first. One JSON line per round, then the medians and their ratio (the networks
issue's target: ours >= 0.8 x theirs on a 16-signal net).
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from typing import Any

import numpy as np

from cea_app.cli import OneLineParser

RESCO = {
    "cologne3": ("cologne3.rou.xml", 25200),
    "ingolstadt7": ("ingolstadt7.rou.xml", 57600),
    "grid4x4": ("grid4x4_1.rou.xml", 0),
    "arterial4x4": ("arterial4x4_1.rou.xml", 0),
}
"""RESCO nets with several signals: route file and begin (s)."""


def resco_files(net: str) -> tuple[str, str, int]:
    """Net file, route file and begin of a RESCO net in the installed sumo-rl wheel."""
    import importlib.util

    spec = importlib.util.find_spec("sumo_rl")
    assert spec is not None and spec.origin
    route, begin = RESCO[net]
    root = os.path.join(os.path.dirname(spec.origin), "nets", "RESCO", net)
    return os.path.join(root, f"{net}.net.xml"), os.path.join(root, route), begin


def run_theirs(net: str, route: str, begin: int, seconds: int, steps: int, seed: int) -> dict[str, float]:
    """``steps`` random network decisions on sumo-rl's multi-agent env (reset at each episode's end)."""
    from sumo_rl import SumoEnvironment

    env = SumoEnvironment(
        net_file=net, route_file=route, begin_time=begin, num_seconds=seconds, delta_time=5, yellow_time=2,
        min_green=5, single_agent=False, sumo_warnings=False, add_system_info=False, add_per_agent_info=False,
    )  # fmt: skip
    rng = np.random.default_rng(seed)
    try:
        t0 = time.perf_counter()
        env.reset(seed=seed)
        episodes = 0
        for _ in range(steps):
            acts = {ts: int(rng.integers(env.action_spaces(ts).n)) for ts in env.ts_ids}
            _, _, dones, _ = env.step(acts)
            if dones["__all__"]:
                episodes += 1
                env.reset(seed=seed + episodes)
        wall = time.perf_counter() - t0
    finally:
        env.close()
    return {"decisions_per_s": steps / wall, "wall_s": wall, "episodes": episodes}


def run_ours(net: str, route: str, begin: int, seconds: int, steps: int, seed: int) -> dict[str, float]:
    """``steps`` random network decisions through the stack (bridge, an agent and a trainer per signal)."""
    from cea_app.stack import StackConfig, run_in_process

    backend = {"net": net, "route": route, "begin": begin, "seconds": seconds, "signals": "all",
               "observation": "default", "reward": "diff-waiting-time", "action_mask": False}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="bench-network-") as tmp:
        cfg = StackConfig(env="sumo", algo="random", steps=steps, seed=seed, run_dir=tmp, backend=backend)
        t0 = time.perf_counter()
        summary = run_in_process(cfg, progress=False)
        wall = time.perf_counter() - t0
    bridge = summary["bridge"]
    run_s = float(bridge["run_s"])
    return {
        "decisions_per_s": int(bridge["steps"]) / run_s,
        "run_s": run_s,
        "wall_s": wall,
        "episodes": int(bridge["episodes"]),
        "fallbacks": int(bridge["network_fallbacks"]),
    }


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments."""
    p = OneLineParser(prog="bench_network.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--net", default="grid4x4", choices=list(RESCO))
    p.add_argument("--steps", type=int, default=720, help="network decisions per env per round (default 720)")
    p.add_argument("--seconds", type=int, default=3600, help="simulated seconds per episode (default 3600)")
    p.add_argument("--rounds", type=int, default=3, help="rounds, each env once per round (default 3)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.steps < 1 or args.rounds < 1 or args.seconds < 5:
        p.error("--steps and --rounds must be >= 1, --seconds >= 5")
    from sim_bridge.backends.sumo.config import resolve_sumo_home

    resolve_sumo_home()
    os.environ["LIBSUMO_AS_TRACI"] = "1"  # sumo-rl on libsumo, as ours
    net, route, begin = resco_files(args.net)
    rows: dict[str, list[float]] = {"ours": [], "sumo-rl": []}
    runners: dict[str, Any] = {"ours": run_ours, "sumo-rl": run_theirs}
    for r in range(args.rounds):
        for name, run in runners.items():
            res = run(net, route, begin, args.seconds, args.steps, args.seed + r)
            rows[name].append(res["decisions_per_s"])
            print(json.dumps({"round": r, "env": name, **{k: round(v, 3) for k, v in res.items()}}), flush=True)
    med = {k: statistics.median(v) for k, v in rows.items()}
    summary = {"net": args.net, "steps": args.steps, "rounds": args.rounds, "median_decisions_per_s": med}
    summary["ratio"] = round(med["ours"] / med["sumo-rl"], 3)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
