"""Start the bridge, agent and trainer nodes and run them for N decisions.

    python scripts/run_stack.py --env fake --steps 500 --run-dir runs/demo [--processes]

Default: one process, one executor. ``--processes``: each node in its own OS process, talking
over DDS. Writes ``RUN_DIR/metrics.csv`` and ``RUN_DIR/summary.json``; Ctrl-C / SIGTERM stop
cleanly and still write them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from node_common.runtime import EXECUTORS, freeze_startup_objects, make_executor
from scripts.common import OneLineParser, add_sumo_args, parse_set, sumo_backend_options
from sim_bridge.backends import DEFAULT_NS, ENV_NAMES, BackendOptions, check_backend

SWITCH_INTERVAL_S = 0.0005
"""GIL switch interval while the stack runs in one process: the bridge thread, woken by an action,
gets the interpreter within this long even while the agent thread runs Python (default 5 ms)."""

DEFAULT_STEPS = 2000


@dataclass(frozen=True)
class StackConfig:
    """What one stack run does."""

    env: str = "fake"
    """Simulator (one of ENV_NAMES)."""
    steps: int = DEFAULT_STEPS
    """Decisions to run (0 = until --episodes or interrupted)."""
    episodes: int = 0
    """Stop after this many episodes (0 = no limit)."""
    seed: int = 0
    """Seed of the bridge (episode k: seed + k) and of the agent."""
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
    """BackendOptions overrides (episode_steps, ...)."""

    def __post_init__(self) -> None:
        if self.env not in ENV_NAMES:
            raise ValueError(f"env {self.env!r} is not valid; choose one of: {', '.join(ENV_NAMES)}")
        if self.steps < 0 or self.episodes < 0:
            raise ValueError("steps and episodes must be >= 0 (0 = no limit)")
        if self.steps == 0 and self.episodes == 0:
            raise ValueError("give --steps N or --episodes N (both 0 would never stop)")
        BackendOptions(**self.backend)  # validates the names and values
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
        if self.executor not in EXECUTORS:
            raise ValueError(f"executor {self.executor!r} is not valid; choose one of: {', '.join(EXECUTORS)}")

    @property
    def namespace(self) -> str:
        """Effective namespace."""
        return self.ns or DEFAULT_NS.get(self.env, self.env)

    def resolved_run_dir(self) -> Path:
        """The run directory (a timestamped default when none was given)."""
        return Path(self.run_dir) if self.run_dir else Path("runs") / f"{self.env}-{time.strftime('%Y%m%d-%H%M%S')}"


class Progress:
    """The run's progress on stderr: a tqdm bar on a terminal, a line per 10 % in a log."""

    def __init__(self, total: int, enabled: bool = True) -> None:
        self.total = total
        self.enabled = enabled
        self._decile = -1
        self._bar: Any = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total or None, unit="step", file=sys.stderr, mininterval=0.2, dynamic_ncols=True)

    def update(self, steps: int, episodes: int, last_return: float | None, extra: str = "") -> None:
        """Move to ``steps`` (the bar redraws at most 5 times a second)."""
        if not self.enabled:
            return
        ret = "-" if last_return is None else f"{last_return:.2f}"
        text = f"{episodes} episodes  last return {ret}{extra}"
        if self._bar is not None:
            self._bar.update(max(0, steps - self._bar.n))
            self._bar.set_postfix_str(text, refresh=False)
            return
        frac = min(steps / self.total, 1.0) if self.total else 0.0
        if int(frac * 10) > self._decile:
            self._decile = int(frac * 10)
            print(f"{steps}/{self.total or '?'} steps  {text}", file=sys.stderr, flush=True)

    def close(self) -> None:
        """End the bar."""
        if self._bar is not None:
            self._bar.close()


def _bridge_config(cfg: StackConfig, start_episode: int = 0) -> dict[str, Any]:
    return {
        "env": cfg.env,
        "ns": cfg.namespace,
        "seed": cfg.seed,
        "mode": cfg.mode,
        "max_steps": cfg.steps,
        "max_episodes": cfg.episodes,
        "min_reward_readers": 2,
        "start_episode": start_episode,
    }


def _trainer_config(cfg: StackConfig, run_dir: Path) -> dict[str, Any]:
    if cfg.live_checkpoint:
        return {
            "ns": cfg.namespace,
            "run_dir": str(run_dir),
            "checkpoint_file": cfg.live_checkpoint,
            "final_checkpoint": False,
        }
    return {
        "ns": cfg.namespace,
        "run_dir": str(run_dir),
        "resume": cfg.resume,
        "checkpoint_every": cfg.checkpoint_every,
        "eval_every": cfg.eval_every,
        "keep_last": cfg.keep_last,
    }


