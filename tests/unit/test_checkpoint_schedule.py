"""The trainer's checkpoint scheduling and episode accounting, with a fake clock and no ROS."""

from __future__ import annotations

import numpy as np

from cea_ros.checkpoint_schedule import CheckpointScheduler, State
from cea_ros.core.schedule import EvalSchedule
from cea_ros.episode_recorder import EpisodeRecorder, held_one_green
from msgs_py.codecs import Reward


class Clock:
    def __init__(self) -> None:
        self.t = 50.0

    def __call__(self) -> float:
        return self.t


def test_periodic_checkpoints_every_n_steps_and_after_a_resume() -> None:
    s = CheckpointScheduler(every=100, timeout_s=10.0, final_wait_s=2.0)
    assert [n for n in range(1, 401) if s.periodic_due(n)] == [100, 200, 300, 400]
    resumed = CheckpointScheduler(every=100, timeout_s=10.0, final_wait_s=2.0, start_steps=250)
    assert [n for n in range(251, 501) if resumed.periodic_due(n)] == [300, 400, 500]
    assert not any(CheckpointScheduler(0, 10.0, 2.0).periodic_due(n) for n in range(1, 1000))


def test_one_in_flight_and_a_final_queued_behind_it() -> None:
    s = CheckpointScheduler(every=10, timeout_s=10.0, final_wait_s=2.0)
    assert s.want(final=False)
    s.asked(final=False)
    assert s.state is State.IN_FLIGHT and not s.want(final=False)
    assert not s.want(final=True) and s.state is State.IN_FLIGHT_FINAL_QUEUED
    assert s.settled() is True and s.state is State.IDLE  # the caller now asks for the final one
    assert s.want(final=True)
    s.asked(final=True)
    assert not s.want(final=True) and s.state is State.IN_FLIGHT_FINAL
    assert s.settled() is False and s.done


def test_final_waits_for_the_reported_steps_or_the_wait() -> None:
    clock = Clock()
    s = CheckpointScheduler(every=0, timeout_s=10.0, final_wait_s=2.0, now=clock)
    assert not s.final_ready(5)  # the bridge has not said it is done
    s.bridge_finished(40)
    s.bridge_finished(99)  # later reports do not move the target
    assert not s.final_ready(39)
    assert s.final_ready(40) and not s.final_ready(40)  # once
    s2 = CheckpointScheduler(every=0, timeout_s=10.0, final_wait_s=2.0, now=clock)
    s2.bridge_finished(40)
    clock.t += 1.99
    assert not s2.final_ready(10)
    clock.t += 1.0
    assert not s2.final_ready(12)  # still catching up: the wait starts again from the last progress
    clock.t += 1.99
    assert not s2.final_ready(12)
    clock.t += 0.01
    assert s2.final_ready(12)


def test_timeout_and_unavailable_agent() -> None:
    clock = Clock()
    s = CheckpointScheduler(every=10, timeout_s=5.0, final_wait_s=2.0, now=clock)
    assert not s.timed_out()
    s.asked(final=False)
    clock.t += 5.0
    assert not s.timed_out()
    clock.t += 0.01
    assert s.timed_out()
    s.settled()
    s.unavailable(final=False)
    assert s.state is State.IDLE
    s.unavailable(final=True)
    assert s.done
    s3 = CheckpointScheduler(every=10, timeout_s=5.0, final_wait_s=2.0)
    s3.finish()
    assert s3.done


class Sink:
    def __init__(self) -> None:
        self.rows: list[dict] = []
        self.scalars_at: list[tuple[int, dict]] = []

    def write(self, row: dict) -> None:
        self.rows.append(row)

    def scalars(self, step: int, values: dict) -> None:
        self.scalars_at.append((step, values))


def rew(e: int, t: int, r: float, done: bool = False, **metrics: float) -> Reward:
    return Reward(e, t, r, False, done, False, float(t), np.array([0.0]), dict(metrics))


def make_recorder(eval_every: int = 0, **kw) -> tuple[EpisodeRecorder, Sink, Sink, Sink, list[str]]:
    warnings: list[str] = []
    csv, eval_csv, tb = Sink(), Sink(), Sink()
    rec = EpisodeRecorder(EvalSchedule(eval_every), warnings.append, **kw)
    rec.bind(("total",), csv, eval_csv if eval_every else None, tb)
    return rec, csv, eval_csv, tb, warnings


