"""Greedy evaluation on a network (``--signals all``): every signal under a controller of the same kind.

``cea-evaluate --signals all --net N --route R --controller max-pressure`` runs the classical
controller on every signal (each with its own phases); ``--checkpoint RUN`` of a network run (its
``RUN/<entity>`` folders) runs each signal's own learner, at every step checkpoint all entities
have; ``--policy F.py:NAME`` gets each signal's spec. Per episode (one per evaluation seed, the
same demand for every controller): the net's ``trip_delay`` (every vehicle of the net, unfinished
and never-inserted included), ``mean_waiting_time``, ``arrived_total`` / ``departed_total``, and
per signal its mean queue (``mean_stopped``), ``switches_per_hour`` and ``longest_green_s``
(the summary gives their mean and the lowest switch rate over the signals).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

Policy = Callable[[np.ndarray], np.ndarray]

NETWORK_KEYS = (
    "trip_delay",
    "mean_waiting_time",
    "arrived_total",
    "departed_total",
    "switches_per_hour",
    "min_switches_per_hour",
    "longest_green_s",
    "mean_stopped",
    "return",
)
"""Per-episode figures of a network, averaged over the seeds in the summary row (switches,
longest green, queue and return: the mean over the signals)."""


def run_network_episode(backend: Any, policies: Mapping[str, Policy], seed: int) -> dict[str, Any]:
    """One greedy episode of the whole net seeded ``seed``, each signal acting with its policy."""
    obs = backend.reset(seed)
    names = list(backend.specs)
    returns = dict.fromkeys(names, 0.0)
    queue = dict.fromkeys(names, 0.0)
    wait_sum, steps, done = 0.0, 0, False
    last: dict[str, Any] = {}
    while not done:
        last = backend.step({ns: policies[ns](obs[ns]) for ns in names})
        obs = {ns: r.observation for ns, r in last.items()}
        steps += 1
        for ns, r in last.items():
            returns[ns] += r.reward
            queue[ns] += r.metrics.get("mean_stopped", 0.0)
        first = last[names[0]]
        wait_sum += first.metrics.get("mean_waiting_time", 0.0)
        done = first.terminated or first.truncated
    m = last[names[0]].metrics
    switches = {ns: float(last[ns].metrics["switches_per_hour"]) for ns in names}
    per_signal = {
        ns: {
            "switches_per_hour": switches[ns],
            "longest_green_s": float(last[ns].metrics["longest_green_s"]),
            "mean_stopped": queue[ns] / max(1, steps),
            "return": returns[ns],
        }
        for ns in names
    }
    return {
        "trip_delay": float(m["trip_delay"]),
        "mean_waiting_time": wait_sum / max(1, steps),
        "arrived_total": float(m["arrived_total"]),
        "departed_total": float(m["departed_total"]),
        "switches_per_hour": float(np.mean(list(switches.values()))),
        "min_switches_per_hour": float(min(switches.values())),
        "longest_green_s": float(np.mean([p["longest_green_s"] for p in per_signal.values()])),
        "mean_stopped": float(np.mean([p["mean_stopped"] for p in per_signal.values()])),
        "return": float(np.mean(list(returns.values()))),
        "signals": per_signal,
    }


def summarise_network(name: str, rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Mean over the seeds (and the min/max of the trip delay)."""
    out: dict[str, Any] = {"controller": name, "episodes": len(rows)}
    for k in NETWORK_KEYS:
        out[k] = float(np.mean([r[k] for r in rows]))
    delays = [r["trip_delay"] for r in rows]
    out["trip_delay_min"], out["trip_delay_max"] = float(min(delays)), float(max(delays))
    return out


def common_checkpoints(folders: Mapping[str, Path]) -> list[str]:
    """The step checkpoint names every entity has, in step order (ValueError when there is none)."""
    names: set[str] | None = None
    for folder in folders.values():
        mine = {p.name for p in (folder / "checkpoints").glob("step-*.ckpt")}
        names = mine if names is None else names & mine
    if not names:
        raise ValueError(f"the entities of {', '.join(map(str, folders.values()))} share no step checkpoint")
    return sorted(names, key=lambda n: int(re.sub(r"\D", "", n) or 0))


def bare_namespace(ns: str) -> str:
    """The entity's name (a run's namespace ``/<base>/<name>``, the backend's ``<name>``)."""
    return ns.rstrip("/").rsplit("/", 1)[-1]


