"""Process plumbing shared by the node entry points (``cea-bridge``, ``cea-agent``, ``cea-trainer``).

Not node code: it starts rclpy, builds one node, spins it and turns bad arguments into one-line
errors with exit code 2.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, TypeVar

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.context import Context
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

N = TypeVar("N", bound=Node)

EXECUTORS = ("events", "single")
"""``events``: rclpy's EventsExecutor (C++ event queue; measured ~4x less overhead per message in
the one-process stack); ``single``: the classic SingleThreadedExecutor (Python wait sets)."""


def make_executor(kind: str = "events", context: Context | None = None) -> Executor:
    """An executor of ``kind`` (one of :data:`EXECUTORS`)."""
    if kind == "events":
        from rclpy.experimental.events_executor import EventsExecutor

        return EventsExecutor(context=context)
    if kind == "single":
        return SingleThreadedExecutor(context=context)
    raise ValueError(f"executor {kind!r} is not valid; choose one of: {', '.join(EXECUTORS)}")


def run_node_main(
    prog: str,
    build: Callable[[], N],
    args: list[str] | None = None,
    finished: Callable[[N], bool] | None = None,
    on_exit: Callable[[N], None] | None = None,
    linger_s: float = 1.0,
    executor: str = "events",
) -> int:
    """Run one node until shutdown (SIGINT/SIGTERM) or until ``finished(node)``; returns the exit code.

    ``on_exit(node)`` runs whatever way the spin ended (the trainer writes its summary there).
    After ``finished``, the node spins ``linger_s`` more so its last reliable messages get out.
    """
    argv = sys.argv if args is None else args
    try:
        rclpy.init(args=argv)  # Jazzy's init() is not a context manager (Kilted's is)
    except Exception as exc:  # rcl's RCLError: malformed --ros-args
        print(f"{prog}: bad ROS arguments: {exc}".splitlines()[0], file=sys.stderr)
        return 2
    node: N | None = None
    ex = make_executor(executor)
    try:
        try:
            node = build()
        except (ValueError, ParameterException) as exc:
            print(f"{prog}: {exc}", file=sys.stderr)
            return 2
        ex.add_node(node)
        while rclpy.ok() and not (finished and finished(node)):
            ex.spin_once(timeout_sec=0.1)
        deadline = time.monotonic() + linger_s
        while finished and rclpy.ok() and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        ex.shutdown()
        if node is not None:
            if on_exit is not None:
                on_exit(node)
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
