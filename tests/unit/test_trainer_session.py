"""The trainer node's files and rules without ROS: record, checkpoint, resume, summary."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cea_ros.core.checkpoint import Envelope
from cea_ros.nodes.trainer_config import TrainerConfig
from cea_ros.trainer_session import TrainerSession
from msgs_py.codecs import Reward
from msgs_py.seal import RESTORE, STATE, RunSeal
from msgs_py.spec import EnvSpec

SPEC = EnvSpec(env="fake", obs_labels=("a",), action_kind="discrete", action_n=2)


def session(tmp_path: Path, logs: list[str], seal: RunSeal | None = None, **cfg: object) -> TrainerSession:
    return TrainerSession(
        TrainerConfig(ns="fake", run_dir=str(tmp_path), **cfg),  # type: ignore[arg-type]
        warn=logs.append,
        error=logs.append,
        info=logs.append,
        seal=seal,
    )


def rew(e: int, t: int, done: bool = False) -> Reward:
    return Reward(e, t, 1.0, False, done, False, float(t), np.array([0.0]), {})


def state(n: int) -> bytes:
    return Envelope("random", SPEC.to_json(), {"n": n}, {}).pack()


def test_episodes_checkpoints_and_the_summary(tmp_path: Path) -> None:
    logs: list[str] = []
    s = session(tmp_path, logs, checkpoint_every=4)
    assert s.on_spec(SPEC) and not s.on_spec(SPEC) and s.spec_mismatch == 0
    forged = EnvSpec(env="evil", obs_labels=("x", "y", "z"), action_kind="discrete", action_n=2)
    assert not s.on_spec(forged) and s.spec_mismatch == 1 and "evil, obs 3" in logs[-1]
    s.on_stats({"agent": {"loss_n_real": "6", "loss_n_cf": "2"}})  # the pool columns come from these
    due = [s.on_reward(rew(e, t, done=t == 3)) for e in range(2) for t in range(4)]
    assert due == [False, False, False, True] * 2
    assert s.on_reward(rew(1, 3, done=True)) is False and s.drops["duplicate"] == 1
    s.asked(final=False)
    s.save_state(state(1))
    s.schedule.settled()
    s.asked(final=False)
    s.save_state(b"not a checkpoint")
    assert s.checkpoints_written == 1 and s.checkpoint_errors == 1 and "checkpoint not written" in logs[-1]
    entry = json.loads((tmp_path / "checkpoints" / "manifest.json").read_text())["checkpoints"]["step-000000008.ckpt"]
    assert entry["steps"] == 8 and 0.0 <= entry["trainer_wall_s"] <= s.summary()["wall_s"]  # the asking's clock
    assert entry["trainer_sitting"] and session(tmp_path / "other", [])._sitting != entry["trainer_sitting"]
    s.on_stats({"bridge": {"state": "finished", "steps": "8"}})
    assert s.record_problem("/fake/reward") == ""
    s.finalize({**s.summary(), "extra": 1})
    out = json.loads((tmp_path / "summary.json").read_text())
    assert out["episodes"] == 2 and out["checkpoints_written"] == 1 and out["extra"] == 1
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert len(lines) == 3 and lines[0].endswith(",pool_real,pool_cf") and lines[1].endswith(",6.0,2.0")


def test_resume_serves_the_newest_checkpoint_and_keeps_its_counters(tmp_path: Path) -> None:
    logs: list[str] = []
    s = session(tmp_path, logs, checkpoint_every=4)
    s.on_spec(SPEC)
    for t in range(4):
        s.on_reward(rew(0, t, done=t == 3))
    s.asked(final=True)
    s.save_state(state(7))
    r = session(tmp_path, logs, checkpoint_every=4, resume=True)
    assert r.restore_bytes is not None and Envelope.unpack(r.restore_bytes).agent == {"n": 7}
    assert r.next_episode == 1 and r.recorder.steps == 4 and "resuming from" in logs[-1]
    assert r.record_problem("/fake/reward").startswith("recorded no step")


def test_bad_configurations_name_the_fix(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not both"):
        session(tmp_path, [], resume=True, checkpoint_file="x.ckpt")
    with pytest.raises(ValueError, match="no usable checkpoint"):
        session(tmp_path / "empty", [], resume=True)


def test_a_full_disk_keeps_the_previous_checkpoint_and_the_run_goes_on(tmp_path: Path, monkeypatch) -> None:
    import errno
    import os as os_mod

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    logs: list[str] = []
    s = session(tmp_path, logs, checkpoint_every=4)
    s.on_spec(SPEC)
    for t in range(4):
        s.on_reward(rew(0, t, done=t == 3))
    s.asked(final=False)
    s.save_state(state(1))
    s.schedule.settled()
    monkeypatch.setattr(os_mod, "fsync", full)  # from here on every file write fails
    for t in range(4):
        s.on_reward(rew(1, t, done=t == 3))  # the metrics row and scalars fail: counted, not fatal
    s.asked(final=False)
    s.save_state(state(2))
    monkeypatch.undo()
    assert s.checkpoints_written == 1 and s.checkpoint_errors == 1 and "No space left" in logs[-1]
    assert s.recorder.write_errors >= 1 and s.recorder.episodes == 2 and s.recorder.steps == 8
    assert not list((tmp_path / "checkpoints").glob(".*.tmp"))  # no torn temporary file left
    r = session(tmp_path, logs, resume=True)
    assert r.restore_bytes is not None and Envelope.unpack(r.restore_bytes).agent == {"n": 1}
    assert s.on_reward(rew(2, 0)) is False and s.recorder.steps == 9  # recording goes on
    (tmp_path / "checkpoints" / ".step-000000008.ckpt.x.tmp").write_bytes(b"torn")  # as a kill -9 leaves
    session(tmp_path, logs, resume=True)
    assert "removed 1 temporary file" in logs[-2] and not list((tmp_path / "checkpoints").glob(".*.tmp"))


def test_metrics_csv_resumes_a_file_from_before_new_columns_and_refuses_another(tmp_path: Path) -> None:
    from cea_ros.recording import MetricsCsv

    old = "episode,step,return,length,wall_s,fallbacks,l1\n0,10,1.0,10,0.1,0,0.5\n"
    (tmp_path / "metrics.csv").write_text(old)
    m = MetricsCsv(tmp_path, ("l1",))
    m.write({"episode": 1, "step": 20, "return": 2.0, "length": 10, "wall_s": 0.1, "fallbacks": 0, "l1": 0.25,
             "pool_real": 5.0})  # fmt: skip
    m.close()
    assert (tmp_path / "metrics.csv").read_text() == old + "1,20,2.0,10,0.1,0,0.25\n"
    with pytest.raises(ValueError, match="has columns"):
        MetricsCsv(tmp_path, ("other",))
    m = MetricsCsv(tmp_path, ("l1", "switches_per_hour"))  # a metric added since the run began: left out
    assert m.columns == tuple(old.splitlines()[0].split(","))
    m.close()


def test_under_a_run_token_only_the_agents_sealed_state_is_written_and_the_restore_goes_out_sealed(
    tmp_path: Path,
) -> None:
    logs: list[str] = []
    seal = RunSeal("the run's own token", "fake")
    s = session(tmp_path, logs, seal=seal, checkpoint_every=4)
    s.on_spec(SPEC)
    for t in range(4):
        s.on_reward(rew(0, t, done=t == 3))
    s.asked(final=True)
    for forged in (state(99), RunSeal("another run's token", "fake").seal(STATE, state(99))):
        assert s.save_state(forged) is False  # not the answer: the wait for the real one goes on
    assert s.refused_state == 2 and s.checkpoints_written == 0 and "agent state refused" in logs[-1]
    assert s.schedule.in_flight
    assert s.save_state(seal.seal(STATE, state(7))) is True and s.checkpoints_written == 1
    assert s.summary()["refused_state"] == 2 and s.summary()["sealed"] is True

    r = session(tmp_path, logs, seal=seal, resume=True)
    assert r.restore_bytes is not None and b'"n"' not in r.restore_bytes
    assert Envelope.unpack(seal.open(RESTORE, r.restore_bytes)).agent == {"n": 7}  # the file on disk is plain
    plain = session(tmp_path / "other", logs)
    plain.on_spec(SPEC)
    plain.asked(final=True)
    assert plain.save_state(seal.seal(STATE, state(1))) is False and "run_token_file" in logs[-1]


def test_a_state_older_than_the_last_written_is_refused_as_a_replay(tmp_path: Path) -> None:
    logs: list[str] = []
    s = session(tmp_path, logs, checkpoint_every=4)
    s.on_spec(SPEC)

    def at(actions: int) -> bytes:
        return Envelope("random", SPEC.to_json(), {"n": actions}, {"actions": actions}).pack()

    s.asked(final=False)
    assert s.save_state(at(10)) and s.checkpoints_written == 1
    s.schedule.settled()
    s.asked(final=True)
    assert s.save_state(at(5)) is False and s.refused_state == 1 and "a replay?" in logs[-1]
    assert s.schedule.in_flight and s.save_state(at(10)) and s.checkpoints_written == 2  # no progress: taken
    r = session(tmp_path, logs, resume=True)  # a resumed trainer knows the last one's count
    r.on_spec(SPEC)
    r.asked(final=True)
    assert r.save_state(at(9)) is False and r.save_state(at(11))


def test_rewards_after_the_final_request_are_counted_not_recorded(tmp_path: Path) -> None:
    """The record ends where the final checkpoint does: a killed bridge's last rewards, late under
    load, would otherwise make the summary's steps run past the checkpoint a resume starts from."""
    logs: list[str] = []
    s = session(tmp_path, logs)
    assert s.on_spec(SPEC)
    for t in range(5):
        s.on_reward(rew(0, t))
    s.asked(final=True)
    for t in range(5, 8):
        assert s.on_reward(rew(0, t)) is False
    s.save_state(state(1))
    assert (tmp_path / "checkpoints" / "step-000000005.ckpt").exists()
    assert s.summary()["steps"] == 5 and s.drops["after_final"] == 3
