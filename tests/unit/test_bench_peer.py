"""bench_peer's training wall per checkpoint: the trainer's clock when the run has it, else the episodes."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.bench_peer import curve_with_wall


def _run(tmp_path: Path, walls: dict[str, float] | None, sittings: tuple[str, str] = ("s1", "s1")) -> Path:
    (tmp_path / "checkpoints").mkdir(parents=True)
    (tmp_path / "eval_curve.csv").write_text(
        "checkpoint,step,trip_delay\nstep-000000004.ckpt,4,30.0\nstep-000000008.ckpt,8,20.0\n"
    )
    # two episodes of 5 steps, 1.0 s and 2.0 s long (the time between them is not in metrics.csv)
    (tmp_path / "metrics.csv").write_text("episode,step,length,wall_s\n0,5,5,1.0\n1,10,5,2.0\n")
    entries = {
        f"step-{s:09d}.ckpt": {
            "steps": s,
            **({"trainer_wall_s": walls[str(s)], "trainer_sitting": sit} if walls else {}),
        }
        for s, sit in zip((4, 8), sittings)
    }
    (tmp_path / "checkpoints" / "manifest.json").write_text(json.dumps({"checkpoints": entries, "best": None}))
    return tmp_path


def test_the_trainers_clock_is_used_when_the_manifest_has_it(tmp_path: Path) -> None:
    assert curve_with_wall(_run(tmp_path, {"4": 1.5, "8": 4.25})) == [(4, 1.5, 30.0), (8, 4.25, 20.0)]


def test_older_runs_fall_back_to_the_episodes(tmp_path: Path) -> None:
    # step 4: 4/5 of episode 0 = 0.8 s; step 8: episode 0 + 3/5 of episode 1 = 1.0 + 1.2 s
    got = curve_with_wall(_run(tmp_path, None))
    assert [(s, round(w, 6), d) for s, w, d in got] == [(4, 0.8, 30.0), (8, 2.2, 20.0)]


def test_a_resumed_run_falls_back_to_the_episodes(tmp_path: Path) -> None:
    """Checkpoints of two sittings: each clock starts at its trainer's start, even where the two
    happen to increase, so the curve comes from the episodes."""
    got = curve_with_wall(_run(tmp_path, {"4": 3.0, "8": 5.0}, sittings=("s1", "s2")))
    assert [round(w, 6) for _, w, _ in got] == [0.8, 2.2]


def test_the_report_gives_each_runs_time_to_the_first_checkpoint_at_or_below_a_level(tmp_path: Path, capsys) -> None:
    a = _run(tmp_path / "a", {"4": 1.5, "8": 4.25})
    b = _run(tmp_path / "b", {"4": 2.5, "8": 5.75})
    from benchmarks.bench_peer import report

    assert report(f"ours={a},{b}", "q25=25,q30=30,q10=10") == 0
    out = capsys.readouterr().out
    assert "to q25 (25 s): 5.00 s (4.25, 5.75; 2/2 runs)" in out  # 30 s at step 4 is not <= 25
    assert "to q30 (30 s): 2.00 s (1.50, 2.50; 2/2 runs)" in out
    assert "to q10 (10 s): never (0/2)" in out and "final 20.0 s (20.0, 20.0)" in out
