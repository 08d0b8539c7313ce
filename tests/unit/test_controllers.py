"""Classical controllers: exact decisions on hand-made observations (no simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from cea_ros.core.agent import Agent
from cea_ros.core.controllers import (
    CONTROLLER_NAMES,
    DEFAULT_MIN_PHASE_S,
    build_controller,
)
from cea_ros.core.spaces import SpaceSpec

N = 4
LABELS = (
    tuple(f"phase:{k}" for k in range(N))
    + ("min_green", "density:a", "queue:a", "ctl:elapsed", "ctl:program")
    + tuple(f"ctl:queue:{k}" for k in range(N))
    + tuple(f"ctl:pressure:{k}" for k in range(N))
)
SPACE = SpaceSpec(obs_size=len(LABELS), action_kind="discrete", action_n=N, obs_labels=LABELS)


def obs(
    phase: int,
    can_switch: bool = True,
    elapsed: float = 60.0,
    program: int = 0,
    queues: tuple[float, ...] = (0, 0, 0, 0),
    pressures: tuple[float, ...] = (0, 0, 0, 0),
) -> np.ndarray:
    o = np.zeros(len(LABELS))
    o[phase] = 1.0
    o[N] = float(can_switch)
    o[LABELS.index("ctl:elapsed")] = elapsed
    o[LABELS.index("ctl:program")] = program
    o[LABELS.index("ctl:queue:0") : LABELS.index("ctl:queue:0") + N] = queues
    o[LABELS.index("ctl:pressure:0") : LABELS.index("ctl:pressure:0") + N] = pressures
    return o


def act(name: str, o: np.ndarray, **kw: float) -> int:
    a = build_controller(name, SPACE, seed=0, **kw).act(o)
    assert a.shape == (1,) and a.dtype == np.float64
    return int(a[0])


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_every_controller_is_an_agent_and_holds_before_min_green(name: str) -> None:
    agent = build_controller(name, SPACE, seed=0)
    assert isinstance(agent, Agent)
    assert agent.update() == {}
    o = obs(2, can_switch=False, program=2, queues=(9, 0, 0, 9), pressures=(9, 9, 0, 9))
    assert all(int(agent.act(o)[0]) == 2 for _ in range(20))


def test_program_answers_with_the_programs_phase() -> None:
    assert act("program", obs(0, program=3)) == 3
    assert act("program", obs(1, can_switch=False, program=1)) == 1


def test_cycle_advances_after_its_green_time() -> None:
    assert act("cycle", obs(1, elapsed=15.0)) == 1
    assert act("cycle", obs(1, elapsed=20.0)) == 2
    assert act("cycle", obs(3, elapsed=20.0)) == 0
    assert act("cycle", obs(3, elapsed=25.0), green_s=30.0) == 3
    with pytest.raises(ValueError, match="green_s"):
        build_controller("cycle", SPACE, green_s=0.0)


def test_max_pressure_picks_the_largest_pressure_after_its_min_phase() -> None:
    p = (1.0, 5.0, 3.0, -2.0)
    assert act("max-pressure", obs(0, pressures=p)) == 1
    assert act("max-pressure", obs(0, elapsed=DEFAULT_MIN_PHASE_S - 5, pressures=p)) == 0
    assert act("max-pressure", obs(0, elapsed=10.0, pressures=p), min_phase_s=10.0) == 1
    assert act("max-pressure", obs(2, pressures=(5.0, 1.0, 5.0, 0.0))) == 2  # the current phase wins a tie
    assert act("max-pressure", obs(3, pressures=(5.0, 1.0, 5.0, 0.0))) == 0  # else the lowest index
    assert act("max-pressure", obs(0, queues=(0, 0, 0, 9), pressures=p)) == 1  # queues are ignored


def test_longest_queue_picks_the_longest_queue() -> None:
    q = (2.0, 0.0, 7.0, 7.5)
    assert act("longest-queue", obs(0, queues=q, pressures=(9, 0, 0, 0))) == 3
    assert act("longest-queue", obs(3, elapsed=10.0, queues=(9, 0, 0, 0))) == 3


def test_random_is_seeded_uniform_and_resumable() -> None:
    o = obs(0)
    a, b = build_controller("random", SPACE, seed=5), build_controller("random", SPACE, seed=5)
    seq = [int(a.act(o)[0]) for _ in range(400)]
    assert seq == [int(b.act(o)[0]) for _ in range(400)]
    assert set(seq) == {0, 1, 2, 3} and max(np.bincount(seq)) < 130
    state = a.state_dict()
    nxt = [int(a.act(o)[0]) for _ in range(10)]
    c = build_controller("random", SPACE, seed=99)
    c.load_state_dict(state)
    assert [int(c.act(o)[0]) for _ in range(10)] == nxt
    assert seq != [int(build_controller("random", SPACE, seed=6).act(o)[0]) for _ in range(400)]


def test_missing_labels_unknown_names_and_box_spaces_are_refused() -> None:
    plain = SpaceSpec(
        obs_size=6,
        action_kind="discrete",
        action_n=4,
        obs_labels=tuple(f"phase:{k}" for k in range(4)) + ("min_green", "density:a"),
    )
    assert int(build_controller("random", plain).act(np.array([0, 1, 0, 0, 1, 0.3]))[0]) in range(4)
    for name in ("program", "cycle", "max-pressure", "longest-queue"):
        with pytest.raises(ValueError, match="controller_obs"):
            build_controller(name, plain)
    with pytest.raises(ValueError, match="unknown controller 'webster'; valid: program, cycle"):
        build_controller("webster", SPACE)
    box = SpaceSpec(obs_size=3, action_kind="box", action_low=(-1.0,), action_high=(1.0,))
    with pytest.raises(ValueError, match="discrete"):
        build_controller("random", box)
