"""Rainbow DQN: C51 projection by hand, noisy layers, n-step/1-step replay, NaN rows, state round trip."""

import numpy as np
import pytest
import torch

from cea_ros.core.agent import Agent, Transition
from cea_ros.core.config import RainbowConfig
from cea_ros.core.networks import NoisyLinear
from cea_ros.core.rainbow import RainbowAgent, project_distribution
from cea_ros.core.spaces import SpaceSpec
from tests.unit.state_helpers import assert_same, saved

SPACE = SpaceSpec(obs_size=3, action_kind="discrete", action_n=2)
SMALL = RainbowConfig(
    hidden=16, atoms=11, v_min=-5.0, v_max=5.0, memory_size=200, batch_size=8, warmup=8, target_update=5, n_step=3
)


def transition(i, a=0, term=False, trunc=False, r=None):
    o = np.array([i, 0.5 * i, 1.0], dtype=np.float64) / 10
    n = np.array([i + 1, 0.5 * (i + 1), 1.0], dtype=np.float64) / 10
    return Transition(o, np.array([float(a)]), float(i % 3) if r is None else r, n, term, trunc)


def run(agent, steps, start=0):
    losses = []
    for i in range(start, start + steps):
        agent.observe(transition(i, a=int(agent.act(transition(i).obs)[0]), trunc=(i % 7 == 6)))
        out = agent.update()
        if out:
            losses.append(out["loss"])
    return losses


# ------------------------------------------------------------------------------- C51 projection
def test_projection_by_hand():
    p = torch.zeros(5, 5)
    p[:, 2] = 1.0  # all mass on z = 2 (atoms 0..4, dz = 1)
    r = torch.tensor([0.5, 0.5, 1.0, 10.0, -3.0])
    done = torch.tensor([0.0, 1.0, 0.0, 0.0, 0.0])
    disc = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.5])
    got = project_distribution(p, r, done, disc, 0.0, 4.0)
    expect = torch.tensor(
        [
            [0, 0, 0.5, 0.5, 0],  # 2.5 splits between atoms 2 and 3
            [0.5, 0.5, 0, 0, 0],  # terminal: r = 0.5 for every atom
            [0, 0, 0, 1.0, 0],  # lands exactly on atom 3: no mass lost
            [0, 0, 0, 0, 1.0],  # clamped to v_max
            [1.0, 0, 0, 0, 0],  # -3 + 0.5 * 2 = -2 clamped to v_min
        ]
    )
    torch.testing.assert_close(got, expect)


def test_the_authors_projection_drops_a_shifted_atom_that_lands_on_an_atom():
    p = torch.zeros(3, 5)
    p[:, 2] = 1.0
    r, disc = torch.tensor([0.0, 1.0, 0.5]), torch.ones(3)
    got = project_distribution(p, r, torch.tensor([1.0, 0.0, 0.0]), disc, 0.0, 4.0, drops_exact=True)
    expect = torch.tensor([[0, 0, 0, 0, 0], [0, 0, 0, 0, 0], [0, 0, 0.5, 0.5, 0]])  # a crash worth 0 teaches nothing
    torch.testing.assert_close(got, expect)


def test_the_authors_probability_floor_and_batch_mean_weights():
    cfg = RainbowConfig(**{**SMALL.__dict__, "prob_floor": 0.05, "per_weights_batch_mean": True, "per": True})
    agent = RainbowAgent(SPACE, cfg, seed=0)
    obs = torch.as_tensor(np.random.default_rng(0).normal(size=(4, 3)) * 20, dtype=torch.float32)
    with torch.no_grad():
        p = torch.softmax(agent.online.logits(obs), dim=-1)
        logp = agent._log_probs(agent.online, obs)
    assert (p < 0.05).any()  # some atoms are floored
    torch.testing.assert_close(logp, torch.log(p.clamp(min=0.05)))  # not renormalised
    torch.testing.assert_close(agent._q_values(obs), (p.clamp(min=0.05) * agent.support).sum(-1))
    assert run(agent, 30)  # it learns, with the batch-mean weights
    with pytest.raises(ValueError, match="prob_floor"):
        RainbowConfig(prob_floor=0.5)  # above 1 / atoms: every atom would be floored


def test_projection_keeps_mass():
    g = torch.Generator().manual_seed(0)
    p = torch.rand(6, 11, generator=g)
    p = p / p.sum(1, keepdim=True)
    r = torch.randn(6, generator=g) * 3
    out = project_distribution(p, r, torch.zeros(6), torch.full((6,), 0.9), -5.0, 5.0)
    torch.testing.assert_close(out.sum(1), torch.ones(6))


