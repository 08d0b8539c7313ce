"""Task and hyperparameter presets and --config files: what they hold, their precedence, and the
one-line errors for a bad name or a bad file."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from cea_app.cli import add_sumo_args, resolve_task, take_task_from
from cea_app.presets import (
    DEFAULT_PRESET,
    config_yaml,
    hyperparameters,
    load_preset,
    read_config_file,
    task_names,
)

TRAFFIC_FLAGS = (
    "--observation", "traffic", "--action-mask", "--reward", "halting", "--demand-per-episode",
    "--min-phase-s", "20", "--detection-m", "300",
)  # fmt: skip
"""The flag string the recommended task was written as before it was a preset."""


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    p.add_argument("--env", default=None)
    p.add_argument("--algo", default=None)
    p.add_argument("--episode-steps", type=int, default=None)
    p.add_argument("--set", action="append", default=[])
    add_sumo_args(p)
    return p.parse_args(list(argv))


def test_the_package_ships_the_three_task_presets_and_sumo_defaults_to_traffic() -> None:
    assert {"paper", "sumo-rl", "traffic", "congested"} <= set(task_names())
    assert DEFAULT_PRESET["sumo"] == "traffic"
    assert resolve_task(_args("--env", "sumo")).preset == "traffic"
    assert resolve_task(_args("--env", "pendulum")).preset == ""  # no preset for other envs
    assert resolve_task(_args("--preset", "congested")).env == "sumo"  # the env comes from the preset


def test_the_traffic_preset_is_the_flag_string_it_replaces() -> None:
    by_preset = resolve_task(_args("--preset", "traffic"))
    by_flags = resolve_task(_args("--preset", "sumo-rl", *TRAFFIC_FLAGS))
    assert by_preset.options == by_flags.options
    congested = resolve_task(_args("--preset", "congested")).options
    assert congested == {**by_preset.options, "demand_scale": 2.0}
    assert resolve_task(_args("--preset", "sumo-rl")).options == {}  # sumo-rl's task: SumoOptions' defaults


def test_hyperparameters_per_algo_and_task() -> None:
    assert hyperparameters("rdqn", "traffic") == {"gamma": 0.95, "v_min": -30.0, "v_max": 0.0}
    assert hyperparameters("rdqn-cea", "traffic")["cea"]["sta"]["condition_on_state"] is True
    assert hyperparameters("rdqn", "congested")["v_min"] == -100.0
    assert hyperparameters("rdqn", "sumo-rl") == {}
    assert hyperparameters("ddpg", "traffic") == {}  # no file for the backbone: its defaults
    assert resolve_task(_args("--preset", "traffic", "--algo", "rdqn-cea")).overrides["cea"]["sta"]["standardize"]
    assert "cea" not in resolve_task(_args("--preset", "traffic")).overrides  # auto: rdqn, the backbone


def test_flags_beat_the_file_which_beats_the_preset(tmp_path: Path) -> None:
    f = tmp_path / "mine.yaml"
    f.write_text(
        "bridge:\n  ros__parameters:\n    env: sumo\n    min_phase: 15\n    detection_m: 200\n"
        "agent:\n  ros__parameters:\n    algo: rdqn\n    overrides: {gamma: 0.9, lr: 0.001}\n"
    )
    task = resolve_task(_args("--config", str(f), "--detection-m", "250", "--set", "lr=0.002"))
    assert task.options == {"min_phase": 15, "detection_m": 250.0}  # no preset under a file
    assert (task.algo, task.overrides) == ("rdqn", {"gamma": 0.9, "lr": 0.002})
    on_preset = resolve_task(
        _args("--preset", "traffic", "--algo", "rdqn", "--min-phase-s", "25", "--set", "v_min=-50")
    )
    assert on_preset.options["min_phase"] == 25 and on_preset.options["reward"] == "halting"
    assert on_preset.overrides == {"gamma": 0.95, "v_min": -50, "v_max": 0.0}
    nested = resolve_task(_args("--preset", "traffic", "--algo", "rdqn-cea", "--set", 'cea.sta={"hidden": 64}'))
    nested = nested.overrides["cea"]["sta"]
    assert nested["hidden"] == 64 and nested["standardize"] is True  # merged key by key


def test_a_net_by_path_drops_what_applies_to_the_projects_intersection_only() -> None:
    task = resolve_task(_args("--preset", "congested", "--net", "a.net.xml", "--route", "a.rou.xml"))
    assert "demand_per_episode" not in task.options and "demand_scale" not in task.options
    assert task.options["observation"] == "traffic"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("bridge:\n  ros__parameters:\n    env: sumo\n    colour: red\n", "unknown key 'colour' for env sumo"),
        (
            "bridge:\n  ros__parameters:\n    env: sumo\n    min_phase: twenty\n",
            "key 'min_phase' wants int, got 'twenty'",
        ),
        ("bridge:\n  ros__parameters:\n    env: sumo\n    action_mask: 1\n", "key 'action_mask' wants bool"),
        ("bridge:\n  ros__parameters:\n    env: mars\n", "env must be one of"),
        ("sumo:\n  ros__parameters:\n    env: sumo\n", "unknown key 'sumo' at the top"),
        ("bridge:\n  env: sumo\n", "bridge must hold one key, ros__parameters"),
        ("bridge: [1, 2\n", "is not valid YAML"),
        (
            "bridge:\n  ros__parameters:\n    env: sumo\nagent:\n  ros__parameters:\n    lr: 1\n",
            "unknown key 'lr' in agent.ros__parameters",
        ),
        (
            "bridge:\n  ros__parameters:\n    env: sumo\nagent:\n  ros__parameters:\n    overrides: '{bad'\n",
            "key 'overrides' is not valid JSON",
        ),
    ],
)
def test_a_bad_config_file_is_one_line_naming_the_key_and_the_file(tmp_path: Path, text: str, match: str) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        read_config_file(f)
    assert str(f) in str(info.value) and "\n" not in str(info.value)


def test_an_unknown_preset_lists_them_and_a_preset_of_another_env_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown preset 'fast'; valid: congested, paper, sumo-rl, traffic"):
        load_preset("fast")
    with pytest.raises(ValueError, match="--preset traffic is a task of sumo, not of --env cartpole"):
        resolve_task(_args("--env", "cartpole", "--preset", "traffic"))
    with pytest.raises(ValueError, match="--preset paper is a task of highway, lunar, pendulum, sumo, not of --env"):
        resolve_task(_args("--env", "cartpole", "--preset", "paper"))


def test_a_hyperparameter_the_config_does_not_take_names_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import cea_app.presets as presets

    (tmp_path / "algos").mkdir()
    (tmp_path / "algos" / "rdqn.yaml").write_text("traffic:\n  gamma: 0.9\n  gamm: 0.9\n")
    monkeypatch.setattr(presets, "PRESET_DIR", tmp_path)
    with pytest.raises(ValueError, match=r"rdqn.yaml \(traffic\): unknown RainbowConfig option\(s\) \['gamm'\]"):
        hyperparameters("rdqn", "traffic")


def test_the_recorded_configuration_reads_back_as_the_same_task(tmp_path: Path) -> None:
    task = resolve_task(_args("--preset", "traffic", "--algo", "rdqn"))
    f = tmp_path / "config.yaml"
    f.write_text(config_yaml(task.env, task.options, task.algo, task.overrides, "a header\nof two lines"))
    back = resolve_task(_args("--config", str(f)))
    assert (back.env, back.options, back.algo, back.overrides) == (task.env, task.options, task.algo, task.overrides)
    assert f.read_text().startswith("# a header\n# of two lines\n")


def test_a_checkpoint_brings_its_task_and_a_contradicting_flag_is_one_line(tmp_path: Path) -> None:
    task = resolve_task(_args("--preset", "traffic", "--algo", "rdqn"))
    (tmp_path / "checkpoints").mkdir()
    ckpt = tmp_path / "checkpoints" / "step-000001000.ckpt"
    (tmp_path / "config.yaml").write_text(config_yaml("sumo", task.options, "rdqn", task.overrides, ""))
    args = _args("--seconds", "200")  # the scenario's flags apply
    take_task_from(args, ckpt)
    assert resolve_task(args, env="sumo").options == {**task.options, "seconds": 200}
    with pytest.raises(ValueError, match="--min-phase-s 10 contradicts the task .* \\(min_phase 20 in"):
        take_task_from(_args("--min-phase-s", "10"), ckpt)
    with pytest.raises(ValueError, match="--preset sumo-rl sets observation default, but .* observation traffic"):
        take_task_from(_args("--preset", "sumo-rl"), tmp_path)
    bare = _args()
    (tmp_path / "a" / "b").mkdir(parents=True)
    take_task_from(bare, tmp_path / "a" / "b" / "elsewhere.ckpt")  # no run folder: nothing taken
    assert bare.config is None
    json.dumps(task.overrides)  # the overrides are plain data


def test_resume_reuses_the_recorded_configuration_and_refuses_a_contradiction(tmp_path: Path) -> None:
    from cea_app.train import build_parser, resolve_run_task

    task = resolve_task(_args("--preset", "congested", "--algo", "rdqn"))
    (tmp_path / "config.yaml").write_text(config_yaml("sumo", task.options, "rdqn", task.overrides, ""))
    again = resolve_run_task(build_parser().parse_args(["--resume", str(tmp_path), "--set", "lr=0.002"]))
    assert (again.env, again.algo, again.options) == ("sumo", "rdqn", task.options)
    assert again.overrides == {**task.overrides, "lr": 0.002}  # --set adds to what was recorded
    same = resolve_run_task(build_parser().parse_args(["--resume", str(tmp_path), "--min-phase-s", "20"]))
    assert same.options == task.options  # a flag that agrees is fine
    assert resolve_run_task(build_parser().parse_args(["--resume", str(tmp_path), "--demand-scale", "2.0"]))
    for argv, match in (
        (["--min-phase-s", "10"], "--min-phase-s 10 contradicts the run's task \\(min_phase 20 in"),
        (["--algo", "rdqn-cea"], "--algo rdqn-cea contradicts the run's algo \\(rdqn in"),
        (["--preset", "traffic"], "reuses its config.yaml; leave --preset and --config out"),
    ):
        with pytest.raises(ValueError, match=match):
            resolve_run_task(build_parser().parse_args(["--resume", str(tmp_path), *argv]))


def test_a_checkpoint_evaluated_on_another_net_or_under_the_safety_layer_keeps_its_task(tmp_path: Path) -> None:
    task = resolve_task(_args("--preset", "traffic"))
    (tmp_path / "config.yaml").write_text(config_yaml("sumo", task.options, "rdqn", task.overrides, ""))
    args = _args("--net", "a.net.xml", "--route", "a.rou.xml", "--max-green-s", "90", "--max-red-s", "300")
    take_task_from(args, tmp_path)
    options = resolve_task(args, env="sumo").options
    assert "demand_per_episode" not in options and options["observation"] == "traffic"
    assert (options["net"], options["max_green_s"], options["max_red_s"]) == ("a.net.xml", 90, 300)


def test_the_paper_preset_runs_highway_as_the_authors_scripts_do(tmp_path: Path) -> None:
    from cea_app.presets import sta_cache_dir

    with pytest.raises(ValueError, match="--preset paper covers highway, lunar, pendulum, sumo: give --env"):
        resolve_task(_args("--preset", "paper"))
    task = resolve_task(_args("--env", "highway", "--preset", "paper", "--algo", "rdqn-cea-per"))
    assert (task.env, task.episode_seeds, task.preset) == ("highway", "fixed", "paper")
    o = task.overrides
    assert (o["n_step"], o["warmup"], o["truncation_is_terminal"]) == (1, 256, True)
    assert (o["prob_floor"], o["projection_drops_exact"], o["per_weights_batch_mean"]) == (0.001, True, True)
    assert o["cea"]["threshold_ratio"] == 0.2 and o["cea"]["cf_done"] == "zero" and o["cea"]["expand_empty_slots"]
    assert o["cea"]["sta_file"] == str(sta_cache_dir() / "paper-highway.pt")
    assert "cea" not in resolve_task(_args("--env", "highway", "--preset", "paper", "--algo", "rdqn")).overrides
    assert resolve_task(_args("--env", "sumo")).episode_seeds == "varied"
    varied = resolve_task(_args("--env", "highway", "--preset", "paper", "--episode-seeds", "varied"))
    assert varied.episode_seeds == "varied"
    sumo = resolve_task(_args("--env", "sumo", "--preset", "paper", "--algo", "rdqn-cea"))
    assert sumo.options["scenario"] == "paper" and sumo.episode_seeds == "fixed"
    assert (
        sumo.overrides["cea"]["sta_file"].endswith("paper-sumo.pt") and "threshold_ratio" not in sumo.overrides["cea"]
    )
    # recorded and read back
    f = tmp_path / "config.yaml"
    f.write_text(config_yaml(task.env, task.options, task.algo, task.overrides, "", task.episode_seeds))
    back = resolve_task(_args("--config", str(f)))
    assert (back.env, back.episode_seeds, back.overrides) == ("highway", "fixed", task.overrides)


def test_a_missing_pre_trained_sta_is_one_line_with_the_command_that_makes_it(tmp_path: Path) -> None:
    from cea_app.presets import check_sta_file

    missing = str(tmp_path / "sta.pt")
    with pytest.raises(ValueError, match=f"cea-train-sta --env highway --preset paper .* --out {missing}"):
        check_sta_file("highway", "rdqn-cea", {"cea": {"sta_file": missing}}, "paper")
    check_sta_file("highway", "rdqn", {"cea": {"sta_file": missing}}, "paper")  # no CEA: no STA needed
    check_sta_file("fake", "random", {}, "")  # a stand-in
    (tmp_path / "sta.pt").write_bytes(b"x")
    check_sta_file("highway", "rdqn-cea", {"cea": {"sta_file": missing}}, "paper")


def test_the_paper_preset_runs_ddpg_and_its_cea_as_the_authors_script_does() -> None:
    lunar = resolve_task(_args("--env", "lunar", "--preset", "paper", "--algo", "ddpg-cea"))
    cea = lunar.overrides["cea"]
    assert lunar.overrides["truncation_is_terminal"] is True and lunar.episode_seeds == "varied"
    assert (cea["interval_episodes"], cea["rows_per_round"], cea["n_new_actions"]) == (20, 128, 9)
    assert cea["cf_action_index"] is True and cea["entropy_init"] == "grid"
    pendulum = resolve_task(_args("--env", "pendulum", "--preset", "paper", "--algo", "ddpg-cea")).overrides["cea"]
    assert pendulum["n_new_actions"] == 3 and "cf_action_index" not in pendulum
