"""Counterfactual fidelity on a gymnasium task (Highway, Pendulum), during training: every row a CEA
round adds, against what the env itself answers (a copy of the env at the row's source state,
stepped with the row's action).

    python benchmarks/bench_cf_gym.py --preset paper --algo rdqn-cea-per --seed 42 --steps 3000
    python benchmarks/bench_cf_gym.py --preset paper --algo rdqn-cea-per --seed 42 --steps 3000 \
        --set cea.expand_empty_slots=false                     # the empty-slot defect mended
    python benchmarks/bench_cf_gym.py --preset paper --algo rdqn-cea-per --seed 42 --steps 3000 \
        --episode-seeds varied                                 # new traffic every episode
    python benchmarks/bench_cf_gym.py --env pendulum --algo ddpg-cea --seed 1 --steps 6000

The plain loop (no ROS) trains the agent for ``--steps`` steps and keeps a copy of the env before
every step, by its observation. After each augmentation round, every counterfactual row
``(s, â, r*, ŝ', d*)`` it stored is checked: a row whose ``s`` is a state the env was in is stepped
from that copy with ``â``, giving the true reward, next state and terminal flag; a row whose ``s`` is
all zeros and no state the env was in comes from an empty buffer slot (``expand_empty_slots``).
Prints one JSON object: per kind of row, the count, the stored reward's error (mean absolute,
mean, the share within ``--tolerance``) beside the true rewards' own spread and the error of the
guess that needs no model (the reward and next state of the action actually taken from that
state), the stored done against the true one, the STA's next-state error, and the counterfactual
share of the buffer and of the batches the learner samples at the end. Lunar lander is not
covered: its Box2D world cannot be copied.
"""

from __future__ import annotations

import copy
import json
import sys
import time
from typing import Any

import numpy as np

from cea_app.cli import OneLineParser, add_sumo_args, resolve_task

ENVS = ("highway", "pendulum")
"""The tasks whose env can be copied mid-episode (copy.deepcopy)."""


def env_action(action: np.ndarray, discrete: bool) -> Any:
    """A stored action as the gymnasium env takes it: an int, or a float32 vector."""
    flat = np.asarray(action).reshape(-1)
    return int(round(float(flat[0]))) if discrete else flat.astype(np.float32)


