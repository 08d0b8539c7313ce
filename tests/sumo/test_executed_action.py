"""SUMO reports the phase it really showed: a change asked before min green is held, and the
executed action says so (the bridge puts it in the reward message, the agents learn from it)."""

import numpy as np

from sim_bridge.backends import SumoOptions, make_backend


def test_a_change_before_min_green_is_reported_as_held() -> None:
    b = make_backend("sumo", SumoOptions(seconds=100))
    try:
        b.reset(0)
        asked = [0, 1, 1, 2, 3, 0, 0, 0]
        executed = [int(b.step(np.array([float(a)])).executed_action[0]) for a in asked]
    finally:
        b.close()
    # Every switch right after a switch is refused (5 s min green + 2 s yellow > one 5 s decision).
    assert executed == [0, 0, 1, 1, 3, 3, 0, 0]
    assert executed != asked
