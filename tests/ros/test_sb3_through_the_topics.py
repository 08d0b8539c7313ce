"""Stable-Baselines3 trains through the topic contract (cea_app.envs.ContractEnv), and the example runs."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from cea_app.envs import ContractEnv

pytest.importorskip("stable_baselines3", reason="the [sb3] extra (the test extra installs it)")
ROOT = Path(__file__).resolve().parents[2]


def test_every_sb3_decision_goes_through_the_bridge() -> None:
    from stable_baselines3 import DQN

    env = ContractEnv.with_bridge("fake", backend_options={"episode_steps": 25}, seed=4)
    try:
        model = DQN("MlpPolicy", env, seed=0, learning_starts=100, verbose=0)
        model.learn(total_timesteps=400)
        stepper = env._bridge.stepper
        assert model.num_timesteps == 400 == stepper.total_steps and stepper.fallbacks == 0
        assert stepper.episodes == 16 and stepper.abandoned == 0  # 400 / 25: SB3 resets only after an end
        assert sum(env.drops.values()) == 0
    finally:
        env.close()


def test_the_sb3_example_trains_and_evaluates_greedily(capfd: pytest.CaptureFixture[str]) -> None:
    spec = importlib.util.spec_from_file_location("sb3_dqn", ROOT / "examples" / "sb3_dqn.py")
    assert spec is not None and spec.loader is not None
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    assert example.main(["--env", "cartpole", "--steps", "300", "--eval-episodes", "2"]) == 0
    assert "sb3_dqn: greedy mean return" in capfd.readouterr().out


def test_the_saved_q_network_acts_as_the_model_did_under_cea_evaluate_policy(tmp_path: Path) -> None:
    import numpy as np
    import torch
    from stable_baselines3 import DQN

    from cea_app.evaluate import load_policy

    env = ContractEnv.with_bridge("fake", backend_options={"episode_steps": 25})
    try:
        model = DQN("MlpPolicy", env, seed=0, learning_starts=50, verbose=0)
        model.learn(total_timesteps=200)
        torch.save(model.policy.state_dict(), tmp_path / "policy.pt")
        act = load_policy(f"{ROOT / 'examples' / 'sb3_policy.py'}:make", env.contract_spec, str(tmp_path / "policy.pt"))
        for obs in np.random.default_rng(0).normal(size=(50, 4)):
            expected = model.predict(obs.astype(np.float32), deterministic=True)[0]
            assert act(obs).tolist() == [float(expected)]
    finally:
        env.close()
