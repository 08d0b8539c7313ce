"""Quantiles over the most recent samples (latencies on the stats topic): bounded memory."""

from __future__ import annotations

from collections import deque

import numpy as np


class RecentWindow:
    """The last ``size`` samples; :meth:`quantile` over them (NaN while empty)."""

    def __init__(self, size: int = 1000) -> None:
        self._samples: deque[float] = deque(maxlen=size)

    def add(self, value: float) -> None:
        """Keep ``value`` (the oldest sample goes once the window is full)."""
        self._samples.append(value)

    def quantile(self, q: float) -> float:
        """Quantile ``q`` (0..1) of the samples in the window; NaN if there are none."""
        return float(np.quantile(np.asarray(self._samples), q)) if self._samples else float("nan")

    def __len__(self) -> int:
        return len(self._samples)
