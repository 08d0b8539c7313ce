"""The bridge's step protocol without ROS: when to step the simulator, what to publish, in which order.

Lockstep (training): ask for the action of step t (publish its observation), wait for it, then
step. Re-send after ``resend_after_s``; after ``fallback_after_s`` apply the backend's fallback
action and mark the step as fallback. Live: decisions happen on a deadline whether or not the agent
answered (``realtime``: at the decision period in wall-clock time). With a
:class:`SplitStepBackend` in lockstep (``overlap_metrics``) steps overlap: the next observation goes
out while the simulator computes the metrics of the step, and its reward follows (:meth:`Stepper._finish_step`).

The :class:`Stepper` is driven by :meth:`Stepper.on_action` and :meth:`Stepper.tick`, reads time
from an injected clock and publishes through a :class:`Port`; the bridge node is that port. Unit
tests drive it with a fake clock (tests/unit/test_stepper.py).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any, Protocol, cast

import numpy as np

from msgs_py.codecs import Action, Observation, ResetRequest, Reward, StepId
from msgs_py.errors import REJECT_KINDS
from node_common.window import RecentWindow
from sim_bridge.backends.base import BackendError, SimBackend, SplitStepBackend, StepResult
from sim_bridge.config import BridgeConfig


class Port(Protocol):
    """Where the stepper's output goes (the bridge node publishes it)."""

    def ask(self, obs: Observation) -> None:
        """Publish the observation whose action is now awaited (kept for re-sends)."""
        ...

    def closing(self, obs: Observation) -> None:
        """Publish an episode's closing observation (``final``; no action answers it)."""
        ...

    def reward(self, rew: Reward) -> None:
        """Publish the reward of a step (kept for re-sends) and the clock."""
        ...

    def resend(self) -> None:
        """Publish the last asked observation again, and the last reward before it."""
        ...

    def done(self) -> None:
        """The run reached its limits: publish the stats now."""
        ...

    def log(self, level: str, msg: str, throttle: str = "") -> None:
        """Log ``msg`` at ``level`` (info, warning, error); with a ``throttle`` key, at most once a
        second per key."""
        ...


class EpisodeFlow:
    """What the single-entity :class:`Stepper` and the network stepper share: when the run starts,
    how episodes are seeded, how the simulator is reset (three tries), the late-watchdog rule."""

    def __init__(
        self,
        cfg: BridgeConfig,
        log: Callable[..., None],
        present: Callable[[], bool],
        now: Callable[[], float],
        absent: str,
    ) -> None:
        self.cfg = cfg
        self._log = log
        self._present = present
        self._now = now
        self._absent = absent  # what the start-anyway warning says is missing
        self.sim_faults = 0
        self.finished = False
        self.started = False
        self.stopped = False  # shut down before its limits (the stats say so)
        self.halted = False  # halt(): no more steps, whatever arrives
        self._episode = cfg.start_episode - 1
        self._created_at = now()
        self._ticked_at = self._created_at  # the watchdog's last run
        self._t_first = 0.0  # first episode started
        self._t_last = 0.0  # last step applied
        self._expected: StepId | None = None  # the step whose action(s) we wait for
        self._previous: StepId | None = None  # the last step applied

    @property
    def decision_period_s(self) -> float:
        """Simulated seconds per decision."""
        raise NotImplementedError

    @property
    def tick_s(self) -> float:
        """Period at which :meth:`tick` should be called."""
        if self.cfg.mode == "live" and self.cfg.realtime:
            return self.decision_period_s
        return min(self.cfg.resend_after_s, self.cfg.live_deadline_s, 0.05) / 2

    @property
    def expected(self) -> StepId | None:
        """The step whose action is awaited now (None: none is)."""
        return None if self.finished else self._expected

    @property
    def previous(self) -> StepId | None:
        """The last step applied."""
        return self._previous

    def _reset_refusal(self, req: ResetRequest) -> tuple[str, str] | None:
        """Why a reset request is dropped (kind, reason), or None when it is taken: ``ahead`` where
        this bridge begins its episodes by itself or the request is newer than the newest episode
        begun, ``stale`` where another request overtook it."""
        if self.cfg.episode_start != "request":
            return "ahead", "this bridge begins its episodes by itself (episode_start auto)"
        newest = self._episode if self.started else None
        if req.after_episode is not None and req.after_episode != newest:
            kind = "stale" if newest is not None and req.after_episode < newest else "ahead"
            return kind, f"a reset after episode {req.after_episode}; the newest begun is {newest}"
        return None

    def tick(self) -> None:
        """The watchdog."""
        raise NotImplementedError

    def _begin_episode(self, seed: int | None = None) -> None:
        raise NotImplementedError

    def tick_if_late(self) -> None:
        """Run the watchdog if its timer is late (the node calls this after a dropped action of a
        flood, which can hold an executor's timer events back for good: measured with rclpy's
        EventsExecutor, whose queue is first in, first out). Not in live realtime mode, where a
        tick is a decision."""
        if not (self.cfg.mode == "live" and self.cfg.realtime) and self._now() - self._ticked_at >= 2 * self.tick_s:
            self.tick()

    def halt(self) -> None:
        """Take no more steps (before a shutdown): actions and ticks still queued are ignored."""
        self.halted = True

    def episode_seed(self, episode: int) -> int:
        """The reset seed of episode id ``episode`` (from 1): seed + id, or seed when fixed."""
        return self.cfg.seed if self.cfg.episode_seeds == "fixed" else self.cfg.seed + episode

    def _maybe_start(self) -> None:
        if self.cfg.episode_start == "request":
            return  # the first reset request starts the run
        waited = self._now() - self._created_at
        present = self._present()
        if not present and waited < self.cfg.wait_for_agent_s:
            return
        if not present:
            self._log("warning", f"{self._absent} after {waited:.1f} s; starting anyway")
        self.started = True
        self._t_first = self._now()
        self._begin_episode()

    def _reset(self, reset: Callable[[int], Any], seed: int | None) -> Any:
        """``reset(seed)`` for the next episode (None: its seed by :meth:`episode_seed`), tried three
        times (each fault counted and logged); None, and the run finished, when all three failed."""
        for attempt in range(3):
            try:
                return reset(self.episode_seed(self._episode + 1) if seed is None else seed)
            except BackendError as exc:
                self.sim_faults += 1
                self._log("error", f"simulator reset failed (attempt {attempt + 1}/3): {exc}")
        self._log("error", "simulator could not be reset three times; the bridge stops")
        self.finished = True
        return None


