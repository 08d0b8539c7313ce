"""The network bridge's step protocol with a fake clock and no ROS: one step of the whole network
once every entity's action is there; an entity that does not answer falls back alone."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from msgs_py.codecs import Action, Observation, ResetRequest, Reward, StepId
from sim_bridge.config import BridgeConfig
from sim_bridge.network_stepper import NetworkStepper
from tests.fakes import FakeNetworkBackend


@dataclass
class Recorder:
    """A port that records what the stepper publishes, per entity, in order."""

    out: list[tuple[str, str, object]] = field(default_factory=list)

    def ask(self, ns: str, obs: Observation) -> None:
        self.out.append(("ask", ns, obs.id))

    def closing(self, ns: str, obs: Observation) -> None:
        assert obs.final
        self.out.append(("closing", ns, obs.id))

    def reward(self, ns: str, rew: Reward) -> None:
        self.out.append(("reward", ns, rew))

    def resend(self, ns: str) -> None:
        self.out.append(("resend", ns, None))

    def done(self) -> None:
        self.out.append(("done", "", None))

    def log(self, level: str, msg: str, throttle: str = "") -> None:
        self.out.append((level, "", msg))

    def of(self, kind: str, ns: str = "") -> list[object]:
        return [x for k, n, x in self.out if k == kind and (not ns or n == ns)]


class Clock:
    def __init__(self) -> None:
        self.t = 50.0

    def __call__(self) -> float:
        return self.t


def make(backend: FakeNetworkBackend | None = None, present: bool = True, **cfg: object):
    clock, port = Clock(), Recorder()
    backend = backend or FakeNetworkBackend()
    stepper = NetworkStepper(backend, BridgeConfig(**cfg), port, lambda: present, now=clock)  # type: ignore[arg-type]
    return stepper, port, clock, backend


def act(stepper: NetworkStepper, ns: str, a: int = 1) -> None:
    sid = stepper.expected
    assert sid is not None
    stepper.on_action(ns, Action(sid.episode, sid.step, np.array([float(a)]), False))


def test_the_network_steps_once_every_entity_has_answered() -> None:
    stepper, port, _, backend = make(max_steps=7)
    stepper.tick()
    assert port.of("ask") == [StepId(0, 0)] * 3 and stepper.waiting_for() == ["a", "b", "c"]
    act(stepper, "a", 2)
    act(stepper, "c", 1)
    assert not backend.steps and stepper.waiting_for() == ["b"]
    act(stepper, "b", 0)
    assert backend.steps == [{"a": 2, "b": 0, "c": 1}]
    assert [r.id for r in port.of("reward", "b")] == [StepId(0, 0)]  # type: ignore[attr-defined]
    assert port.of("ask", "b") == [StepId(0, 0), StepId(0, 1)]
    for _ in range(6):  # the rest of episode 0 (5 steps) and 2 of episode 1
        for ns in ("a", "b", "c"):
            if stepper.expected is not None:
                act(stepper, ns)
    assert stepper.finished and stepper.total_steps == 7 and stepper.episodes == 1
    assert port.of("closing", "a") == [StepId(0, 5)] and port.of("ask", "c")[5] == StepId(1, 0)
    rewards = port.of("reward", "a")
    assert rewards[4].truncated and not any(r.fallback for r in rewards)  # type: ignore[attr-defined]
    assert stepper.counts["a"].last_return == pytest.approx(sum(r.reward for r in rewards[:5]))  # type: ignore[attr-defined]
    assert stepper.stats("a")["state"] == "finished" and stepper.stats("a")["network_entities"] == 3


def test_an_entity_that_does_not_answer_is_resent_then_falls_back_alone() -> None:
    stepper, port, clock, backend = make(resend_after_s=0.5, fallback_after_s=2.0)
    stepper.tick()
    act(stepper, "a", 2)
    act(stepper, "b", 2)
    clock.t += 0.6
    stepper.tick()
    assert port.of("resend") == [None] and [n for k, n, _ in port.out if k == "resend"] == ["c"]
    clock.t += 1.5
    stepper.tick()
    assert backend.steps == [{"a": 2, "b": 2, "c": 0}]  # c's fallback, the others' own actions
    fell = {ns: port.of("reward", ns)[0].fallback for ns in "abc"}  # type: ignore[attr-defined]
    assert fell == {"a": False, "b": False, "c": True}
    assert (stepper.counts["c"].fallbacks, stepper.counts["a"].fallbacks) == (1, 0)
    assert stepper.stats("c")["fallbacks"] == 1 and stepper.stats("a")["network_fallbacks"] == 1
    assert any("from c after 2.0 s" in str(x) for k, _, x in port.out if k == "warning")


def test_a_second_action_of_one_entity_is_dropped_as_duplicate() -> None:
    stepper, _, _, backend = make()
    stepper.tick()
    act(stepper, "a", 1)
    act(stepper, "a", 2)
    assert stepper.counts["a"].drops["duplicate"] == 1 and stepper.waiting_for() == ["b", "c"]
    act(stepper, "b")
    act(stepper, "c")
    assert backend.steps == [{"a": 1, "b": 1, "c": 1}]


def test_live_steps_at_the_deadline_with_the_actions_there() -> None:
    stepper, port, clock, backend = make(mode="live", live_deadline_s=0.05)
    stepper.tick()
    act(stepper, "b", 2)
    clock.t += 0.06
    stepper.tick()
    assert backend.steps == [{"a": 0, "b": 2, "c": 0}]
    assert stepper.counts["a"].timeouts == 1 and stepper.counts["b"].timeouts == 0
    assert port.of("ask", "a")[-1] == StepId(0, 1)


def test_a_reset_request_on_any_entity_resets_the_network() -> None:
    stepper, port, _, backend = make(episode_start="request")
    stepper.tick()
    assert not stepper.started and stepper.stats("a")["state"] == "waiting_for_reset"
    stepper.on_reset("b", ResetRequest(None, 40))
    assert port.of("ask") == [StepId(0, 0)] * 3
    for ns in "abc":
        act(stepper, ns)
    stepper.on_reset("a", ResetRequest(0, 41))
    assert stepper.abandoned == 1 and port.of("closing", "c") == [StepId(0, 1)]
    assert port.of("ask", "a")[-1] == StepId(1, 0)
    stepper.on_reset("c", ResetRequest(0, 42))  # after episode 0: overtaken
    assert stepper.counts["c"].reset_drops["stale"] == 1 and stepper.resets == 2
    auto, _, _, _ = make()
    auto.on_reset("a", ResetRequest(None, 1))
    assert auto.counts["a"].reset_drops["ahead"] == 1


def test_a_simulator_fault_truncates_the_episode_for_every_entity() -> None:
    stepper, port, _, _ = make(FakeNetworkBackend(fail_at_step=2), max_episodes=1)
    stepper.tick()
    for _ in range(2):
        for ns in "abc":
            act(stepper, ns)
    assert stepper.sim_faults == 1 and stepper.episodes == 1 and stepper.finished
    assert all(port.of("reward", ns)[-1].truncated for ns in "abc")  # type: ignore[attr-defined]


def test_start_waits_for_every_agent_then_starts_anyway() -> None:
    stepper, port, clock, _ = make(present=False, wait_for_agent_s=1.0)
    stepper.tick()
    assert not stepper.started
    clock.t += 1.1
    stepper.tick()
    assert stepper.started and any("starting anyway" in str(x) for k, _, x in port.out if k == "warning")
