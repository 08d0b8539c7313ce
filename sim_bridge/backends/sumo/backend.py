"""SumoBackend: a single SUMO traffic light behind the SimBackend protocol."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from msgs_py.spec import EnvSpec
from sim_bridge.backends.base import BackendError, StepResult
from sim_bridge.backends.sumo.config import SumoConfig
from sim_bridge.backends.sumo.processes import SumoProcesses
from sim_bridge.backends.sumo.program import GreenClock
from sim_bridge.backends.sumo.session import ROLLOUT_COSTS
from sim_bridge.backends.sumo.spec import signal_labels, signal_spec
from sim_bridge.safety import SignalSafety


class SumoBackend(SumoProcesses):
    """A single SUMO traffic light behind the SimBackend protocol (see the module docstring)."""

    def __init__(self, config: SumoConfig) -> None:
        if config.signals != "one":
            raise ValueError("SumoBackend controls one signal; a net's every signal is SumoNetworkBackend's")
        super().__init__(config)
        self._result_due = False  # start_step() ran, step_result() not yet
        self._metrics_due = False  # step_result() ran, finish_step() not yet
        self._time = float(config.begin)
        self._program = 0
        self._clock = GreenClock(config.yellow_time)
        try:
            info = self._probe_signal()
        except BaseException:
            self.close()
            raise
        self._info = info
        self._spec = signal_spec(config, info)
        self.calls: list[
            bool
        ] = []  # per green phase after the last step: a vehicle halts on a lane it serves (with max_red_s)
        try:
            rules = config.safety_rules(int(self._spec.action_n))
        except ValueError:
            self.close()
            raise
        self._safety = SignalSafety(rules) if rules is not None else None
        if config.prestart:
            self._spare = self._spawn()

    # -- construction -------------------------------------------------------------------------
    def _probe_signal(self) -> dict[str, Any]:
        """The signal's facts from a throw-away worker's reset (its observation size checked)."""
        reply = self._probe()
        info = dict(reply["describe"])
        if len(signal_labels(self.config, info)) != len(reply["obs"]):
            raise ValueError(
                f"unexpected observation size {len(reply['obs'])} from sumo-rl for net {self.config.net!r}"
            )
        return info

    # -- protocol ------------------------------------------------------------------------------
    @property
    def spec(self) -> EnvSpec:
        """The traffic light's spec (constant)."""
        return self._spec

    @property
    def ts_id(self) -> str:
        """Id of the controlled traffic light (the entity's namespace)."""
        return str(self._info["ts_id"])

    def reset(self, seed: int) -> np.ndarray:
        """Start a new episode in a fresh worker process, SUMO seeded with ``seed``."""
        reply = self._new_episode(seed)
        self._metrics_due = self._result_due = False
        self._time = float(reply["time"])
        self._program = int(reply["program"])
        obs = np.asarray(reply["obs"], dtype=np.float64)
        shown = int(np.argmax(obs[: self._spec.action_n]))
        self._clock.reset(shown, self._time)
        if self._safety is not None:
            self._safety.reset(shown)
        return obs

    def step(self, action: np.ndarray) -> StepResult:
        """One decision: ``delta_time`` simulated seconds with green phase ``action[0]``."""
        if self._metrics_due:
            raise BackendError("finish_step() is due before step()")
        self.start_step(action)
        res = self.step_result()
        return replace(res, metrics=self.finish_step())

    def start_step(self, action: np.ndarray) -> None:
        """Send the action of the next decision to the worker (which reads it once it has sent the
        metrics of the step before); then :meth:`finish_step` if due, then :meth:`step_result`."""
        a = int(np.asarray(action).reshape(-1)[0])
        if not 0 <= a < self._spec.action_n:
            raise ValueError(f"action {a} is outside [0, {self._spec.action_n})")
        if self._current is None or self._done:
            raise BackendError("no episode is running (it ended or failed); call reset(seed)")
        if self._result_due:
            raise BackendError("step_result() was not called after the previous start_step()")
        if self._safety is not None:
            a = self._safety.decide(a)
        try:
            self._current.send(("step", a), f"at t={self._time:.0f} s")
        except BackendError:
            self._lose_worker()
            raise
        self._result_due = True

    def step_result(self) -> StepResult:
        """Observation, reward and flags of the decision :meth:`start_step` began (no metrics)."""
        if not self._result_due or self._metrics_due:
            raise BackendError("step_result() needs a start_step() before it and no finish_step() due")
        self._result_due = False
        reply = self._receive_worker(f"at t={self._time:.0f} s")
        self._metrics_due = True
        self._time = float(reply["time"])
        self._program = int(reply["program"])
        truncated = bool(reply["truncated"])
        self._done = truncated
        obs = np.asarray(reply["obs"], dtype=np.float64)
        # The green shown now (the phase one-hot leads the observation): the asked-for phase, the
        # old one when sumo-rl held it because min green had not passed, or the safety layer's.
        shown = int(np.argmax(obs[: self._spec.action_n]))
        self._clock.advance(shown, self._time)
        self.calls = list(reply.get("calls", []))
        if self._safety is not None:
            self._safety.advance(shown, self.calls or None)
        return StepResult(
            observation=obs,
            reward=float(reply["reward"]),
            terminated=False,
            truncated=truncated,
            executed_action=np.array([float(shown)]),
        )

    def finish_step(self) -> dict[str, float]:
        """The metrics of the decision whose result came last (at the episode's end with the trip
        delay); the worker of a finished episode is stopped here."""
        if not self._metrics_due:
            raise BackendError("finish_step() without a step_result() before it")
        self._metrics_due = False
        reply = self._receive_worker(f"at t={self._time:.0f} s (metrics)")
        if self._done:
            self._end_worker()
        return {**reply["metrics"], **self._clock.metrics()}

    def _lose_worker(self) -> None:
        super()._lose_worker()
        self._metrics_due = self._result_due = False

    def outcomes(self, actions: np.ndarray) -> list[StepResult]:
        """Ground truth for counterfactuals: the result each action would have from the current
        state, each simulated in a forked copy of the worker (libsumo only), so the episode goes on
        untouched, its trip delay included (a copy's trips go to /dev/null). Between steps only."""
        if self._current is None or self._done or self._result_due or self._metrics_due:
            raise BackendError("outcomes() needs a running episode between two steps")
        acts = [int(a) for a in np.asarray(actions).reshape(-1)]
        if any(not 0 <= a < self._spec.action_n for a in acts):
            raise ValueError(f"actions {acts} must lie in [0, {self._spec.action_n})")
        try:
            reply = self._current.request(
                ("outcomes", acts), self.config.timeout_s * max(1, len(acts)), f"probing at t={self._time:.0f} s"
            )
        except BackendError:
            self._lose_worker()
            raise
        n = self._spec.action_n
        results = []
        for r in reply["outcomes"]:
            obs = np.asarray(r["obs"], dtype=np.float64)
            results.append(
                StepResult(
                    observation=obs,
                    reward=float(r["reward"]),
                    terminated=False,
                    truncated=bool(r["truncated"]),
                    executed_action=np.array([float(np.argmax(obs[:n]))]),
                )
            )
        return results

    def rollout_costs(
        self,
        actions: np.ndarray,
        horizon: int,
        min_phase_s: float,
        continuation: dict[str, Any] | None = None,
        cost: str = "halted",
        depth: int = 1,
    ) -> list[float]:
        """For each action, the ``cost`` over ``horizon`` decisions (vehicle-seconds: ``halted`` on
        the incoming lanes, or ``delay`` lost against the speed limit on the incoming and outgoing
        lanes, ``ROLLOUT_COSTS``) that start with it and go on with longest-queue
        (``min_phase_s``), or with the greedy policy of ``continuation`` (a cost network,
        ``RolloutQAgent.continuation()``); with ``depth`` > 1 a search over that many choices
        (``EpisodeSession.rollout_costs``). Each runs in a forked copy of the worker (libsumo
        only); the episode goes on untouched. The copies know the demand to come (the route file):
        labels for fitting a controller (``cea-train-rollout``), or a clairvoyant planner.
        Between steps only."""
        if self._current is None or self._done or self._result_due or self._metrics_due:
            raise BackendError("rollout_costs() needs a running episode between two steps")
        if self._safety is not None:
            raise ValueError("rollouts do not model the safety layer: drop --max-green-s / --max-red-s for them")
        acts = [int(a) for a in np.asarray(actions).reshape(-1)]
        if any(not 0 <= a < self._spec.action_n for a in acts):
            raise ValueError(f"actions {acts} must lie in [0, {self._spec.action_n})")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1 decision, got {horizon}")
        if depth < 1:
            raise ValueError(f"depth must be >= 1 choice, got {depth}")
        if cost not in ROLLOUT_COSTS:
            raise ValueError(f"unknown rollout cost {cost!r}; valid: {', '.join(ROLLOUT_COSTS)}")
        if continuation is not None:
            continuation = _continuation_arrays(continuation, self._spec.obs_size, self._spec.action_n)
        try:
            reply = self._current.request(
                ("rollouts", acts, int(horizon), float(min_phase_s), continuation, cost, int(depth)),
                self.config.timeout_s * max(1, len(acts)) * max(1, horizon) * self._spec.action_n ** (depth - 1),
                f"rolling out at t={self._time:.0f} s",
            )
        except BackendError:
            self._lose_worker()
            raise
        return [float(c) for c in reply["costs"]]

    @property
    def safety_overrides(self) -> dict[str, int]:
        """Decisions the safety layer changed, by rule (empty without it)."""
        return dict(self._safety.overrides) if self._safety is not None else {}

    def fallback_action(self) -> np.ndarray:
        """The phase the signal's own program shows now (see the module docstring)."""
        return np.array([float(self._program)])

    def sim_time(self) -> float:
        """Simulated seconds since the episode began (SUMO's clock minus ``begin``)."""
        return self._time - self.config.begin


def _continuation_arrays(net: dict[str, Any], obs_size: int, action_n: int) -> dict[str, Any]:
    """``net`` as float64 arrays, checked against the task: ValueError naming what does not fit."""
    try:
        layers = [(np.asarray(w, dtype=np.float64), np.asarray(b, dtype=np.float64)) for w, b in net["layers"]]
        mean = np.asarray(net["mean"], dtype=np.float64)
        std = np.asarray(net["std"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"a rollout continuation is a dict of layers [(W, b), ...], mean and std: {exc}") from None
    width = obs_size
    for w, b in layers:
        if w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],):
            raise ValueError(f"the continuation's layer of shape {w.shape} does not take {width} inputs")
        width = w.shape[0]
    if not layers or width != action_n or mean.shape != (obs_size,) or std.shape != (obs_size,):
        raise ValueError(f"the continuation must map this task's {obs_size} observations to its {action_n} phases")
    if not (np.all(np.isfinite(std)) and np.all(std > 0)):
        raise ValueError("the continuation's input std must be finite and > 0")
    return {"layers": layers, "mean": mean, "std": std}
