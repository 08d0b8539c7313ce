"""The agent's (episode, step) pairing of observations and rewards into transitions, without ROS."""

from __future__ import annotations

import itertools

import numpy as np

from cea_ros.pairing import TransitionAssembler
from msgs_py.codecs import Observation, Reward, StepId


def obs(e: int, t: int, final: bool = False) -> Observation:
    return Observation(e, t, float(t), final, np.array([float(e), float(t)]))


def rew(e: int, t: int, done: bool = False, fallback: bool = False) -> Reward:
    return Reward(e, t, 10.0 * e + t, False, done, fallback, float(t), np.array([float(t % 3)]), {})


def test_every_arrival_order_gives_the_same_transition() -> None:
    parts = [("o", 0), ("o", 1), ("r", 0)]
    for order in itertools.permutations(parts):
        p = TransitionAssembler()
        out = []
        for kind, t in order:
            if kind == "o":
                got = p.observation(obs(0, t))
                assert len(got) <= 1
                out.append(got[0] if got else None)
            else:
                drop, tr = p.reward(rew(0, t), None)
                assert drop == ""
                out.append(tr)
        done = [tr for tr in out if tr is not None]
        assert len(done) == 1 and out[-1] is done[0], order  # completed by the last part
        tr = done[0]
        assert list(tr.obs) == [0.0, 0.0] and list(tr.next_obs) == [0.0, 1.0]
        assert tr.reward == 0.0 and int(tr.action[0]) == 0 and not tr.terminated and not tr.truncated


def test_an_episode_end_duplicates_stale_and_fallbacks() -> None:
    p = TransitionAssembler()
    p.observation(obs(0, 0))
    assert p.reward(rew(0, 0), StepId(0, 0)) == ("", None)
    assert p.reward(rew(0, 0), StepId(0, 0)) == ("duplicate", None)
    (tr,) = p.observation(obs(0, 1))
    assert tr.reward == 0.0
    assert p.reward(rew(0, 0), StepId(0, 1)) == ("duplicate", None)  # a re-sent copy after pairing
    p.reward(rew(0, 1, done=True, fallback=True), StepId(0, 1))
    assert p.observation(obs(0, 2, final=True)) == [] and p.skipped_fallback == 1
    assert p.reward(rew(0, 5), StepId(2, 0)) == ("stale", None)  # two episodes behind
    p2 = TransitionAssembler(learn_from_fallback=True)
    p2.observation(obs(1, 0))
    p2.reward(rew(1, 0, done=True, fallback=True), None)
    (tr,) = p2.observation(obs(1, 1, final=True))
    assert tr.truncated and p2.skipped_fallback == 0
    assert p2.pending == 1  # the reward marker; the final observation is gone with the episode


def test_old_steps_are_forgotten_beyond_the_window() -> None:
    p = TransitionAssembler(window=4)
    p.observation(obs(0, 0))  # its reward never comes
    p.observation(obs(0, 1))
    done = 0
    for t in range(1, 20):
        p.reward(rew(0, t), None)
        done += len(p.observation(obs(0, t + 1)))
        assert (StepId(0, 0) in p._obs) == (t <= 4), t  # kept while within the window of 4 steps
    assert done == 19
    p.observation(obs(1, 0))
    p.reward(rew(1, 0), None)
    assert len(p.observation(obs(1, 1))) == 1
    assert all(k.episode == 1 for k in p._obs) and all(k.episode == 1 for k in p._rewards)


def test_the_gate_acts_on_the_newest_answers_a_resend_and_marks_evaluation() -> None:
    from cea_ros.pairing import ObservationGate

    g = ObservationGate()
    assert g.classify(obs(0, 0)) == ("act", False)
    g.answered = StepId(0, 0)
    assert g.classify(obs(0, 0)) == ("resend", False)  # the bridge re-sent: answer again
    assert g.classify(obs(0, 1)) == ("act", False)
    assert g.classify(obs(0, 1)) == ("duplicate", False)  # not answered yet, seen: drop
    assert g.classify(obs(0, 0)) == ("resend", False)
    g.answered = StepId(0, 1)
    assert g.classify(obs(0, 0)) == ("stale", False)
    g = ObservationGate(eval_every=3)  # after 3 training steps the next episode evaluates
    kinds = [g.classify(obs(0, t)) for t in range(3)] + [g.classify(obs(0, 3, final=True))]
    assert all(k == ("act", False) for k in kinds)
    assert g.classify(obs(1, 0)) == ("act", True) and g.classify(obs(1, 1, final=True)) == ("act", True)
    assert g.is_eval_episode(1) and not g.is_eval_episode(0)
    assert g.classify(obs(2, 0)) == ("act", False)
