"""Run-directory files: metrics.csv and summary.json. File IO lives here, outside the core.

Used by the trainer node and by the scripts (the direct loop writes the same metrics.csv).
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

    def __init__(self, run_dir: Path, metric_names: tuple[str, ...] = (), filename: str = "metrics.csv") -> None:
        self.path = Path(run_dir) / filename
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
# The event-file format is small enough to write without the tensorboard package: TFRecord framing
# (length, masked CRC-32C of the length, payload, masked CRC-32C of the payload) around Event
# protobufs {wall_time: 1 (double), step: 2 (int64), file_version: 3 (string), summary: 5
# {value: 1 {tag: 1 (string), simple_value: 2 (float)}}}.


def _crc32c_table() -> list[int]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_CRC_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli), as TFRecord frames use it."""
    c = 0xFFFFFFFF
    for b in data:
        c = _CRC_TABLE[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> int:
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field_bytes(num: int, payload: bytes) -> bytes:
    return _varint(num << 3 | 2) + _varint(len(payload)) + payload


def _event(wall_time: float, step: int, body: bytes) -> bytes:
    import struct

    return b"\x09" + struct.pack("<d", wall_time) + b"\x10" + _varint(step & 0xFFFFFFFFFFFFFFFF) + body


class ScalarWriter:
    """Appends scalars to ``run_dir/tb/events.out.tfevents.<time>.cea-ros`` (TensorBoard reads it)."""

    def __init__(self, run_dir: Path) -> None:
        import time as _time

        folder = Path(run_dir) / "tb"
        folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / f"events.out.tfevents.{int(_time.time())}.cea-ros"
        self._file = self.path.open("ab")
        self._write(_event(_time.time(), 0, _field_bytes(3, b"brain.Event:2")))

    def _write(self, record: bytes) -> None:
        import struct

        head = struct.pack("<Q", len(record))
        self._file.write(head + struct.pack("<I", _masked_crc(head)) + record + struct.pack("<I", _masked_crc(record)))

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """One event with a scalar per finite entry of ``values`` at ``step``; flushed."""
        import math as _math
        import struct
        import time as _time

        items = b""
        for tag, v in values.items():
            if isinstance(v, (int, float)) and _math.isfinite(float(v)):
                items += _field_bytes(1, _field_bytes(1, tag.encode()) + b"\x15" + struct.pack("<f", float(v)))
        if items:
            self._write(_event(_time.time(), step, _field_bytes(5, items)))
            self._file.flush()

    def close(self) -> None:
        """Close the file (idempotent)."""
        if not self._file.closed:
            self._file.close()


def read_scalars(path: Path) -> list[tuple[int, str, float]]:
    """Read back (step, tag, value) from an event file written by :class:`ScalarWriter`, checking
    every frame's CRC (ValueError on a damaged frame). For tests and quick looks."""
    import struct

    data = Path(path).read_bytes()
    out: list[tuple[int, str, float]] = []
    pos = 0

    def varint(buf: bytes, i: int) -> tuple[int, int]:
        shift = n = 0
        while True:
            b = buf[i]
            i += 1
            n |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                return n, i

    def fields(buf: bytes) -> list[tuple[int, int, Any]]:
        i, res = 0, []
        v: int | bytes
        while i < len(buf):
            key, i = varint(buf, i)
            num, wt = key >> 3, key & 7
            if wt == 0:
                v, i = varint(buf, i)
            elif wt == 1:
                v, i = buf[i : i + 8], i + 8
            elif wt == 5:
                v, i = buf[i : i + 4], i + 4
            else:
                ln, i = varint(buf, i)
                v, i = buf[i : i + ln], i + ln
            res.append((num, wt, v))
        return res

    while pos < len(data):
        head = data[pos : pos + 8]
        (length,) = struct.unpack("<Q", head)
        if struct.unpack("<I", data[pos + 8 : pos + 12])[0] != _masked_crc(head):
            raise ValueError(f"{path}: bad length CRC at byte {pos}")
        rec = data[pos + 12 : pos + 12 + length]
        if struct.unpack("<I", data[pos + 12 + length : pos + 16 + length])[0] != _masked_crc(rec):
            raise ValueError(f"{path}: bad record CRC at byte {pos}")
        pos += 16 + length
        step = 0
        for num, _, v in fields(rec):
            if num == 2:
                step = v
            elif num == 5:
                for _, _, value in fields(v):
                    f = {n: x for n, _, x in fields(value)}
                    out.append((step, f[1].decode(), struct.unpack("<f", f[2])[0]))
    return out