def _agent_config(cfg: StackConfig) -> dict[str, Any]:
    live = bool(cfg.live_checkpoint)
    return {
        "ns": cfg.namespace,
        "algo": cfg.algo,
        "seed": cfg.seed,
        "wait_for_restore": cfg.resume or live,
        "overrides": json.dumps(cfg.overrides) if cfg.overrides else "",
        "explore": not live,
        "learn": not live,
        "eval_every": 0 if live else cfg.eval_every,
    }


def _start_episode(cfg: StackConfig, run_dir: Path) -> int:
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


def run_in_process(
    cfg: StackConfig,
    agent_factory: Callable[..., Any] | None = None,
    progress: bool = True,
    ros_args: Sequence[str] = (),
) -> dict[str, Any]:
    """Run the three nodes in one process and executor; returns the summary (also in summary.json).

    ``agent_factory(space, seed) -> Agent`` replaces the algorithm named by ``cfg.algo``
    (baselines and tests use it). The summary's ``episodes_rows`` lists every finished episode.
    """
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from cea_ros.nodes.agent_node import AgentNode
    from cea_ros.nodes.trainer_node import TrainerNode
    from sim_bridge.node import BridgeNode

    run_dir = cfg.resolved_run_dir()
    sim_time = [Parameter("use_sim_time", Parameter.Type.BOOL, cfg.sim_time)]
    bar = Progress(cfg.steps, progress)
    # Our own signal handling: the loop stops between two callbacks (rclpy's handler would shut
    # the context down under a running callback, whose next publish then raises).
    stop: list[str] = []
    old = {
        s: signal.signal(s, lambda n, _f: stop.append(signal.Signals(n).name)) for s in (signal.SIGINT, signal.SIGTERM)
    }
    rclpy.init(
        args=["run_stack", "--ros-args", *ros_args] if ros_args else None,
        signal_handler_options=SignalHandlerOptions.NO,
    )  # Jazzy: init() is no context manager
    try:
        trainer = TrainerNode(_trainer_config(cfg, run_dir), parameter_overrides=sim_time)
        agent = AgentNode(agent_factory, _agent_config(cfg), parameter_overrides=sim_time)
        if cfg.live_checkpoint:
            return _run_live(cfg, trainer, agent, bar, stop, run_dir)
        bridge = BridgeNode(config=_bridge_config(cfg, trainer.next_episode), backend_options=cfg.backend)
        ex = make_executor(cfg.executor)
        for n in (trainer, agent):
            ex.add_node(n)
        # A simulator in another process (SUMO): the bridge spins on a thread of its own, so that
        # while it waits for the simulator (the GIL is released then) the agent learns and the
        # trainer records on this one. An in-process simulator would only contend for the GIL
        # (measured: pendulum 1.39x slower threaded), so it shares this thread's executor.
        threaded = bool(getattr(bridge.backend, "steps_out_of_process", False))
        bridge_ex = make_executor(cfg.executor) if threaded else ex
        bridge_ex.add_node(bridge)
        halt = threading.Event()
        bridge_errors: list[BaseException] = []

        def spin_bridge() -> None:
            try:
                while not halt.is_set() and not bridge.finished:
                    bridge_ex.spin_once(timeout_sec=0.05)
            except BaseException as exc:  # re-raised on the main thread
                bridge_errors.append(exc)

        freeze_startup_objects()
        switch = sys.getswitchinterval()
        bridge_thread = threading.Thread(target=spin_bridge, name="bridge", daemon=True)
        if threaded:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
            bridge_thread.start()
        try:
            while not bridge.finished and not stop and (bridge_thread.is_alive() or not threaded):
                ex.spin_once(timeout_sec=0.05)
                bar.update(
                    bridge.stepper.total_steps,
                    bridge.stepper.episodes,
                    trainer.returns[-1] if trainer.returns else None,
                    _extra(trainer, agent),
                )
            halt.set()
            if threaded:
                bridge_thread.join()
            else:
                ex.remove_node(bridge)
            bridge.halt()  # no more steps (the executor may still hold an action for it)
            if bridge_errors:
                raise bridge_errors[0]
            bridge.finish_pending()  # a stop (signal) can come between an observation and its reward
            deadline = time.monotonic() + 2.0  # let the trainer read the last rewards
            while trainer.run_steps < bridge.stepper.total_steps and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.02)
            if not bridge.finished:
                bridge.stepper.stopped = True
            bridge.publish_stats()  # "finished" / "stopped": the trainer asks for its final checkpoint
            deadline = time.monotonic() + 60.0
            while not trainer.done and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.02)
        finally:
            interrupted = stop[0] if stop else ""
            bar.close()
            # The latest counters, in the same shape as the stats topic gives them.
            trainer.node_stats.update(
                {n.get_name(): {k: str(v) for k, v in n.stats().items()} for n in (bridge, agent)}
            )
            summary = trainer.finalize(
                {
                    "interrupted": interrupted,
                    "config": {**dataclasses.asdict(cfg), "run_dir": str(run_dir)},
                    "bridge": bridge.stats(),
                    "agent": agent.stats(),
                    "episodes_rows": trainer.rows,
                }
            )
            halt.set()
            if threaded:
                bridge_thread.join()
                bridge_ex.shutdown()
            sys.setswitchinterval(switch)
            ex.shutdown()
            for node in (bridge, agent, trainer):
                node.destroy_node()
    finally:
        rclpy.try_shutdown()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return summary


