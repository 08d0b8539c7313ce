"""The stack behind ``scripts/run_stack.py``: its configuration, the one-process and the
three-process runs, their progress, and how a finished run is judged.

``config`` (StackConfig, what each node is started with), ``composed`` (one process, one
executor), ``processes`` (a process per node, the stats monitor), ``progress``, ``outcome`` (the
record check, the final greedy evaluation).
"""

from cea_app.stack.composed import run_in_process
from cea_app.stack.config import (
    DEFAULT_STEPS,
    StackConfig,
    check_checkpoint_file,
    network_checkpoints,
    stack_entities,
    start_episode,
)
from cea_app.stack.outcome import final_evaluation, mark_summary, recording_problem, role_conflicts
from cea_app.stack.processes import run_processes
from cea_app.stack.progress import Progress
from cea_ros.episode_recorder import RECORD_TAIL

__all__ = [
    "DEFAULT_STEPS",
    "RECORD_TAIL",
    "Progress",
    "StackConfig",
    "check_checkpoint_file",
    "final_evaluation",
    "mark_summary",
    "network_checkpoints",
    "recording_problem",
    "role_conflicts",
    "run_in_process",
    "run_processes",
    "stack_entities",
    "start_episode",
]
