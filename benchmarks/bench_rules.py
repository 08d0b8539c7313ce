"""Search simple signal rules on the project's intersection: how low can a hand-made rule go?

    python benchmarks/bench_rules.py --grid '[[20, 20, 0, 0], [15, 15, 1.0, 0]]' [--demand-scale 2.0]

A rule keeps the green for ``min_through_s`` (the through phases) or ``min_left_s`` (the left-turn
phases), then gives it to the phase with the largest score if that beats the green's: a phase's
score is its halting vehicles (``ctl:queue``) plus ``wait_weight`` x its vehicles' summed wait /
60 s; the green phase also counts ``hold_weight`` x its approaching (moving) vehicles, a gap-out
rule. ``[20, 20, 0, 0]`` is longest-queue with a 20 s minimum phase. Each rule runs one greedy
episode on every evaluation seed (``cea-evaluate``'s), per-episode demand; one JSON line
per rule. The lanes a phase serves are the project's intersection's (4 arms, 4 lanes each, lane 3
the left-turn lane): other nets are refused.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence

import numpy as np

from cea_app.cli import OneLineParser
from cea_app.evaluate import EVAL_SEEDS, run_episode, summarise

PHASE_LANES = {
    0: [f"{a}_in_{i}" for a in ("north", "south") for i in range(4)],
    1: [f"{a}_in_3" for a in ("north", "south")],
    2: [f"{a}_in_{i}" for a in ("east", "west") for i in range(4)],
    3: [f"{a}_in_3" for a in ("east", "west")],
}
"""Incoming lanes of each green phase of the project's intersection (0, 2 through; 1, 3 left)."""


def rule(labels: Sequence[str], params: Sequence[float], detection_m: float) -> Callable[[np.ndarray], np.ndarray]:
    """The policy of one rule ``[min_through_s, min_left_s, hold_weight, wait_weight]``."""
    min_through, min_left, hold_w, wait_w = (float(x) for x in params)
    ix = {label: i for i, label in enumerate(labels)}
    if any(f"queue:{lane}" not in ix for lanes in PHASE_LANES.values() for lane in lanes):
        raise ValueError("bench_rules knows the project's intersection only (no --net)")
    queue = [ix[f"ctl:queue:{k}"] for k in range(4)]
    approach = {k: [ix[f"approach:{lane}"] for lane in v] for k, v in PHASE_LANES.items()}
    wait = {k: [ix[f"wait:{lane}"] for lane in v] for k, v in PHASE_LANES.items()}
    cap = detection_m / 7.5  # the traffic observation's scale: cars the range holds
    elapsed, min_green = ix["ctl:elapsed"], ix["min_green"]

    def act(obs: np.ndarray) -> np.ndarray:
        cur = int(np.argmax(obs[:4]))
        if obs[elapsed] < (min_left if cur in (1, 3) else min_through) or obs[min_green] < 0.5:
            return np.array([float(cur)])
        score = np.array([obs[queue[k]] + wait_w * obs[wait[k]].sum() * cap * 100 / 60 for k in range(4)])
        score[cur] += hold_w * obs[approach[cur]].sum() * cap
        best = max((k for k in range(4) if k != cur), key=lambda k: score[k])
        return np.array([float(best if score[best] > score[cur] else cur)])

    return act


def main(argv: list[str] | None = None) -> int:
    """Evaluate every rule of ``--grid``; one JSON line each."""
    p = OneLineParser(prog="bench_rules.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--grid", required=True, help="JSON list of [min_through_s, min_left_s, hold_weight, wait_weight]")
    p.add_argument("--demand-scale", type=float, default=1.0)
    p.add_argument("--detection-m", type=float, default=300.0)
    args = p.parse_args(argv)
    try:
        grid = json.loads(args.grid)
        if not all(isinstance(g, list) and len(g) == 4 for g in grid):
            raise ValueError
    except ValueError:
        p.error("--grid wants a JSON list of 4-number lists, e.g. '[[20, 20, 0, 0]]'")
    from sim_bridge.backends import SumoOptions, make_backend

    for params in grid:
        backend = make_backend(
            "sumo",
            SumoOptions(
                controller_obs=True,
                observation="traffic",
                action_mask=True,
                demand_per_episode=True,
                detection_m=args.detection_m,
                demand_scale=args.demand_scale,
            ),
        )
        try:
            act = rule(backend.spec.obs_labels, params, args.detection_m)
            s = summarise(str(params), [run_episode(backend, act, seed) for seed in EVAL_SEEDS])
        finally:
            backend.close()
        keys = ("trip_delay", "mean_waiting_time", "arrived_total", "switches_per_hour", "mean_green_s")
        print(json.dumps({"rule": params, **{k: round(s[k], 2) for k in keys}}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