class Probed:
    """A gymnasium-backed backend (Highway, Pendulum) that keeps a deep copy of its env before every
    step, keyed by the observation the step starts from (at most ``limit`` copies)."""

    def __init__(self, backend: Any, limit: int) -> None:
        self.backend, self.limit = backend, limit
        self.discrete = backend.spec.action_kind == "discrete"
        self.copies: dict[bytes, Any] = {}
        self.taken: dict[bytes, tuple[float, np.ndarray]] = {}
        """The reward and next state of the action taken from each copied state: the guess that
        needs no model, to beat."""
        self._obs: np.ndarray | None = None
        self.replay_max_abs = 0.0
        """The check: a copy stepped with the taken action against the real step (every 50th step)."""
        self._steps = 0

    @staticmethod
    def key(obs: np.ndarray) -> bytes:
        """The float32 bytes of an observation: how the buffer stores it."""
        return np.asarray(obs, dtype=np.float32).tobytes()

    def reset(self, seed: int) -> np.ndarray:
        """Reset the wrapped backend."""
        self._obs = self.backend.reset(seed)
        return self._obs

    def step(self, action: np.ndarray) -> Any:
        """Copy the env (while under the limit), then step."""
        key = None if self._obs is None or len(self.copies) >= self.limit else self.key(self._obs)
        if key is not None and key not in self.copies:
            self.copies[key] = copy.deepcopy(self.backend._env)
        else:
            key = None
        check = copy.deepcopy(self.backend._env) if self._steps % 50 == 0 else None
        res = self.backend.step(action)
        if key is not None:
            self.taken[key] = (float(res.reward), np.asarray(res.observation, dtype=np.float32).reshape(-1))
        if check is not None:
            obs, reward, *_ = check.step(env_action(action, self.discrete))
            diff = max(float(np.abs(np.asarray(obs).reshape(-1) - res.observation).max()), abs(reward - res.reward))
            self.replay_max_abs = max(self.replay_max_abs, diff)
        self._steps += 1
        self._obs = res.observation
        return res


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments."""
    p = OneLineParser(prog="bench_cf_gym.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--env", default="highway", choices=ENVS, help="the task (default highway)")
    p.add_argument("--algo", default="rdqn-cea-per", help="a -cea algo of the task (default rdqn-cea-per)")
    p.add_argument("--steps", type=int, default=3000, help="training steps (default 3000)")
    p.add_argument("--seed", type=int, default=42, help="seed of the agent and of the episodes (default 42)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    p.add_argument("--tolerance", type=float, default=0.1, help="a stored reward this close counts as right")
    p.add_argument("--batches", type=int, default=50, help="batches sampled at the end for their cf share")
    add_sumo_args(p)
    args = p.parse_args(argv)
    family = "rdqn" if args.env == "highway" else "ddpg"
    if not args.algo.startswith(f"{family}-cea"):
        p.error(f"--algo must be a {family}-cea algo for --env {args.env}, got {args.algo}")
    import torch

    from cea_app.presets import check_sta_file
    from cea_ros.core.factory import build_agent
    from cea_ros.core.loop import train
    from cea_ros.nodes.convert import space_from_spec
    from sim_bridge.backends import make_backend

    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    try:
        task = resolve_task(args, env=args.env)
        check_sta_file(args.env, args.algo, task.overrides, task.preset)
    except ValueError as exc:
        p.error(str(exc))
    env = Probed(make_backend(args.env, task.options), limit=args.steps)
    agent: Any = build_agent(args.algo, space_from_spec(env.backend.spec), args.seed, task.overrides)
    buf, aug = agent.buffer, agent.augmenter
    rows: dict[str, list[list[float]]] = {"real_source": [], "empty_source": [], "unknown_source": []}
    rounds: list[dict[str, float]] = []
    real_augment = aug.augment

    def checked_augment(sources: Any = None) -> dict[str, float]:
        before = buf.n_added
        out = real_augment(sources)
        slots = np.arange(before, buf.n_added) % buf.capacity
        kinds = {"real_source": 0, "empty_source": 0, "unknown_source": 0}
        for slot in slots:
            s, a = buf.obs[slot], env_action(buf.action[slot], env.discrete)
            stored = [float(buf.reward[slot]), float(buf.done[slot])]
            saved = env.copies.get(Probed.key(s))
            if saved is not None:
                probe = copy.deepcopy(saved)
                nxt, r, term, trunc, _ = probe.step(a)
                true_next = np.asarray(nxt, dtype=np.float32).reshape(-1)
                err = float(np.sqrt(np.mean((buf.next_obs[slot] - true_next) ** 2)))
                taken_r, taken_next = env.taken[Probed.key(s)]
                taken_err = float(np.sqrt(np.mean((taken_next - true_next) ** 2)))
                rows["real_source"].append([*stored, float(r), float(term), err, taken_r, taken_err])
                kinds["real_source"] += 1
            elif not s.any():
                rows["empty_source"].append(stored)
                kinds["empty_source"] += 1
            else:
                rows["unknown_source"].append(stored)
                kinds["unknown_source"] += 1
        rounds.append({"step": float(aug.steps), "added": float(len(slots)), **{k: float(v) for k, v in kinds.items()}})
        return out

    aug.augment = checked_augment
    t0 = time.perf_counter()
    summary = train(agent, env, args.steps, args.seed, fixed_seed=task.episode_seeds == "fixed")
    cf_batches = [float(buf.sample(agent.config.batch_size).is_cf.mean()) for _ in range(args.batches)]
    real = np.array(rows["real_source"]).reshape(-1, 7)
    empty = np.array(rows["empty_source"]).reshape(-1, 2)
    result: dict[str, Any] = {
        "env": args.env,
        "algo": args.algo,
        "preset": task.preset,
        "episode_seeds": task.episode_seeds,
        "seed": args.seed,
        "steps": args.steps,
        "overrides": task.overrides,
        "mean_return": summary["mean_return"],
        "episodes": summary["episodes"],
        "rounds": len(rounds),
        "rows_added": int(sum(r["added"] for r in rounds)),
        "rows": {k: len(v) for k, v in rows.items()},
        "real_source": {
            "reward_mae": float(np.abs(real[:, 0] - real[:, 2]).mean()) if len(real) else None,
            "reward_bias": float((real[:, 0] - real[:, 2]).mean()) if len(real) else None,
            "reward_within_tolerance": float((np.abs(real[:, 0] - real[:, 2]) <= args.tolerance).mean())
            if len(real)
            else None,
            "tolerance": args.tolerance,
            "true_reward_std": float(real[:, 2].std()) if len(real) else None,
            "taken_reward_mae": float(np.abs(real[:, 5] - real[:, 2]).mean()) if len(real) else None,
            "true_terminal_share": float(real[:, 3].mean()) if len(real) else None,
            "done_mismatch": float((real[:, 1] != real[:, 3]).mean()) if len(real) else None,
            "next_state_rmse": float(real[:, 4].mean()) if len(real) else None,
            "taken_next_state_rmse": float(real[:, 6].mean()) if len(real) else None,
        },
        "empty_source": {
            "reward_zero_share": float((empty[:, 0] == 0).mean()) if len(empty) else None,
        },
        "buffer": {"size": len(buf), "n_cf": buf.n_cf, "cf_share": buf.n_cf / max(1, len(buf))},
        "cf_share_of_sampled_batches": float(np.mean(cf_batches)),
        "replay_max_abs": env.replay_max_abs,
        "per_round": rounds,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
