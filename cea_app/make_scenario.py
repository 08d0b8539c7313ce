"""Generate the project's 4-arm intersection (node/edge/connection/signal/route files + netconvert).

    cea-make-scenario [--seed 0] [--cache-dir DIR] [--json]

Writes ``DIR/intersection-<key>/`` (default DIR: ~/.cache/cea-ros/scenarios) once per
configuration and prints where the net and route files are; the SUMO backend does the same on
first use, so running this is optional (e.g. to inspect the files or to pre-build a cache).
"""

from __future__ import annotations

import argparse
import json
import sys

from cea_app.cli import OneLineParser
from sim_bridge.scenarios.intersection import (
    EPISODE_BEGIN_S,
    EPISODE_SECONDS,
    IntersectionConfig,
    build_intersection,
    default_cache_dir,
)


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    d = IntersectionConfig()
    p = OneLineParser(prog="cea-make-scenario", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--seed", type=int, default=d.seed, help="demand seed (default 0)")
    p.add_argument("--vehicles", type=int, default=d.vehicles, help=f"vehicles (default {d.vehicles})")
    p.add_argument("--horizon", type=float, default=d.horizon_s, help=f"departure horizon, s (default {d.horizon_s:g})")
    p.add_argument("--straight", type=float, default=d.straight_share, help="share going straight (default 0.75)")
    p.add_argument("--cache-dir", default="", help=f"output folder (default {default_cache_dir()})")
    p.add_argument("--json", action="store_true", help="print the paths as one JSON object")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments, 1 if netconvert fails."""
    args = build_parser().parse_args(argv)
    try:
        cfg = IntersectionConfig(
            seed=args.seed, vehicles=args.vehicles, horizon_s=args.horizon, straight_share=args.straight
        )
    except ValueError as exc:
        print(f"cea-make-scenario: error: {exc}", file=sys.stderr)
        return 2
    try:
        files = build_intersection(cfg, args.cache_dir or None)
    except RuntimeError as exc:
        print(f"cea-make-scenario: error: {exc}", file=sys.stderr)
        return 1
    out = {
        "net": str(files.net),
        "route": str(files.route),
        "folder": str(files.folder),
        "ts_id": files.ts_id,
        "begin": EPISODE_BEGIN_S,
        "seconds": EPISODE_SECONDS,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"net:   {files.net}\nroute: {files.route}\nsignal {files.ts_id}; episodes from {EPISODE_BEGIN_S} s "
            f"for {EPISODE_SECONDS} s (run_baselines.py/run_stack.py use this scenario by default)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