def test_recorder_rows_duplicates_and_episode_metrics() -> None:
    rec, csv, _, tb, _ = make_recorder()
    assert rec.add(rew(0, 0, 1.0, q=2.0, total=5.0), {}) is None
    assert rec.add(rew(0, 0, 1.0), {}) == "duplicate"
    assert rec.add(rew(0, 1, 2.0, True, q=4.0, total=7.0), {"loss_td": "0.5", "loss_bad": "x"}) is None
    assert rec.add(rew(0, 1, 2.0, True), {}) == "duplicate"
    assert rec.add(rew(0, 0, 2.0), {}) == "stale"
    assert rec.steps == 2 == rec.run_steps and rec.episodes == 1 and rec.returns == [3.0]
    row = csv.rows[0]
    got = (row["episode"], row["step"], row["return"], row["length"], row["q"], row["total"])
    assert got == (0, 2, 3.0, 2, 3.0, 7.0)
    step, scalars = tb.scalars_at[0]
    assert step == 2 and scalars["episode/return"] == 3.0 and scalars["agent/td"] == 0.5 and "agent/bad" not in scalars
    assert rec.best_value("return") == 3.0 and rec.best_value("missing") is None


def test_recorder_skips_partial_episodes_and_splits_evaluation() -> None:
    rec, csv, _, _, warnings = make_recorder(steps=100, episodes=7)
    rec.add(rew(3, 4, 1.0), {})  # joined late
    rec.add(rew(3, 5, 1.0, True), {})
    rec.add(rew(4, 0, 1.0), {})  # left without its final step
    rec.add(rew(5, 0, 1.0, True), {})
    assert rec.partial_episodes == 2 and len(warnings) == 3 and [r["episode"] for r in csv.rows] == [5]
    assert rec.steps == 104 and rec.run_steps == 4 and rec.episodes == 8
    rec, csv, eval_csv, tb, _ = make_recorder(eval_every=2)
    schedule = EvalSchedule(2)
    for e in range(4):
        rec.add(rew(e, 0, float(e), True), {})
    evals = [e for e in range(4) if schedule.is_eval(e)]
    assert evals and [r["episode"] for r in eval_csv.rows] == evals
    assert [r["episode"] for r in csv.rows] == [e for e in range(4) if e not in evals]
    assert rec.episodes == len(csv.rows) and rec.summary()["eval_episodes"] == eval_csv.rows
    assert any(k.startswith("eval/") for _, v in tb.scalars_at for k in v)


def test_an_episode_whose_signal_never_switched_is_warned_about_and_counted() -> None:
    warnings: list[str] = []
    csv = Sink()
    rec = EpisodeRecorder(EvalSchedule(0), warnings.append)
    rec.bind(("switches_per_hour", "longest_green_s"), csv, None, None)
    held = {"switches_per_hour": 0.0, "longest_green_s": 10.0}
    rec.add(rew(0, 0, -1.0, mean_waiting_time=3.0, **held), {})
    rec.add(rew(0, 1, -1.0, True, mean_waiting_time=5.0, **held), {})
    assert rec.unswitched_episodes == 1 and rec.summary()["unswitched_episodes"] == 1
    assert len(warnings) == 1 and "training episode 0: the signal never switched (one green held 10 s)" in warnings[0]
    assert "mean wait 4.0 s" in warnings[0]
    rec.add(rew(1, 0, -1.0, mean_waiting_time=3.0, switches_per_hour=0.0), {})  # switched on the last step
    rec.add(rew(1, 1, -1.0, True, mean_waiting_time=3.0, switches_per_hour=360.0, longest_green_s=5.0), {})
    rec.add(rew(2, 0, 0.0, mean_waiting_time=0.0, **held), {})  # nobody waited: nothing to switch for
    rec.add(rew(2, 1, 0.0, True, mean_waiting_time=0.0, **held), {})
    assert rec.unswitched_episodes == 1 and len(warnings) == 1 and len(csv.rows) == 3
    assert held_one_green({"episode": 3, "return": 1.0}) == ""  # no signal in the row: never flagged
