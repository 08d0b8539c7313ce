"""SAC (discrete and box): the policy's densities, feasibility, the temperature, learning, state."""

import math

import numpy as np
import pytest
import torch

from cea_ros.core.agent import Agent, Transition
from cea_ros.core.config import SACConfig
from cea_ros.core.factory import build_agent
from cea_ros.core.sac import SACAgent
from cea_ros.core.spaces import SpaceSpec
from tests.unit.state_helpers import assert_same, saved

DISCRETE = SpaceSpec(obs_size=3, action_kind="discrete", action_n=3)
BOX = SpaceSpec(obs_size=3, action_kind="box", action_low=(-2.0, 0.0), action_high=(2.0, 1.0))
SMALL = SACConfig(hidden=32, buffer_size=400, warmup=16, batch_size=16)


def bandit(i: int, space: SpaceSpec, agent: SACAgent) -> Transition:
    """A contextual bandit: discrete reward 1 for the action ``i % n`` shown one-hot-ish in the state;
    box reward minus the squared distance to the state's first component (scaled into the box)."""
    rng = np.random.default_rng(i)
    if space.discrete:
        k = i % space.action_n
        obs = np.eye(3)[k] + 0.05 * rng.normal(size=3)
        a = agent.act(obs)
        r = 1.0 if int(a[0]) == k else 0.0
    else:
        obs = rng.uniform(-1, 1, size=3)
        a = agent.act(obs)
        r = -float((a[0] - 2 * obs[0]) ** 2 + (a[1] - 0.5) ** 2)
    return Transition(obs, a, r, obs, True, False)


def run(agent: SACAgent, space: SpaceSpec, steps: int, start: int = 0) -> list[tuple[float, float]]:
    out = []
    for i in range(start, start + steps):
        agent.observe(bandit(i, space, agent))
        info = agent.update()
        if info:
            out.append((info["critic_loss"], info["alpha"]))
    return out


def test_protocol_and_actions() -> None:
    d = SACAgent(DISCRETE, SMALL, seed=0)
    assert isinstance(d, Agent)
    acts = np.array([d.act(np.zeros(3))[0] for _ in range(600)])
    assert set(acts) == {0.0, 1.0, 2.0}  # an untrained softmax policy samples every action
    assert d.act(np.zeros(3), explore=False) == d.act(np.zeros(3), explore=False)
    b = SACAgent(BOX, SMALL, seed=0)
    acts = np.array([b.act(np.zeros(3)) for _ in range(300)])
    assert acts.shape == (300, 2) and acts.dtype == np.float64
    assert np.all(acts >= [-2.0, 0.0]) and np.all(acts <= [2.0, 1.0]) and acts[:, 0].std() > 0.3


def test_box_log_density_is_the_squashed_gaussian_s() -> None:
    agent = SACAgent(BOX, SMALL, seed=3)
    obs = torch.as_tensor(np.random.default_rng(0).normal(size=(64, 3)), dtype=torch.float32)
    a, logp = agent.actor(obs, generator=torch.Generator().manual_seed(1))
    mu, log_std = agent.actor.body(obs).chunk(2, dim=-1)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mu, log_std.clamp(-20, 2).exp()),
        [
            torch.distributions.TanhTransform(),
            torch.distributions.AffineTransform(agent.actor.center, agent.actor.half_width),
        ],
    )
    a_in = a.clamp(torch.tensor([-2.0, 0.0]) + 1e-6, torch.tensor([2.0, 1.0]) - 1e-6)
    torch.testing.assert_close(logp, dist.log_prob(a_in).sum(-1), rtol=1e-3, atol=1e-3)


