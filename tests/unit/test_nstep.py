"""n-step returns across terminated and truncated boundaries, worked by hand (gamma = 0.5)."""

import io

import numpy as np
import pytest
import torch

from cea_ros.core.buffers import NStepAccumulator, NStepReplayBuffer


def s(i):
    return np.array([float(i)], dtype=np.float32)


def push_episode(acc, rewards, terminated, truncated, start=0):
    out = []
    for k, r in enumerate(rewards):
        last = k == len(rewards) - 1
        out += acc.push(
            s(start + k), [0.0], r, s(start + k + 1), terminated and last, truncated and last, tag=start + k
        )
    return out


def rows(out):
    return [(float(r.obs[0]), r.reward, float(r.next_obs[0]), r.done, r.discount, r.steps, r.tag) for r in out]


def test_terminated_episode_by_hand():
    acc = NStepAccumulator(3, 0.5)
    out = push_episode(acc, [1.0, 2.0, 3.0, 4.0], terminated=True, truncated=False)
    assert rows(out) == [
        (0.0, 1 + 0.5 * 2 + 0.25 * 3, 3.0, False, 0.125, 3, 0),  # emitted at step 3
        (1.0, 2 + 0.5 * 3 + 0.25 * 4, 4.0, True, 0.125, 3, 1),  # the rest at the terminal step
        (2.0, 3 + 0.5 * 4, 4.0, True, 0.25, 2, 2),
        (3.0, 4.0, 4.0, True, 0.5, 1, 3),
    ]
    assert acc.pending == 0


def test_truncated_episode_bootstraps():
    acc = NStepAccumulator(3, 0.5)
    out = push_episode(acc, [1.0, 2.0], terminated=False, truncated=True)
    assert rows(out) == [(0.0, 2.0, 2.0, False, 0.25, 2, 0), (1.0, 2.0, 2.0, False, 0.5, 1, 1)]


def test_emission_timing_and_no_row_across_episodes():
    acc = NStepAccumulator(2, 0.5)
    assert acc.push(s(0), [0], 1.0, s(1), False, False) == []
    assert acc.pending == 1
    first = acc.push(s(1), [0], 1.0, s(2), False, False)
    assert rows(first) == [(0.0, 1.5, 2.0, False, 0.25, 2, -1)]
    end = acc.push(s(2), [0], 1.0, s(3), True, False)
    assert [r[0] for r in rows(end)] == [1.0, 2.0]
    # a new episode starts fresh: nothing from the last one is mixed in
    out = push_episode(acc, [5.0, 7.0], terminated=True, truncated=False, start=10)
    assert rows(out) == [(10.0, 5 + 3.5, 12.0, True, 0.25, 2, 10), (11.0, 7.0, 12.0, True, 0.5, 1, 11)]


def test_gap_in_the_stream_ends_the_chain_as_truncated():
    acc = NStepAccumulator(3, 0.5)
    acc.push(s(0), [0], 1.0, s(1), False, False, tag=0)
    out = acc.push(s(7), [0], 2.0, s(8), False, False, tag=7)  # obs 7 is not the previous next_obs 1
    assert rows(out) == [(0.0, 1.0, 1.0, False, 0.5, 1, 0)]
    assert acc.pending == 1


def test_n_equal_one_is_the_one_step_row():
    acc = NStepAccumulator(1, 0.9)
    out = acc.push(s(0), [1.0], 3.0, s(1), False, False)
    assert rows(out) == [(0.0, 3.0, 1.0, False, 0.9, 1, -1)]


def test_gamma_zero_and_one():
    acc = NStepAccumulator(3, 1.0)
    assert rows(push_episode(acc, [1.0, 1.0, 1.0], False, False))[0][1:2] == (3.0,)
    acc = NStepAccumulator(3, 0.0)
    assert rows(push_episode(acc, [1.0, 9.0, 9.0], False, False))[0][1] == 1.0


@pytest.mark.parametrize("n, gamma", [(0, 0.9), (3, 1.5), (3, -0.1), (2, float("nan"))])
def test_rejects_bad_parameters(n, gamma):
    with pytest.raises(ValueError):
        NStepAccumulator(n, gamma)


def test_state_round_trip_mid_chain():
    acc = NStepAccumulator(3, 0.5)
    acc.push(s(0), [0], 1.0, s(1), False, False, tag=0)
    acc.push(s(1), [0], 2.0, s(2), False, False, tag=1)
    f = io.BytesIO()
    torch.save(acc.state_dict(), f)
    f.seek(0)
    other = NStepAccumulator(3, 0.5)
    other.load_state_dict(torch.load(f, weights_only=True))
    a = acc.push(s(2), [0], 3.0, s(3), True, False, tag=2)
    b = other.push(s(2), [0], 3.0, s(3), True, False, tag=2)
    assert rows(a) == rows(b) and len(a) == 3
    with pytest.raises(ValueError, match="gamma"):
        NStepAccumulator(3, 0.9).load_state_dict(acc.state_dict())


def test_nstep_buffer_stores_discounts():
    acc = NStepAccumulator(3, 0.5)
    buf = NStepReplayBuffer(8, 1, 1, gamma=0.5)
    slots = buf.add_nstep(push_episode(acc, [1.0, 2.0, 3.0, 4.0], True, False))
    np.testing.assert_array_equal(slots, [0, 1, 2, 3])
    batch, disc = buf.gather_with_discount(slots)
    np.testing.assert_allclose(disc, [0.125, 0.125, 0.25, 0.5])
    np.testing.assert_allclose(batch.reward, [2.75, 4.5, 5.0, 4.0])
    np.testing.assert_array_equal(batch.done, [0, 1, 1, 1])
    one = buf.add(s(0), [0], 1.0, s(1), False)  # a plain 1-step row gets gamma
    assert buf.discount[one] == 0.5
    other = NStepReplayBuffer(8, 1, 1, gamma=0.5)
    other.load_state_dict(buf.state_dict())
    np.testing.assert_array_equal(other.discount, buf.discount)
