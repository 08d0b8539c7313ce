"""Run-directory files: metrics.csv / eval.csv, summary.json, the checkpoint store (atomic writes,
keep-last, best, resume) and TensorBoard scalars. File IO lives here, outside the core.

Used by the trainer node and by the scripts (the direct loop writes the same metrics.csv). The
atomic writes and the checkpoint format stay hand-written: a few lines each, and no library gives
write-then-rename with fsync or a digest-checked, pickle-free torch payload.
"""

from __future__ import annotations

import builtins
import csv
import json
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
"""What a resume check turns checkpoint bytes into."""

BASE_COLUMNS = ("episode", "step", "return", "length", "wall_s", "fallbacks")
POOL_COLUMNS = ("pool_real", "pool_cf")
"""After the env's metrics: the agent's replay pool at the episode's end, real and counterfactual rows
(empty for an agent without one)."""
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

    An existing file is appended to (resume); its header must match, or hold a subset of the
    columns (a run begun before a metric was added goes on without it).
    """

    def __init__(self, run_dir: Path, metric_names: tuple[str, ...] = (), filename: str = "metrics.csv") -> None:
        self.path = Path(run_dir) / filename
        self.columns = BASE_COLUMNS + tuple(metric_names) + POOL_COLUMNS
        self.path.parent.mkdir(parents=True, exist_ok=True)
        exists = self.path.exists() and self.path.stat().st_size > 0
        if exists:
            with self.path.open(newline="") as f:
                header = tuple(next(csv.reader(f), ()))
            if header[: len(BASE_COLUMNS)] == BASE_COLUMNS and set(header) < set(self.columns):
                # a run from before some columns (the pool's, a metric added since): it goes on without them
                self.columns = header
            elif header != self.columns:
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
    """Write JSON to ``path`` atomically (see :func:`write_bytes_atomic`)."""
    write_bytes_atomic(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write bytes atomically: temporary file in the same folder, fsync, rename, fsync the folder.

    A crash at any point leaves either the old file or the new one, never a torn one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


@dataclass(frozen=True)
class CheckpointInfo:
    """One checkpoint on disk."""

    path: Path
    step: int


class CheckpointStore:
    """``run_dir/checkpoints/``: ``step-<N>.ckpt`` files (the last ``keep_last``), ``best.ckpt``,
    and ``manifest.json`` (what each file is: step, episode, metric, config, versions).

    Files are written atomically. :meth:`load_latest` returns the newest checkpoint that passes
    the format's checks and names every newer one it had to skip, so a corrupt or truncated file
    costs the work since the previous checkpoint, never the run.
    """

    def __init__(self, run_dir: Path, keep_last: int = 3) -> None:
        if keep_last < 1:
            raise ValueError(f"keep_last must be >= 1, got {keep_last}")
        self.dir = Path(run_dir) / "checkpoints"
        self.keep_last = keep_last
        self.manifest_path = self.dir / "manifest.json"

    def sweep(self) -> int:
        """Remove the temporary files a writer killed mid-write left behind (call it from the
        folder's one writer, before it writes); returns how many."""
        stale = list(self.dir.glob(".*.tmp")) if self.dir.is_dir() else []
        for path in stale:
            path.unlink(missing_ok=True)
        return len(stale)

    def _manifest(self) -> dict[str, Any]:
        try:
            return json.loads(self.manifest_path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {"checkpoints": {}, "best": None}

    def list(self) -> list[CheckpointInfo]:
        """Step checkpoints on disk, oldest first."""
        out = []
        for p in self.dir.glob("step-*.ckpt"):
            try:
                out.append(CheckpointInfo(p, int(p.stem.split("-", 1)[1])))
            except ValueError:
                continue
        return sorted(out, key=lambda c: c.step)

    def save(
        self, step: int, data: bytes, meta: dict[str, Any], metric: float | None = None, higher_is_better: bool = True
    ) -> Path:
        """Write ``step-<step>.ckpt``; update best.ckpt when ``metric`` beats the best so far."""
        path = self.dir / f"step-{step:09d}.ckpt"
        write_bytes_atomic(path, data)
        man = self._manifest()
        man["checkpoints"][path.name] = {**meta, "step": step, "metric": metric}
        best = man.get("best")
        better = metric is not None and (
            best is None
            or best.get("metric") is None
            or (metric > best["metric"] if higher_is_better else metric < best["metric"])
        )
        if better:
            write_bytes_atomic(self.dir / "best.ckpt", data)
            man["best"] = {**meta, "step": step, "metric": metric, "from": path.name}
        for old in self.list()[: -self.keep_last]:
            old.path.unlink(missing_ok=True)
            man["checkpoints"].pop(old.path.name, None)
        write_json_atomic(self.manifest_path, man)
        return path

    def load_latest(self, check: Callable[[bytes], Any]) -> tuple[CheckpointInfo | None, Any, builtins.list[str]]:
        """Newest checkpoint whose bytes ``check`` accepts: (info, check's result, skipped reasons)."""
        skipped: builtins.list[str] = []
        for info in reversed(self.list()):
            try:
                return info, check(info.path.read_bytes()), skipped
            except (OSError, ValueError) as exc:
                skipped.append(f"{info.path.name}: {exc}")
        return None, None, skipped


def keep_rows_before(csv_path: Path, episode: int) -> int:
    """Drop the rows of ``csv_path`` whose episode is >= ``episode`` (resume); returns rows dropped."""
    path = Path(csv_path)
    if not path.exists():
        return 0
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return 0
    header, body = rows[0], rows[1:]
    keep = [r for r in body if r and int(r[0]) < episode]
    if len(keep) == len(body):
        return 0
    import io

    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(header)
    w.writerows(keep)
    write_bytes_atomic(path, out.getvalue().encode())
    return len(body) - len(keep)


def package_versions() -> dict[str, str]:
    """Versions of the packages a checkpoint depends on (for its manifest)."""
    from importlib import metadata

    out = {}
    for name in ("cea-ros", "torch", "numpy", "gymnasium", "sumo-rl", "highway-env", "ros-jazzy-rclpy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def resume_point(run_dir: Path, check: Callable[[bytes], T]) -> tuple[CheckpointInfo, T, bytes, list[str]]:
    """The newest usable checkpoint of a run: (info, its state, its bytes, skipped reasons).

    ``check`` turns bytes into the state (``Envelope.unpack``). Raises
    ValueError naming the folder (and what was skipped) when there is none.
    """
    store = CheckpointStore(run_dir)
    info, result, skipped = store.load_latest(lambda b: (check(b), b))
    if info is None:
        raise ValueError(
            f"no usable checkpoint in {store.dir}" + (f" (skipped: {'; '.join(skipped)})" if skipped else "")
        )
    state, data = result
    return info, state, data, skipped


# --------------------------------------------------------------------------- TensorBoard scalars


class ScalarWriter:
    """Scalars for TensorBoard in ``run_dir/tb/`` (tensorboardX's SummaryWriter; flushed per call)."""

    def __init__(self, run_dir: Path) -> None:
        from tensorboardX import SummaryWriter

        self.folder = Path(run_dir) / "tb"
        self._writer = SummaryWriter(logdir=str(self.folder), flush_secs=5)
        self._closed = False

    @property
    def path(self) -> Path:
        """The newest event file of the folder."""
        if not self._closed:
            self._writer.flush()
        return max(self.folder.glob("events.out.tfevents.*"), key=lambda p: p.stat().st_mtime_ns)

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """A scalar per finite entry of ``values`` at ``step``, flushed to the file."""
        for tag, v in values.items():
            if isinstance(v, (int, float)) and math.isfinite(float(v)):
                self._writer.add_scalar(tag, float(v), step)
        self._writer.flush()

    def close(self) -> None:
        """Flush and close (idempotent)."""
        if not self._closed:
            self._closed = True
            self._writer.close()


def read_scalars(path: Path) -> list[tuple[int, str, float]]:
    """(step, tag, value) of every scalar in a TensorBoard event file, checking each frame's
    CRC (ValueError on a damaged frame). For tests and quick looks."""
    import struct

    from tensorboardX.proto.event_pb2 import Event
    from tensorboardX.record_writer import masked_crc32c

    data = Path(path).read_bytes()
    out: list[tuple[int, str, float]] = []
    pos = 0
    while pos < len(data):
        head = data[pos : pos + 8]
        (length,) = struct.unpack("<Q", head)
        if struct.unpack("<I", data[pos + 8 : pos + 12])[0] != masked_crc32c(head):
            raise ValueError(f"{path}: bad length CRC at byte {pos}")
        rec = data[pos + 12 : pos + 12 + length]
        if struct.unpack("<I", data[pos + 12 + length : pos + 16 + length])[0] != masked_crc32c(rec):
            raise ValueError(f"{path}: bad record CRC at byte {pos}")
        pos += 16 + length
        event = Event.FromString(rec)
        for value in event.summary.value:
            out.append((int(event.step), value.tag, float(value.simple_value)))
    return out


def read_checkpoint_file(path: Path) -> bytes:
    """The bytes of an intact checkpoint file; ValueError (one line) naming the file and the cause."""
    from cea_ros.core.checkpoint import CheckpointError, Envelope

    try:
        data = Path(path).read_bytes()
        Envelope.unpack(data)
    except OSError as exc:
        raise ValueError(f"checkpoint file {str(path)!r} cannot be read: {exc.strerror}") from None
    except CheckpointError as exc:
        raise ValueError(f"checkpoint file {str(path)!r}: {exc}") from None
    return data
