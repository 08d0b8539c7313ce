"""One learner for entities of different spaces: padding, identity, masks, own n-step chains."""

from __future__ import annotations

import numpy as np
import pytest

from cea_ros.core.agent import Transition
from cea_ros.core.factory import build_agent
from cea_ros.core.shared import SharedLearner, padded_space
from cea_ros.core.spaces import SpaceSpec

A = SpaceSpec(obs_size=5, action_kind="discrete", action_n=3, action_mask=(2, 3, 4))
B = SpaceSpec(obs_size=7, action_kind="discrete", action_n=4)


def _learner(n_step: int = 3, updates: str = "decision") -> SharedLearner:
    spaces = {"a": A, "b": B}
    agent = build_agent("rdqn", padded_space(spaces), 0, {"n_step": n_step, "warmup": 4, "batch_size": 4})
    return SharedLearner(agent, spaces, updates)


def test_the_padded_observation_holds_the_entity_its_identity_and_its_feasible_actions() -> None:
    shared = _learner()
    assert shared.space.obs_size == 7 + 2 + 4 and shared.space.action_n == 4
    pa = shared.pad("a", np.array([0.5, -1.0, 0.0, 1.0, 0.0]))  # a's mask: only action 1 feasible
    assert pa[:5].tolist() == [0.5, -1.0, 0.0, 1.0, 0.0] and pa[5:7].tolist() == [0.0, 0.0]
    assert pa[7:9].tolist() == [1.0, 0.0] and pa[9:].tolist() == [0.0, 1.0, 0.0, 0.0]
    pb = shared.pad("b", np.arange(7.0))
    assert pb[7:9].tolist() == [0.0, 1.0] and pb[9:].tolist() == [1.0, 1.0, 1.0, 1.0]  # all four are b's


def test_each_entity_gets_only_its_own_feasible_actions() -> None:
    shared = _learner()
    a, b = shared.view("a"), shared.view("b")
    rng = np.random.default_rng(0)
    for _ in range(50):
        obs = rng.normal(size=5)
        obs[2:] = [0.0, 0.0, 1.0]  # only action 2 of a's three is feasible
        assert a.act(obs)[0] == 2.0
        assert 0 <= b.act(rng.normal(size=7))[0] < 4
    with pytest.raises(ValueError, match="no entity 'c'"):
        shared.view("c")


def test_every_entitys_transitions_teach_the_one_agent_on_its_own_chain() -> None:
    shared = _learner(n_step=3)
    a, b = shared.view("a"), shared.view("b")
    agent = shared.agent
    oa, ob = np.ones(5), np.zeros(7)
    oa[2:] = 1.0
    for t in range(6):  # interleaved, as a network steps its signals
        na, nb = oa + t, ob + t
        na[2:] = 1.0
        a.observe(Transition(oa, np.array([1.0]), 1.0, na, False, False))
        b.observe(Transition(ob, np.array([3.0]), -1.0, nb, False, False))
        oa, ob = na, nb
    assert agent.buffer.size == 12  # every transition of both, one buffer
    assert agent.nstep_buffer.size == 8  # (6 - 2) n-step rows per entity: no chain crossed entities
    losses = a.update()
    assert isinstance(losses, dict)


def test_a_views_checkpoint_restores_the_shared_agent_once_and_each_chain() -> None:
    shared = _learner()
    a = shared.view("a")
    a.observe(Transition(np.ones(5), np.array([0.0]), 1.0, np.ones(5) * 2, False, False))
    state = a.state_dict()
    assert state["shared"]["entities"] == ["a", "b"] and state["shared"]["entity"] == "a"
    other = _learner()
    other.view("a").load_state_dict(state)
    assert other.agent.buffer.size == 1 and other._restored
    with pytest.raises(ValueError, match="not a checkpoint of this shared learner"):
        other.view("b").load_state_dict({k: v for k, v in state.items() if k != "shared"})
    with pytest.raises(ValueError, match="discrete"):
        padded_space({"x": SpaceSpec(obs_size=2, action_kind="box", action_low=(0.0,), action_high=(1.0,))})


@pytest.mark.parametrize("updates, rounds", [("decision", 6), ("transition", 13)])
def test_a_decision_learns_once_or_once_per_entity(updates: str, rounds: int) -> None:
    shared = _learner(n_step=1, updates=updates)
    views = [shared.view("a"), shared.view("b")]
    oa, ob = np.ones(5), np.zeros(7)
    for _ in range(8):  # 16 transitions; rounds are due from the 4th (warmup 4) on
        for v, o in zip(views, (oa, ob), strict=True):
            v.observe(Transition(o, np.array([0.0]), 0.5, o, False, False))
            v.update()
    assert shared.agent.schedule.rounds == rounds
    with pytest.raises(ValueError, match="updates must be one of decision, transition"):
        SharedLearner(shared.agent, shared.spaces, "sometimes")
