"""Uniform and prioritised replay: probabilities and weights on a 4-row example, worked by hand."""

import io

import numpy as np
import pytest
import torch

from cea_ros.core.buffers import PrioritizedReplayBuffer, ReplayBuffer


def _fill(buf, n, start=0):
    for i in range(start, start + n):
        buf.add(np.full(2, i, dtype=np.float32), [0.0], float(i), np.full(2, i + 1, dtype=np.float32), False)


def _saved(state):
    f = io.BytesIO()
    torch.save(state, f)
    f.seek(0)
    return torch.load(f, weights_only=True)


def _four_rows():
    # prior_eps = 1 so the stored priorities are round numbers: given [3, 0, 8, 15] -> p = [4, 1, 9, 16]
    buf = PrioritizedReplayBuffer(4, 2, 1, seed=0, alpha=0.5, beta=0.5, prior_eps=1.0)
    _fill(buf, 4)
    buf.update_priorities(np.arange(4), np.array([3.0, 0.0, 8.0, 15.0]))
    return buf


def test_probabilities_by_hand():
    buf = _four_rows()
    # p^alpha = [2, 1, 3, 4], sum 10
    np.testing.assert_allclose(buf.probabilities(), [0.2, 0.1, 0.3, 0.4])
    assert buf.max_priority == 16.0


def test_importance_weights_by_hand():
    buf = _four_rows()
    # w_i = (N P_i)^-beta / max_j (N P_j)^-beta = sqrt(P_min / P_i) with beta = 0.5, P_min = 0.1
    np.testing.assert_allclose(
        buf.importance_weights(np.arange(4)), [np.sqrt(0.5), 1.0, np.sqrt(1 / 3), 0.5], rtol=1e-6
    )
    # beta = 1: P_min / P_i
    np.testing.assert_allclose(buf.importance_weights(np.arange(4), beta=1.0), [0.5, 1.0, 1 / 3, 0.25], rtol=1e-6)
    # normalised by the largest weight over the buffer, not over the rows asked for
    np.testing.assert_allclose(buf.importance_weights(np.array([0, 2])), [np.sqrt(0.5), np.sqrt(1 / 3)], rtol=1e-6)
    # beta = 0: no correction
    np.testing.assert_allclose(buf.importance_weights(np.arange(4), beta=0.0), np.ones(4))


def test_stratified_sample_is_exact_for_ten_segments():
    buf = _four_rows()
    # cumulative p^alpha: 2, 3, 6, 10; ten segments of width 1, one draw in each
    for _ in range(3):
        b = buf.sample(10)
        np.testing.assert_array_equal(b.indices, [0, 0, 1, 2, 2, 2, 3, 3, 3, 3])
        np.testing.assert_allclose(b.weights, buf.importance_weights(b.indices))
        np.testing.assert_array_equal(b.obs[:, 0], b.indices.astype(np.float32))


def test_single_draw_frequencies_follow_probabilities():
    buf = _four_rows()
    counts = np.bincount(np.concatenate([buf.sample(1).indices for _ in range(4000)]), minlength=4)
    np.testing.assert_allclose(counts / 4000, [0.2, 0.1, 0.3, 0.4], atol=0.03)


def test_new_rows_get_max_priority_including_counterfactual_batches():
    buf = PrioritizedReplayBuffer(6, 2, 1, seed=0, alpha=0.5, beta=0.5, prior_eps=1.0)
    _fill(buf, 2)
    assert buf.sum_tree[0] == 1.0  # max_priority starts at 1
    buf.update_priorities(np.array([0, 1]), np.array([15.0, 0.0]))  # p = 16, 1
    idx = buf.add_batch(np.zeros((3, 2)), np.zeros((3, 1)), np.zeros(3), np.zeros((3, 2)), np.zeros(3), is_cf=True)
    np.testing.assert_array_equal(idx, [2, 3, 4])
    np.testing.assert_allclose(buf.sum_tree[idx], [4.0, 4.0, 4.0])  # 16 ** 0.5
    assert buf.n_cf == 3 and buf.n_real == 2
    assert buf.min_tree.min() == 1.0
    assert buf.sum_tree.sum() == pytest.approx(4 + 1 + 12)


def test_overwrite_when_full_replaces_priority():
    buf = PrioritizedReplayBuffer(2, 2, 1, seed=0, alpha=1.0, beta=1.0, prior_eps=1.0)
    _fill(buf, 2)
    buf.update_priorities(np.array([0, 1]), np.array([1.0, 3.0]))  # p = 2, 4; max 4
    _fill(buf, 1, start=2)  # wraps into slot 0 with the max priority
    np.testing.assert_allclose(buf.probabilities(), [0.5, 0.5])
    assert buf.obs[0, 0] == 2.0 and buf.n_added == 3