def test_infeasible_actions_are_never_chosen_nor_valued() -> None:
    space = SpaceSpec(obs_size=4, action_kind="discrete", action_n=2, action_mask=(2, 3))
    agent = SACAgent(space, SMALL, seed=0)
    only_1 = np.array([0.3, -0.2, 0.0, 1.0])
    assert {agent.act(only_1)[0] for _ in range(200)} == {1.0}
    assert agent.act(only_1, explore=False)[0] == 1.0
    probs, logp = agent._policy(torch.as_tensor(only_1, dtype=torch.float32).view(1, -1))
    assert probs[0, 0] == 0.0 and logp[0, 0] == 0.0 and torch.isfinite(logp).all()


def test_the_temperature_tracks_the_target_entropy() -> None:
    assert SACAgent(DISCRETE, SMALL).target_entropy == pytest.approx(0.98 * math.log(3))
    assert SACAgent(BOX, SMALL).target_entropy == -2.0
    for target, direction in ((0.0, -1), (10.0, 1)):  # below / above any entropy the policy can have
        agent = SACAgent(DISCRETE, SACConfig(**{**SMALL.__dict__, "alpha_lr": 0.05}), seed=0)
        agent.target_entropy = target
        alphas = [a for _, a in run(agent, DISCRETE, 40)]
        assert len(alphas) > 20 and all(np.sign(np.diff(alphas)) == direction)


@pytest.mark.parametrize("space", [DISCRETE, BOX], ids=["discrete", "box"])
def test_learns_a_contextual_bandit(space: SpaceSpec) -> None:
    agent = SACAgent(space, SACConfig(**{**SMALL.__dict__, "actor_lr": 3e-3, "critic_lr": 3e-3}), seed=0)
    run(agent, space, 700)
    rng = np.random.default_rng(99)
    if space.discrete:
        right = [agent.act(np.eye(3)[k] + 0.05 * rng.normal(size=3), explore=False)[0] == k for k in range(3)]
        assert all(right)
    else:
        obs = rng.uniform(-1, 1, size=(20, 3))
        err = [abs(agent.act(o, explore=False)[0] - 2 * o[0]) for o in obs]
        assert float(np.mean(err)) < 0.3


def test_nan_rows_dropped_and_counted() -> None:
    agent = SACAgent(DISCRETE, SMALL, seed=0)
    agent.buffer.add_batch(
        np.full((5, 3), np.nan), np.zeros((5, 1)), np.zeros(5), np.zeros((5, 3)), np.zeros(5), is_cf=True
    )
    run(agent, DISCRETE, 40)
    assert agent.nonfinite_rows > 0
    assert all(torch.isfinite(p).all() for p in agent.critic.parameters())
    with pytest.raises(ValueError, match="index"):
        agent.observe(Transition(np.zeros(3), np.array([5.0]), 0.0, np.zeros(3), False, False))


@pytest.mark.parametrize("space", [DISCRETE, BOX], ids=["discrete", "box"])
@pytest.mark.parametrize("per", [False, True])
def test_state_round_trip_is_exact_and_determinism(space: SpaceSpec, per: bool) -> None:
    cfg = SACConfig(**{**SMALL.__dict__, "per": per})
    a, b = SACAgent(space, cfg, seed=5), SACAgent(space, cfg, seed=5)
    assert run(a, space, 30) == run(b, space, 30)
    state = saved(a.state_dict())
    other = SACAgent(space, cfg, seed=6)
    other.load_state_dict(state)
    assert_same(other.state_dict(), a.state_dict())
    assert run(a, space, 10, start=30) == run(other, space, 10, start=30)
    with pytest.raises(ValueError, match="space"):
        SACAgent(SpaceSpec(obs_size=3, action_kind="discrete", action_n=4), cfg).load_state_dict(state)


def test_the_factory_builds_sac_for_both_kinds() -> None:
    assert isinstance(build_agent("sac", DISCRETE, 0, {"hidden": 8}), SACAgent)
    agent = build_agent("sac-per", BOX, 0, {"hidden": 8, "buffer_size": 100})
    assert isinstance(agent, SACAgent) and agent.config.per
    with pytest.raises(ValueError, match="alpha_lr"):
        build_agent("sac", BOX, 0, {"alpha_lr": -1.0})
