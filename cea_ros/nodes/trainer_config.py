"""The trainer node's parameters (each a ROS parameter of the same name) and its limits."""

from __future__ import annotations

from dataclasses import dataclass

from msgs_py.spec import check_stream

EARLY_LIMIT = 10_000
"""Rewards kept while the spec has not arrived or the trainer is inactive (beyond that dropped and counted)."""
FINAL_WAIT_S = 2.0
"""Once the bridge says it is done: how long the trainer waits for the rewards of the steps it
reported after the last one it recorded (the wait starts again while the count moves)."""


@dataclass(frozen=True)
class TrainerConfig:
    """Parameters of the trainer node (each is a ROS parameter of the same name)."""

    ns: str = ""
    """Namespace of the entity's topics (the bridge's namespace); required."""
    autostart: bool = True
    """Configure (open run_dir, read a resume) and activate (start recording) when the node is
    built; False: wait for a lifecycle manager (``ros2 lifecycle set /trainer configure``, then
    ``activate``)."""
    run_dir: str = "runs/latest"
    """Folder for metrics.csv, summary.json and checkpoints/ (created if missing)."""
    checkpoint_every: int = 0
    """Ask the agent for a checkpoint every N recorded steps (0 = only the final one)."""
    final_checkpoint: bool = True
    """Ask for a checkpoint when the bridge reports it finished or stopped, and on shutdown."""
    keep_last: int = 3
    """Step checkpoints kept on disk (best.ckpt is kept besides)."""
    best_metric: str = "return"
    """Episode column that picks best.ckpt: ``return`` or one of the env's metric names."""
    best_mode: str = "max"
    """``max`` (higher is better, e.g. return) or ``min`` (e.g. an average delay)."""
    eval_every: int = 0
    """The agent's eval_every: its evaluation episodes go to eval.csv (and eval/ scalars), not to
    metrics.csv, the returns or best.ckpt. 0 = no evaluation."""
    checkpoint_file: str = ""
    """Serve this checkpoint file on agent/restore (deployment: an inference-only agent)."""
    checkpoint_timeout_s: float = 10.0
    """Give up on a checkpoint the agent has not delivered after this long (it may be dead)."""
    exclusive_roles: bool = False
    """Stop, and exit 1, when a second publisher appears on a topic this node takes a role's messages
    from (deployments); False: log it once, naming both, and show it on the stats."""
    stream: str = ""
    """The run's stream id: take only the spec of this stream (and then only its tagged messages);
    empty = the stream of the first spec that arrives."""
    run_token_file: str = ""
    """A file (mode 600) holding the run token shared with the agent: the checkpoint served on
    agent/restore is then sealed, and only agent states sealed with the same token are written
    (others are refused, counted, and do not end the wait for the real one). Empty: nothing sealed."""
    resume: bool = False
    """Continue the run in run_dir: serve its newest valid checkpoint on agent/restore, keep the
    counters, and append to metrics.csv (rows after that checkpoint are dropped: that work is lost)."""

    def __post_init__(self) -> None:
        check_stream(self.stream)
        if not self.ns:
            raise ValueError("ns is empty: set -p ns:=<namespace of the bridge> (e.g. fake, ego, a signal id)")
        if not self.run_dir:
            raise ValueError("run_dir is empty: set -p run_dir:=<folder for metrics.csv and summary.json>")
        if self.checkpoint_every < 0 or self.keep_last < 1:
            raise ValueError("checkpoint_every must be >= 0 (0 = final only) and keep_last >= 1")
        if self.eval_every < 0:
            raise ValueError(f"eval_every must be >= 0 (0 = no evaluation), got {self.eval_every}")
        if not self.checkpoint_timeout_s > 0:
            raise ValueError(f"checkpoint_timeout_s must be > 0, got {self.checkpoint_timeout_s}")
        if self.best_mode not in ("max", "min"):
            raise ValueError(f"best_mode {self.best_mode!r} is not valid; choose max or min")
