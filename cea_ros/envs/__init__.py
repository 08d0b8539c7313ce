"""Standard RL environments over the topic contract (rclpy, no core code): ``ContractEnv``, a
``gymnasium.Env`` for one namespace of a bridge whose episodes begin on request."""

from cea_ros.envs.gym_env import ContractEnv

__all__ = ["ContractEnv"]
