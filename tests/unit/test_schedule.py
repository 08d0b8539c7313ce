"""EvalSchedule: evaluation episodes after every N training steps, worked out by hand."""

import pytest

from cea_ros.core.schedule import EvalSchedule


def test_evaluates_the_first_episode_after_every_n_training_steps() -> None:
    s = EvalSchedule(every=5)
    # episodes of 3 steps: 0 (3 steps, since=3), 1 (since=6) -> episode 2 is eval, then 3, 4 train
    # (since 3, 6) -> episode 5 eval.
    flags = [s.is_eval(e) for e in range(6) for _ in range(3)]
    per_episode = flags[::3]
    assert per_episode == [False, False, True, False, False, True]
    assert flags[6:9] == [True, True, True]  # every step of an eval episode says so


def test_zero_never_evaluates_and_negative_is_refused() -> None:
    s = EvalSchedule(0)
    assert not any(s.is_eval(e) for e in range(10) for _ in range(100))
    with pytest.raises(ValueError, match="eval_every"):
        EvalSchedule(-1)
