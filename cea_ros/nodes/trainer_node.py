"""The trainer node: the only node that writes files.

It follows the reward topic, adds up each episode (deduplicated by (episode, step)), writes one
row per finished episode to ``run_dir/metrics.csv`` and TensorBoard scalars to ``run_dir/tb/``,
checkpoints to ``run_dir/checkpoints/``, and, on :meth:`TrainerNode.finalize`,
``run_dir/summary.json`` with the totals and the latest stats of every node.
"""

from __future__ import annotations

import array
import dataclasses
import time
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
from std_srvs.srv import Trigger

from cea_ros.checkpoint_schedule import CheckpointScheduler
from cea_ros.core.checkpoint import CheckpointError, Envelope
from cea_ros.core.schedule import EvalSchedule
from cea_ros.episode_recorder import EpisodeRecorder, record_gap
from cea_ros.nodes.trainer_config import EARLY_LIMIT, FINAL_WAIT_S, TrainerConfig
from cea_ros.recording import (
    CheckpointStore,
    MetricsCsv,
    ScalarWriter,
    keep_rows_before,
    package_versions,
    read_checkpoint_file,
    resume_point,
    write_json_atomic,
)
from msgs_py import codecs
from msgs_py.errors import REJECT_KINDS, ContractError
from msgs_py.spec import EnvSpec
from msgs_py.topics import REWARD_QOS, SPEC_QOS, STATE_QOS, STATS_QOS, Topics
from node_common.params import declare_config
from node_common.roles import RoleWatch
from node_common.runtime import run_node_main


