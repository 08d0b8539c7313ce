"""The bridge's step protocol with a fake clock and no ROS: exact counts and the order of messages."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from msgs_py.codecs import Action, Observation, ResetRequest, Reward, StepId
from sim_bridge.backends.base import BackendError
from sim_bridge.backends.fake import FakeBackend
from sim_bridge.config import BridgeConfig
from sim_bridge.stepper import Stepper
from tests.fakes import SplitFakeBackend


@dataclass
class Recorder:
    """A port that records what the stepper publishes, in order."""

    out: list[tuple[str, object]] = field(default_factory=list)

    def ask(self, obs: Observation) -> None:
        self.out.append(("ask", obs.id))

    def closing(self, obs: Observation) -> None:
        assert obs.final
        self.out.append(("closing", obs.id))

    def reward(self, rew: Reward) -> None:
        self.out.append(("reward", rew))

    def resend(self) -> None:
        self.out.append(("resend", None))

    def done(self) -> None:
        self.out.append(("done", None))

    def log(self, level: str, msg: str, throttle: str = "") -> None:
        self.out.append((level, msg))

    def kinds(self) -> list[str]:
        return [k for k, _ in self.out]

    def rewards(self) -> list[Reward]:
        return [r for k, r in self.out if k == "reward"]  # type: ignore[misc]


class Clock:
    """Fake monotonic time."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def make(backend=None, present: bool = True, **cfg) -> tuple[Stepper, Recorder, Clock]:
    clock, port = Clock(), Recorder()
    backend = backend if backend is not None else FakeBackend(episode_steps=3)
    stepper = Stepper(backend, BridgeConfig(**cfg), port, lambda: present, now=clock, absent="no agent here")
    return stepper, port, clock


def act(sid: StepId | None, a: int = 1, clipped: bool = False) -> Action:
    assert sid is not None
    return Action(sid.episode, sid.step, np.array([float(a)]), clipped)


def answer(stepper: Stepper, n: int, a: int = 1) -> None:
    for _ in range(n):
        stepper.on_action(act(stepper.expected, a))


def test_lockstep_episode_flow_and_limits() -> None:
    stepper, port, _ = make(max_steps=4, seed=7)
    assert stepper.expected is None and stepper.stats()["state"] == "waiting_for_agent"
    stepper.tick()
    assert stepper.started and port.out == [("ask", StepId(0, 0))]
    answer(stepper, 4)
    assert port.kinds() == [
        "ask",
        "reward",
        "ask",
        "reward",
        "ask",
        "reward",
        "closing",
        "ask",
        "reward",
        "done",
        "info",
    ]
    assert [r.id for r in port.rewards()] == [StepId(0, 0), StepId(0, 1), StepId(0, 2), StepId(1, 0)]
    assert port.out[6] == ("closing", StepId(0, 3)) and port.out[7] == ("ask", StepId(1, 0))
    assert port.rewards()[2].truncated and not port.rewards()[1].done
    assert stepper.finished and stepper.expected is None
    assert (stepper.total_steps, stepper.episodes, stepper.fallbacks, stepper.resends) == (4, 1, 0, 0)
    assert stepper.last_return == pytest.approx(sum(r.reward for r in port.rewards()[:3]))
    assert stepper.clock_s == 4.0 and stepper.stats()["state"] == "finished"
    n = len(port.out)
    stepper.on_action(act(StepId(1, 1)))  # after the end: ignored
    stepper.tick()
    assert len(port.out) == n


class Seeded(FakeBackend):
    """The fake backend, recording the seed of every reset."""

    def __init__(self, episode_steps: int) -> None:
        super().__init__(episode_steps=episode_steps)
        self.seeds: list[int] = []

    def reset(self, seed: int) -> np.ndarray:
        self.seeds.append(seed)
        return super().reset(seed)


