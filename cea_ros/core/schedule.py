"""Which episodes are greedy evaluation episodes. Pure; shared by the agent and the trainer nodes."""

from __future__ import annotations


class EvalSchedule:
    """After every ``every`` training steps, the next episode that starts is an evaluation episode
    (no exploration, no learning, logged apart); ``every`` = 0 never evaluates.

    Fed every step once, in order, by (episode, step) — the agent with its observations, the trainer
    with the rewards — both get the same answer without talking to each other.
    """

    def __init__(self, every: int) -> None:
        if every < 0:
            raise ValueError(f"eval_every must be >= 0 (0 = no evaluation), got {every}")
        self.every = every
        self._since = 0
        self._episode: int | None = None
        self._eval = False

    def is_eval(self, episode: int) -> bool:
        """Account one step of ``episode``; True if that episode is an evaluation episode."""
        if episode != self._episode:
            self._episode = episode
            self._eval = self.every > 0 and self._since >= self.every
            if self._eval:
                self._since = 0
        if not self._eval:
            self._since += 1
        return self._eval