def _extra(trainer: Any, agent: Any) -> str:
    """The progress bar's tail: a traffic metric of the last episode and the CEA pool."""
    out = ""
    delay = trainer.last_row.get("trip_delay")
    if isinstance(delay, float):
        out += f"  delay {delay:.1f} s"
    losses = agent.last_losses
    if "n_real" in losses:
        out += f"  pool {int(losses['n_real'])} real / {int(losses.get('n_cf', 0))} cf"
    return out


def _run_live(
    cfg: StackConfig, trainer: Any, agent: Any, bar: Progress, stop: list[str], run_dir: Path
) -> dict[str, Any]:
    """Agent + trainer only, on topics someone else (a real controller) publishes."""
    ex = make_executor(cfg.executor)
    for n in (trainer, agent):
        ex.add_node(n)
    last_note = time.monotonic()
    try:
        while not stop and (cfg.steps == 0 or trainer.steps < cfg.steps):
            ex.spin_once(timeout_sec=0.05)
            bar.update(trainer.steps, trainer.episodes, trainer.returns[-1] if trainer.returns else None)
            state = str(agent.stats()["state"])
            if state != "running" and time.monotonic() - last_note > 5.0:
                last_note = time.monotonic()  # say why nothing happens (a wrong remap, say)
                print(f"run_stack: agent {state}", file=sys.stderr, flush=True)
    finally:
        bar.close()
        trainer.node_stats.update({"agent": {k: str(v) for k, v in agent.stats().items()}})
        summary = trainer.finalize(
            {
                "interrupted": stop[0] if stop else "",
                "live": True,
                "config": {**dataclasses.asdict(cfg), "run_dir": str(run_dir)},
                "agent": agent.stats(),
                "episodes_rows": trainer.rows,
            }
        )
        ex.shutdown()
        for n in (agent, trainer):
            n.destroy_node()
    return summary


def _check_checkpoint_file(path: Path) -> None:
    """ValueError (one line) unless ``path`` is a readable, intact checkpoint."""
    from cea_ros.core.checkpoint import CheckpointError, Envelope

    try:
        Envelope.unpack(path.read_bytes())
    except OSError as exc:
        raise ValueError(f"checkpoint file {str(path)!r} cannot be read: {exc.strerror}") from None
    except CheckpointError as exc:
        raise ValueError(f"checkpoint file {str(path)!r}: {exc}") from None


def _ros_params(d: dict[str, Any]) -> list[str]:
    out: list[str] = []
    for k, v in d.items():
        val = str(v).lower() if isinstance(v, bool) else (json.dumps(v) if isinstance(v, str) else str(v))
        out += ["-p", f"{k}:={val}"]
    return out


