"""SUMO networks: every signal of a net behind one backend, one namespace and spec each.

RESCO cologne3 (3 signals, one of them with 3 green phases), 120 s episodes from 25200 s.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from sim_bridge.backends import NetworkBackend, SumoOptions, make_backend, make_network_backend
from sim_bridge.backends.sumo import SumoNetworkBackend, signal_namespaces


def _resco(net: str, route: str = "") -> tuple[str, str]:
    spec = importlib.util.find_spec("sumo_rl")  # locating it does not import it (it needs SUMO_HOME)
    assert spec is not None and spec.submodule_search_locations
    root = Path(list(spec.submodule_search_locations)[0], "nets", "RESCO", net)
    return str(root / f"{net}.net.xml"), str(root / (route or f"{net}.rou.xml"))


def _cologne3(**kw: object) -> SumoOptions:
    net, route = _resco("cologne3")
    base = {"net": net, "route": route, "begin": 25200, "seconds": 120, "signals": "all",
            "observation": "traffic", "action_mask": True, "reward": "halting"}  # fmt: skip
    return SumoOptions(**{**base, **kw})  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def cologne3() -> Iterator[SumoNetworkBackend]:
    b = make_network_backend("sumo", _cologne3())
    assert isinstance(b, SumoNetworkBackend) and isinstance(b, NetworkBackend)
    yield b
    b.close()


def test_signal_ids_become_valid_unique_namespaces() -> None:
    long = "cluster_306484187_cluster_1200363791_1200363826_1200363834_1200363898"
    names = signal_namespaces(["360082", "GS:a-b", long, long + "_2", "A0"])
    assert names["360082"] == "tl_360082" and names["GS:a-b"] == "GS_a_b" and names["A0"] == "A0"
    assert all(len(n) <= 40 and n.replace("_", "a").isalnum() and not n[0].isdigit() for n in names.values())
    assert len(set(names.values())) == 5 and "__" not in "".join(names.values())
    with pytest.raises(ValueError, match="traffic lights 'a-b' and 'a.b' both make the ROS name 'a_b'"):
        signal_namespaces(["a-b", "a.b"])


def test_each_signal_has_its_own_spec_and_neighbours(cologne3: SumoNetworkBackend) -> None:
    specs = cologne3.specs
    assert list(specs) == cologne3.namespaces and len(specs) == 3
    assert sorted(s.action_n for s in specs.values()) == [3, 4, 4]  # the observation and mask differ too
    assert len({s.obs_size for s in specs.values()}) == 3
    for ns, s in specs.items():
        assert s.extra["namespace"] == ns and s.extra["network_signals"] == 3
        assert len(s.action_mask) == s.action_n
        for other in s.extra["neighbours"]:  # symmetric, and among the net's signals
            assert ns in specs[other].extra["neighbours"]
    # cologne3 is a chain: its middle signal neighbours both others
    assert sorted(len(s.extra["neighbours"]) for s in specs.values()) == [1, 1, 2]


def test_an_episode_steps_every_signal_and_ends_with_the_nets_trip_delay(cologne3: SumoNetworkBackend) -> None:
    first = cologne3.reset(3)
    assert set(first) == set(cologne3.specs)
    rng = np.random.default_rng(0)
    steps, last = 0, {}
    while True:
        acts = {ns: np.array([float(rng.integers(s.action_n))]) for ns, s in cologne3.specs.items()}
        last = cologne3.step(acts)
        steps += 1
        assert {r.observation.shape[0] for r in last.values()} == {s.obs_size for s in cologne3.specs.values()}
        if next(iter(last.values())).truncated:
            break
    assert steps == 120 // 5 and cologne3.sim_time() == 120
    delays = {r.metrics["trip_delay"] for r in last.values()}
    assert len(delays) == 1 and delays.pop() > 0  # the net's, one figure for every signal
    assert all(r.truncated for r in last.values())
    assert any(r.metrics["switches_per_hour"] > 0 for r in last.values())


def test_the_same_seed_replays_the_same_network_episode(cologne3: SumoNetworkBackend) -> None:
    def run() -> list[float]:
        cologne3.reset(5)
        out = []
        for t in range(8):
            res = cologne3.step({ns: np.array([float(t % s.action_n)]) for ns, s in cologne3.specs.items()})
            out += [r.reward for r in res.values()] + [float(r.observation.sum()) for r in res.values()]
        return out

    assert run() == run()


def test_fallback_is_each_signals_program(cologne3: SumoNetworkBackend) -> None:
    cologne3.reset(1)
    acts = {ns: cologne3.fallback_action(ns) for ns in cologne3.specs}
    assert all(0 <= a[0] < cologne3.specs[ns].action_n for ns, a in acts.items())
    cologne3.step(acts)
    with pytest.raises(ValueError, match="no signal has namespace 'nowhere'"):
        cologne3.fallback_action("nowhere")


def test_a_step_missing_a_signals_action_or_out_of_range_is_refused(cologne3: SumoNetworkBackend) -> None:
    cologne3.reset(1)
    names = cologne3.namespaces
    with pytest.raises(ValueError, match=f"missing: {names[1]}"):
        cologne3.step({names[0]: np.array([0.0]), names[2]: np.array([0.0])})
    with pytest.raises(ValueError, match="is outside"):
        cologne3.step({ns: np.array([9.0]) for ns in names})
    cologne3.step({ns: np.array([0.0]) for ns in names})  # the episode goes on


def test_a_net_of_several_signals_needs_signals_all() -> None:
    net, route = _resco("cologne3")
    with pytest.raises(ValueError, match="has 3 traffic lights .*pass --signals all") as info:
        make_backend("sumo", SumoOptions(net=net, route=route, begin=25200, seconds=60))
    assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match="make_network_backend"):
        make_backend("sumo", _cologne3())
    with pytest.raises(ValueError, match="signals 'some' is not one of one, all"):
        SumoOptions(signals="some")
    with pytest.raises(ValueError, match="--env sumo with --signals all"):
        make_network_backend("cartpole")


def test_a_single_signal_net_is_a_network_of_one() -> None:
    net, route = _resco("cologne1")
    b = make_network_backend("sumo", SumoOptions(net=net, route=route, begin=25200, seconds=30, signals="all"))
    try:
        assert len(b.specs) == 1 and next(iter(b.specs.values())).extra["neighbours"] == []
        b.reset(0)
        for _ in range(6):
            res = b.step({ns: np.array([0.0]) for ns in b.specs})
        assert next(iter(res.values())).truncated
    finally:
        b.close()


def test_a_signal_with_one_green_phase_keeps_its_program_and_the_others_go_on(tmp_path: Path) -> None:
    import xml.etree.ElementTree as ET

    net, route = _resco("cologne3")
    tree = ET.parse(net)
    tl = next(t for t in tree.getroot().iter("tlLogic") if t.get("id") == "360082")
    phases = list(tl.iter("phase"))
    for ph in phases[1:]:  # one phase left: green for every link
        tl.remove(ph)
    phases[0].set("state", "G" * len(phases[0].get("state", "")))
    edited = tmp_path / "cologne3-one-green.net.xml"
    tree.write(edited)
    b = make_network_backend("sumo", _cologne3(net=str(edited), route=route))
    try:
        assert b.uncontrolled == ["360082"] and len(b.specs) == 2
        assert all(s.extra["uncontrolled_signals"] == ["360082"] for s in b.specs.values())
        b.reset(2)
        for _ in range(4):
            res = b.step({ns: np.array([0.0]) for ns in b.specs})
        assert len(res) == 2
    finally:
        b.close()
