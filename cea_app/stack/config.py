"""The stack's configuration and what each node is started with."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from msgs_py.topics import normalize_ns
from node_common.runtime import EXECUTORS
from sim_bridge.backends import DEFAULT_NS, ENV_NAMES, options_for

SWITCH_INTERVAL_S = 0.0005
"""GIL switch interval while the stack runs in one process: the bridge thread, woken by an action,
gets the interpreter within this long even while the agent thread runs Python (default 5 ms)."""

DEFAULT_STEPS = 2000
LEARNERS = ("auto", "independent", "shared")
"""The learners of several entities: ``independent`` (an agent of its own per entity, as IDQN) or
``shared`` (one network for every entity: its identity an input, padded observations, masked
actions); ``auto``: shared for ``--bridges N``, independent for a network's signals."""
BRIDGE_SEED_STRIDE = 100_000
"""``--bridges N``: bridge k seeds its episodes from seed + k x this (no two bridges replay one scenario)."""


@dataclass(frozen=True)
class StackConfig:
    """What one stack run does."""

    env: str = "fake"
    """Simulator (one of ENV_NAMES)."""
    steps: int = DEFAULT_STEPS
    """Decisions to run in this sitting (with --resume: on top of the checkpoint's; 0 = until
    --episodes or interrupted)."""
    episodes: int = 0
    """Stop after this many episodes (0 = no limit)."""
    seed: int = 0
    """Seed of the bridge (episode k: seed + k, see ``episode_seeds``) and of the agent."""
    run_dir: str = ""
    """Where metrics.csv and summary.json go; empty = runs/<env>-<time>."""
    ns: str = ""
    """Namespace of the entity; empty = the env's default."""
    algo: str = "auto"
    """Agent algorithm: auto (rdqn-cea / ddpg-cea by action kind), an ALGOS name, or random (stand-in)."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Config overrides of the algorithm (``--set KEY=VALUE``)."""
    mode: str = "lockstep"
    """Bridge mode: lockstep or live."""
    processes: bool = False
    """Each node in its own OS process."""
    resume: bool = False
    """Continue the run in run_dir from its newest usable checkpoint."""
    checkpoint_every: int = 0
    """Checkpoint every N steps (0: only the final one)."""
    keep_last: int = 3
    """Step checkpoints kept on disk (a learning curve evaluated afterwards needs them all)."""
    eval_every: int = 0
    """A greedy evaluation episode after every N training steps (logged to eval.csv); 0 = none."""
    live_checkpoint: str = ""
    """Live: no bridge; an inference-only agent from this checkpoint file serves existing topics."""
    sim_time: bool = False
    """Agent and trainer run with use_sim_time (their clocks follow the bridge's /clock)."""
    executor: str = "events"
    """rclpy executor: ``events`` (rclpy's EventsExecutor, C++: ~4x less overhead per message
    than ``single``, measured) or ``single`` (SingleThreadedExecutor)."""
    backend: dict[str, Any] = field(default_factory=dict)
    """Overrides of the env's options (:mod:`sim_bridge.backends.options`: episode_steps, ...)."""
    exclusive_roles: bool = False
    """Every node stops, and the run exits 1, when a second publisher appears on a topic of its role."""
    preset: str = ""
    """The task preset the run's task and overrides came from ("" for none; recorded only)."""
    episode_seeds: str = "varied"
    """``varied``: episode k is reset with seed + k; ``fixed``: every episode with seed."""
    learners: str = "auto"
    """Several entities': ``independent`` (an agent each), ``shared`` (one network for all) or
    ``auto`` (shared for ``--bridges N``, independent for a network's signals)."""
    bridges: int = 1
    """Bridges of the same task feeding the learners, each its own simulator and namespace
    (``/<ns>/b<k>``); the decisions are split among them."""

    def __post_init__(self) -> None:
        if self.env not in ENV_NAMES:
            raise ValueError(f"env {self.env!r} is not valid; choose one of: {', '.join(ENV_NAMES)}")
        if self.steps < 0 or self.episodes < 0:
            raise ValueError("steps and episodes must be >= 0 (0 = no limit)")
        if self.steps == 0 and self.episodes == 0:
            raise ValueError("give --steps N or --episodes N (both 0 would never stop)")
        options_for(self.env, self.backend)  # validates the names and values
        from cea_ros.core.algos import OFFLINE_ALGOS

        if self.algo in OFFLINE_ALGOS and not self.live_checkpoint:
            raise ValueError(
                f"--algo {self.algo} is trained offline by cea-train-rollout, not by the stack; "
                "run its checkpoint with --live --checkpoint F, or evaluate it with cea-evaluate --checkpoint F"
            )
        if self.live_checkpoint and (self.resume or self.processes):
            raise ValueError("--live runs in one process and starts from --checkpoint, not --resume")
        if self.resume and not self.run_dir:
            raise ValueError("--resume needs the run directory to continue")
        if self.eval_every < 0:
            raise ValueError(f"--eval-every must be >= 0, got {self.eval_every}")
        if self.checkpoint_every < 0:
            raise ValueError(f"--checkpoint-every must be >= 0, got {self.checkpoint_every}")
        if self.keep_last < 1:
            raise ValueError(f"--keep-last must be >= 1, got {self.keep_last}")
        if self.learners not in LEARNERS:
            raise ValueError(f"learners {self.learners!r} is not valid; choose one of: {', '.join(LEARNERS)}")
        if self.bridges < 1:
            raise ValueError(f"--bridges must be >= 1, got {self.bridges}")
        if self.bridges > 1 and (self.is_network or self.live_checkpoint or self.processes):
            raise ValueError(
                "--bridges N runs N single-entity bridges in one process: not with --signals all, --live or --processes"
            )
        if self.learners != "auto" and not (self.is_network or self.bridges > 1):
            raise ValueError("--learners is for several entities: add --signals all or --bridges N")
        if (self.is_network or self.live_network) and self.processes:
            raise ValueError("a network runs its agents and trainers in one process: leave --processes out")
        if self.executor not in EXECUTORS:
            raise ValueError(f"executor {self.executor!r} is not valid; choose one of: {', '.join(EXECUTORS)}")

    @property
    def namespace(self) -> str:
        """Effective namespace (of a network: the one its entities' are under, '' = the root)."""
        return self.ns if self.is_network else self.ns or DEFAULT_NS.get(self.env, self.env)

    @property
    def live_network(self) -> bool:
        """``--live`` from a network run's folder: every signal of it on live topics."""
        return bool(self.live_checkpoint) and Path(self.live_checkpoint).is_dir()

    @property
    def shared(self) -> bool:
        """One learner for every entity (``learners``, ``auto`` resolved)."""
        return self.learners == "shared" or (self.learners == "auto" and self.bridges > 1)

    @property
    def is_network(self) -> bool:
        """Every signal of a SUMO net (``--signals all``): one entity per signal."""
        return self.env == "sumo" and self.backend.get("signals") == "all"

    def resolved_run_dir(self) -> Path:
        """The run directory (a timestamped default when none was given)."""
        return Path(self.run_dir) if self.run_dir else Path("runs") / f"{self.env}-{time.strftime('%Y%m%d-%H%M%S')}"


