"""FlatAdam gives torch's Adam (foreach) + clip_grad_norm_ weights bit for bit, and shares its state format."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from cea_ros.core.agent import Transition
from cea_ros.core.config import RainbowConfig
from cea_ros.core.flat_adam import FlatAdam
from cea_ros.core.networks import mlp
from cea_ros.core.rainbow import RainbowAgent
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.state_utils import clone_state
from cea_ros.core.updates import optimizer_step


def _net(seed: int = 0) -> nn.Module:
    return mlp([7, 32, 32, 3], torch.Generator().manual_seed(seed), last_bound=0.1)


def _loss(net: nn.Module, step: int, scale: float) -> torch.Tensor:
    g = torch.Generator().manual_seed(1000 + step)
    x = torch.randn(16, 7, generator=g)
    y = torch.randn(16, 3, generator=g) * scale
    return ((net(x) - y) ** 2).mean()


def _train(net: nn.Module, opt: torch.optim.Optimizer, steps: range, clip: float, scale: float) -> None:
    for k in steps:
        optimizer_step(opt, _loss(net, k, scale), net, clip)


@pytest.mark.parametrize("clip, scale", [(0.0, 1.0), (10.0, 1.0), (0.05, 50.0)])
def test_weights_equal_torch_adam_bit_for_bit(clip: float, scale: float) -> None:
    ref, flat = _net(), _net()
    opt_ref = torch.optim.Adam(ref.parameters(), lr=3e-3, foreach=True)
    opt_flat = FlatAdam(flat, lr=3e-3)
    _train(ref, opt_ref, range(60), clip, scale)
    _train(flat, opt_flat, range(60), clip, scale)
    for a, b in zip(ref.parameters(), flat.parameters()):
        assert torch.equal(a, b)
    sr, sf = opt_ref.state_dict()["state"], opt_flat.state_dict()["state"]
    assert sr.keys() == sf.keys()
    for k in sr:
        for f in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(sr[k][f], sf[k][f]), (k, f)


def test_state_dict_moves_between_torch_adam_and_flat_adam() -> None:
    """A checkpoint written by either optimiser resumes in the other with the same weights."""
    ref, flat = _net(), _net()
    opt_ref = torch.optim.Adam(ref.parameters(), lr=1e-3, foreach=True)
    _train(ref, opt_ref, range(20), 1.0, 3.0)
    flat.load_state_dict(ref.state_dict())
    opt_flat = FlatAdam(flat, lr=1e-3)
    opt_flat.load_state_dict(clone_state(opt_ref.state_dict()))
    _train(ref, opt_ref, range(20, 40), 1.0, 3.0)
    _train(flat, opt_flat, range(20, 40), 1.0, 3.0)
    assert all(torch.equal(a, b) for a, b in zip(ref.parameters(), flat.parameters()))
    # and back: FlatAdam's state into a fresh torch Adam
    back = _net()
    back.load_state_dict(flat.state_dict())
    opt_back = torch.optim.Adam(back.parameters(), lr=1e-3, foreach=True)
    opt_back.load_state_dict(clone_state(opt_flat.state_dict()))  # (state_dicts hold references)
    _train(flat, opt_flat, range(40, 50), 1.0, 3.0)
    _train(back, opt_back, range(40, 50), 1.0, 3.0)
    assert all(torch.equal(a, b) for a, b in zip(back.parameters(), flat.parameters()))


def test_fresh_state_loads_and_parameters_stay_views() -> None:
    """A never-stepped state loads; weights loaded into the module afterwards are trained in place."""
    ref, flat = _net(seed=5), _net()
    opt = FlatAdam(flat, lr=1e-3)
    opt.load_state_dict(torch.optim.Adam(_net().parameters(), lr=1e-3).state_dict())  # never stepped
    flat.load_state_dict(ref.state_dict())  # copies into the views
    for i, p in enumerate(flat.parameters()):
        o, k = opt._spans[i]
        assert p.data_ptr() == opt._flat[o : o + k].data_ptr()
    loaded = [p.detach().clone() for p in flat.parameters()]
    opt_ref = torch.optim.Adam(ref.parameters(), lr=1e-3, foreach=True)
    _train(flat, opt, range(3), 0.0, 1.0)
    _train(ref, opt_ref, range(3), 0.0, 1.0)
    assert all(not torch.equal(a, b) for a, b in zip(loaded, flat.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(ref.parameters(), flat.parameters()))


def test_a_parameter_without_gradient_is_an_error() -> None:
    net = nn.ModuleDict({"used": nn.Linear(3, 2), "unused": nn.Linear(3, 2)})
    opt = FlatAdam(net, lr=1e-3)
    loss = net["used"](torch.ones(1, 3)).sum()
    with pytest.raises(RuntimeError, match="got no gradient; every parameter must be in the loss"):
        optimizer_step(opt, loss, net, 0.0)


@pytest.mark.parametrize("mode", ["no_zero_grad", "zero_in_place"])
def test_gradients_kept_across_steps_or_zeroed_in_place_match_torch(mode: str) -> None:
    """Without zero_grad the next backward adds to the (clipped) gradients already in the buffer;
    ``zero_grad(set_to_none=False)`` zeroes them in place: both as torch's Adam."""
    ref, flat = _net(), _net()
    opt_ref = torch.optim.Adam(ref.parameters(), lr=1e-3, foreach=True)
    opt_flat = FlatAdam(flat, lr=1e-3)
    for k in range(4):
        for net, opt in ((ref, opt_ref), (flat, opt_flat)):
            if mode == "zero_in_place":
                opt.zero_grad(set_to_none=False)
            _loss(net, k, 1.0).backward()
            _loss(net, k + 100, 1.0).backward()
        torch.nn.utils.clip_grad_norm_(ref.parameters(), 0.5)
        opt_ref.step()
        opt_flat.clip_and_step(0.5)
    assert all(torch.equal(a, b) for a, b in zip(ref.parameters(), flat.parameters()))


