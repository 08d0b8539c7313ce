"""Time a learner's gradient step: the project's (FlatAdam) against torch's Adam, in one process.

Both agents are built from the same seed and fed the same random transitions; they give the same
weights bit for bit (``tests/unit/test_flat_adam.py``), so what differs is time only. The rounds
alternate between the two, so that a load that changes during the run touches both.

    python benchmarks/bench_update.py --algo rdqn --obs 40 --actions 4 --batch 128 --hidden 128
    python benchmarks/bench_update.py --algo ddpg --obs 3 --box 1 --batch 128 --hidden 128

Prints one JSON line: milliseconds per gradient step (median and minimum over the rounds) of each,
the CPU, and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics as st
import sys
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
import torch

from benchmarks.bench_flood import cpu_model
from cea_app.cli import OneLineParser
from cea_ros.core.agent import Transition
from cea_ros.core.factory import build_agent
from cea_ros.core.spaces import SpaceSpec

ALGOS = ("rdqn", "rdqn-per", "ddpg", "ddpg-per", "sac", "sac-per")


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algo", default="rdqn", choices=ALGOS, help="the learner (default rdqn)")
    p.add_argument("--obs", type=int, default=40, help="observation components (default 40: the SUMO traffic task)")
    p.add_argument("--actions", type=int, default=4, help="discrete actions (default 4)")
    p.add_argument("--box", type=int, default=0, help="box action size instead of discrete actions (ddpg, sac)")
    p.add_argument("--batch", type=int, default=128, help="batch size (default 128, the paper's)")
    p.add_argument("--hidden", type=int, default=128, help="hidden width (default 128, the paper's)")
    p.add_argument("--buffer", type=int, default=2000, help="random transitions in the buffer (default 2000)")
    p.add_argument("--steps", type=int, default=50, help="gradient steps per round (default 50)")
    p.add_argument("--rounds", type=int, default=8, help="rounds of each (default 8)")
    return p


def _agent(args: argparse.Namespace, space: SpaceSpec, reference: bool) -> Any:
    over: dict[str, Any] = {"batch_size": args.batch, "hidden": args.hidden, "warmup": 10**9}
    if args.algo.startswith("rdqn"):
        over.update(v_min=-30.0, v_max=0.0)
    agent: Any = build_agent(args.algo, space, seed=0, overrides=over)
    if reference:  # torch's own Adam over the same parameters (the code before FlatAdam)
        for name in ("optimizer", "actor_opt", "critic_opt"):
            opt = getattr(agent, name, None)
            if opt is not None:
                net = {"optimizer": "online", "actor_opt": "actor", "critic_opt": "critic"}[name]
                lr = opt.param_groups[0]["lr"]
                setattr(agent, name, torch.optim.Adam(getattr(agent, net).parameters(), lr=lr, foreach=True))
    rng = np.random.default_rng(0)
    for i in range(args.buffer):
        if space.discrete:
            a = np.array([float(rng.integers(space.action_n))])
        else:
            a = rng.uniform(-1.0, 1.0, size=space.action_size)
        o, o2 = rng.random(space.obs_size, dtype=np.float32), rng.random(space.obs_size, dtype=np.float32)
        agent.observe(Transition(o, a, -float(rng.random()), o2, False, i % 400 == 399))
    for _ in range(10):
        agent._gradient_step()
    return agent


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments."""
    args = build_parser().parse_args(argv)
    if min(args.obs, args.actions, args.batch, args.hidden, args.steps, args.rounds) < 1 or args.box < 0:
        print("bench_update.py: error: sizes must be >= 1 (--box >= 0)", file=sys.stderr)
        return 2
    if args.buffer < args.batch:
        print("bench_update.py: error: --buffer must be >= --batch", file=sys.stderr)
        return 2
    if args.box and args.algo.startswith("rdqn"):
        print("bench_update.py: error: --box is for ddpg and sac; rdqn takes --actions", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    if args.box:
        space = SpaceSpec(args.obs, "box", action_low=(-1.0,) * args.box, action_high=(1.0,) * args.box)
    else:
        if args.algo.startswith("ddpg"):
            print("bench_update.py: error: ddpg needs --box N", file=sys.stderr)
            return 2
        space = SpaceSpec(args.obs, "discrete", action_n=args.actions)
    agents = {"flat_adam": _agent(args, space, False), "torch_adam": _agent(args, space, True)}
    ms: dict[str, list[float]] = {k: [] for k in agents}
    for _ in range(args.rounds):
        for name, agent in agents.items():
            t0 = time.perf_counter()
            for _ in range(args.steps):
                agent._gradient_step()
            ms[name].append((time.perf_counter() - t0) * 1e3 / args.steps)
    out = {
        "algo": args.algo,
        "batch": args.batch,
        "hidden": args.hidden,
        **{f"{k}_ms_median": round(st.median(v), 3) for k, v in ms.items()},
        **{f"{k}_ms_min": round(min(v), 3) for k, v in ms.items()},
        "cpu": cpu_model(),
        "load": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
