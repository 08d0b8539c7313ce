"""The agent node's logic without ROS: act, re-answer, drop, pair and learn, checkpoints."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from cea_ros.agent_session import AgentSession
from cea_ros.core.agent import Transition
from cea_ros.core.spaces import SpaceSpec
from cea_ros.nodes.agent_config import AgentNodeConfig
from msgs_py.codecs import Action, Observation, Reward
from msgs_py.seal import RESTORE, STATE, RunSeal
from msgs_py.spec import EnvSpec

SPEC = EnvSpec(env="fake", obs_labels=("a", "b"), action_kind="discrete", action_n=3)


class CountingAgent:
    """A deterministic stand-in: action = episode-free function of the observation; records what it learns."""

    def __init__(self, space: SpaceSpec, seed: int) -> None:
        self.seen: list[Transition] = []
        self.weights = 0.0

    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        return np.array([float(int(obs[0]) % 3)])

    def observe(self, transition: Transition) -> None:
        self.seen.append(transition)

    def update(self) -> dict[str, float]:
        self.weights += 1.0
        return {"loss": 1.0 / self.weights}

    def state_dict(self) -> dict[str, Any]:
        return {"weights": self.weights}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.weights = float(state["weights"])


def make(seal: RunSeal | None = None, **cfg: Any) -> tuple[AgentSession, list[Action], list[str]]:
    sent: list[Action] = []
    logs: list[str] = []
    s = AgentSession(
        AgentNodeConfig(ns="fake", **cfg),
        send=sent.append,
        warn=logs.append,
        error=logs.append,
        info=lambda m: None,
        factory=CountingAgent,
        seal=seal,
    )
    return s, sent, logs


def obs(e: int, t: int, final: bool = False) -> Observation:
    return Observation(e, t, float(t), final, np.array([float(t), 0.0]))


def rew(e: int, t: int, action: float, done: bool = False) -> Reward:
    return Reward(e, t, -float(t), False, done, False, float(t), np.array([action]), {})


@pytest.mark.parametrize("background", [False, True])
def test_an_episode_is_answered_paired_and_learned_in_order(background: bool) -> None:
    s, sent, logs = make(learn_in_background=background)
    assert not s.ready() and s.drops_no_spec == 1 and "waiting for spec" in logs[-1]
    assert s.on_spec(SPEC) and s.ready()
    for t in range(4):
        s.on_observation(obs(0, t))
        assert sent[-1].step == t and sent[-1].values[0] == t % 3
        s.on_reward(rew(0, t, sent[-1].values[0], done=t == 3))
    s.on_observation(obs(0, 4, final=True))
    s.close()
    agent = s.agent
    assert isinstance(agent, CountingAgent)
    assert [int(tr.obs[0]) for tr in agent.seen] == [0, 1, 2, 3]
    assert [int(tr.next_obs[0]) for tr in agent.seen] == [1, 2, 3, 4]
    assert [float(tr.action[0]) for tr in agent.seen] == [0.0, 1.0, 2.0, 0.0]
    assert agent.seen[-1].truncated and s.transitions == 4 and s.actions_sent == 4 and len(sent) == 4
    assert s.stats()["loss_loss"] == 0.25 and s.stats()["state"] == "running"


def test_resent_stale_and_duplicate_observations() -> None:
    s, sent, _ = make()
    s.on_spec(SPEC)
    s.on_observation(obs(0, 0))
    s.on_observation(obs(0, 0))  # the bridge re-sent it: the same answer again
    assert len(sent) == 2 and sent[0] == sent[1] and s.answers_resent == 1
    s.on_observation(obs(0, 2))
    s.on_observation(obs(0, 1))
    s.on_reward(rew(0, 2, 2.0))
    s.on_reward(rew(0, 2, 2.0))
    assert s.drops["stale"] == 1 and s.drops["duplicate"] == 1 and s.actions_sent == 2


def test_a_second_spec_is_counted_and_a_checkpoint_round_trips() -> None:
    s, _, logs = make()
    s.restore(b"garbage before the spec")  # kept until the agent exists, then refused
    assert s.on_spec(SPEC) and s.restore_error and "checkpoint refused" in logs[-1]
    assert not s.on_spec(SPEC) and s.spec_mismatch == 0
    other = EnvSpec(env="fake", obs_labels=("a",), action_kind="discrete", action_n=3)
    assert not s.on_spec(other) and s.spec_mismatch == 1
    s.on_observation(obs(0, 0))
    s.on_reward(rew(0, 0, 0.0))
    s.on_observation(obs(0, 1))
    data = s.pack()
    t, _, _ = make(wait_for_restore=True)
    t.on_spec(SPEC)
    assert not t.ready() and t.drops_waiting_restore == 1 and "waiting for agent/restore" in t.state()
    t.restore(data)
    assert t.ready() and t.restored and t.transitions == 1 and t.actions_sent == 2
    assert isinstance(t.agent, CountingAgent) and t.agent.weights == 1.0


def test_under_a_run_token_the_state_is_sealed_and_only_one_sealed_restore_loads() -> None:
    mine, theirs = RunSeal("the run's own token", "fake"), RunSeal("another run's token", "fake")
    s, _, _ = make(seal=mine)
    s.on_spec(SPEC)
    s.on_observation(obs(0, 0))
    s.on_reward(rew(0, 0, 0.0))
    s.on_observation(obs(0, 1))
    sealed = s.pack()
    assert s.save_calls == 1 and b"weights" not in sealed
    plain = mine.open(STATE, sealed)  # what the trainer writes to disk
    forged = theirs.seal(RESTORE, plain)  # a well-formed checkpoint, sealed by someone else

    t, _, logs = make(seal=mine, wait_for_restore=True)
    for bad, why in ((plain, "not sealed"), (forged, "does not open"), (sealed, "does not open")):
        t.restore(bad)  # before the spec: refused at once, nothing kept
        assert "refused" in logs[-1] and why in logs[-1]
    assert t.refused_restore == 3 and t.stats()["refused_restore"] == 3
    t.restore(mine.seal(RESTORE, plain))
    t.on_spec(SPEC)
    assert t.restored and t.ready() and t.transitions == 1
    t.restore(mine.seal(RESTORE, plain))  # a replay, even a genuine one: one checkpoint per agent
    assert t.refused_restore == 4 and "already took one" in logs[-1]
    v, _, logs = make(seal=mine)  # not waiting for a checkpoint: none is taken
    v.restore(mine.seal(RESTORE, plain))
    assert v.refused_restore == 1 and "wait_for_restore:=true" in logs[-1]

    u, _, logs = make(wait_for_restore=True)  # no token here: a sealed checkpoint says what to give
    u.on_spec(SPEC)
    u.restore(mine.seal(RESTORE, plain))
    assert not u.restored and u.refused_restore == 1 and "run_token_file" in logs[-1]
    u.restore(plain)
    assert u.restored