def stack_entities(cfg: StackConfig, run_dir: Path) -> list[tuple[str, Path]]:
    """Each entity's namespace and run folder: the run's own for one entity; for a network, one
    per signal of the net (``RUN_DIR/<entity>``), named as the network bridge names them."""
    if cfg.bridges > 1:
        return [(f"{normalize_ns(cfg.namespace)}/b{k}", run_dir / f"b{k}") for k in range(cfg.bridges)]
    if cfg.live_network:  # the trained run's signals, under --ns
        from sim_bridge.network_node import entity_namespace

        files = network_checkpoints(Path(cfg.live_checkpoint))  # RUN/<entity>/checkpoints/step-*.ckpt
        return [(entity_namespace(cfg.ns, ns.rstrip("/").rsplit("/", 1)[-1]), run_dir / f.parent.parent.name)
                for ns, f in files.items()]  # fmt: skip
    if not cfg.is_network:
        return [(cfg.namespace, run_dir)]
    from sim_bridge.backends.sumo.network import signal_namespaces
    from sim_bridge.backends.sumo.scenario import traffic_lights
    from sim_bridge.network_node import entity_namespace

    net = str(cfg.backend.get("net", ""))
    if not net:
        raise ValueError("--signals all controls the signals of a net given by path: pass --net and --route")
    names = signal_namespaces(traffic_lights(str(Path(net).expanduser().resolve())))
    return [(entity_namespace(cfg.ns, name), run_dir / name) for name in names.values()]


def bridges_params(
    cfg: StackConfig, base: dict[str, Any], entities: list[tuple[str, Path]], starts: list[int]
) -> list[dict[str, Any]]:
    """``--bridges N``: each bridge's parameters: its namespace, its first episode (``starts``: its
    trainer's), its seeds (bridge k from seed + k x :data:`BRIDGE_SEED_STRIDE`) and its share of
    the decisions and episodes."""
    n = len(entities)

    def share(total: int, k: int) -> int:
        return total // n + (1 if k < total % n else 0) if total else 0

    return [
        {
            **base,
            "ns": ns,
            "seed": cfg.seed + k * BRIDGE_SEED_STRIDE,
            "max_steps": share(cfg.steps, k),
            "max_episodes": share(cfg.episodes, k),
        }  # fmt: skip
        for k, (ns, _) in enumerate(entities)
    ]


