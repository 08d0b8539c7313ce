"""When the trainer asks the agent for a checkpoint: one state machine, clock-injected, no ROS.

Periodic checkpoints every ``every`` recorded steps; one at most in flight; a final one once the
bridge says it finished and every step it reported has been recorded (or once no new step has been
recorded for ``final_wait_s``: the stats and the last rewards travel on different topics, and a
trainer that lags behind a flood is still catching up while its count moves). A final checkpoint asked for while
another is in flight is queued behind it. A checkpoint not delivered within ``timeout_s`` is given
up. Tested with a fake clock in tests/unit/test_checkpoint_schedule.py.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from enum import Enum


class State(Enum):
    """Where the scheduler stands."""

    IDLE = "idle"
    """No checkpoint in flight."""
    IN_FLIGHT = "in_flight"
    """A periodic checkpoint was asked for."""
    IN_FLIGHT_FINAL_QUEUED = "in_flight_final_queued"
    """A periodic checkpoint is in flight and the final one waits behind it."""
    IN_FLIGHT_FINAL = "in_flight_final"
    """The final checkpoint was asked for."""
    DONE = "done"
    """The final checkpoint is written, or could not be: the trainer may stop."""


class CheckpointScheduler:
    """Decides when to ask for checkpoints; the trainer node does the asking and the writing."""

    def __init__(
        self,
        every: int,
        timeout_s: float,
        final_wait_s: float,
        start_steps: int = 0,
        now: Callable[[], float] = time.monotonic,
    ) -> None:
        self.every = every
        self.timeout_s = timeout_s
        self.final_wait_s = final_wait_s
        self.state = State.IDLE
        self._now = now
        self._next = start_steps - start_steps % every + every if every else 0
        self._asked_at = 0.0
        self.final_asked = False
        """The final checkpoint was asked for: what the trainer records after it is not in it."""
        self._final_due: int | None = None  # the bridge's step count when it said it is done
        self._final_due_at = 0.0  # when the bridge said so, or the recorded count last moved since
        self._final_seen = 0  # the recorded count at that moment
        self._bridge_done = False

    @property
    def in_flight(self) -> bool:
        """A checkpoint was asked for and is neither written nor given up."""
        return self.state in (State.IN_FLIGHT, State.IN_FLIGHT_FINAL, State.IN_FLIGHT_FINAL_QUEUED)

    @property
    def done(self) -> bool:
        """The final checkpoint is settled."""
        return self.state is State.DONE

    def periodic_due(self, steps: int) -> bool:
        """``steps`` were recorded: True when a periodic checkpoint is due now."""
        if not self._next or steps < self._next:
            return False
        while self._next <= steps:
            self._next += self.every
        return True

    def want(self, final: bool) -> bool:
        """A checkpoint is wanted: True = ask the agent now (then call :meth:`asked` or
        :meth:`unavailable`); False = one is in flight (a final one is then queued behind it)."""
        if self.in_flight:
            if final and self.state is State.IN_FLIGHT:
                self.state = State.IN_FLIGHT_FINAL_QUEUED
            return False
        return True

    def asked(self, final: bool) -> None:
        """The agent was asked."""
        self.state = State.IN_FLIGHT_FINAL if final else State.IN_FLIGHT
        self.final_asked = self.final_asked or final
        self._asked_at = self._now()

    def unavailable(self, final: bool) -> None:
        """No agent to ask: a final checkpoint is then given up."""
        if final:
            self.state = State.DONE

    def settled(self) -> bool:
        """The checkpoint in flight is written or given up. True = ask for the queued final one now."""
        queued = self.state is State.IN_FLIGHT_FINAL_QUEUED
        self.state = State.DONE if self.state is State.IN_FLIGHT_FINAL else State.IDLE
        return queued

    def timed_out(self) -> bool:
        """The checkpoint in flight has not come within ``timeout_s``."""
        return self.in_flight and self._now() - self._asked_at > self.timeout_s

    def bridge_finished(self, reported_steps: int) -> None:
        """The bridge reported it finished (or stopped) after ``reported_steps``; only the first
        report counts."""
        if not self._bridge_done:
            self._bridge_done = True
            self._final_due, self._final_due_at = reported_steps, self._now()

    def final_ready(self, recorded_steps: int) -> bool:
        """True once (after :meth:`bridge_finished`): every reported step is recorded, or no new
        step was recorded for ``final_wait_s``. The final checkpoint is then to be asked for."""
        if self._final_due is None:
            return False
        if recorded_steps > self._final_seen:
            self._final_seen, self._final_due_at = recorded_steps, self._now()
        if recorded_steps < self._final_due and self._now() - self._final_due_at < self.final_wait_s:
            return False
        self._final_due = None
        return True

    def finish(self) -> None:
        """The run ends without a final checkpoint (none is configured)."""
        self.state = State.DONE
