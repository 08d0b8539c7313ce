"""ContractEnv: a Gymnasium env over the topic contract, on a bridge whose episodes begin on request."""

from __future__ import annotations

import threading
import warnings
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from cea_app.envs import ContractEnv


@pytest.mark.parametrize("name", ["fake", "cartpole", "pendulum"])
def test_gymnasiums_own_checker_passes_over_an_in_process_bridge(name: str) -> None:
    env = ContractEnv.with_bridge(name)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # unbounded observation boxes, no render modes: advice only
            check_env(env)
        assert env.drops["foreign"] == 0 and env.drops["malformed"] == 0
    finally:
        env.close()
    env.close()  # twice is harmless


def test_an_episode_over_the_topics_equals_gymnasium_stepped_directly() -> None:
    env, direct = ContractEnv.with_bridge("cartpole"), gym.make("CartPole-v1")
    try:
        rng = np.random.default_rng(0)
        for seed in (3, 4):
            obs, _ = env.reset(seed=seed)
            ref, _ = direct.reset(seed=seed)
            assert np.array_equal(obs, ref.astype(np.float32))
            done, steps = False, 0
            while not done:
                a = int(rng.integers(2))
                obs, r, term, trunc, info = env.step(a)
                ref, r2, term2, trunc2, _ = direct.step(a)
                assert np.array_equal(obs, ref.astype(np.float32)) and (r, term) == (r2, term2)
                assert info["fallback"] is False
                done, steps = term or trunc, steps + 1
            assert steps > 5
            with pytest.raises(RuntimeError, match="call reset"):
                env.step(0)  # the episode is over
    finally:
        env.close()
        direct.close()


class RunningBridge:
    """A bridge node in a context of its own, spun on a thread: what the env attaches to."""

    def __init__(self, **params: Any) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from sim_bridge.node import BridgeNode

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = BridgeNode(config={"env": "fake", "wait_for_agent_s": 0.0, **params}, context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self.thread.join(timeout=5.0)
        self.node.destroy_node()
        self.ctx.try_shutdown()


@pytest.fixture
def request_bridge() -> Iterator[RunningBridge]:
    bridge = RunningBridge(episode_start="request", stream="run-a", min_reward_readers=0)
    yield bridge
    bridge.close()


def test_a_running_bridge_is_driven_by_resets_and_a_reset_mid_episode_abandons_it(
    request_bridge: RunningBridge,
) -> None:
    env = ContractEnv("/fake", timeout_s=20.0)
    try:
        first, _ = env.reset(seed=11)
        env.step(1)
        env.step(2)
        again, _ = env.reset(seed=11)  # mid-episode: that one is abandoned, the same scenario begins
        assert np.array_equal(first, again) and env.episode == 1
        other, _ = env.reset()  # the bridge's own seed for episode 2
        assert not np.array_equal(other, first)
        stats = request_bridge.node.stepper.stats()
        assert (stats["resets"], stats["abandoned"], stats["steps"], stats["episodes"]) == (3, 2, 2, 0)
        with pytest.raises(ValueError, match=r"integer in \[0, 3\)"):
            env.step(3)
        with pytest.raises(gym.error.Error, match="greater or equal to zero"):
            env.reset(seed=-4)
    finally:
        env.close()


def test_a_bridge_that_begins_its_own_episodes_is_refused_with_the_fix() -> None:
    bridge = RunningBridge(ns="auto_fake", min_reward_readers=5, wait_for_agent_s=600.0)
    try:
        with pytest.raises(ValueError, match="episode_start:=request"):
            ContractEnv("/auto_fake", timeout_s=20.0)
    finally:
        bridge.close()


def test_no_bridge_on_the_namespace_is_a_timeout_naming_the_topic() -> None:
    with pytest.raises(TimeoutError, match="no spec on /nobody_there/spec within 1 s"):
        ContractEnv("/nobody_there", timeout_s=1.0)
