"""Standard RL environments over the topic contract (rclpy, no core code): ``ContractEnv``, a
``gymnasium.Env`` for one namespace of a bridge whose episodes begin on request, and
``ContractParallelEnv``, a PettingZoo ``ParallelEnv`` with one agent per namespace."""

from cea_app.envs.gym_env import ContractEnv
from cea_app.envs.parallel_env import ContractParallelEnv

__all__ = ["ContractEnv", "ContractParallelEnv"]
