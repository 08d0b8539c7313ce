"""DDPG: exploration inside the box, soft targets, PER priorities, NaN rows, state round trip."""

import numpy as np
import pytest
import torch

from cea_ros.core.agent import Agent, Transition
from cea_ros.core.config import DDPGConfig
from cea_ros.core.ddpg import DDPGAgent
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.updates import soft_update
from tests.unit.state_helpers import assert_same, saved

SPACE = SpaceSpec(obs_size=3, action_kind="box", action_low=(-2.0, 0.0), action_high=(2.0, 1.0))
SMALL = DDPGConfig(hidden=16, buffer_size=300, warmup=10, batch_size=8)


def transition(i, a):
    o = np.array([np.sin(i), np.cos(i), 0.1 * (i % 5)])
    n = np.array([np.sin(i + 1), np.cos(i + 1), 0.1 * ((i + 1) % 5)])
    return Transition(o, np.asarray(a, dtype=np.float64), -float(np.sum(np.square(a))), n, False, i % 9 == 8)


def run(agent, steps, start=0):
    out = []
    for i in range(start, start + steps):
        obs = transition(i, [0.0, 0.0]).obs
        agent.observe(transition(i, agent.act(obs)))
        info = agent.update()
        if info:
            out.append((info["critic_loss"], info["actor_loss"]))
    return out


def test_protocol_and_actions_inside_the_box():
    agent = DDPGAgent(SPACE, SMALL, seed=0)
    assert isinstance(agent, Agent)
    low, high = np.array([-2.0, 0.0]), np.array([2.0, 1.0])
    warm = np.array([agent.act(np.zeros(3)) for _ in range(200)])  # warm-up: uniform over the box
    assert warm.shape == (200, 2) and warm.dtype == np.float64
    assert np.all(warm >= low) and np.all(warm <= high)
    assert warm[:, 0].std() > 0.9  # uniform on [-2, 2] has std 1.15
    greedy = agent.act(np.zeros(3), explore=False)
    assert np.all(greedy >= low) and np.all(greedy <= high)
    np.testing.assert_array_equal(greedy, agent.act(np.zeros(3), explore=False))


def test_noise_is_sigma_times_half_width():
    cfg = DDPGConfig(hidden=16, buffer_size=300, warmup=0, batch_size=8, sigma=0.1)
    agent = DDPGAgent(SPACE, cfg, seed=0)
    obs = np.zeros(3)
    mu = agent.act(obs, explore=False)
    noise = np.array([agent.act(obs) for _ in range(3000)]) - mu
    # std 0.1 * 2 = 0.2 in dim 0, 0.1 * 0.5 = 0.05 in dim 1 (mu sits mid-box, so clipping is rare)
    np.testing.assert_allclose(noise.std(axis=0), [0.2, 0.05], rtol=0.06)


def test_soft_update_formula():
    g = torch.Generator().manual_seed(0)
    src, dst = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    with torch.no_grad():
        for p in list(src.parameters()) + list(dst.parameters()):
            p.uniform_(-1, 1, generator=g)
    before = [p.clone() for p in dst.parameters()]
    soft_update(dst, src, 0.25)
    for b, s, d in zip(before, src.parameters(), dst.parameters()):
        torch.testing.assert_close(d, 0.75 * b + 0.25 * s)


def test_targets_move_by_tau_per_step():
    cfg = DDPGConfig(**{**SMALL.__dict__, "tau": 0.5, "actor_lr": 0.05, "critic_lr": 0.05})
    agent = DDPGAgent(SPACE, cfg, seed=0)
    run(agent, 12)
    nets = [(agent.actor, agent.actor_target), (agent.critic, agent.critic_target)]
    before = [[p.clone() for p in t.parameters()] for _, t in nets]
    agent.observe(transition(12, agent.act(np.zeros(3))))
    agent.update()
    for (net, target), old in zip(nets, before):
        moved = False
        for b, s, d in zip(old, net.parameters(), target.parameters()):
            torch.testing.assert_close(d, 0.5 * b + 0.5 * s)
            moved |= not torch.allclose(d, b)
        assert moved


def test_rejects_discrete_space_and_wrong_action():
    with pytest.raises(ValueError, match="rdqn"):
        DDPGAgent(SpaceSpec(3, "discrete", action_n=2))
    with pytest.raises(ValueError, match="2 components"):
        DDPGAgent(SPACE, SMALL).observe(transition(0, [0.0]))


