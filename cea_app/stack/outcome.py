"""What a finished run is judged by: a complete record, and the final greedy evaluation."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from cea_app.stack.config import StackConfig
from cea_ros.episode_recorder import record_gap


def mark_summary(run_dir: Path, extra: dict[str, Any]) -> None:
    """Add ``extra`` to run_dir/summary.json (when there is one)."""
    from cea_ros.recording import write_json_atomic

    path = run_dir / "summary.json"
    if path.exists():
        write_json_atomic(path, {**json.loads(path.read_text()), **extra})


def role_conflicts(summary: dict[str, Any]) -> str:
    """The second publishers any node saw on its role topics, in words ("" when none did)."""
    stats = summary.get("node_stats", {})
    seen = [
        str(s.get("role_conflict", ""))
        for s in (summary.get("bridge") or stats.get("bridge", {}), summary.get("agent") or stats.get("agent", {}))
    ]
    seen.append(str(summary.get("role_conflict", "")))
    return "; ".join(dict.fromkeys(c for c in seen if c))


def recording_problem(summary: dict[str, Any]) -> str:
    """Why a finished run's record is incomplete: the trainer recorded none of the steps the bridge
    ran, or more than ``RECORD_TAIL`` fewer (``record_gap``: the trainer's own rule). Empty when it
    is complete or no bridge ran."""
    bridge = summary.get("bridge") or summary.get("node_stats", {}).get("bridge", {})
    try:
        ran = int(float(bridge.get("steps", "")))
    except ValueError:
        return ""  # no bridge in this run (live mode) or it never reported
    recorded = int(summary.get("run_steps", summary.get("steps", 0)))
    gap = record_gap(recorded, ran)
    if gap and recorded == 0:
        gap += (
            ": it did not take the bridge's spec or rewards (its log says why; is another publisher on the spec topic?)"
        )
    return f"the trainer {gap}" if gap else ""


def final_evaluation(cfg: StackConfig, n: int) -> int:
    """Print (and write to RUN_DIR/final_eval.json) the learned controller beside the program and
    max-pressure, then what to run next."""
    from cea_app.evaluate import EVAL_SEEDS, evaluate_run_beside_program

    if cfg.env != "sumo":
        print("cea-train: --final-eval evaluates SUMO controllers only; skipped", file=sys.stderr)
        return 0
    seeds = [EVAL_SEEDS[0] + i for i in range(n)]
    print(f"cea-train: greedy evaluation on demand seeds {seeds[0]}..{seeds[-1]} (never trained on):", flush=True)
    try:
        rows = evaluate_run_beside_program(Path(cfg.run_dir), cfg.backend, seeds)
    except (ValueError, RuntimeError) as exc:
        print(f"cea-train: error: final evaluation failed: {exc}", file=sys.stderr)
        return 1
    for r in rows:
        print(
            f"  {r['controller']:<32} trip delay {r['trip_delay']:7.1f} s   wait {r['mean_waiting_time']:6.1f} s   "
            f"arrived {r['arrived_total']:.0f}/{r['departed_total']:.0f}"
        )
    (Path(cfg.run_dir) / "final_eval.json").write_text(
        json.dumps({"seeds": seeds, "controllers": rows}, indent=2) + "\n"
    )
    learned, program = rows[0]["trip_delay"], rows[1]["trip_delay"]
    verdict = "below" if learned < program else "not below"
    print(
        f"cea-train: the learned controller's trip delay is {verdict} the program's "
        f"({learned:.1f} s vs {program:.1f} s)"
    )
    print(
        f"cea-train: next: cea-evaluate --checkpoint {cfg.run_dir} (every checkpoint on 5 unseen seeds), "
        f"or cea-train --resume {cfg.run_dir} --steps N to train on"
    )
    return 0
