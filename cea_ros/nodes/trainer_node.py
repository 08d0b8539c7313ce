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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String, UInt8MultiArray
from std_srvs.srv import Trigger

from cea_ros.core.checkpoint import CheckpointError, pack_state, unpack_state
from cea_ros.core.schedule import EvalSchedule
from cea_ros.recording import (
    CheckpointStore,
    EpisodeAccumulator,
    MetricsCsv,
    ScalarWriter,
    keep_rows_before,
    package_versions,
    resume_point,
    write_json_atomic,
)
from msgs_py import codecs
from msgs_py.codecs import StepId
from msgs_py.errors import REJECT_KINDS, ContractError
from msgs_py.spec import EnvSpec
from msgs_py.topics import REWARD_QOS, SPEC_QOS, STATE_QOS, STATS_QOS, Topics
from node_common.params import declare_config
from node_common.runtime import run_node_main

EARLY_LIMIT = 10_000
"""Rewards kept while the spec has not arrived yet (beyond that they are dropped and counted)."""
FINAL_WAIT_S = 2.0
"""Longest wait, once the bridge says it is done, for the rewards of the steps it reported."""


@dataclass(frozen=True)
class TrainerConfig:
    """Parameters of the trainer node (each is a ROS parameter of the same name)."""

    ns: str = ""
    """Namespace of the entity's topics (the bridge's namespace); required."""
    run_dir: str = "runs/latest"
    """Folder for metrics.csv, summary.json and checkpoints/ (created if missing)."""
    checkpoint_every: int = 0
    """Ask the agent for a checkpoint every N recorded steps (0 = only the final one)."""
    final_checkpoint: bool = True
    """Ask for a checkpoint when the bridge reports it finished or stopped, and on shutdown."""
    keep_last: int = 3
    """Step checkpoints kept on disk (best.ckpt is kept besides)."""
    best_metric: str = "return"
    """Episode column that picks best.ckpt: ``return`` or one of the env's metric names."""
    best_mode: str = "max"
    """``max`` (higher is better, e.g. return) or ``min`` (e.g. an average delay)."""
    eval_every: int = 0
    """The agent's eval_every: its evaluation episodes go to eval.csv (and eval/ scalars), not to
    metrics.csv, the returns or best.ckpt. 0 = no evaluation."""
    checkpoint_file: str = ""
    """Serve this checkpoint file on agent/restore (deployment: an inference-only agent)."""
    checkpoint_timeout_s: float = 10.0
    """Give up on a checkpoint the agent has not delivered after this long (it may be dead)."""
    resume: bool = False
    """Continue the run in run_dir: serve its newest valid checkpoint on agent/restore, keep the
    counters, and append to metrics.csv (rows after that checkpoint are dropped: that work is lost)."""

    def __post_init__(self) -> None:
        if not self.ns:
            raise ValueError("ns is empty: set -p ns:=<namespace of the bridge> (e.g. fake, ego, a signal id)")
        if not self.run_dir:
            raise ValueError("run_dir is empty: set -p run_dir:=<folder for metrics.csv and summary.json>")
        if self.checkpoint_every < 0 or self.keep_last < 1:
            raise ValueError("checkpoint_every must be >= 0 (0 = final only) and keep_last >= 1")
        if self.eval_every < 0:
            raise ValueError(f"eval_every must be >= 0 (0 = no evaluation), got {self.eval_every}")
        if not self.checkpoint_timeout_s > 0:
            raise ValueError(f"checkpoint_timeout_s must be > 0, got {self.checkpoint_timeout_s}")
        if self.best_mode not in ("max", "min"):
            raise ValueError(f"best_mode {self.best_mode!r} is not valid; choose max or min")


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
        self._eval = EvalSchedule(self.cfg.eval_every)
        self.eval_rows: list[dict[str, Any]] = []
        self.create_subscription(String, self.topics.spec, self._on_spec, SPEC_QOS)
        self.create_subscription(Float64MultiArray, self.topics.reward, self._on_reward, REWARD_QOS)
        self.create_subscription(DiagnosticArray, self.topics.stats, self._on_stats, STATS_QOS)

        self.steps = 0
        self.episodes = 0
        self.returns: list[float] = []
        self.rows: list[dict[str, Any]] = []
        self.last_row: dict[str, Any] = {}
        self.drops: dict[str, int] = {k: 0 for k in REJECT_KINDS}
        self.drops_no_spec = 0
        self.partial_episodes = 0
        self.node_stats: dict[str, dict[str, str]] = {}
        self._acc: EpisodeAccumulator | None = None
        self._acc_eval = False
        self._last: StepId | None = None
        self._started = time.monotonic()
        self._episode_started = self._started
        self._finalized = False
        self.done = False  # the final checkpoint is written (or could not be)

        self.store = CheckpointStore(self.run_dir, self.cfg.keep_last)
        self.checkpoints_written = 0
        self.checkpoint_errors = 0
        self.resumed_from: str = ""
        self.next_episode = 0  # episode id the bridge starts at (after a resume: the checkpoint's + 1)
        self._awaiting_state = False
        self._awaiting_final = False
        self._final_queued = False  # a final checkpoint was asked for while another was in flight
        self._asked_meta: dict[str, int] = {}
        self.run_steps = 0  # rewards recorded in this run (steps also counts the resumed ones)
        self._final_due_steps: int | None = None  # the bridge's step count when it said it is done
        self._final_due_at = 0.0
        self._final_requested = False
        self._next_checkpoint = self.cfg.checkpoint_every or 0
        self._save = self.create_client(Trigger, self.topics.agent_save)
        self.create_subscription(UInt8MultiArray, self.topics.agent_state, self._on_state, STATE_QOS)
        self._restore_pub = self.create_publisher(UInt8MultiArray, self.topics.agent_restore, STATE_QOS)
        self._asked_at = 0.0
        self.create_timer(0.5, self._check_checkpoint_timeout, clock=Clock(clock_type=ClockType.STEADY_TIME))
        if self.cfg.resume and self.cfg.checkpoint_file:
            raise ValueError("give resume or checkpoint_file, not both")
        if self.cfg.resume:
            self._resume()
        elif self.cfg.checkpoint_file:
            self._serve_file(Path(self.cfg.checkpoint_file))
        self._early: list[Float64MultiArray] = []  # rewards that came before the spec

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
            self.get_logger().info(f"recording {spec.env} on {self.topics.ns} into {self.run_dir}")
            early, self._early = self._early, []
            for m in early:
                self._on_reward(m)

    def _on_stats(self, msg: DiagnosticArray) -> None:
        self.node_stats.update(codecs.decode_stats(msg))
        bridge_state = self.node_stats.get("bridge", {}).get("state", "")
        if bridge_state in ("finished", "stopped") and not self._final_requested:
            self._final_requested = True
            try:
                self._final_due_steps = int(float(self.node_stats["bridge"].get("steps", "0")))
            except ValueError:
                self._final_due_steps = 0
            self._final_due_at = time.monotonic()
            self._maybe_final()

    def _maybe_final(self) -> None:
        """Take the final checkpoint once every step the bridge reported has been recorded (the
        stats and the last rewards travel on different topics), or after FINAL_WAIT_S without them."""
        if self._final_due_steps is None:
            return
        if self.run_steps < self._final_due_steps and time.monotonic() - self._final_due_at < FINAL_WAIT_S:
            return
        self._final_due_steps = None
        if self.cfg.final_checkpoint:
            self.request_checkpoint(final=True)
        else:
            self.done = True

    # ------------------------------------------------------------ checkpoints

    def _resume(self) -> None:
        info, state, data, skipped = resume_point(self.run_dir, unpack_state)
        for why in skipped:
            self.get_logger().error(f"checkpoint skipped: {why}")
        meta = state.get("trainer", {})
        self.steps = int(meta.get("steps", 0))
        self.episodes = int(meta.get("episodes", 0))
        self.next_episode = int(meta.get("next_episode", 0))
        self.resumed_from = str(info.path)
        self._publish_restore(data)
        self.get_logger().info(f"resuming from {info.path.name}: step {self.steps}, episode {self.next_episode}")

    def _serve_file(self, path: Path) -> None:
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ValueError(f"checkpoint file {str(path)!r} cannot be read: {exc.strerror}") from None
        try:
            unpack_state(data)
        except CheckpointError as exc:
            raise ValueError(f"checkpoint file {str(path)!r}: {exc}") from None
        self._publish_restore(data)
        self.resumed_from = str(path)
        self.get_logger().info(f"serving {path} ({len(data)} bytes) on {self.topics.agent_restore}")

    def _publish_restore(self, data: bytes) -> None:
        msg = UInt8MultiArray()
        msg.data = array.array("B", data)
        self._restore_pub.publish(msg)

    def request_checkpoint(self, final: bool = False) -> bool:
        """Ask the agent for its state; the file is written when it arrives. False if not possible now."""
        if self._awaiting_state:
            if final:  # asked for once the checkpoint in flight is settled
                self._final_queued = True
            return False
        if not self._save.service_is_ready():
            self.get_logger().warning(f"no agent answers {self.topics.agent_save}; checkpoint skipped")
            self.checkpoint_errors += 1
            if final:
                self.done = True
            return False
        self._awaiting_state = True
        self._awaiting_final = final
        self._asked_at = time.monotonic()
        # The counters when asked, not when the state arrives: the bridge may have moved on meanwhile
        # (it runs on its own thread or process), and the checkpoint is named and resumed by them.
        self._asked_meta = {
            "steps": self.steps,
            "episodes": self.episodes,
            "next_episode": (self._last.episode + 1) if self._last else self.next_episode,
        }
        fut = self._save.call_async(Trigger.Request())
        fut.add_done_callback(self._on_save_answer)
        return True

    def _check_checkpoint_timeout(self) -> None:
        self._maybe_final()
        if self._awaiting_state and time.monotonic() - self._asked_at > self.cfg.checkpoint_timeout_s:
            self.checkpoint_errors += 1
            self.get_logger().error(
                f"no agent state on {self.topics.agent_state} {self.cfg.checkpoint_timeout_s} s after asking; "
                "checkpoint skipped (is the agent alive?)"
            )
            self._settled()

    def _settled(self) -> None:
        """The checkpoint asked for is written or given up; a final one queued meanwhile is asked for."""
        self._awaiting_state = False
        if self._awaiting_final:
            self.done = True
        elif self._final_queued:
            self._final_queued = False
            self.request_checkpoint(final=True)

    def _on_save_answer(self, fut: Any) -> None:
        res = fut.result()
        if res is None or not res.success:
            self.checkpoint_errors += 1
            self.get_logger().error(f"the agent could not save: {getattr(res, 'message', 'no answer')}")
            self._settled()

    def _on_state(self, msg: UInt8MultiArray) -> None:
        if not self._awaiting_state:
            return  # a latched state from before: not asked for
        data = bytes(msg.data)
        try:
            state = unpack_state(data)
            # The trainer's own counters ride in the checkpoint, so that resume restores them too.
            meta = dict(self._asked_meta)
            state["trainer"] = meta
            data = pack_state(state)
            metric = self._best_value()
            self.store.save(
                meta["steps"],
                data,
                {
                    **meta,
                    "algo": state.get("algo"),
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

    def _best_value(self) -> float | None:
        """Mean of the best_metric column over the last (up to) 10 episodes."""
        vals = [float(r[self.cfg.best_metric]) for r in self.rows[-10:] if self.cfg.best_metric in r]
        return sum(vals) / len(vals) if vals else None

    def _on_reward(self, msg: Float64MultiArray) -> None:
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
        if self._last is not None and rew.id <= self._last:
            self.drops["duplicate" if rew.id == self._last else "stale"] += 1
            return
        if self._acc is None or self._acc.episode != rew.episode:
            if self._acc is not None:
                self._skip_partial(f"episode {self._acc.episode} ended without its final step")
            self._acc = EpisodeAccumulator(episode=rew.episode)
            self._episode_started = time.monotonic()
            if rew.step != 0:
                self._acc.partial = True
                self.get_logger().warning(
                    f"joined episode {rew.episode} at step {rew.step}: it is not recorded in metrics.csv"
                )
        self._acc_eval = self._eval.is_eval(rew.episode)  # every step, as the agent does
        self._last = rew.id
        self.steps += 1
        self.run_steps += 1
        if self._next_checkpoint and self.steps >= self._next_checkpoint:
            self._next_checkpoint += self.cfg.checkpoint_every
            self.request_checkpoint()
        self._acc.add(rew.reward, rew.fallback, rew.metrics)
        if rew.done:
            if self._acc.partial:
                self._skip_partial(f"episode {rew.episode} was joined late")
            else:
                self._write_episode(rew.metrics)
        self._maybe_final()

    def _skip_partial(self, why: str) -> None:
        self.partial_episodes += 1
        self.get_logger().warning(f"{why}; not recorded")
        self._acc = None

    def _write_episode(self, last_metrics: dict[str, float]) -> None:
        assert self._acc is not None and self.csv is not None and self.spec is not None
        acc = self._acc
        evaluating = self._acc_eval
        metrics = acc.metric_means()
        for name in self.spec.episode_metrics:  # episode-valued metrics: the value on the last step
            metrics[name] = last_metrics.get(name, float("nan"))
        row = {
            "episode": acc.episode,
            "step": self.steps,
            "return": acc.ret,
            "length": acc.length,
            "wall_s": round(time.monotonic() - self._episode_started, 4),
            "fallbacks": acc.fallbacks,
            **metrics,
        }
        if evaluating and self.eval_csv is not None:  # greedy evaluation: logged apart
            self.eval_csv.write(row)
            self.eval_rows.append(row)
            if self.tb is not None:
                self.tb.scalars(self.steps, {f"eval/{k}": v for k, v in row.items() if k not in ("episode", "step")})
            self._acc = None
            return
        self.csv.write(row)
        if self.tb is not None:  # TensorBoard: the episode, then the agent's latest diagnostics
            scalars = {f"episode/{k}": v for k, v in row.items() if k not in ("episode", "step")}
            for k, v in self.node_stats.get("agent", {}).items():
                if k.startswith("loss_"):
                    try:
                        scalars[f"agent/{k[5:]}"] = float(v)
                    except ValueError:
                        continue
            self.tb.scalars(self.steps, scalars)
        self.episodes += 1
        self.returns.append(acc.ret)
        self.last_row = row
        self.rows.append(row)
        self._acc = None

    def summary(self) -> dict[str, Any]:
        """Totals of the run so far."""
        n = len(self.returns)
        return {
            "env": self.spec.env if self.spec else None,
            "ns": self.topics.ns,
            "run_dir": str(self.run_dir),
            "steps": self.steps,
            "episodes": self.episodes,
            "partial_episode_steps": self._acc.length if self._acc else 0,
            "partial_episodes_skipped": self.partial_episodes,
            "mean_return": sum(self.returns) / n if n else None,
            "last_return": self.returns[-1] if n else None,
            "last_episode": self.last_row,
            "eval_episodes": self.eval_rows,
            "wall_s": round(time.monotonic() - self._started, 3),
            "checkpoints_written": self.checkpoints_written,
            "checkpoint_errors": self.checkpoint_errors,
            "resumed_from": self.resumed_from,
            "trainer_drops": {**{k: v for k, v in self.drops.items()}, "no_spec": self.drops_no_spec},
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

    return run_node_main("cea-trainer", TrainerNode, args, finished=lambda n: n.done, on_exit=on_exit)


if __name__ == "__main__":
    raise SystemExit(main())
