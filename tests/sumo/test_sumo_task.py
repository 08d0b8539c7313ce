"""The learnable SUMO task: traffic observation, level rewards, action mask, minimum phase, demand.

Short episodes (300 s, 60 decisions) on the project's intersection.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from sim_bridge.backends import SumoOptions, make_backend
from sim_bridge.backends.sumo import SumoBackend, SumoConfig, scenario_config

SECONDS = 300


@pytest.fixture(scope="module")
def scenario_dir(tmp_path_factory: pytest.TempPathFactory) -> str:
    return str(tmp_path_factory.mktemp("scenarios"))


@pytest.fixture(scope="module")
def task(scenario_dir: str) -> Iterator[SumoBackend]:
    b = make_backend(
        "sumo",
        SumoOptions(
            scenario_dir=scenario_dir,
            seconds=SECONDS,
            observation="traffic",
            action_mask=True,
            reward="halting",
            min_phase=15,
            demand_per_episode=True,
            controller_obs=True,
        ),
    )
    assert isinstance(b, SumoBackend)
    yield b
    b.close()


def _run(b: SumoBackend, seed: int, policy: Any) -> tuple[list[np.ndarray], list[float], list[int]]:
    obs = b.reset(seed)
    observations, rewards, shown = [obs], [], []
    done = False
    while not done:
        r = b.step(np.array([float(policy(obs, len(rewards)))]))
        observations.append(r.observation)
        rewards.append(r.reward)
        shown.append(int(r.executed_action[0]))
        obs, done = r.observation, r.truncated
    return observations, rewards, shown


def test_traffic_spec_labels_mask_and_value_range(task: SumoBackend) -> None:
    s = task.spec
    n = s.action_n
    lanes = [lab.split(":", 1)[1] for lab in s.obs_labels if lab.startswith("queue:")]
    assert len(lanes) == 16
    assert list(s.obs_labels[: n + 2]) == [f"phase:{k}" for k in range(n)] + ["min_green", "elapsed"]
    assert [s.obs_labels[i] for i in s.action_mask] == [f"mask:{k}" for k in range(n)]
    for fam in ("queue", "approach", "wait"):
        assert sum(lab.startswith(f"{fam}:") for lab in s.obs_labels) == 16
    assert s.reward_name == "halting"
    assert s.extra["value_range"] == [-100.0, 0.0]
    assert s.extra["min_phase_s"] == 15


def test_mask_tells_exactly_which_phase_sumo_shows(task: SumoBackend) -> None:
    """Ask for a change at every decision: the mask says whether it is taken, the minimum phase
    (15 s) spaces the switches, and the observation stays scaled."""
    s = task.spec
    n, mask = s.action_n, list(s.action_mask)
    seen_blocked = seen_free = 0

    def policy(obs: np.ndarray, t: int) -> int:
        return (int(np.argmax(obs[:n])) + 1) % n

    obs_list, rewards, shown = _run(task, 3, policy)
    for t, phase in enumerate(shown):
        before = obs_list[t]
        current, asked = int(np.argmax(before[:n])), (int(np.argmax(before[:n])) + 1) % n
        feasible = before[mask] >= 0.5
        assert phase == (asked if feasible[asked] else current)
        seen_blocked += int(not feasible[asked])
        seen_free += int(feasible[asked])
    assert seen_blocked > 0 and seen_free > 0
    switch_steps = [t for t in range(1, len(shown)) if shown[t] != shown[t - 1]]
    assert min(np.diff(switch_steps)) * 5 >= 15
    feats = np.array(obs_list)[:, n + 1 : n + 2 + 48]
    assert feats.min() >= 0.0 and 0.0 < feats.max() < 5.0
    assert max(rewards) <= 0.0 and min(rewards) < 0.0


def test_demand_per_episode_repeats_by_seed_and_differs_across_seeds(task: SumoBackend) -> None:
    def hold(obs: np.ndarray, t: int) -> int:
        return 0

    a = _run(task, 7, hold)[1]
    b = _run(task, 7, hold)[1]
    c = _run(task, 8, hold)[1]
    assert a == b
    assert a != c


def test_bad_task_options_name_the_valid_values(scenario_dir: str) -> None:
    with pytest.raises(ValueError, match="observation 'nope' is not one of default, traffic"):
        SumoOptions(observation="nope")
    with pytest.raises(ValueError, match="reward 'x' is not one of .*halting, wait"):
        SumoOptions(reward="x")
    with pytest.raises(ValueError, match="detection_m must be > 0"):
        SumoOptions(detection_m=0.0)
    cfg = scenario_config(scenario_dir=scenario_dir)
    with pytest.raises(ValueError, match=r"min_phase must be 0 .* >= yellow_time \+ min_green \(2 \+ 5 s\), got 6"):
        SumoConfig(net=cfg.net, route=cfg.route, min_phase=6)
    with pytest.raises(ValueError, match="demand_scale must be > 0"):
        scenario_config(scenario_dir=scenario_dir, demand_scale=0.0)
    with pytest.raises(ValueError, match="project's intersection only"):
        scenario_config(net=cfg.net, route=cfg.route, demand_scale=2.0)


def test_outcomes_simulate_each_action_from_a_saved_state(task: SumoBackend) -> None:
    from sim_bridge.backends import BackendError

    obs = task.reset(3)
    for t in range(20):  # 100 s, past the minimum phase: every phase may be asked for
        obs = task.step(np.array([0.0 if t < 12 else 1.0])).observation
    assert task.spec.action_n == 4 and obs[list(task.spec.action_mask)].all()
    probe = task.outcomes(np.array([0, 1, 2, 3, 0]))
    shown = [int(r.executed_action[0]) for r in probe]
    assert shown == [0, 1, 2, 3, 0]  # each probe ran its own action from the same state
    assert not np.array_equal(probe[0].observation, probe[2].observation)
    assert np.array_equal(probe[0].observation, probe[4].observation) and probe[0].reward == probe[4].reward
    with pytest.raises(ValueError, match="must lie in"):
        task.outcomes(np.array([4]))
    live = task.step(np.array([2.0]))  # the episode goes on untouched: the probe of 2 was exact
    assert np.array_equal(live.observation, probe[2].observation) and live.reward == probe[2].reward
    while not live.truncated:
        live = task.step(np.array([2.0]))
    with pytest.raises(BackendError, match="running episode"):
        task.outcomes(np.array([0]))
    # the probes' trips went to /dev/null: the same actions without probes give the same trip delay
    task.reset(3)
    for t in range(20):
        task.step(np.array([0.0 if t < 12 else 1.0]))
    again = task.step(np.array([2.0]))
    while not again.truncated:
        again = task.step(np.array([2.0]))
    assert again.metrics["trip_delay"] == live.metrics["trip_delay"] > 0


def test_rollout_costs_are_repeatable_grow_with_the_horizon_and_leave_the_episode_alone(task: SumoBackend) -> None:
    def episode(probe: bool) -> tuple[np.ndarray, float, list[list[float]]]:
        task.reset(5)
        costs: list[list[float]] = []
        r = None
        for t in range(SECONDS // 5):
            if probe and t in (24, 40):
                costs.append(task.rollout_costs(np.arange(4), 6, 15.0))
                costs.append(task.rollout_costs(np.arange(4), 6, 15.0))
                costs.append(task.rollout_costs(np.arange(4), 3, 15.0))
            r = task.step(np.array([0.0 if t < 30 else 2.0]))
        assert r is not None and r.truncated
        return r.observation, float(r.metrics["trip_delay"]), costs

    plain, probed = episode(False), episode(True)
    assert np.array_equal(plain[0], probed[0]) and plain[1] == probed[1] > 0
    for i in (0, 3):
        six, six_again, three = probed[2][i : i + 3]
        assert six == six_again  # forks of one state, one random state: the same rollout
        assert all(c6 >= c3 >= 0 for c6, c3 in zip(six, three))
        assert len(set(six)) > 1  # the phase asked for first matters
    with pytest.raises(ValueError, match="must lie in"):
        task.reset(5)
        task.rollout_costs(np.array([4]), 3, 15.0)
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        task.rollout_costs(np.array([0]), 0, 15.0)


def test_a_network_continuation_replaces_longest_queue_and_the_cost_can_be_time_lost(task: SumoBackend) -> None:
    n, size = task.spec.action_n, task.spec.obs_size
    # a network that asks for phase 0 wherever it may: it starves the other approaches
    phase_0 = {
        "layers": [(np.zeros((n, size)), np.array([0.0] + [1.0] * (n - 1)))],
        "mean": np.zeros(size),
        "std": np.ones(size),
    }
    task.reset(5)
    for _ in range(20):
        task.step(np.array([1.0]))
    assert task.rollout_costs(np.arange(n), 1, 15.0, phase_0) == task.rollout_costs(np.arange(n), 1, 15.0)
    starved = task.rollout_costs(np.arange(n), 24, 15.0, phase_0)
    served = task.rollout_costs(np.arange(n), 24, 15.0)
    assert all(s > q for s, q in zip(starved, served)), (starved, served)
    with pytest.raises(ValueError, match="does not take"):
        task.rollout_costs(np.arange(n), 2, 15.0, {**phase_0, "layers": [(np.zeros((n, 3)), np.zeros(n))]})
    # time lost counts slowed vehicles too, on the outgoing lanes as well: more than the halted
    lost = task.rollout_costs(np.arange(n), 24, 15.0, cost="delay")
    assert all(d > h for d, h in zip(lost, served)), (lost, served)
    with pytest.raises(ValueError, match="unknown rollout cost 'wait'; valid: halted, delay"):
        task.rollout_costs(np.arange(n), 2, 15.0, cost="wait")
    # a search of two choices holds longest-queue's second choice among its branches: never worse
    searched = task.rollout_costs(np.arange(n), 24, 15.0, depth=2)
    assert all(d <= q for d, q in zip(searched, served)) and searched != served, (searched, served)
    with pytest.raises(ValueError, match="depth must be >= 1 choice, got 0"):
        task.rollout_costs(np.arange(n), 2, 15.0, depth=0)


def test_rollouts_refuse_a_safety_layer_they_do_not_model(scenario_dir: str) -> None:
    b = make_backend(
        "sumo",
        SumoOptions(scenario_dir=scenario_dir, seconds=60, action_mask=True, min_phase=20, max_green_s=90),
    )
    try:
        b.reset(1)
        with pytest.raises(ValueError, match="safety layer"):
            b.rollout_costs(np.arange(4), 2, 20.0)
    finally:
        b.close()