# ------------------------------------------------------------------------------- noisy layers
def test_noisy_layer_is_factorised_and_seeded():
    layer = NoisyLinear(4, 3, 0.5, torch.Generator().manual_seed(0))
    layer.reset_noise(torch.Generator().manual_seed(1))
    eps = layer.weight_epsilon.clone()
    assert torch.linalg.matrix_rank(eps) == 1  # outer product of f(e_out), f(e_in)
    torch.testing.assert_close(eps[:, 0] / eps[0, 0], layer.bias_epsilon / layer.bias_epsilon[0])
    torch.testing.assert_close(layer.bias_sigma, torch.full((3,), 0.5 / np.sqrt(3)))
    x = torch.ones(2, 4)
    assert not torch.equal(layer(x), layer(x, noisy=False))
    torch.testing.assert_close(layer(x, noisy=False), x @ layer.weight_mu.T + layer.bias_mu)
    layer.reset_noise(torch.Generator().manual_seed(1))
    assert torch.equal(layer.weight_epsilon, eps)


# ------------------------------------------------------------------------------- the agent
def test_implements_protocol_and_acts():
    agent = RainbowAgent(SPACE, SMALL, seed=0)
    assert isinstance(agent, Agent)
    a = agent.act(np.zeros(3))
    assert a.shape == (1,) and a.dtype == np.float64 and a[0] in (0.0, 1.0)
    greedy = [agent.act(np.ones(3), explore=False)[0] for _ in range(3)]
    assert len(set(greedy)) == 1
    with pytest.raises(ValueError, match="finite"):
        agent.act(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="3"):
        agent.act(np.zeros(4))


def test_rejects_box_space():
    with pytest.raises(ValueError, match="ddpg"):
        RainbowAgent(SpaceSpec(3, "box", action_low=(-1.0,), action_high=(1.0,)))


def test_warmup_and_one_gradient_step_per_env_step():
    agent = RainbowAgent(SPACE, SMALL, seed=0)
    for i in range(7):
        agent.observe(transition(i))
        assert agent.update() == {}
    agent.observe(transition(7))
    out = agent.update()
    assert out["grad_steps"] == 1 and np.isfinite(out["loss"])
    assert agent.update() == {}  # nothing new observed: no work
    agent.observe(transition(8))
    agent.observe(transition(9))
    assert agent.update()["grad_steps"] == 2  # one round per call at most


def test_one_step_rows_link_to_their_nstep_rows():
    agent = RainbowAgent(SPACE, SMALL, seed=0)
    for i in range(4):
        agent.observe(transition(i, r=1.0, term=(i == 3)))
    assert agent.buffer.size == 4 and agent.nstep_buffer.size == 4
    np.testing.assert_array_equal(agent.nstep_link[:4], [0, 1, 2, 3])
    g = SMALL.gamma
    np.testing.assert_allclose(agent.nstep_buffer.reward[:4], [1 + g + g * g, 1 + g + g * g, 1 + g, 1.0], rtol=1e-6)
    np.testing.assert_allclose(agent.nstep_buffer.discount[:4], [g**3, g**3, g**2, g], rtol=1e-6)
    np.testing.assert_array_equal(agent.nstep_buffer.done[:4], [0, 1, 1, 1])
    agent.observe(transition(10))  # pending: 1-step row stored, no n-step view yet
    assert agent.nstep_link[4] == -1
    # a counterfactual row has no n-step view: its n-step target is its own 1-step target
    cf = agent.buffer.add_batch(
        np.ones((1, 3)), np.ones((1, 1)), np.array([7.0]), np.ones((1, 3)), np.zeros(1), is_cf=True
    )
    idx = np.array([0, 4, cf[0]])
    b = agent.buffer.gather(idx)
    rew, nxt, done, disc = agent._nstep_view(idx, b.reward, b.next_obs, b.done, b.is_cf)
    np.testing.assert_allclose(rew, [1 + g + g * g, b.reward[1], 7.0], rtol=1e-6)
    np.testing.assert_allclose(disc, [g**3, g, g], rtol=1e-6)