def test_a_graph_built_before_the_step_fails_on_backward_as_with_torch() -> None:
    net = _net()
    opt = FlatAdam(net, lr=1e-3)
    stale = _loss(net, 1, 1.0)  # built on the weights before the step
    optimizer_step(opt, _loss(net, 0, 1.0), net, 0.0)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        stale.backward()


def test_misuse_is_an_error_not_a_silent_difference() -> None:
    net = _net()
    opt = FlatAdam(net, lr=1e-3)
    with pytest.raises(ValueError, match="one parameter group"):
        opt.add_param_group({"params": [torch.zeros(2, requires_grad=True)]})
    state = torch.optim.Adam(_net().parameters(), lr=1e-3, foreach=True).state_dict()
    first = next(iter(_net().parameters()))
    state["state"] = {
        0: {"step": torch.tensor(3.0), "exp_avg": torch.zeros_like(first), "exp_avg_sq": torch.zeros_like(first)}
    }
    with pytest.raises(ValueError, match="step counts that differ"):
        opt.load_state_dict(state)  # only parameter 0 has state
    moved = _net()
    opt_moved = FlatAdam(moved, lr=1e-3)
    moved.load_state_dict(_net(seed=3).state_dict(), assign=True)  # the parameters leave the buffer
    with pytest.raises(RuntimeError, match="no longer lives in the flat buffer"):
        optimizer_step(opt_moved, _loss(moved, 0, 1.0), moved, 0.0)


def _rainbow(flat: bool) -> RainbowAgent:
    space = SpaceSpec(obs_size=6, action_kind="discrete", action_n=3)
    cfg = RainbowConfig(batch_size=32, hidden=32, atoms=11, v_min=-10.0, v_max=0.0, warmup=40, max_grad_norm=1.0)
    agent = RainbowAgent(space, cfg, seed=3)
    if not flat:
        agent.optimizer = torch.optim.Adam(agent.online.parameters(), lr=cfg.lr, foreach=True)
    return agent


