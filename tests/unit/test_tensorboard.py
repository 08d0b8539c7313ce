"""The TensorBoard scalars (tensorboardX's writer): read back exactly, damage detected."""

from pathlib import Path

import pytest

from cea_ros.recording import ScalarWriter, read_scalars


def test_scalars_round_trip_and_damage_is_detected(tmp_path: Path) -> None:
    w = ScalarWriter(tmp_path)
    w.scalars(10, {"return": -3.5, "trip_delay": 51.25, "nan": float("nan")})
    w.scalars(20, {"return": 2.0})
    w.close()
    assert w.path.name.startswith("events.out.tfevents.")
    assert read_scalars(w.path) == [(10, "return", -3.5), (10, "trip_delay", 51.25), (20, "return", 2.0)]
    data = bytearray(w.path.read_bytes())
    data[-6] ^= 0xFF
    w.path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="CRC"):
        read_scalars(w.path)
