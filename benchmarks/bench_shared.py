"""The shared learner's cost per network decision at 1, 3, 7 and 16 signals (no ROS, no SUMO).

    python -m benchmarks.bench_shared --signals 1,3,7,16 --decisions 300

The signals' spaces are those of the RESCO nets with that many signals (cologne1, cologne3,
ingolstadt7, grid4x4: each signal's observation and phase count under the ``traffic`` preset,
read from the nets through the network backend), a random observation each decision. One
network decision is every signal's ``act``, ``observe`` and ``update`` (Rainbow, the ``traffic``
preset's settings, learning from the first decision: warmup 1), learning once per decision or once
per transition (``--updates``). Prints the mean milliseconds per decision (after 50 decisions to
warm up) and per signal, one JSON line per count and cadence.
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any

import numpy as np

from cea_app.cli import OneLineParser

NETS = {1: "cologne1", 3: "cologne3", 7: "ingolstadt7", 16: "grid4x4"}
"""Signal count -> the RESCO net whose signals' spaces are used."""


def net_spaces(net: str) -> dict[str, Any]:
    """The ``traffic`` task's spaces of every signal of a RESCO net (by namespace)."""
    from benchmarks.bench_network import RESCO, resco_files
    from cea_ros.nodes.convert import space_from_spec
    from sim_bridge.backends import make_network_backend

    if net == "cologne1":
        import importlib.util
        import os

        spec = importlib.util.find_spec("sumo_rl")
        assert spec is not None and spec.origin
        root = os.path.join(os.path.dirname(spec.origin), "nets", "RESCO", net)
        files = (os.path.join(root, f"{net}.net.xml"), os.path.join(root, f"{net}.rou.xml"), 25200)
    else:
        assert net in RESCO
        files = resco_files(net)
    options = {"net": files[0], "route": files[1], "begin": files[2], "seconds": 60, "signals": "all",
               "observation": "traffic", "action_mask": True, "reward": "halting", "detection_m": 300.0}  # fmt: skip
    backend = make_network_backend("sumo", options)
    try:
        return {ns: space_from_spec(s) for ns, s in backend.specs.items()}
    finally:
        backend.close()


def per_decision_ms(spaces: dict[str, Any], decisions: int, seed: int, updates: str = "decision") -> float:
    """Mean milliseconds of one network decision of the shared learner over ``spaces``."""
    import torch

    from cea_app.presets import hyperparameters
    from cea_ros.core.agent import Transition
    from cea_ros.core.factory import build_agent
    from cea_ros.core.shared import SharedLearner, padded_space

    torch.set_num_threads(1)
    overrides = {**hyperparameters("rdqn", "traffic", "sumo"), "warmup": 1}
    learner = SharedLearner(build_agent("rdqn", padded_space(spaces), seed, overrides), spaces, updates)
    views = {ns: learner.view(ns) for ns in spaces}
    rng = np.random.default_rng(seed)
    obs: dict[str, np.ndarray] = {ns: rng.random(s.obs_size) for ns, s in spaces.items()}
    times = []
    for d in range(decisions + 50):
        t0 = time.perf_counter()
        acts = {ns: v.act(obs[ns]) for ns, v in views.items()}
        nxt: dict[str, np.ndarray] = {ns: rng.random(s.obs_size) for ns, s in spaces.items()}
        for ns, v in views.items():
            v.observe(Transition(obs[ns], acts[ns], float(rng.normal()), nxt[ns], False, False))
            v.update()
        obs = nxt
        if d >= 50:
            times.append(time.perf_counter() - t0)
    return 1e3 * float(np.mean(times))


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments."""
    p = OneLineParser(prog="bench_shared.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--signals", default="1,3,7,16", help=f"signal counts among {sorted(NETS)} (default all)")
    p.add_argument("--decisions", type=int, default=300, help="timed network decisions per count (default 300)")
    p.add_argument("--updates", default="decision,transition", help="the learner's update cadences (default both)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        counts = [int(x) for x in args.signals.split(",")]
    except ValueError:
        p.error(f"--signals takes counts like 1,3, got {args.signals!r}")
    if any(n not in NETS for n in counts) or args.decisions < 1:
        p.error(f"--signals among {sorted(NETS)}, --decisions >= 1")
    from sim_bridge.backends.sumo.config import resolve_sumo_home

    resolve_sumo_home()
    for n in counts:
        spaces = net_spaces(NETS[n])
        for updates in args.updates.split(","):
            ms = per_decision_ms(spaces, args.decisions, args.seed, updates)
            row = {"signals": len(spaces), "net": NETS[n], "updates": updates, "ms_per_decision": round(ms, 3)}
            print(json.dumps({**row, "ms_per_signal": round(ms / len(spaces), 3)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
