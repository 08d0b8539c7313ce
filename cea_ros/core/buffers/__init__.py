"""Replay buffers: uniform (base), prioritised, n-step; real and counterfactual flags."""

from cea_ros.core.buffers.base import Batch, ReplayBuffer
from cea_ros.core.buffers.nstep import NStepAccumulator, NStepReplayBuffer, NStepTransition
from cea_ros.core.buffers.prio import PrioritizedReplayBuffer
from cea_ros.core.buffers.segment_tree import MinSegmentTree, SegmentTree, SumSegmentTree

__all__ = [
    "Batch",
    "MinSegmentTree",
    "NStepAccumulator",
    "NStepReplayBuffer",
    "NStepTransition",
    "PrioritizedReplayBuffer",
    "ReplayBuffer",
    "SegmentTree",
    "SumSegmentTree",
]
