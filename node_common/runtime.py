"""Process plumbing shared by the node entry points (``cea-bridge``, ``cea-agent``, ``cea-trainer``).

Not node code: it starts rclpy, builds one node, spins it and turns bad arguments into one-line
errors with exit code 2.
"""

from __future__ import annotations

import ctypes
import gc
import os
import signal
import sys
import time
from collections.abc import Callable
from typing import TypeVar

import rclpy
from rclpy.context import Context
from rclpy.exceptions import ParameterException
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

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


SpinUntil = Callable[[Callable[[], bool], float], bool]
"""``spin_until(condition, timeout_s) -> condition()``: keeps the node working during shutdown."""


def freeze_startup_objects() -> None:
    """Exempt every object alive now (modules, nodes: ~200k with torch; not what is built later,
    such as the agent's networks once the spec comes) from the cyclic garbage collector's later
    passes. Call once the nodes are built: a full collection otherwise walks them all, tens of ms
    in the middle of a lockstep step (measured: 3 full passes, 156 ms, in a 400-step SUMO stack
    run). The young generations are collected first (under 1 ms); a full collection would take
    0.14 s inside a run's clock, for about 200 unreachable objects."""
    gc.collect(1)
    gc.freeze()


PARENT_PID_ENV = "CEA_ROS_PARENT_PID"
"""Set by ``run_stack.py --processes`` for its node processes: the pid whose death stops them."""


def stop_with_parent() -> bool:
    """Under ``run_stack.py --processes`` (:data:`PARENT_PID_ENV` set), ask Linux to send this
    process SIGTERM when its parent dies (``prctl(PR_SET_PDEATHSIG)``), so that a ``kill -9`` of
    run_stack leaves no node running on the domain; SIGTERM at once if the parent is gone already.
    True when armed."""
    want = os.environ.pop(PARENT_PID_ENV, "")  # not for this process's own children (SUMO's zygote)
    if not want.isdigit() or not sys.platform.startswith("linux"):
        return False
    pr_set_pdeathsig = 1
    if ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0) != 0:
        return False
    if os.getppid() != int(want):  # it died before the prctl
        os.kill(os.getpid(), signal.SIGTERM)
    return True


def run_node_main(
    prog: str,
    build: Callable[[], N],
    args: list[str] | None = None,
    finished: Callable[[N], bool] | None = None,
    on_exit: Callable[[N, SpinUntil], None] | None = None,
    linger_s: float = 1.0,
    executor: str = "events",
    failure: Callable[[N], str] | None = None,
    verdict: Callable[[N], str] | None = None,
) -> int:
    """Run one node until SIGINT / SIGTERM or until ``finished(node)``; returns the exit code.

    Signals only set a flag (rclpy's own handlers would shut the context down under a running
    callback), so ``on_exit(node, spin_until)`` still runs with a live context: the trainer asks
    for a final checkpoint there, the bridge says it stopped. After ``finished``, the node spins
    ``linger_s`` more so its last reliable messages get out. ``failure(node)``: a reason to stop
    and exit 1 (printed), empty while there is none; ``verdict(node)``: asked once at the end, a
    reason to exit 1 (a run that recorded nothing).
    """
    argv = sys.argv if args is None else args
    stop: list[int] = []
    old = {sig: signal.signal(sig, lambda n, _f: stop.append(n)) for sig in (signal.SIGINT, signal.SIGTERM)}
    stop_with_parent()
    try:
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)  # Jazzy: no `with`
    except Exception as exc:  # rcl's RCLError: malformed --ros-args
        print(f"{prog}: bad ROS arguments: {exc}".splitlines()[0], file=sys.stderr)
        return 2
    node: N | None = None
    ex = make_executor(executor)

    def spin_until(cond: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while rclpy.ok() and not cond() and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        return cond()

    try:
        try:
            node = build()
        except (ValueError, ParameterException) as exc:
            print(f"{prog}: {exc}", file=sys.stderr)
            return 2
        ex.add_node(node)
        freeze_startup_objects()
        while rclpy.ok() and not stop and not (finished and finished(node)) and not (failure and failure(node)):
            ex.spin_once(timeout_sec=0.1)
        if finished and not stop:
            spin_until(lambda: False, linger_s)
        if on_exit is not None:
            on_exit(node, spin_until)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        ex.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    reason = failure(node) if failure is not None and node is not None else ""
    if not reason and verdict is not None and node is not None:
        reason = verdict(node)
    if reason:
        print(f"{prog}: {reason}", file=sys.stderr)
        return 1
    return 0