def new_stream() -> str:
    """A stream id for one sitting's three nodes: each takes only the others' messages (a second
    stack on the same namespace and domain is dropped as foreign, not paired)."""
    import secrets

    # a letter first: a bare hex id such as 12e45678 or 00123456 reads as a number in the
    # parameters file, and the node then refuses its type (seen once in CI: the bridge exited 2)
    return "s" + secrets.token_hex(4)


def bridge_params(cfg: StackConfig, start_episode: int = 0, stream: str = "") -> dict[str, Any]:
    return {
        "stream": stream,
        "env": cfg.env,
        "ns": cfg.namespace,
        "seed": cfg.seed,
        "episode_seeds": cfg.episode_seeds,
        "mode": cfg.mode,
        "max_steps": cfg.steps,
        "max_episodes": cfg.episodes,
        "min_reward_readers": 2,
        "start_episode": start_episode,
        "exclusive_roles": cfg.exclusive_roles,
    }


RUN_TOKEN_FILE = "run_token"
"""The run token of a sitting's agent and trainer, in the run folder (mode 600)."""


def issue_run_token(run_dir: Path) -> str:
    """Write a new run token for this sitting's agent and trainer to ``run_dir/run_token`` and
    return the path: the state and checkpoint they pass each other are sealed with it, so no other
    node on the domain can read the one or forge the other (``msgs_py.seal``)."""
    from msgs_py.seal import write_token_file

    path = run_dir / RUN_TOKEN_FILE
    write_token_file(path)
    return str(path)


def trainer_params(cfg: StackConfig, run_dir: Path, token_file: str = "", stream: str = "") -> dict[str, Any]:
    if cfg.live_checkpoint:  # the controller is someone else's: take its spec's stream
        return {
            "ns": cfg.namespace,
            "run_dir": str(run_dir),
            "run_token_file": token_file,
            "checkpoint_file": cfg.live_checkpoint,
            "final_checkpoint": False,
            "exclusive_roles": cfg.exclusive_roles,
        }
    return {
        "stream": stream,
        "ns": cfg.namespace,
        "run_dir": str(run_dir),
        "resume": cfg.resume,
        "checkpoint_every": cfg.checkpoint_every,
        "eval_every": cfg.eval_every,
        "keep_last": cfg.keep_last,
        "exclusive_roles": cfg.exclusive_roles,
        "run_token_file": token_file,
    }


def agent_params(cfg: StackConfig, token_file: str = "", stream: str = "") -> dict[str, Any]:
    live = bool(cfg.live_checkpoint)
    return {
        "stream": "" if live else stream,  # live: the controller is someone else's
        "ns": cfg.namespace,
        "algo": cfg.algo,
        "seed": cfg.seed,
        "wait_for_restore": cfg.resume or live,
        "overrides": json.dumps(cfg.overrides) if cfg.overrides else "",
        "explore": not live,
        "learn": not live,
        "eval_every": 0 if live else cfg.eval_every,
        "exclusive_roles": cfg.exclusive_roles,
        "run_token_file": token_file,
    }


def start_episode(cfg: StackConfig, run_dir: Path) -> int:
    """Where a resumed run's bridge starts (0 for a new run)."""
    if not cfg.resume:
        return 0
    from cea_ros.core.checkpoint import Envelope
    from cea_ros.recording import resume_point
    from msgs_py.spec import EnvSpec

    info, state, _, _ = resume_point(run_dir, Envelope.unpack)
    env = EnvSpec.from_json(state.spec_json).env
    if env != cfg.env:
        raise ValueError(f"{info.path} is a checkpoint of env {env!r}; resume it with --env {env}")
    return state.trainer.get("next_episode", 0)


def check_checkpoint_file(path: Path) -> None:
    """ValueError (one line) unless ``path`` is a readable, intact checkpoint (a network run's
    folder: every signal's newest)."""
    from cea_ros.recording import read_checkpoint_file

    for f in network_checkpoints(path).values() if path.is_dir() else [path]:
        read_checkpoint_file(f)


def network_entities(run: Path) -> dict[str, Path]:
    """A run of several entities' folders by namespace (from its summary.json); ValueError, one
    line, for a folder that is no finished run of several entities."""
    summary = run / "summary.json"
    if not summary.is_file():
        raise ValueError(f"{run} has no summary.json: pass a finished network run's folder")
    entities = json.loads(summary.read_text()).get("entities")
    if not entities:
        raise ValueError(f"{run} is a run of one signal, not of a network: pass one of its checkpoint files")
    return {ns: Path(e["run_dir"]) for ns, e in entities.items()}


def network_checkpoints(run: Path) -> dict[str, Path]:
    """A network run's newest step checkpoint per entity (by its recorded namespace); ValueError,
    one line, for a folder that is no finished network run or an entity without one."""
    out = {}
    for ns, folder in network_entities(run).items():
        files = sorted(folder.glob("checkpoints/step-*.ckpt"))
        if not files:
            raise ValueError(f"{folder} (entity {ns}) has no step checkpoint")
        out[ns] = files[-1]
    return out
