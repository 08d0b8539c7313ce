"""Task and hyperparameter presets: YAML files in the package, and the user's own ``--config`` files.

A **task preset** is a folder ``presets/tasks/<name>/`` with one file per env it covers,
``<env>.yaml``. Each is a ROS 2 parameters file for the bridge: its ``bridge: ros__parameters:``
holds ``env``, options of that env (the fields of :mod:`sim_bridge.backends.options`) and how
episodes are seeded (``episode_seeds``), so ``cea-bridge --ros-args --params-file traffic/sumo.yaml``
runs the same task the commands run with ``--preset traffic``. A **hyperparameter preset**
(``presets/algos/<backbone>.yaml``, as RL Zoo keeps them) has one entry per task preset, and an
entry ``<name>/<env>`` adds to it for one env: fields of the backbone's config, and under ``cea``
the augmenter's (used by the ``-cea`` algos only). A bare file name as ``cea.sta_file`` there names
a file in the STA cache (:func:`sta_cache_dir`).

A ``--config FILE`` has the task preset's form and may add ``agent: ros__parameters:`` with
``algo`` and ``overrides`` (a mapping, or its JSON as a ROS parameter takes it). Every training
run writes its resolved configuration in that form to ``RUN_DIR/config.yaml``.

Precedence, lowest first: the dataclasses' defaults, the task preset, its hyperparameter preset,
the ``--config`` file, the command's flags and ``--set``.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

PRESET_DIR = Path(__file__).parent / "presets"
"""Where the package keeps its preset files."""

DEFAULT_PRESET: dict[str, str] = {"sumo": "traffic"}
"""The task preset an env runs when the command names none (the recommended one)."""

INTERSECTION_ONLY = ("demand_per_episode", "demand_scale", "scenario")
"""SUMO options that apply to the project's intersection only: a preset's values of these are left
out when the scenario is a net given by path (``--net``)."""

RUN_CONFIG = "config.yaml"
"""The file in a run folder that holds the run's resolved configuration."""

ROLLOUT_TASK = "task.json"
"""The file in a ``cea-train-rollout`` folder that holds the SUMO options it was labelled with."""

AGENT_KEYS = ("algo", "overrides")
"""What a ``--config`` file's ``agent`` section may set."""

BRIDGE_TASK_KEYS = ("episode_seeds",)
"""Bridge parameters (not env options) a task preset or ``--config`` file may set."""


def sta_cache_dir() -> Path:
    """Where the presets' pre-trained STA files live: ``$XDG_CACHE_HOME/cea-ros/sta``
    (``~/.cache/cea-ros/sta`` when unset)."""
    import os

    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cea-ros" / "sta"


@dataclass(frozen=True)
class TaskConfig:
    """A task, and optionally an agent, read from a preset or a ``--config`` file."""

    name: str
    """The preset's name, or the file's path."""
    env: str
    """The simulator (one of sim_bridge.backends.ENV_NAMES)."""
    options: dict[str, Any] = field(default_factory=dict)
    """Options of ``env`` (its options dataclass's fields) the file sets."""
    algo: str = ""
    """The ``agent`` section's algo; empty when the file sets none."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """The ``agent`` section's algorithm overrides."""
    episode_seeds: str = ""
    """How the bridge seeds episodes (``varied`` or ``fixed``); empty when the file does not say."""


def task_names() -> tuple[str, ...]:
    """The task presets the package ships."""
    return tuple(sorted(p.name for p in (PRESET_DIR / "tasks").iterdir() if p.is_dir()))


def preset_envs(name: str) -> tuple[str, ...]:
    """The envs the task preset ``name`` covers (ValueError listing the presets for an unknown one)."""
    names = task_names()
    if name not in names:
        raise ValueError(f"unknown preset {name!r}; valid: {', '.join(names)}")
    return tuple(sorted(p.stem for p in (PRESET_DIR / "tasks" / name).glob("*.yaml")))