def test_per_priorities_are_abs_td_plus_eps():
    cfg = DDPGConfig(
        **{**SMALL.__dict__, "per": True, "alpha": 1.0, "batch_size": 300, "buffer_size": 300, "warmup": 300}
    )
    agent = DDPGAgent(SPACE, cfg, seed=0)
    for i in range(300):
        agent.observe(transition(i, [0.5, 0.5]))
    # capture |TD| the critic sees before the step
    b = agent.buffer.gather(np.arange(300))
    with torch.no_grad():
        nxt = torch.as_tensor(b.next_obs)
        y = torch.as_tensor(b.reward) + cfg.gamma * (1 - torch.as_tensor(b.done)) * agent.critic_target(
            nxt, agent.actor_target(nxt)
        )
        td = (agent.critic(torch.as_tensor(b.obs), torch.as_tensor(b.action)) - y).abs().numpy()
    idx = None
    orig = agent.buffer.sample

    def sample(n):
        nonlocal idx
        batch = orig(n)
        idx = batch.indices
        return batch

    agent.buffer.sample = sample
    agent.update()
    np.testing.assert_allclose(agent.buffer.sum_tree[idx], td[idx] + cfg.prior_eps, rtol=1e-4)


def test_nan_rows_dropped_and_counted():
    agent = DDPGAgent(SPACE, SMALL, seed=0)
    agent.buffer.add_batch(
        np.full((5, 3), np.nan), np.zeros((5, 2)), np.zeros(5), np.zeros((5, 3)), np.zeros(5), is_cf=True
    )
    run(agent, 20)
    assert agent.nonfinite_rows > 0
    assert all(torch.isfinite(p).all() for p in agent.critic.parameters())
    bad = transition(0, [0.0, 0.0])
    agent.observe(Transition(bad.obs, bad.action, 0.0, np.full(3, np.inf), False, False))
    assert agent.rejected_transitions == 1


def test_seeded_determinism():
    a = run(DDPGAgent(SPACE, SMALL, seed=5), 30)
    b = run(DDPGAgent(SPACE, SMALL, seed=5), 30)
    c = run(DDPGAgent(SPACE, SMALL, seed=6), 30)
    assert len(a) == 21 and a == b
    assert a != c


@pytest.mark.parametrize("per", [False, True])
def test_state_dict_round_trip_is_exact(per):
    cfg = DDPGConfig(**{**SMALL.__dict__, "per": per})
    agent = DDPGAgent(SPACE, cfg, seed=1)
    run(agent, 25)
    state = saved(agent.state_dict())
    assert_same(state, agent.state_dict())
    other = DDPGAgent(SPACE, cfg, seed=2)
    other.load_state_dict(state)
    assert_same(other.state_dict(), agent.state_dict())
    assert run(agent, 10, start=30) == run(other, 10, start=30)
    assert_same(other.state_dict(), agent.state_dict())


def test_load_accepts_optimizer_state_with_string_keys():
    agent = DDPGAgent(SPACE, SMALL, seed=1)
    run(agent, 15)
    state = agent.state_dict()
    for name in ("actor_opt", "critic_opt"):  # as a serialiser that stringifies dict keys leaves it
        opt = state[name]
        state[name] = {
            "state": {str(k): v for k, v in opt["state"].items()},
            "param_groups": [{**g, "betas": list(g["betas"])} for g in opt["param_groups"]],
        }
    other = DDPGAgent(SPACE, SMALL, seed=2)
    other.load_state_dict(state)
    assert_same(other.state_dict()["critic_opt"], agent.state_dict()["critic_opt"])


def test_load_refuses_other_box():
    state = DDPGAgent(SPACE, SMALL).state_dict()
    other = SpaceSpec(3, "box", action_low=(-1.0, 0.0), action_high=(1.0, 1.0))
    with pytest.raises(ValueError, match="low"):
        DDPGAgent(other, SMALL).load_state_dict(state)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("actor_lr", 0.0, "actor_lr"),
        ("critic_lr", -1.0, "critic_lr"),
        ("tau", 0.0, "tau"),
        ("tau", 1.5, "tau"),
        ("sigma", -0.1, "sigma"),
        ("gamma", 1.0, "gamma"),
        ("buffer_size", 0, "buffer_size"),
        ("batch_size", 10**6, "batch_size"),
        ("warmup", -1, "warmup"),
        ("hidden_layers", 0, "hidden_layers"),
        ("sigma", float("nan"), "sigma"),
        ("random_warmup", "yes", "random_warmup"),
    ],
)
def test_config_rejects(field, value, match):
    with pytest.raises(ValueError, match=match):
        DDPGConfig(**{field: value})


def test_config_paper_defaults():
    c = DDPGConfig()
    assert (c.actor_lr, c.critic_lr, c.hidden, c.buffer_size, c.warmup) == (2e-4, 2e-4, 128, 50000, 5000)
    assert (c.gamma, c.sigma, c.tau, c.batch_size) == (0.98, 0.01, 0.005, 128)


@pytest.mark.parametrize("as_terminal", [False, True])
def test_a_truncated_step_is_terminal_only_when_asked(as_terminal):
    agent = DDPGAgent(SPACE, DDPGConfig(**{**SMALL.__dict__, "truncation_is_terminal": as_terminal}), seed=0)
    o = np.zeros(3)
    agent.observe(Transition(o, np.array([0.0, 0.5]), 1.0, o, False, True))
    agent.observe(Transition(o, np.array([0.0, 0.5]), 1.0, o, True, False))
    assert agent.buffer.done[:2].tolist() == [float(as_terminal), 1.0]