def test_episode_seeds_follow_the_start_episode() -> None:
    backend = Seeded(episode_steps=2)
    stepper, port, _ = make(backend, seed=10, start_episode=5, max_episodes=2)
    stepper.tick()
    answer(stepper, 4)
    assert backend.seeds == [15, 16] and stepper.finished and stepper.episodes == 2
    assert [r.id for r in port.rewards()] == [StepId(5, 0), StepId(5, 1), StepId(6, 0), StepId(6, 1)]


def test_fixed_episode_seeds_replay_the_run_seed() -> None:
    backend = Seeded(episode_steps=2)
    stepper, _, _ = make(backend, seed=10, start_episode=5, max_episodes=2, episode_seeds="fixed")
    stepper.tick()
    answer(stepper, 4)
    assert backend.seeds == [10, 10] and stepper.episodes == 2
    with pytest.raises(ValueError, match="episode_seeds 'same' is not valid; choose one of: varied, fixed"):
        make(Seeded(episode_steps=2), episode_seeds="same")


def test_start_waits_for_the_agent_then_starts_anyway() -> None:
    stepper, port, clock = make(present=False, wait_for_agent_s=10.0)
    stepper.tick()
    clock.t += 9.99
    stepper.tick()
    assert not stepper.started and port.out == []
    clock.t += 0.01
    stepper.tick()
    assert stepper.started and port.out[0][0] == "warning" and "no agent here after 10.0 s" in str(port.out[0][1])
    assert port.out[1] == ("ask", StepId(0, 0))


def test_resend_then_fallback_on_the_wall_clock() -> None:
    stepper, port, clock = make(resend_after_s=0.5, fallback_after_s=2.0)
    stepper.tick()
    for dt in (0.49, 0.01, 0.49, 0.01):  # re-sends at 0.5 and 1.0 s
        clock.t += dt
        stepper.tick()
    assert port.kinds() == ["ask", "resend", "resend"] and stepper.resends == 2 == stepper.timeouts
    clock.t += 0.99
    stepper.tick()
    assert port.kinds()[-1] == "resend" and stepper.resends == 3
    clock.t += 0.01  # 2.0 s after the ask
    stepper.tick()
    rew = port.rewards()[0]
    assert rew.fallback and rew.id == StepId(0, 0) and int(rew.action[0]) == 0  # FakeBackend's fallback
    assert stepper.fallbacks == 1 and stepper.total_steps == 1 and port.out[-1] == ("ask", StepId(0, 1))
    clock.t += 0.3
    stepper.on_action(act(stepper.expected))
    assert not port.rewards()[1].fallback and stepper.fallbacks == 1


def test_live_deadline_applies_the_fallback() -> None:
    stepper, port, clock = make(mode="live", live_deadline_s=0.05, max_steps=3)
    stepper.tick()
    clock.t += 0.04
    stepper.tick()
    assert stepper.total_steps == 0
    clock.t += 0.01
    stepper.tick()
    assert stepper.total_steps == 1 and stepper.timeouts == 1 and port.rewards()[0].fallback
    stepper.on_action(act(stepper.expected))  # an answer in time is applied at once
    assert stepper.total_steps == 2 and not port.rewards()[1].fallback and stepper.timeouts == 1


def test_realtime_applies_the_newest_action_at_the_decision_tick() -> None:
    stepper, port, _ = make(mode="live", realtime=True, max_steps=3)
    assert stepper.tick_s == stepper.spec.decision_period_s
    stepper.tick()
    sid = stepper.expected
    stepper.on_action(act(sid, 1))
    stepper.on_action(act(sid, 2))
    assert stepper.total_steps == 0
    stepper.tick()
    assert int(port.rewards()[0].action[0]) == 2 and not port.rewards()[0].fallback
    stepper.tick()  # nothing came: the fallback
    assert port.rewards()[1].fallback and stepper.fallbacks == 1


