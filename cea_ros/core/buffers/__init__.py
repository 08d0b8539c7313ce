"""Replay buffers: uniform (base), prioritised, n-step; real and counterfactual flags."""

from cea_ros.core.buffers.base import Batch, ReplayBuffer

__all__ = ["Batch", "ReplayBuffer"]
