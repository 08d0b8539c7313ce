"""A node logger for code that logs by level name, with per-key throttling."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


class KeyedLog:
    """``log(level, msg, throttle="")``: ``level`` is info, warning or error; messages that share a
    ``throttle`` key go out at most once a second."""

    def __init__(self, logger: Any, now: Callable[[], float] = time.monotonic) -> None:
        self._logger, self._now = logger, now
        self._logged_at: dict[str, float] = {}  # throttle key -> last logged

    def __call__(self, level: str, msg: str, throttle: str = "") -> None:
        """Log ``msg`` at ``level`` unless its throttle key logged within the last second."""
        if throttle:
            now = self._now()
            if now - self._logged_at.get(throttle, -1e9) < 1.0:
                return
            self._logged_at[throttle] = now
        if level == "error":  # one call site per severity: rclpy requires it
            self._logger.error(msg)
        elif level == "warning":
            self._logger.warning(msg)
        else:
            self._logger.info(msg)


class Throttle:
    """``ready(key)``: True at most once per ``period_s`` for each key (for logs a flood repeats)."""

    def __init__(self, period_s: float = 1.0, now: Callable[[], float] = time.monotonic) -> None:
        self._period, self._now = period_s, now
        self._at: dict[str, float] = {}

    def ready(self, key: str) -> bool:
        """Whether ``key`` may log now (and, if so, that it did)."""
        now = self._now()
        if now - self._at.get(key, -1e9) < self._period:
            return False
        self._at[key] = now
        return True
