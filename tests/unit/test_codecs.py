"""Round trips and every rejection of the contract codecs (no nodes involved)."""

from __future__ import annotations

import array
import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from std_msgs.msg import Float64MultiArray, String

from msgs_py import codecs
from msgs_py.codecs import Action, Observation, Reward, StepId, check_step
from msgs_py.errors import ContractError
from msgs_py.spec import CONTRACT_VERSION, EnvSpec
from msgs_py.topics import Topics, normalize_ns

DISCRETE = EnvSpec(
    env="t",
    obs_labels=("a", "b", "c"),
    action_kind="discrete",
    action_n=4,
    metric_names=("wait", "delay"),
    episode_metrics=("delay",),
    action_determined=(0,),
)
BOX = EnvSpec(env="t", obs_labels=("a", "b"), action_kind="box", action_low=(-2.0, 0.0), action_high=(2.0, 1.0))

finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e12, max_value=1e12)
ids = st.integers(min_value=0, max_value=2**40)


def raw(values: list[float]) -> Float64MultiArray:
    m = Float64MultiArray()
    m.data = array.array("d", values)
    return m


def kind_of(fn, *args, **kwargs) -> str:
    with pytest.raises(ContractError) as err:
        fn(*args, **kwargs)
    assert err.value.reason  # a precise reason is always given
    return err.value.kind


# ------------------------------------------------------------------ spec


def test_spec_round_trip_and_fields() -> None:
    for spec in (DISCRETE, BOX):
        back = codecs.decode_spec(codecs.encode_spec(spec))
        assert back == spec
    assert DISCRETE.action_size == 1 and BOX.action_size == 2 and BOX.obs_size == 2
    d = json.loads(DISCRETE.to_json())
    assert d["contract_version"] == CONTRACT_VERSION and d["action"] == {"kind": "discrete", "n": 4}


@pytest.mark.parametrize(
    "mutate, kind",
    [
        (lambda d: d.update(contract_version=CONTRACT_VERSION + 1), "version"),
        (lambda d: d["observation"].update(size=7), "malformed"),
        (lambda d: d.update(action={"kind": "multi"}), "malformed"),
        (lambda d: d.update(action={"kind": "discrete", "n": 0}), "malformed"),
        (lambda d: d.update(action={"kind": "box", "low": [1.0], "high": [0.0]}), "malformed"),
        (lambda d: d.update(action={"kind": "box", "low": [0.0], "high": [1.0, 2.0]}), "malformed"),
        (lambda d: d["observation"].update(action_determined=[3]), "malformed"),
        (lambda d: d.update(decision_period_s=0), "malformed"),
        (lambda d: d.update(episode_metrics=["nope"]), "malformed"),
        (lambda d: d.pop("env"), "malformed"),
    ],
)
def test_spec_rejections(mutate, kind) -> None:
    d = json.loads(DISCRETE.to_json())
    mutate(d)
    assert kind_of(codecs.decode_spec, String(data=json.dumps(d))) == kind


def test_spec_not_json() -> None:
    assert kind_of(codecs.decode_spec, String(data="{oops")) == "malformed"
    assert kind_of(codecs.decode_spec, String(data="[1, 2]")) == "malformed"


# ------------------------------------------------------------------ round trips (property based)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 40), e=ids, t=ids, final=st.booleans(), data=st.data())
def test_observation_round_trip(n: int, e: int, t: int, final: bool, data) -> None:
    spec = EnvSpec(env="t", obs_labels=tuple(f"o{i}" for i in range(n)), action_kind="discrete", action_n=2)
    values = np.array(data.draw(st.lists(finite, min_size=n, max_size=n)))
    sim_time = data.draw(finite)
    back = codecs.decode_observation(codecs.encode_observation(Observation(e, t, sim_time, final, values)), spec)
    assert (back.episode, back.step, back.final, back.sim_time) == (e, t, final, sim_time)
    np.testing.assert_array_equal(back.values, values)


@settings(max_examples=60, deadline=None)
@given(
    k=st.integers(1, 6),
    m=st.integers(0, 5),
    e=ids,
    t=ids,
    flags=st.tuples(st.booleans(), st.booleans(), st.booleans()),
    data=st.data(),
)
def test_reward_round_trip_box(k: int, m: int, e: int, t: int, flags, data) -> None:
    names = tuple(f"m{i}" for i in range(m))
    spec = EnvSpec(
        env="t",
        obs_labels=("x",),
        action_kind="box",
        action_low=(-1.0,) * k,
        action_high=(1.0,) * k,
        metric_names=names,
    )
    action = np.array(data.draw(st.lists(st.floats(-1, 1), min_size=k, max_size=k)))
    metrics = {nm: data.draw(finite) for nm in names}
    r = Reward(e, t, data.draw(finite), flags[0], flags[1], flags[2], 5.0, action, metrics)
    back = codecs.decode_reward(codecs.encode_reward(r, spec), spec)
    assert (back.episode, back.step, back.reward, back.terminated, back.truncated, back.fallback) == (
        e,
        t,
        r.reward,
        *flags,
    )
    np.testing.assert_array_equal(back.action, action)
    assert back.metrics == metrics


