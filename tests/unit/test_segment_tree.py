"""Sum/min segment trees: sums, minima, range queries and the prefix-sum search, by hand."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cea_ros.core.buffers.segment_tree import MinSegmentTree, SumSegmentTree


def test_sum_and_ranges_by_hand():
    t = SumSegmentTree(5)  # rounded up to 8 leaves internally
    t[np.arange(5)] = [1.0, 2.0, 3.0, 4.0, 5.0]
    assert t.sum() == 15.0
    assert t.sum(0, 0) == 0.0
    assert t.sum(1, 3) == 5.0
    assert t.sum(2, 5) == 12.0
    assert t.sum(4, 5) == 5.0
    t[1] = 10.0
    assert t.sum() == 23.0
    assert t.sum(0, 2) == 11.0


def test_prefixsum_search_by_hand():
    t = SumSegmentTree(4)
    t[np.arange(4)] = [1.0, 2.0, 3.0, 4.0]  # cumulative 1, 3, 6, 10
    got = t.find_prefixsum_idx([0.0, 0.99, 1.0, 2.9, 3.0, 5.99, 6.0, 9.99])
    np.testing.assert_array_equal(got, [0, 0, 1, 1, 2, 2, 3, 3])


def test_prefixsum_search_skips_zero_slots():
    t = SumSegmentTree(3)
    t[np.arange(3)] = [1.0, 0.0, 3.0]
    np.testing.assert_array_equal(t.find_prefixsum_idx([0.5, 1.0, 3.9]), [0, 2, 2])


def test_min_by_hand_and_unused_slots_are_inf():
    t = MinSegmentTree(6)
    assert t.min() == float("inf")
    t[np.array([0, 1, 2, 3])] = [4.0, 2.0, 3.0, 1.0]
    assert t.min() == 1.0
    assert t.min(0, 3) == 2.0
    assert t.min(0, 1) == 4.0
    assert t.min(4, 6) == float("inf")
    t[3] = 7.0
    assert t.min() == 2.0


def test_repeated_slots_last_value_wins():
    t = SumSegmentTree(4)
    t[np.array([2, 0, 2, 2])] = [5.0, 1.0, 6.0, 7.0]
    assert t[2] == 7.0
    assert t.sum() == 8.0


def test_capacity_one():
    t = SumSegmentTree(1)
    t[0] = 2.5
    assert t.sum() == 2.5
    np.testing.assert_array_equal(t.find_prefixsum_idx([0.0, 2.4]), [0, 0])


def test_bad_indices_and_ranges():
    t = SumSegmentTree(4)
    with pytest.raises(IndexError):
        t[4] = 1.0
    with pytest.raises(IndexError):
        t[np.array([-1])] = 1.0
    with pytest.raises(IndexError):
        t.sum(3, 2)
    with pytest.raises(ValueError):
        t.find_prefixsum_idx([-0.1])
    with pytest.raises(ValueError):
        SumSegmentTree(0)


@settings(max_examples=40, deadline=None)
@given(
    cap=st.integers(1, 37),
    data=st.data(),
)
def test_matches_brute_force(cap, data):
    leaves = np.zeros(cap)
    t, m = SumSegmentTree(cap), MinSegmentTree(cap)
    mins = np.full(cap, np.inf)
    for _ in range(data.draw(st.integers(1, 5))):
        idx = np.array(data.draw(st.lists(st.integers(0, cap - 1), min_size=1, max_size=8)))
        val = np.array(data.draw(st.lists(st.floats(0.0, 100.0), min_size=len(idx), max_size=len(idx))))
        t[idx] = val
        m[idx] = val
        for i, v in zip(idx, val):  # sequential semantics: last write wins
            leaves[i] = v
            mins[i] = v
    lo = data.draw(st.integers(0, cap))
    hi = data.draw(st.integers(lo, cap))
    assert t.sum(lo, hi) == pytest.approx(leaves[lo:hi].sum(), rel=1e-12, abs=1e-12)
    assert m.min(lo, hi) == (mins[lo:hi].min() if hi > lo else np.inf)
    total = leaves.sum()
    if total > 0:
        v = np.array(data.draw(st.lists(st.floats(0.0, total, exclude_max=True), min_size=1, max_size=5)))
        got = t.find_prefixsum_idx(v)
        cum = np.cumsum(leaves)
        for vi, gi in zip(v, got):
            # the smallest i with cumsum[i] > v, as a linear scan finds it (up to rounding when v
            # sits on a boundary of the cumulative sums)
            expect = int(np.searchsorted(cum, vi, side="right"))
            assert gi == expect or np.min(np.abs(cum - vi)) <= 1e-9 * total


def test_many_updates_do_not_drift():
    rng = np.random.default_rng(0)
    t = SumSegmentTree(1000)
    leaves = np.zeros(1000)
    for _ in range(200):
        idx = rng.integers(0, 1000, 64)
        val = rng.random(64)
        idx, first = np.unique(idx, return_index=True)
        t[idx] = val[first]
        leaves[idx] = val[first]
    assert t.sum() == pytest.approx(leaves.sum(), rel=1e-12)
    np.testing.assert_array_equal(t.leaves(), leaves)
