"""The bridge node's parameters (each a ROS parameter of the same name)."""

from __future__ import annotations

from dataclasses import dataclass

from msgs_py.spec import check_stream
from sim_bridge.backends import DEFAULT_NS, ENV_NAMES

MODES = ("lockstep", "live")
EPISODE_STARTS = ("auto", "request")
"""When an episode begins: ``auto`` (the first once the agent is there, each next one when the one
before ends) or ``request`` (on a reset request on ``/<ns>/reset``: a client that drives the
episodes, as a Gymnasium env over the contract does; cea_app.envs)."""
EPISODE_SEEDS = ("varied", "fixed")
"""How episodes are seeded: ``varied`` (episode k from seed + k: new traffic every episode) or
``fixed`` (every episode from the run's seed: one scenario replayed, as the CEA authors' Rainbow
scripts train)."""


@dataclass(frozen=True)
class BridgeConfig:
    """Parameters of the bridge node (each is a ROS parameter of the same name)."""

    env: str = "fake"
    """Simulator to own; one of sim_bridge.backends.ENV_NAMES."""
    ns: str = ""
    """Namespace of the entity's topics; empty = the env's default (DEFAULT_NS)."""
    seed: int = 0
    """Episode k is reset with seed + k (with ``episode_seeds`` fixed: every episode with seed)."""
    episode_seeds: str = "varied"
    """``varied`` (new traffic every episode) or ``fixed`` (every episode replays the scenario of
    ``seed``, the CEA authors' Rainbow protocol)."""
    start_episode: int = 0
    """Id of the first episode (a resumed run continues the ids and the seeds)."""
    autostart: bool = True
    """Configure (start the simulator) and activate (start stepping) when the node is built; False:
    wait for a lifecycle manager (``ros2 lifecycle set /bridge configure``, then ``activate``)."""
    mode: str = "lockstep"
    """``lockstep`` (wait for each action) or ``live`` (decide on a deadline)."""
    episode_start: str = "auto"
    """``auto`` (episodes follow each other) or ``request`` (each begins on a reset request on
    ``/<ns>/reset``, which may carry its seed and abandons the episode in progress)."""
    max_steps: int = 0
    """Stop after this many decisions (0 = run until shut down)."""
    max_episodes: int = 0
    """Stop after this many finished episodes (0 = no limit)."""
    resend_after_s: float = 0.5
    """Lockstep: re-send reward + observation when no action came for this long (wall clock)."""
    fallback_after_s: float = 2.0
    """Lockstep: apply the fallback action when no action came for this long (wall clock)."""
    live_deadline_s: float = 0.05
    """Live without realtime: wall seconds to wait for the action of a decision."""
    realtime: bool = False
    """Live: one decision per decision period of wall-clock time."""
    stream: str = ""
    """The run's stream id: spec, observations and rewards are tagged with it, and only actions
    tagged with it are taken (others are dropped as foreign). Empty = untagged, as a bridge that
    does not know streams: only untagged actions are taken."""
    wait_for_agent_s: float = 10.0
    """Wait this long for an agent (and the reward readers) before the first episode starts."""
    min_reward_readers: int = 1
    """Readers of the reward topic to wait for (the agent; 2 with a trainer) before starting."""
    clip_actions: bool = False
    """Clip out-of-bounds box actions (counted) instead of rejecting them."""
    stats_period_s: float = 1.0
    """Period of the stats topic (wall clock)."""
    exclusive_roles: bool = False
    """Stop, and exit 1, when a second publisher appears on a topic this node takes a role's messages
    from (deployments); False: log it once, naming both, and show it on the stats."""
    overlap_metrics: bool = True
    """Lockstep with a simulator that steps in two parts (SUMO): publish the observation as soon
    as it is there and the reward once the simulator has computed its metrics (meanwhile the agent
    decides). The reward then follows the observation, when the next action arrives or within one
    watchdog tick (25 ms). False: the reward is published before the observation, the metrics
    waited for."""

    def __post_init__(self) -> None:
        check_stream(self.stream)
        if self.env not in ENV_NAMES:
            raise ValueError(f"env {self.env!r} is not valid; choose one of: {', '.join(ENV_NAMES)}")
        if self.episode_seeds not in EPISODE_SEEDS:
            raise ValueError(
                f"episode_seeds {self.episode_seeds!r} is not valid; choose one of: {', '.join(EPISODE_SEEDS)}"
            )
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} is not valid; choose one of: {', '.join(MODES)}")
        if self.episode_start not in EPISODE_STARTS:
            raise ValueError(
                f"episode_start {self.episode_start!r} is not valid; choose one of: {', '.join(EPISODE_STARTS)}"
            )
        for name in ("max_steps", "max_episodes", "start_episode"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 (0 = no limit), got {getattr(self, name)}")
        for name in ("resend_after_s", "fallback_after_s", "live_deadline_s", "stats_period_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0 seconds, got {getattr(self, name)}")
        if self.min_reward_readers < 0:
            raise ValueError(f"min_reward_readers must be >= 0, got {self.min_reward_readers}")
        if self.wait_for_agent_s < 0:
            raise ValueError(f"wait_for_agent_s must be >= 0, got {self.wait_for_agent_s}")
        if self.fallback_after_s < self.resend_after_s:
            raise ValueError(
                f"fallback_after_s ({self.fallback_after_s}) must be >= resend_after_s ({self.resend_after_s})"
            )

    @property
    def namespace(self) -> str:
        """The effective namespace."""
        return self.ns or DEFAULT_NS.get(self.env, self.env)
