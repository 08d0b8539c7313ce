"""The rollout-fitted controller: its fit, its greedy choice under the mask, its checkpoint, and
the places that refuse to train it online."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from cea_ros.core.checkpoint import Envelope
from cea_ros.core.config import RolloutQConfig
from cea_ros.core.factory import build_agent
from cea_ros.core.rollout_q import RolloutQAgent
from cea_ros.core.spaces import SpaceSpec

# obs: two traffic components, then the mask of the three actions
SPACE = SpaceSpec(obs_size=5, action_kind="discrete", action_n=3, action_mask=(2, 3, 4))


def _data(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """States where every action is feasible; action 0 is cheapest when x1 < x0 + 0.05, else
    action 2; action 1 never is."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1, size=(n, 2))
    costs = np.stack([100 * x[:, 1], 100 * x[:, 1] + 30, 100 * x[:, 0] + 5], axis=1)
    return np.concatenate([x, np.ones((n, 3))], axis=1), costs + 400.0  # a common offset is ignored


def test_fit_learns_the_cheapest_action_and_reports_its_validation() -> None:
    agent = RolloutQAgent(SPACE, RolloutQConfig(epochs=40), seed=0)
    obs, costs = _data(2000, 0)
    fit = agent.fit(obs, costs)
    assert fit["val_states"] == 400 and fit["train_states"] == 1600
    assert fit["val_loss"] < 0.1 * fit["val_loss_of_zero"]
    assert fit["val_agree"] > 0.9 and 0 <= fit["val_regret_veh_s"] < 3.0
    test_obs, test_costs = _data(500, 1)
    chosen = np.array([int(agent.act(o)[0]) for o in test_obs])
    assert (chosen == test_costs.argmin(1)).mean() > 0.9
    assert agent.act(test_obs[0], explore=True)[0] == agent.act(test_obs[0], explore=False)[0]


def test_an_infeasible_action_is_never_chosen() -> None:
    agent = RolloutQAgent(SPACE, RolloutQConfig(epochs=20), seed=0)
    agent.fit(*_data(1000, 0))
    obs = np.array([0.9, 0.1, 0.0, 1.0, 1.0])  # action 0 would be cheapest, but it is masked out
    assert np.argmin(agent.costs(obs)) == 0
    assert agent.act(obs)[0] in (1.0, 2.0)
    assert agent.act(np.array([0.9, 0.1, 0.0, 0.0, 1.0]))[0] == 2.0  # the only feasible one


def test_its_continuation_arrays_give_the_rollouts_the_same_costs() -> None:
    from sim_bridge.backends.sumo.session import network_costs

    agent = RolloutQAgent(SPACE, RolloutQConfig(epochs=5), seed=0)
    agent.fit(*_data(400, 0))
    net = agent.continuation()
    assert [w.shape for w, _ in net["layers"]] == [(128, 5), (128, 128), (3, 128)]
    for obs in _data(50, 2)[0]:
        # the network is fitted on costs / cost_scale: the rollouts need only its argmin
        np.testing.assert_allclose(
            network_costs(net, obs) * agent.config.cost_scale, agent.costs(obs), rtol=1e-4, atol=1e-3
        )


def test_checkpoint_round_trip_through_the_envelope_and_the_factory() -> None:
    agent = build_agent("rollout", SPACE, 3, {"hidden": 16, "epochs": 5})
    assert isinstance(agent, RolloutQAgent)
    agent.fit(*_data(400, 0))
    data = Envelope(algo="rollout", spec_json="{}", agent=agent.state_dict()).pack()
    state = Envelope.unpack(data)
    other = build_agent("rollout", SPACE, 9, {"hidden": 16})  # the fit settings come from the state
    other.load_state_dict(state.agent)
    assert isinstance(other, RolloutQAgent) and other.config.epochs == 5
    obs = _data(50, 2)[0]
    assert np.array_equal(agent.costs(obs), other.costs(obs))
    assert other.fitted_states == 400
    wrong = build_agent("rollout", SPACE, 0, {"hidden": 32})
    with pytest.raises(ValueError, match="set hidden=16"):
        wrong.load_state_dict(state.agent)


def test_bad_inputs_name_the_fix() -> None:
    with pytest.raises(ValueError, match="box"):
        build_agent("rollout", SpaceSpec(obs_size=3, action_kind="box", action_low=(-1.0,), action_high=(1.0,)), 0)
    with pytest.raises(ValueError, match="unknown RolloutQConfig option"):
        build_agent("rollout", SPACE, 0, {"width": 3})
    with pytest.raises(ValueError, match="val_share"):
        RolloutQConfig(val_share=1.0)
    agent = RolloutQAgent(SPACE)
    with pytest.raises(ValueError, match="too few"):
        agent.fit(*_data(20, 0))
    with pytest.raises(ValueError, match="fit wants"):
        agent.fit(np.zeros((100, 4)), np.zeros((100, 3)))
    assert agent.update() == {}


def test_the_stack_and_the_agent_node_refuse_to_train_it_online() -> None:
    from cea_app.stack.config import StackConfig
    from cea_ros.nodes.agent_config import AgentNodeConfig

    with pytest.raises(ValueError, match="cea-train-rollout"):
        StackConfig(env="sumo", algo="rollout")
    with pytest.raises(ValueError, match="learns offline"):
        AgentNodeConfig(ns="tl", algo="rollout")
    AgentNodeConfig(ns="tl", algo="rollout", learn=False, explore=False, wait_for_restore=True)


def test_train_rollout_refuses_bad_arguments_in_one_line() -> None:
    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "cea_app.train_rollout", "--out", "/nonexistent/x", *args],
            capture_output=True,
            text=True,
            timeout=120,
        )

    for args, message in (
        (("--rounds", "0"), "--rounds must lie in"),
        (("--seeds", "a-b"), "--seeds must look like 1-7, 42,43 or both"),
        (("--p-plan", "0.9", "--p-random", "0.2"), "sum <= 1"),
        (("--traci",), "need libsumo"),
        (("--set", "width=3"), "unknown RolloutQConfig option"),
    ):
        r = run(*args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args, r.stderr)


def test_config_names_a_bad_size() -> None:
    with pytest.raises(ValueError, match="epochs must be an integer >= 1"):
        RolloutQConfig(epochs=0)
