"""highway-env backend: the paper's configuration, labels, metrics, repeatability."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from sim_bridge.backends import HighwayOptions, make_backend
from sim_bridge.backends.highway import ACTION_NAMES, EPISODE_METRICS, IDLE, METRIC_NAMES, HighwayBackend


@pytest.fixture(scope="module")
def backend() -> Iterator[HighwayBackend]:
    b = make_backend("highway", HighwayOptions())
    assert isinstance(b, HighwayBackend)
    yield b
    b.close()


def _run(b: HighwayBackend, seed: int, actions: list[int]) -> list[tuple[bytes, float, bool, bool, tuple[float, ...]]]:
    rows = [(b.reset(seed).tobytes(), 0.0, False, False, ())]
    for a in actions:
        r = b.step(np.array([float(a)]))
        rows.append((r.observation.tobytes(), r.reward, r.terminated, r.truncated, tuple(r.metrics.values())))
        if r.terminated or r.truncated:
            break
    return rows


def test_spec_is_the_papers_configuration(backend: HighwayBackend) -> None:
    s = backend.spec
    assert s.env == "highway" and s.action_kind == "discrete" and s.action_n == 5
    assert s.obs_size == 25 and s.obs_labels[:5] == ("v0:presence", "v0:x", "v0:y", "v0:vx", "v0:vy")
    assert s.obs_labels[-1] == "v4:vy"
    assert s.metric_names == METRIC_NAMES and s.episode_metrics == EPISODE_METRICS
    assert s.decision_period_s == 1.0 and s.extra["namespace"] == "ego"
    cfg = backend._env.unwrapped.config
    assert (cfg["lanes_count"], cfg["vehicles_density"], cfg["duration"]) == (4, 2, 100)
    assert s.extra["actions"] == list(ACTION_NAMES) and backend.fallback_action()[0] == IDLE == 1


def test_same_seed_same_episode(backend: HighwayBackend) -> None:
    actions = [3, 1, 0, 4, 2, 1, 1, 3] * 3
    first = _run(backend, 11, actions)
    assert _run(backend, 12, actions) != first
    assert _run(backend, 11, actions) == first
    assert first[0][0] != _run(backend, 13, [])[0][0]


def test_metrics_speed_collision_length(backend: HighwayBackend) -> None:
    obs = backend.reset(0)
    assert obs.shape == (25,) and obs.dtype == np.float64 and obs[0] == 1.0  # the ego is present
    speeds = []
    for t in range(1, 101):
        r = backend.step(np.array([3.0]))  # FASTER into dense traffic: it crashes early
        speeds.append(r.metrics["speed"])
        assert r.metrics["episode_length"] == t and backend.sim_time() == float(t)
        assert r.metrics["mean_speed"] == pytest.approx(np.mean(speeds))
        if r.terminated or r.truncated:
            break
    assert r.terminated and not r.truncated and r.metrics["collision"] == 1.0 and t < 100


def test_episode_steps_replace_the_duration() -> None:
    b = make_backend("highway", HighwayOptions(episode_steps=3))
    try:
        assert b.spec.extra["config"]["duration"] == 3
        b.reset(5)
        for t in range(1, 4):  # noqa: B007 (t is read after the loop)
            last = b.step(np.array([4.0]))
            if last.terminated or last.truncated:
                break
        assert (last.truncated and t == 3) or last.terminated
        assert last.metrics["collision"] == (1.0 if last.terminated else 0.0)
        with pytest.raises(ValueError, match="outside"):
            b.step(np.array([5.0]))
    finally:
        b.close()
