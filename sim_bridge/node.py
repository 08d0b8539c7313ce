"""The bridge node: owns one simulator and speaks the topic contract for its entity.

Lockstep (training): publish reward + observation for step t, wait for the action answering
step t, then step. Re-send after ``resend_after_s``; after ``fallback_after_s`` apply the
backend's fallback action and mark the step as fallback. Live: decisions happen on a deadline
whether or not the agent answered (``realtime``: at the decision period in wall-clock time).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64MultiArray, String

from msgs_py import codecs
from msgs_py.codecs import Observation, Reward, StepId
from msgs_py.errors import REJECT_KINDS, ContractError
from msgs_py.topics import CLOCK_QOS, CLOCK_TOPIC, HOT_QOS, REWARD_QOS, SPEC_QOS, STATS_QOS, Topics
from node_common.params import declare_config
from node_common.runtime import run_node_main
from sim_bridge.backends import DEFAULT_NS, ENV_NAMES, BackendOptions, SimBackend, make_backend
from sim_bridge.backends.base import BackendError, SplitStepBackend, StepResult

MODES = ("lockstep", "live")


@dataclass(frozen=True)
class BridgeConfig:
    """Parameters of the bridge node (each is a ROS parameter of the same name)."""

    env: str = "fake"
    """Simulator to own; one of sim_bridge.backends.ENV_NAMES."""
    ns: str = ""
    """Namespace of the entity's topics; empty = the env's default (DEFAULT_NS)."""
    seed: int = 0
    """Episode k is reset with seed + k."""
    start_episode: int = 0
    """Id of the first episode (a resumed run continues the ids and the seeds)."""
    mode: str = "lockstep"
    """``lockstep`` (wait for each action) or ``live`` (decide on a deadline)."""
    max_steps: int = 0
    """Stop after this many decisions (0 = run until shut down)."""
    max_episodes: int = 0
    """Stop after this many finished episodes (0 = no limit)."""
    resend_after_s: float = 0.5
    """Lockstep: re-send reward + observation when no action came for this long (wall clock)."""
    fallback_after_s: float = 2.0
    """Lockstep: apply the fallback action when no action came for this long (wall clock)."""
    live_deadline_s: float = 0.05
    """Live without realtime: wall seconds to wait for the action of a decision."""
    realtime: bool = False
    """Live: one decision per decision period of wall-clock time."""
    wait_for_agent_s: float = 10.0
    """Wait this long for an agent (and the reward readers) before the first episode starts."""
    min_reward_readers: int = 1
    """Readers of the reward topic to wait for (the agent; 2 with a trainer) before starting."""
    clip_actions: bool = False
    """Clip out-of-bounds box actions (counted) instead of rejecting them."""
    stats_period_s: float = 1.0
    """Period of the stats topic (wall clock)."""
    overlap_metrics: bool = True
    """Lockstep with a simulator that steps in two parts (SUMO): publish the observation as soon
    as it is there and the reward once the simulator has computed its metrics (meanwhile the agent
    decides). The reward then follows the observation, when the next action arrives or within one
    watchdog tick (25 ms). False: the reward is published before the observation, the metrics
    waited for."""

    def __post_init__(self) -> None:
        if self.env not in ENV_NAMES:
            raise ValueError(f"env {self.env!r} is not valid; choose one of: {', '.join(ENV_NAMES)}")
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} is not valid; choose one of: {', '.join(MODES)}")
        for name in ("max_steps", "max_episodes", "start_episode"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 (0 = no limit), got {getattr(self, name)}")
        for name in ("resend_after_s", "fallback_after_s", "live_deadline_s", "stats_period_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0 seconds, got {getattr(self, name)}")
        if self.min_reward_readers < 0:
            raise ValueError(f"min_reward_readers must be >= 0, got {self.min_reward_readers}")
        if self.wait_for_agent_s < 0:
            raise ValueError(f"wait_for_agent_s must be >= 0, got {self.wait_for_agent_s}")
        if self.fallback_after_s < self.resend_after_s:
            raise ValueError(
                f"fallback_after_s ({self.fallback_after_s}) must be >= resend_after_s ({self.resend_after_s})"
            )

    @property
    def namespace(self) -> str:
        """The effective namespace."""
        return self.ns or DEFAULT_NS.get(self.env, self.env)


class BridgeNode(Node):
    """Owns the simulator; nothing else steps it."""

    def __init__(
        self,
        backend: SimBackend | None = None,
        config: dict[str, Any] | None = None,
        backend_options: dict[str, Any] | None = None,
        **node_kwargs: Any,
    ) -> None:
        super().__init__("bridge", **node_kwargs)
        self.cfg = declare_config(self, BridgeConfig, config)
        opts = declare_config(self, BackendOptions, backend_options)
        self.backend = backend if backend is not None else make_backend(self.cfg.env, opts)
        self.spec = self.backend.spec
        self.topics = Topics.of(self.cfg.namespace)
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)

        self._spec_pub = self.create_publisher(String, self.topics.spec, SPEC_QOS)
        self._obs_pub = self.create_publisher(Float64MultiArray, self.topics.observation, HOT_QOS)
        self._rew_pub = self.create_publisher(Float64MultiArray, self.topics.reward, REWARD_QOS)
        self._stats_pub = self.create_publisher(DiagnosticArray, self.topics.stats, STATS_QOS)
        self._clock_pub = self.create_publisher(ClockMsg, CLOCK_TOPIC, CLOCK_QOS)
        self.create_subscription(Float64MultiArray, self.topics.action, self._on_action, HOT_QOS)

        # Counters (public, read by scripts and tests).
        self.total_steps = 0
        self.episodes = 0
        self.resends = 0
        self.timeouts = 0
        self.fallbacks = 0
        self.clipped = 0
        self.infeasible = 0  # actions the spec's action_mask marked infeasible (the simulator holds)
        self.sim_faults = 0
        self.drops: dict[str, int] = {k: 0 for k in REJECT_KINDS}
        self.finished = False
        self.started = False
        self.last_return: float | None = None
        self._return = 0.0

        self._episode = self.cfg.start_episode - 1
        self.stopped = False  # shut down before its limits (the stats say so)
        self.halted = False  # halt(): no more steps, whatever arrives
        self._expected: StepId | None = None  # the step whose action we wait for
        self._previous: StepId | None = None  # the last step applied
        self._obs_msg: Float64MultiArray | None = None
        self._rew_msg: Float64MultiArray | None = None
        self._split = self.cfg.overlap_metrics and isinstance(self.backend, SplitStepBackend)
        self._unfinished: Reward | None = None  # split step: its reward is published by _finish_step
        self._unfinished_at = 0.0
        self._unfinished_obs_sent = False
        self._last_obs = np.zeros(self.spec.obs_size)
        self._asked_at = 0.0
        self._sent_at = 0.0
        self._pending_live: codecs.Action | None = None
        self._clock_s = 0.0
        self._created_at = time.monotonic()
        self._t_first = 0.0  # first episode started
        self._t_last = 0.0  # last step applied

        self._spec_pub.publish(codecs.encode_spec(self.spec))
        self._publish_clock()
        tick = min(self.cfg.resend_after_s, self.cfg.live_deadline_s, 0.05) / 2
        if self.cfg.mode == "live" and self.cfg.realtime:
            tick = self.spec.decision_period_s
        self._tick_s = tick
        self._watchdog = self.create_timer(tick, self._on_tick, clock=self._steady)
        self.create_timer(self.cfg.stats_period_s, self.publish_stats, clock=self._steady)
        self.get_logger().info(
            f"bridge for env {self.cfg.env!r} on {self.topics.ns} ({self.cfg.mode}); "
            f"obs {self.spec.obs_size}, action {self.spec.action_kind} "
            f"{self.spec.action_n or list(zip(self.spec.action_low, self.spec.action_high))}"
        )

    # ------------------------------------------------------------ episode flow

    def _now(self) -> float:
        return time.monotonic()

    def _agent_present(self) -> bool:
        return (
            self._obs_pub.get_subscription_count() > 0
            and self.count_publishers(self.topics.action) > 0
            and self._rew_pub.get_subscription_count() >= self.cfg.min_reward_readers
        )

    def _begin_episode(self) -> None:
        for attempt in range(3):
            try:
                first = self.backend.reset(self.cfg.seed + self._episode + 1)
                break
            except BackendError as exc:
                self.sim_faults += 1
                self.get_logger().error(f"simulator reset failed (attempt {attempt + 1}/3): {exc}")
        else:
            self.get_logger().error("simulator could not be reset three times; the bridge stops")
            self.finished = True
            return
        self._episode += 1
        self._last_obs = np.asarray(first, dtype=np.float64)
        self._ask(Observation(self._episode, 0, self.backend.sim_time(), False, self._last_obs))

    def _ask(self, obs: Observation) -> None:
        self._obs_msg = codecs.encode_observation(obs)
        self._expected = obs.id
        self._pending_live = None
        self._asked_at = self._sent_at = self._now()
        self._obs_pub.publish(self._obs_msg)

    def _apply(self, action: np.ndarray, fallback: bool) -> None:
        """Step the simulator with ``action``, publish the reward and the next observation.

        With a :class:`SplitStepBackend` in lockstep (``overlap_metrics``) the steps overlap:
        the action goes to the simulator first, then the reward of the step before (its metrics
        were computed while the agent decided) is published, then the new observation, whose
        reward stays pending (:meth:`_finish_step`) until the next action, or at once when the
        episode or the run ends, or after one watchdog tick when no action comes.
        """
        assert self._expected is not None
        sid = self._expected
        self._expected = None
        split = self._split and self.cfg.mode == "lockstep"
        if not split:
            self._finish_step()
        info = ""
        try:
            if split:
                self.backend.start_step(action)  # type: ignore[attr-defined]
                if self._unfinished is not None and not self._finish_step():
                    return  # the simulator failed finishing the step before: this action is void
                res = self.backend.step_result()  # type: ignore[attr-defined]
            else:
                res = self.backend.step(action)
        except BackendError as exc:
            if self._unfinished is not None:  # start_step failed: the step before is lost too
                self.get_logger().error(f"simulator fault at {sid}: {exc}")
                self._finish_step()
                return
            split = False
            self.sim_faults += 1
            info = str(exc)
            self.get_logger().error(f"simulator fault at {sid}: {exc}; episode ends as truncated, restarting")
            res = StepResult(self._last_obs, 0.0, False, True, {}, info=info)
        self.total_steps += 1
        self._t_last = self._now()
        self.fallbacks += int(fallback)
        self._previous = sid
        self._clock_s += self.spec.decision_period_s
        self._last_obs = np.asarray(res.observation, dtype=np.float64)
        if res.info and not info:
            self.get_logger().warning(f"episode {sid.episode} truncated: {res.info}")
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
        """The run's step or episode limit is reached."""
        return bool(
            (self.cfg.max_steps and self.total_steps >= self.cfg.max_steps)
            or (self.cfg.max_episodes and self.episodes >= self.cfg.max_episodes)
        )

    def _after_step(self, rew: Reward, final_obs: bool = True) -> None:
        """Episode and run bookkeeping once the reward of a step is out; the next observation
        (``final_obs``: the episode's closing observation, unless one was already sent)."""
        if rew.done:
            self.episodes += 1
            if final_obs:
                self._obs_pub.publish(
                    codecs.encode_observation(
                        Observation(rew.episode, rew.step + 1, rew.sim_time, True, self._last_obs)
                    )
                )
        if self._limit_reached():
            self.finished = True
            self.publish_stats()
            self.get_logger().info(f"done: {self.total_steps} steps, {self.episodes} episodes")
            return
        if rew.done:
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
            metrics = self.backend.finish_step()  # type: ignore[attr-defined]
        except BackendError as exc:
            self.sim_faults += 1
            self.get_logger().error(f"simulator fault after {rew.id}: {exc}; episode ends as truncated, restarting")
            rew = replace(rew, truncated=True, metrics={})
            void = self._unfinished_obs_sent  # its next observation went out already
            self._expected = None
            self._publish_reward(rew)
            self._after_step(rew, final_obs=not void)
            return False
        self._publish_reward(replace(rew, metrics=metrics))
        return True

    def _publish_reward(self, rew: Reward) -> None:
        self._rew_msg = codecs.encode_reward(rew, self.spec)
        self._rew_pub.publish(self._rew_msg)
        self._publish_clock()
        if rew.done:
            self.last_return, self._return = self._return, 0.0

    def _publish_clock(self) -> None:
        self._clock_pub.publish(codecs.encode_clock(self._clock_s))

    # ------------------------------------------------------------ callbacks

    def _on_action(self, msg: Float64MultiArray) -> None:
        if self.halted:
            return
        if self.finished or self._expected is None:
            self._drop("stale" if self._previous is not None else "ahead", "no action is awaited now")
            return
        try:
            act = codecs.decode_action(msg, self.spec, self._expected, self._previous, clip=self.cfg.clip_actions)
        except ContractError as exc:
            self._drop(exc.kind, exc.reason)
            return
        self.clipped += int(act.clipped)
        if self.spec.action_mask and self._last_obs[self.spec.action_mask[int(act.values[0])]] < 0.5:
            self.infeasible += 1  # taken as sent: the simulator holds the phase, as it always did
            self.get_logger().warning(
                f"action {int(act.values[0])} for {self._expected} is infeasible "
                "(the spec's action_mask): the simulator holds",
                throttle_duration_sec=1.0,
            )
        if self.cfg.mode == "live" and self.cfg.realtime:
            self._pending_live = act  # applied at the decision tick; the newest wins
            return
        self._apply(act.values, fallback=False)

    def _on_tick(self) -> None:
        if self.finished or self.halted:
            return
        if self._unfinished is not None and self._now() - self._unfinished_at >= self._tick_s:
            self._finish_step()  # no action came soon: publish the reward now (an agent may wait for it)
        if not self.started:
            waited = self._now() - self._created_at
            if self._agent_present() or waited >= self.cfg.wait_for_agent_s:
                if not self._agent_present():
                    self.get_logger().warning(
                        f"no agent on {self.topics.action} (or fewer than {self.cfg.min_reward_readers} "
                        f"readers of {self.topics.reward}) after {waited:.1f} s; starting anyway"
                    )
                self.started = True
                self._t_first = self._now()
                self._begin_episode()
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
            self.get_logger().warning(
                f"no action for {self._expected} after {self.cfg.fallback_after_s} s; applying the fallback"
            )
            self._apply(self.backend.fallback_action(), fallback=True)
        elif now - self._sent_at >= self.cfg.resend_after_s:
            self.timeouts += 1
            self.resends += 1
            self._sent_at = now
            if self._rew_msg is not None:  # receivers drop the copy if the first one arrived
                self._rew_pub.publish(self._rew_msg)
            assert self._obs_msg is not None
            self._obs_pub.publish(self._obs_msg)

    def _drop(self, kind: str, reason: str) -> None:
        self.drops[kind] += 1
        self.get_logger().warning(f"dropped action ({kind}): {reason}", throttle_duration_sec=1.0)

    def stats(self) -> dict[str, float | int | str]:
        """Current counters (the content of the stats topic)."""
        d: dict[str, float | int | str] = {
            "state": "finished"
            if self.finished
            else "stopped"
            if self.stopped
            else ("running" if self.started else "waiting_for_agent"),
            "steps": self.total_steps,
            "episodes": self.episodes,
            "last_return": "" if self.last_return is None else round(self.last_return, 6),
            "resends": self.resends,
            "timeouts": self.timeouts,
            "fallbacks": self.fallbacks,
            "clipped": self.clipped,
            "infeasible": self.infeasible,
            "sim_faults": self.sim_faults,
            "run_s": round(max(self._t_last - self._t_first, 0.0), 6),
        }
        d.update({f"dropped_{k}": v for k, v in self.drops.items()})
        return d

    def publish_stats(self) -> None:
        """Publish the stats topic now."""
        self._stats_pub.publish(codecs.encode_stats("bridge", self.stats(), self.get_clock().now().to_msg()))

    def halt(self) -> None:
        """Take no more steps (before a shutdown): actions and ticks still queued are ignored, so
        the counts the trainer's final checkpoint is taken at stay the last ones."""
        self.halted = True

    def finish_pending(self) -> None:
        """Publish the reward of the last step if it is still pending (before a shutdown)."""
        try:
            self._finish_step()
        except Exception as exc:  # the context may be going down: the reward is lost, say so
            self.get_logger().warning(f"could not publish the last reward: {exc}")

    def destroy_node(self) -> None:
        """Close the simulator, then the node."""
        try:
            self.backend.close()
        finally:
            super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run a bridge node alone: ``cea-bridge --ros-args -p env:=cartpole``; exits when finished."""

    def on_exit(node: BridgeNode, spin_until: Any) -> None:
        if not node.finished:  # tell the trainer, which then takes its final checkpoint
            node.halt()
            node.finish_pending()
            node.stopped = True
            node.publish_stats()
            spin_until(lambda: False, 0.5)

    return run_node_main("cea-bridge", BridgeNode, args, finished=lambda n: n.finished, on_exit=on_exit)


if __name__ == "__main__":
    raise SystemExit(main())
