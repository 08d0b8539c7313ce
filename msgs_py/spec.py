"""The environment spec: what a bridge tells every other node about its entity.

The spec travels latched on ``/<ns>/spec`` as JSON in a ``std_msgs/String`` (it is not a hot
topic). Everything the agent needs to size its networks and validate messages is here.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

from msgs_py.errors import ContractError

CONTRACT_VERSION = 1
"""Version of the topic contract. A decoder refuses any other version."""

ACTION_KINDS = ("discrete", "box")


STREAM_CHARS = frozenset("0123456789abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ-_")


def check_stream(stream: str) -> None:
    """ContractError unless ``stream`` is empty or 1-64 letters, digits, '-' or '_'."""
    if len(stream) > 64 or not set(stream) <= STREAM_CHARS:
        raise ContractError("malformed", f"stream {stream!r} must be up to 64 letters, digits, '-' or '_'")


@dataclass(frozen=True)
class EnvSpec:
    """Observation and action spaces of one controlled entity, as published on ``/<ns>/spec``."""

    env: str
    """Name of the environment (``fake``, ``cartpole``, ``sumo`` ...)."""
    obs_labels: tuple[str, ...]
    """One label per observation component; its length is the observation size."""
    action_kind: str
    """``discrete`` (an index in ``[0, n)``) or ``box`` (a vector within ``[low, high]``)."""
    action_n: int = 0
    """Number of discrete actions (``discrete`` only, else 0)."""
    action_low: tuple[float, ...] = ()
    """Lower bounds of a ``box`` action (empty for ``discrete``)."""
    action_high: tuple[float, ...] = ()
    """Upper bounds of a ``box`` action (empty for ``discrete``)."""
    action_determined: tuple[int, ...] = ()
    """Observation indices that follow from the action by construction (e.g. a phase one-hot)."""
    action_mask: tuple[int, ...] = ()
    """Discrete only, optional: ``action_n`` observation indices whose value is 1.0 when that action
    would execute now and 0.0 when the simulator would refuse it (e.g. a phase change before the
    minimum phase); empty = every action is always feasible. Agents never send an infeasible
    action and take none into their targets."""
    reward_name: str = "reward"
    """What the reward measures (``diff-waiting-time``, ``env``, ...)."""
    metric_names: tuple[str, ...] = ()
    """Names of the optional per-step metrics carried, in this order, by every reward message."""
    episode_metrics: tuple[str, ...] = ()
    """Metrics (a subset of ``metric_names``) whose episode value is the value on the episode's
    last step (e.g. average trip delay); the others are averaged over the episode's steps."""
    decision_period_s: float = 1.0
    """Simulated seconds between two decisions."""
    contract_version: int = CONTRACT_VERSION
    """Version of the topic contract this spec speaks."""
    extra: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)
    """Free-form, informational facts (scenario files, seeds); never needed to speak the contract."""
    stream: str = field(default="", compare=False, hash=False)
    """Optional: the run's stream id; this bridge then tags its observations and rewards with it,
    and its peers tag their actions (see msgs_py.codecs.stream_of). Empty: untagged (a peer that
    does not know streams)."""

    def __post_init__(self) -> None:
        if self.contract_version != CONTRACT_VERSION:
            raise ContractError(
                "version",
                f"contract version {self.contract_version} is not supported; "
                f"this build speaks version {CONTRACT_VERSION}",
            )
        if not self.obs_labels:
            raise ContractError("malformed", "obs_labels is empty; an observation needs >= 1 component")
        if self.action_kind not in ACTION_KINDS:
            raise ContractError("malformed", f"action_kind {self.action_kind!r} is not one of {ACTION_KINDS}")
        if self.action_kind == "discrete":
            if self.action_n < 1:
                raise ContractError("malformed", f"discrete action_n must be >= 1, got {self.action_n}")
            if self.action_low or self.action_high:
                raise ContractError("malformed", "discrete actions take no action_low/action_high")
        else:
            if self.action_n != 0:
                raise ContractError("malformed", "box actions take action_n = 0")
            if not self.action_low or len(self.action_low) != len(self.action_high):
                raise ContractError(
                    "malformed",
                    f"box bounds need equal, non-empty lengths (low {len(self.action_low)}, "
                    f"high {len(self.action_high)})",
                )
            for lo, hi in zip(self.action_low, self.action_high):
                if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                    raise ContractError("malformed", f"box bound [{lo}, {hi}] must be finite with low < high")
        n = len(self.obs_labels)
        for i in self.action_determined:
            if not 0 <= i < n:
                raise ContractError("malformed", f"action_determined index {i} is outside the observation (size {n})")
        if self.action_mask:
            if self.action_kind != "discrete" or len(self.action_mask) != self.action_n:
                raise ContractError(
                    "malformed",
                    f"action_mask needs one observation index per discrete action ({self.action_n}), "
                    f"got {len(self.action_mask)}",
                )
            for i in self.action_mask:
                if not 0 <= i < n:
                    raise ContractError("malformed", f"action_mask index {i} is outside the observation (size {n})")
        unknown = set(self.episode_metrics) - set(self.metric_names)
        if unknown:
            raise ContractError(
                "malformed", f"episode_metrics {sorted(unknown)} are not in metric_names {self.metric_names}"
            )
        if len(set(self.metric_names)) != len(self.metric_names):
            raise ContractError("malformed", f"metric_names has duplicates: {self.metric_names}")
        if not (math.isfinite(self.decision_period_s) and self.decision_period_s > 0):
            raise ContractError("malformed", f"decision_period_s must be > 0, got {self.decision_period_s}")
        check_stream(self.stream)

    @property
    def obs_size(self) -> int:
        """Number of observation components."""
        return len(self.obs_labels)

    @property
    def action_size(self) -> int:
        """Number of floats an action occupies on the wire (1 for discrete, the box dimension)."""
        return 1 if self.action_kind == "discrete" else len(self.action_low)

    def to_json(self) -> str:
        """Serialise to the JSON carried by ``/<ns>/spec``."""
        stream = {"stream": self.stream} if self.stream else {}
        return json.dumps(
            {
                **stream,
                "contract_version": self.contract_version,
                "env": self.env,
                "observation": {
                    "size": self.obs_size,
                    "labels": list(self.obs_labels),
                    "action_determined": list(self.action_determined),
                    "action_mask": list(self.action_mask),
                },
                "action": (
                    {"kind": "discrete", "n": self.action_n}
                    if self.action_kind == "discrete"
                    else {"kind": "box", "low": list(self.action_low), "high": list(self.action_high)}
                ),
                "reward_name": self.reward_name,
                "metric_names": list(self.metric_names),
                "episode_metrics": list(self.episode_metrics),
                "decision_period_s": self.decision_period_s,
                "extra": self.extra,
            },
            sort_keys=True,
        )

    @staticmethod
    def from_json(text: str) -> EnvSpec:
        """Parse and validate the JSON of ``/<ns>/spec``; raises :class:`ContractError`."""
        try:
            d = json.loads(text)
        except (json.JSONDecodeError, TypeError) as exc:
            raise ContractError("malformed", f"spec is not valid JSON: {exc}") from None
        if not isinstance(d, dict):
            raise ContractError("malformed", "spec JSON must be an object")
        try:
            version = int(d["contract_version"])
            if version != CONTRACT_VERSION:
                raise ContractError(
                    "version",
                    f"contract version {version} is not supported; this build speaks version {CONTRACT_VERSION}",
                )
            obs = d["observation"]
            act = d["action"]
            labels = tuple(str(x) for x in obs["labels"])
            if int(obs["size"]) != len(labels):
                raise ContractError("malformed", f"observation size {obs['size']} != {len(labels)} labels")
            kind = str(act["kind"])
            return EnvSpec(
                env=str(d["env"]),
                obs_labels=labels,
                action_kind=kind,
                action_n=int(act.get("n", 0)),
                action_low=tuple(float(x) for x in act.get("low", ())),
                action_high=tuple(float(x) for x in act.get("high", ())),
                action_determined=tuple(int(i) for i in obs.get("action_determined", ())),
                action_mask=tuple(int(i) for i in obs.get("action_mask", ())),
                reward_name=str(d.get("reward_name", "reward")),
                metric_names=tuple(str(x) for x in d.get("metric_names", ())),
                episode_metrics=tuple(str(x) for x in d.get("episode_metrics", ())),
                decision_period_s=float(d.get("decision_period_s", 1.0)),
                contract_version=version,
                extra=dict(d.get("extra", {})),
                stream=str(d.get("stream", "")),
            )
        except ContractError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ContractError("malformed", f"spec is missing or mistypes a field: {exc!r}") from None


def foreign_spec(spec: EnvSpec, stream: str | None, topic: str) -> str:
    """Why ``spec`` is not of ``stream`` (None: any stream is taken), or "" when it is."""
    if stream is None or spec.stream == stream:
        return ""
    return (
        f"a spec of stream {spec.stream or '(untagged)'!r} ({spec.env}, obs {spec.obs_size}) on {topic}; "
        f"this run's stream is {stream or '(untagged)'!r}: another stack on this namespace and domain?"
    )