def test_split_step_publishes_the_observation_before_the_reward() -> None:
    backend = SplitFakeBackend(episode_steps=3)
    stepper, port, clock = make(backend, max_steps=3)
    backend.expected = lambda: stepper.expected
    stepper.tick()
    answer(stepper, 1)
    assert port.kinds() == ["ask", "ask"]  # step 0's reward waits for the next action
    answer(stepper, 1)
    assert port.kinds() == ["ask", "ask", "reward", "ask"] and port.rewards()[0].id == StepId(0, 0)
    assert port.rewards()[0].metrics["l1"] == pytest.approx(1.0 - port.rewards()[0].reward)
    clock.t += stepper.tick_s  # no action within one tick: the reward goes out anyway
    stepper.tick()
    assert port.kinds()[-1] == "reward" and port.rewards()[-1].id == StepId(0, 1)
    answer(stepper, 1)  # the episode's last step: its reward at once, then the closing observation
    assert port.kinds()[-4:] == ["reward", "closing", "done", "info"] and stepper.finished
    assert [t for t, _, _ in backend.finishes] == [1, 2, 3]
    assert [given for _, _, given in backend.finishes] == [True, False, False]


def test_split_fault_after_the_observation_voids_it_and_ends_the_episode() -> None:
    backend = SplitFakeBackend(episode_steps=10, fail_finish_at_step=2)
    stepper, port, _ = make(backend, max_steps=4)
    stepper.tick()
    answer(stepper, 2)  # step 1's finish runs when step 2's action is handed over: it fails there
    void = StepId(0, 2)
    assert ("ask", void) in port.out
    answer(stepper, 1)
    rews = port.rewards()
    assert [r.id for r in rews] == [StepId(0, 0), StepId(0, 1)] and rews[1].truncated and rews[1].metrics == {}
    assert "closing" not in port.kinds()  # the observation already sent ends the episode
    assert stepper.sim_faults == 1 and stepper.episodes == 1 and stepper.expected == StepId(1, 0)
    assert stepper.total_steps == 2  # the action for the void observation was not a step


def test_step_fault_truncates_the_episode_and_reset_faults_stop_the_run() -> None:
    stepper, port, _ = make(FakeBackend(episode_steps=5, fail_at_step=2), max_steps=3)
    stepper.tick()
    answer(stepper, 2)
    rew = port.rewards()[1]
    assert rew.truncated and rew.reward == 0.0 and stepper.sim_faults == 1 and stepper.episodes == 1
    assert stepper.expected == StepId(1, 0)

    class NoReset(FakeBackend):
        def reset(self, seed: int) -> np.ndarray:
            raise BackendError("gone")

    stepper, port, _ = make(NoReset())
    stepper.tick()
    assert stepper.finished and stepper.sim_faults == 3 and port.kinds() == ["error"] * 4


def test_infeasible_actions_are_counted_and_taken_as_sent() -> None:
    class Masked(FakeBackend):
        def __init__(self) -> None:
            super().__init__(episode_steps=5)
            self._spec = replace(self._spec, action_mask=(1, 2, 3))

    stepper, port, _ = make(Masked())
    stepper.tick()
    obs0 = stepper._last_obs
    a = next(i for i in range(3) if obs0[i + 1] < 0.5)
    stepper.on_action(act(stepper.expected, a))
    assert stepper.infeasible == 1 and stepper.total_steps == 1 and port.kinds()[1] == "warning"


def test_halt_ignores_actions_and_ticks_and_drops_are_counted() -> None:
    stepper, port, clock = make()
    stepper.tick()
    stepper.drop("malformed", "short")
    stepper.drop("malformed", "short")
    assert stepper.stats()["dropped_malformed"] == 2
    stepper.halt()
    sid = stepper.expected
    stepper.on_action(act(sid))
    clock.t += 5.0
    stepper.tick()
    assert stepper.total_steps == 0 and stepper.fallbacks == 0 and port.kinds() == ["ask", "warning", "warning"]


def test_the_wait_for_each_action_is_measured_from_its_ask() -> None:
    stepper, _, clock = make(max_steps=10)
    stepper.tick()
    assert np.isnan(float(stepper.stats()["action_wait_ms_p99"]))
    for wait_s in (0.001, 0.002, 0.003, 0.004, 0.100):
        clock.t += wait_s
        answer(stepper, 1)
    stats = stepper.stats()
    assert stats["action_wait_ms_p50"] == pytest.approx(3.0) and stats["action_wait_ms_p99"] == pytest.approx(96.16)


