"""Run-directory files: metrics.csv and summary.json. File IO lives here, outside the core.

Used by the trainer node and by the scripts (the direct loop writes the same metrics.csv).
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BASE_COLUMNS = ("episode", "step", "return", "length", "wall_s", "fallbacks")
"""The fixed first columns of metrics.csv; per-episode traffic/env metrics follow, by name."""


@dataclass
class EpisodeAccumulator:
    """Adds up one episode from its per-step rewards and metrics."""

    episode: int = 0
    length: int = 0
    ret: float = 0.0
    fallbacks: int = 0
    metric_sums: dict[str, float] = field(default_factory=dict)
    partial: bool = False
    """The first steps of the episode were not seen (the recorder joined late)."""

    def add(self, reward: float, fallback: bool, metrics: dict[str, float]) -> None:
        """Account one step."""
        self.length += 1
        self.ret += float(reward)
        self.fallbacks += int(fallback)
        for k, v in metrics.items():
            self.metric_sums[k] = self.metric_sums.get(k, 0.0) + float(v)

    def metric_means(self) -> dict[str, float]:
        """Per-step means of every metric over the episode."""
        n = max(self.length, 1)
        return {k: v / n for k, v in self.metric_sums.items()}


class MetricsCsv:
    """Appends one row per finished episode to ``run_dir/metrics.csv`` (flushed per row).

    An existing file is appended to (resume); its header must match.
    """

    def __init__(self, run_dir: Path, metric_names: tuple[str, ...] = ()) -> None:
        self.path = Path(run_dir) / "metrics.csv"
        self.columns = BASE_COLUMNS + tuple(metric_names)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        exists = self.path.exists() and self.path.stat().st_size > 0
        if exists:
            with self.path.open(newline="") as f:
                header = tuple(next(csv.reader(f), ()))
            if header != self.columns:
                raise ValueError(
                    f"{self.path} has columns {header}, this run writes {self.columns}; "
                    "use a new --run-dir or the same env and metrics"
                )
        self._file = self.path.open("a", newline="")
        self._writer = csv.writer(self._file)
        if not exists:
            self._writer.writerow(self.columns)
            self._file.flush()

    def write(self, row: dict[str, Any]) -> None:
        """Write one episode row; missing metric columns are left empty."""
        self._writer.writerow([_fmt(row.get(c, "")) for c in self.columns])
        self._file.flush()

    def close(self) -> None:
        """Close the file (idempotent)."""
        if not self._file.closed:
            self._file.close()


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return v


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write JSON to ``path`` atomically: a temporary file in the same folder, fsync, rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
