"""MBPO: the ensemble learns a known system, rollouts fill the model pool, batches mix, state."""

import dataclasses

import numpy as np
import pytest
import torch

from cea_ros.core.agent import Agent, Transition
from cea_ros.core.config import MBPOConfig
from cea_ros.core.factory import build_agent
from cea_ros.core.mbpo import MBPOAgent
from cea_ros.core.spaces import SpaceSpec
from tests.unit.state_helpers import assert_same, saved

DISCRETE = SpaceSpec(obs_size=2, action_kind="discrete", action_n=2)
BOX = SpaceSpec(obs_size=2, action_kind="box", action_low=(-1.0,), action_high=(1.0,))
SMALL = MBPOConfig(
    hidden=16, buffer_size=600, warmup=32, batch_size=16, model_hidden=32, ensemble_size=3,
    model_every=50, model_updates=40, model_batch=64, rollout_batch=40, model_pool_rounds=3,
)  # fmt: skip


def system(i: int, space: SpaceSpec, agent: MBPOAgent) -> Transition:
    """s' = s + 0.1 * (+1 or -1 by the action), r = s[0]; episodes of 10 steps, truncated."""
    rng = np.random.default_rng(i)
    obs = rng.uniform(-1, 1, size=2)
    a = agent.act(obs)
    push = (1.0 if a[0] > 0.5 else -1.0) if space.discrete else float(a[0])
    nxt = obs + np.array([0.1 * push, 0.0])
    return Transition(obs, a, float(obs[0]), nxt, False, i % 10 == 9)


def run(agent: MBPOAgent, space: SpaceSpec, steps: int, start: int = 0) -> list[float]:
    out = []
    for i in range(start, start + steps):
        agent.observe(system(i, space, agent))
        info = agent.update()
        if info:
            out.append(info["critic_loss"])
    return out


@pytest.mark.parametrize("space", [DISCRETE, BOX], ids=["discrete", "box"])
def test_the_model_learns_the_system_and_rollouts_fill_the_pool(space: SpaceSpec) -> None:
    agent = MBPOAgent(space, SMALL, seed=0)
    assert isinstance(agent, Agent)
    run(agent, space, 203)  # rounds due at 50, 100, 150, 200, each trained over 4 steps (40 updates, 10 a step)
    assert agent.model_rounds == 4 and len(agent.model_pool) == 3 * 40  # keeps 3
    assert agent.model_pool.is_cf[: len(agent.model_pool)].all() and agent.buffer.n_cf == 0
    rng = np.random.default_rng(123)
    obs = torch.as_tensor(rng.uniform(-1, 1, size=(64, 2)), dtype=torch.float32)
    act = torch.ones(64, 1) if space.discrete else torch.full((64, 1), 0.5)
    m = agent.model
    with torch.no_grad():
        mean = torch.stack([m(m.inputs(obs, act), k)[0] for k in range(3)]).mean(0) * m.out_std + m.out_mean
    np.testing.assert_allclose(mean[:, 0].numpy(), (0.1 if space.discrete else 0.05) * np.ones(64), atol=0.03)
    assert np.corrcoef(mean[:, 2].numpy(), obs[:, 0].numpy())[0, 1] > 0.95  # the reward, r = s[0]


def test_batches_mix_real_and_model_rows_by_the_real_ratio() -> None:
    agent = MBPOAgent(DISCRETE, SMALL, seed=0)
    run(agent, DISCRETE, 40)
    batch, _ = agent._sample()
    assert not batch.is_cf.any()  # before the first model round: real rows only
    run(agent, DISCRETE, 40, start=40)
    batch, _ = agent._sample()
    assert len(batch.obs) == 16 and int(batch.is_cf.sum()) == 8 and (batch.indices[batch.is_cf] == -1).all()


@pytest.mark.parametrize("space", [DISCRETE, BOX], ids=["discrete", "box"])
def test_state_round_trip_is_exact_and_determinism(space: SpaceSpec) -> None:
    a, b = MBPOAgent(space, SMALL, seed=4), MBPOAgent(space, SMALL, seed=4)
    assert run(a, space, 110) == run(b, space, 110)
    other = MBPOAgent(space, SMALL, seed=9)
    other.load_state_dict(saved(a.state_dict()))
    assert_same(other.state_dict(), a.state_dict())
    assert run(a, space, 45, start=110) == run(other, space, 45, start=110)  # a model round at 150


def test_the_factory_and_bad_options() -> None:
    agent = build_agent("mbpo", DISCRETE, 0, {"hidden": 8, "rollout_batch": 10})
    assert isinstance(agent, MBPOAgent) and agent.config.real_ratio == 0.5
    with pytest.raises(ValueError, match="real_ratio"):
        build_agent("mbpo", BOX, 0, {"real_ratio": 1.5})
    with pytest.raises(ValueError, match="ensemble_size"):
        build_agent("mbpo", BOX, 0, {"ensemble_size": 0})


def test_a_model_round_is_spread_over_steps_unless_asked_whole() -> None:
    sliced = MBPOAgent(DISCRETE, SMALL, seed=0)
    run(sliced, DISCRETE, 50)  # the round is due at the 50th step: its first 10 updates only
    assert sliced.model_rounds == 0 and sliced._model_left == 30 and len(sliced.model_pool) == 0
    run(sliced, DISCRETE, 3, start=50)
    assert sliced.model_rounds == 1 and sliced._model_left == 0 and len(sliced.model_pool) == 40
    whole = MBPOAgent(DISCRETE, dataclasses.replace(SMALL, model_updates_per_step=0), seed=0)
    run(whole, DISCRETE, 50)
    assert whole.model_rounds == 1 and len(whole.model_pool) == 40
    with pytest.raises(ValueError, match="model_updates_per_step"):
        MBPOConfig(model_updates_per_step=-1)
