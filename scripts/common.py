"""Command-line pieces shared by the scripts: one-line argparse errors and the SUMO scenario flags."""

from __future__ import annotations

import argparse
import json
from typing import Any, Sequence


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line (``prog: error: ...``) with exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_sumo_args(p: argparse.ArgumentParser) -> None:
    """``--net --route --begin --seconds --reward --traci --scenario-dir`` (used by the sumo env only)."""
    g = p.add_argument_group("sumo scenario")
    g.add_argument("--net", default="", help="SUMO .net.xml (default: the project's 4-arm intersection)")
    g.add_argument("--route", default="", help="SUMO .rou.xml (required with --net)")
    g.add_argument("--begin", type=int, default=-1, help="episode start, s (default 1000; 0 with --net)")
    g.add_argument("--seconds", type=int, default=0, help="episode length, s (default 2000)")
    g.add_argument("--reward", default="diff-waiting-time",
                   help="diff-waiting-time (default), queue, pressure or average-speed")
    g.add_argument("--traci", action="store_true", help="TraCI with a sumo subprocess instead of libsumo")
    g.add_argument("--scenario-dir", default="", help="cache folder of generated scenarios")


def sumo_backend_options(args: argparse.Namespace, controller_obs: bool = False) -> dict[str, Any]:
    """BackendOptions overrides for the flags of :func:`add_sumo_args` (only non-defaults)."""
    opts: dict[str, Any] = {
        "net": args.net, "route": args.route, "begin": args.begin, "seconds": args.seconds,
        "reward": args.reward, "use_libsumo": not args.traci, "scenario_dir": args.scenario_dir,
        "controller_obs": controller_obs,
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
