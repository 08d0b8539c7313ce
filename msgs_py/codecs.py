"""Codecs between domain values and standard ROS 2 messages: the only code touching message fields.

Wire format of the hot topics (``std_msgs/Float64MultiArray``, ``data_offset`` 0; ``layout.dim``
is filled with the labels below for readers, and ignored on decode — only ``data`` counts):

- observation: ``[episode, step, sim_time, final, obs_0 .. obs_{n-1}]``
- reward:      ``[episode, step, reward, terminated, truncated, fallback, sim_time,
  action_0 .. action_{k-1}, metric_0 .. metric_{m-1}]``
- action:      ``[episode, step, action_0 .. action_{k-1}]``
- reset:       ``[after_episode, seed]`` (a client that drives the episodes: begin the next
  episode now, reset with ``seed``; -1 for after_episode: whichever is the newest, for seed: the
  bridge's own)

``n`` = observation size, ``k`` = action size (1 for discrete: the index), ``m`` = number of
``metric_names`` in the spec. Flags are 0.0 or 1.0; ids are non-negative integers.

Stream tag (optional): a last, empty ``layout.dim`` labelled ``stream:<id>`` names the run a
message belongs to (the spec's ``stream``). A node bound to a stream drops messages tagged with
another one as ``foreign``: a second stack on the same namespace is not heard. It is not
authentication: anyone who reads a topic can copy the tag (see the README on SROS2).
"""

from __future__ import annotations

import array
import functools
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

from msgs_py.errors import ContractError
from msgs_py.spec import EnvSpec

OBS_HEADER = ("episode", "step", "sim_time", "final")
REWARD_HEADER = ("episode", "step", "reward", "terminated", "truncated", "fallback", "sim_time")
ACTION_HEADER = ("episode", "step")
RESET_HEADER = ("after_episode", "seed")


@dataclass(frozen=True, order=True)
class StepId:
    """(episode, step): orders messages; ``(e, t) < (e', t')`` means older."""

    episode: int
    step: int


@dataclass(frozen=True)
class Observation:
    """State ``s_t`` of episode ``episode``; ``final`` marks the last state of an episode (no action)."""

    episode: int
    step: int
    sim_time: float
    final: bool
    values: np.ndarray

    @property
    def id(self) -> StepId:
        """Its (episode, step)."""
        return StepId(self.episode, self.step)


@dataclass(frozen=True)
class Reward:
    """Outcome of the action for step ``step``: reward, flags, the executed action, metrics."""

    episode: int
    step: int
    reward: float
    terminated: bool
    truncated: bool
    fallback: bool
    sim_time: float
    action: np.ndarray
    metrics: dict[str, float]

    @property
    def id(self) -> StepId:
        """Its (episode, step)."""
        return StepId(self.episode, self.step)

    @property
    def done(self) -> bool:
        """The episode ended with this step."""
        return self.terminated or self.truncated


@dataclass(frozen=True)
class Action:
    """The action answering observation (episode, step); ``clipped`` when decode clipped it."""

    episode: int
    step: int
    values: np.ndarray
    clipped: bool = False

    @property
    def id(self) -> StepId:
        """Its (episode, step)."""
        return StepId(self.episode, self.step)


# ---------------------------------------------------------------- helpers


STREAM_LABEL = "stream:"


def stream_of(msg: Float64MultiArray) -> str:
    """The stream a hot message is tagged with ("" when untagged)."""
    dims = msg.layout.dim
    last = dims[-1].label if dims else ""
    return last[len(STREAM_LABEL) :] if last.startswith(STREAM_LABEL) else ""


def tag_stream(msg: Float64MultiArray, stream: str) -> Float64MultiArray:
    """Tag ``msg`` with ``stream`` (an empty last ``layout.dim``; nothing for an empty stream)."""
    if stream:
        msg.layout.dim = [*msg.layout.dim, MultiArrayDimension(label=STREAM_LABEL + stream, size=0, stride=0)]
    return msg


def check_stream_tag(msg: Float64MultiArray, expected: str, what: str) -> None:
    """ContractError ``foreign`` unless ``msg`` is tagged with ``expected`` ("" = untagged)."""
    got = stream_of(msg)
    if got != expected:
        theirs, ours = got or "(untagged)", expected or "(untagged)"
        raise ContractError("foreign", f"{what} of stream {theirs!r}; this run's is {ours!r}")


@functools.lru_cache(maxsize=256)
def _layout(shape: tuple[tuple[str, int], ...], stream: str) -> tuple[MultiArrayDimension, ...]:
    """The ``layout.dim`` of a message of this shape and stream: built once (a hot topic's labels and
    sizes never change), shared read-only by every message of that shape."""
    dims = [MultiArrayDimension(label=label, size=n, stride=n) for label, n in shape]
    if stream:
        dims.append(MultiArrayDimension(label=STREAM_LABEL + stream, size=0, stride=0))
    return tuple(dims)


