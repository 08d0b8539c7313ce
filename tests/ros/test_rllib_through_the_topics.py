"""RLlib's PPO trains one shared policy over two bridges through the topics (the [rllib] extra)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

pytest.importorskip("ray.rllib", reason="the [rllib] extra: pip install -e '.[rllib]'")
ROOT = Path(__file__).resolve().parents[2]


def test_the_rllib_example_samples_every_decision_through_two_bridges(capfd: pytest.CaptureFixture[str]) -> None:
    spec = importlib.util.spec_from_file_location("rllib_ppo", ROOT / "examples" / "rllib_ppo.py")
    assert spec is not None and spec.loader is not None
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    assert example.main(["--env", "cartpole", "--agents", "2", "--iterations", "2", "--batch", "200"]) == 0
    rows = [json.loads(line) for line in capfd.readouterr().out.splitlines() if line.startswith("{")]
    assert [r["iteration"] for r in rows] == [0, 1]
    assert all(r["decisions"] >= 200 for r in rows) and rows[-1]["episode_return_mean"] > 0
