"""build_agent: names, space checks, overrides, the CEA hook."""

import importlib.util
import io

import numpy as np
import pytest
import torch

from cea_ros.core.agent import Agent
from cea_ros.core.algos import ALGOS, parse_algo, uses_torch_adam
from cea_ros.core.buffers import PrioritizedReplayBuffer
from cea_ros.core.ddpg import DDPGAgent
from cea_ros.core.factory import build_agent
from cea_ros.core.rainbow import RainbowAgent
from cea_ros.core.spaces import SpaceSpec

DISCRETE = SpaceSpec(4, "discrete", action_n=3)
BOX = SpaceSpec(3, "box", action_low=(-2.0,), action_high=(2.0,))
HAVE_AUGMENTER = importlib.util.find_spec("cea_ros.core.augmenter") is not None


def test_algo_names():
    assert ALGOS[:8] == ("rdqn", "rdqn-per", "rdqn-cea", "rdqn-cea-per", "ddpg", "ddpg-per", "ddpg-cea", "ddpg-cea-per")
    assert ALGOS[8:] == ("sac", "sac-per", "sac-cea", "sac-cea-per", "ppo", "mbpo", "rollout")
    assert parse_algo("ppo") == ("ppo", False, False)
    assert parse_algo("rollout") == ("rollout", False, False)
    assert parse_algo("sac-cea") == ("sac", True, False)
    assert parse_algo("rdqn-cea-per") == ("rdqn", True, True)
    assert parse_algo("ddpg-per") == ("ddpg", False, True)
    assert parse_algo("ddpg") == ("ddpg", False, False)


def test_unknown_algo_lists_the_valid_ones():
    with pytest.raises(ValueError, match="rdqn, rdqn-per, rdqn-cea"):
        build_agent("dqn", DISCRETE, 0)


@pytest.mark.parametrize("algo", ["rdqn", "rdqn-per"])
def test_discrete_algos(algo):
    agent = build_agent(algo, DISCRETE, 0, {"memory_size": 500, "hidden": 8})
    assert isinstance(agent, RainbowAgent) and isinstance(agent, Agent)
    assert isinstance(agent.buffer, PrioritizedReplayBuffer) == algo.endswith("per")
    assert agent.config.memory_size == 500 and agent.augmenter is None


@pytest.mark.parametrize("algo", ["ddpg", "ddpg-per"])
def test_box_algos(algo):
    agent = build_agent(algo, BOX, 0, {"buffer_size": 500, "sigma": 0})
    assert isinstance(agent, DDPGAgent)
    assert isinstance(agent.buffer, PrioritizedReplayBuffer) == algo.endswith("per")
    assert agent.config.sigma == 0.0 and isinstance(agent.config.sigma, float)


def test_space_mismatch_says_which_to_use():
    with pytest.raises(ValueError, match="use one of ddpg"):
        build_agent("rdqn", BOX, 0)
    with pytest.raises(ValueError, match="use one of rdqn"):
        build_agent("ddpg-per", DISCRETE, 0)


def test_bad_overrides():
    with pytest.raises(ValueError, match="valid: gamma, lr"):
        build_agent("rdqn", DISCRETE, 0, {"learning_rate": 1e-3})
    with pytest.raises(ValueError, match="-per"):
        build_agent("rdqn", DISCRETE, 0, {"per": True})
    with pytest.raises(ValueError, match="tau"):
        build_agent("ddpg", BOX, 0, {"tau": 2.0})
    with pytest.raises(ValueError, match="no CEA"):
        build_agent("ddpg", BOX, 0, {"cea": {}})


@pytest.mark.parametrize(
    "algo, space", [("rdqn-cea", DISCRETE), ("rdqn-cea-per", DISCRETE), ("ddpg-cea", BOX), ("ddpg-cea-per", BOX)]
)
def test_cea_algos(algo, space):
    small = {"memory_size": 500} if algo.startswith("rdqn") else {"buffer_size": 500}
    if not HAVE_AUGMENTER:
        with pytest.raises(NotImplementedError, match="augmenter"):
            build_agent(algo, space, 0, small)
        return
    agent = build_agent(algo, space, 0, small)
    assert agent.augmenter is not None
    assert isinstance(agent.buffer, PrioritizedReplayBuffer) == algo.endswith("per")


