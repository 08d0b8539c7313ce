"""Peer benchmark: Stable-Baselines3's DQN on sumo-rl's own environment, evaluated as ours is.

    pip install -e '.[bench]'
    python benchmarks/bench_peer.py --steps 20000 --seed 0 --out runs/peer-sb3-s0 --demand-per-episode
    python benchmarks/bench_peer.py --steps 20000 --seed 0 --out runs/peer-single-s0 --net NET --route ROUTE
    python benchmarks/bench_peer.py --steps 20000 --seed 0 --out runs/peer-topics-s0 --net NET --route ROUTE \
        --through-topics                      # the same SB3 DQN on our bridge, through the ROS 2 topics

What a new user of sumo-rl would run: SB3's DQN (learning rate 1e-3, target update every 500 steps,
epsilon 0.05 -> 0.01, batch 32, learning from the first step, one gradient step per decision: the
settings of sumo-rl's own DQN example) on ``sumo_rl.SumoEnvironment`` with the project's
intersection, the paper's task (sumo-rl's observation and diff-waiting-time reward, decisions every
5 s, yellow 2 s, min green 5 s), 2000 s episodes from t = 1000 s. The Q-network's weights are saved
every ``--checkpoint-every`` decisions with the training wall time so far (``checkpoints.csv``);
then each is evaluated greedily with ``cea-evaluate``'s episode runner on the evaluation
seeds (the same demand and figures as every controller there): ``eval_curve.csv``, with the
training wall time beside each delay, for the time-to-quality figure. ``--through-topics`` trains
the same DQN on our SUMO bridge with the same task instead, every decision over the ROS 2 topics
(``cea_app.envs.ContractEnv``; episode k seeded seed + k by the bridge, as here by the wrapper).
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cea_app.cli import OneLineParser, parse_seeds


def build_parser() -> OneLineParser:
    """The command line."""
    p = OneLineParser(prog="bench_peer.py", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--steps", type=int, default=20_000, help="training decisions (default 20000)")
    p.add_argument("--seed", type=int, default=0, help="seed of SB3 and of SUMO (episode k: seed + k)")
    p.add_argument("--checkpoint-every", type=int, default=2000, help="decisions between saved weights")
    p.add_argument("--out", default="", help="output folder (required unless --report)")
    p.add_argument(
        "--demand-per-episode",
        action="store_true",
        help="each training episode draws its demand from its seed (as ours with the flag)",
    )
    p.add_argument("--net", default="", help="SUMO .net.xml (default: the project's intersection)")
    p.add_argument("--route", default="", help="SUMO .rou.xml (required with --net)")
    p.add_argument("--begin", type=int, default=None, help="episode start, s (default 1000; 0 with --net)")
    p.add_argument("--seconds", type=int, default=None, help="episode length, s (default 2000)")
    p.add_argument(
        "--through-topics",
        action="store_true",
        help="train on our SUMO bridge through the ROS 2 topics (cea_app.envs.ContractEnv), same task",
    )
    p.add_argument("--eval-only", action="store_true", help="evaluate the checkpoints already in --out")
    p.add_argument("--seeds", default="", help="evaluation seeds (default: evaluate.py's 10000-10004)")
    p.add_argument(
        "--report",
        default="",
        metavar="LABEL=DIR,DIR;LABEL=...",
        help="no training: compare evaluated runs (ours: run folders with eval_curve.csv and "
        "metrics.csv; SB3's: --out folders) on final delay and time to --quality",
    )
    p.add_argument(
        "--quality",
        default="",
        metavar="NAME=DELAY,...",
        help="delays to reach for the time to quality, e.g. max-pressure=50.02,program=55.89",
    )
    return p


def curve_with_wall(run: Path) -> list[tuple[int, float, float]]:
    """``(step, training wall seconds so far, evaluation trip delay)`` per evaluated checkpoint of a
    run folder: SB3's (``train_wall_s`` in its eval_curve.csv) or ours: the trainer's clock when it
    asked for the checkpoint (``trainer_wall_s`` in the manifest: from the trainer's start, so the
    SUMO starts and resets count, as in SB3's) when every evaluated checkpoint comes from one
    sitting (``trainer_sitting``; a resume restarts the clock), or else the wall time of the
    episodes in metrics.csv up to the checkpoint's step and the elapsed share of the one in
    progress (which leaves out the time between episodes)."""
    with open(run / "eval_curve.csv") as f:
        rows = list(csv.DictReader(f))
    if rows and "train_wall_s" in rows[0]:
        return [(int(r["step"]), float(r["train_wall_s"]), float(r["trip_delay"])) for r in rows]
    try:
        manifest = json.loads((run / "checkpoints" / "manifest.json").read_text())["checkpoints"]
        entries = [manifest[r["checkpoint"]] for r in rows]
        if len({str(m["trainer_sitting"]) for m in entries}) == 1:
            return sorted(
                (int(r["step"]), float(m["trainer_wall_s"]), float(r["trip_delay"])) for r, m in zip(rows, entries)
            )
    except (OSError, ValueError, KeyError, TypeError):
        pass  # an older run: from its episodes
    with open(run / "metrics.csv") as f:
        episodes = [(int(r["step"]), float(r["wall_s"]), int(r["length"])) for r in csv.DictReader(f)]
    out = []
    for r in rows:
        step = int(r["step"])
        wall = sum(w for s, w, _ in episodes if s <= step)
        nxt = next(((s, w, n) for s, w, n in episodes if s > step), None)
        if nxt is not None and nxt[2]:  # the episode in progress at the checkpoint: its share
            wall += nxt[1] * max(0.0, 1.0 - (nxt[0] - step) / nxt[2])
        out.append((step, wall, float(r["trip_delay"])))
    return out


def report(groups: str, quality: str) -> int:
    """Print each group's final delay and, per threshold, the wall time until a checkpoint first
    reaches it (mean over the runs that did, each run's, how many did)."""
    import statistics as st

    try:
        targets = {k: float(v) for k, v in (x.split("=") for x in quality.split(",") if x)}
        parsed = [(g.split("=", 1)[0], [Path(d) for d in g.split("=", 1)[1].split(",")]) for g in groups.split(";")]
    except (ValueError, IndexError):
        print("bench_peer.py: error: --report wants LABEL=DIR,DIR;... and --quality NAME=DELAY,...", file=sys.stderr)
        return 2
    for label, dirs in parsed:
        curves = [curve_with_wall(d) for d in dirs]
        final = [c[-1][2] for c in curves]
        walls = [c[-1][1] for c in curves]
        line = (
            f"{label}: final {st.mean(final):.1f} s ({', '.join(f'{x:.1f}' for x in final)}) after "
            f"{st.mean(walls):.0f} s of training at {curves[0][-1][0]} decisions"
        )
        for name, delay in targets.items():
            hits = [next((w for _, w, d in c if d <= delay), None) for c in curves]
            got = [h for h in hits if h is not None]
            line += f"; to {name} ({delay:g} s): " + (
                f"{st.mean(got):.2f} s ({', '.join(f'{h:.2f}' for h in got)}; {len(got)}/{len(hits)} runs)"
                if got
                else f"never (0/{len(hits)})"
            )
        print(line)
    return 0


def _train(args: Any, out: Path) -> None:
    from sim_bridge.backends.sumo import resolve_sumo_home, scenario_config

    resolve_sumo_home()
    os.environ["LIBSUMO_AS_TRACI"] = "1"
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback
    from sumo_rl import SumoEnvironment

    from sim_bridge.scenarios.intersection import IntersectionConfig, write_routes

    torch.set_num_threads(1)
    cfg = scenario_config(**_scenario(args), demand_per_episode=args.demand_per_episode)
    if args.through_topics:  # our bridge, sumo-rl's task: its observation and reward, 5 s, yellow 2, green 5
        from cea_app.envs import ContractEnv

        options = {k: v for k, v in _scenario(args).items() if v not in (None, "")}
        options.update(observation="default", reward="diff-waiting-time", action_mask=False)
        options.update(demand_per_episode=args.demand_per_episode)
        train_env: Any = ContractEnv.with_bridge("sumo", backend_options=options, seed=args.seed)

    class PerEpisodeDemand(gym.Wrapper):
        """Episode k runs on the demand (and SUMO seed) ``seed + k``, written before its reset."""

        def __init__(self, inner: Any) -> None:
            super().__init__(inner)
            self.k = 0

        def reset(self, **kwargs: Any) -> Any:
            seed = args.seed + self.k
            self.k += 1
            if args.demand_per_episode:
                base = json.loads(cfg.route_per_episode)
                sumo_env: Any = self.env.unwrapped
                sumo_env._route = str(write_routes(IntersectionConfig(**{**base, "seed": seed}), out / "route.rou.xml"))
            sumo_env = self.env.unwrapped
            sumo_env.sumo_seed = seed
            return self.env.reset(**{**kwargs, "seed": seed})

    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    class Saver(BaseCallback):
        """Saves the Q-network weights and the training wall time every ``checkpoint_every`` steps."""

        def _on_step(self) -> bool:
            if self.num_timesteps % args.checkpoint_every == 0:
                path = out / f"step-{self.num_timesteps:09d}.pt"
                model: Any = self.model
                torch.save(model.q_net.state_dict(), path)
                rows.append(
                    {"step": self.num_timesteps, "wall_s": round(time.perf_counter() - t0, 2), "file": path.name}
                )
            return True

    if not args.through_topics:  # sumo-rl's own env, built only when it is the one trained on
        env = SumoEnvironment(
            net_file=cfg.net,
            route_file=cfg.route_files[0],
            begin_time=cfg.begin,
            num_seconds=cfg.seconds,
            delta_time=5,
            yellow_time=2,
            min_green=5,
            single_agent=True,
            sumo_seed=args.seed,
            sumo_warnings=False,
            add_system_info=False,
            add_per_agent_info=False,
        )
        train_env = PerEpisodeDemand(env)
    model = DQN(
        "MlpPolicy",
        train_env,
        learning_rate=1e-3,
        learning_starts=0,
        train_freq=1,
        target_update_interval=500,
        exploration_initial_eps=0.05,
        exploration_final_eps=0.01,
        batch_size=32,
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    model.learn(total_timesteps=args.steps, callback=Saver())
    train_env.close()
    with open(out / "checkpoints.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["step", "wall_s", "file"])
        w.writeheader()
        w.writerows(rows)
    print(json.dumps({"trained": args.steps, "wall_s": round(time.perf_counter() - t0, 1)}), flush=True)


def _scenario(args: Any) -> dict[str, Any]:
    """The scenario flags, as scenario_config and SumoOptions take them (None: the scenario's own)."""
    return {"net": args.net, "route": args.route, "begin": args.begin, "seconds": args.seconds}


def _evaluate(out: Path, seeds: list[int], scenario: dict[str, Any]) -> list[dict[str, Any]]:
    import torch

    from cea_app.evaluate import run_episode, summarise
    from sim_bridge.backends import SumoOptions, make_backend

    torch.set_num_threads(1)
    with open(out / "checkpoints.csv") as f:
        ckpts = list(csv.DictReader(f))
    backend = make_backend("sumo", SumoOptions(demand_per_episode=not scenario["net"], **scenario))
    results = []
    try:
        for row in ckpts:
            state = torch.load(out / row["file"], weights_only=True, map_location="cpu")
            layers = sorted({k.split(".")[1] for k in state if k.startswith("q_net.")}, key=int)
            mods: list[torch.nn.Module] = []
            for i, name in enumerate(layers):
                w = state[f"q_net.{name}.weight"]
                mods.append(torch.nn.Linear(w.shape[1], w.shape[0]))
                if i < len(layers) - 1:
                    mods.append(torch.nn.ReLU())
            net = torch.nn.Sequential(*mods)
            net.load_state_dict(
                {
                    f"{2 * i}.{k.split('.')[-1]}": v
                    for i, name in enumerate(layers)
                    for k, v in state.items()
                    if k.startswith(f"q_net.{name}.")
                }
            )

            def act(obs: np.ndarray, net: torch.nn.Module = net) -> np.ndarray:
                with torch.no_grad():
                    q = net(torch.as_tensor(obs, dtype=torch.float32)[None])
                return np.array([float(q.argmax())])

            s = summarise(row["file"], [run_episode(backend, act, seed) for seed in seeds])
            s.update(step=int(row["step"]), train_wall_s=float(row["wall_s"]))
            results.append(s)
            print(
                f"{row['file']}: delay {s['trip_delay']:.2f} s  wait {s['mean_waiting_time']:.2f} s  "
                f"arrived {s['arrived_total']:.0f}/{s['departed_total']:.0f}  "
                f"after {s['train_wall_s']:.0f} s of training",
                flush=True,
            )
    finally:
        backend.close()
    keys = [
        "step",
        "train_wall_s",
        "trip_delay",
        "mean_waiting_time",
        "arrived_total",
        "departed_total",
        "switches_per_hour",
        "mean_green_s",
        "trip_delay_min",
        "trip_delay_max",
    ]
    with open(out / "eval_curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for s in results:
            w.writerow({k: s[k] for k in keys})
    return results


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments or a missing ``bench`` extra."""
    args = build_parser().parse_args(argv)
    if args.report:
        return report(args.report, args.quality)
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print("bench_peer.py: error: Stable-Baselines3 is not installed; pip install -e '.[bench]'", file=sys.stderr)
        return 2
    if args.steps < 1 or args.checkpoint_every < 1:
        print("bench_peer.py: error: --steps and --checkpoint-every must be >= 1", file=sys.stderr)
        return 2
    from cea_app.evaluate import EVAL_SEEDS

    try:
        seeds = parse_seeds(args.seeds) if args.seeds.strip() else list(EVAL_SEEDS)
    except ValueError as exc:
        print(f"bench_peer.py: error: {exc}", file=sys.stderr)
        return 2
    if not args.out:
        print("bench_peer.py: error: --out DIR is required", file=sys.stderr)
        return 2
    from sim_bridge.backends.sumo import scenario_config

    try:
        scenario_config(**_scenario(args), demand_per_episode=args.demand_per_episode)
    except ValueError as exc:
        print(f"bench_peer.py: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.eval_only:
        _train(args, out)
    elif not (out / "checkpoints.csv").exists():
        print(f"bench_peer.py: error: no {out}/checkpoints.csv to evaluate; run without --eval-only", file=sys.stderr)
        return 2
    _evaluate(out, seeds, _scenario(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
