"""An SB3 DQN policy for ``cea-evaluate --policy``: rebuilt from the task's spec, its weights from the
file ``examples/sb3_dqn.py --save-policy`` wrote (a plain tensor file, loaded with weights_only).

    cea-evaluate --preset traffic --policy examples/sb3_policy.py:make --policy-arg runs/sb3/policy.pt
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np


def make(spec: Any, arg: str) -> Callable[[np.ndarray], Any]:
    """The greedy policy of the DQN whose weights are in the file ``arg``, for the task ``spec``."""
    import gymnasium as gym
    import torch
    from stable_baselines3.dqn.policies import DQNPolicy

    if spec.action_kind != "discrete":
        raise ValueError(f"an SB3 DQN acts on a discrete task; this one's actions are {spec.action_kind}")
    obs_space = gym.spaces.Box(-np.inf, np.inf, (spec.obs_size,), np.float32)
    policy = DQNPolicy(obs_space, gym.spaces.Discrete(spec.action_n), lambda _: 0.0)
    policy.load_state_dict(torch.load(arg, map_location="cpu", weights_only=True))
    policy.set_training_mode(False)

    def act(obs: np.ndarray) -> Any:
        return policy.predict(np.asarray(obs, dtype=np.float32), deterministic=True)[0]

    return act
