"""The launcher trial of issue 10 runs and finds both launchers repeatable (a short run)."""

import json

import pytest

from benchmarks import bench_forkserver


def test_both_launchers_give_the_same_repeatable_episode(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_forkserver.main(["--workers", "2", "--steps", "6"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(result["zygote_worker_ms"]) == len(result["forkserver_worker_ms"]) == 2
    assert result["zygote_episodes_repeat"] and result["forkserver_episodes_repeat"]
    assert result["zygote_equals_forkserver"]
