"""The stack as three OS processes talking over DDS, and the stats monitor that draws their progress."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cea_app.stack.config import (
    StackConfig,
    agent_params,
    bridge_params,
    issue_run_token,
    new_stream,
    start_episode,
    trainer_params,
)
from cea_app.stack.progress import Progress


def write_params_file(path: Path, nodes: dict[str, dict[str, Any]]) -> Path:
    """A ROS 2 parameters file (``--ros-args --params-file``) with each node's parameters; it stays
    in the run folder, so a node can be restarted by hand with the same configuration."""
    import yaml

    doc = {name: {"ros__parameters": dict(params)} for name, params in nodes.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def run_processes(cfg: StackConfig, progress: bool = True, ros_args: Sequence[str] = ()) -> dict[str, Any]:
    """Run each node in its own OS process (DDS between them); returns the summary."""
    run_dir = cfg.resolved_run_dir()
    sim_time = {"use_sim_time": cfg.sim_time}
    token, stream = issue_run_token(run_dir), new_stream()
    params = write_params_file(
        run_dir / "params.yaml",
        {
            "trainer": {**sim_time, **trainer_params(cfg, run_dir, token, stream)},
            "agent": {**sim_time, **agent_params(cfg, token, stream)},
            "bridge": {**bridge_params(cfg, start_episode(cfg, run_dir), stream), **cfg.backend},
        },
    )
    modules = {
        "trainer": "cea_ros.nodes.trainer_node",
        "agent": "cea_ros.nodes.agent_node",
        "bridge": "sim_bridge.node",
    }
    cmds = {
        name: [sys.executable, "-m", module, "--ros-args", "--params-file", str(params), *ros_args]
        for name, module in modules.items()
    }
    from node_common.runtime import PARENT_PID_ENV

    root = str(Path(__file__).resolve().parents[2])  # the repository (cea_app/stack/processes.py)
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p),
        PARENT_PID_ENV: str(os.getpid()),  # a kill -9 of this process stops the nodes (stop_with_parent)
    }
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
        monitor = Monitor(cfg.namespace)
        reported: set[str] = set()
        while procs["bridge"].poll() is None:
            monitor.poll(0.2)
            bar.update(monitor.steps, monitor.episodes, monitor.last_return)
            for name in ("agent", "trainer"):
                if procs[name].poll() is not None and name not in reported and not interrupted:
                    # The bridge carries on (fallback actions without an agent); say so once.
                    reported.add(name)
                    print(
                        f"cea-train: the {name} process exited with code {procs[name].returncode}; the bridge goes on",
                        file=sys.stderr,
                        flush=True,
                    )
        bar.update(monitor.steps, monitor.episodes, monitor.last_return)
        monitor.close()
        gone = procs["bridge"].returncode
        if gone != 0 and not interrupted and procs["trainer"].poll() is None:
            # The bridge died (it said neither finished nor stopped): the trainer takes its final
            # checkpoint from the agent now, at the steps it recorded, instead of waiting for it.
            print(
                f"cea-train: the bridge process exited with code {gone}; the trainer keeps the state "
                f"(a final checkpoint): continue with --resume {run_dir}",
                file=sys.stderr,
                flush=True,
            )
            procs["trainer"].send_signal(signal.SIGINT)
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


class Monitor:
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
