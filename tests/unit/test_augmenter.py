"""CTP augmentation: sources, matching, threshold, schedule, bisimilar toy MDP, persistence, config."""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from cea_ros.core import nn_amx
from cea_ros.core.agent import Transition
from cea_ros.core.augmenter import DIAGNOSTIC_KEYS, CounterfactualAugmenter, build_augmenter
from cea_ros.core.buffers.base import ReplayBuffer
from cea_ros.core.cea_config import CEAConfig, STAConfig, cea_config_from_overrides
from cea_ros.core.nn_search import TargetCache, nearest_real
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.sta import StateTransitionAutoencoder

pytestmark = pytest.mark.usefixtures("one_thread")


MOVES = torch.tensor([[0.0, 1.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 0.0]])  # up, down, left, right
GRID = SpaceSpec(obs_size=2, action_kind="discrete", action_n=4)


class OracleSTA(StateTransitionAutoencoder):
    """An STA whose samples come from a given function (the true, or a wrong, dynamics)."""

    def __init__(self, space: SpaceSpec, fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> None:
        super().__init__(space, STAConfig(hidden=4), torch.Generator().manual_seed(0))
        self.fn = fn
        self.seen_obs: list[torch.Tensor] = []

    def sample(self, obs: torch.Tensor, action: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        self.seen_obs.append(obs.clone())
        return self.fn(obs, action)


def grid_moves(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    return MOVES[action[:, 0].round().long()]


def augmenter(
    buf: ReplayBuffer, sta: StateTransitionAutoencoder, space: SpaceSpec = GRID, **overrides: object
) -> CounterfactualAugmenter:
    cfg = cea_config_from_overrides({"pretrain_transitions": 0, **overrides})
    return CounterfactualAugmenter(space, buf, sta, cfg, torch.Generator().manual_seed(0))


# --- the treasure-chest grid: a bisimilar toy MDP ----------------------------------------------
CHEST = (3.0, 3.0)


def chest_reward(next_obs: np.ndarray) -> np.ndarray:
    """Reward of entering a cell: +10 at the chest, minus the Manhattan distance to it elsewhere."""
    dist = np.abs(next_obs - np.asarray(CHEST)).sum(-1)
    return np.where(dist == 0, 10.0, -dist).astype(np.float32)


def chest_buffer(capacity: int = 400, actions_per_cell: int = 3, seed: int = 0) -> ReplayBuffer:
    """Real transitions from the cells of a 5x5 grid (1..5)^2, ``actions_per_cell`` random moves each."""
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(capacity, 2, 1, seed=seed)
    for x in range(1, 6):
        for y in range(1, 6):
            for a in rng.permutation(4)[:actions_per_cell]:
                s = np.array([x, y], dtype=np.float32)
                s2 = s + MOVES[a].numpy()
                buf.add(s, np.array([a], np.float32), float(chest_reward(s2)), s2, bool((s2 == CHEST).all()))
    return buf


def test_ctp_on_the_chest_grid_copies_the_true_rewards() -> None:
    buf = chest_buffer()
    n_real = len(buf)
    aug = augmenter(buf, OracleSTA(GRID, grid_moves), threshold_ratio=0.5)
    out = aug.augment()
    assert out["n_queries"] == n_real * 3 and out["n_cf_added"] == math.floor(0.5 * n_real * 3)
    cf = np.flatnonzero(buf.is_cf[: len(buf)])
    s, a, s2 = buf.obs[cf], buf.action[cf, 0].astype(int), buf.next_obs[cf]
    assert np.array_equal(s2, s + MOVES.numpy()[a])  # ŝ' = s + d̂
    assert np.array_equal(buf.reward[cf], chest_reward(s2))  # the counterfactual rewards are the true ones
    assert np.array_equal(buf.done[cf], (s2 == CHEST).all(1).astype(np.float32))


def test_ctp_with_a_wrong_model_gets_wrong_rewards() -> None:
    # the same test fails when the model is wrong: moves reversed
    buf = chest_buffer()
    aug = augmenter(buf, OracleSTA(GRID, lambda o, a: -grid_moves(o, a)), threshold_ratio=0.5)
    aug.augment()
    cf = np.flatnonzero(buf.is_cf[: len(buf)])
    true_next = buf.obs[cf] + MOVES.numpy()[buf.action[cf, 0].astype(int)]
    assert not np.array_equal(buf.reward[cf], chest_reward(true_next))


def test_ctp_with_a_trained_sta_copies_the_true_rewards() -> None:
    buf = chest_buffer(actions_per_cell=3)
    aug = build_augmenter(
        GRID, buf, seed=3, overrides={"pretrain_transitions": 1, "pretrain_updates": 800, "threshold_ratio": 0.3}
    )
    aug.pretrain_from_buffer()
    aug.augment()
    cf = np.flatnonzero(buf.is_cf[: len(buf)])
    assert len(cf) == math.floor(0.3 * 75 * 3)
    true_next = buf.obs[cf] + MOVES.numpy()[buf.action[cf, 0].astype(int)]
    assert np.abs(buf.next_obs[cf] - true_next).max() < 0.35  # the STA learned the moves
    assert np.array_equal(buf.reward[cf], chest_reward(true_next))


# --- which rows are sources and targets --------------------------------------------------------
def _mixed_buffer(low: int = 0) -> ReplayBuffer:
    """30 real rows (states in ``low..5``), then 10 counterfactual rows, in a buffer of capacity 200."""
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(200, 2, 1, seed=0)
    obs = rng.integers(low, 6, (30, 2)).astype(np.float32)
    act = rng.integers(0, 4, (30, 1)).astype(np.float32)
    nxt = obs + MOVES.numpy()[act[:, 0].astype(int)]
    buf.add_batch(obs, act, chest_reward(nxt), nxt, np.zeros(30, np.float32))
    buf.add_batch(
        np.full((10, 2), 50.0, np.float32),
        np.zeros((10, 1), np.float32),
        np.full(10, 999.0, np.float32),
        np.full((10, 2), 50.0, np.float32),
        np.zeros(10, np.float32),
        is_cf=True,
    )
    return buf


def test_sources_are_unused_real_rows_only() -> None:
    buf = _mixed_buffer()
    buf.used_for_aug[:5] = True  # already used
    sta = OracleSTA(GRID, grid_moves)
    aug = augmenter(buf, sta, threshold_ratio=1.0)
    out = aug.augment()
    assert out["n_sources"] == 25
    seen = torch.cat(sta.seen_obs).numpy()
    allowed = {tuple(r) for r in buf.obs[5:30]}
    assert {tuple(r) for r in seen} <= allowed  # never cf rows, used rows or empty slots (zeros)
    assert buf.used_for_aug[:30].all() and not buf.used_for_aug[30:40].any()
    assert aug.augment()["n_sources"] == 0  # nothing left to draw (the new rows are counterfactual)
    with pytest.raises(ValueError, match="real rows"):
        aug.augment(np.array([35]))  # a counterfactual row
    with pytest.raises(ValueError, match="real rows"):
        aug.augment(np.array([150]))  # an empty slot


def test_matches_only_real_rows() -> None:
    buf = _mixed_buffer()
    # a model that sends every query exactly onto the counterfactual rows' next state
    aug = augmenter(buf, OracleSTA(GRID, lambda o, a: 50.0 - o), threshold_ratio=1.0)
    aug.augment()
    new = np.arange(40, len(buf))
    assert len(new) == 90 and not (buf.reward[new] == 999.0).any()


def test_threshold_keeps_the_closest_ratio() -> None:
    buf = _mixed_buffer()
    noise = torch.rand(90, 2, generator=torch.Generator().manual_seed(1)) * 2
    calls = []

    def noisy(o: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        calls.append(1)
        return grid_moves(o, a) + noise[: len(o)]

    aug = augmenter(buf, OracleSTA(GRID, noisy), threshold_ratio=0.1)
    out = aug.augment()
    assert out["n_queries"] == 90 and out["n_cf_added"] == 9
    # recompute every query's nearest real distance by brute force: the kept ones are the 9 smallest
    obs = torch.from_numpy(buf.obs[:30])
    rows = torch.arange(30).repeat_interleave(3)
    taken = torch.from_numpy(buf.action[:30, 0]).long()
    cf_act = torch.stack([torch.tensor([a for a in range(4) if a != int(t)]) for t in taken]).reshape(-1)
    q = obs[rows] + MOVES[cf_act] + noise
    d = torch.cdist(q, torch.from_numpy(buf.next_obs[:30])).min(1).values
    kept = torch.from_numpy(buf.next_obs[40:49])
    kept_d = torch.cdist(kept, torch.from_numpy(buf.next_obs[:30])).min(1).values
    assert torch.allclose(kept_d.sort().values, d.sort().values[:9], atol=1e-5)


def test_stops_when_full_and_never_overwrites() -> None:
    buf = chest_buffer(capacity=90)  # 75 real rows, room for 15
    aug = augmenter(buf, OracleSTA(GRID, grid_moves), threshold_ratio=0.5)
    out = aug.augment()
    assert out["n_cf_added"] == 15 and buf.full and buf.n_real == 75
    assert aug.augment()["n_cf_added"] == 0
    t = Transition(np.zeros(2), np.zeros(1), 0.0, np.zeros(2), False, False)
    assert all(aug.on_env_step(t)["n_cf_added"] == 0 for _ in range(600))


def test_cap_on_the_counterfactual_share_and_annealing() -> None:
    buf = chest_buffer(capacity=400)
    augmenter(buf, OracleSTA(GRID, grid_moves), threshold_ratio=1.0, max_cf_fraction=0.2).augment()
    assert buf.n_cf == math.floor((0.2 * 75) / 0.8) and buf.n_cf / len(buf) <= 0.2
    buf2 = chest_buffer(capacity=150)  # n_real / capacity = 0.5
    augmenter(buf2, OracleSTA(GRID, grid_moves), threshold_ratio=0.4, anneal=True).augment()
    assert buf2.n_cf == math.floor(0.4 * 0.5 * 225)


# --- the nearest-neighbour search --------------------------------------------------------------
NEEDS_AMX = pytest.mark.skipif(not nn_amx.available(), reason=nn_amx.unavailable_reason() or "-")
"""The AMX backend runs where the CPU and the built kernel allow (this project's machines); else skipped."""
AMX = pytest.param("amx", marks=NEEDS_AMX)


@pytest.mark.parametrize(
    "metric,p,backend", [("l2", 2.0, "torch"), ("l1", 1.0, "torch"), pytest.param("l2", 2.0, "amx", marks=NEEDS_AMX)]
)
def test_chunked_nearest_neighbour_equals_brute_force(metric: str, p: float, backend: str) -> None:
    g = torch.Generator().manual_seed(0)
    q = torch.randn(333, 7, generator=g)
    t = torch.randn(1001, 7, generator=g).numpy() + 5.0  # an offset, as real observations have
    valid = np.random.default_rng(0).random(1001) > 0.3
    t[10, 2] = np.nan
    t[11, 0] = np.inf
    q = q + 5.0
    tt = torch.from_numpy(t)
    ok = torch.from_numpy(valid) & torch.isfinite(tt).all(1)
    brute = ((q[:, None, :] - torch.nan_to_num(tt)[None]).abs() ** p).sum(-1) ** (1 / p)
    brute[:, ~ok] = math.inf
    bd, bi = brute.min(1)
    for block in (64, 5000, 1 << 20):  # many tiny blocks, a few, one
        m = nearest_real(q, t, valid, metric, None, block_elems=block, backend=backend)
        assert torch.equal(m.target, bi) and torch.allclose(m.dist, bd, atol=1e-4)
        k = nearest_real(q, t, valid, metric, 40, block_elems=block, backend=backend)
        top = torch.topk(bd, 40, largest=False)
        assert set(k.query.tolist()) == set(top.indices.tolist())
        assert torch.allclose(k.dist, top.values, atol=1e-4) and bool((k.dist[1:] >= k.dist[:-1]).all())


def _brute_nearest(q: torch.Tensor, buf: ReplayBuffer) -> torch.Tensor:
    n = len(buf)
    t = torch.from_numpy(buf.next_obs[:n])
    ok = torch.from_numpy(~buf.is_cf[:n]) & torch.isfinite(t).all(1)
    d = (q[:, None, :] - torch.nan_to_num(t)[None]).square().sum(-1)
    d[:, ~ok] = math.inf
    return d.argmin(1)


@pytest.mark.parametrize(
    "kind,max_bytes",
    [  # all rows cached; only the first 40
        ("torch", 1 << 20),
        ("torch", 24 * 40 * 4),
        pytest.param("amx", 1 << 20, marks=NEEDS_AMX),
        pytest.param("amx", 32 * 2 * 40, marks=NEEDS_AMX),
    ],
)
def test_target_cache_across_rounds_equals_brute_force(kind: str, max_bytes: int) -> None:
    """Rounds with rows appended in between (real, counterfactual, NaN), a truncate, a restore
    and drifting queries: the cached search finds the brute-force neighbours every time, the
    cache only prepares appended rows and rebuilds exactly when it must."""
    rng = np.random.default_rng(1)
    buf = ReplayBuffer(2000, 21, 1)
    cache = TargetCache(21, max_bytes, kind)

    def append(k: int, cf: bool = False, offset: float = 3.0) -> None:
        x = (rng.standard_normal((k, 21)) + offset).astype(np.float32)
        buf.add_batch(x, np.zeros((k, 1)), np.zeros(k), x + 0.1, np.zeros(k), is_cf=cf)

    def check(shift: float = 3.0) -> None:
        q = torch.from_numpy(rng.standard_normal((97, 21)).astype(np.float32)) + shift
        n = len(buf)
        cache.update(buf, q.mean(0))
        assert cache.n == min(n, cache.rows.shape[0]) and (cache.n < n) == (max_bytes < 1 << 20)
        m = nearest_real(q, buf.next_obs[:n], ~buf.is_cf[:n], "l2", None, block_elems=97 * 256, prepared=cache)
        assert torch.equal(m.target, _brute_nearest(q, buf))

    append(300)
    check()
    append(50, cf=True)
    append(400)
    buf.next_obs[700, 3] = np.nan  # a row that is appended after the last round: never matched
    check()
    assert cache.rebuilds == 1  # two rounds, one build: the second prepared only the new rows
    buf.truncate(500)  # rows replaced, not appended: the cache must notice
    append(200, cf=False)
    check()
    assert cache.rebuilds == 2
    state = buf.state_dict()
    buf.load_state_dict(state)
    check()
    assert cache.rebuilds == 3
    check(shift=40.0)  # queries far from the centre: rebuilt around them, still exact
    assert cache.rebuilds == 4
    append(100, offset=40.0)
    check(shift=40.0)
    assert cache.rebuilds == 4


@pytest.mark.parametrize("backend", ["torch", AMX])
def test_augmenter_uses_its_target_cache_and_gives_the_same_pairs(backend: str) -> None:
    """With and without the cache, and (for amx) as the torch backend: the same stored pairs."""
    space = SpaceSpec(obs_size=9, action_kind="discrete", action_n=4)
    pairs = []
    for mb, be in ((0, "torch"), (0, backend), (64, backend)):
        rng = np.random.default_rng(3)
        buf = ReplayBuffer(5000, 9, 1, seed=0)
        aug = build_augmenter(
            space, buf, seed=0, overrides={"pretrain_transitions": 0, "nn_cache_mb": mb, "nn_backend": be}
        )
        assert aug.nn_backend == be
        stored = []
        for _ in range(4):  # rounds with real rows appended between them
            k = 300
            x = rng.random((k, 9), dtype=np.float32)
            buf.add_batch(
                x,
                rng.integers(0, 4, (k, 1)).astype(np.float32),
                rng.random(k, dtype=np.float32),
                np.clip(x + 0.1 * rng.standard_normal((k, 9), dtype=np.float32), 0, 1),
                np.zeros(k),
            )
            start = len(buf)
            aug.augment()
            stored.append(np.concatenate([buf.obs[start : len(buf)], buf.reward[start : len(buf), None]], 1))
        pairs.append(stored)
        assert (aug.target_cache is None) == (mb == 0)
        assert sum(len(x) for x in stored) > 100
    for a, b, c in zip(*pairs):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)


@pytest.mark.parametrize("backend", ["torch", AMX])
def test_nearest_neighbour_with_no_valid_row(backend: str) -> None:
    q = torch.zeros(3, 2)
    m = nearest_real(q, np.ones((4, 2), np.float32), np.zeros(4, bool), backend=backend)
    assert m.target.tolist() == [-1, -1, -1] and bool(torch.isinf(m.dist).all())
    assert nearest_real(q, np.ones((4, 2), np.float32), np.zeros(4, bool), keep=2, backend=backend).query.numel() == 0


# --- the per-step schedule -----------------------------------------------------------------------
def _grid_step(rng: np.random.Generator) -> Transition:
    s = rng.integers(1, 6, 2).astype(np.float64)
    a = int(rng.integers(4))
    s2 = s + MOVES[a].numpy()
    return Transition(s, np.array([float(a)]), float(chest_reward(s2)), s2, False, False)


def test_schedule_pretrains_then_augments_every_k_steps() -> None:
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(2000, 2, 1, seed=0)
    aug = build_augmenter(
        GRID,
        buf,
        seed=0,
        overrides={"pretrain_transitions": 40, "pretrain_updates": 5, "interval_steps": 16, "threshold_ratio": 0.2},
    )
    rounds, pretrained = [], []
    for step in range(1, 121):
        t = _grid_step(rng)
        buf.add(t.obs, t.action, t.reward, t.next_obs, t.terminated)
        out = aug.on_env_step(t)
        assert set(out) == set(DIAGNOSTIC_KEYS)
        if out["sta_pretrained"]:
            pretrained.append(step)
        if out["n_sources"]:
            rounds.append(step)
    assert pretrained == [40]
    assert rounds == [48, 64, 80, 96, 112]
    assert buf.n_real == 120 and buf.n_cf > 0
    assert aug.state_dict()["rounds"] == 5


def test_pretraining_is_spread_over_steps_and_survives_a_checkpoint() -> None:
    """25 updates at 10 per step: steps 40, 41 train 10 each, step 42 the last 5 and the STA is ready;
    a state saved between two slices resumes the same pre-training (same losses, same weights)."""
    ov = {"pretrain_transitions": 40, "pretrain_updates": 25, "pretrain_updates_per_step": 10, "interval_steps": 1000}

    def make() -> tuple[ReplayBuffer, CounterfactualAugmenter]:
        buf = ReplayBuffer(200, 2, 1, seed=0)
        return buf, build_augmenter(GRID, buf, seed=0, overrides=ov)

    def step(buf: ReplayBuffer, aug: CounterfactualAugmenter, i: int) -> dict[str, float]:
        s = np.array([i % 5, i % 3], np.float32)
        a = i % 4
        s2 = s + MOVES[a].numpy()
        buf.add(s, np.array([a], np.float32), 0.0, s2, False)
        return aug.on_env_step(Transition(s, np.array([float(a)]), 0.0, s2, False, False))

    buf, aug = make()
    ups = []
    for i in range(1, 44):
        before = int(aug.sta.updates)
        out = step(buf, aug, i)
        ups.append((i, int(aug.sta.updates) - before, out["sta_pretrained"]))
        if i == 41:
            saved_state, saved_buf = copy.deepcopy((aug.state_dict(), buf.state_dict()))
    assert [u for u in ups if u[1]] == [(40, 10, 0.0), (41, 10, 0.0), (42, 5, 1.0)]
    assert aug.sta_ready
    buf2, aug2 = make()
    buf2.load_state_dict(saved_buf)
    aug2.load_state_dict(saved_state)
    assert not aug2.sta_ready
    for i in range(42, 44):
        step(buf2, aug2, i)
    assert aug2.sta_ready and int(aug2.sta.updates) == int(aug.sta.updates) == 25
    for a, b in zip(aug.sta.parameters(), aug2.sta.parameters()):
        torch.testing.assert_close(a, b)


def test_nan_transitions_are_reported_and_never_used() -> None:
    rng = np.random.default_rng(1)
    buf = ReplayBuffer(500, 2, 1, seed=0)
    aug = build_augmenter(
        GRID,
        buf,
        seed=0,
        overrides={"pretrain_transitions": 30, "pretrain_updates": 3, "interval_steps": 50, "threshold_ratio": 1.0},
    )
    nan_rows = []
    for step in range(50):
        t = _grid_step(rng)
        if step in (3, 33):
            t = Transition(t.obs, t.action, float("nan"), t.next_obs * np.nan, False, False)
            nan_rows.append(len(buf))
        buf.add(t.obs, t.action, t.reward, t.next_obs, t.terminated)
        out = aug.on_env_step(t)
    assert out["nan_rejected"] == 2.0
    new = np.arange(50, len(buf))
    assert len(new) == 48 * 3  # every finite real row was a source, the two NaN rows were not
    assert np.isfinite(buf.next_obs[new]).all() and np.isfinite(buf.reward[new]).all()
    assert buf.used_for_aug[nan_rows].all()  # marked so they are never drawn


# --- options ---------------------------------------------------------------------------------------
def test_action_determined_components_come_from_the_counterfactual_action() -> None:
    # obs = [phase one-hot (2), queue]; the phase after an action is that action's one-hot
    space = SpaceSpec(obs_size=3, action_kind="discrete", action_n=2, action_determined=(0, 1))
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(300, 3, 1, seed=0)
    for _ in range(100):
        a = int(rng.integers(2))
        s = np.concatenate([np.eye(2)[int(rng.integers(2))], [rng.random()]]).astype(np.float32)
        s2 = np.concatenate([np.eye(2)[a], [s[2] * 0.5]]).astype(np.float32)
        buf.add(s, np.array([a], np.float32), 0.0, s2, False)
    garbage = OracleSTA(space, lambda o, a: torch.full_like(o, 0.3))  # predicts nonsense for the phase
    on = CounterfactualAugmenter(
        space,
        buf,
        garbage,
        cea_config_from_overrides(
            {
                "pretrain_transitions": 1,
                "pretrain_updates": 0,
                "threshold_ratio": 1.0,
                "sta": {"set_action_determined": True},
            }
        ),
        torch.Generator().manual_seed(0),
    )
    on.pretrain_from_buffer()  # learns the action -> phase map from the buffer
    on.augment()
    cf = np.flatnonzero(buf.is_cf[: len(buf)])
    assert np.array_equal(buf.next_obs[cf, :2], np.eye(2, dtype=np.float32)[buf.action[cf, 0].astype(int)])
    with pytest.raises(ValueError, match="discrete"):
        box = SpaceSpec(obs_size=3, action_kind="box", action_low=(-1.0,), action_high=(1.0,))
        build_augmenter(box, ReplayBuffer(10, 3, 1), 0, {"sta": {"set_action_determined": True}})


def test_continuous_round_uses_max_entropy_actions() -> None:
    space = SpaceSpec(obs_size=2, action_kind="box", action_low=(-2.0,), action_high=(2.0,))
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(500, 2, 1, seed=0)
    obs = rng.random((40, 2)).astype(np.float32)
    act = rng.uniform(-2, 2, (40, 1)).astype(np.float32)
    buf.add_batch(obs, act, np.zeros(40, np.float32), obs + act * [1.0, 0.0], np.zeros(40, np.float32))
    aug = augmenter(
        buf,
        OracleSTA(space, lambda o, a: torch.cat([a, torch.zeros_like(a)], 1)),
        space,
        threshold_ratio=1.0,
        n_new_actions=3,
    )
    out = aug.augment()
    assert out["n_queries"] == 120 and out["n_cf_added"] == 120
    cf_act = buf.action[40:160, 0].reshape(40, 3)
    assert (np.abs(cf_act) <= 2.0).all()
    assert (np.abs(cf_act - act) > 1e-3).all()  # new actions, not copies of the real one
    assert np.allclose(buf.next_obs[40:160, 0], buf.obs[40:160, 0] + buf.action[40:160, 0], atol=1e-6)


# --- persistence -----------------------------------------------------------------------------------
def test_state_dict_round_trip_with_weights_only(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    steps = [_grid_step(rng) for _ in range(80)]
    ov = {"pretrain_transitions": 20, "pretrain_updates": 10, "interval_steps": 10, "threshold_ratio": 0.3}
    buf = ReplayBuffer(1000, 2, 1, seed=0)
    aug = build_augmenter(GRID, buf, seed=4, overrides=ov)
    for t in steps[:40]:
        buf.add(t.obs, t.action, t.reward, t.next_obs, t.terminated)
        aug.on_env_step(t)
    torch.save(aug.state_dict(), tmp_path / "aug.pt")
    aug_state = torch.load(tmp_path / "aug.pt", weights_only=True)  # tensors, numbers, strings only
    buf2 = ReplayBuffer(1000, 2, 1, seed=9)
    buf2.load_state_dict(buf.state_dict())
    aug2 = build_augmenter(GRID, buf2, seed=123, overrides=ov)
    aug2.load_state_dict(aug_state)
    for t in steps[40:]:
        for b, a in ((buf, aug), (buf2, aug2)):
            b.add(t.obs, t.action, t.reward, t.next_obs, t.terminated)
            a.on_env_step(t)
    assert len(buf) == len(buf2) > 80
    assert np.array_equal(buf.next_obs[: len(buf)], buf2.next_obs[: len(buf2)])
    assert np.array_equal(buf.is_cf[: len(buf)], buf2.is_cf[: len(buf2)])


def test_augmenter_state_loads_with_weights_only(tmp_path: Path) -> None:
    buf = chest_buffer()
    aug = build_augmenter(GRID, buf, seed=0, overrides={"pretrain_transitions": 1, "pretrain_updates": 3})
    aug.pretrain_from_buffer()
    aug.augment()
    torch.save(aug.state_dict(), tmp_path / "aug.pt")
    state = torch.load(tmp_path / "aug.pt", weights_only=True)
    assert state["rounds"] == 1 and state["sta_ready"] is True


def test_load_sta_skips_pretraining() -> None:
    ov = {"pretrain_transitions": 1, "pretrain_updates": 3}
    src = build_augmenter(GRID, chest_buffer(), seed=0, overrides=ov)
    src.pretrain_from_buffer()
    buf = ReplayBuffer(100, 2, 1)
    aug = build_augmenter(GRID, buf, seed=1, overrides={"pretrain_transitions": 50})
    assert not aug.sta_ready
    aug.load_sta(src.sta.to_payload())
    assert aug.sta_ready
    x = torch.zeros(2, 2)
    act = torch.zeros(2, 1)
    assert torch.equal(
        aug.sta.sample(x, act, torch.Generator().manual_seed(0)),
        src.sta.sample(x, act, torch.Generator().manual_seed(0)),
    )


# --- configuration ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "bad,match",
    [
        ({"threshold_ratio": 0.0}, r"\(0, 1\]"),
        ({"threshold_ratio": 1.5}, r"\(0, 1\]"),
        ({"threshold_ratio": float("nan")}, r"\(0, 1\]"),
        ({"interval_steps": 0}, ">= 1"),
        ({"rows_per_round": -1}, "negative"),
        ({"pretrain_transitions": -5}, "negative"),
        ({"bandwidth": 0.0}, "standard deviation"),
        ({"bandwidth": -1.0}, "> 0"),
        ({"distance": "cosine"}, "l2"),
        ({"entropy_estimator": "kde"}, "grid"),
        ({"max_cf_fraction": 0.0}, r"\(0, 1\]"),
        ({"grid_points": 1}, ">= 2"),
        ({"entropy_init": "lattice"}, "uniform"),
        ({"no_such_option": 1}, "valid"),
        ({"sta": {"hidden": 0}}, "hidden"),
        ({"sta": {"nope": 1}}, "valid"),
    ],
)
def test_config_rejects_impossible_values(bad: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        cea_config_from_overrides(bad)


def test_config_defaults_are_the_papers() -> None:
    c = CEAConfig()
    assert (c.threshold_ratio, c.interval_steps, c.entropy_steps, c.entropy_lr) == (0.1, 256, 20, 0.08)
    assert c.bandwidth == pytest.approx(math.sqrt(0.2)) and c.distance == "l2"
    sta = c.sta
    assert (sta.hidden, sta.latent, sta.condition_on_state, sta.set_action_determined) == (128, 0, False, False)


def test_buffer_must_fit_the_space() -> None:
    with pytest.raises(ValueError, match="action"):
        build_augmenter(GRID, ReplayBuffer(10, 2, 3), 0)
    with pytest.raises(ValueError, match="obs_size"):
        build_augmenter(GRID, ReplayBuffer(10, 5, 1), 0)


# --- self-matches, augmenting a full buffer, a pre-trained STA file ---------------------------
def _no_change(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(obs)


def test_a_model_that_predicts_no_change_matches_its_own_source_unless_excluded() -> None:
    # ŝ' = s: the closest real next state is s itself (a next state equal to the source state)
    src = np.arange(0, 75, 5)
    buf = chest_buffer()
    aug = augmenter(buf, OracleSTA(GRID, _no_change), threshold_ratio=0.2)
    out = aug.augment(sources=src)
    assert out["n_cf_added"] == math.floor(0.2 * len(src) * 3) == 9
    assert aug.self_match_kept == 9 and aug.self_match_excluded == 0

    buf2 = chest_buffer()
    n = len(buf2)
    aug2 = augmenter(buf2, OracleSTA(GRID, _no_change), threshold_ratio=0.2, exclude_self_match=True)
    assert aug2.augment(sources=src)["n_cf_added"] == 9  # the next closest pairs fill the budget
    assert aug2.self_match_kept == 0 and aug2.self_match_excluded > len(src)
    # the kept distances are the smallest over targets that are not trivial for the round (brute force)
    obs, nxt = torch.from_numpy(buf2.obs[:n]), torch.from_numpy(buf2.next_obs[:n])
    trivial = (nxt[:, None, :] == obs[src][None, :, :]).all(-1).any(1)
    trivial[src] = True
    best = torch.cdist(obs[src], nxt[~trivial]).min(1).values.repeat_interleave(3)
    cf = np.flatnonzero(buf2.is_cf[: len(buf2)])
    kept = torch.cdist(torch.from_numpy(buf2.next_obs[cf]), nxt[~trivial]).min(1).values
    assert torch.allclose(kept.sort().values, best.sort().values[: len(cf)])
    assert float(kept.min()) >= 1.0  # distance 0 only to s itself


def test_augment_when_full_replaces_the_oldest_rows_and_spares_the_sources() -> None:
    buf = chest_buffer(capacity=90)  # 75 real rows, room for 15
    aug = augmenter(buf, OracleSTA(GRID, grid_moves), threshold_ratio=0.5, augment_when_full=True)
    assert aug.augment()["n_cf_added"] == 15 and buf.full
    for i in range(10):  # ten new real rows overwrite slots 0..9
        s = np.array([1.0 + i % 5, 1.0], np.float32)
        buf.add(s, np.array([0.0], np.float32), 0.0, s + MOVES[0].numpy(), False)
    out = aug.augment()
    assert out["n_sources"] == 10 and out["n_cf_added"] == 15 and buf.full
    assert not buf.is_cf[:10].any() and buf.is_cf[10:25].all()  # the sources stay; the oldest go
    plain = augmenter(chest_buffer(capacity=90), OracleSTA(GRID, grid_moves), threshold_ratio=0.5)
    plain.augment()
    assert plain.augment()["n_cf_added"] == 0  # the default stops when full


def test_a_pretrained_sta_file_is_loaded_and_bad_files_are_named(tmp_path: Path) -> None:
    sta_opts = {"hidden": 16, "condition_on_state": True, "standardize": True}
    trained = build_augmenter(
        GRID, chest_buffer(), seed=1, overrides={"pretrain_transitions": 1, "pretrain_updates": 50, "sta": sta_opts}
    )
    trained.pretrain_from_buffer()
    path = tmp_path / "sta.pt"
    torch.save(trained.sta.to_payload(extra={"env": "grid"}), path)
    aug = build_augmenter(GRID, chest_buffer(), seed=2, overrides={"sta_file": str(path), "sta": sta_opts})
    assert aug.sta_ready
    for k, v in trained.sta.state_dict().items():
        assert torch.equal(aug.sta.state_dict()[k], v), k
    assert aug.augment()["n_cf_added"] > 0  # no pre-training first
    with pytest.raises(ValueError, match="does not fit"):
        build_augmenter(
            GRID, chest_buffer(), seed=2, overrides={"sta_file": str(path), "sta": {**sta_opts, "standardize": False}}
        )
    with pytest.raises(ValueError, match="does not exist.*cea-train-sta"):
        build_augmenter(GRID, chest_buffer(), seed=2, overrides={"sta_file": str(tmp_path / "none.pt")})
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a readable STA file"):
        build_augmenter(GRID, chest_buffer(), seed=2, overrides={"sta_file": str(tmp_path / "junk.pt")})


def test_linear_cf_reward_computes_the_reward_of_the_predicted_next_state() -> None:
    # a reward that is linear in the next state: the fitted model gives each row its own true reward,
    # where CTP copies the reward of the matched neighbour
    def lin(next_obs: np.ndarray) -> np.ndarray:
        return (0.5 * next_obs[:, 0] - 2.0 * next_obs[:, 1] + 1.0).astype(np.float32)

    def fill(buf: ReplayBuffer) -> ReplayBuffer:
        rng = np.random.default_rng(0)
        s = rng.uniform(0, 5, (60, 2)).astype(np.float32)
        a = rng.integers(0, 4, 60)
        s2 = s + MOVES.numpy()[a]
        buf.add_batch(s, a[:, None].astype(np.float32), lin(s2), s2, np.zeros(60, np.float32))
        return buf

    aug = augmenter(fill(ReplayBuffer(400, 2, 1)), OracleSTA(GRID, grid_moves), threshold_ratio=0.5, cf_reward="linear")
    aug.augment()
    cf = np.flatnonzero(aug.buffer.is_cf[: len(aug.buffer)])
    assert len(cf) == 90 and aug.reward_model_r2 > 0.999
    assert np.allclose(aug.buffer.reward[cf], lin(aug.buffer.next_obs[cf]), atol=1e-4)
    ctp = augmenter(fill(ReplayBuffer(400, 2, 1)), OracleSTA(GRID, grid_moves), threshold_ratio=0.5)
    ctp.augment()
    cf = np.flatnonzero(ctp.buffer.is_cf[: len(ctp.buffer)])
    assert not np.allclose(ctp.buffer.reward[cf], lin(ctp.buffer.next_obs[cf]), atol=1e-2)
    with pytest.raises(ValueError, match="cf_reward must be one of"):
        cea_config_from_overrides({"cf_reward": "oracle"})


def test_source_cf_reward_is_the_reward_of_the_row_each_counterfactual_came_from() -> None:
    # every real row's reward is unique: a counterfactual row's reward names the row it came from,
    # which must be the real row with the same state (CTP would copy its neighbour's instead)
    buf = ReplayBuffer(400, 2, 1)
    rng = np.random.default_rng(1)
    s = rng.uniform(0, 5, (60, 2)).astype(np.float32)
    a = rng.integers(0, 4, 60)
    buf.add_batch(
        s,
        a[:, None].astype(np.float32),
        np.arange(60, dtype=np.float32),
        s + MOVES.numpy()[a],
        np.zeros(60, np.float32),
    )
    augmenter(buf, OracleSTA(GRID, grid_moves), threshold_ratio=0.5, cf_reward="source").augment()
    cf = np.flatnonzero(buf.is_cf[: len(buf)])
    assert len(cf) == 90
    for row in cf:
        source = int(np.flatnonzero((buf.obs[:60] == buf.obs[row]).all(1))[0])
        assert buf.reward[row] == buf.reward[source] and buf.action[row, 0] != buf.action[source, 0]


# --- the CEA authors' buffer, reproduced on request ---------------------------------------------
def test_cf_done_zero_stores_no_terminal_counterfactual() -> None:
    for cf_done, any_done in (("copy", True), ("zero", False)):
        buf = chest_buffer()
        augmenter(buf, OracleSTA(GRID, grid_moves), threshold_ratio=1.0, cf_done=cf_done).augment()
        cf = np.flatnonzero(buf.is_cf[: len(buf)])
        assert len(cf) and bool(buf.done[cf].any()) is any_done  # copy: the moves into the chest are terminal


def test_expand_empty_slots_takes_unfilled_slots_as_real_rows() -> None:
    # the authors' buffer takes the first size - 1 = 39 slots that are neither counterfactual nor
    # used: the 30 real rows and 9 empty (all-zero) slots, as sources and as match targets
    buf = _mixed_buffer(low=2)  # states and next states >= 1
    sta = OracleSTA(GRID, lambda o, a: -o)  # every ŝ' is (0, 0): an empty slot's next state
    aug = augmenter(buf, sta, threshold_ratio=1.0, expand_empty_slots=True)
    out = aug.augment()
    assert out["n_sources"] == 39 and aug.empty_used_upto == 49
    seen = torch.cat(sta.seen_obs).numpy()
    assert (seen == 0).all(1).sum() == 9 * 3  # the 9 empty slots' all-zero states, 3 actions each
    new = np.arange(40, len(buf))
    assert len(new) == 39 * 3 and (buf.reward[new] == 0).all()  # matched to empty slots: reward 0
    assert (buf.obs[new] == 0).all(1).sum() == 27
    # a resumed augmenter does not take the used empty slots again
    aug2 = augmenter(copy.deepcopy(buf), OracleSTA(GRID, grid_moves), expand_empty_slots=True)
    aug2.load_state_dict(aug.state_dict())
    assert aug2.empty_used_upto == 49 and aug2._empty_slot_sources().min() >= 49
    # off (the default): only filled, unused real rows, matched among real rows
    buf = _mixed_buffer(low=2)  # states and next states >= 1
    assert augmenter(buf, OracleSTA(GRID, lambda o, a: -o), threshold_ratio=1.0).augment()["n_sources"] == 30
    assert not (buf.reward[40 : len(buf)] == 0).any()


def test_rounds_after_every_nth_episode_on_the_rows_drawn() -> None:
    # the CEA authors' DDPG schedule: a round after episodes 0, N, 2N, ... (10-step episodes here)
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(2000, 2, 1, seed=0)
    ov = {"pretrain_transitions": 0, "interval_episodes": 3, "rows_per_round": 4, "threshold_ratio": 0.5}
    aug = build_augmenter(GRID, buf, seed=0, overrides=ov)
    rounds = []
    for step in range(1, 101):
        t = dataclasses.replace(_grid_step(rng), truncated=step % 10 == 0)
        buf.add(t.obs, t.action, t.reward, t.next_obs, t.terminated)
        if aug.on_env_step(t)["n_sources"]:
            rounds.append(step)
    assert rounds == [10, 40, 70, 100]  # after episodes 0, 3, 6 and 9
    assert buf.used_for_aug[: len(buf)].sum() == 4 * 4  # 4 rows a round
    again = build_augmenter(GRID, ReplayBuffer(2000, 2, 1), seed=0, overrides=ov)
    again.load_state_dict(aug.state_dict())
    assert again.episodes == 10


def test_the_action_index_defect_stores_the_argmax_in_every_component() -> None:
    space = SpaceSpec(obs_size=2, action_kind="box", action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    rng = np.random.default_rng(0)
    for defect in (False, True):
        buf = ReplayBuffer(500, 2, 2, seed=0)
        obs = rng.random((20, 2)).astype(np.float32)
        act = rng.uniform(-1, 1, (20, 2)).astype(np.float32)
        buf.add_batch(obs, act, np.zeros(20, np.float32), obs + act, np.zeros(20, np.float32))
        sta = OracleSTA(space, lambda o, a: a)
        aug = augmenter(
            buf, sta, space, threshold_ratio=1.0, n_new_actions=9, entropy_init="grid", cf_action_index=defect
        )
        aug.augment()
        stored = buf.action[20 : len(buf)]
        assert len(stored) == 180
        if defect:  # 0 or 1 in both components, where the STA saw the actions themselves
            assert set(np.unique(stored)) <= {0.0, 1.0} and (stored[:, 0] == stored[:, 1]).all()
            assert not np.allclose(buf.next_obs[20 : len(buf)], buf.obs[20 : len(buf)] + stored, atol=1e-3)
        else:
            assert np.allclose(buf.next_obs[20 : len(buf)], buf.obs[20 : len(buf)] + stored, atol=1e-6)


def test_grid_start_of_the_new_actions() -> None:
    from cea_ros.core.counterfactual import max_entropy_actions

    real = torch.zeros(2, 2)
    start = max_entropy_actions(real, -1.0, 1.0, 9, torch.Generator().manual_seed(0), steps=0, init="grid")
    assert start.shape == (2, 9, 2) and set(start[0, :, 0].tolist()) == {-1.0, 0.0, 1.0}
    with pytest.raises(ValueError, match="init grid needs n_new = k \\*\\* 2"):
        max_entropy_actions(real, -1.0, 1.0, 3, torch.Generator(), steps=0, init="grid")