def run_processes(cfg: StackConfig, progress: bool = True, ros_args: Sequence[str] = ()) -> dict[str, Any]:
    """Run each node in its own OS process (DDS between them); returns the summary."""
    run_dir = cfg.resolved_run_dir()
    py = [sys.executable, "-m"]
    common = ["-p", f"use_sim_time:={'true' if cfg.sim_time else 'false'}"]
    cmds = {
        "trainer": py
        + ["cea_ros.nodes.trainer_node", "--ros-args", *common, *_ros_params(_trainer_config(cfg, run_dir)), *ros_args],
        "agent": py + ["cea_ros.nodes.agent_node", "--ros-args", *common, *_ros_params(_agent_config(cfg)), *ros_args],
        "bridge": py
        + [
            "sim_bridge.node",
            "--ros-args",
            *_ros_params({**_bridge_config(cfg, _start_episode(cfg, run_dir)), **cfg.backend}),
            *ros_args,
        ],
    }
    root = str(Path(__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p)}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    interrupted = ""

    def forward(signum: int, _frame: Any) -> None:
        # Stop the bridge first: it says "stopped", the trainer takes the final checkpoint from
        # the still running agent and exits; the agent is stopped last (below).
        nonlocal interrupted
        interrupted = signal.Signals(signum).name
        bridge = procs.get("bridge")
        if bridge is not None and bridge.poll() is None:
            bridge.send_signal(signal.SIGINT)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    bar = Progress(cfg.steps, progress)
    try:
        for name in ("trainer", "agent", "bridge"):
            procs[name] = subprocess.Popen(cmds[name], env=env, start_new_session=True)
        monitor = _Monitor(cfg.namespace)
        reported: set[str] = set()
        while procs["bridge"].poll() is None:
            monitor.poll(0.2)
            bar.update(monitor.steps, monitor.episodes, monitor.last_return)
            for name in ("agent", "trainer"):
                if procs[name].poll() is not None and name not in reported and not interrupted:
                    # The bridge carries on (fallback actions without an agent); say so once.
                    reported.add(name)
                    print(
                        f"run_stack: the {name} process exited with code {procs[name].returncode}; the bridge goes on",
                        file=sys.stderr,
                        flush=True,
                    )
        bar.update(monitor.steps, monitor.episodes, monitor.last_return)
        monitor.close()
        try:  # the trainer exits by itself once the final checkpoint is written
            procs["trainer"].wait(timeout=60)
        except subprocess.TimeoutExpired:
            pass
    finally:
        bar.close()
        for name in ("bridge", "trainer", "agent"):
            p = procs.get(name)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    pass
        for p in procs.values():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for s, h in old.items():
            signal.signal(s, h)
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {"run_dir": str(run_dir)}
    summary["interrupted"] = interrupted
    summary["exit_codes"] = {n: p.returncode for n, p in procs.items()}
    summary["config"] = {**dataclasses.asdict(cfg), "run_dir": str(run_dir)}
    if summary_path.exists():
        from cea_ros.recording import write_json_atomic

        write_json_atomic(summary_path, summary)
    return summary


