"""Topic names per namespace and the QoS of each topic: the one place they are defined."""

from __future__ import annotations

from dataclasses import dataclass

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

HOT_DEPTH = 100
"""History depth of observation / action: lockstep keeps at most a few in flight."""

REWARD_DEPTH = 10_000
"""History depth of the reward topic. The trainer may fall behind the bridge for a moment (a CPU
spike); with RELIABLE + KEEP_LAST a sample overwritten in the writer's or reader's history is lost
for good (measured: 157 of 4000 rewards lost with depth 100 under load). 10k samples ~ 1 MB."""

SPEC_QOS = QoSProfile(
    depth=1,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
"""Latched: a late joiner receives the current spec (the bridge's writer keeps one)."""

SPEC_READER_QOS = QoSProfile(
    depth=16,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
"""A spec reader's: a late joiner gets every writer's latched spec at once, and with a history of 1
they push each other out before the callback takes them (measured: 68 of 90 latched specs from 6
writers missed by 15 late joiners; none with 16). A node on a namespace with a second stack or a
forged spec then lost its own for good."""

HOT_QOS = QoSProfile(
    depth=HOT_DEPTH,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""observation / action."""

REWARD_QOS = QoSProfile(
    depth=REWARD_DEPTH,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""reward: deep, so that no episode is lost when a reader lags."""

STATS_QOS = QoSProfile(
    depth=10,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""Diagnostics at about 1 Hz."""

STATE_QOS = QoSProfile(
    depth=1,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
"""agent/state and agent/restore: the latest serialised agent, served to late joiners."""

CLOCK_QOS = QoSProfile(
    depth=10,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""/clock; compatible with rclpy's BEST_EFFORT /clock subscription (use_sim_time)."""

CLOCK_TOPIC = "/clock"


def normalize_ns(ns: str) -> str:
    """``"tl1"``, ``"/tl1"``, ``"/tl1/"`` -> ``"/tl1"``; rejects empty and malformed names (rclpy's
    own namespace validation, imported here only)."""
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace

    name = "/" + ns.strip().strip("/")
    why = "it is empty" if name == "/" else ""
    if not why:
        try:
            validate_namespace(name)
        except InvalidNamespaceException as exc:
            why = str(exc).splitlines()[0].removeprefix("Invalid namespace: ").rstrip(":")
    if why:
        raise ValueError(
            f"namespace {ns!r} is not a valid ROS name ({why}): use letters, digits and '_' "
            "(each part starting with a letter or '_'), parts separated by '/'"
        )
    return name


@dataclass(frozen=True)
class Topics:
    """The topics of one controlled entity ``/<ns>``."""

    ns: str

    @staticmethod
    def of(ns: str) -> Topics:
        """Topics for a namespace (normalised)."""
        return Topics(normalize_ns(ns))

    @property
    def spec(self) -> str:
        """std_msgs/String (JSON env spec), latched."""
        return f"{self.ns}/spec"

    @property
    def observation(self) -> str:
        """std_msgs/Float64MultiArray, bridge -> agent."""
        return f"{self.ns}/observation"

    @property
    def reward(self) -> str:
        """std_msgs/Float64MultiArray, bridge -> agent, trainer."""
        return f"{self.ns}/reward"

    @property
    def action(self) -> str:
        """std_msgs/Float64MultiArray, agent -> bridge."""
        return f"{self.ns}/action"

    @property
    def reset(self) -> str:
        """std_msgs/Float64MultiArray, client -> bridge: begin the next episode now, with a seed
        (taken by a bridge whose ``episode_start`` is ``request``)."""
        return f"{self.ns}/reset"

    @property
    def stats(self) -> str:
        """diagnostic_msgs/DiagnosticArray, every node, about 1 Hz."""
        return f"{self.ns}/stats"

    @property
    def agent_state(self) -> str:
        """std_msgs/UInt8MultiArray, agent -> trainer (serialised agent state, on request)."""
        return f"{self.ns}/agent/state"

    @property
    def agent_save(self) -> str:
        """std_srvs/Trigger service of the agent: publish the state on agent/state now."""
        return f"{self.ns}/agent/save"

    @property
    def agent_restore(self) -> str:
        """std_msgs/UInt8MultiArray, trainer -> agent (a checkpoint to resume from), latched."""
        return f"{self.ns}/agent/restore"
