"""The trainer node: the only node that writes files.

It follows the reward topic and records each episode (deduplicated by (episode, step)) into the
run folder (``metrics.csv``, TensorBoard scalars in ``tb/``, ``checkpoints/``, and on
:meth:`TrainerNode.finalize` ``summary.json``); the files and the rules are
:class:`~cea_ros.trainer_session.TrainerSession`'s, the node moves the messages.
"""

from __future__ import annotations

import array
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
from std_srvs.srv import Trigger

from cea_ros.nodes.trainer_config import EARLY_LIMIT, TrainerConfig
from cea_ros.trainer_session import TrainerSession
from msgs_py import codecs
from msgs_py.errors import ContractError
from msgs_py.seal import RunSeal
from msgs_py.topics import REWARD_QOS, SPEC_READER_QOS, STATE_QOS, STATS_QOS, Topics
from node_common.lifecycle import ManagedNode
from node_common.logs import KeyedLog
from node_common.params import declare_config
from node_common.roles import RoleWatch
from node_common.runtime import run_node_main


class TrainerNode(ManagedNode):
    """Records episodes from the reward topic; asks the agent for checkpoints and serves one back.
    A lifecycle node: the run folder is opened (and a resume read) on configure, recording starts
    on activate (both at construction with ``autostart``)."""

    session: TrainerSession

    def __init__(self, config: dict[str, Any] | None = None, **node_kwargs: Any) -> None:
        super().__init__("trainer", **node_kwargs)
        self.cfg = declare_config(self, TrainerConfig, config)
        self.topics = Topics.of(self.cfg.ns)
        self._drop_log = KeyedLog(self.get_logger())  # throttled before rclpy's (slow) throttle
        self._early: list[Float64MultiArray] = []  # rewards before the spec or the activation
        if self.cfg.autostart:
            self.start()

    def configure(self) -> None:
        """Open the run folder (read the resume point) and make the topics, service client and timer."""
        log = self.get_logger()
        seal = RunSeal.from_file(self.cfg.run_token_file, self.topics.ns, self.cfg.stream)
        self.session = TrainerSession(self.cfg, warn=log.warning, error=log.error, info=log.info, seal=seal)
        self.create_subscription(String, self.topics.spec, self._on_spec, SPEC_READER_QOS)
        self.create_subscription(Float64MultiArray, self.topics.reward, self._on_reward, REWARD_QOS)
        self.create_subscription(DiagnosticArray, self.topics.stats, self._on_stats, STATS_QOS)
        self._save = self.create_client(Trigger, self.topics.agent_save)
        self.create_subscription(UInt8MultiArray, self.topics.agent_state, self._on_state, STATE_QOS)
        self._restore_pub = self.create_publisher(UInt8MultiArray, self.topics.agent_restore, STATE_QOS)
        self.create_timer(0.5, self._tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        if self.session.restore_bytes is not None:
            data = self.session.restore_bytes
            self._restore_pub.publish(UInt8MultiArray(data=array.array("B", data)))
            log.info(f"serving {self.session.resumed_from} ({len(data)} bytes) on {self.topics.agent_restore}")
        self.roles = RoleWatch(self, [self.topics.spec, self.topics.reward], fatal=self.cfg.exclusive_roles)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start recording (the rewards held while inactive first)."""
        ret = super().on_activate(state)
        self._replay_early()
        return ret

    def _replay_early(self) -> None:
        if self.session.spec is not None and self.active:
            early, self._early = self._early, []
            for m in early:
                self._on_reward(m)

    # The recorder's counters, as the scripts and tests read them.
    steps = property(lambda self: self.session.recorder.steps, doc="Recorded steps, the resumed ones included.")
    run_steps = property(lambda self: self.session.recorder.run_steps, doc="Steps recorded in this run.")
    episodes = property(lambda self: self.session.recorder.episodes, doc="Recorded training episodes.")
    returns = property(lambda self: self.session.recorder.returns, doc="Returns of the recorded episodes.")
    rows = property(lambda self: self.session.recorder.rows, doc="metrics.csv rows written in this run.")
    last_row = property(lambda self: self.session.recorder.last_row, doc="The last metrics.csv row.")
    done = property(
        lambda self: self.configured and self.session.schedule.done,
        doc="The final checkpoint is written (or could not be); False before configure.",
    )

    @property
    def role_failure(self) -> str:
        """With ``exclusive_roles``: the second publisher that stopped the recording ("" if none)."""
        return self.roles.conflict if self.configured and self.roles.fatal else ""

    def _on_spec(self, msg: String) -> None:
        try:
            spec = codecs.decode_spec(msg)
        except ContractError as exc:
            self.session.drops[exc.kind] += 1
            self.get_logger().warning(f"dropped spec ({exc.kind}): {exc.reason}")
            return
        if self.session.on_spec(spec):
            self._replay_early()

    def _on_reward(self, msg: Float64MultiArray) -> None:
        if self.role_failure:
            return  # exclusive_roles: another publisher on the spec or reward topic; recording stopped
        spec = self.session.spec
        if spec is None or not self.active:
            if self.cfg.stream and codecs.stream_of(msg) != self.cfg.stream:
                self.session.drops["foreign"] += 1  # another stack's: not held for later
                return
            if len(self._early) < EARLY_LIMIT:
                self._early.append(msg)  # decoded once the (latched) spec arrives and the node is active
            else:
                self.session.drops_no_spec += 1
            return
        try:
            codecs.check_stream_tag(msg, spec.stream, "reward")
            rew = codecs.decode_reward(msg, spec)
        except ContractError as exc:
            self.session.drops[exc.kind] += 1
            self._drop_log("warning", f"dropped reward ({exc.kind}): {exc.reason}", throttle="drop")
            return
        if self.session.on_reward(rew):
            self.request_checkpoint()
        self._maybe_final()

    def _on_stats(self, msg: DiagnosticArray) -> None:
        self.session.on_stats(codecs.decode_stats(msg))
        self._maybe_final()

    def _maybe_final(self) -> None:
        """Take the final checkpoint once the schedule says so (see CheckpointScheduler)."""
        if not self.session.schedule.final_ready(self.run_steps):
            return
        if self.cfg.final_checkpoint:
            self.request_checkpoint(final=True)
        else:
            self.session.schedule.finish()

    # ------------------------------------------------------------ checkpoints

    def request_checkpoint(self, final: bool = False) -> bool:
        """Ask the agent for its state; the file is written when it arrives. False if not possible now."""
        schedule = self.session.schedule
        if not schedule.want(final):
            return False
        if not self._save.service_is_ready():
            self.session.failed(f"no agent answers {self.topics.agent_save}; checkpoint skipped")
            schedule.unavailable(final)
            return False
        self.session.asked(final)
        self._save.call_async(Trigger.Request()).add_done_callback(self._on_save_answer)
        return True

    def _tick(self) -> None:
        self.roles.check()
        self._maybe_final()
        if self.session.schedule.timed_out():
            self.session.failed(
                f"no agent state on {self.topics.agent_state} {self.cfg.checkpoint_timeout_s} s after asking; "
                "checkpoint skipped (is the agent alive?)"
            )
            self._settled()

    def _settled(self) -> None:
        """The checkpoint asked for is written or given up; a final one queued meanwhile is asked for."""
        if self.session.schedule.settled():
            self.request_checkpoint(final=True)

    def _on_save_answer(self, fut: Any) -> None:
        res = fut.result()
        if res is None or not res.success:
            self.session.failed(f"the agent could not save: {getattr(res, 'message', 'no answer')}")
            self._settled()

    def _on_state(self, msg: UInt8MultiArray) -> None:
        if not self.session.schedule.in_flight:
            return  # a latched state from before: not asked for
        answered = True
        try:
            answered = self.session.save_state(bytes(msg.data))
        finally:
            if answered:
                self._settled()

    # ------------------------------------------------------------ the end

    def record_problem(self) -> str:
        """Why this run's record is incomplete ("" when complete): see TrainerSession.record_problem."""
        if not self.configured:
            return "never configured (autostart is false and no lifecycle manager configured it)"
        return self.session.record_problem(self.topics.reward)

    def summary(self) -> dict[str, Any]:
        """Totals of the run so far."""
        return {"ns": self.topics.ns, **self.session.summary(), **self.roles.stats()}

    def finalize(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Write summary.json (atomically) and close metrics.csv; safe to call twice."""
        data = {**self.summary(), **(extra or {})}
        self.session.finalize(data)
        return data


def main(args: list[str] | None = None) -> int:
    """Run a trainer node alone: ``cea-trainer --ros-args -p ns:=fake -p run_dir:=runs/x``.

    On SIGINT / SIGTERM it writes summary.json before exiting.
    """

    def on_exit(node: TrainerNode, spin_until: Any) -> None:
        if not node.configured:
            return  # nothing was opened, nothing to write
        if node.cfg.final_checkpoint and not node.done and node.request_checkpoint(final=True):
            spin_until(lambda: node.done, 30.0)
        node.finalize()

    return run_node_main(
        "cea-trainer",
        TrainerNode,
        args,
        finished=lambda n: n.done,
        on_exit=on_exit,
        failure=lambda n: n.role_failure,
        verdict=lambda n: n.record_problem(),
    )


if __name__ == "__main__":
    raise SystemExit(main())