def preset_file(name: str, env: str | None = None) -> Path:
    """The file of preset ``name`` for ``env`` (None: the preset's env when it covers one).
    ValueError, one line naming the envs it covers, for an env it does not cover."""
    envs = preset_envs(name)
    if env is None:
        if len(envs) != 1:
            raise ValueError(f"--preset {name} covers {', '.join(envs)}: give --env")
        env = envs[0]
    if env not in envs:
        raise ValueError(f"--preset {name} is a task of {', '.join(envs)}, not of --env {env}")
    return PRESET_DIR / "tasks" / name / f"{env}.yaml"


def _read_yaml(path: Path) -> Any:
    try:
        return yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ValueError(f"cannot read the config file {path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise ValueError(f"{path} is not valid YAML{where}: {getattr(exc, 'problem', exc)}") from None


def _section(doc: dict[str, Any], node: str, path: Path) -> dict[str, Any]:
    """``doc[node]["ros__parameters"]`` (ValueError naming the file when it has another shape)."""
    part = doc.get(node)
    if part is None:
        return {}
    if not isinstance(part, dict) or set(part) != {"ros__parameters"} or not isinstance(part["ros__parameters"], dict):
        raise ValueError(f"{path}: {node} must hold one key, ros__parameters, with a mapping under it")
    return dict(part["ros__parameters"])


def _type_ok(value: Any, hint: Any) -> bool:
    """Whether ``value`` fits a field annotated ``hint`` (bool, int, float, str, or X | None)."""
    kinds = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
    for kind in kinds:
        if kind is bool and isinstance(value, bool):
            return True
        if kind is int and isinstance(value, int) and not isinstance(value, bool):
            return True
        if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return True
        if kind is str and isinstance(value, str):
            return True
    return False


def check_options(env: str, options: dict[str, Any], where: str) -> dict[str, Any]:
    """``options`` checked against ``env``'s options dataclass: ValueError, one line naming the key
    and ``where``, for an unknown key or a value of the wrong type; ints given for float fields
    become floats."""
    from sim_bridge.backends import options_class

    cls = options_class(env)
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    out: dict[str, Any] = {}
    for key, value in options.items():
        if key not in hints:
            raise ValueError(f"{where}: unknown key {key!r} for env {env}; valid: env, {', '.join(names)}")
        if not _type_ok(value, hints[key]):
            wanted = " or ".join(a.__name__ for a in typing.get_args(hints[key]) or [hints[key]] if a is not type(None))
            raise ValueError(f"{where}: key {key!r} wants {wanted}, got {value!r} ({type(value).__name__})")
        floats = float in (typing.get_args(hints[key]) or (hints[key],))
        out[key] = float(value) if floats and isinstance(value, int) and not isinstance(value, bool) else value
    return out


def read_config_file(path: Path, name: str = "") -> TaskConfig:
    """A task preset or ``--config`` file (ValueError, one line naming the file and the key, for
    anything it may not hold)."""
    from sim_bridge.backends import ENV_NAMES

    if path.name == ROLLOUT_TASK:  # a rollout run's record: the SUMO options it was labelled with
        try:
            options = json.loads(path.read_text())["options"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{path} holds no task options ({type(exc).__name__}: {exc})") from None
        return TaskConfig(name=name or str(path), env="sumo", options=check_options("sumo", options, str(path)))
    doc = _read_yaml(path)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: want a mapping with bridge: ros__parameters: (and optionally agent:)")
    extra = sorted(set(doc) - {"bridge", "agent"})
    if extra:
        raise ValueError(f"{path}: unknown key {extra[0]!r} at the top; valid: bridge, agent")
    bridge = _section(doc, "bridge", path)
    env = bridge.pop("env", None)
    if env not in ENV_NAMES:
        raise ValueError(f"{path}: bridge.ros__parameters.env must be one of {', '.join(ENV_NAMES)}, got {env!r}")
    seeds = bridge.pop("episode_seeds", "")
    if seeds:
        from sim_bridge.config import EPISODE_SEEDS

        if seeds not in EPISODE_SEEDS:
            raise ValueError(f"{path}: key 'episode_seeds' wants one of {', '.join(EPISODE_SEEDS)}, got {seeds!r}")
    options = check_options(env, bridge, str(path))
    agent = _section(doc, "agent", path)
    bad = sorted(set(agent) - set(AGENT_KEYS))
    if bad:
        raise ValueError(f"{path}: unknown key {bad[0]!r} in agent.ros__parameters; valid: {', '.join(AGENT_KEYS)}")
    algo = agent.get("algo", "")
    if not isinstance(algo, str):
        raise ValueError(f"{path}: key 'algo' wants str, got {algo!r}")
    overrides = agent.get("overrides", {})
    if isinstance(overrides, str):
        try:
            overrides = json.loads(overrides) if overrides else {}
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: key 'overrides' is not valid JSON ({exc.msg})") from None
    if not isinstance(overrides, dict):
        raise ValueError(f"{path}: key 'overrides' wants a mapping (or its JSON), got {overrides!r}")
    return TaskConfig(
        name=name or str(path), env=env, options=options, algo=algo, overrides=overrides, episode_seeds=seeds
    )


def load_preset(name: str, env: str | None = None) -> TaskConfig:
    """The task preset ``name`` for ``env`` (None: its only env). ValueError, one line, listing the
    presets for an unknown name or the envs it covers for an env it does not."""
    return read_config_file(preset_file(name, env), name=name)


def hyperparameters(algo: str, task: str, env: str = "") -> dict[str, Any]:
    """The tuned overrides of ``algo`` on the task preset ``task`` for ``env``: the entry ``task``,
    then ``task/env`` merged on it (``cea`` kept for the -cea algos only; a bare ``cea.sta_file``
    name made a path in :func:`sta_cache_dir`); empty when its backbone has no file or the file no
    entry. ValueError, one line naming the file and the key, when an entry holds what the config
    does not take."""
    from cea_ros.core.algos import parse_algo

    parts = parse_algo(algo)
    path = PRESET_DIR / "algos" / f"{parts.backbone}.yaml"
    if not path.exists():
        return {}
    doc = _read_yaml(path) or {}
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: want one entry per task preset")
    out: dict[str, Any] = {}
    for key in (task, f"{task}/{env}") if env else (task,):
        entry = doc.get(key) or {}
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: the entry {key!r} must be a mapping of config fields")
        out = merge(out, entry)
    if not parts.cea:
        out.pop("cea", None)
    sta_file = out.get("cea", {}).get("sta_file", "")
    if sta_file and "/" not in sta_file:
        out["cea"]["sta_file"] = str(sta_cache_dir() / sta_file)
    check_overrides(algo, out, f"{path} ({task})")
    return out


def check_sta_file(env: str, algo: str, overrides: dict[str, Any], preset: str) -> None:
    """ValueError, one line with the command that makes it, when the pre-trained STA a run's
    ``cea.sta_file`` names does not exist."""
    from cea_ros.core.algos import ALGOS, parse_algo

    algo = resolve_auto(algo, env)
    path = (overrides.get("cea") or {}).get("sta_file", "") if algo in ALGOS and parse_algo(algo).cea else ""
    if not path or Path(path).is_file():
        return
    flags = f" --preset {preset}" if preset else ""
    raise ValueError(
        f"the STA file {path} does not exist ({algo} loads it pre-trained); make it with: "
        f"cea-train-sta --env {env}{flags} --steps 5000 --updates 5000 --out {path}"
    )


def check_overrides(algo: str, overrides: dict[str, Any], where: str) -> None:
    """ValueError, one line naming ``where``, unless ``overrides`` are fields of ``algo``'s configs."""
    from cea_ros.core import config as cfgs
    from cea_ros.core.algos import parse_algo
    from cea_ros.core.cea_config import cea_config_from_overrides

    parts = parse_algo(algo)
    opts = dict(overrides)
    cea = opts.pop("cea", None)
    try:
        if cea is not None:
            if not parts.cea:
                raise ValueError(f"'cea' options given but {algo} has no CEA")
            cea_config_from_overrides(cea)
        default: Any = cfgs.BACKBONE_CONFIGS[parts.backbone]()
        cfgs.config_with_overrides(default, opts)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from None


def resolve_auto(algo: str, env: str) -> str:
    """``auto`` as the agent will resolve it for ``env`` (rdqn for discrete actions, ddpg for box
    actions: ``cea_ros.nodes.convert.AUTO_ALGO``); any other name unchanged."""
    if algo != "auto":
        return algo
    from cea_ros.nodes.convert import AUTO_ALGO

    return AUTO_ALGO["box" if env in ("pendulum", "lunar") else "discrete"]


def merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``top`` on it, nested mappings merged key by key (``cea.sta`` and the like)."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def non_default(env: str, options: dict[str, Any]) -> dict[str, Any]:
    """``options`` without those equal to ``env``'s dataclass defaults (ValueError for a bad one)."""
    from sim_bridge.backends import options_for

    full = dataclasses.asdict(options_for(env, options))
    defaults = dataclasses.asdict(options_for(env))
    return {k: v for k, v in full.items() if k in options and v != defaults[k]}


def config_yaml(
    env: str,
    options: dict[str, Any],
    algo: str,
    overrides: dict[str, Any],
    header: str,
    episode_seeds: str = "varied",
) -> str:
    """The resolved configuration in the ``--config`` form, which is also a ROS 2 parameters file:
    every option of ``env`` (those left at None, "the scenario's own", left out) and how episodes
    are seeded."""
    from sim_bridge.backends import options_for

    full = dataclasses.asdict(options_for(env, options))
    bridge = {"env": env, "episode_seeds": episode_seeds, **{k: v for k, v in full.items() if v is not None}}
    agent = {"algo": algo, "overrides": json.dumps(overrides, sort_keys=True)}
    doc = {"bridge": {"ros__parameters": bridge}, "agent": {"ros__parameters": agent}}
    lines = "".join(f"# {line}\n" for line in header.splitlines())
    return lines + yaml.safe_dump(doc, sort_keys=False)


def main(argv: list[str] | None = None) -> int:
    """``cea-presets``: list the task presets; ``show NAME [--algo A]`` prints one with the algo's
    tuned settings as a ``--config`` / ROS 2 parameters file; ``path NAME`` prints its file."""
    import sys

    from cea_app.cli import OneLineParser

    p = OneLineParser(prog="cea-presets", description="The task presets and their tuned settings.")
    sub = p.add_subparsers(dest="what")
    show = sub.add_parser("show", help="a preset as a --config file and ROS 2 parameters file")
    show.add_argument("name")
    show.add_argument("--env", default=None, help="the env, for a preset that covers several")
    show.add_argument("--algo", default="auto", help="whose tuned settings to include (default auto)")
    path = sub.add_parser("path", help="the preset's file (a ROS 2 parameters file for the bridge)")
    path.add_argument("name")
    path.add_argument("--env", default=None, help="the env, for a preset that covers several")
    args = p.parse_args(argv)
    try:
        if args.what is None:
            for name in task_names():
                envs = preset_envs(name)
                text = preset_file(name, envs[0]).read_text()
                comment = " ".join(x.lstrip("# ") for x in text.splitlines() if x.startswith("#"))
                summary = comment.split(": ", 1)[-1].split(". ")[0].rstrip(".")
                print(f"{name:<10} {','.join(envs):<13} {summary}")
            return 0
        if args.what == "path":
            print(preset_file(args.name, args.env))
            return 0
        preset = load_preset(args.name, args.env)
        algo = resolve_auto(args.algo, preset.env)
        overrides = hyperparameters(algo, preset.name, preset.env)
        header = f"--preset {preset.name} --algo {algo}: cea-bridge / cea-agent --ros-args --params-file FILE"
        seeds = preset.episode_seeds or "varied"
        print(config_yaml(preset.env, preset.options, algo, overrides, header, seeds), end="")
    except ValueError as exc:
        print(f"cea-presets: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