class Stepper(EpisodeFlow):
    """Owns the episode flow of one simulator; nothing else steps it. Counters are public."""

    def __init__(
        self,
        backend: SimBackend,
        cfg: BridgeConfig,
        port: Port,
        agent_present: Callable[[], bool],
        now: Callable[[], float] = time.monotonic,
        absent: str = "no agent",
    ) -> None:
        super().__init__(cfg, port.log, agent_present, now, absent)
        self.backend = backend
        self.spec = backend.spec
        self._port = port

        self.total_steps = 0
        self.episodes = 0
        self.resends = 0
        self.timeouts = 0
        self.fallbacks = 0
        self.clipped = 0
        self.infeasible = 0  # actions the spec's action_mask marked infeasible (the simulator holds)
        self.resets = 0  # reset requests taken (episode_start request)
        self.abandoned = 0  # episodes a reset request ended before their end
        self.drops: dict[str, int] = {k: 0 for k in REJECT_KINDS}
        self.reset_drops: dict[str, int] = {k: 0 for k in REJECT_KINDS}
        self.last_return: float | None = None
        self.clock_s = 0.0  # simulated seconds over the whole run (the /clock topic)

        self._return = 0.0
        self._split = cfg.overlap_metrics and cfg.mode == "lockstep" and isinstance(backend, SplitStepBackend)
        self._unfinished: Reward | None = None  # split step: its reward is published by _finish_step
        self._unfinished_at = 0.0
        self._unfinished_obs_sent = False
        self._last_obs = np.zeros(self.spec.obs_size)
        self._asked_at = 0.0
        self._sent_at = 0.0
        self._action_wait_ms = RecentWindow(1000)  # lockstep: observation asked -> its action taken
        self._pending_live: Action | None = None

    @property
    def decision_period_s(self) -> float:
        """Simulated seconds per decision (the spec's)."""
        return self.spec.decision_period_s

    # ------------------------------------------------------------ inputs

    def on_action(self, act: Action) -> None:
        """An action that decoded against :attr:`expected` (the caller checked its id)."""
        if self.halted or self.expected is None:
            return
        self.clipped += int(act.clipped)
        if self.spec.action_mask and self._last_obs[self.spec.action_mask[int(act.values[0])]] < 0.5:
            self.infeasible += 1  # taken as sent: the simulator holds the phase, as it always did
            self._port.log(
                "warning",
                f"action {int(act.values[0])} for {self._expected} is infeasible "
                "(the spec's action_mask): the simulator holds",
                throttle="infeasible",
            )
        if self.cfg.mode == "live" and self.cfg.realtime:
            self._pending_live = act  # applied at the decision tick; the newest wins
            return
        self._action_wait_ms.add((self._now() - self._asked_at) * 1e3)
        self._apply(act.values, fallback=False)

    def on_reset(self, req: ResetRequest) -> None:
        """A reset request (``episode_start`` request): end the episode in progress (its closing
        observation goes out, marked final) and begin the next with ``req.seed``. Dropped as
        ``stale`` when ``req.after_episode`` is older than the newest episode begun (a request
        overtaken by another's), as ``ahead`` when newer or when this bridge begins its episodes
        by itself."""
        if self.halted or self.finished:
            return
        refusal = self._reset_refusal(req)
        if refusal is not None:
            self.drop_reset(*refusal)
            return
        if not self.started:
            self.started = True
            self._t_first = self._now()
        self._finish_step()  # a split step's pending reward goes out first
        if self._expected is not None:  # the episode in progress ends here
            sid, self._expected = self._expected, None
            self.abandoned += 1
            self._return = 0.0
            self._port.closing(Observation(sid.episode, sid.step, self.backend.sim_time(), True, self._last_obs))
        self.resets += 1
        self._begin_episode(req.seed)

    def drop_reset(self, kind: str, reason: str) -> None:
        """Count and log a reset request that was not taken."""
        self.reset_drops[kind] += 1
        self._port.log("warning", f"dropped reset ({kind}): {reason}", throttle="drop-reset")

    def drop(self, kind: str, reason: str) -> None:
        """Count and log an action message that was not taken (``kind``: one of REJECT_KINDS)."""
        self.drops[kind] += 1
        self._port.log("warning", f"dropped action ({kind}): {reason}", throttle="drop")

    def tick(self) -> None:
        """The watchdog: start when the agent is there, re-send, fall back, decide on deadlines."""
        self._ticked_at = self._now()
        if self.finished or self.halted:
            return
        if self._unfinished is not None and self._now() - self._unfinished_at >= self.tick_s:
            self._finish_step()  # no action came soon: publish the reward now (an agent may wait for it)
        if not self.started:
            self._maybe_start()
            return
        if self._expected is None:
            return
        now = self._now()
        if self.cfg.mode == "live":
            if self.cfg.realtime:
                act = self._pending_live
                self._apply(act.values if act else self.backend.fallback_action(), fallback=act is None)
            elif now - self._asked_at >= self.cfg.live_deadline_s:
                self.timeouts += 1
                self._apply(self.backend.fallback_action(), fallback=True)
            return
        if now - self._asked_at >= self.cfg.fallback_after_s:
            self._port.log(
                "warning", f"no action for {self._expected} after {self.cfg.fallback_after_s} s; applying the fallback"
            )
            self._apply(self.backend.fallback_action(), fallback=True)
        elif now - self._sent_at >= self.cfg.resend_after_s:
            self.timeouts += 1
            self.resends += 1
            self._sent_at = now
            self._port.resend()

    def finish_pending(self) -> None:
        """Publish the reward of the last step if it is still pending (before a shutdown)."""
        self._finish_step()

    def stats(self) -> dict[str, float | int | str]:
        """Current counters (the content of the stats topic)."""
        state = "finished" if self.finished else "stopped" if self.stopped else None
        d: dict[str, float | int | str] = {
            "state": state
            or (
                "running"
                if self.started
                else "waiting_for_reset"
                if self.cfg.episode_start == "request"
                else "waiting_for_agent"
            ),
            "steps": self.total_steps,
            "episodes": self.episodes,
            "last_return": "" if self.last_return is None else round(self.last_return, 6),
            "resends": self.resends,
            "timeouts": self.timeouts,
            "fallbacks": self.fallbacks,
            "clipped": self.clipped,
            "infeasible": self.infeasible,
            "sim_faults": self.sim_faults,
            "resets": self.resets,
            "abandoned": self.abandoned,
            "run_s": round(max(self._t_last - self._t_first, 0.0), 6),
            "action_wait_ms_p50": round(self._action_wait_ms.quantile(0.5), 4),
            "action_wait_ms_p99": round(self._action_wait_ms.quantile(0.99), 4),
        }
        d.update({f"dropped_{k}": v for k, v in self.drops.items()})
        d.update({f"dropped_reset_{k}": v for k, v in self.reset_drops.items() if v})
        overrides: dict[str, int] = getattr(self.backend, "safety_overrides", {})
        d.update({f"safety_{k}": v for k, v in overrides.items()})
        return d

    # ------------------------------------------------------------ episode flow

    def _begin_episode(self, seed: int | None = None) -> None:
        first = self._reset(self.backend.reset, seed)
        if first is None:
            return
        self._episode += 1
        self._last_obs = np.asarray(first, dtype=np.float64)
        self._ask(Observation(self._episode, 0, self.backend.sim_time(), False, self._last_obs))

    def _ask(self, obs: Observation) -> None:
        self._expected = obs.id
        self._pending_live = None
        self._asked_at = self._sent_at = self._now()
        self._port.ask(obs)

    def _apply(self, action: np.ndarray, fallback: bool) -> None:
        """Step the simulator with ``action``; publish the reward and the next observation (in the
        overlapped order for a split backend: the reward of the step before, then the observation)."""
        assert self._expected is not None
        sid = self._expected
        self._expected = None
        split = self._split
        if not split:
            self._finish_step()
        info = ""
        try:
            if split:
                sb = cast(SplitStepBackend, self.backend)
                sb.start_step(action)
                if self._unfinished is not None and not self._finish_step():
                    return  # the simulator failed finishing the step before: this action is void
                res = sb.step_result()
            else:
                res = self.backend.step(action)
        except BackendError as exc:
            if self._unfinished is not None:  # start_step failed: the step before is lost too
                self._port.log("error", f"simulator fault at {sid}: {exc}")
                self._finish_step()
                return
            split = False
            self.sim_faults += 1
            info = str(exc)
            self._port.log("error", f"simulator fault at {sid}: {exc}; episode ends as truncated, restarting")
            res = StepResult(self._last_obs, 0.0, False, True, {}, info=info)
        self.total_steps += 1
        self._t_last = self._now()
        self.fallbacks += int(fallback)
        self._previous = sid
        self.clock_s += self.spec.decision_period_s
        self._last_obs = np.asarray(res.observation, dtype=np.float64)
        if res.info and not info:
            self._port.log("warning", f"episode {sid.episode} truncated: {res.info}")
        executed = action if res.executed_action is None else res.executed_action
        rew = Reward(
            sid.episode,
            sid.step,
            float(res.reward),
            bool(res.terminated),
            bool(res.truncated),
            fallback,
            self.backend.sim_time(),
            np.asarray(executed, dtype=np.float64),
            dict(res.metrics),
        )
        self._return += rew.reward
        if split:
            self._unfinished, self._unfinished_at, self._unfinished_obs_sent = rew, self._now(), False
            if not rew.done and not self._limit_reached():
                self._ask(Observation(sid.episode, sid.step + 1, rew.sim_time, False, self._last_obs))
                self._unfinished_obs_sent = True
                return
            if not self._finish_step():
                return  # it ended the episode (and began the next, or finished the run)
        else:
            self._publish_reward(rew)
        self._after_step(rew)

    def _limit_reached(self) -> bool:
        return bool(
            (self.cfg.max_steps and self.total_steps >= self.cfg.max_steps)
            or (self.cfg.max_episodes and self.episodes >= self.cfg.max_episodes)
        )

    def _after_step(self, rew: Reward, final_obs: bool = True) -> None:
        """Episode and run bookkeeping once the reward of a step is out; then the next observation
        (``final_obs``: the episode's closing observation, unless one was already sent)."""
        if rew.done:
            self.episodes += 1
            if final_obs:
                self._port.closing(Observation(rew.episode, rew.step + 1, rew.sim_time, True, self._last_obs))
        if self._limit_reached():
            self.finished = True
            self._port.done()
            self._port.log("info", f"done: {self.total_steps} steps, {self.episodes} episodes")
            return
        if rew.done:
            if self.cfg.episode_start == "auto":
                self._begin_episode()
        else:
            self._ask(Observation(rew.episode, rew.step + 1, rew.sim_time, False, self._last_obs))

    def _finish_step(self) -> bool:
        """Publish the pending reward of a split step (no-op without one); True when it went as
        planned, False when the simulator failed finishing it: the reward then goes out truncated,
        the episode ends here (an observation already sent for it is void: its action is stale)
        and the next episode begins (or the run finishes)."""
        rew, self._unfinished = self._unfinished, None
        if rew is None:
            return True
        try:
            metrics = cast(SplitStepBackend, self.backend).finish_step()
        except BackendError as exc:
            self.sim_faults += 1
            self._port.log("error", f"simulator fault after {rew.id}: {exc}; episode ends as truncated, restarting")
            rew = replace(rew, truncated=True, metrics={})
            void = self._unfinished_obs_sent  # its next observation went out already
            self._expected = None
            self._publish_reward(rew)
            self._after_step(rew, final_obs=not void)
            return False
        self._publish_reward(replace(rew, metrics=metrics))
        return True

    def _publish_reward(self, rew: Reward) -> None:
        self._port.reward(rew)
        if rew.done:
            self.last_return, self._return = self._return, 0.0
