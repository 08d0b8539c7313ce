"""The trainer node's logic without ROS: the run folder's files (metrics, scalars, checkpoints,
summary), the episode recorder and the checkpoint schedule. The node
(``cea_ros/nodes/trainer_node.py``) only decodes, calls this, and moves bytes over its topics and
the agent's save service. Tested without ROS in tests/unit/test_trainer_session.py.
"""

from __future__ import annotations

import dataclasses
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cea_ros.checkpoint_schedule import CheckpointScheduler
from cea_ros.core.checkpoint import CheckpointError, Envelope
from cea_ros.core.schedule import EvalSchedule
from cea_ros.episode_recorder import EpisodeRecorder, record_gap
from cea_ros.nodes.trainer_config import FINAL_WAIT_S, TrainerConfig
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
from msgs_py.codecs import Reward
from msgs_py.errors import REJECT_KINDS
from msgs_py.seal import RESTORE, STATE, RunSeal, SealError, is_sealed
from msgs_py.spec import EnvSpec, foreign_spec
from node_common.logs import Throttle

Log = Callable[[str], None]
"""A logger method (the node passes its rclpy logger's)."""


class TrainerSession:
    """One run folder being recorded; ``warn``/``error``/``info`` log."""

    def __init__(self, cfg: TrainerConfig, warn: Log, error: Log, info: Log, seal: RunSeal | None = None) -> None:
        if cfg.resume and cfg.checkpoint_file:
            raise ValueError("give resume or checkpoint_file, not both")
        self.cfg = cfg
        self.seal = seal  # the run token's: the restore goes out sealed, only a sealed state comes in
        self._warn, self._error, self._info = warn, error, info
        self.run_dir = Path(cfg.run_dir)
        self.spec: EnvSpec | None = None
        self.csv: MetricsCsv | None = None
        self.eval_csv: MetricsCsv | None = None
        self.tb: ScalarWriter | None = None
        self.store = CheckpointStore(self.run_dir, cfg.keep_last)
        swept = self.store.sweep()  # the trainer is the folder's one writer
        if swept:
            warn(f"removed {swept} temporary file(s) an interrupted checkpoint write left in {self.store.dir}")
        self.drops: dict[str, int] = {k: 0 for k in (*REJECT_KINDS, "after_final")}
        self.drops_no_spec = 0
        self.spec_mismatch = 0
        self.node_stats: dict[str, dict[str, str]] = {}
        self.checkpoints_written = 0
        self.checkpoint_errors = 0
        self.refused_state = 0  # agent states refused for their seal (run token) or as replays
        self._state_actions = 0  # the agent's action count in the last state written
        self._throttle = Throttle()  # the refusals a flood can repeat are logged once a second
        self.resumed_from = ""
        self.next_episode = 0  # episode id the bridge starts at (after a resume: the checkpoint's + 1)
        self.restore_bytes: bytes | None = None  # what the node serves on agent/restore
        self._asked_meta: dict[str, int] = {}
        self._asked_wall_s = 0.0
        """Seconds from this trainer's start (this sitting's, on a resume) to the checkpoint's asking."""
        self._started = time.monotonic()
        self._sitting = uuid.uuid4().hex[:12]  # tells this sitting's checkpoints from a resumed run's others
        self._finalized = False
        steps = episodes = 0
        if cfg.resume:
            steps, episodes = self._resume()
        elif cfg.checkpoint_file:
            path = Path(cfg.checkpoint_file)
            self.restore_bytes = read_checkpoint_file(path)
            self.resumed_from = str(path)
        if seal is not None and self.restore_bytes is not None:
            self.restore_bytes = seal.seal(RESTORE, self.restore_bytes)
        self.recorder = EpisodeRecorder(EvalSchedule(cfg.eval_every), warn, steps=steps, episodes=episodes)
        self.schedule = CheckpointScheduler(cfg.checkpoint_every, cfg.checkpoint_timeout_s, FINAL_WAIT_S, steps)

    def _resume(self) -> tuple[int, int]:
        info, env, data, skipped = resume_point(self.run_dir, Envelope.unpack)
        for why in skipped:
            self._error(f"checkpoint skipped: {why}")
        meta = env.trainer
        self._state_actions = int(env.node.get("actions", 0))
        self.next_episode = meta.get("next_episode", 0)
        self.resumed_from, self.restore_bytes = str(info.path), data
        steps, episodes = meta.get("steps", 0), meta.get("episodes", 0)
        self._info(f"resuming from {info.path.name}: step {steps}, episode {self.next_episode}")
        return int(steps), int(episodes)

    def on_spec(self, spec: EnvSpec) -> bool:
        """Open the run's files for the first spec (True when recording starts now); a different
        later spec is refused, logged naming both, and counted (``spec_mismatch``); a spec of another
        stream than the configured (or the bound) one is dropped as ``foreign``."""
        foreign = foreign_spec(spec, self.cfg.stream or (self.spec.stream if self.spec else None), "the spec topic")
        if foreign:
            self.drops["foreign"] += 1
            if self._throttle.ready("foreign_spec"):
                self._warn(f"dropped ({foreign})")
            return False
        if self.spec is not None:
            if spec != self.spec:
                self.spec_mismatch += 1
                self._error(
                    f"a different spec arrived ({spec.env}, obs {spec.obs_size}) while recording "
                    f"({self.spec.env}, obs {self.spec.obs_size}); ignored"
                )
            return False
        try:
            if self.cfg.resume:
                keep_rows_before(self.run_dir / "metrics.csv", self.next_episode)
            self.csv = MetricsCsv(self.run_dir, spec.metric_names)
            if self.cfg.eval_every:
                self.eval_csv = MetricsCsv(self.run_dir, spec.metric_names, filename="eval.csv")
            self.tb = ScalarWriter(self.run_dir)
        except (ValueError, OSError) as exc:
            self._error(f"not recording {spec.env}: {exc}")
            return False
        self.spec = spec
        self.recorder.bind(spec.episode_metrics, self.csv, self.eval_csv, self.tb)
        self._info(f"recording {spec.env} into {self.run_dir}")
        return True

    def on_reward(self, rew: Reward) -> bool:
        """Record a decoded reward; True when a periodic checkpoint is due now. A reward that arrives
        once the final checkpoint was asked for is counted (``after_final``) and not recorded: the
        run's record then ends where its final checkpoint does, and a resume goes on from both (a
        killed bridge's last rewards can trail the trainer's final request under load)."""
        if self.schedule.final_asked:
            self.drops["after_final"] += 1
            return False
        dropped = self.recorder.add(rew, self.node_stats.get("agent", {}))
        if dropped:
            self.drops[dropped] += 1
            return False
        return self.schedule.periodic_due(self.recorder.steps)

    def bridge_steps(self) -> int:
        """The steps the bridge's last stats reported (0 if none or unreadable)."""
        try:
            return int(float(self.node_stats.get("bridge", {}).get("steps", "0")))
        except ValueError:
            return 0

    def on_stats(self, stats: dict[str, dict[str, str]]) -> None:
        """Keep every node's latest stats (of this run's stream: another stack's bridge must not end
        this run); tell the schedule when the bridge has finished."""
        stream = self.cfg.stream or (self.spec.stream if self.spec else None)
        mine = {k: v for k, v in stats.items() if stream is None or v.get("stream", "") == stream}
        self.drops["foreign"] += len(stats) - len(mine)
        self.node_stats.update(mine)
        if self.node_stats.get("bridge", {}).get("state", "") in ("finished", "stopped"):
            self.schedule.bridge_finished(self.bridge_steps())

    # ------------------------------------------------------------ checkpoints

    def asked(self, final: bool) -> None:
        """A checkpoint was asked for now: its counters are taken now, not when the state arrives
        (the bridge may move on meanwhile; the file is named and resumed by them)."""
        self.schedule.asked(final)
        last = self.recorder.last
        self._asked_meta = {
            "steps": self.recorder.steps,
            "episodes": self.recorder.episodes,
            "next_episode": (last.episode + 1) if last else self.next_episode,
        }
        self._asked_wall_s = round(time.monotonic() - self._started, 3)

    def failed(self, why: str) -> None:
        """A checkpoint could not be asked for or was not answered: counted and logged."""
        self.checkpoint_errors += 1
        self._error(why)

    def save_state(self, data: bytes) -> bool:
        """Write the agent's state that was asked for, with the trainer's counters in it. False
        (counted, logged) when its seal refuses it or it is older than the last one written (a
        replay): that was not the agent's answer, keep waiting."""
        try:
            data = self._unseal(data)
        except SealError as exc:
            return self._refuse_state(str(exc))
        try:
            meta = dict(self._asked_meta)
            env = Envelope.unpack(data).with_trainer(meta)
            actions = int(env.node.get("actions", 0))
            if actions < self._state_actions:
                return self._refuse_state(
                    f"it is older than the last one written ({actions} actions < {self._state_actions}): a replay?"
                )
            self._state_actions = actions
            self.store.save(
                meta["steps"],
                env.pack(),
                {
                    **meta,
                    "trainer_wall_s": self._asked_wall_s,
                    "trainer_sitting": self._sitting,
                    "algo": env.algo,
                    "env": self.spec.env if self.spec else None,
                    "versions": package_versions(),
                    "trainer_config": dataclasses.asdict(self.cfg),
                },
                metric=self.recorder.best_value(self.cfg.best_metric),
                higher_is_better=self.cfg.best_mode == "max",
            )
            self.checkpoints_written += 1
        except (CheckpointError, OSError) as exc:
            self.failed(f"checkpoint not written: {exc}")
        return True

    def _refuse_state(self, why: str) -> bool:
        self.refused_state += 1
        if self._throttle.ready("refused_state"):
            self._error(f"agent state refused: {why}")
        return False

    def _unseal(self, data: bytes) -> bytes:
        if self.seal is not None:
            return self.seal.open(STATE, data)
        if is_sealed(data):
            raise SealError("sealed with a run token: give this trainer the agent's run_token_file")
        return data

    # ------------------------------------------------------------ the end

    def record_problem(self, reward_topic: str) -> str:
        """Why this run's record is incomplete: no step recorded, or fewer than the bridge reported
        (beyond its last one); empty when complete."""
        if self.recorder.run_steps == 0:
            return f"recorded no step: no reward came on {reward_topic} (is a bridge running?)"
        return record_gap(self.recorder.run_steps, self.bridge_steps())

    def summary(self) -> dict[str, Any]:
        """Totals of the run so far."""
        return {
            "env": self.spec.env if self.spec else None,
            "run_dir": str(self.run_dir),
            **self.recorder.summary(),
            "wall_s": round(time.monotonic() - self._started, 3),
            "checkpoints_written": self.checkpoints_written,
            "checkpoint_errors": self.checkpoint_errors,
            "resumed_from": self.resumed_from,
            "trainer_drops": {**self.drops, "no_spec": self.drops_no_spec},
            "spec_mismatch": self.spec_mismatch,
            "refused_state": self.refused_state,
            "sealed": self.seal is not None,
            "node_stats": self.node_stats,
        }

    def finalize(self, data: dict[str, Any]) -> None:
        """Write ``data`` as summary.json (atomically) and close the files; once."""
        if self._finalized:
            return
        write_json_atomic(self.run_dir / "summary.json", data)
        for f in (self.csv, self.eval_csv, self.tb):
            if f is not None:
                f.close()
        self._finalized = True