def test_rainbow_learns_the_same_with_torch_adam() -> None:
    """The whole agent (C51, n-step, noisy nets, clipping) gives the weights torch's Adam gives."""
    a, b = _rainbow(flat=True), _rainbow(flat=False)
    assert isinstance(a.optimizer, FlatAdam)
    rng = np.random.default_rng(0)
    for i in range(120):
        o, o2 = rng.random(6).astype(np.float32), rng.random(6).astype(np.float32)
        tr = Transition(o, np.array([float(i % 3)]), -float(rng.random()) * 5, o2, False, i % 30 == 29)
        a.observe(tr)
        b.observe(tr)
        a.update()
        b.update()
    assert a.grad_steps > 50
    assert all(torch.equal(x, y) for x, y in zip(a.online.parameters(), b.online.parameters()))


def _box_agents(kind: str, flat: bool):  # type: ignore[no-untyped-def]
    from cea_ros.core.config import DDPGConfig, PPOConfig, SACConfig
    from cea_ros.core.ddpg import DDPGAgent
    from cea_ros.core.ppo import PPOAgent
    from cea_ros.core.sac import SACAgent

    space = SpaceSpec(obs_size=3, action_kind="box", action_low=(-2.0,), action_high=(2.0,))
    if kind == "ddpg":
        agent = DDPGAgent(space, DDPGConfig(hidden=16, warmup=40, batch_size=16, max_grad_norm=0.5), seed=2)
    elif kind == "sac":
        agent = SACAgent(space, SACConfig(hidden=16, warmup=40, batch_size=16), seed=2)
    else:
        agent = PPOAgent(space, PPOConfig(hidden=16, rollout_steps=32, minibatch_size=8, epochs=2), seed=2)
    if not flat:
        agent.actor_opt = torch.optim.Adam(
            agent.actor.parameters(), lr=agent.actor_opt.param_groups[0]["lr"], foreach=True
        )
        agent.critic_opt = torch.optim.Adam(
            agent.critic.parameters(), lr=agent.critic_opt.param_groups[0]["lr"], foreach=True
        )
    return agent


@pytest.mark.parametrize("kind", ["ddpg", "sac", "ppo"])
def test_box_learners_learn_the_same_with_torch_adam(kind: str) -> None:
    """DDPG, SAC and PPO (actor and critic each on FlatAdam) give torch Adam's weights."""
    a, b = _box_agents(kind, flat=True), _box_agents(kind, flat=False)
    assert isinstance(a.actor_opt, FlatAdam) and isinstance(a.critic_opt, FlatAdam)
    rng = np.random.default_rng(1)
    for i in range(150):
        o, o2 = rng.random(3).astype(np.float32), rng.random(3).astype(np.float32)
        act = np.array([float(rng.uniform(-2, 2))])
        tr = Transition(o, act, -float(rng.random()), o2, False, i % 40 == 39)
        for ag in (a, b):
            ag.act(o)
            ag.observe(tr)
            ag.update()
    assert a.grad_steps > 20
    for net in ("actor", "critic"):
        pa, pb = getattr(a, net).parameters(), getattr(b, net).parameters()
        assert all(torch.equal(x, y) for x, y in zip(pa, pb)), net


def test_rainbow_net_log_probs_of_equals_indexing_forward() -> None:
    """Normalising only the chosen action's row gives the full forward's row, bit for bit."""
    from cea_ros.core.networks import RainbowNet

    net = RainbowNet(5, 4, 21, 16, 0.5, torch.Generator().manual_seed(0))
    net.reset_noise(torch.Generator().manual_seed(1))
    x = torch.randn(33, 5, generator=torch.Generator().manual_seed(2))
    a = torch.randint(0, 4, (33,), generator=torch.Generator().manual_seed(3))
    for noisy in (True, False):
        assert torch.equal(net.log_probs_of(x, a, noisy), net(x, noisy)[torch.arange(33), a])