def _pack(sections: list[tuple[str, list[float] | np.ndarray]], stream: str = "") -> Float64MultiArray:
    msg = Float64MultiArray()
    parts = [np.asarray(v, dtype=np.float64).ravel() for _, v in sections]
    flat = np.concatenate(parts) if parts else np.zeros(0)
    msg.layout.dim = list(_layout(tuple((label, len(p)) for (label, _), p in zip(sections, parts)), stream))
    msg.layout.data_offset = 0
    msg.data = array.array("d", flat.tobytes())  # bulk copy; per-element assignment is slow
    return msg


def _data(msg: Float64MultiArray, expected_len: int, what: str) -> np.ndarray:
    data = np.frombuffer(msg.data, dtype=np.float64) if len(msg.data) else np.zeros(0)
    if msg.layout.data_offset != 0:
        raise ContractError("malformed", f"{what}: layout.data_offset must be 0, got {msg.layout.data_offset}")
    if data.size != expected_len:
        raise ContractError("malformed", f"{what}: {data.size} values, expected {expected_len}")
    bad = ~np.isfinite(data)
    if bad.any():
        raise ContractError("malformed", f"{what}: NaN/Inf at index {int(np.flatnonzero(bad)[0])}")
    return data


def _uint(x: float, name: str, what: str) -> int:
    if x < 0 or not float(x).is_integer() or x > 2**53:
        raise ContractError("malformed", f"{what}: {name} must be a non-negative integer, got {x}")
    return int(x)


def _flag(x: float, name: str, what: str) -> bool:
    if x not in (0.0, 1.0):
        raise ContractError("malformed", f"{what}: {name} must be 0 or 1, got {x}")
    return bool(x == 1.0)


def check_step(got: StepId, expected: StepId, previous: StepId | None = None, what: str = "message") -> None:
    """Raise ContractError unless ``got == expected``.

    ``previous`` is the last id already handled: a repeat of it is a ``duplicate``; anything
    older than ``expected`` is ``stale``; anything newer is ``ahead`` (it cannot be legitimate).
    """
    if got == expected:
        return
    if previous is not None and got == previous:
        raise ContractError("duplicate", f"{what} for {_fmt_id(got)} was already handled")
    if got < expected:
        raise ContractError("stale", f"{what} for {_fmt_id(got)} is older than the expected {_fmt_id(expected)}")
    raise ContractError("ahead", f"{what} for {_fmt_id(got)} is ahead of the expected {_fmt_id(expected)}")


def _fmt_id(i: StepId) -> str:
    return f"(episode {i.episode}, step {i.step})"


def _validate_action_values(values: np.ndarray, spec: EnvSpec, clip: bool, what: str) -> tuple[np.ndarray, bool]:
    if spec.action_kind == "discrete":
        a = values[0]
        if not a.is_integer() or not 0 <= a < spec.action_n:
            raise ContractError(
                "malformed", f"{what}: discrete action must be an integer in [0, {spec.action_n}), got {a}"
            )
        return values, False
    low, high = np.asarray(spec.action_low), np.asarray(spec.action_high)
    outside = (values < low) | (values > high)
    if not outside.any():
        return values, False
    if clip:
        return np.clip(values, low, high), True
    i = int(np.flatnonzero(outside)[0])
    raise ContractError(
        "out_of_bounds",
        f"{what}: action[{i}] = {values[i]} is outside [{low[i]}, {high[i]}]",
    )


# ---------------------------------------------------------------- spec


def encode_spec(spec: EnvSpec) -> String:
    """The latched ``/<ns>/spec`` message."""
    return String(data=spec.to_json())


def decode_spec(msg: String) -> EnvSpec:
    """Parse ``/<ns>/spec``; raises ContractError (``malformed`` or ``version``)."""
    return EnvSpec.from_json(msg.data)


# ---------------------------------------------------------------- observation


def encode_observation(obs: Observation, stream: str = "") -> Float64MultiArray:
    """``/<ns>/observation`` (tagged with ``stream`` if given)."""
    header = [obs.episode, obs.step, obs.sim_time, float(obs.final)]
    return _pack([("header:" + ",".join(OBS_HEADER), header), ("observation", obs.values)], stream)


def decode_observation(msg: Float64MultiArray, spec: EnvSpec) -> Observation:
    """Validate and decode ``/<ns>/observation`` against the spec."""
    what = "observation"
    d = _data(msg, len(OBS_HEADER) + spec.obs_size, what)
    return Observation(
        episode=_uint(d[0], "episode", what),
        step=_uint(d[1], "step", what),
        sim_time=float(d[2]),
        final=_flag(d[3], "final", what),
        values=d[len(OBS_HEADER) :].copy(),
    )


# ---------------------------------------------------------------- reward


