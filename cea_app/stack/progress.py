"""The run's progress on stderr."""

from __future__ import annotations

import sys
from typing import Any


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