class TrainerNode(Node):
    """Records episodes from the reward topic; writes metrics.csv and summary.json."""

    def __init__(self, config: dict[str, Any] | None = None, **node_kwargs: Any) -> None:
        super().__init__("trainer", **node_kwargs)
        self.cfg = declare_config(self, TrainerConfig, config)
        self.topics = Topics.of(self.cfg.ns)
        self.run_dir = Path(self.cfg.run_dir)
        self.spec: EnvSpec | None = None
        self.csv: MetricsCsv | None = None
        self.eval_csv: MetricsCsv | None = None
        self.tb: ScalarWriter | None = None
        self.create_subscription(String, self.topics.spec, self._on_spec, SPEC_QOS)
        self.create_subscription(Float64MultiArray, self.topics.reward, self._on_reward, REWARD_QOS)
        self.create_subscription(DiagnosticArray, self.topics.stats, self._on_stats, STATS_QOS)

        self.drops: dict[str, int] = {k: 0 for k in REJECT_KINDS}
        self.drops_no_spec = 0
        self.node_stats: dict[str, dict[str, str]] = {}
        self._started = time.monotonic()
        self._finalized = False

        self.store = CheckpointStore(self.run_dir, self.cfg.keep_last)
        self.checkpoints_written = 0
        self.checkpoint_errors = 0
        self.resumed_from: str = ""
        self.next_episode = 0  # episode id the bridge starts at (after a resume: the checkpoint's + 1)
        self._asked_meta: dict[str, int] = {}
        self._save = self.create_client(Trigger, self.topics.agent_save)
        self.create_subscription(UInt8MultiArray, self.topics.agent_state, self._on_state, STATE_QOS)
        self._restore_pub = self.create_publisher(UInt8MultiArray, self.topics.agent_restore, STATE_QOS)
        self.create_timer(0.5, self._check_checkpoint_timeout, clock=Clock(clock_type=ClockType.STEADY_TIME))
        if self.cfg.resume and self.cfg.checkpoint_file:
            raise ValueError("give resume or checkpoint_file, not both")
        steps = episodes = 0
        if self.cfg.resume:
            steps, episodes = self._resume()
        elif self.cfg.checkpoint_file:
            self._serve_file(Path(self.cfg.checkpoint_file))
        warn = self.get_logger().warning
        self.recorder = EpisodeRecorder(EvalSchedule(self.cfg.eval_every), warn, steps=steps, episodes=episodes)
        self.schedule = CheckpointScheduler(
            self.cfg.checkpoint_every, self.cfg.checkpoint_timeout_s, FINAL_WAIT_S, steps
        )
        self._early: list[Float64MultiArray] = []  # rewards that came before the spec
        self.roles = RoleWatch(self, [self.topics.spec, self.topics.reward], fatal=self.cfg.exclusive_roles)

    # The recorder's counters, as the scripts and tests read them.
    steps = property(lambda self: self.recorder.steps, doc="Recorded steps, the resumed ones included.")
    run_steps = property(lambda self: self.recorder.run_steps, doc="Steps recorded in this run.")
    episodes = property(lambda self: self.recorder.episodes, doc="Recorded training episodes.")
    returns = property(lambda self: self.recorder.returns, doc="Returns of the recorded episodes.")
    rows = property(lambda self: self.recorder.rows, doc="metrics.csv rows written in this run.")
    last_row = property(lambda self: self.recorder.last_row, doc="The last metrics.csv row.")
    done = property(lambda self: self.schedule.done, doc="The final checkpoint is written (or could not be).")

    def _on_spec(self, msg: String) -> None:
        try:
            spec = codecs.decode_spec(msg)
        except ContractError as exc:
            self.drops[exc.kind] += 1
            self.get_logger().warning(f"dropped spec ({exc.kind}): {exc.reason}")
            return
        if self.spec is None:
            try:
                if self.cfg.resume:
                    keep_rows_before(self.run_dir / "metrics.csv", self.next_episode)
                self.csv = MetricsCsv(self.run_dir, spec.metric_names)
                if self.cfg.eval_every:
                    self.eval_csv = MetricsCsv(self.run_dir, spec.metric_names, filename="eval.csv")
                self.tb = ScalarWriter(self.run_dir)
            except (ValueError, OSError) as exc:
                self.get_logger().error(f"not recording {spec.env}: {exc}")
                return
            self.spec = spec
            self.recorder.bind(spec.episode_metrics, self.csv, self.eval_csv, self.tb)
            self.get_logger().info(f"recording {spec.env} on {self.topics.ns} into {self.run_dir}")
            early, self._early = self._early, []
            for m in early:
                self._on_reward(m)

    def _on_stats(self, msg: DiagnosticArray) -> None:
        self.node_stats.update(codecs.decode_stats(msg))
        bridge = self.node_stats.get("bridge", {})
        if bridge.get("state", "") in ("finished", "stopped"):
            try:
                reported = int(float(bridge.get("steps", "0")))
            except ValueError:
                reported = 0
            self.schedule.bridge_finished(reported)
            self._maybe_final()

    def _maybe_final(self) -> None:
        """Take the final checkpoint once the schedule says so (see CheckpointScheduler)."""
        if not self.schedule.final_ready(self.run_steps):
            return
        if self.cfg.final_checkpoint:
            self.request_checkpoint(final=True)
        else:
            self.schedule.finish()

    # ------------------------------------------------------------ checkpoints

    def _resume(self) -> tuple[int, int]:
        """Serve the newest valid checkpoint of run_dir; returns its (steps, episodes)."""
        info, env, data, skipped = resume_point(self.run_dir, Envelope.unpack)
        for why in skipped:
            self.get_logger().error(f"checkpoint skipped: {why}")
        meta = env.trainer
        steps, episodes = meta.get("steps", 0), meta.get("episodes", 0)
        self.next_episode = meta.get("next_episode", 0)
        self.resumed_from = str(info.path)
        self._publish_restore(data)
        self.get_logger().info(f"resuming from {info.path.name}: step {steps}, episode {self.next_episode}")
        return steps, episodes

    def _serve_file(self, path: Path) -> None:
        data = read_checkpoint_file(path)
        self._publish_restore(data)
        self.resumed_from = str(path)
        self.get_logger().info(f"serving {path} ({len(data)} bytes) on {self.topics.agent_restore}")

    def _publish_restore(self, data: bytes) -> None:
        msg = UInt8MultiArray()
        msg.data = array.array("B", data)
        self._restore_pub.publish(msg)

    def request_checkpoint(self, final: bool = False) -> bool:
        """Ask the agent for its state; the file is written when it arrives. False if not possible now."""
        if not self.schedule.want(final):
            return False
        if not self._save.service_is_ready():
            self.get_logger().warning(f"no agent answers {self.topics.agent_save}; checkpoint skipped")
            self.checkpoint_errors += 1
            self.schedule.unavailable(final)
            return False
        self.schedule.asked(final)
        # The counters when asked, not when the state arrives: the bridge may have moved on meanwhile
        # (it runs on its own thread or process), and the checkpoint is named and resumed by them.
        last = self.recorder.last
        self._asked_meta = {
            "steps": self.steps,
            "episodes": self.episodes,
            "next_episode": (last.episode + 1) if last else self.next_episode,
        }
        fut = self._save.call_async(Trigger.Request())
        fut.add_done_callback(self._on_save_answer)
        return True

    @property
    def role_failure(self) -> str:
        """With ``exclusive_roles``: the second publisher that stopped the recording ("" if none)."""
        return self.roles.conflict if self.roles.fatal else ""

    def _check_checkpoint_timeout(self) -> None:
        self.roles.check()
        self._maybe_final()
        if self.schedule.timed_out():
            self.checkpoint_errors += 1
            self.get_logger().error(
                f"no agent state on {self.topics.agent_state} {self.cfg.checkpoint_timeout_s} s after asking; "
                "checkpoint skipped (is the agent alive?)"
            )
            self._settled()

    def _settled(self) -> None:
        """The checkpoint asked for is written or given up; a final one queued meanwhile is asked for."""
        if self.schedule.settled():
            self.request_checkpoint(final=True)

    def _on_save_answer(self, fut: Any) -> None:
        res = fut.result()
        if res is None or not res.success:
            self.checkpoint_errors += 1
            self.get_logger().error(f"the agent could not save: {getattr(res, 'message', 'no answer')}")
            self._settled()

    def _on_state(self, msg: UInt8MultiArray) -> None:
        if not self.schedule.in_flight:
            return  # a latched state from before: not asked for
        data = bytes(msg.data)
        try:
            # The trainer's own counters ride in the checkpoint, so that resume restores them too.
            meta = dict(self._asked_meta)
            env = Envelope.unpack(data).with_trainer(meta)
            data = env.pack()
            metric = self.recorder.best_value(self.cfg.best_metric)
            self.store.save(
                meta["steps"],
                data,
                {
                    **meta,
                    "algo": env.algo,
                    "env": self.spec.env if self.spec else None,
                    "versions": package_versions(),
                    "trainer_config": dataclasses.asdict(self.cfg),
                },
                metric=metric,
                higher_is_better=self.cfg.best_mode == "max",
            )
            self.checkpoints_written += 1
        except (CheckpointError, OSError) as exc:
            self.checkpoint_errors += 1
            self.get_logger().error(f"checkpoint not written: {exc}")
        finally:
            self._settled()

    def _on_reward(self, msg: Float64MultiArray) -> None:
        if self.role_failure:
            return  # exclusive_roles: another publisher on the spec or reward topic; recording stopped
        if self.spec is None or self.csv is None:
            if len(self._early) < EARLY_LIMIT:
                self._early.append(msg)  # decoded once the (latched) spec arrives
            else:
                self.drops_no_spec += 1
            return
        try:
            rew = codecs.decode_reward(msg, self.spec)
        except ContractError as exc:
            self.drops[exc.kind] += 1
            self.get_logger().warning(f"dropped reward ({exc.kind}): {exc.reason}", throttle_duration_sec=1.0)
            return
        dropped = self.recorder.add(rew, self.node_stats.get("agent", {}))
        if dropped:
            self.drops[dropped] += 1
            return
        if self.schedule.periodic_due(self.steps):
            self.request_checkpoint()
        self._maybe_final()

    def record_problem(self) -> str:
        """Why this run's record is incomplete: no step recorded, or fewer than the bridge reported
        (beyond its last one); empty when complete."""
        if self.run_steps == 0:
            return (
                f"recorded no step: no reward came on {self.topics.reward} (is a bridge running on {self.topics.ns}?)"
            )
        try:
            reported = int(float(self.node_stats.get("bridge", {}).get("steps", "0")))
        except ValueError:
            reported = 0
        return record_gap(self.run_steps, reported)

    def summary(self) -> dict[str, Any]:
        """Totals of the run so far."""
        return {
            "env": self.spec.env if self.spec else None,
            "ns": self.topics.ns,
            "run_dir": str(self.run_dir),
            **self.recorder.summary(),
            "wall_s": round(time.monotonic() - self._started, 3),
            "checkpoints_written": self.checkpoints_written,
            "checkpoint_errors": self.checkpoint_errors,
            "resumed_from": self.resumed_from,
            "trainer_drops": {**{k: v for k, v in self.drops.items()}, "no_spec": self.drops_no_spec},
            **self.roles.stats(),
            "node_stats": self.node_stats,
        }

    def finalize(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Write summary.json (atomically) and close metrics.csv; safe to call twice."""
        data = {**self.summary(), **(extra or {})}
        if not self._finalized:
            write_json_atomic(self.run_dir / "summary.json", data)
            if self.csv is not None:
                self.csv.close()
            if self.eval_csv is not None:
                self.eval_csv.close()
            if self.tb is not None:
                self.tb.close()
            self._finalized = True
        return data


def main(args: list[str] | None = None) -> int:
    """Run a trainer node alone: ``cea-trainer --ros-args -p ns:=fake -p run_dir:=runs/x``.

    On SIGINT / SIGTERM it writes summary.json before exiting.
    """

    def on_exit(node: TrainerNode, spin_until: Any) -> None:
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
