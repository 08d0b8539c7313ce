"""The trainer's episode accounting, without ROS: rewards in, one row per finished episode out.

Rewards are deduplicated by (episode, step) and added up per episode; a finished episode becomes
a row of ``metrics.csv`` (training) or ``eval.csv`` (the agent's greedy evaluation episodes) and
its TensorBoard scalars. An episode joined after its first step, or left without its final one,
is counted and not written.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol

from cea_ros.core.schedule import EvalSchedule
from cea_ros.recording import EpisodeAccumulator
from msgs_py.codecs import Reward, StepId


class RowSink(Protocol):
    """Where rows go (``MetricsCsv``)."""

    def write(self, row: dict[str, Any]) -> None:
        """Append one row."""
        ...


class ScalarSink(Protocol):
    """Where scalars go (``ScalarWriter``)."""

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """Write ``values`` at ``step``."""
        ...


class EpisodeRecorder:
    """Adds up episodes from their rewards and writes a row per finished episode. Counters are public."""

    def __init__(
        self,
        eval_schedule: EvalSchedule,
        warn: Callable[[str], None],
        steps: int = 0,
        episodes: int = 0,
        now: Callable[[], float] = time.monotonic,
    ) -> None:
        self.steps = steps  # recorded steps, the resumed ones included
        self.run_steps = 0  # recorded in this run
        self.episodes = episodes
        self.returns: list[float] = []
        self.rows: list[dict[str, Any]] = []
        self.eval_rows: list[dict[str, Any]] = []
        self.last_row: dict[str, Any] = {}
        self.partial_episodes = 0
        self.write_errors = 0  # rows or scalars a failing disk did not take (the run goes on)
        self.unswitched_episodes = 0  # episodes (training and evaluation) whose signal never switched
        self.last: StepId | None = None
        self._eval = eval_schedule
        self._warn = warn
        self._now = now
        self._acc: EpisodeAccumulator | None = None
        self._acc_eval = False
        self._episode_started = now()
        self._episode_metrics: tuple[str, ...] = ()
        self._csv: RowSink | None = None
        self._eval_csv: RowSink | None = None
        self._tb: ScalarSink | None = None

    def bind(
        self, episode_metrics: tuple[str, ...], csv: RowSink, eval_csv: RowSink | None, tb: ScalarSink | None
    ) -> None:
        """Start writing (once the spec is known): ``episode_metrics`` take their last step's value."""
        self._episode_metrics, self._csv, self._eval_csv, self._tb = episode_metrics, csv, eval_csv, tb

    @property
    def partial_steps(self) -> int:
        """Steps of the episode in progress."""
        return self._acc.length if self._acc else 0

    def add(self, rew: Reward, agent_stats: Mapping[str, str]) -> str | None:
        """Record one reward; returns the drop kind (``duplicate``, ``stale``) when it is not taken.
        ``agent_stats``: the agent's latest stats, whose ``loss_*`` go beside the episode's scalars."""
        assert self._csv is not None, "bind() first"
        if self.last is not None and rew.id <= self.last:
            return "duplicate" if rew.id == self.last else "stale"
        if self._acc is None or self._acc.episode != rew.episode:
            if self._acc is not None:
                self._skip_partial(f"episode {self._acc.episode} ended without its final step")
            self._acc = EpisodeAccumulator(episode=rew.episode)
            self._episode_started = self._now()
            if rew.step != 0:
                self._acc.partial = True
                self._warn(f"joined episode {rew.episode} at step {rew.step}: it is not recorded in metrics.csv")
        self._acc_eval = self._eval.is_eval(rew.episode)  # every step, as the agent does
        self.last = rew.id
        self.steps += 1
        self.run_steps += 1
        self._acc.add(rew.reward, rew.fallback, rew.metrics)
        if rew.done:
            if self._acc.partial:
                self._skip_partial(f"episode {rew.episode} was joined late")
            else:
                self._write_episode(rew.metrics, agent_stats)
        return None

    def _skip_partial(self, why: str) -> None:
        self.partial_episodes += 1
        self._warn(f"{why}; not recorded")
        self._acc = None

    def _write_episode(self, last_metrics: Mapping[str, float], agent_stats: Mapping[str, str]) -> None:
        assert self._acc is not None and self._csv is not None
        acc, self._acc = self._acc, None
        metrics = acc.metric_means()
        for name in self._episode_metrics:  # episode-valued metrics: the value on the last step
            metrics[name] = last_metrics.get(name, float("nan"))
        row = {
            "episode": acc.episode,
            "step": self.steps,
            "return": acc.ret,
            "length": acc.length,
            "wall_s": round(self._now() - self._episode_started, 4),
            "fallbacks": acc.fallbacks,
            **metrics,
            "pool_real": _number(agent_stats.get("loss_n_real")),
            "pool_cf": _number(agent_stats.get("loss_n_cf")),
        }
        stuck = held_one_green(row, "evaluation" if self._acc_eval else "training")
        if stuck:
            self.unswitched_episodes += 1
            self._warn(stuck)
        values = {k: float(v) for k, v in row.items() if k not in ("episode", "step", "pool_real", "pool_cf")}
        if self._acc_eval and self._eval_csv is not None:  # greedy evaluation: logged apart
            self._write(self._eval_csv.write, row)
            self.eval_rows.append(row)
            if self._tb is not None:
                self._write(self._tb.scalars, self.steps, {f"eval/{k}": v for k, v in values.items()})
            return
        self._write(self._csv.write, row)
        if self._tb is not None:  # TensorBoard: the episode, then the agent's latest diagnostics
            scalars = {f"episode/{k}": v for k, v in values.items()}
            for k, v in agent_stats.items():
                if k.startswith("loss_"):
                    try:
                        scalars[f"agent/{k[5:]}"] = float(v)
                    except ValueError:
                        continue
            self._write(self._tb.scalars, self.steps, scalars)
        self.episodes += 1
        self.returns.append(acc.ret)
        self.last_row = row
        self.rows.append(row)

    def _write(self, sink: Callable[..., None], *args: Any) -> None:
        """One write to a file; an OSError (a full disk) is counted and logged, and the run goes on
        (the row stays in memory and in summary.json's totals)."""
        try:
            sink(*args)
        except OSError as exc:
            self.write_errors += 1
            self._warn(f"a record was not written ({exc}); recording goes on in memory")

    def best_value(self, metric: str) -> float | None:
        """Mean of ``metric`` over the last (up to) 10 training episodes."""
        vals = [float(r[metric]) for r in self.rows[-10:] if metric in r]
        return sum(vals) / len(vals) if vals else None

    def summary(self) -> dict[str, Any]:
        """The episode totals of summary.json."""
        n = len(self.returns)
        return {
            "steps": self.steps,
            "run_steps": self.run_steps,
            "episodes": self.episodes,
            "partial_episode_steps": self.partial_steps,
            "partial_episodes_skipped": self.partial_episodes,
            "write_errors": self.write_errors,
            "unswitched_episodes": self.unswitched_episodes,
            "mean_return": sum(self.returns) / n if n else None,
            "last_return": self.returns[-1] if n else None,
            "last_episode": self.last_row,
            "eval_episodes": self.eval_rows,
        }