def test_noise_is_the_factorised_sign_sqrt_outer_product() -> None:
    from cea_ros.core.networks import NoisyLinear

    layer = NoisyLinear(6, 4, 0.5, torch.Generator().manual_seed(0))
    layer.reset_noise(torch.Generator().manual_seed(7))
    g = torch.Generator().manual_seed(7)
    e_in, e_out = torch.randn(6, generator=g), torch.randn(4, generator=g)
    f_in, f_out = e_in.sign() * e_in.abs().sqrt(), e_out.sign() * e_out.abs().sqrt()
    assert torch.equal(layer.weight_epsilon, torch.outer(f_out, f_in))
    assert torch.equal(layer.bias_epsilon, f_out)


def _projection_with_masked_writes(next_p, reward, done, discount, v_min, v_max):  # type: ignore[no-untyped-def]
    """The C51 projection as it was written before (masked index writes), kept as the reference."""
    n, atoms = next_p.shape
    support = torch.linspace(v_min, v_max, atoms)
    dz = (v_max - v_min) / (atoms - 1)
    tz = reward[:, None] + (1.0 - done[:, None]) * discount[:, None] * support[None, :]
    pos = (tz.clamp(v_min, v_max) - v_min) / dz
    lo, hi = pos.floor().long(), pos.ceil().long()
    lo[(hi > 0) & (lo == hi)] -= 1
    hi[(lo < atoms - 1) & (lo == hi)] += 1
    proj = torch.zeros(n * atoms)
    offset = (torch.arange(n) * atoms)[:, None]
    proj.index_add_(0, (lo + offset).view(-1), (next_p * (hi.float() - pos)).view(-1))
    proj.index_add_(0, (hi + offset).view(-1), (next_p * (pos - lo.float())).view(-1))
    return proj.view(n, atoms)


@pytest.mark.parametrize("atoms", [2, 3, 11, 51])
def test_projection_equals_the_masked_write_formula_bit_for_bit(atoms: int) -> None:
    from cea_ros.core.rainbow import project_distribution

    g = torch.Generator().manual_seed(atoms)
    n = 64
    p = torch.rand(n, atoms, generator=g)
    p = p / p.sum(1, keepdim=True)
    reward = torch.randn(n, generator=g) * 8
    dz = 10.0 / (atoms - 1)
    reward[:8] = torch.tensor([0.0, -10.0, 10.0, dz, -dz, 1e6, -1e6, -0.0])  # on atoms, the edges, far out
    done = (torch.rand(n, generator=g) < 0.2).float()
    disc = torch.where(torch.rand(n, generator=g) < 0.5, torch.tensor(1.0), torch.tensor(0.9))
    got = project_distribution(p, reward, done, disc, -10.0, 0.0 if atoms == 2 else 10.0)
    want = _projection_with_masked_writes(p, reward, done, disc, -10.0, 0.0 if atoms == 2 else 10.0)
    assert torch.equal(got, want)


def test_log_probs_of_gradients_equal_the_indexed_forwards() -> None:
    from cea_ros.core.networks import RainbowNet

    x = torch.randn(40, 5, generator=torch.Generator().manual_seed(2))
    a = torch.randint(0, 4, (40,), generator=torch.Generator().manual_seed(3))
    w = torch.rand(40, 21, generator=torch.Generator().manual_seed(4))
    grads = []
    for chosen_first in (True, False):
        net = RainbowNet(5, 4, 21, 16, 0.5, torch.Generator().manual_seed(0))
        net.reset_noise(torch.Generator().manual_seed(1))
        logp = net.log_probs_of(x, a) if chosen_first else net(x)[torch.arange(40), a]
        (w * logp).sum().backward()
        grads.append([p.grad.clone() for p in net.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) > 0
    assert all(torch.equal(u, v) for u, v in zip(*grads))
