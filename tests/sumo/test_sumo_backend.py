"""SUMO backend: scenario generator, spec, repeatability, metrics, fallback, faults, bad input.

Episodes are short (300 s from 1000 s, 60 decisions) so the file runs in well under a minute.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import signal
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cea_ros.core.controllers import CONTROLLER_NAMES, build_controller
from cea_ros.core.spaces import SpaceSpec
from cea_ros.episode_recorder import held_one_green
from sim_bridge.backends import BackendError, SumoOptions, make_backend
from sim_bridge.backends.sumo import (
    EPISODE_METRICS,
    METRIC_NAMES,
    SumoBackend,
    program_action,
    program_slots,
    scenario_config,
    trip_delay,
)
from sim_bridge.scenarios.intersection import IntersectionConfig, build_intersection, demand, phase_states

SECONDS = 300
STEPS = SECONDS // 5


@pytest.fixture(scope="module")
def scenario_dir(tmp_path_factory: pytest.TempPathFactory) -> str:
    return str(tmp_path_factory.mktemp("scenarios"))


def _options(scenario_dir: str, **kw: Any) -> SumoOptions:
    return SumoOptions(scenario_dir=scenario_dir, **{"seconds": SECONDS, **kw})


@pytest.fixture(scope="module")
def ctl_backend(scenario_dir: str) -> Iterator[SumoBackend]:
    b = make_backend("sumo", _options(scenario_dir, controller_obs=True))
    assert isinstance(b, SumoBackend)
    yield b
    b.close()


def _space(backend: SumoBackend) -> SpaceSpec:
    s = backend.spec
    return SpaceSpec(
        obs_size=s.obs_size,
        action_kind="discrete",
        action_n=s.action_n,
        action_determined=s.action_determined,
        obs_labels=s.obs_labels,
    )


def _episode(backend: Any, seed: int, actions: Any) -> list[tuple[str, float, tuple[float, ...]]]:
    """(observation digest, reward, metrics) per step; ``actions(t, obs)`` gives the action."""
    obs = backend.reset(seed)
    rows = [(hashlib.sha1(obs.tobytes()).hexdigest(), 0.0, ())]
    t, done = 0, False
    while not done:
        r = backend.step(np.array([float(actions(t, obs))]))
        obs, done, t = r.observation, r.truncated or r.terminated, t + 1
        rows.append(
            (hashlib.sha1(obs.tobytes()).hexdigest(), r.reward, tuple(r.metrics[m] for m in backend.spec.metric_names))
        )
    return rows


def _pattern(t: int, obs: np.ndarray) -> int:
    return (t // 3) % 4


# --- the project's scenario ----------------------------------------------------------------------


def test_scenario_is_deterministic_and_matches_the_paper(tmp_path: Path) -> None:
    a = build_intersection(IntersectionConfig(seed=3), tmp_path / "a")
    b = build_intersection(IntersectionConfig(seed=3), tmp_path / "b")
    c = build_intersection(IntersectionConfig(seed=4), tmp_path / "a")
    assert a.route.read_bytes() == b.route.read_bytes()
    assert a.route.read_bytes() != c.route.read_bytes()
    assert build_intersection(IntersectionConfig(seed=3), tmp_path / "a") == a  # cached
    vehicles = demand(IntersectionConfig(seed=3))
    departs = np.array([v[0] for v in vehicles])
    assert len(vehicles) == 4000 and departs[0] == 0.0 and departs[-1] == 4300.0
    assert np.all(np.diff(departs) >= 0)
    straight = np.mean([v[2] == "straight" for v in vehicles])
    assert abs(straight - 0.75) < 0.02
    # Weibull(2) scaled: the peak sits in the first third, the episode window holds most vehicles
    hist, _ = np.histogram(departs, bins=43, range=(0, 4300))
    assert 5 <= int(np.argmax(hist)) <= 14
    assert 0.5 < np.mean((departs >= 1000) & (departs < 3000)) < 0.7
    root = ET.parse(a.net).getroot()
    edges = [e for e in root.iter("edge") if e.get("function") != "internal"]
    assert sorted(e.get("id") for e in edges) == sorted(
        f"{arm}_{d}" for arm in ("north", "east", "south", "west") for d in ("in", "out")
    )
    for e in edges:
        lanes = e.findall("lane")
        assert len(lanes) == 4 and all(715 < float(ln.get("length")) <= 750 for ln in lanes)
    logic = root.find("tlLogic")
    greens = [p.get("state") for p in logic.findall("phase") if "y" not in p.get("state")]
    assert greens == phase_states(IntersectionConfig())
    assert [int(p.get("duration")) for p in logic.findall("phase")] == [33, 2, 13, 2, 33, 2, 13, 2]
    turns = {(c.get("from"), c.get("fromLane"), c.get("dir")) for c in root.iter("connection") if c.get("tl")}
    assert len(turns) == 20 and ("north_in", "3", "l") in turns and ("north_in", "0", "r") in turns


def test_the_papers_variant_has_the_authors_vehicles_and_program(tmp_path: Path) -> None:
    from sim_bridge.scenarios.intersection import SCENARIOS

    paper = build_intersection(IntersectionConfig(seed=3, **SCENARIOS["paper"]), tmp_path)  # type: ignore[arg-type]
    ours = build_intersection(IntersectionConfig(seed=3), tmp_path)
    routes = ET.parse(paper.route).getroot()
    vtype = routes.find("vType")
    assert (vtype.get("accel"), vtype.get("maxSpeed")) == ("1", "25")
    cars = routes.findall("vehicle")
    assert len(cars) == 4000 and {(v.get("departLane"), v.get("departSpeed")) for v in cars} == {("random", "10")}
    assert [v.get("depart") for v in cars] == [
        v.get("depart") for v in ET.parse(ours.route).getroot().findall("vehicle")
    ]
    logic = ET.parse(paper.net).getroot().find("tlLogic")
    assert [int(p.get("duration")) for p in logic.findall("phase")] == [100] * 8
    with pytest.raises(ValueError, match="depart_lane must be one of"):
        IntersectionConfig(depart_lane="left")
    with pytest.raises(ValueError, match="depart_speed must be 'max' or a speed"):
        IntersectionConfig(depart_speed="fast")


def test_program_slots_and_rule() -> None:
    program = [("GGrr", 33.0), ("yyrr", 2.0), ("rrGG", 6.0), ("rryy", 2.0)]
    assert program_slots(program, 5, 2, 5) == (35, 10)  # 6 + 2 = 8 rounds up to 10 (>= yellow + min green)
    assert program_slots([("rrrr", 3.0)] + program, 5, 2, 5) == (35, 15)  # leading all-red joins the last green
    assert program_action(0, 30.0, (35, 10)) == 0
    assert program_action(0, 35.0, (35, 10)) == 1
    assert program_action(1, 10.0, (35, 10)) == 0


def test_trip_delay_counts_arrived_running_and_undeparted(tmp_path: Path) -> None:
    f = tmp_path / "trip.xml"
    f.write_text(
        "<tripinfos>"
        '<tripinfo id="a" depart="10" departDelay="1.5" timeLoss="20.5" arrival="50"/>'
        '<tripinfo id="b" depart="12" departDelay="0" timeLoss="8" arrival="-1.00" vaporized="end"/>'
        '<tripinfo id="c" depart="-1" departDelay="30" timeLoss="0" arrival="-1.00" vaporized="end"/>'
        "</tripinfos>"
    )
    assert trip_delay(f) == (pytest.approx(60.0 / 3), 3)


# --- spec -----------------------------------------------------------------------------------------


def test_spec_labels_phases_and_metrics(ctl_backend: SumoBackend) -> None:
    s = ctl_backend.spec
    assert s.env == "sumo" and s.action_kind == "discrete" and s.action_n == 4
    assert s.obs_labels[:5] == ("phase:0", "phase:1", "phase:2", "phase:3", "min_green")
    assert s.obs_labels[5] == "density:north_in_0" and s.obs_labels[21] == "queue:north_in_0"
    assert s.obs_labels[37:39] == ("ctl:elapsed", "ctl:program") and s.obs_size == 37 + 2 + 8
    assert s.action_determined == (0, 1, 2, 3)
    assert s.metric_names == METRIC_NAMES and s.episode_metrics == EPISODE_METRICS
    assert s.decision_period_s == 5.0 and s.reward_name == "diff-waiting-time"
    assert s.extra["ts_id"] == "center" and s.extra["program_slots_s"] == [35, 15, 35, 15]


def test_default_observation_without_controller_features(scenario_dir: str) -> None:
    b = make_backend("sumo", _options(scenario_dir, reward="queue", seconds=10))
    try:
        assert b.spec.obs_size == 37 and not any(l.startswith("ctl:") for l in b.spec.obs_labels)
        assert b.spec.reward_name == "queue"
        obs = b.reset(0)
        assert obs.shape == (37,) and obs[0] == 1.0 and b.sim_time() == 0.0
        r1 = b.step(np.array([0.0]))
        r2 = b.step(np.array([0.0]))
        assert not r1.truncated and r2.truncated and b.sim_time() == 10.0
        assert r2.reward == -r2.metrics["mean_stopped"] * 16  # queue reward = -(halting on the 16 approach lanes)
    finally:
        b.close()


# --- repeatability ------------------------------------------------------------------------------


def test_three_episodes_twice_are_identical(scenario_dir: str) -> None:
    runs = []
    for _ in range(2):
        b = make_backend("sumo", _options(scenario_dir, seconds=200))
        try:
            runs.append([_episode(b, seed, _pattern) for seed in (1, 2, 1)])
        finally:
            b.close()
    assert runs[0] == runs[1]  # the same three episodes, metric for metric
    assert runs[0][0] == runs[0][2]  # episode 3 repeats episode 1 in the same backend
    assert runs[0][0] != runs[0][1]  # and the seed matters
    assert len(runs[0][0]) == 200 // 5 + 1


def _prefix(backend: SumoBackend, seed: int, steps: int) -> list[tuple[str, float, tuple[float, ...]]]:
    obs = backend.reset(seed)
    rows = []
    for t in range(steps):
        r = backend.step(np.array([float(_pattern(t, obs))]))
        obs = r.observation
        rows.append((hashlib.sha1(obs.tobytes()).hexdigest(), r.reward, tuple(r.metrics.values())))
    return rows


def test_traci_gives_the_same_episode_as_libsumo(scenario_dir: str, ctl_backend: SumoBackend) -> None:
    b = make_backend("sumo", _options(scenario_dir, controller_obs=True, use_libsumo=False))
    try:
        assert b.spec == ctl_backend.spec and b.spec.extra["simulator"] == "traci"
        traci_rows = _prefix(b, 5, 20)
    finally:
        b.close()
    assert _prefix(ctl_backend, 5, 20) == traci_rows


# --- metrics, fallback, controllers through the backend ----------------------------------------


def test_metrics_are_consistent(ctl_backend: SumoBackend) -> None:
    ctl_backend.reset(2)
    departed = arrived = 0.0
    rows = []
    for t in range(STEPS):
        r = ctl_backend.step(ctl_backend.fallback_action())
        rows.append(r.metrics)
        assert set(r.metrics) == set(METRIC_NAMES)
        departed += r.metrics["departed"]
        arrived += r.metrics["arrived"]
        assert r.metrics["departed_total"] == departed and r.metrics["arrived_total"] == arrived
        assert 0 <= r.metrics["total_stopped"] <= departed - arrived
        assert r.metrics["mean_speed"] >= 0 and r.metrics["mean_waiting_time"] >= 0
        assert r.truncated == (t == STEPS - 1)
        if not r.truncated:
            assert r.metrics["trip_delay"] == 0.0
    assert 400 < departed and 0 < arrived < departed
    assert rows[-1]["trip_delay"] > 5.0  # seconds of delay per vehicle at the peak
    with pytest.raises(BackendError, match="call reset"):
        ctl_backend.step(np.array([0.0]))


def test_fallback_replays_the_program_and_the_program_controller_matches(ctl_backend: SumoBackend) -> None:
    cycle = [0] * 7 + [1] * 3 + [2] * 7 + [3] * 3  # 35 s, 15 s, 35 s, 15 s slots
    obs = ctl_backend.reset(0)
    program = build_controller("program", _space(ctl_backend))
    shown = []
    for _ in range(40):
        a = ctl_backend.fallback_action()
        assert program.act(obs)[0] == a[0]
        obs = ctl_backend.step(a).observation
        shown.append(int(np.argmax(obs[:4])))
    assert shown == cycle * 2
    assert ctl_backend.fallback_action().shape == (1,)
    # step 41 opens the third cycle: 8 switches in 205 s; the longest green is the first (0-35 s;
    # the next phase-0 green is 102-135 s)
    m = ctl_backend.step(ctl_backend.fallback_action()).metrics
    assert m["switches_per_hour"] == pytest.approx(8 * 3600 / 205) and m["longest_green_s"] == 35.0


def test_a_signal_that_never_switches_is_counted_and_warned_about(ctl_backend: SumoBackend) -> None:
    ctl_backend.reset(1)
    rows = [ctl_backend.step(np.array([0.0])).metrics for _ in range(STEPS)]
    last = rows[-1]
    assert last["switches_per_hour"] == 0.0 and last["longest_green_s"] == STEPS * 5
    row = {"episode": 0, "length": STEPS, "mean_waiting_time": float(np.mean([m["mean_waiting_time"] for m in rows]))}
    row.update({k: last[k] for k in EPISODE_METRICS})
    warning = held_one_green(row)
    assert f"never switched (one green held {STEPS * 5} s)" in warning and "training episode 0" in warning


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_controllers_honour_min_green(ctl_backend: SumoBackend, name: str) -> None:
    agent = build_controller(name, _space(ctl_backend), seed=1)
    obs = ctl_backend.reset(3)
    shown = [int(np.argmax(obs[:4]))]
    for _ in range(30):
        a = int(agent.act(obs)[0])
        obs = ctl_backend.step(np.array([float(a)])).observation
        shown.append(int(np.argmax(obs[:4])))
        assert shown[-1] == a  # every request is executed: none comes before min green
    runs = np.diff(np.flatnonzero(np.diff(shown) != 0))
    assert np.all(runs >= 2)  # a green lasts >= 10 s: 2 s yellow + >= 5 s min green, on 5 s decisions


def test_random_actions_never_shorten_a_green(ctl_backend: SumoBackend) -> None:
    rng = np.random.default_rng(0)
    obs = ctl_backend.reset(4)
    shown = [int(np.argmax(obs[:4]))]
    for _ in range(40):
        obs = ctl_backend.step(np.array([float(rng.integers(4))])).observation
        shown.append(int(np.argmax(obs[:4])))
    changes = np.flatnonzero(np.diff(shown) != 0)
    assert len(changes) > 5 and np.all(np.diff(changes) >= 2)


# --- faults ----------------------------------------------------------------------------------------


def test_killed_simulation_raises_and_the_next_reset_works(scenario_dir: str) -> None:
    b = make_backend("sumo", _options(scenario_dir, seconds=100))
    try:
        first = _episode(b, 7, _pattern)
        b.reset(7)
        for t in range(5):
            b.step(np.array([float(_pattern(t, None))]))
        pid = b.worker_pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(BackendError, match="killed by signal 9"):
            b.step(np.array([0.0]))
        with pytest.raises(BackendError, match="call reset"):
            b.step(np.array([0.0]))
        assert _episode(b, 7, _pattern) == first  # a fresh, identical episode
        assert b.worker_pid != pid
    finally:
        b.close()


def test_overlapped_steps_equal_plain_steps_and_a_fault_between_parts_is_reported(scenario_dir: str) -> None:
    """The bridge's order (next action handed over before the metrics of the step before are read)
    gives the same episode as step(); a worker killed after sending an observation fails the
    metrics with BackendError and the next reset works."""
    b = make_backend("sumo", _options(scenario_dir, seconds=100))
    try:
        plain = _episode(b, 3, _pattern)
        obs = b.reset(3)
        rows = [(hashlib.sha1(obs.tobytes()).hexdigest(), 0.0, ())]
        b.start_step(np.array([float(_pattern(0, obs))]))
        res = b.step_result()
        t = 1
        while True:
            done = res.truncated
            if not done:
                b.start_step(np.array([float(_pattern(t, res.observation))]))  # before the metrics
            metrics = b.finish_step()
            rows.append(
                (
                    hashlib.sha1(res.observation.tobytes()).hexdigest(),
                    res.reward,
                    tuple(metrics[m] for m in b.spec.metric_names),
                )
            )
            if done:
                break
            res, t = b.step_result(), t + 1
        assert rows == plain
        with pytest.raises(BackendError, match="call reset"):
            b.start_step(np.array([0.0]))
        b.reset(3)
        b.start_step(np.array([0.0]))
        b.step_result()
        os.kill(b.worker_pid, signal.SIGKILL)
        with pytest.raises(BackendError, match="killed by signal 9"):
            b.finish_step()  # unless the metrics were in the pipe before the kill: then the next step
            b.start_step(np.array([0.0]))
            b.step_result()
        assert _episode(b, 3, _pattern) == plain
    finally:
        b.close()


# --- other nets and bad input ----------------------------------------------------------------------


def _sumo_rl_net(*parts: str) -> str:
    spec = importlib.util.find_spec("sumo_rl")  # locating it does not import it (it needs SUMO_HOME)
    assert spec is not None and spec.submodule_search_locations
    return str(Path(list(spec.submodule_search_locations)[0], "nets", *parts))


def test_detectors_reach_past_a_short_approach_lane() -> None:
    """RESCO ingolstadt1: one approach ends in two 9 m lanes; upstream detection adds the four lanes
    that feed them, so a queue there shows in the observation and the halting reward."""
    net, route = (_sumo_rl_net("RESCO", "ingolstadt1", f"ingolstadt1.{kind}.xml") for kind in ("net", "rou"))
    found = {}
    for detection in ("upstream", "lane"):
        opts = SumoOptions(net=net, route=route, begin=57600, seconds=300, observation="traffic", reward="halting",
                           detection=detection, detection_m=150.0)  # fmt: skip
        b = make_backend("sumo", opts)
        try:
            b.reset(10_000)
            labels, ups = b.spec.obs_labels, b.spec.extra["upstream_lanes"]
            queue = [labels.index(f"queue:164051413_{k}") for k in (1, 2)]
            seen = rewards = 0.0
            for _ in range(60):  # hold the phase that leaves the short approach red
                r = b.step(np.array([0.0]))
                seen, rewards = max(seen, float(r.observation[queue].max())), rewards + r.reward
            found[detection] = (labels, ups, seen, rewards)
        finally:
            b.close()
    assert found["upstream"][0] == found["lane"][0]  # the same components, more road behind them
    assert found["upstream"][1] == 4 and found["lane"][1] == 0
    # one vehicle fills a 9 m lane's range (capacity 1): the queue behind it shows only upstream
    assert found["lane"][2] <= 1.0 < found["upstream"][2] * (150 / 7.5) and found["upstream"][3] < found["lane"][3]


def test_sumo_rl_single_intersection_by_path() -> None:
    net = _sumo_rl_net("single-intersection", "single-intersection.net.xml")
    route = _sumo_rl_net("single-intersection", "single-intersection.rou.xml")
    b = make_backend("sumo", SumoOptions(net=net, route=route, begin=0, seconds=50))
    try:
        s = b.spec
        assert s.extra["ts_id"] == "t" and s.action_n == 2 and s.extra["program_slots_s"] == [45, 45]
        assert s.obs_size == 2 + 1 + 2 * 4 and s.obs_labels[3].startswith("density:")
        b.reset(0)
        results = [b.step(np.array([1.0])) for _ in range(10)]
        assert results[-1].truncated and results[-1].metrics["departed_total"] > 0
    finally:
        b.close()


def _one_line_value_error(options: SumoOptions | dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match) as info:
        if isinstance(options, dict):
            make_backend("sumo", SumoOptions(**options))
        else:
            make_backend("sumo", options)
    assert "\n" not in str(info.value)


def test_bad_files_and_times(tmp_path: Path, scenario_dir: str) -> None:
    files = build_intersection(IntersectionConfig(), scenario_dir)
    net, route = str(files.net), str(files.route)
    truncated = tmp_path / "cut.net.xml"
    truncated.write_text(files.net.read_text()[:3000])
    bad_edge = tmp_path / "bad.rou.xml"
    bad_edge.write_text(files.route.read_text().replace('edges="north_in ', 'edges="nowhere_in '))
    grid = _sumo_rl_net("2x2grid", "2x2.net.xml")
    _one_line_value_error({"net": str(tmp_path / "missing.net.xml"), "route": route}, "missing.net.xml' not found")
    _one_line_value_error({"net": route, "route": route}, "root <routes>, not <net>")
    _one_line_value_error({"net": str(truncated), "route": route}, "cut.net.xml' is not well-formed XML")
    _one_line_value_error({"net": net, "route": str(tmp_path / "nope.rou.xml")}, "nope.rou.xml' not found")
    _one_line_value_error({"net": net, "route": str(bad_edge)}, "nowhere_in")  # only SUMO can tell
    _one_line_value_error({"net": grid, "route": route}, "has 4 traffic lights")
    _one_line_value_error({"net": net}, "needs both net and route")
    _one_line_value_error({"begin": -5}, "begin must be >= 0")
    _one_line_value_error({"seconds": 7}, "multiple of 5")
    _one_line_value_error({"reward": "speed"}, "reward 'speed' is not one of")
    with pytest.raises(ValueError, match="give one of them"):
        scenario_config(net=net, route=route, seconds=100, episode_steps=10)
    assert scenario_config(net=net, route=route, episode_steps=10).seconds == 50
    assert scenario_config(scenario_dir=scenario_dir).begin == 1000


def test_safety_layer_ends_long_greens_and_serves_every_phase(scenario_dir: str) -> None:
    # An agent that only ever asks for phase 0: the signal still ends its greens at 30 s and no
    # phase with a halted vehicle waits more than 60 s; the executed phases are what the rewards report.
    b = make_backend("sumo", _options(scenario_dir, max_green_s=30, max_red_s=60))
    assert isinstance(b, SumoBackend)
    try:
        b.reset(3)
        shown, calls, done = [], [], False
        while not done:
            r = b.step(np.array([0.0]))
            shown.append(int(r.executed_action[0]))
            calls.append(b.calls)
            done = r.truncated
        overrides = b.safety_overrides
    finally:
        b.close()
    stretches: list[list[int]] = []
    for p in shown:
        if stretches and stretches[-1][0] == p:
            stretches[-1][1] += 1
        else:
            stretches.append([p, 1])
    assert set(shown) == set(range(b.spec.action_n))
    assert max(k for _, k in stretches) * 5 <= 30
    for q in range(b.spec.action_n):
        wait = longest = 0
        for p, called in zip(shown, calls):
            wait = wait + 5 if p != q and called[q] else 0
            longest = max(longest, wait)
        assert longest <= 60, (q, longest)
    assert any(all(c) for c in calls) and not all(all(c) for c in calls)  # the calls came and went
    assert overrides["max_green"] + overrides["max_red"] > 0 and overrides["min_green"] > 0


def test_safety_rules_that_cannot_be_kept_are_named(scenario_dir: str) -> None:
    with pytest.raises(ValueError, match="max_red_s"):
        make_backend("sumo", _options(scenario_dir, max_red_s=10))