def held_one_green(row: Mapping[str, Any], kind: str = "training") -> str:
    """The warning for an episode whose signal never switched while vehicles waited; '' otherwise.

    Reads the episode row's ``switches_per_hour``, ``longest_green_s`` and ``mean_waiting_time``
    (the SUMO backend's metrics; a row without them is never flagged)."""
    try:
        switches = float(row["switches_per_hour"])
        waited = float(row.get("mean_waiting_time", 0.0))
    except (KeyError, TypeError, ValueError):
        return ""
    if switches != 0.0 or not waited > 0.0 or int(row.get("length", 2)) < 2:
        return ""
    which = f"episode {row['episode']}" if "episode" in row else f"seed {row.get('seed')}"
    return (
        f"{kind} {which}: the signal never switched (one green held "
        f"{float(row.get('longest_green_s', float('nan'))):.0f} s) while vehicles waited (mean wait {waited:.1f} s): "
        "the policy is stuck on one phase (docs/sumo_task.md, 'A learner that never switches')"
    )


RECORD_TAIL = 1
"""Steps a trainer may miss at the end of a run (the last reward of a bridge that was stopped)."""


def _number(text: str | None) -> float | str:
    """An agent stat as a number ("" when absent or not a number)."""
    try:
        return float(text) if text not in (None, "") else ""
    except ValueError:
        return ""


def record_gap(recorded: int, ran: int) -> str:
    """Why a record of ``recorded`` of the ``ran`` steps a bridge reported is incomplete: none
    recorded, or more than :data:`RECORD_TAIL` missing. Empty when complete."""
    if ran and recorded == 0:
        return f"recorded none of the {ran} steps the bridge ran"
    if ran - recorded > RECORD_TAIL:
        return f"recorded {recorded} of the {ran} steps the bridge ran: {ran - recorded} are missing"
    return ""
