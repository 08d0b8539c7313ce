"""A network through the commands: run_stack's learners per signal (independent, shared), their
resume, evaluation and --live, and two bridges feeding one learner (RESCO cologne3 in SUMO)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.ros.test_network_bridge import _resco


def test_the_stack_trains_one_learner_per_signal_and_resumes_them(tmp_path: Path) -> None:
    """run_stack over a network: an agent and a trainer per signal, each recording into its own
    folder; a resume continues every one of them and the episode ids."""
    import csv

    from cea_app.stack import StackConfig, run_in_process

    net, route = _resco("cologne3")
    backend = {"net": net, "route": route, "begin": 25200, "seconds": 60, "signals": "all", "reward": "halting"}
    run = tmp_path / "net"
    cfg = StackConfig(env="sumo", algo="random", steps=24, seed=4, run_dir=str(run), backend=backend)
    summary = run_in_process(cfg, progress=False)
    assert len(summary["network"]) == 3 and summary["steps"] == 24 and summary["episodes"] == 2
    folders = {ns: Path(e["run_dir"]) for ns, e in summary["entities"].items()}
    assert sorted(p.name for p in folders.values()) == sorted(ns.strip("/") for ns in summary["network"])
    run_in_process(StackConfig(**{**cfg.__dict__, "resume": True, "steps": 12}), progress=False)
    returns = set()
    for folder in folders.values():
        rows = list(csv.DictReader((folder / "metrics.csv").open()))
        assert [int(r["episode"]) for r in rows] == [0, 1, 2]  # the resumed sitting continued the ids
        assert all(float(r["trip_delay"]) > 0 for r in rows) and len({r["trip_delay"] for r in rows}) == 3
        returns.add(tuple(r["return"] for r in rows))
    assert len(returns) == 3  # each signal's own reward
    assert (
        len({tuple(r["trip_delay"] for r in csv.DictReader((f / "metrics.csv").open())) for f in folders.values()}) == 1
    )


@pytest.mark.parametrize("learners", ["independent", "shared"])
def test_evaluate_runs_a_classical_controller_and_a_network_runs_learners_on_every_signal(
    tmp_path: Path, capfd, learners: str
) -> None:
    import json

    from cea_app.evaluate import main as evaluate
    from cea_app.train import main as train

    net, route = _resco("cologne3")
    flags = ["--signals", "all", "--net", net, "--route", route, "--begin", "25200", "--seconds", "60"]
    assert evaluate([*flags, "--controller", "max-pressure", "--seeds", "10000", "--json"]) == 0
    lines = [json.loads(x) for x in capfd.readouterr().out.splitlines()]
    episode, summary = lines[0], lines[-1]
    assert summary["summary"] and summary["trip_delay"] > 0 and len(episode["signals"]) == 3
    assert summary["min_switches_per_hour"] <= summary["switches_per_hour"]

    run = tmp_path / "idqn"
    argv = ["--preset", "traffic", "--algo", "rdqn", *flags, "--steps", "24", "--checkpoint-every", "12"]
    assert train([*argv, "--learners", learners, "--run-dir", str(run), "--no-progress"]) == 0
    from cea_ros.core.checkpoint import Envelope

    ckpt = next(run.glob("*/checkpoints/step-000000024.ckpt"))
    record = Envelope.unpack(ckpt.read_bytes()).agent.get("shared")
    assert (record is not None) == (learners == "shared")
    if record:
        assert len(record["entities"]) == 3
    capfd.readouterr()
    assert evaluate(["--checkpoint", str(run), *flags, "--seeds", "10000"]) == 0
    out = capfd.readouterr().out
    assert "step-000000012.ckpt: network delay" in out and "step-000000024.ckpt: network delay" in out
    curve = (run / "eval_curve.csv").read_text().splitlines()
    assert curve[0].startswith("checkpoint,step,trip_delay") and len(curve) == 3
    assert evaluate(["--checkpoint", str(tmp_path), *flags]) == 2
    assert "has no summary.json" in capfd.readouterr().err


def test_two_bridges_feed_one_shared_learner_and_its_checkpoint_evaluates(tmp_path: Path, capfd) -> None:
    """--bridges 2: two SUMO bridges of the project's intersection, one learner; the decisions are
    split between them, each bridge has its own episodes and seeds; a bridge's checkpoint is the
    shared learner's and evaluates as any single-signal checkpoint."""
    import json

    from cea_app.evaluate import main as evaluate
    from cea_app.train import main as train
    from cea_ros.core.checkpoint import Envelope

    run = tmp_path / "b2"
    task = ["--preset", "traffic", "--episode-steps", "24"]
    assert train([*task, "--algo", "rdqn", "--bridges", "2", "--steps", "96", "--run-dir", str(run), "--no-progress",
                  "--final-eval", "0"]) == 0  # fmt: skip
    summary = json.loads((run / "summary.json").read_text())
    assert summary["network"] == ["/center/b0", "/center/b1"] and summary["steps"] == 96
    assert [e["steps"] for e in summary["entities"].values()] == [48, 48]
    rows = {b: (run / b / "metrics.csv").read_text().splitlines()[1:] for b in ("b0", "b1")}
    assert len(rows["b0"]) == len(rows["b1"]) == 2 and rows["b0"] != rows["b1"]  # their own traffic
    ckpt = sorted((run / "b1" / "checkpoints").glob("step-*.ckpt"))[-1]
    record = Envelope.unpack(ckpt.read_bytes()).agent["shared"]
    assert record["entities"] == ["/center/b0", "/center/b1"] and record["entity"] == "/center/b1"
    capfd.readouterr()
    assert evaluate(["--preset", "traffic", "--seconds", "120", "--checkpoint", str(ckpt), "--seeds", "10000"]) == 0
    assert "delay" in capfd.readouterr().out