@settings(max_examples=60, deadline=None)
@given(e=ids, t=ids, a=st.integers(0, 3))
def test_action_round_trip_discrete(e: int, t: int, a: int) -> None:
    msg = codecs.encode_action(Action(e, t, np.array([float(a)])))
    back = codecs.decode_action(msg, DISCRETE, expected=StepId(e, t))
    assert back.id == StepId(e, t) and back.values[0] == a and not back.clipped


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 10), wrong=st.integers(0, 30), data=st.data())
def test_any_wrong_size_is_rejected(n: int, wrong: int, data) -> None:
    spec = EnvSpec(env="t", obs_labels=tuple(f"o{i}" for i in range(n)), action_kind="discrete", action_n=3)
    if wrong == 4 + n:
        wrong += 1
    msg = raw(data.draw(st.lists(finite, min_size=wrong, max_size=wrong)))
    assert kind_of(codecs.decode_observation, msg, spec) == "malformed"


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 10), bad=st.sampled_from([float("nan"), float("inf"), float("-inf")]), data=st.data())
def test_any_non_finite_value_is_rejected(n: int, bad: float, data) -> None:
    spec = EnvSpec(env="t", obs_labels=tuple(f"o{i}" for i in range(n)), action_kind="discrete", action_n=3)
    values = [0.0, 1.0, 0.0, 0.0] + [0.5] * n
    values[data.draw(st.integers(0, len(values) - 1))] = bad
    with pytest.raises(ContractError, match="NaN/Inf"):
        codecs.decode_observation(raw(values), spec)


# ------------------------------------------------------------------ specific rejections


def test_observation_rejections() -> None:
    ok = [1, 2, 0.5, 0, 1, 2, 3]
    assert codecs.decode_observation(raw(ok), DISCRETE).values.tolist() == [1, 2, 3]
    assert kind_of(codecs.decode_observation, raw([-1, 2, 0.5, 0, 1, 2, 3]), DISCRETE) == "malformed"  # episode < 0
    assert kind_of(codecs.decode_observation, raw([1, 2.5, 0.5, 0, 1, 2, 3]), DISCRETE) == "malformed"  # step not int
    assert kind_of(codecs.decode_observation, raw([1, 2, 0.5, 0.5, 1, 2, 3]), DISCRETE) == "malformed"  # final flag
    m = raw(ok)
    m.layout.data_offset = 1
    assert kind_of(codecs.decode_observation, m, DISCRETE) == "malformed"


def test_reward_rejections() -> None:
    good = [0, 3, -1.0, 0, 1, 0, 10.0, 2, 0.5, 7.0]
    r = codecs.decode_reward(raw(good), DISCRETE)
    assert r.truncated and r.done and r.action.tolist() == [2] and r.metrics == {"wait": 0.5, "delay": 7.0}
    assert kind_of(codecs.decode_reward, raw(good[:-1]), DISCRETE) == "malformed"
    bad_action = list(good)
    bad_action[7] = 9  # not a valid discrete action
    assert kind_of(codecs.decode_reward, raw(bad_action), DISCRETE) == "malformed"
    bad_flag = list(good)
    bad_flag[3] = 2
    assert kind_of(codecs.decode_reward, raw(bad_flag), DISCRETE) == "malformed"


def test_action_rejections_discrete() -> None:
    exp, prev = StepId(2, 5), StepId(2, 4)
    assert kind_of(codecs.decode_action, raw([2, 5, 4]), DISCRETE, exp, prev) == "malformed"  # out of range
    assert kind_of(codecs.decode_action, raw([2, 5, 1.5]), DISCRETE, exp, prev) == "malformed"  # not integral
    assert kind_of(codecs.decode_action, raw([2, 5, float("nan")]), DISCRETE, exp, prev) == "malformed"
    assert kind_of(codecs.decode_action, raw([2, 5]), DISCRETE, exp, prev) == "malformed"
    assert kind_of(codecs.decode_action, raw([2, 4, 1]), DISCRETE, exp, prev) == "duplicate"
    assert kind_of(codecs.decode_action, raw([2, 3, 1]), DISCRETE, exp, prev) == "stale"
    assert kind_of(codecs.decode_action, raw([1, 9, 1]), DISCRETE, exp, prev) == "stale"
    assert kind_of(codecs.decode_action, raw([2, 6, 1]), DISCRETE, exp, prev) == "ahead"
    assert kind_of(codecs.decode_action, raw([3, 0, 1]), DISCRETE, exp, prev) == "ahead"
    assert codecs.decode_action(raw([2, 5, 3]), DISCRETE, exp, prev).values.tolist() == [3]


