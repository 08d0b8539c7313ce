"""The step protocol of a network bridge without ROS: many entities (a net's signals), one simulator.

Every entity has its own namespace, spec and topics, exactly as a single entity's bridge; the step
ids are shared (all entities decide step t of episode e together). Lockstep: the simulator steps
once every entity's action for the step has arrived. An entity whose action does not come is
re-sent its observation after ``resend_after_s`` and falls back alone after ``fallback_after_s``
(the step goes on with its fallback action, counted for that entity). Live: the step happens at
the deadline with the actions there; the missing ones fall back. A reset request on any entity's
topic (``episode_start`` request) resets the whole network.

The :class:`NetworkStepper` is driven by :meth:`NetworkStepper.on_action` and
:meth:`NetworkStepper.tick` with an injected clock and publishes through a :class:`NetworkPort`;
the bridge node is that port (tests/unit/test_network_stepper.py drives it with a fake clock).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from msgs_py.codecs import Action, Observation, ResetRequest, Reward, StepId
from msgs_py.errors import REJECT_KINDS
from msgs_py.spec import EnvSpec
from node_common.window import RecentWindow
from sim_bridge.backends.base import BackendError, NetworkBackend, StepResult
from sim_bridge.config import BridgeConfig
from sim_bridge.stepper import EpisodeFlow


class NetworkPort(Protocol):
    """Where a network stepper's output goes, per entity (the bridge node publishes it)."""

    def ask(self, ns: str, obs: Observation) -> None:
        """Publish entity ``ns``'s observation whose action is now awaited (kept for re-sends)."""
        ...

    def closing(self, ns: str, obs: Observation) -> None:
        """Publish entity ``ns``'s closing observation of an episode."""
        ...

    def reward(self, ns: str, rew: Reward) -> None:
        """Publish entity ``ns``'s reward of a step (kept for re-sends)."""
        ...

    def resend(self, ns: str) -> None:
        """Publish entity ``ns``'s last asked observation again, and its last reward."""
        ...

    def done(self) -> None:
        """The run reached its limits: publish the stats now."""
        ...

    def log(self, level: str, msg: str, throttle: str = "") -> None:
        """Log ``msg`` at ``level``; with a ``throttle`` key at most once a second per key."""
        ...


@dataclass
class EntityCounts:
    """One entity's counters (its stats topic shows them beside the network's)."""

    fallbacks: int = 0
    timeouts: int = 0
    resends: int = 0
    clipped: int = 0
    infeasible: int = 0
    drops: dict[str, int] = field(default_factory=lambda: {k: 0 for k in REJECT_KINDS})
    reset_drops: dict[str, int] = field(default_factory=lambda: {k: 0 for k in REJECT_KINDS})
    last_return: float | None = None
    action_wait_ms: RecentWindow = field(default_factory=lambda: RecentWindow(1000))


