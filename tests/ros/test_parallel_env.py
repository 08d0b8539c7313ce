"""ContractParallelEnv: a PettingZoo ParallelEnv over the topic contract, one agent per bridge."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from cea_app.envs import ContractParallelEnv


def test_pettingzoos_own_parallel_api_test_passes_over_two_bridges() -> None:
    env = ContractParallelEnv.with_bridges("fake", ["sig_a", "sig_b"], backend_options={"episode_steps": 30})
    try:
        assert env.possible_agents == ["sig_a", "sig_b"]
        parallel_api_test(env, num_cycles=100)
    finally:
        env.close()


def test_agents_of_different_episode_lengths_leave_as_they_finish_and_seeds_follow_the_agent() -> None:
    env = ContractParallelEnv.with_bridges("cartpole", ["cp_a", "cp_b"])
    try:
        first, _ = env.reset(seed=7)
        again, _ = env.reset(seed=7)
        assert all(np.array_equal(first[a], again[a]) for a in env.possible_agents)
        assert not np.array_equal(first["cp_a"], first["cp_b"])  # agent i gets seed + i
        ended: dict[str, int] = {}
        steps = 0
        while env.agents:
            obs, rew, term, trunc, _ = env.step({a: steps % 2 for a in env.agents})
            steps += 1
            assert set(obs) == set(rew) and all(r == 1.0 for r in rew.values())
            ended.update({a: steps for a in obs if term[a] or trunc[a]})
        assert set(ended) == {"cp_a", "cp_b"} and max(ended.values()) == steps
        with pytest.raises(ValueError, match="not in play"):
            env.step({"cp_a": 0})
        env.reset(seed=1)
        with pytest.raises(ValueError, match=r"no action for agents \['cp_b'\]"):
            env.step({"cp_a": 0})
    finally:
        env.close()


def test_one_network_bridge_every_signal_an_agent_and_pettingzoos_test_passes() -> None:
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec("sumo_rl")
    assert spec is not None and spec.submodule_search_locations
    root = Path(list(spec.submodule_search_locations)[0], "nets", "RESCO", "cologne3")
    options = {"net": str(root / "cologne3.net.xml"), "route": str(root / "cologne3.rou.xml"), "begin": 25200,
               "seconds": 100, "observation": "traffic", "action_mask": True, "reward": "halting"}  # fmt: skip
    env = ContractParallelEnv.with_network(options)
    try:
        assert len(env.possible_agents) == 3
        assert sorted(env.action_space(a).n for a in env.possible_agents) == [3, 4, 4]
        first, infos = env.reset(seed=5)
        again, _ = env.reset(seed=5)  # the whole net replays its episode
        assert all(np.array_equal(first[a], again[a]) for a in env.possible_agents)
        assert all("action_mask" in infos[a] for a in env.possible_agents)
        steps = 0
        while env.agents:
            _, _, _, trunc, info = env.step({a: 0 for a in env.agents})
            steps += 1
        assert steps == 20 and all(trunc.values())  # every signal's episode ends with the net's
        assert len({i["metrics"]["trip_delay"] for i in info.values()}) == 1
        parallel_api_test(env, num_cycles=30)
    finally:
        env.close()