def load_shared_policies(files: Mapping[str, Path], specs: Mapping[str, Any]) -> dict[str, Policy]:
    """Each entity's greedy policy from a shared learner's checkpoints (``files``, by entity name);
    empty when they are an independent learner's. One learner, restored from the first file."""
    from cea_ros.core.checkpoint import Envelope
    from cea_ros.core.factory import build_agent
    from cea_ros.core.shared import SharedLearner, padded_space
    from cea_ros.nodes.convert import space_from_spec

    first = next(iter(files.values()))
    state = Envelope.unpack(first.read_bytes())
    record = state.agent.get("shared")
    if not record:
        return {}
    order = [bare_namespace(ns) for ns in record["entities"]]
    if sorted(order) != sorted(specs):
        raise ValueError(f"{first} shares a learner among {order}; the net's signals are {sorted(specs)}")
    spaces = {ns: space_from_spec(specs[ns]) for ns in order}
    config = {k: v for k, v in state.agent["config"].items() if k != "per"}
    if state.agent.get("augmenter") is not None:  # the STA comes from the checkpoint, not its file
        config["cea"] = {**state.agent["augmenter"]["config"], "sta_file": ""}
    learner = SharedLearner(build_agent(state.algo, padded_space(spaces), 0, config), spaces)
    learner.view(order[0]).load_state_dict({**state.agent, "shared": {**record, "entities": order}})
    return {ns: greedy(learner.view(ns)) for ns in order}


def greedy(agent: Any) -> Policy:
    """The agent's greedy action for an observation."""
    return lambda obs: agent.act(obs, explore=False)


def evaluate_network(args: Any, options: dict[str, Any], seeds: Sequence[int]) -> int:
    """``cea-evaluate`` on a network (see the module docstring); 0, or 2 with one line on bad input."""
    import csv
    import sys

    from cea_app.evaluate import load_checkpoint_policy, load_policy
    from cea_app.stack.config import network_entities
    from cea_ros.core.controllers import build_controller
    from cea_ros.episode_recorder import held_one_green
    from cea_ros.nodes.convert import space_from_spec
    from sim_bridge.backends import make_network_backend

    if args.lookahead is not None:
        print("cea-evaluate: error: --lookahead plans for one signal; leave --signals all out", file=sys.stderr)
        return 2
    try:
        backend = make_network_backend("sumo", options)
    except ValueError as exc:
        print(f"cea-evaluate: error: {exc}", file=sys.stderr)
        return 2
    curve: list[tuple[str, dict[str, Any]]] = []
    try:
        specs = backend.specs
        sets: list[tuple[str, dict[str, Policy]]] = []
        if args.controller:
            agents = {
                ns: build_controller(args.controller, space_from_spec(s), 0, min_phase_s=args.controller_min_phase_s)
                for ns, s in specs.items()
            }
            sets = [(args.controller, {ns: greedy(a) for ns, a in agents.items()})]
        elif args.policy:
            sets = [(args.policy, {ns: load_policy(args.policy, s, args.policy_arg) for ns, s in specs.items()})]
        else:
            run = Path(args.checkpoint)
            folders = {bare_namespace(ns): f for ns, f in network_entities(run).items()}
            if set(folders) != set(specs):
                raise ValueError(f"{run} has learners for {sorted(folders)}, the net's signals are {sorted(specs)}")
            for name in common_checkpoints(folders):
                files = {ns: folders[ns] / "checkpoints" / name for ns in specs}
                shared = load_shared_policies(files, specs)
                sets.append((name, shared or {ns: load_checkpoint_policy(files[ns], specs[ns]) for ns in specs}))
        for name, policies in sets:
            rows = []
            for seed in seeds:
                row = {"controller": name, "seed": seed, **run_network_episode(backend, policies, seed)}
                rows.append(row)
                for ns, part in row["signals"].items():
                    stuck = held_one_green(
                        {**part, "seed": seed, "mean_waiting_time": row["mean_waiting_time"]}, f"{name} {ns}"
                    )
                    if stuck:
                        print(f"cea-evaluate: warning: {stuck}", file=sys.stderr)
                if args.json:
                    print(json.dumps(row), flush=True)
            s = summarise_network(name, rows)
            curve.append((name, s))
            spread = f"{s['trip_delay_min']:.1f}-{s['trip_delay_max']:.1f}"
            print(
                json.dumps({"summary": True, **s})
                if args.json
                else f"{name}: network delay {s['trip_delay']:.2f} s ({spread})"
                f"  wait {s['mean_waiting_time']:.2f} s  arrived {s['arrived_total']:.0f}/{s['departed_total']:.0f}"
                f"  switches/h {s['switches_per_hour']:.0f} (lowest signal {s['min_switches_per_hour']:.0f})"
                f"  queue {s['mean_stopped']:.2f} per lane",
                flush=True,
            )
    except (ValueError, KeyError) as exc:
        print(f"cea-evaluate: error: {exc}", file=sys.stderr)
        return 2
    finally:
        backend.close()
    if args.checkpoint:
        with open(Path(args.checkpoint) / "eval_curve.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["checkpoint", "step", *NETWORK_KEYS, "trip_delay_min", "trip_delay_max"])
            w.writeheader()
            for name, s in curve:
                step = int(re.sub(r"\D", "", Path(name).stem) or 0)
                w.writerow({"checkpoint": name, "step": step, **{k: s[k] for k in w.fieldnames if k in s}})
    return 0
