"""Action feasibility through the contract: spec, space, Rainbow (acting and targets), CEA, random agent."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cea_ros.core.augmenter import CounterfactualAugmenter
from cea_ros.core.buffers.base import ReplayBuffer
from cea_ros.core.cea_config import STAConfig, cea_config_from_overrides
from cea_ros.core.config import RainbowConfig
from cea_ros.core.rainbow import RainbowAgent
from cea_ros.core.random_agent import RandomAgent
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.sta import StateTransitionAutoencoder
from msgs_py.errors import ContractError
from msgs_py.spec import EnvSpec

# obs = [x, mask0, mask1, mask2]
SPACE = SpaceSpec(obs_size=4, action_kind="discrete", action_n=3, action_mask=(1, 2, 3))
SMALL = RainbowConfig(hidden=16, atoms=11, v_min=-5.0, v_max=5.0, memory_size=64, batch_size=8, warmup=8, n_step=1)


def test_spec_carries_the_mask_and_refuses_a_bad_one() -> None:
    spec = EnvSpec(
        env="t", obs_labels=("x", "m0", "m1", "m2"), action_kind="discrete", action_n=3, action_mask=(1, 2, 3)
    )
    assert EnvSpec.from_json(spec.to_json()).action_mask == (1, 2, 3)
    old = EnvSpec(env="t", obs_labels=("x",), action_kind="discrete", action_n=2)
    assert EnvSpec.from_json(old.to_json()).action_mask == ()
    with pytest.raises(ContractError, match="one observation index per discrete action"):
        EnvSpec(env="t", obs_labels=("x", "m"), action_kind="discrete", action_n=2, action_mask=(1,))
    with pytest.raises(ContractError, match="outside the observation"):
        EnvSpec(env="t", obs_labels=("x", "m"), action_kind="discrete", action_n=2, action_mask=(1, 2))
    with pytest.raises(ValueError, match="action_mask must hold"):
        SpaceSpec(obs_size=2, action_kind="discrete", action_n=2, action_mask=(0, 5))


def test_feasible_reads_the_mask_and_never_leaves_no_action() -> None:
    obs = np.array([[0.3, 1, 0, 0], [0.3, 1, 1, 1], [0.3, 0, 0, 0]], dtype=np.float32)
    np.testing.assert_array_equal(SPACE.feasible(obs), [[1, 0, 0], [1, 1, 1], [1, 1, 1]])
    plain = SpaceSpec(obs_size=2, action_kind="discrete", action_n=2)
    assert plain.feasible(np.zeros(2)).tolist() == [True, True]


def _bias_towards(agent: RainbowAgent, action: int) -> None:
    """Make ``action`` the unmasked argmax everywhere: its advantage puts the mass on the top atom,
    with no weights or noise left to disturb it."""
    with torch.no_grad():
        for net in (agent.online, agent.target):
            for name in ("weight_mu", "weight_sigma", "bias_sigma"):
                getattr(net.adv, name).zero_()
            net.adv.bias_mu.zero_()
            net.adv.bias_mu.view(3, -1)[action, -1] = 50.0


def test_rainbow_acts_only_on_feasible_actions() -> None:
    agent = RainbowAgent(SPACE, SMALL, seed=0)
    _bias_towards(agent, 2)
    free = np.array([0.5, 1, 1, 1], dtype=np.float64)
    assert agent.act(free, explore=False)[0] == 2  # the bias works
    for mask in ([1, 0, 0], [0, 1, 0], [1, 1, 0]):
        obs = np.array([0.5, *mask], dtype=np.float64)
        for explore in (False, True):
            a = int(agent.act(obs, explore=explore)[0])
            assert mask[a] == 1


def test_rainbow_target_argmax_ranges_over_feasible_next_actions() -> None:
    agent = RainbowAgent(SPACE, SMALL, seed=0)
    _bias_towards(agent, 2)
    nxt = torch.tensor([[0.5, 1, 0, 0], [0.5, 1, 1, 1]], dtype=torch.float32)
    rew, done, disc = torch.zeros(2), torch.zeros(2), torch.full((2,), 0.9)
    proj = agent._projected_target(rew, nxt, done, disc)
    support = agent.support
    values = (proj * support).sum(-1)
    # the masked next state takes action 0's distribution, the free one action 2's (high value)
    p_target = agent.target(nxt).exp()
    expect0 = (p_target[0, 0] * support).sum() * 0.9
    expect2 = (p_target[1, 2] * support).sum() * 0.9
    assert values[0].item() == pytest.approx(expect0.item(), abs=0.15)
    assert values[1].item() == pytest.approx(expect2.item(), abs=0.15)
    assert values[1] > values[0] + 1.0


def test_random_agent_draws_feasible_actions_only() -> None:
    agent = RandomAgent(SPACE, seed=0)
    obs = np.array([0.0, 0, 1, 1])
    draws = {int(agent.act(obs)[0]) for _ in range(50)}
    assert draws == {1, 2}


class _Copy(StateTransitionAutoencoder):
    def sample(self, obs: torch.Tensor, action: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        return torch.zeros_like(obs)


def test_augmenter_builds_no_counterfactual_for_an_infeasible_action() -> None:
    buf = ReplayBuffer(100, 4, 1, seed=0)
    rng = np.random.default_rng(0)
    for i in range(20):
        locked = i % 2 == 0  # only the taken action 0 is feasible
        s = np.array([rng.random(), 1, 0 if locked else 1, 0 if locked else 1], np.float32)
        buf.add(s, np.array([0.0], np.float32), 0.0, s, False)
    cfg = cea_config_from_overrides({"pretrain_transitions": 0, "threshold_ratio": 1.0})
    sta = _Copy(SPACE, STAConfig(hidden=4), torch.Generator().manual_seed(0))
    aug = CounterfactualAugmenter(SPACE, buf, sta, cfg, torch.Generator().manual_seed(0))
    out = aug.augment()
    assert out["n_queries"] == 40  # 2 counterfactual actions per source
    assert aug.infeasible_dropped == 20  # the 10 locked sources' 2 switches each
    cf = buf.is_cf[: len(buf)]
    assert cf.sum() == 20
    assert (buf.obs[: len(buf)][cf][:, 2] == 1).all()  # every kept source was free to switch
    state = aug.state_dict()
    assert state["infeasible_dropped"] == 20
