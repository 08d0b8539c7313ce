"""PPO (discrete and box): rollouts, GAE, the clipped update, densities, feasibility, state."""

import numpy as np
import pytest
import torch

from cea_ros.core.agent import Agent, Transition
from cea_ros.core.config import PPOConfig
from cea_ros.core.factory import build_agent
from cea_ros.core.ppo import PPOAgent
from cea_ros.core.spaces import SpaceSpec
from tests.unit.state_helpers import assert_same, saved

DISCRETE = SpaceSpec(obs_size=3, action_kind="discrete", action_n=3)
BOX = SpaceSpec(obs_size=3, action_kind="box", action_low=(-2.0, 0.0), action_high=(2.0, 1.0))
SMALL = PPOConfig(hidden=32, rollout_steps=64, minibatch_size=16, epochs=4)


def bandit(i: int, space: SpaceSpec, agent: PPOAgent) -> Transition:
    """Discrete: reward 1 for the action shown in the state; box: minus the squared miss of 2 x obs[0]."""
    rng = np.random.default_rng(i)
    if space.discrete:
        k = i % 3
        obs = np.eye(3)[k] + 0.05 * rng.normal(size=3)
        a = agent.act(obs)
        r = 1.0 if int(a[0]) == k else 0.0
    else:
        obs = rng.uniform(-1, 1, size=3)
        a = agent.act(obs)
        r = -float((a[0] - 2 * obs[0]) ** 2)
    return Transition(obs, a, r, obs, True, False)


def run(agent: PPOAgent, space: SpaceSpec, steps: int, start: int = 0) -> list[float]:
    out = []
    for i in range(start, start + steps):
        agent.observe(bandit(i, space, agent))
        info = agent.update()
        if info:
            out.append(info["actor_loss"])
    return out


def test_protocol_rollouts_and_actions() -> None:
    agent = PPOAgent(DISCRETE, SMALL, seed=0)
    assert isinstance(agent, Agent)
    infos = [agent.update() for _ in range(1)]
    assert infos == [{}]
    losses = run(agent, DISCRETE, 130)
    assert len(losses) == 2 and agent.updates == 2 and len(agent.rollout) == 2  # 130 = 2 x 64 + 2
    assert agent.grad_steps == 2 * 4 * 4  # updates x epochs x minibatches
    b = PPOAgent(BOX, SMALL, seed=0)
    acts = np.array([b.act(np.zeros(3)) for _ in range(300)])
    assert np.all(acts >= [-2.0, 0.0]) and np.all(acts <= [2.0, 1.0]) and acts[:, 0].std() > 0.3
    assert np.array_equal(b.act(np.zeros(3), explore=False), b.act(np.zeros(3), explore=False))


def test_gae_by_hand_with_a_cut_chain() -> None:
    cfg = PPOConfig(hidden=8, rollout_steps=4, minibatch_size=2, gamma=0.9, gae_lambda=0.5)
    agent = PPOAgent(DISCRETE, cfg, seed=0)
    s = [np.full(3, float(i)) for i in range(6)]
    # 0 -> 1 -> 2 (terminated); then 3 -> 4 (a step is missing before 3's successor 5)
    agent.rollout = [
        Transition(s[0], np.array([0.0]), 1.0, s[1], False, False),
        Transition(s[1], np.array([0.0]), 2.0, s[2], True, False),
        Transition(s[3], np.array([0.0]), 3.0, s[4], False, False),
        Transition(s[5], np.array([0.0]), 4.0, s[0], False, True),
    ]
    obs = np.stack([t.obs for t in agent.rollout]).astype(np.float32)
    nxt = np.stack([t.next_obs for t in agent.rollout]).astype(np.float32)
    with torch.no_grad():
        v = {i: float(agent.critic(torch.as_tensor(s[i], dtype=torch.float32).view(1, -1))) for i in range(6)}
    adv, ret = agent._advantages(obs, nxt)
    d0 = 1.0 + 0.9 * v[1] - v[0]
    d1 = 2.0 - v[1]  # terminated: no bootstrap
    d2 = 3.0 + 0.9 * v[4] - v[3]  # its next state is not the next row's state: the chain is cut
    d3 = 4.0 + 0.9 * v[0] - v[5]  # truncated: bootstrap, and the chain ends
    want = [d0 + 0.45 * d1, d1, d2, d3]
    np.testing.assert_allclose(adv, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ret, np.array(want) + [v[0], v[1], v[3], v[5]], rtol=1e-5, atol=1e-6)


def test_box_log_density_is_the_squashed_gaussian_s() -> None:
    agent = PPOAgent(BOX, PPOConfig(hidden=8, init_log_std=-0.5), seed=1)
    obs = torch.as_tensor(np.random.default_rng(0).normal(size=(32, 3)), dtype=torch.float32)
    a = agent.actor.sample(obs, False, torch.Generator().manual_seed(2))
    logp, _ = agent.actor.log_prob(obs, a)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(agent.actor.body(obs), agent.actor.log_std.exp()),
        [
            torch.distributions.TanhTransform(),
            torch.distributions.AffineTransform(agent.actor.center, agent.actor.half_width),
        ],
    )
    torch.testing.assert_close(logp, dist.log_prob(a).sum(-1), rtol=1e-3, atol=1e-3)


def test_infeasible_actions_are_never_chosen() -> None:
    space = SpaceSpec(obs_size=4, action_kind="discrete", action_n=2, action_mask=(2, 3))
    agent = PPOAgent(space, SMALL, seed=0)
    only_1 = np.array([0.3, -0.2, 0.0, 1.0])
    assert {agent.act(only_1)[0] for _ in range(200)} == {1.0} and agent.act(only_1, False)[0] == 1.0


