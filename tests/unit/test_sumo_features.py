"""The SUMO worker's measurements on a hand-made traffic state (a stand-in for libsumo), and the
evaluation's switch count."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from cea_app.evaluate import traffic_summary
from sim_bridge.backends import sumo_features as f

# lane "a" (200 m): vehicles at 10 m (moving), 120 m (halting 30 s), 190 m (halting 12 s)
# lane "b" (100 m): one halting vehicle at 95 m (waiting 5 s); outgoing lane "o" holds one halting
VEHICLES = {
    "v1": ("a", 10.0, 10.0, 0.0),
    "v2": ("a", 120.0, 0.0, 30.0),
    "v3": ("a", 190.0, 0.05, 12.0),
    "v4": ("b", 95.0, 0.0, 5.0),
    "v5": ("o", 50.0, 0.0, 8.0),
}


def fake_sumo() -> SimpleNamespace:
    on = lambda lane: [v for v, d in VEHICLES.items() if d[0] == lane]  # noqa: E731
    lane = SimpleNamespace(
        getLastStepVehicleIDs=on,
        getLastStepHaltingNumber=lambda l: sum(VEHICLES[v][2] < 0.1 for v in on(l)),
        getWaitingTime=lambda l: sum(VEHICLES[v][3] for v in on(l)),
        getLastStepVehicleNumber=lambda l: len(on(l)),
        getLastStepMeanSpeed=lambda l: sum(VEHICLES[v][2] for v in on(l)) / max(1, len(on(l))),
        getMaxSpeed=lambda l: 12.5,
    )
    vehicle = SimpleNamespace(
        getLanePosition=lambda v: VEHICLES[v][1],
        getSpeed=lambda v: VEHICLES[v][2],
        getWaitingTime=lambda v: VEHICLES[v][3],
    )
    return SimpleNamespace(lane=lane, vehicle=vehicle)


def test_traffic_features_count_within_the_detection_range() -> None:
    got = f.traffic_features(fake_sumo(), [[("a", 0.0, 200.0)], [("b", 0.0, 100.0)]], detection_m=100.0)
    cap = 100.0 / f.VEHICLE_SPACE_M  # both ranges are 100 m (lane b is just that long)
    # lane a: v2 (80 m out) and v3 (10 m out) halt inside the range; v1 (190 m out) is outside
    expect = [2 / cap, 1 / cap, 0 / cap, 0 / cap, 42 / cap / 100, 5 / cap / 100]
    np.testing.assert_allclose(got, expect)
    assert f.traffic_labels(["a", "b"]) == ["queue:a", "queue:b", "approach:a", "approach:b", "wait:a", "wait:b"]


def test_detectors_reach_up_the_lanes_leading_in() -> None:
    # b (100 m) is fed by u (50 m, via an internal lane), which is fed by w (80 m) and by x, another
    # signal's approach; a (200 m) has no predecessor
    links = {"u": [("b",)], "w": [("u",)], "x": [("u",)], ":j_0": [("b",)], "a": [], "b": [], "o": []}
    lengths = {"a": 200.0, "b": 100.0, "u": 50.0, "w": 80.0, "x": 30.0}
    api = SimpleNamespace(getIDList=lambda: list(links), getLinks=links.__getitem__, getLength=lengths.__getitem__)
    segs = f.detection_segments(api, ["a", "b"], 200.0, signal_lanes={"a", "b", "x"})
    assert segs == [[("a", 0.0, 200.0)], [("b", 0.0, 100.0), ("u", 100.0, 50.0), ("w", 150.0, 80.0)]]
    assert f.detection_segments(api, ["a", "b"], 120.0, {"x"}) == [
        [("a", 0.0, 200.0)],
        [("b", 0.0, 100.0), ("u", 100.0, 50.0)],
    ]
    assert f.detection_segments(api, ["b"], 200.0, set(), upstream=False) == [[("b", 0.0, 100.0)]]
    assert f.detected_lanes(segs) == ["a", "b", "u", "w"]
    # a halting vehicle 30 m up u (130 m from b's stop line) joins b's queue within 140 m, not within 120 m
    VEHICLES["v6"] = ("u", 20.0, 0.0, 40.0)
    try:
        s = fake_sumo()
        seg_b = [segs[1]]
        got = f.traffic_features(s, seg_b, detection_m=140.0)
        np.testing.assert_allclose(got, [2 / (140 / 7.5), 0.0, 45 / (140 / 7.5) / 100])
        assert f.traffic_features(s, seg_b, detection_m=120.0)[0] == pytest.approx(1 / (120 / 7.5))
        # the level rewards add the upstream vehicles and keep dividing by the incoming lanes
        assert f.level_reward("halting", s, f.detected_lanes(segs), 2) == pytest.approx(-4 / 2 / 10)
    finally:
        del VEHICLES["v6"]


def test_level_rewards() -> None:
    s = fake_sumo()
    assert f.level_reward("halting", s, ["a", "b"]) == pytest.approx(-3 / 2 / 10)
    assert f.level_reward("wait", s, ["a", "b"]) == pytest.approx(-47 / 2 / 100)
    # lane a: 1 - 10/12.5 + 1 + 1 - 0.05/12.5; lane b: 1 (halting)
    assert f.level_reward("delay", s, ["a", "b"]) == pytest.approx(-(3 - 10.05 / 12.5 + 1) / 2 / 10)
    with pytest.raises(ValueError, match="valid: halting, wait, delay"):
        f.level_reward("speed", s, ["a"])


def test_max_pressure_sums_queue_differences_per_movement() -> None:
    links = [[("a", "o")], [("a", "p")], [("b", "o")]]
    moves = f.phase_movements(links, ["GGr", "rrG"])
    assert moves == [[("a", "o"), ("a", "p")], [("b", "o")]]
    queue = {"a": 2, "b": 1, "o": 1, "p": 0}.__getitem__
    assert f.movement_pressures(queue, moves) == [(2 - 1) + (2 - 0), 1 - 1]


def test_switches_per_hour_and_mean_green() -> None:
    # 10 decisions of 5 s = 50 s; phases 0 0 1 1 1 2 2 2 2 0 0: 3 switches, 3 x 2 s yellow
    s = traffic_summary([0, 0, 1, 1, 1, 2, 2, 2, 2, 0, 0], 50.0, 2.0)
    assert s["switches_per_hour"] == pytest.approx(3 * 3600 / 50)
    assert s["mean_green_s"] == pytest.approx((50 - 6) / 4)
    assert traffic_summary([1], 0.0, 2.0)["switches_per_hour"] == 0.0


def test_a_controller_trained_on_other_detectors_is_refused_by_the_agent_and_the_evaluation() -> None:
    from cea_ros.core.checkpoint import CheckpointError, Envelope
    from cea_ros.nodes.agent_config import check_restorable, detector_mismatch
    from msgs_py.spec import EnvSpec

    def spec(**extra: object) -> EnvSpec:
        return EnvSpec(env="sumo", obs_labels=("a", "b"), action_kind="discrete", action_n=2, extra=dict(extra))

    old, now = spec(), spec(detection="upstream", upstream_lanes=4)  # a checkpoint from before --detection
    assert detector_mismatch(old, spec(detection="upstream", upstream_lanes=0)) == ""  # no lane added: the same
    why = detector_mismatch(old, now)
    assert why == (
        "it was trained with 0 upstream lane(s) in its detectors (detection lane) and the bridge has 4 "
        "(detection upstream); pass --detection lane"
    )
    with pytest.raises(CheckpointError, match="does not fit this bridge: it was trained with 0 upstream"):
        check_restorable(Envelope("random", old.to_json(), {}), now, "random")
    check_restorable(Envelope("random", now.to_json(), {}), now, "random")
