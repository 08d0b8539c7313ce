"""Stable-Baselines3's DQN trained through the ROS 2 topics: a Gymnasium env over the contract.

    pip install -e '.[sb3]'
    python examples/sb3_dqn.py --env cartpole --steps 20000                 # its own bridge
    python examples/sb3_dqn.py --env sumo --preset traffic --steps 20000    # the recommended SUMO task
    cea-bridge --ros-args -p env:=sumo -p episode_start:=request &          # or a running bridge:
    python examples/sb3_dqn.py --attach /sumo --steps 20000

Every decision goes out on ``/<ns>/action`` and comes back on ``/<ns>/reward`` and
``/<ns>/observation``, as for our own agent node; the bridge is ours (``cea_app.envs.ContractEnv``).
At the end the greedy policy runs ``--eval-episodes`` episodes on seeds 10000+ (never trained on)
and the script prints their mean return, and with SUMO their mean trip delay. ``--save-policy``
keeps the Q-network's weights for ``cea-evaluate --policy examples/sb3_policy.py:make``, which
compares it with our controllers and the classical ones on identical traffic.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np


def main(argv: list[str] | None = None) -> int:
    """Train, save, evaluate; 0 on success, 2 on bad arguments."""
    p = argparse.ArgumentParser(prog="sb3_dqn.py", description=__doc__.splitlines()[0] if __doc__ else None)
    where = p.add_mutually_exclusive_group()
    where.add_argument("--env", default="cartpole", help="start a bridge for this env (default cartpole)")
    where.add_argument("--attach", metavar="NS", help="use the running bridge on this namespace instead")
    p.add_argument("--preset", default=None, help="a task preset for --env sumo (cea-presets lists them)")
    p.add_argument("--steps", type=int, default=20000, help="training decisions (default 20000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-episodes", type=int, default=3)
    p.add_argument("--save", default="", help="where to save the SB3 model (.zip); empty: not saved")
    p.add_argument(
        "--save-policy",
        default="",
        help="where to save the Q-network's weights alone (.pt), for cea-evaluate --policy examples/sb3_policy.py:make",
    )
    args = p.parse_args(argv)
    try:
        from stable_baselines3 import DQN
    except ImportError:
        p.error("Stable-Baselines3 is not installed: pip install -e '.[sb3]'")
    from cea_app.envs import ContractEnv

    env: Any
    if args.attach:
        env = ContractEnv(args.attach)
    else:
        options: dict[str, Any] = {}
        if args.preset:
            from cea_app.presets import load_preset

            options = dict(load_preset(args.preset, args.env).options)
        env = ContractEnv.with_bridge(args.env, backend_options=options or None, seed=args.seed)
    try:
        model = DQN("MlpPolicy", env, seed=args.seed, learning_starts=1000, exploration_fraction=0.2, verbose=0)
        model.learn(total_timesteps=args.steps)
        if args.save:
            model.save(args.save)
        if args.save_policy:
            import torch

            torch.save(model.policy.state_dict(), args.save_policy)
        returns, delays = [], []
        for k in range(args.eval_episodes):
            obs, _ = env.reset(seed=10_000 + k)
            done, total, info = False, 0.0, {}
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                obs, r, term, trunc, info = env.step(int(action))
                total, done = total + float(r), term or trunc
            returns.append(total)
            if "trip_delay" in info.get("metrics", {}):
                delays.append(info["metrics"]["trip_delay"])
        line = f"sb3_dqn: greedy mean return {np.mean(returns):.2f} over {len(returns)} episodes (seeds 10000+)"
        if delays:
            line += f", trip delay {np.mean(delays):.1f} s"
        print(line)
    finally:
        env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
