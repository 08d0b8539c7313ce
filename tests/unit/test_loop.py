"""The direct loop: episode bookkeeping and seeds, determinism of short runs, the train_direct script."""

import csv
import json
from dataclasses import dataclass, field

import numpy as np
import pytest

from cea_ros.core.factory import build_agent
from cea_ros.core.loop import train
from cea_ros.core.random_agent import RandomAgent
from cea_ros.core.spaces import SpaceSpec


@dataclass
class Step:
    observation: np.ndarray
    reward: float
    terminated: bool
    truncated: bool
    metrics: dict = field(default_factory=dict)


class ChainEnv:
    """Deterministic toy: obs (t, seed-dependent offset); action 1 pays 1; ends at t=4 or on action 1 at t=2."""

    def __init__(self, box: bool = False):
        self.box = box
        self.seeds = []
        self.t = 0
        self.offset = 0.0

    def reset(self, seed):
        self.seeds.append(seed)
        self.t = 0
        self.offset = (seed % 7) / 7
        return np.array([0.0, self.offset])

    def step(self, action):
        a = float(action[0])
        hit = a > 0.5 if not self.box else a > 0.0
        self.t += 1
        return Step(
            np.array([self.t / 4, self.offset]),
            1.0 if hit else -0.1 * abs(a),
            terminated=bool(hit and self.t == 2),
            truncated=self.t >= 4,
            metrics={"t": float(self.t)},
        )


class FixedAgent(RandomAgent):
    """Always action 0: episodes last exactly 4 steps."""

    def act(self, obs, explore=True):
        return np.array([0.0])


def test_episode_rows_and_seeds():
    env, rows = ChainEnv(), []
    out = train(FixedAgent(SpaceSpec(2, "discrete", action_n=2)), env, 10, seed=5, on_episode=rows.append)
    assert env.seeds == [5, 6, 7]  # episode k is reset with seed + k
    assert [r["episode"] for r in rows] == [0, 1]
    assert [r["step"] for r in rows] == [4, 8]
    assert [r["length"] for r in rows] == [4, 4]
    assert rows[0]["return"] == pytest.approx(0.0) and rows[0]["fallbacks"] == 0
    assert rows[0]["t"] == pytest.approx(2.5)  # mean of 1, 2, 3, 4
    assert 0 <= rows[0]["wall_s"] <= rows[1]["wall_s"]
    assert out["episodes"] == 2 and out["unfinished_steps"] == 2 and out["steps"] == 10
    assert out["returns"] == [r["return"] for r in rows]


def test_episode_metrics_take_their_last_value():
    rows = []
    train(
        FixedAgent(SpaceSpec(2, "discrete", action_n=2)),
        ChainEnv(),
        4,
        seed=0,
        on_episode=rows.append,
        episode_metrics=("t",),
    )
    assert rows[0]["t"] == 4.0  # the last step's, not the mean


def test_fixed_seed_replays_one_scenario():
    env = ChainEnv()
    train(FixedAgent(SpaceSpec(2, "discrete", action_n=2)), env, 10, seed=5, fixed_seed=True)
    assert env.seeds == [5, 5, 5]


def test_terminated_episode_is_cut_short():
    class Hit(FixedAgent):
        def act(self, obs, explore=True):
            return np.array([1.0])

    rows = []
    train(Hit(SpaceSpec(2, "discrete", action_n=2)), ChainEnv(), 4, seed=0, on_episode=rows.append)
    assert [(r["length"], r["return"]) for r in rows] == [(2, 2.0), (2, 2.0)]


def test_env_errors_end_the_episode_and_are_counted():
    class Crashy(ChainEnv):
        def step(self, action):
            if self.t == 1 and len(self.seeds) == 1:
                raise RuntimeError("simulator died")
            return super().step(action)

    env, rows = Crashy(), []
    out = train(FixedAgent(SpaceSpec(2, "discrete", action_n=2)), env, 6, 0, rows.append, env_errors=(RuntimeError,))
    # The failed step counts, truncated with reward 0 (as the bridge counts it), then episode 1 starts.
    assert [(r["episode"], r["step"], r["length"]) for r in rows] == [(0, 2, 2), (1, 6, 4)]
    assert out["env_errors"] == 1 and env.seeds == [0, 1, 2]
    with pytest.raises(RuntimeError):  # not listed: it propagates
        train(FixedAgent(SpaceSpec(2, "discrete", action_n=2)), Crashy(), 6, 0)


def _returns(algo, seed, box=False):
    space = SpaceSpec(2, "box", action_low=(-1.0,), action_high=(1.0,)) if box else SpaceSpec(2, "discrete", action_n=2)
    small = (
        {"hidden": 8, "buffer_size": 200, "warmup": 16, "batch_size": 8}
        if box
        else {"hidden": 8, "memory_size": 200, "warmup": 16, "batch_size": 8, "atoms": 11, "v_max": 5.0}
    )
    agent = build_agent(algo, space, seed, small)
    out = train(agent, ChainEnv(box), 80, seed)
    return out["returns"], out["last_update"]


@pytest.mark.parametrize("algo, box", [("rdqn-per", False), ("ddpg", True)])
def test_seeded_runs_repeat_and_seeds_differ(algo, box):
    r1, u1 = _returns(algo, 0, box)
    r2, u2 = _returns(algo, 0, box)
    r3, u3 = _returns(algo, 1, box)
    assert r1 == r2 and u1 == u2 and u1
    assert (r1, u1) != (r3, u3)


def test_train_direct_writes_metrics_and_summary(tmp_path, capsys):
    from cea_app.train_direct import main

    rc = main(
        [
            "--env",
            "cartpole",
            "--algo",
            "rdqn",
            "--steps",
            "60",
            "--seed",
            "2",
            "--run-dir",
            str(tmp_path),
            "--set",
            "hidden=8",
            "--set",
            "warmup=16",
            "--set",
            "batch_size=8",
        ]
    )
    assert rc == 0
    with open(tmp_path / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0])[:6] == ["episode", "step", "return", "length", "wall_s", "fallbacks"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["algo"] == "rdqn" and summary["seed"] == 2 and summary["config"]["hidden"] == 8
    assert summary["episodes"] == len(rows)
    assert [float(r["return"]) for r in rows] == summary["returns"]
    line = capsys.readouterr().out.strip().splitlines()
    assert len(line) == 1 and "cartpole rdqn seed=2" in line[0]


@pytest.mark.parametrize(
    "args, match",
    [
        (["--env", "mars", "--algo", "rdqn"], "choose from 'cartpole'"),
        (["--env", "cartpole", "--algo", "dqn"], "choose from 'rdqn'"),
        (["--env", "pendulum", "--algo", "rdqn"], "use one of ddpg"),
        (["--env", "cartpole", "--algo", "rdqn", "--set", "nope=1"], "valid: gamma"),
        (["--env", "cartpole", "--algo", "rdqn", "--steps", "0"], "--steps"),
    ],
)
def test_train_direct_bad_values_exit_2(tmp_path, capsys, args, match):
    from cea_app.train_direct import main

    argv = args + (["--steps", "5"] if "--steps" not in args else []) + ["--run-dir", str(tmp_path)]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0]


def test_train_direct_that_finished_no_episode_exits_1(tmp_path, capsys):
    from cea_app.train_direct import main

    assert main(["--env", "cartpole", "--algo", "ppo", "--steps", "3", "--run-dir", str(tmp_path)]) == 1
    assert "no episode finished in 3 steps" in capsys.readouterr().err
