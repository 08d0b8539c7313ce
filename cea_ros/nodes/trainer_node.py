"""The trainer node: the only node that writes files.

It follows the reward topic, adds up each episode (deduplicated by (episode, step)), writes one
row per finished episode to ``run_dir/metrics.csv`` and, on :meth:`TrainerNode.finalize`,
``run_dir/summary.json`` with the totals and the latest stats of every node.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String

from cea_ros.recording import EpisodeAccumulator, MetricsCsv, write_json_atomic
from msgs_py import codecs
from msgs_py.codecs import StepId
from msgs_py.errors import REJECT_KINDS, ContractError
from msgs_py.params import declare_config
from msgs_py.runtime import run_node_main
from msgs_py.spec import EnvSpec
from msgs_py.topics import HOT_QOS, REWARD_QOS, SPEC_QOS, STATS_QOS, Topics

EARLY_LIMIT = 10_000
"""Rewards kept while the spec has not arrived yet (beyond that they are dropped and counted)."""


@dataclass(frozen=True)
class TrainerConfig:
    """Parameters of the trainer node (each is a ROS parameter of the same name)."""

    ns: str = ""
    """Namespace of the entity's topics (the bridge's namespace); required."""
    run_dir: str = "runs/latest"
    """Folder for metrics.csv and summary.json (created if missing)."""

    def __post_init__(self) -> None:
        if not self.ns:
            raise ValueError("ns is empty: set -p ns:=<namespace of the bridge> (e.g. fake, ego, a signal id)")
        if not self.run_dir:
            raise ValueError("run_dir is empty: set -p run_dir:=<folder for metrics.csv and summary.json>")


class TrainerNode(Node):
    """Records episodes from the reward topic; writes metrics.csv and summary.json."""

    def __init__(self, config: dict[str, Any] | None = None, **node_kwargs: Any) -> None:
        super().__init__("trainer", **node_kwargs)
        self.cfg = declare_config(self, TrainerConfig, config)
        self.topics = Topics.of(self.cfg.ns)
        self.run_dir = Path(self.cfg.run_dir)
        self.spec: EnvSpec | None = None
        self.csv: MetricsCsv | None = None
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
        self._last: StepId | None = None
        self._started = time.monotonic()
        self._episode_started = self._started
        self._finalized = False
        self._early: list[Float64MultiArray] = []  # rewards that came before the spec

    def _on_spec(self, msg: String) -> None:
        try:
            spec = codecs.decode_spec(msg)
        except ContractError as exc:
            self.drops[exc.kind] += 1
            self.get_logger().warning(f"dropped spec ({exc.kind}): {exc.reason}")
            return
        if self.spec is None:
            self.spec = spec
            self.csv = MetricsCsv(self.run_dir, spec.metric_names)
            self.get_logger().info(f"recording {spec.env} on {self.topics.ns} into {self.run_dir}")
            early, self._early = self._early, []
            for m in early:
                self._on_reward(m)

    def _on_stats(self, msg: DiagnosticArray) -> None:
        self.node_stats.update(codecs.decode_stats(msg))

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
                    f"joined episode {rew.episode} at step {rew.step}: it is not recorded in metrics.csv")
        self._last = rew.id
        self.steps += 1
        self._acc.add(rew.reward, rew.fallback, rew.metrics)
        if rew.done:
            if self._acc.partial:
                self._skip_partial(f"episode {rew.episode} was joined late")
            else:
                self._write_episode(rew.metrics)

    def _skip_partial(self, why: str) -> None:
        self.partial_episodes += 1
        self.get_logger().warning(f"{why}; not recorded")
        self._acc = None

    def _write_episode(self, last_metrics: dict[str, float]) -> None:
        assert self._acc is not None and self.csv is not None and self.spec is not None
        acc = self._acc
        metrics = acc.metric_means()
        for name in self.spec.episode_metrics:  # episode-valued metrics: the value on the last step
            metrics[name] = last_metrics.get(name, float("nan"))
        row = {
            "episode": acc.episode, "step": self.steps, "return": acc.ret, "length": acc.length,
            "wall_s": round(time.monotonic() - self._episode_started, 4), "fallbacks": acc.fallbacks,
            **metrics,
        }
        self.csv.write(row)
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
            "wall_s": round(time.monotonic() - self._started, 3),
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
            self._finalized = True
        return data


def main(args: list[str] | None = None) -> int:
    """Run a trainer node alone: ``cea-trainer --ros-args -p ns:=fake -p run_dir:=runs/x``.

    On SIGINT / SIGTERM it writes summary.json before exiting.
    """
    return run_node_main("cea-trainer", TrainerNode, args, on_exit=lambda n, _spin: n.finalize())


if __name__ == "__main__":
    raise SystemExit(main())
