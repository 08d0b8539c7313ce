"""Checkpoint format (core) and the checkpoint store (files): atomic, keep last K, best, corruption."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from cea_ros.core.checkpoint import MAGIC, CheckpointError, pack_state, unpack_state
from cea_ros.recording import CheckpointStore, write_bytes_atomic


def test_round_trip_keeps_tensors_arrays_and_rng_state() -> None:
    rng = np.random.default_rng(5)
    state = {
        "w": torch.arange(6.0).reshape(2, 3),
        "a": np.array([True, False]),
        "n": 3,
        "s": "x",
        "rng": rng.bit_generator.state,
        "nested": [{"k": 1.5}, None],
        "by_index": {0: {"step": 3}},
    }
    back = unpack_state(pack_state(state))
    assert torch.equal(back["w"], state["w"]) and back["a"].tolist() == [True, False]
    assert back["rng"] == state["rng"] and back["nested"] == [{"k": 1.5}, None] and back["n"] == 3
    assert back["by_index"] == {0: {"step": 3}}  # int keys survive (optimizer states need them)


@pytest.mark.parametrize(
    "damage, match",
    [
        (lambda b: b[:-1], "truncated or corrupted"),
        (lambda b: b[:20], "no b'CEACKPT1' header|truncated"),
        (lambda b: b[:50] + bytes([b[50] ^ 1]) + b[51:], "truncated or corrupted"),
        (lambda b: b"PK" + b[2:], "not a cea-ros checkpoint"),
    ],
)
def test_damaged_bytes_are_refused_with_the_reason(damage, match) -> None:
    with pytest.raises(CheckpointError, match=match):
        unpack_state(damage(pack_state({"w": torch.ones(100)})))


def test_pickled_objects_are_not_loaded() -> None:
    import hashlib
    import pickle

    class Evil:
        def __reduce__(self):
            return (os.system, ("true",))

    payload = pickle.dumps({"x": Evil()})
    data = MAGIC + hashlib.sha256(payload).digest() + payload
    with pytest.raises(CheckpointError, match="could not be read safely"):
        unpack_state(data)
    with pytest.raises(TypeError, match="has type"):
        pack_state({"obj": object()})


def test_store_keeps_last_k_and_best_and_skips_a_corrupt_newest(tmp_path: Path) -> None:
    store = CheckpointStore(tmp_path, keep_last=2)
    for step, metric in [(100, 1.0), (200, 5.0), (300, 2.0)]:
        store.save(step, pack_state({"step": step}), {"episode": step // 100}, metric=metric)
    assert [c.step for c in store.list()] == [200, 300]
    assert unpack_state((store.dir / "best.ckpt").read_bytes())["step"] == 200
    newest = store.list()[-1].path
    newest.write_bytes(newest.read_bytes()[:-10])  # a torn write the atomic rename would prevent
    info, state, skipped = store.load_latest(unpack_state)
    assert info is not None and info.step == 200 and state["step"] == 200
    assert len(skipped) == 1 and "step-000000300.ckpt" in skipped[0] and "truncated" in skipped[0]


def test_failed_write_leaves_the_previous_file(tmp_path: Path, monkeypatch) -> None:
    target = tmp_path / "x.ckpt"
    write_bytes_atomic(target, b"old")

    def boom(fd: int) -> None:
        raise OSError("disk gone")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError, match="disk gone"):
        write_bytes_atomic(target, b"new")
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["x.ckpt"]


def _write_forever(target: str) -> None:
    """Child process: rewrite ``target`` with whole 8 MiB blocks of one byte value, alternating."""
    k = 0
    while True:
        write_bytes_atomic(Path(target), bytes([65 + k % 2]) * (8 << 20))
        k += 1


def test_kill_9_during_a_write_leaves_a_whole_file(tmp_path: Path) -> None:
    """SIGKILL a writer at several moments: the file is always one whole version, never torn."""
    import multiprocessing
    import signal
    import time

    target = tmp_path / "x.ckpt"
    write_bytes_atomic(target, b"B" * (8 << 20))
    ctx = multiprocessing.get_context("spawn")
    for delay in (0.3, 0.45, 0.6, 0.75):
        proc = ctx.Process(target=_write_forever, args=(str(target),))
        proc.start()
        time.sleep(delay)
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
        data = target.read_bytes()
        assert len(data) == 8 << 20 and data.count(data[:1]) == len(data), delay
    assert [p.name for p in tmp_path.iterdir() if not p.name.startswith(".")] == ["x.ckpt"]


def test_envelope_round_trip_and_its_errors() -> None:
    from cea_ros.core.checkpoint import Envelope

    env = Envelope("rdqn", '{"env": "fake"}', {"w": torch.arange(3.0)}, {"actions": 5, "transitions": 4})
    back = Envelope.unpack(env.with_trainer({"steps": 7, "episodes": 1, "next_episode": 2}).pack())
    assert (back.algo, back.spec_json, back.node, back.format) == ("rdqn", '{"env": "fake"}', env.node, 1)
    assert back.trainer == {"steps": 7, "episodes": 1, "next_episode": 2} and env.trainer == {}
    assert torch.equal(back.agent["w"], torch.arange(3.0))
    with pytest.raises(CheckpointError, match="no algo, agent"):
        Envelope.unpack(pack_state({"spec": "{}"}))
    with pytest.raises(CheckpointError, match="format 9 is not 1"):
        Envelope.unpack(pack_state({"format": 9, "algo": "x", "spec": "{}", "agent": {}}))
    with pytest.raises(CheckpointError, match="not a cea-ros checkpoint"):
        Envelope.unpack(b"garbage")