def test_action_bounds_box_reject_or_clip() -> None:
    exp = StepId(0, 0)
    assert kind_of(codecs.decode_action, raw([0, 0, 2.5, 0.5]), BOX, exp) == "out_of_bounds"
    a = codecs.decode_action(raw([0, 0, 2.5, -0.25]), BOX, exp, clip=True)
    assert a.clipped and a.values.tolist() == [2.0, 0.0]
    b = codecs.decode_action(raw([0, 0, -2.0, 1.0]), BOX, exp)
    assert not b.clipped and b.values.tolist() == [-2.0, 1.0]


def test_check_step_order() -> None:
    check_step(StepId(1, 1), StepId(1, 1))
    assert StepId(0, 99) < StepId(1, 0) < StepId(1, 1)
    assert kind_of(check_step, StepId(1, 0), StepId(1, 1)) == "stale"


def test_stats_and_clock() -> None:
    msg = codecs.encode_stats("bridge", {"steps": 3, "state": "running"})
    assert codecs.decode_stats(msg) == {"bridge": {"steps": "3", "state": "running"}}
    c = codecs.encode_clock(12.25).clock
    assert (c.sec, c.nanosec) == (12, 250_000_000)
    c = codecs.encode_clock(0.9999999999).clock
    assert (c.sec, c.nanosec) == (1, 0)


def test_topics_and_namespaces() -> None:
    t = Topics.of("tls_1")
    assert (t.spec, t.observation, t.reward, t.action, t.stats, t.agent_state) == (
        "/tls_1/spec",
        "/tls_1/observation",
        "/tls_1/reward",
        "/tls_1/action",
        "/tls_1/stats",
        "/tls_1/agent/state",
    )
    assert normalize_ns("/a/b/") == "/a/b"
    for bad in ("", "/", "1abc", "a-b", "a//b"):
        with pytest.raises(ValueError, match="not a valid ROS name"):
            normalize_ns(bad)


def test_stream_tags_ride_in_the_layout_and_a_foreign_one_is_named() -> None:
    spec = dataclasses.replace(BOX, stream="run-a1")
    assert EnvSpec.from_json(spec.to_json()).stream == "run-a1" and "stream" not in json.loads(BOX.to_json())
    assert spec == BOX  # the stream is not part of the spaces (a resumed run gets a new one)
    obs = codecs.encode_observation(Observation(0, 1, 5.0, False, np.zeros(spec.obs_size)), spec.stream)
    assert codecs.stream_of(obs) == "run-a1" and codecs.decode_observation(obs, spec).step == 1
    rew = Reward(0, 1, -1.0, False, False, False, 5.0, np.zeros(spec.action_size), {})
    assert codecs.stream_of(codecs.encode_reward(rew, spec)) == "run-a1"
    untagged = codecs.encode_action(Action(0, 1, np.zeros(spec.action_size)))
    assert codecs.stream_of(untagged) == "" and untagged.layout.dim[-1].label == "action"
    codecs.check_stream_tag(obs, "run-a1", "observation")
    codecs.check_stream_tag(untagged, "", "action")
    for msg, expected in ((obs, "run-b2"), (untagged, "run-a1"), (obs, "")):
        with pytest.raises(ContractError) as err:
            codecs.check_stream_tag(msg, expected, "observation")
        assert err.value.kind == "foreign" and "this run's is" in err.value.reason
    with pytest.raises(ContractError, match="letters, digits"):
        dataclasses.replace(spec, stream="a b")


def test_reset_round_trip_with_none_as_minus_one_and_bad_values_rejected() -> None:
    from msgs_py.codecs import ResetRequest, decode_reset, encode_reset, stream_of

    for req in (ResetRequest(), ResetRequest(4, 123), ResetRequest(None, 0), ResetRequest(0, None)):
        msg = encode_reset(req, "run1")
        assert decode_reset(msg) == req and stream_of(msg) == "run1"
    assert list(encode_reset(ResetRequest()).data) == [-1.0, -1.0]
    for data in ([-2.0, 1.0], [0.5, 1.0], [1.0], [1.0, float("nan")]):
        msg = encode_reset(ResetRequest(0, 0))
        msg.data = array.array("d", data)
        with pytest.raises(ContractError) as exc:
            decode_reset(msg)
        assert exc.value.kind == "malformed"