class _Monitor:
    """Follows the bridge's stats topic from run_stack's own process to draw the progress bar.

    It does not read the reward topic, so that it never counts as one of the readers the bridge
    waits for before it starts.
    """

    def __init__(self, ns: str) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        from msgs_py.topics import STATS_QOS, Topics

        self._ctx = Context()
        rclpy.init(context=self._ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self._node = rclpy.create_node("run_stack_monitor", context=self._ctx)
        self._node.create_subscription(DiagnosticArray, Topics.of(ns).stats, self._on_stats, STATS_QOS)
        self._ex = SingleThreadedExecutor(context=self._ctx)
        self._ex.add_node(self._node)
        self.steps = 0
        self.episodes = 0
        self.last_return: float | None = None

    def _on_stats(self, msg: Any) -> None:
        from msgs_py.codecs import decode_stats

        bridge = decode_stats(msg).get("bridge")
        if bridge:
            self.steps = int(bridge["steps"])
            self.episodes = int(bridge["episodes"])
            self.last_return = float(bridge["last_return"]) if bridge.get("last_return") else None

    def poll(self, seconds: float) -> None:
        """Spin for about ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._ex.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        """Leave the graph."""
        self._ex.shutdown()
        self._node.destroy_node()
        self._ctx.try_shutdown()


def build_parser() -> argparse.ArgumentParser:
    """The command line of run_stack."""
    p = OneLineParser(prog="run_stack.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--env", default="fake", choices=ENV_NAMES, help="simulator (default: fake)")
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS, help=f"decisions to run (default {DEFAULT_STEPS})")
    p.add_argument("--episodes", type=int, default=0, help="stop after N episodes (0 = no limit)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--run-dir", default="", help="output folder (default runs/<env>-<time>)")
    p.add_argument("--ns", default="", help="entity namespace (default: the env's own)")
    p.add_argument(
        "--algo",
        default="auto",
        help="auto (default: rdqn-cea for discrete, ddpg-cea for box actions), rdqn, rdqn-per, "
        "rdqn-cea, rdqn-cea-per, ddpg, ddpg-per, ddpg-cea, ddpg-cea-per, or random (stand-in)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="algorithm config override, repeatable (cea.KEY for the augmenter)",
    )
    p.add_argument("--mode", default="lockstep", choices=("lockstep", "live"))
    p.add_argument("--episode-steps", type=int, default=0, help="decisions per episode (0 = env default)")
    p.add_argument("--resume", metavar="DIR", default="", help="continue the run in DIR from its newest checkpoint")
    p.add_argument("--checkpoint-every", type=int, default=0, help="checkpoint every N steps (0: final only)")
    p.add_argument(
        "--keep-last",
        type=int,
        default=StackConfig.keep_last,
        help=f"step checkpoints kept (default {StackConfig.keep_last})",
    )
    p.add_argument(
        "--eval-every",
        type=int,
        default=0,
        help="a greedy evaluation episode after every N training steps, logged to eval.csv (0: none)",
    )
    p.add_argument(
        "--final-eval",
        type=int,
        default=None,
        metavar="N",
        help="sumo: after training, evaluate the newest checkpoint greedily beside the signal's "
        "program on N evaluation seeds (default 2 with --env sumo, 0 otherwise)",
    )
    p.add_argument(
        "--live",
        action="store_true",
        help="no bridge: an inference-only agent from --checkpoint on existing topics of --ns",
    )
    p.add_argument("--checkpoint", default="", help="checkpoint file for --live (e.g. RUN/checkpoints/best.ckpt)")
    p.add_argument("--remap", action="append", default=[], metavar="OLD:=NEW", help="ROS topic remap (repeatable)")
    p.add_argument("--processes", action="store_true", help="each node in its own OS process")
    p.add_argument("--executor", default="events", choices=EXECUTORS, help="rclpy executor (default: events)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--sim-time",
        action="store_true",
        help="agent and trainer use_sim_time (follow /clock; costs two callbacks per step)",
    )
    add_sumo_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; exit code 0 on success, 2 on bad arguments, 130/143 when interrupted."""
    from rclpy.utilities import remove_ros_args

    raw = list(sys.argv[1:] if argv is None else argv)
    ros_args: list[str] = []
    if "--ros-args" in raw:
        i = raw.index("--ros-args")
        ros_args = raw[i + 1 :]
        raw = remove_ros_args(["run_stack", *raw])[1:]
    args = build_parser().parse_args(raw)
    for r in args.remap:
        if ":=" not in r:
            print(f"run_stack.py: error: --remap wants OLD:=NEW, got {r!r}", file=sys.stderr)
            return 2
        ros_args += ["-r", r]
    if args.live != bool(args.checkpoint):
        print("run_stack.py: error: --live and --checkpoint F go together", file=sys.stderr)
        return 2
    if args.live and not args.ns:
        print("run_stack.py: error: --live needs --ns (the namespace of the controller's topics)", file=sys.stderr)
        return 2
    try:
        if args.final_eval is not None and args.final_eval < 0:
            raise ValueError(f"--final-eval must be >= 0, got {args.final_eval}")
        if args.resume and args.run_dir and args.run_dir != args.resume:
            raise ValueError("--resume DIR continues DIR: leave --run-dir out")
        cfg = StackConfig(
            env=args.env,
            steps=args.steps,
            episodes=args.episodes,
            seed=args.seed,
            run_dir=args.resume or args.run_dir,
            ns=args.ns,
            algo=args.algo,
            mode=args.mode,
            processes=args.processes,
            executor=args.executor,
            resume=bool(args.resume),
            checkpoint_every=args.checkpoint_every,
            keep_last=args.keep_last,
            overrides=parse_set(args.set),
            live_checkpoint=args.checkpoint,
            sim_time=args.sim_time,
            eval_every=args.eval_every,
            backend={
                **({"episode_steps": args.episode_steps} if args.episode_steps else {}),
                **(sumo_backend_options(args) if args.env == "sumo" else {}),
            },
        )
        from cea_ros.nodes.agent_config import check_algo

        check_algo(cfg.algo)  # a bad --algo fails here, before any node starts
        if cfg.live_checkpoint:
            _check_checkpoint_file(Path(cfg.live_checkpoint))
        else:
            check_backend(cfg.env, BackendOptions(**cfg.backend))  # and missing scenario files
        if cfg.resume:
            _start_episode(cfg, Path(cfg.run_dir))  # no usable checkpoint: say so now
    except ValueError as exc:
        print(f"run_stack.py: error: {exc}", file=sys.stderr)
        return 2
    if cfg.run_dir == "":
        cfg = dataclasses.replace(cfg, run_dir=str(cfg.resolved_run_dir()))
    runner = run_processes if cfg.processes else run_in_process
    try:
        summary = runner(cfg, progress=not args.no_progress, ros_args=ros_args)
    except RuntimeError as exc:
        print(f"run_stack.py: error: {exc}", file=sys.stderr)
        return 1
    mean = summary.get("mean_return")
    mean_s = "-" if mean is None else f"{mean:.3f}"
    state = f" (interrupted by {summary['interrupted']})" if summary.get("interrupted") else ""
    print(
        f"run_stack: {summary.get('steps', 0)} steps, {summary.get('episodes', 0)} episodes, "
        f"mean return {mean_s}{state}; run directory: {cfg.run_dir}"
    )
    if summary.get("interrupted"):
        return 130 if summary["interrupted"] == "SIGINT" else 143
    bad = {n: c for n, c in summary.get("exit_codes", {}).items() if c not in (0, None)}
    if bad:
        print(f"run_stack: node processes failed: {bad}", file=sys.stderr)
        return 1
    problem = recording_problem(summary)
    if problem:
        _mark_summary(Path(cfg.run_dir), {"recording_incomplete": problem})
        print(f"run_stack: error: {problem}", file=sys.stderr)
        return 1
    n_eval = args.final_eval if args.final_eval is not None else (2 if cfg.env == "sumo" else 0)
    if n_eval and not cfg.live_checkpoint and cfg.algo != "random":
        return _final_evaluation(cfg, n_eval)
    return 0


def _mark_summary(run_dir: Path, extra: dict[str, Any]) -> None:
    """Add ``extra`` to run_dir/summary.json (when there is one)."""
    from cea_ros.recording import write_json_atomic

    path = run_dir / "summary.json"
    if path.exists():
        write_json_atomic(path, {**json.loads(path.read_text()), **extra})


RECORD_TAIL = 1
"""Steps the trainer may miss at the end of a run (the last reward of a bridge that was stopped)."""


def recording_problem(summary: dict[str, Any]) -> str:
    """Why a finished run's record is incomplete: the trainer recorded none of the steps the bridge
    ran, or more than :data:`RECORD_TAIL` fewer. Empty when it is complete or no bridge ran."""
    bridge = summary.get("bridge") or summary.get("node_stats", {}).get("bridge", {})
    try:
        ran = int(float(bridge.get("steps", "")))
    except ValueError:
        return ""  # no bridge in this run (live mode) or it never reported
    recorded = int(summary.get("run_steps", summary.get("steps", 0)))
    if ran and recorded == 0:
        return (
            f"the trainer recorded none of the {ran} steps the bridge ran: it did not take the bridge's "
            "spec or rewards (its log says why; is another publisher on the spec topic?)"
        )
    if ran - recorded > RECORD_TAIL:
        return f"the trainer recorded {recorded} of the {ran} steps the bridge ran: {ran - recorded} are missing"
    return ""


def _final_evaluation(cfg: StackConfig, n: int) -> int:
    """Print (and write to RUN_DIR/final_eval.json) the learned controller beside the program."""
    from scripts.evaluate import EVAL_SEEDS, evaluate_run_beside_program

    if cfg.env != "sumo":
        print("run_stack: --final-eval evaluates SUMO controllers only; skipped", file=sys.stderr)
        return 0
    seeds = [EVAL_SEEDS[0] + i for i in range(n)]
    print(f"run_stack: greedy evaluation on demand seeds {seeds[0]}..{seeds[-1]} (never trained on):", flush=True)
    try:
        rows = evaluate_run_beside_program(Path(cfg.run_dir), cfg.backend, seeds)
    except (ValueError, RuntimeError) as exc:
        print(f"run_stack: error: final evaluation failed: {exc}", file=sys.stderr)
        return 1
    for r in rows:
        print(
            f"  {r['controller']:<32} trip delay {r['trip_delay']:7.1f} s   wait {r['mean_waiting_time']:6.1f} s   "
            f"arrived {r['arrived_total']:.0f}/{r['departed_total']:.0f}"
        )
    (Path(cfg.run_dir) / "final_eval.json").write_text(
        json.dumps({"seeds": seeds, "controllers": rows}, indent=2) + "\n"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