@pytest.mark.parametrize("LEARNERS", ["independent", "shared"])
def test_a_network_checkpoint_drives_every_signal_live(tmp_path: Path, LEARNERS: str) -> None:
    """--live --checkpoint RUN of a network run: an inference-only agent per signal, each restored
    from its own checkpoint (one shared learner rebuilt for them), on a running network bridge's
    topics (cea-bridge in another process, no stream: someone else's controller)."""
    import json
    import os
    import subprocess
    import sys

    from cea_app.train import main as train

    net, route = _resco("cologne3")
    flags = ["--signals", "all", "--net", net, "--route", route, "--begin", "25200", "--seconds", "60"]
    run = tmp_path / "shared"
    base = ["--preset", "traffic", "--algo", "rdqn", *flags, "--learners", LEARNERS, "--no-progress"]
    assert train([*base, "--steps", "24", "--checkpoint-every", "12", "--run-dir", str(run)]) == 0
    params = {"env": "sumo", "signals": "all", "net": net, "route": route, "begin": 25200, "seconds": 60,
              "observation": "traffic", "action_mask": True, "reward": "halting", "min_phase": 20,
              "detection_m": 300.0, "max_steps": 36, "wait_for_agent_s": 20.0, "min_reward_readers": 1}  # fmt: skip
    ros = [x for k, v in params.items() for x in ("-p", f"{k}:={json.dumps(v) if isinstance(v, str) else v}")]
    bridge = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.node", "--ros-args", *ros],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ},
    )  # fmt: skip
    try:
        live = tmp_path / "live"
        code = train(["--live", "--checkpoint", str(run), "--steps", "24", "--run-dir", str(live), "--no-progress"])
        assert code == 0
    finally:
        bridge.terminate()
        out = bridge.communicate(timeout=20)[0]
    summary = json.loads((live / "summary.json").read_text())
    assert len(summary["network"]) == 3 and summary["live"]
    assert all(e["steps"] >= 24 for e in summary["entities"].values()), out[-3000:]