def test_update_priorities_rejects_bad_input():
    buf = _four_rows()
    with pytest.raises(ValueError, match="finite"):
        buf.update_priorities(np.array([0]), np.array([np.nan]))
    with pytest.raises(ValueError, match="finite"):
        buf.update_priorities(np.array([0]), np.array([-1.0]))
    with pytest.raises(ValueError, match="indices"):
        buf.update_priorities(np.array([0, 1]), np.array([1.0]))
    with pytest.raises(IndexError):
        buf.update_priorities(np.array([4]), np.array([1.0]))


@pytest.mark.parametrize(
    "kwargs, match",
    [({"alpha": -0.1}, "alpha"), ({"beta": float("nan")}, "beta"), ({"prior_eps": 0.0}, "prior_eps")],
)
def test_constructor_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PrioritizedReplayBuffer(4, 2, 1, **kwargs)


def test_empty_buffer_sampling_is_an_error():
    with pytest.raises(ValueError, match="empty"):
        PrioritizedReplayBuffer(4, 2, 1).sample(2)
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(4, 2, 1).sample(2)


def test_prio_state_dict_round_trip_through_torch_load_weights_only():
    buf = _four_rows()
    buf.sample(3)  # advance the RNG
    state = _saved(buf.state_dict())
    other = PrioritizedReplayBuffer(4, 2, 1, seed=99, alpha=0.5, beta=0.1, prior_eps=1.0)
    other.load_state_dict(state)
    np.testing.assert_array_equal(other.probabilities(), buf.probabilities())
    assert other.max_priority == buf.max_priority and other.beta == buf.beta
    a, b = buf.sample(5), other.sample(5)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="alpha"):
        PrioritizedReplayBuffer(4, 2, 1, alpha=0.3).load_state_dict(state)


def test_uniform_state_dict_round_trip_and_flags():
    buf = ReplayBuffer(5, 2, 1, seed=3)
    _fill(buf, 3)
    buf.add_batch(np.ones((2, 2)), np.ones((2, 1)), np.ones(2), np.ones((2, 2)), np.ones(2), is_cf=True)
    buf.used_for_aug[0] = True
    np.testing.assert_array_equal(buf.real_indices(), [0, 1, 2])
    np.testing.assert_array_equal(buf.unused_real_indices(), [1, 2])
    state = _saved(buf.state_dict())
    assert all(isinstance(v, torch.Tensor) for k, v in state.items() if k in ReplayBuffer._ARRAYS)
    other = ReplayBuffer(5, 2, 1, seed=0)
    other.load_state_dict(state)
    for name in ReplayBuffer._ARRAYS:
        np.testing.assert_array_equal(getattr(other, name), getattr(buf, name))
    assert (other.ptr, other.size, other.n_added) == (buf.ptr, buf.size, buf.n_added)
    np.testing.assert_array_equal(other.sample(4).indices, buf.sample(4).indices)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(6, 2, 1).load_state_dict(state)


def test_add_batch_checks_shapes():
    buf = ReplayBuffer(5, 3, 1)
    with pytest.raises(ValueError, match="shape"):
        buf.add_batch(np.zeros((2, 1)), np.zeros((2, 1)), np.zeros(2), np.zeros((2, 3)), np.zeros(2))
    with pytest.raises(ValueError, match="first dimension"):
        buf.add_batch(np.zeros((2, 3)), np.zeros((1, 1)), np.zeros(2), np.zeros((2, 3)), np.zeros(2))


def test_truncate_forgets_rows_and_their_priorities():
    b = PrioritizedReplayBuffer(8, 2, 1, alpha=1.0)
    _fill(b, 6)
    b.update_priorities(np.arange(6), np.array([1.0, 2.0, 3.0, 4.0, 50.0, 60.0]))
    g = b.generation
    b.truncate(4)
    assert len(b) == 4 and b.ptr == 4 and b.n_added == 4 and b.generation == g + 1
    np.testing.assert_allclose(b.probabilities(), np.array([1, 2, 3, 4]) / 10, rtol=1e-5)  # 50, 60 gone
    idx = b.sample(200).indices
    assert idx.max() < 4
    with pytest.raises(ValueError, match="truncate"):
        b.truncate(5)
