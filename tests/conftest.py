"""Test isolation and ROS helpers.

Every test session gets its own ROS_DOMAIN_ID and loopback-only discovery, so parallel runs do
not hear each other and no traffic leaves the machine; under pytest-xdist (``make test`` runs two
workers) each worker takes the next domain after the session's. Node tests make their own Context.
"""

from __future__ import annotations

import os
import random
import time
from collections.abc import Callable, Iterator

import pytest

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
if os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] != "LOCALHOST":
    raise RuntimeError("tests must run with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 101)))
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "")
if _WORKER.startswith("gw"):  # one domain per worker (0-101, the range safe on Linux)
    os.environ["ROS_DOMAIN_ID"] = str((int(os.environ["ROS_DOMAIN_ID"]) + int(_WORKER[2:])) % 102)


TIERS = ("unit", "sumo", "ros", "e2e")
"""Test folders; each one's tests carry the marker of its name (pyproject registers them)."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test with its tier, from the folder it lives in."""
    for item in items:
        tier = item.path.parent.name
        if tier in TIERS:
            item.add_marker(getattr(pytest.mark, tier))


@pytest.fixture
def ros_context() -> Iterator[object]:
    """A fresh, initialised rclpy Context, shut down after the test."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        ctx.try_shutdown()


def spin_until(executor: object, cond: Callable[[], bool], timeout: float = 10.0) -> bool:
    """Spin ``executor`` until ``cond()`` is true or ``timeout`` seconds passed; returns cond()."""
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)  # type: ignore[attr-defined]
    return cond()


def spin_for(executor: object, seconds: float) -> None:
    """Spin ``executor`` for about ``seconds``."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)  # type: ignore[attr-defined]
