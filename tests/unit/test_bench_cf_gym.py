"""bench_cf_gym: every counterfactual row traced to a copied env state, the copy exact, bad arguments refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.bench_cf_gym import env_action, main


def test_a_stored_action_reaches_the_env_as_it_takes_it() -> None:
    assert env_action(np.array([3.0]), discrete=True) == 3
    cont = env_action(np.array([[0.5, -1.0]]), discrete=False)
    assert cont.dtype == np.float32 and cont.tolist() == [0.5, -1.0]


def test_pendulum_rows_are_all_checked_against_a_copy_that_replays_exactly(capsys: pytest.CaptureFixture[str]) -> None:
    # a small STA pre-training and a round every 64 steps: three rounds in 300 steps
    fast = [
        "--set",
        "cea.pretrain_transitions=100",
        "--set",
        "cea.pretrain_updates=200",
        "--set",
        "cea.interval_steps=64",
    ]
    assert (
        main(["--env", "pendulum", "--algo", "ddpg-cea", "--seed", "1", "--steps", "300", "--batches", "5", *fast]) == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["rounds"] >= 1 and out["rows_added"] > 0
    # every row's source is a state the env was in (Pendulum has no all-zero state)
    assert out["rows"] == {"real_source": out["rows_added"], "empty_source": 0, "unknown_source": 0}
    assert out["replay_max_abs"] == 0.0  # a copy stepped with the taken action is the real step
    real = out["real_source"]
    assert real["reward_mae"] > 0 and real["true_reward_std"] > 0 and real["taken_reward_mae"] >= 0
    assert real["done_mismatch"] == 0.0  # Pendulum never terminates
    assert 0 < out["buffer"]["cf_share"] < 1


def test_an_algo_of_the_other_family_is_refused_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--env", "pendulum", "--algo", "rdqn-cea"])
    assert exc.value.code == 2
    assert "ddpg-cea algo for --env pendulum" in capsys.readouterr().err
