"""The agent's pairing of messages into transitions, and which observations it acts on, without ROS.

Observation s_t, reward r_t (which carries the executed action) and observation s_{t+1} of one
(episode, step) arrive on two topics in any order; a transition is complete when all three are
here. Duplicates are recognised, steps older than a window are forgotten, and a step the bridge
applied the fallback to is skipped unless asked otherwise. Tested in tests/unit/test_pairing.py.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from cea_ros.core.agent import Transition
from cea_ros.core.schedule import EvalSchedule
from msgs_py.codecs import Observation, Reward, StepId

PAIRING_WINDOW = 64
"""How many recent steps are kept while the other half of a transition is awaited."""


class TransitionAssembler:
    """Completes transitions from observations and rewards, each given once as it arrives."""

    def __init__(self, learn_from_fallback: bool = False, window: int = PAIRING_WINDOW) -> None:
        self.learn_from_fallback = learn_from_fallback
        self.window = window
        self.skipped_fallback = 0  # complete steps not returned: the bridge applied its fallback
        self._obs: dict[StepId, np.ndarray] = {}
        self._rewards: dict[StepId, Reward] = {}

    def observation(self, obs: Observation) -> list[Transition]:
        """Add ``s_t``; returns the transitions it completed: step t-1's (the usual case) and
        step t's (when ``s_t`` came after ``s_{t+1}``)."""
        self._obs[obs.id] = obs.values
        done = [self._pair(StepId(obs.episode, obs.step - 1)), self._pair(obs.id)]
        return [tr for tr in done if tr is not None]

    def reward(self, rew: Reward, latest: StepId | None) -> tuple[str, Transition | None]:
        """Add ``r_t`` (``latest``: the newest observation seen). Returns ``(drop, transition)``:
        ``drop`` is ``duplicate`` or ``stale`` (then nothing was added) or empty."""
        if rew.id in self._rewards:
            return "duplicate", None
        if latest is not None and rew.id.episode < latest.episode - 1:
            return "stale", None
        self._rewards[rew.id] = rew
        return "", self._pair(rew.id)

    @property
    def pending(self) -> int:
        """Observations and rewards held."""
        return len(self._obs) + len(self._rewards)

    def _pair(self, sid: StepId) -> Transition | None:
        nxt = StepId(sid.episode, sid.step + 1)
        if sid.step < 0 or sid not in self._obs or sid not in self._rewards or nxt not in self._obs:
            return None
        rew = self._rewards[sid]  # kept (a marker) so that a re-sent copy is recognised
        obs = self._obs.pop(sid)
        tr = None
        if rew.fallback and not self.learn_from_fallback:
            self.skipped_fallback += 1
        else:
            tr = Transition(obs, rew.action, rew.reward, self._obs[nxt], rew.terminated, rew.truncated)
        if rew.done:
            self._obs.pop(nxt, None)
        self._forget_before(sid)
        return tr

    def _forget_before(self, sid: StepId) -> None:
        def old(i: StepId) -> bool:
            return i.episode < sid.episode or i.step < sid.step - self.window

        for d in (self._obs, self._rewards):
            for k in [k for k in d if old(k)]:
                del d[k]


class ObservationGate:
    """Which observations the agent acts on: the newest only (older ones are stale, a repeat of the
    newest a duplicate), a re-sent copy of the one it answered is answered again, and the
    evaluation episodes (greedy, not learned from) are marked by the same schedule the trainer runs."""

    def __init__(self, eval_every: int = 0) -> None:
        self.latest: StepId | None = None  # newest observation seen
        self.answered: StepId | None = None  # the observation the last action answered
        self._eval = EvalSchedule(eval_every)
        self._eval_episodes: deque[int] = deque(maxlen=8)  # recent evaluation episodes

    def classify(self, obs: Observation) -> tuple[str, bool]:
        """``(kind, evaluating)``: kind ``act`` (the newest: act on it unless final, learn from it),
        ``resend`` (answer again), ``stale`` or ``duplicate`` (drop); ``evaluating``: it belongs to
        an evaluation episode."""
        if self.answered is not None and obs.id == self.answered:
            return "resend", False
        if self.latest is not None and obs.id <= self.latest:
            return ("stale" if obs.id < self.latest else "duplicate"), False
        self.latest = obs.id
        evaluating = False
        if not obs.final:
            evaluating = self._eval.is_eval(obs.episode)
            if evaluating and (not self._eval_episodes or self._eval_episodes[-1] != obs.episode):
                self._eval_episodes.append(obs.episode)
        return "act", evaluating or obs.episode in self._eval_episodes

    def is_eval_episode(self, episode: int) -> bool:
        """``episode`` is one of the recent evaluation episodes."""
        return episode in self._eval_episodes