def test_links_survive_wrap_around_and_counterfactual_overwrites():
    cfg = RainbowConfig(**{**SMALL.__dict__, "memory_size": 10})
    agent = RainbowAgent(SPACE, cfg, seed=0)
    for i in range(12):  # the 1-step ring wraps: slots 0 and 1 now hold real rows 10 and 11
        agent.observe(transition(i, r=1.0))
    # rows 10 and 11 are pending (n = 3): the links their slots had for rows 0 and 1 are gone
    np.testing.assert_array_equal(agent.nstep_link[:2], [-1, -1])
    assert agent.nstep_link[9] >= 0 and agent.nstep_link[2] >= 0
    # counterfactual rows overwrite slots 2-4; slot 2 had a live link: no n-step view any more
    agent.buffer.add_batch(
        np.zeros((3, 3)), np.zeros((3, 1)), np.full(3, 7.0), np.zeros((3, 3)), np.zeros(3), is_cf=True
    )
    idx = np.array([2])
    b = agent.buffer.gather(idx)
    rew, _, _, disc = agent._nstep_view(idx, b.reward, b.next_obs, b.done, b.is_cf)
    assert rew[0] == 7.0 and disc[0] == pytest.approx(cfg.gamma)
    agent.observe(transition(12, r=1.0))  # completes row 10, written at slot 0, still alive
    assert agent.nstep_link[0] >= 0
    np.testing.assert_allclose(agent.nstep_buffer.obs[agent.nstep_link[0]], transition(10).obs.astype(np.float32))


def test_no_link_for_a_row_overwritten_before_its_nstep_row_was_complete():
    cfg = RainbowConfig(**{**SMALL.__dict__, "memory_size": 10})
    agent = RainbowAgent(SPACE, cfg, seed=0)
    agent.observe(transition(0))
    agent.observe(transition(1))
    agent.buffer.add_batch(np.zeros((8, 3)), np.zeros((8, 1)), np.zeros(8), np.zeros((8, 3)), np.zeros(8), is_cf=True)
    agent.observe(transition(2))  # lands in slot 0 and completes row 0, whose slot that was
    assert agent.buffer.obs[0, 0] == np.float32(0.2)
    assert agent.nstep_link[0] == -1  # row 0's n-step view must not be attached to row 2
    assert agent.nstep_buffer.size == 0


def test_double_q_target_and_hard_target_updates():
    agent = RainbowAgent(SPACE, SMALL, seed=0)
    with torch.no_grad():
        for p in agent.target.parameters():
            p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))
    nxt = torch.as_tensor(np.random.default_rng(0).normal(size=(64, 3)), dtype=torch.float32)
    rew, done, disc = torch.ones(64), torch.zeros(64), torch.full((64,), 0.9)
    with torch.no_grad():
        a_online = (agent.online(nxt).exp() * agent.support).sum(-1).argmax(1)
        a_target = (agent.target(nxt).exp() * agent.support).sum(-1).argmax(1)
        p = agent.target(nxt).exp()[torch.arange(64), a_online]
    assert (a_online != a_target).any()  # so that the check below can tell the two apart
    torch.testing.assert_close(
        agent._projected_target(rew, nxt, done, disc),
        project_distribution(p, rew, done, disc, SMALL.v_min, SMALL.v_max),
    )
    # the target is a copy of the online net right after every target_update-th gradient step
    agent = RainbowAgent(SPACE, SMALL, seed=0)
    i = 0
    while agent.grad_steps < SMALL.target_update:
        run(agent, 1, start=i)
        i += 1
        same = torch.equal(agent.online.adv.weight_mu, agent.target.adv.weight_mu)
        assert same == (agent.grad_steps in (0, SMALL.target_update))  # equal at start, too


def test_nonfinite_transition_is_not_stored():
    agent = RainbowAgent(SPACE, SMALL, seed=0)
    bad = transition(0)
    agent.observe(Transition(bad.obs, bad.action, float("nan"), bad.next_obs, False, False))
    assert agent.buffer.size == 0 and agent.rejected_transitions == 1
    with pytest.raises(ValueError, match="index"):
        agent.observe(transition(0, a=2))


def test_nan_rows_in_a_batch_are_dropped_before_the_networks():
    for per in (False, True):
        cfg = RainbowConfig(**{**SMALL.__dict__, "per": per})
        agent = RainbowAgent(SPACE, cfg, seed=0)
        agent.buffer.add_batch(
            np.full((8, 3), np.nan), np.zeros((8, 1)), np.zeros(8), np.zeros((8, 3)), np.zeros(8), is_cf=True
        )
        run(agent, 12)
        assert agent.nonfinite_rows > 0
        for p in agent.online.parameters():
            assert torch.isfinite(p).all()
        if per:
            bad = agent.buffer.sum_tree[np.arange(8)]
            assert np.all(bad <= (cfg.prior_eps) ** cfg.alpha + 1e-12)
        # a batch with nothing but bad rows is skipped and counted
        only_bad = RainbowAgent(SPACE, SMALL, seed=0)
        only_bad.buffer.add_batch(
            np.full((8, 3), np.nan), np.zeros((8, 1)), np.zeros(8), np.zeros((8, 3)), np.zeros(8), is_cf=True
        )
        only_bad.schedule.env_steps = only_bad.schedule.warmup
        only_bad.schedule.since_round = 1
        only_bad.update()
        assert only_bad.skipped_steps == 1 and only_bad.grad_steps == 0


