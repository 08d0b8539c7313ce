"""bench_nets: its table from the cells' results, its resume point and its bad arguments."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.bench_nets import NETS, _checkpoint_steps, main, report


def _cell(out: Path, net: str, folder: str, **result: object) -> None:
    (out / net / folder).mkdir(parents=True, exist_ok=True)
    (out / net / folder / "result.json").write_text(json.dumps({"net": net, **result}))


def test_the_table_takes_each_classical_controller_at_its_best_and_the_learners_over_seeds(tmp_path: Path) -> None:
    _cell(tmp_path, "cologne1", "program", controller="program", min_phase_s=None, trip_delay=38.0)
    _cell(tmp_path, "cologne1", "max-pressure-10s", controller="max-pressure", min_phase_s=10, trip_delay=19.0)
    _cell(tmp_path, "cologne1", "max-pressure-15s", controller="max-pressure", min_phase_s=15, trip_delay=17.5)
    for seed, delay, stuck in ((0, 15.0, 0), (1, 17.0, 2)):
        _cell(tmp_path, "cologne1", f"rdqn/seed-{seed}", controller="rdqn", seed=seed, trip_delay=delay,
              unswitched_training_episodes=stuck)  # fmt: skip
    table = report(tmp_path).splitlines()
    assert table[0] == "| net | program | max-pressure | longest-queue | rdqn |"
    assert (
        table[2] == "| `cologne1` | 38.0 | 17.5 (15 s) |  | 16.0 (15.0-17.0; 2 seeds, 0.91 ×, 2 unswitched episodes) |"
    )
    assert report(tmp_path / "none").startswith("no result.json")


def test_an_unfinished_run_resumes_from_its_newest_checkpoint(tmp_path: Path) -> None:
    assert _checkpoint_steps(tmp_path) is None
    (tmp_path / "checkpoints").mkdir()
    entries = {f"step-{s:09d}.ckpt": {"steps": s} for s in (4000, 8000)}
    (tmp_path / "checkpoints" / "manifest.json").write_text(json.dumps({"checkpoints": entries, "best": None}))
    assert _checkpoint_steps(tmp_path) == 8000


def test_bad_arguments_get_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--out", str(tmp_path), "--nets", "cologne1,manhattan"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--nets manhattan: valid are " + ", ".join(NETS) in err and len(err.strip().splitlines()) == 1


def test_a_classical_cell_sets_the_tasks_minimum_phase_with_the_controllers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import benchmarks.bench_nets as bn

    ran: list[list[str]] = []

    def fake_run(cmd: list[str], log: Path) -> None:
        ran.append(cmd)
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text('{"summary": true, "trip_delay": 15.0}\n')

    monkeypatch.setattr(bn, "_run", fake_run)
    bn.classical_cell("project", bn.NETS["project"], "max-pressure", 10, "10000", tmp_path)
    bn.classical_cell("project", bn.NETS["project"], "program", 0, "10000", tmp_path)
    mp, program = ran
    # below the preset's 20 s minimum phase only when the task's own minimum phase goes down with it
    assert mp[mp.index("--controller-min-phase-s") + 1] == "10" and mp[mp.index("--min-phase-s") + 1] == "10"
    assert program[program.index("--min-phase-s") + 1] == "7" and "--demand-per-episode" in program  # as timed
    assert json.loads((tmp_path / "project" / "max-pressure-10s" / "result.json").read_text())["trip_delay"] == 15.0
