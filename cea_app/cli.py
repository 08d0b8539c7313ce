"""Command-line pieces shared by the scripts: one-line argparse errors and the SUMO scenario flags."""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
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
    "detection": "--detection",
    "action_mask": "--action-mask",
    "min_phase": "--min-phase-s",
    "max_green_s": "--max-green-s",
    "max_red_s": "--max-red-s",
    "demand_scale": "--demand-scale",
    "demand_per_episode": "--demand-per-episode",
    "use_libsumo": "--traci",
    "scenario_dir": "--scenario-dir",
    "scenario": "--scenario",
    "signals": "--signals",
}
"""SumoOptions field -> its command-line flag (``--traci`` sets ``use_libsumo`` False). The flags'
types, defaults and help come from the dataclass; the fields not listed here are not flags."""


def _help(doc: str) -> str:
    """A field's docstring as command-line help: its first sentence, ``None:`` read as the default,
    the fields it names (``net`` or snake_case) written as their flags."""
    import re

    flags = {**SUMO_FLAGS, **STACK_FLAGS, "episode_steps": "--episode-steps"}
    text = doc.split(". ")[0].rstrip(".").replace("None:", "default:")
    text = re.sub(r"``([a-z_]+)``", lambda m: flags.get(m[1], m[1]), text)
    return re.sub(r"\b[a-z]+(?:_[a-z]+)+\b", lambda m: flags.get(m[0], m[0]), text).replace("``", "")


STACK_FLAGS: dict[str, str] = {
    "steps": "--steps",
    "episodes": "--episodes",
    "seed": "--seed",
    "run_dir": "--run-dir",
    "ns": "--ns",
    "mode": "--mode",
    "checkpoint_every": "--checkpoint-every",
    "keep_last": "--keep-last",
    "eval_every": "--eval-every",
    "processes": "--processes",
    "executor": "--executor",
    "sim_time": "--sim-time",
    "exclusive_roles": "--exclusive-roles",
    "learners": "--learners",
    "bridges": "--bridges",
}
"""StackConfig field -> its ``cea-train`` flag; type, default and help come from the dataclass. The
fields not listed are set from other flags (``--env``, ``--algo``, ``--set``, ``--resume``,
``--checkpoint``, the SUMO flags) or recorded only (``preset``)."""


def add_sumo_args(p: argparse.ArgumentParser) -> None:
    """``--preset`` and ``--config`` (:mod:`cea_app.presets`), then the SUMO scenario and task flags
    (used by the sumo env only), derived from SumoOptions: each flag's type and help are its
    field's. A flag left out is None here: the preset's, the file's or the field's default applies."""
    from cea_app.presets import task_names
    from sim_bridge.backends import DETECTIONS, OBSERVATIONS, REWARDS, SumoOptions
    from sim_bridge.backends.options import SIGNALS
    from sim_bridge.config import EPISODE_SEEDS
    from sim_bridge.scenarios.intersection import SCENARIOS

    t = p.add_argument_group("task")
    t.add_argument(
        "--preset",
        default=None,
        metavar="NAME",
        help=f"task preset, one of {', '.join(task_names())} (default with --env sumo: traffic, the recommended "
        "task; cea-presets lists them)",
    )
    t.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="a YAML file of task (and agent) settings, in a preset's form, e.g. a run's RUN_DIR/config.yaml",
    )
    t.add_argument(
        "--episode-seeds",
        default=None,
        choices=EPISODE_SEEDS,
        help="varied: episode k from seed + k (new traffic each episode; the default); fixed: every episode "
        "replays the scenario of --seed (the paper preset's)",
    )
    g = p.add_argument_group("sumo scenario")
    choices: dict[str, Sequence[str]] = {
        "reward": REWARDS,
        "observation": OBSERVATIONS,
        "detection": DETECTIONS,
        "scenario": tuple(SCENARIOS),
        "signals": SIGNALS,
    }
    add_field_flags(g, SumoOptions, SUMO_FLAGS, choices, unset=True)


