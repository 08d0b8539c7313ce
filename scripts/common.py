"""Command-line pieces shared by the scripts: one-line argparse errors and the SUMO scenario flags."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from typing import Any


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line (``prog: error: ...``) with exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_sumo_args(p: argparse.ArgumentParser) -> None:
    """The SUMO scenario and task flags (used by the sumo env only); defaults are BackendOptions'."""
    from sim_bridge.backends import OBSERVATIONS, REWARDS, BackendOptions

    d = BackendOptions()
    g = p.add_argument_group("sumo scenario")
    g.add_argument("--net", default="", help="SUMO .net.xml (default: the project's 4-arm intersection)")
    g.add_argument("--route", default="", help="SUMO .rou.xml (required with --net)")
    g.add_argument("--begin", type=int, default=-1, help="episode start, s (default 1000; 0 with --net)")
    g.add_argument("--seconds", type=int, default=0, help="episode length, s (default 2000)")
    g.add_argument(
        "--reward",
        default=d.reward,
        choices=REWARDS,
        help=f"reward (default {d.reward}); halting, wait and delay are level rewards",
    )
    g.add_argument(
        "--observation",
        default=d.observation,
        choices=OBSERVATIONS,
        help=f"observation (default {d.observation}): sumo-rl's, or traffic (time in phase; "
        "queue, approaching vehicles and wait per lane within --detection-m)",
    )
    g.add_argument(
        "--detection-m",
        type=float,
        default=d.detection_m,
        help=f"metres before the stop line the traffic observation sees (default {d.detection_m:g})",
    )
    g.add_argument(
        "--action-mask",
        action="store_true",
        help="declare the feasible phases (the spec's action_mask): agents never ask for a refused change",
    )
    g.add_argument(
        "--min-phase-s",
        type=int,
        default=d.min_phase,
        help="seconds a phase is shown, yellow included, before SUMO accepts a change "
        "(default 0 = yellow 2 + min green 5)",
    )
    g.add_argument(
        "--max-green-s",
        type=int,
        default=d.max_green_s,
        help="safety layer: longest green, yellow included; then the longest-waiting phase (default 0 = none)",
    )
    g.add_argument(
        "--max-red-s",
        type=int,
        default=d.max_red_s,
        help="safety layer: longest a phase may wait for its green (default 0 = none)",
    )
    g.add_argument(
        "--demand-scale",
        type=float,
        default=d.demand_scale,
        help="the project's intersection: multiply its 4000 vehicles (congested: e.g. 1.5)",
    )
    g.add_argument(
        "--demand-per-episode",
        action="store_true",
        help="the project's intersection: draw each episode's demand from its seed",
    )
    g.add_argument("--traci", action="store_true", help="TraCI with a sumo subprocess instead of libsumo")
    g.add_argument("--scenario-dir", default="", help="cache folder of generated scenarios")


def sumo_backend_options(args: argparse.Namespace, controller_obs: bool = False) -> dict[str, Any]:
    """BackendOptions overrides for the flags of :func:`add_sumo_args` (only non-defaults)."""
    opts: dict[str, Any] = {
        "net": args.net,
        "route": args.route,
        "begin": args.begin,
        "seconds": args.seconds,
        "reward": args.reward,
        "use_libsumo": not args.traci,
        "scenario_dir": args.scenario_dir,
        "controller_obs": controller_obs,
        "observation": args.observation,
        "detection_m": args.detection_m,
        "action_mask": args.action_mask,
        "min_phase": args.min_phase_s,
        "max_green_s": args.max_green_s,
        "max_red_s": args.max_red_s,
        "demand_scale": args.demand_scale,
        "demand_per_episode": args.demand_per_episode,
    }
    from sim_bridge.backends import BackendOptions

    defaults = BackendOptions()
    return {k: v for k, v in opts.items() if v != getattr(defaults, k)}


def parse_set(items: Sequence[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` items -> config overrides (values parsed as JSON where they can be;
    ``cea.KEY`` goes to the nested ``cea`` dict). ValueError on a malformed item."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set wants KEY=VALUE, got {item!r}")
        try:
            value: Any = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if key.startswith("cea."):
            out.setdefault("cea", {})[key[4:]] = value
        else:
            out[key] = value
    return out
