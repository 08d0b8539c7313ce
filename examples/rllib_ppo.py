"""RLlib's PPO (new API stack) through the ROS 2 topics: one shared policy over several bridges.

    pip install -e '.[rllib]'
    python examples/rllib_ppo.py --env cartpole --agents 2 --iterations 5
    python examples/rllib_ppo.py --env sumo --preset traffic --agents 2 --env-runners 2 --iterations 10

Each RLlib env runner builds a ``cea_app.envs.ContractParallelEnv``: ``--agents`` bridges, one
namespace each (``<env>_0``, ``<env>_1``, ...), in its own process and ROS context, on streams of
their own, so runners on one machine and one ROS domain do not hear each other. Every agent maps to
one shared policy. Per iteration the script prints the wall time, the decisions sampled and their
rate, and the mean episode return. Ray starts its worker processes at nice 15
(``RAY_worker_niceness``); the env runners are where the simulators run, so this script starts
them at 0 unless the variable is set (at 15, beside two other jobs on two cores, a runner stepped a
bridge 20 times slower than the driver did).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any


def make_env(config: dict[str, Any]) -> Any:
    """The RLlib env: a ContractParallelEnv of in-process bridges, wrapped for RLlib."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    from cea_app.envs import ContractParallelEnv

    names = [f"{config['env']}_{i}" for i in range(int(config["agents"]))]
    env = ContractParallelEnv.with_bridges(config["env"], names, backend_options=config.get("options") or None)
    return ParallelPettingZooEnv(env)


def main(argv: list[str] | None = None) -> int:
    """Train; 0 on success, 2 on bad arguments."""
    p = argparse.ArgumentParser(prog="rllib_ppo.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--env", default="cartpole", help="the bridges' env (default cartpole)")
    p.add_argument("--preset", default=None, help="a task preset for --env sumo (cea-presets lists them)")
    p.add_argument("--agents", type=int, default=2, help="bridges (agents) per env runner (default 2)")
    p.add_argument("--env-runners", type=int, default=0, help="RLlib env runners; 0: sample in this process")
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--batch", type=int, default=800, help="decisions per training iteration (default 800)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.agents < 1 or args.env_runners < 0 or args.iterations < 1 or args.batch < 64:
        p.error("--agents and --iterations must be >= 1, --env-runners >= 0, --batch >= 64")
    try:
        import ray
        from ray.rllib.algorithms.ppo import PPOConfig
        from ray.tune.registry import register_env
    except ImportError:
        p.error("RLlib is not installed: pip install -e '.[rllib]'")
    options: dict[str, Any] = {}
    if args.preset:
        from cea_app.presets import load_preset

        options = dict(load_preset(args.preset, args.env).options)
    import os

    os.environ.setdefault("RAY_worker_niceness", "0")  # the runners step the simulators
    ray.init(num_cpus=max(2, args.env_runners + 1), include_dashboard=False, log_to_driver=False)
    try:
        register_env("cea_contract", make_env)
        config = (
            PPOConfig()
            .environment("cea_contract", env_config={"env": args.env, "agents": args.agents, "options": options})
            .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, episode, **kw: "shared")
            .env_runners(num_env_runners=args.env_runners, rollout_fragment_length=max(32, args.batch // 4))
            .training(train_batch_size_per_learner=args.batch, minibatch_size=max(32, args.batch // 4), num_epochs=2)
            .debugging(seed=args.seed)
        )
        algo = config.build_algo()
        sampled = 0
        for i in range(args.iterations):
            t0 = time.perf_counter()
            result = algo.train()
            wall = time.perf_counter() - t0
            runners = result.get("env_runners", {})
            total = int(runners.get("num_env_steps_sampled_lifetime", sampled))
            steps, sampled = total - sampled, total
            row = {
                "iteration": i,
                "wall_s": round(wall, 2),
                "decisions": steps,
                "decisions_per_s": round(steps / wall, 1),
                "episode_return_mean": runners.get("episode_return_mean"),
            }
            print(json.dumps(row), flush=True)
        algo.stop()
    finally:
        ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