def encode_reward(r: Reward, spec: EnvSpec) -> Float64MultiArray:
    """``/<ns>/reward``; metrics are written in the spec's ``metric_names`` order (missing -> 0);
    tagged with the spec's stream."""
    header = [r.episode, r.step, r.reward, float(r.terminated), float(r.truncated), float(r.fallback), r.sim_time]
    metrics = [float(r.metrics.get(name, 0.0)) for name in spec.metric_names]
    return _pack(
        [
            ("header:" + ",".join(REWARD_HEADER), header),
            ("action", r.action),
            ("metrics:" + ",".join(spec.metric_names), metrics),
        ],
        spec.stream,
    )


def decode_reward(msg: Float64MultiArray, spec: EnvSpec) -> Reward:
    """Validate and decode ``/<ns>/reward`` against the spec."""
    what = "reward"
    h, k, m = len(REWARD_HEADER), spec.action_size, len(spec.metric_names)
    d = _data(msg, h + k + m, what)
    action, _ = _validate_action_values(d[h : h + k].copy(), spec, clip=False, what=what)
    return Reward(
        episode=_uint(d[0], "episode", what),
        step=_uint(d[1], "step", what),
        reward=float(d[2]),
        terminated=_flag(d[3], "terminated", what),
        truncated=_flag(d[4], "truncated", what),
        fallback=_flag(d[5], "fallback", what),
        sim_time=float(d[6]),
        action=action,
        metrics={name: float(v) for name, v in zip(spec.metric_names, d[h + k :])},
    )


# ---------------------------------------------------------------- action


def encode_action(a: Action, stream: str = "") -> Float64MultiArray:
    """``/<ns>/action`` (tagged with ``stream`` if given: the spec's)."""
    return _pack([("header:" + ",".join(ACTION_HEADER), [a.episode, a.step]), ("action", a.values)], stream)


def decode_action(
    msg: Float64MultiArray,
    spec: EnvSpec,
    expected: StepId | None = None,
    previous: StepId | None = None,
    clip: bool = False,
) -> Action:
    """Validate and decode ``/<ns>/action``.

    With ``expected`` the ids must match it (see :func:`check_step`). A box action outside the
    bounds is ``out_of_bounds`` unless ``clip``, which clips it and sets ``clipped``.
    """
    what = "action"
    d = _data(msg, len(ACTION_HEADER) + spec.action_size, what)
    got = StepId(_uint(d[0], "episode", what), _uint(d[1], "step", what))
    if expected is not None:
        check_step(got, expected, previous, what)
    values, clipped = _validate_action_values(d[len(ACTION_HEADER) :].copy(), spec, clip, what)
    return Action(got.episode, got.step, values, clipped)


# ---------------------------------------------------------------- reset


@dataclass(frozen=True)
class ResetRequest:
    """Begin the next episode now (the one in progress, if any, is abandoned), reset with ``seed``
    (None: the bridge's own, seed + episode). ``after_episode``: the newest episode the client has
    seen begin, so that a request sent before another client's is recognised as stale; None: the
    client has seen none (its first request)."""

    after_episode: int | None = None
    seed: int | None = None


def encode_reset(r: ResetRequest, stream: str = "") -> Float64MultiArray:
    """``/<ns>/reset`` (tagged with ``stream`` if given: the spec's); None is sent as -1."""
    values = [-1.0 if v is None else float(v) for v in (r.after_episode, r.seed)]
    return _pack([("header:" + ",".join(RESET_HEADER), values)], stream)


def decode_reset(msg: Float64MultiArray) -> ResetRequest:
    """Validate and decode ``/<ns>/reset``; -1 is None."""
    what = "reset"
    d = _data(msg, len(RESET_HEADER), what)
    after, seed = (None if x == -1 else _uint(x, f"{name} (or -1)", what) for x, name in zip(d, RESET_HEADER))
    return ResetRequest(after, seed)


# ---------------------------------------------------------------- clock and stats


def to_time(seconds: float) -> Time:
    """Seconds -> builtin_interfaces/Time."""
    sec, nanosec = divmod(int(round(seconds * 1e9)), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def encode_clock(seconds: float) -> Clock:
    """``/clock`` at ``seconds`` of simulated time."""
    return Clock(clock=to_time(seconds))


def encode_stats(
    name: str, values: Mapping[str, float | int | str], stamp: Time | None = None, level: int = 0, message: str = ""
) -> DiagnosticArray:
    """``/<ns>/stats``: one DiagnosticStatus named ``name`` with a KeyValue per entry."""
    arr = DiagnosticArray()
    if stamp is not None:
        arr.header.stamp = stamp
    status = DiagnosticStatus(
        level=bytes([level]),
        name=name,
        hardware_id=name,
        message=message or "ok",
        values=[KeyValue(key=k, value=str(v)) for k, v in values.items()],
    )
    arr.status = [status]
    return arr


def decode_stats(msg: DiagnosticArray) -> dict[str, dict[str, str]]:
    """``/<ns>/stats`` -> {status name: {key: value}}."""
    return {s.name: {kv.key: kv.value for kv in s.values} for s in msg.status}