@pytest.mark.parametrize("space", [DISCRETE, BOX], ids=["discrete", "box"])
def test_learns_a_contextual_bandit(space: SpaceSpec) -> None:
    agent = PPOAgent(space, PPOConfig(**{**SMALL.__dict__, "actor_lr": 3e-3, "critic_lr": 3e-3}), seed=0)
    run(agent, space, 1500)
    rng = np.random.default_rng(99)
    if space.discrete:
        assert all(agent.act(np.eye(3)[k] + 0.05 * rng.normal(size=3), False)[0] == k for k in range(3))
    else:
        obs = rng.uniform(-1, 1, size=(20, 3))
        assert float(np.mean([abs(agent.act(o, False)[0] - 2 * o[0]) for o in obs])) < 0.3


@pytest.mark.parametrize("space", [DISCRETE, BOX], ids=["discrete", "box"])
def test_state_round_trip_is_exact_and_determinism(space: SpaceSpec) -> None:
    a, b = PPOAgent(space, SMALL, seed=5), PPOAgent(space, SMALL, seed=5)
    assert run(a, space, 100) == run(b, space, 100)
    state = saved(a.state_dict())
    other = PPOAgent(space, SMALL, seed=6)
    other.load_state_dict(state)
    assert_same(other.state_dict(), a.state_dict())
    assert run(a, space, 60, start=100) == run(other, space, 60, start=100)
    with pytest.raises(ValueError, match="space"):
        PPOAgent(SpaceSpec(obs_size=3, action_kind="discrete", action_n=4), SMALL).load_state_dict(state)


def test_bad_input_and_the_factory() -> None:
    agent = build_agent("ppo", DISCRETE, 0, {"hidden": 8})
    assert isinstance(agent, PPOAgent)
    agent.observe(Transition(np.full(3, np.nan), np.array([0.0]), 0.0, np.zeros(3), False, False))
    assert agent.rejected_transitions == 1 and agent.rollout == []
    with pytest.raises(ValueError, match="index"):
        agent.observe(Transition(np.zeros(3), np.array([7.0]), 0.0, np.zeros(3), False, False))
    with pytest.raises(ValueError, match="minibatch_size"):
        build_agent("ppo", BOX, 0, {"rollout_steps": 8, "minibatch_size": 16})
    with pytest.raises(ValueError, match="per"):
        build_agent("ppo", BOX, 0, {"per": True})


def _fixed_rollout(agent: PPOAgent, n: int, start: int = 0) -> None:
    """``n`` bandit transitions with actions that do not depend on the agent (for exact comparisons)."""
    for i in range(start, start + n):
        obs = np.eye(3)[i % 3]
        agent.observe(Transition(obs, np.array([float(i % 2)]), float(i % 3 == 0), obs, True, False))


def test_a_spread_update_ends_where_the_whole_one_does() -> None:
    whole = PPOAgent(DISCRETE, PPOConfig(**{**SMALL.__dict__, "minibatches_per_step": 0}), seed=3)
    spread = PPOAgent(DISCRETE, PPOConfig(**{**SMALL.__dict__, "minibatches_per_step": 3}), seed=3)
    _fixed_rollout(whole, 64)
    _fixed_rollout(spread, 64)
    assert whole.update()["updates"] == 1.0 and whole.grad_steps == 16  # 4 epochs x 4 minibatches
    calls = 0
    while spread.updates == 0:
        info = spread.update()
        calls += 1
        assert spread.grad_steps == min(3 * calls, 16) and "actor_loss" in info
        assert info["grad_steps"] == spread.grad_steps and info["updates"] == spread.updates  # every call
    assert calls == 6 and spread.rollout == []  # ceil(16 / 3) calls; the next rollout started at once
    assert_same(spread.actor.state_dict(), whole.actor.state_dict())
    assert_same(spread.critic.state_dict(), whole.critic.state_dict())
    assert spread.update() == {}  # nothing pending, the new rollout is empty


def test_an_update_in_progress_survives_a_checkpoint_and_a_full_rollout_finishes_it() -> None:
    cfg = PPOConfig(**{**SMALL.__dict__, "minibatches_per_step": 2})
    a = PPOAgent(DISCRETE, cfg, seed=1)
    _fixed_rollout(a, 64)
    a.update()
    a.update()  # 4 of 16 steps done
    state = saved(a.state_dict())
    b = PPOAgent(DISCRETE, cfg, seed=9)
    b.load_state_dict(state)
    assert_same(b.state_dict(), a.state_dict())
    for agent in (a, b):
        _fixed_rollout(agent, 64, start=64)  # the next rollout fills before the update is done
        info = agent.update()  # so this call finishes it and starts the next (2 steps of it)
        assert agent.updates == 1 and agent.grad_steps == 18 and agent.rollout == []
        assert info["updates"] == 1.0 and info["grad_steps"] == 18.0
    assert_same(b.state_dict(), a.state_dict())
    old = saved(a.state_dict())
    del old["pending"]  # a state saved before updates were spread
    c = PPOAgent(DISCRETE, cfg, seed=9)
    c.load_state_dict(old)
    assert c._pending is None and c.updates == 1 and c.grad_steps == 18


def test_a_slow_update_never_lets_the_rollout_grow_past_its_size() -> None:
    # 40 minibatch steps an update at 1 per env step: each rollout of 16 fills before its update ends
    cfg = PPOConfig(hidden=8, rollout_steps=16, minibatch_size=4, epochs=10, minibatches_per_step=1)
    agent = PPOAgent(DISCRETE, cfg, seed=0)
    for i in range(200):
        _fixed_rollout(agent, 1, start=i)
        assert len(agent.rollout) <= 16
        agent.update()
    assert agent.updates >= 10 and agent.grad_steps >= 10 * 40