class NetworkStepper(EpisodeFlow):
    """Owns the episode flow of a network simulator (see the module docstring). Counters are public."""

    def __init__(
        self,
        backend: NetworkBackend,
        cfg: BridgeConfig,
        port: NetworkPort,
        agents_present: Callable[[], bool],
        now: Callable[[], float] = time.monotonic,
        absent: str = "no agents",
    ) -> None:
        super().__init__(cfg, port.log, agents_present, now, absent)
        self.backend = backend
        self.specs: dict[str, EnvSpec] = dict(backend.specs)
        self.namespaces = list(self.specs)
        self._port = port
        self.counts = {ns: EntityCounts() for ns in self.namespaces}
        self.total_steps = 0
        self.episodes = 0
        self.resets = 0
        self.abandoned = 0
        self.clock_s = 0.0
        self._actions: dict[str, Action] = {}
        self._last_obs = {ns: np.zeros(s.obs_size) for ns, s in self.specs.items()}
        self._returns = {ns: 0.0 for ns in self.namespaces}
        self._asked_at = self._sent_at = 0.0

    @property
    def decision_period_s(self) -> float:
        """Simulated seconds per decision (the shortest of the entities')."""
        return min(s.decision_period_s for s in self.specs.values())

    def waiting_for(self) -> list[str]:
        """The entities whose action for :attr:`expected` has not arrived."""
        return [ns for ns in self.namespaces if ns not in self._actions] if self._expected is not None else []

    # ------------------------------------------------------------ inputs

    def on_action(self, ns: str, act: Action) -> None:
        """Entity ``ns``'s action, decoded against :attr:`expected` (the caller checked its id)."""
        if self.halted or self.expected is None:
            return
        c, spec = self.counts[ns], self.specs[ns]
        if ns in self._actions and not (self.cfg.mode == "live" and self.cfg.realtime):
            self.drop(ns, "duplicate", f"action for {self._expected} was already taken")
            return
        c.clipped += int(act.clipped)
        if spec.action_mask and self._last_obs[ns][spec.action_mask[int(act.values[0])]] < 0.5:
            c.infeasible += 1
            self._port.log(
                "warning",
                f"{ns}: action {int(act.values[0])} for {self._expected} is infeasible (the spec's "
                "action_mask): the simulator holds",
                throttle=f"infeasible:{ns}",
            )
        self._actions[ns] = act  # live realtime: the newest wins until the tick
        if self.cfg.mode == "live" and self.cfg.realtime:
            return
        c.action_wait_ms.add((self._now() - self._asked_at) * 1e3)
        if self.cfg.mode == "lockstep" and len(self._actions) == len(self.namespaces):
            self._apply()

    def on_reset(self, ns: str, req: ResetRequest) -> None:
        """A reset request on entity ``ns``'s topic: the whole network's episode ends (each
        entity's closing observation goes out) and the next begins with ``req.seed``; dropped
        (counted for ``ns``) as the single-entity bridge drops one (``Stepper.on_reset``)."""
        if self.halted or self.finished:
            return
        refusal = self._reset_refusal(req)
        if refusal is not None:
            self.drop_reset(ns, *refusal)
            return
        if not self.started:
            self.started = True
            self._t_first = self._now()
        if self._expected is not None:
            sid, self._expected = self._expected, None
            self.abandoned += 1
            for other in self.namespaces:
                self._returns[other] = 0.0
                self._port.closing(
                    other, Observation(sid.episode, sid.step, self.backend.sim_time(), True, self._last_obs[other])
                )
        self.resets += 1
        self._begin_episode(req.seed)

    def drop(self, ns: str, kind: str, reason: str) -> None:
        """Count and log an action message of entity ``ns`` that was not taken."""
        self.counts[ns].drops[kind] += 1
        self._port.log("warning", f"{ns}: dropped action ({kind}): {reason}", throttle=f"drop:{ns}")

    def drop_reset(self, ns: str, kind: str, reason: str) -> None:
        """Count and log a reset request on entity ``ns``'s topic that was not taken."""
        self.counts[ns].reset_drops[kind] += 1
        self._port.log("warning", f"{ns}: dropped reset ({kind}): {reason}", throttle=f"drop-reset:{ns}")

    def tick(self) -> None:
        """The watchdog: start when the agents are there, re-send, fall back, decide on deadlines."""
        self._ticked_at = now = self._now()
        if self.finished or self.halted:
            return
        if not self.started:
            self._maybe_start()
            return
        if self._expected is None:
            return
        if self.cfg.mode == "live":
            if self.cfg.realtime or now - self._asked_at >= self.cfg.live_deadline_s:
                for ns in self.waiting_for():
                    self.counts[ns].timeouts += int(not self.cfg.realtime)
                self._apply()
            return
        if now - self._asked_at >= self.cfg.fallback_after_s:
            late = self.waiting_for()
            self._port.log(
                "warning",
                f"no action for {self._expected} from {', '.join(late)} after {self.cfg.fallback_after_s} s; "
                "they fall back",
            )
            self._apply()
        elif now - self._sent_at >= self.cfg.resend_after_s:
            self._sent_at = now
            for ns in self.waiting_for():
                self.counts[ns].timeouts += 1
                self.counts[ns].resends += 1
                self._port.resend(ns)

    def stats(self, ns: str) -> dict[str, float | int | str]:
        """Entity ``ns``'s stats topic: the network's counters and its own."""
        c = self.counts[ns]
        state = "finished" if self.finished else "stopped" if self.stopped else None
        waiting = "waiting_for_reset" if self.cfg.episode_start == "request" else "waiting_for_agent"
        d: dict[str, float | int | str] = {
            "state": state or ("running" if self.started else waiting),
            "steps": self.total_steps,
            "episodes": self.episodes,
            "last_return": "" if c.last_return is None else round(c.last_return, 6),
            "resends": c.resends,
            "timeouts": c.timeouts,
            "fallbacks": c.fallbacks,
            "clipped": c.clipped,
            "infeasible": c.infeasible,
            "sim_faults": self.sim_faults,
            "resets": self.resets,
            "abandoned": self.abandoned,
            "run_s": round(max(self._t_last - self._t_first, 0.0), 6),
            "action_wait_ms_p50": round(c.action_wait_ms.quantile(0.5), 4),
            "action_wait_ms_p99": round(c.action_wait_ms.quantile(0.99), 4),
            "network_entities": len(self.namespaces),
            "network_fallbacks": sum(x.fallbacks for x in self.counts.values()),
            "network_uncontrolled": len(getattr(self.backend, "uncontrolled", [])),
        }
        d.update({f"dropped_{k}": v for k, v in c.drops.items()})
        d.update({f"dropped_reset_{k}": v for k, v in c.reset_drops.items() if v})
        overrides: dict[str, dict[str, int]] = getattr(self.backend, "safety_overrides", {})
        d.update({f"safety_{k}": v for k, v in overrides.get(ns, {}).items()})
        return d

    # ------------------------------------------------------------ episode flow

    def _begin_episode(self, seed: int | None = None) -> None:
        first = self._reset(self.backend.reset, seed)
        if first is None:
            return
        self._episode += 1
        self._last_obs = {ns: np.asarray(first[ns], dtype=np.float64) for ns in self.namespaces}
        self._ask(StepId(self._episode, 0))

    def _ask(self, sid: StepId) -> None:
        self._expected = sid
        self._actions = {}
        self._asked_at = self._sent_at = self._now()
        t = self.backend.sim_time()
        for ns in self.namespaces:
            self._port.ask(ns, Observation(sid.episode, sid.step, t, False, self._last_obs[ns]))

    def _apply(self) -> None:
        """Step the simulator with every entity's action (the fallback for those missing)."""
        assert self._expected is not None
        sid, self._expected = self._expected, None
        actions: dict[str, np.ndarray] = {}
        fell: set[str] = set()
        for ns in self.namespaces:
            act = self._actions.get(ns)
            if act is None:
                fell.add(ns)
                self.counts[ns].fallbacks += 1
                actions[ns] = self.backend.fallback_action(ns)
            else:
                actions[ns] = np.asarray(act.values, dtype=np.float64)
        self._actions = {}
        try:
            results = self.backend.step(actions)
            info = ""
        except BackendError as exc:
            self.sim_faults += 1
            info = str(exc)
            self._port.log("error", f"simulator fault at {sid}: {exc}; episode ends as truncated, restarting")
            results = {ns: StepResult(self._last_obs[ns], 0.0, False, True, {}, info=info) for ns in self.namespaces}
        self.total_steps += 1
        self._t_last = self._now()
        self._previous = sid
        self.clock_s += self.decision_period_s
        t = self.backend.sim_time()
        done = False
        for ns in self.namespaces:
            res = results[ns]
            self._last_obs[ns] = np.asarray(res.observation, dtype=np.float64)
            executed = actions[ns] if res.executed_action is None else res.executed_action
            rew = Reward(
                sid.episode,
                sid.step,
                float(res.reward),
                bool(res.terminated),
                bool(res.truncated),
                ns in fell,
                t,
                np.asarray(executed, dtype=np.float64),
                dict(res.metrics),
            )
            self._returns[ns] += rew.reward
            self._port.reward(ns, rew)
            if rew.done:
                self.counts[ns].last_return, self._returns[ns] = self._returns[ns], 0.0
            done = done or rew.done
        if done:
            self.episodes += 1
            for ns in self.namespaces:
                self._port.closing(ns, Observation(sid.episode, sid.step + 1, t, True, self._last_obs[ns]))
        if (self.cfg.max_steps and self.total_steps >= self.cfg.max_steps) or (
            self.cfg.max_episodes and self.episodes >= self.cfg.max_episodes
        ):
            self.finished = True
            self._port.done()
            self._port.log("info", f"done: {self.total_steps} steps, {self.episodes} episodes")
            return
        if done:
            if self.cfg.episode_start == "auto":
                self._begin_episode()
        else:
            self._ask(StepId(sid.episode, sid.step + 1))