def add_field_flags(
    g: Any, cls: type, flags: dict[str, str], choices: dict[str, Sequence[str]] | None = None, unset: bool = False
) -> None:
    """One flag per field of the dataclass ``cls`` named in ``flags`` (field -> flag): its type,
    default and help (the field's docstring) are the field's. ``unset``: every flag defaults to None
    (a preset or a file then fills what is left out; the help still shows the field's default).
    A bool field is a switch (``use_libsumo`` is ``--traci``, which turns it off)."""
    import typing

    from node_common.docs import field_docs

    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    choices = choices or {}
    for name, flag in flags.items():
        default = fields[name].default
        help_ = _help(docs.get(name, ""))
        if name == "use_libsumo":
            g.add_argument(
                flag,
                dest=name,
                action="store_false",
                default=None,
                help="TraCI with a sumo subprocess instead of libsumo",
            )
        elif hints[name] is bool:
            g.add_argument(flag, dest=name, action="store_true", default=None if unset else default, help=help_)
        else:
            kind = next(t for t in (int, float, str) if t in (hints[name], *typing.get_args(hints[name])))
            shown = "" if default in (None, "") else f" (default {default})"
            metavar = None if name in choices else name.upper()
            g.add_argument(
                flag,
                dest=name,
                type=kind,
                default=None if unset else default,
                choices=choices.get(name),
                metavar=metavar,
                help=help_ + shown,
            )


@dataclasses.dataclass(frozen=True)
class ResolvedTask:
    """What a command runs: the env, its options and the agent's settings, from the preset, the
    ``--config`` file and the flags (:mod:`cea_app.presets` gives the precedence)."""

    env: str
    """The simulator."""
    options: dict[str, Any]
    """Options of ``env`` that differ from its dataclass's defaults or were set."""
    algo: str
    """The algo the command runs (``auto`` unless a flag or the file names one)."""
    overrides: dict[str, Any]
    """Algorithm overrides: the hyperparameter preset, the file's, then ``--set``."""
    preset: str
    """The task preset applied ("" for none)."""
    episode_seeds: str = "varied"
    """How the bridge seeds episodes: ``varied`` (seed + k) or ``fixed`` (every one with the seed)."""


def flag_options(args: argparse.Namespace) -> dict[str, Any]:
    """The SUMO options given as flags (those left out are not in it)."""
    return {name: getattr(args, name) for name in SUMO_FLAGS if getattr(args, name, None) is not None}


def resolve_task(args: argparse.Namespace, env: str | None = None, controller_obs: bool = False) -> ResolvedTask:
    """The task and agent settings of a command from ``--preset`` / ``--config`` / its flags.

    ``env``: the command's env when it has no ``--env`` flag (sumo for the evaluation commands).
    ValueError, one line, for an unknown preset, a bad file, a preset of another env, or a SUMO flag
    given for another env."""
    from cea_app.presets import (
        DEFAULT_PRESET,
        INTERSECTION_ONLY,
        check_options,
        hyperparameters,
        load_preset,
        merge,
        non_default,
        read_config_file,
        resolve_auto,
    )

    config = read_config_file(Path(args.config)) if getattr(args, "config", None) else None
    given_env = env or getattr(args, "env", None)
    if config is not None and given_env and config.env != given_env:
        raise ValueError(f"--config {args.config} is a task of env {config.env}, not of --env {given_env}")
    wanted = given_env or (config.env if config else None)
    preset = load_preset(args.preset, wanted) if getattr(args, "preset", None) else None
    chosen = wanted or (preset.env if preset else None) or "fake"
    if preset is None and config is None and chosen in DEFAULT_PRESET:
        preset = load_preset(DEFAULT_PRESET[chosen])
    flags = flag_options(args)
    if flags and chosen != "sumo":
        raise ValueError(f"{SUMO_FLAGS[next(iter(flags))]} is a SUMO flag; --env {chosen} takes --episode-steps only")
    if getattr(args, "episode_steps", None) is not None:
        flags["episode_steps"] = args.episode_steps
    if controller_obs:
        flags["controller_obs"] = True
    from_preset = dict(preset.options) if preset else {}
    from_config = dict(config.options) if config else {}
    # the project's intersection only: not for a net by path (a net given here leaves out what the
    # layers below it set of these; a flag of them beside --net is still refused)
    for layer, net in ((from_preset, from_config.get("net") or flags.get("net")), (from_config, flags.get("net"))):
        if net:
            for key in INTERSECTION_ONLY:
                layer.pop(key, None)
    options = {**from_preset, **from_config, **check_options(chosen, flags, "flags")}
    options = non_default(chosen, options)
    algo = getattr(args, "algo", None) or (config.algo if config else "") or "auto"
    hyper = hyperparameters(resolve_auto(algo, chosen), preset.name, chosen) if preset and algo != "random" else {}
    overrides = merge(merge(hyper, config.overrides if config else {}), parse_set(getattr(args, "set", None) or []))
    seeds = (
        getattr(args, "episode_seeds", None)
        or (config.episode_seeds if config else "")
        or (preset.episode_seeds if preset else "")
        or "varied"
    )
    return ResolvedTask(chosen, options, algo, overrides, preset.name if preset else "", seeds)