def test_per_updates_priorities():
    cfg = RainbowConfig(**{**SMALL.__dict__, "per": True})
    agent = RainbowAgent(SPACE, cfg, seed=0)
    run(agent, 20)
    leaves = agent.buffer.sum_tree[np.arange(agent.buffer.size)]
    assert len(np.unique(leaves)) > 5  # no longer all max priority


def test_seeded_determinism():
    a = run(RainbowAgent(SPACE, SMALL, seed=3), 30)
    b = run(RainbowAgent(SPACE, SMALL, seed=3), 30)
    c = run(RainbowAgent(SPACE, SMALL, seed=4), 30)
    assert len(a) == 23 and a == b
    assert a != c


def test_state_dict_round_trip_is_exact():
    cfg = RainbowConfig(**{**SMALL.__dict__, "per": True})
    agent = RainbowAgent(SPACE, cfg, seed=1)
    run(agent, 25)
    agent.observe(transition(100))  # leave an n-step chain pending
    state = saved(agent.state_dict())
    assert_same(state, agent.state_dict())
    other = RainbowAgent(SPACE, cfg, seed=2)
    other.load_state_dict(state)
    assert_same(other.state_dict(), agent.state_dict())
    # and they continue identically
    assert run(agent, 10, start=101) == run(other, 10, start=101)
    assert_same(other.state_dict(), agent.state_dict())


def test_load_refuses_other_shapes():
    state = RainbowAgent(SPACE, SMALL, seed=0).state_dict()
    with pytest.raises(ValueError, match="obs_size"):
        RainbowAgent(SpaceSpec(4, "discrete", action_n=2), SMALL).load_state_dict(state)
    with pytest.raises(ValueError, match="hidden"):
        RainbowAgent(SPACE, RainbowConfig(**{**SMALL.__dict__, "hidden": 8})).load_state_dict(state)
    with pytest.raises(ValueError, match="rainbow"):
        RainbowAgent(SPACE, SMALL).load_state_dict({**state, "kind": "ddpg"})


def test_no_nstep_when_n_is_one():
    agent = RainbowAgent(SPACE, RainbowConfig(**{**SMALL.__dict__, "n_step": 1}), seed=0)
    assert agent.nstep is None and agent.nstep_buffer is None
    assert len(run(agent, 12)) == 5
    saved(agent.state_dict())


@pytest.mark.parametrize("as_terminal", [False, True])
def test_a_truncated_step_is_terminal_only_when_asked(as_terminal):
    cfg = RainbowConfig(**{**SMALL.__dict__, "truncation_is_terminal": as_terminal})
    agent = RainbowAgent(SPACE, cfg, seed=0)
    for i in range(3):
        agent.observe(transition(i, trunc=(i == 2)))
    agent.observe(transition(3, term=True))
    assert agent.buffer.done[:4].tolist() == [0.0, 0.0, float(as_terminal), 1.0]
    assert agent.nstep_buffer is not None  # the n-step rows of the cut episode end as the 1-step row does
    assert agent.nstep_buffer.done[:3].tolist() == [float(as_terminal)] * 3


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("gamma", 1.0, "gamma"),
        ("gamma", -0.1, "gamma"),
        ("lr", 0.0, "lr"),
        ("atoms", 1, "atoms"),
        ("v_max", -1.0, "v_max"),
        ("n_step", 0, "n_step"),
        ("memory_size", -5, "memory_size"),
        ("batch_size", 30000, "batch_size"),
        ("alpha", -1.0, "alpha"),
        ("beta", 1.5, "beta"),
        ("prior_eps", 0.0, "prior_eps"),
        ("noisy_std", 0.0, "noisy_std"),
        ("hidden", 2.5, "hidden"),
        ("per", 1, "per"),
        ("target_update", 0, "target_update"),
        ("warmup", -1, "warmup"),
        ("truncation_is_terminal", 1, "truncation_is_terminal"),
        ("projection_drops_exact", 1, "projection_drops_exact"),
        ("per_weights_batch_mean", "yes", "per_weights_batch_mean"),
        ("prob_floor", -0.1, "prob_floor"),
    ],
)
def test_config_rejects(field, value, match):
    with pytest.raises(ValueError, match=match):
        RainbowConfig(**{field: value})


def test_config_paper_defaults():
    c = RainbowConfig()
    assert (c.gamma, c.alpha, c.beta, c.prior_eps, c.v_min, c.v_max, c.atoms) == (0.99, 0.2, 0.6, 1e-6, 0.0, 200.0, 51)
    assert (c.memory_size, c.batch_size, c.target_update) == (20000, 128, 100)