def test_a_flood_of_bad_actions_runs_a_starved_watchdog() -> None:
    # The timer's ticks never come (a flooded executor); the dropped actions run the watchdog.
    stepper, port, clock = make(max_steps=10, resend_after_s=0.5, fallback_after_s=2.0)
    stepper.tick()
    asked = stepper.expected
    for _ in range(290):  # 2.9 s of bad actions, one every 10 ms
        clock.t += 0.01
        stepper.drop("ahead", "a flood")
        stepper.tick_if_late()
    # re-sent at 0.5, 1.0, 1.5 s, the fallback at 2 s, the next step re-sent at 2.5 s
    assert stepper.resends == 4 and stepper.fallbacks == 1 and stepper.expected != asked
    assert stepper.drops["ahead"] == 290


# --- episodes begun on request (episode_start request: a client such as the Gymnasium env) ------
class SeedLog(FakeBackend):
    """The fake backend, remembering the seed of every reset."""

    def __init__(self) -> None:
        super().__init__(episode_steps=3)
        self.seeds: list[int] = []

    def reset(self, seed: int) -> np.ndarray:
        self.seeds.append(seed)
        return super().reset(seed)


def test_a_reset_request_begins_each_episode_with_its_seed_and_none_begins_without_one() -> None:
    backend = SeedLog()
    stepper, port, clock = make(backend, episode_start="request", seed=7)
    clock.t += 60.0
    stepper.tick()  # the agent is there: an auto bridge would start now, this one waits
    assert stepper.expected is None and stepper.stats()["state"] == "waiting_for_reset"
    stepper.on_reset(ResetRequest(None, 123))
    assert stepper.expected == StepId(0, 0) and backend.seeds == [123]
    answer(stepper, 3)  # the episode ends: no next one until asked
    assert stepper.expected is None and stepper.episodes == 1 and port.kinds()[-1] == "closing"
    stepper.on_reset(ResetRequest(0))  # no seed: the bridge's own, seed + episode
    assert stepper.expected == StepId(1, 0) and backend.seeds == [123, 8]


def test_a_reset_mid_episode_closes_it_and_a_resent_or_early_one_is_dropped() -> None:
    stepper, port, _ = make(SeedLog(), episode_start="request")
    stepper.on_reset(ResetRequest(None, 5))
    stepper.on_reset(ResetRequest(0, 5))
    answer(stepper, 1)
    stepper.on_reset(ResetRequest(0, 5))  # overtaken by the one after episode 0: stale
    stepper.on_reset(ResetRequest(3, 5))  # after an episode not yet begun: ahead
    assert stepper.expected == StepId(1, 1) and stepper.reset_drops["stale"] == 1 and stepper.reset_drops["ahead"] == 1
    stepper.on_reset(ResetRequest(1, 6))
    assert ("closing", StepId(1, 1)) in port.out and stepper.expected == StepId(2, 0)
    assert stepper.abandoned == 2 and stepper.resets == 3 and stepper.episodes == 0  # abandoned is not finished
    assert stepper.stats()["dropped_reset_stale"] == 1


def test_a_bridge_that_begins_its_own_episodes_drops_reset_requests() -> None:
    stepper, _, _ = make()
    stepper.tick()
    stepper.on_reset(ResetRequest(0, 5))
    assert stepper.expected == StepId(0, 0) and stepper.reset_drops["ahead"] == 1


def test_a_split_step_pending_at_a_reset_gets_its_reward_first() -> None:
    stepper, port, _ = make(SplitFakeBackend(episode_steps=5), episode_start="request")
    stepper.on_reset(ResetRequest(None, 1))
    answer(stepper, 2)  # step 1's reward waits for the next action
    assert [r.step for r in port.rewards()] == [0]
    stepper.on_reset(ResetRequest(0, 2))
    assert [r.step for r in port.rewards()] == [0, 1]
    assert ("closing", StepId(0, 2)) in port.out and stepper.expected == StepId(1, 0)