TASK_KEYS = ("observation", "detection_m", "detection", "action_mask", "reward", "min_phase")
"""The SUMO options a trained controller is bound to (what it observes, how it may act, what it was
rewarded for); the scenario's (demand, length, files) and the safety layer's (``max_green_s``,
``max_red_s``: a deployment's bound on any controller) may differ when it is evaluated."""


def run_config_of(path: Path) -> Path | None:
    """The ``config.yaml`` of a run folder, or of the run a checkpoint file belongs to
    (``RUN/checkpoints/x.ckpt``), or a rollout run's ``task.json``; None when there is none (an
    older run, a bare file)."""
    from cea_app.presets import ROLLOUT_TASK, RUN_CONFIG

    folder = path if path.is_dir() else path.parent
    for d in (folder, folder.parent):
        for name in (RUN_CONFIG, ROLLOUT_TASK):
            if (d / name).is_file():
                return d / name
    return None


def take_task_from(args: argparse.Namespace, path: Path) -> None:
    """A command that runs a trained controller takes its task from the controller's run: ``args.config``
    then names the run's ``config.yaml`` (when there is one, and no ``--preset`` or ``--config`` was
    given). ValueError, one line naming both, for a flag, preset or file whose :data:`TASK_KEYS`
    contradict the recorded task; the scenario's flags (``--seconds``, ``--demand-scale``, ...) apply."""
    from cea_app.presets import read_config_file
    from sim_bridge.backends import SumoOptions

    recorded = run_config_of(path)
    if recorded is None:
        return
    theirs = read_config_file(recorded)
    defaults = SumoOptions()

    def value(options: dict[str, Any], key: str) -> Any:
        return options.get(key, getattr(defaults, key))

    if args.preset or args.config:
        bare = argparse.Namespace(**{**vars(args), **{name: None for name in SUMO_FLAGS}})
        mine = resolve_task(bare, env="sumo").options
        what = f"--preset {args.preset}" if args.preset else f"--config {args.config}"
        for key in TASK_KEYS:
            if value(mine, key) != value(theirs.options, key):
                raise ValueError(
                    f"{what} sets {key} {value(mine, key)}, but {path} was trained with {key} "
                    f"{value(theirs.options, key)} ({recorded}); leave {what.split()[0]} out"
                )
    for key, given in flag_options(args).items():
        if key in TASK_KEYS and given != value(theirs.options, key):
            raise ValueError(
                f"{SUMO_FLAGS[key]} {given} contradicts the task {path} was trained on "
                f"({key} {value(theirs.options, key)} in {recorded}); leave it out"
            )
    if not (args.preset or args.config):
        args.config = str(recorded)


def sumo_backend_options(args: argparse.Namespace, controller_obs: bool = False) -> dict[str, Any]:
    """The SumoOptions of a command that always runs SUMO: its preset (default ``traffic``),
    ``--config`` and flags."""
    return resolve_task(args, env="sumo", controller_obs=controller_obs).options


def backend_overrides(args: argparse.Namespace, controller_obs: bool = False) -> dict[str, Any]:
    """The options ``--env`` gets: its preset's and ``--config``'s, ``--episode-steps`` when given,
    and the SUMO flags for sumo. ValueError when a SUMO flag is given for another env."""
    return resolve_task(args, controller_obs=controller_obs).options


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


def continuation_min_phase_s(args: argparse.Namespace, options: dict[str, Any]) -> float:
    """The rollouts' continuation minimum phase for the flags of :func:`add_rollout_args` and the
    task's SUMO ``options``; ValueError when it is not positive."""
    from cea_ros.core.controllers import DEFAULT_MIN_PHASE_S

    value = args.continuation_min_phase_s
    if value is None:
        value = float(options["min_phase"]) if options.get("min_phase") else DEFAULT_MIN_PHASE_S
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
