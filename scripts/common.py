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


SUMO_FLAGS: dict[str, str] = {
    "net": "--net",
    "route": "--route",
    "begin": "--begin",
    "seconds": "--seconds",
    "reward": "--reward",
    "observation": "--observation",
    "detection_m": "--detection-m",
    "action_mask": "--action-mask",
    "min_phase": "--min-phase-s",
    "max_green_s": "--max-green-s",
    "max_red_s": "--max-red-s",
    "demand_scale": "--demand-scale",
    "demand_per_episode": "--demand-per-episode",
    "use_libsumo": "--traci",
    "scenario_dir": "--scenario-dir",
}
"""SumoOptions field -> its command-line flag (``--traci`` sets ``use_libsumo`` False). The flags'
types, defaults and help come from the dataclass; the fields not listed here are not flags."""


def _help(doc: str) -> str:
    """A field's docstring as command-line help: its first sentence, ``None:`` read as the default,
    the fields it names (``net`` or snake_case) written as their flags."""
    import re

    flags = {**SUMO_FLAGS, "episode_steps": "--episode-steps"}
    text = doc.split(". ")[0].rstrip(".").replace("None:", "default:")
    text = re.sub(r"``([a-z_]+)``", lambda m: flags.get(m[1], m[1]), text)
    return re.sub(r"\b[a-z]+(?:_[a-z]+)+\b", lambda m: flags.get(m[0], m[0]), text).replace("``", "")


def add_sumo_args(p: argparse.ArgumentParser) -> None:
    """The SUMO scenario and task flags (used by the sumo env only), derived from SumoOptions:
    each flag's type, default and help are its field's."""
    import dataclasses
    import typing

    from node_common.docs import field_docs
    from sim_bridge.backends import OBSERVATIONS, REWARDS, SumoOptions

    docs = field_docs(SumoOptions)
    hints = typing.get_type_hints(SumoOptions)
    fields = {f.name: f for f in dataclasses.fields(SumoOptions)}
    choices: dict[str, Sequence[str]] = {"reward": REWARDS, "observation": OBSERVATIONS}
    g = p.add_argument_group("sumo scenario")
    for name, flag in SUMO_FLAGS.items():
        default = fields[name].default
        help_ = _help(docs.get(name, ""))
        if name == "use_libsumo":
            g.add_argument(
                flag, dest=name, action="store_false", help="TraCI with a sumo subprocess instead of libsumo"
            )
        elif hints[name] is bool:
            g.add_argument(flag, dest=name, action="store_true", help=help_)
        else:
            kind = next(t for t in (int, float, str) if t in (hints[name], *typing.get_args(hints[name])))
            shown = "" if default in (None, "") else f" (default {default})"
            metavar = None if name in choices else name.upper()
            g.add_argument(
                flag,
                dest=name,
                type=kind,
                default=default,
                choices=choices.get(name),
                metavar=metavar,
                help=help_ + shown,
            )


def sumo_backend_options(args: argparse.Namespace, controller_obs: bool = False) -> dict[str, Any]:
    """SumoOptions overrides for the flags of :func:`add_sumo_args` (only the non-defaults)."""
    from sim_bridge.backends import SumoOptions

    defaults = SumoOptions()
    opts = {name: getattr(args, name) for name in SUMO_FLAGS}
    opts["controller_obs"] = controller_obs
    return {k: v for k, v in opts.items() if v != getattr(defaults, k)}


def backend_overrides(args: argparse.Namespace, controller_obs: bool = False) -> dict[str, Any]:
    """The options ``--env`` gets from the command line: ``--episode-steps`` when given, and the
    SUMO flags for sumo. ValueError when a SUMO flag is given for another env."""
    opts: dict[str, Any] = {} if args.episode_steps is None else {"episode_steps": args.episode_steps}
    sumo = sumo_backend_options(args, controller_obs)
    if args.env == "sumo":
        return opts | sumo
    given = [SUMO_FLAGS[k] for k in sumo if k in SUMO_FLAGS]
    if given:
        raise ValueError(f"{given[0]} is a SUMO flag; --env {args.env} takes --episode-steps only")
    return opts


def add_rollout_args(p: argparse.ArgumentParser) -> None:
    """What SUMO rollouts (``SumoBackend.rollout_costs``) count (``--rollout-cost``) and how long
    their longest-queue continuation keeps a phase (``--continuation-min-phase-s``)."""
    from sim_bridge.backends.sumo import ROLLOUT_COSTS

    p.add_argument(
        "--rollout-cost",
        choices=ROLLOUT_COSTS,
        default=ROLLOUT_COSTS[0],
        help="rollouts count vehicle-seconds halted on the incoming lanes (halted), or lost against the "
        f"speed limit on the incoming and outgoing lanes (delay); default {ROLLOUT_COSTS[0]}",
    )
    p.add_argument(
        "--continuation-min-phase-s",
        type=float,
        default=None,
        metavar="S",
        help="rollouts: seconds the longest-queue continuation keeps a phase (default --min-phase-s, "
        "else longest-queue's own 20)",
    )


def continuation_min_phase_s(args: argparse.Namespace) -> float:
    """The rollouts' continuation minimum phase for the flags of :func:`add_rollout_args` and
    :func:`add_sumo_args`; ValueError when it is not positive."""
    from cea_ros.core.controllers import DEFAULT_MIN_PHASE_S

    value = args.continuation_min_phase_s
    if value is None:
        value = float(args.min_phase) if args.min_phase else DEFAULT_MIN_PHASE_S
    if not value > 0:
        raise ValueError(f"--continuation-min-phase-s must be > 0 s, got {value}")
    return float(value)


def parse_seeds(text: str) -> list[int]:
    """``--seeds``: ``1-7`` or ``42,43`` or both, comma-separated (``30000-30023,30100-30123``)
    -> the seeds in that order; ValueError on anything else."""
    seeds: list[int] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"--seeds must look like 1-7, 42,43 or both, got {text!r}")
        seeds.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    if not seeds:
        raise ValueError(f"--seeds must look like 1-7, 42,43 or both, got {text!r}")
    return seeds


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