@pytest.mark.skipif(not HAVE_AUGMENTER, reason="cea_ros.core.augmenter not in this build")
@pytest.mark.parametrize("algo, space", [("rdqn-cea-per", DISCRETE), ("ddpg-cea", BOX)])
def test_cea_agent_state_round_trips_through_weights_only_load(algo, space):
    from cea_ros.core.agent import Transition

    size = "memory_size" if algo.startswith("rdqn") else "buffer_size"
    opts = {
        size: 400,
        "hidden": 8,
        "batch_size": 8,
        "warmup": 8,
        "cea": {"pretrain_transitions": 40, "pretrain_updates": 5, "interval_steps": 20},
    }
    agent = build_agent(algo, space, 0, opts)
    rng = np.random.default_rng(0)
    for i in range(80):
        obs = rng.normal(size=space.obs_size)
        a = agent.act(obs)
        agent.observe(
            Transition(obs, a, float(rng.normal()), obs + 0.1 * rng.normal(size=space.obs_size), False, i % 20 == 19)
        )
        agent.update()
    assert agent.buffer.n_cf > 0  # the augmenter wrote into the agent's own buffer
    f = io.BytesIO()
    torch.save(agent.state_dict(), f)
    f.seek(0)
    other = build_agent(algo, space, 1, opts)
    other.load_state_dict(torch.load(f, weights_only=True))
    np.testing.assert_array_equal(other.buffer.is_cf, agent.buffer.is_cf)
    obs = np.zeros(space.obs_size)
    np.testing.assert_array_equal(other.act(obs, explore=False), agent.act(obs, explore=False))


_DYNAMO_PROBE = """
import sys
import numpy as np
from cea_ros.core.agent import Transition
from cea_ros.core.checkpoint import pack_state, unpack_state
from cea_ros.core.factory import build_agent
from cea_ros.core.spaces import SpaceSpec

algo = sys.argv[1]
small = {"rdqn": {"warmup": 8, "batch_size": 8}, "ddpg": {"warmup": 8, "batch_size": 8},
         "ppo": {"rollout_steps": 16, "minibatch_size": 8}}
box = algo.startswith("ddpg")
space = SpaceSpec(3, "box", action_low=(-1.0,), action_high=(1.0,)) if box else SpaceSpec(3, "discrete", action_n=2)
agent = build_agent(algo, space, seed=0, overrides=small.get(algo.split("-")[0], {}))
rng = np.random.default_rng(0)
for i in range(40):
    o, o2 = rng.random(3, dtype=np.float32), rng.random(3, dtype=np.float32)
    agent.observe(Transition(o, agent.act(o), -1.0, o2, False, i % 20 == 19))
    agent.update()
again = build_agent(algo, space, seed=1, overrides=small.get(algo.split("-")[0], {}))
again.load_state_dict(unpack_state(pack_state(agent.state_dict())))
again.act(o, explore=False)
print("torch._dynamo" in sys.modules, getattr(agent, "grad_steps", 0))
"""


def test_the_algos_said_to_use_torch_adam_are_those_that_import_torch_dynamo() -> None:
    """Each backbone (and CEA) in a fresh interpreter: built, acting, learning, its checkpoint packed, unpacked
    and loaded into a second agent. Those without torch's own Adam (FlatAdam alone) never import
    torch._dynamo (1-2 s in a run's clock); those said to use it (:func:`uses_torch_adam`) do."""
    import subprocess
    import sys

    probed = ("rdqn", "rdqn-per", "ddpg", "ddpg-per", "ppo", "rdqn-cea", "sac", "mbpo")  # each backbone, CEA
    procs = {
        a: subprocess.Popen([sys.executable, "-c", _DYNAMO_PROBE, a], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for a in probed
    }
    for algo, proc in procs.items():
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err.decode()[-2000:]
        imported, steps = out.decode().split()
        assert imported == str(uses_torch_adam(algo)), f"{algo}: imported torch._dynamo: {imported}"
        if not uses_torch_adam(algo):
            assert int(steps) > 0, f"{algo} took no gradient step"
    # rollout fits with torch's Adam offline (cea-train-rollout), never in the agent node
    assert [a for a in ALGOS if not uses_torch_adam(a)] == ["rdqn", "rdqn-per", "ddpg", "ddpg-per", "ppo", "rollout"]


def test_the_agent_node_imports_torch_ahead_only_where_it_will_be_needed() -> None:
    from cea_ros.nodes.agent_config import imports_torch_ahead

    assert imports_torch_ahead("auto") and imports_torch_ahead("rdqn-cea") and imports_torch_ahead("sac")
    assert not imports_torch_ahead("random") and not imports_torch_ahead("rdqn") and not imports_torch_ahead("ppo")


@pytest.mark.parametrize("algo", ["rdqn", "ddpg", "sac", "ppo", "mbpo", "rollout"])
def test_each_backbone_is_built_with_the_config_class_presets_are_checked_against(algo: str) -> None:
    from cea_ros.core.config import BACKBONE_CONFIGS

    box = algo == "ddpg"
    space = SpaceSpec(3, "box", action_low=(-1.0,), action_high=(1.0,)) if box else SpaceSpec(3, "discrete", action_n=2)
    assert type(build_agent(algo, space, seed=0).config) is BACKBONE_CONFIGS[algo]
