"""Pre-train a state transition autoencoder (STA) on random-interaction transitions.

    cea-train-sta --env pendulum --steps 20000 --out sta_pendulum.pt

    cea-train-sta --env sumo --observation traffic --action-mask --steps 4000 \
        --condition-on-state --standardize --out sta_sumo.pt

A random policy (feasible actions only where the spec declares a mask) drives the backend for
``--steps`` transitions; 10% are held out. The STA is trained for ``--updates`` minibatch steps
and evaluated on the held-out part (reconstruction error, silhouette of generated state changes
grouped by action). The output is ``torch.save`` of a plain dict (tensors, numbers, strings;
``torch.load(weights_only=True)`` reads it) that ``CounterfactualAugmenter.load_sta`` accepts; an
agent loads it with ``--set cea.sta_file=FILE`` (with the same ``cea.sta`` options). Prints one
JSON line with the quality figures.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

from cea_app.cli import OneLineParser, add_sumo_args, backend_overrides


def _fail(message: str) -> int:
    print(f"cea-train-sta: error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; returns the exit status."""
    from sim_bridge.backends import ENV_NAMES

    p = OneLineParser(
        prog="cea-train-sta", description="Pre-train the CEA state transition autoencoder on random interaction."
    )
    p.add_argument("--env", required=True, help=f"environment: {', '.join(ENV_NAMES)}")
    p.add_argument("--steps", type=int, required=True, help="random-interaction transitions to collect (>= 20)")
    p.add_argument("--out", required=True, help="output file (torch.save of a plain dict)")
    p.add_argument("--seed", type=int, default=0, help="seed of the policy, the env resets and the STA")
    p.add_argument("--updates", type=int, default=2000, help="STA minibatch updates (default 2000)")
    p.add_argument("--episode-steps", type=int, default=None, help="decisions per episode (default: the env's own)")
    p.add_argument("--hidden", type=int, default=128, help="STA hidden width (paper: 128)")
    p.add_argument("--latent", type=int, default=0, help="STA latent size (0 = observation size)")
    p.add_argument("--condition-on-state", action="store_true", help="condition the STA on the state too")
    p.add_argument("--standardize", action="store_true", help="train on standardised state changes")
    add_sumo_args(p)
    args = p.parse_args(argv)
    if args.env not in ENV_NAMES:
        return _fail(f"unknown env {args.env!r}; valid: {', '.join(ENV_NAMES)}")
    if args.steps < 20:
        return _fail(f"--steps must be >= 20 (10% are held out), got {args.steps}")
    if args.updates < 0:
        return _fail("--updates must be >= 0")
    out = Path(args.out)
    if not out.parent.exists():
        return _fail(f"output directory {out.parent} does not exist")
    try:
        from cea_ros.core.cea_config import STAConfig

        sta_config = STAConfig(
            hidden=args.hidden,
            latent=args.latent,
            condition_on_state=args.condition_on_state,
            standardize=args.standardize,
        )
    except ValueError as exc:
        return _fail(str(exc))

    import numpy as np
    import torch

    from cea_ros.core.random_agent import RandomAgent
    from cea_ros.core.sta import StateTransitionAutoencoder, sta_quality
    from cea_ros.nodes.convert import space_from_spec
    from sim_bridge.backends import BackendError, make_backend

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        backend = make_backend(args.env, backend_overrides(args))
    except (ValueError, BackendError) as exc:
        return _fail(str(exc))
    space = space_from_spec(backend.spec)
    agent = RandomAgent(space, seed=args.seed)
    obs_l: list[np.ndarray] = []
    act_l: list[np.ndarray] = []
    next_l: list[np.ndarray] = []
    episode = 0
    faults = 0
    try:
        obs = backend.reset(args.seed)
        while len(obs_l) < args.steps:
            action = agent.act(obs)
            try:
                res = backend.step(action)
            except BackendError:
                faults += 1
                episode += 1
                obs = backend.reset(args.seed + episode)
                continue
            obs_l.append(np.asarray(obs, dtype=np.float32))
            act_l.append(np.asarray(action, dtype=np.float32).reshape(space.action_size))
            next_l.append(np.asarray(res.observation, dtype=np.float32))
            if res.terminated or res.truncated:
                episode += 1
                obs = backend.reset(args.seed + episode)
            else:
                obs = res.observation
    finally:
        backend.close()
    obs_t = torch.from_numpy(np.stack(obs_l))
    act_t = torch.from_numpy(np.stack(act_l))
    next_t = torch.from_numpy(np.stack(next_l))
    finite = torch.isfinite(obs_t).all(1) & torch.isfinite(act_t).all(1) & torch.isfinite(next_t).all(1)
    obs_t, act_t, next_t = obs_t[finite], act_t[finite], next_t[finite]
    gen = torch.Generator().manual_seed(args.seed)
    perm = torch.randperm(obs_t.shape[0], generator=gen)
    n_hold = max(2, obs_t.shape[0] // 10)
    hold, train = perm[:n_hold], perm[n_hold:]
    sta = StateTransitionAutoencoder(space, sta_config, gen)
    fit = sta.fit(obs_t[train], act_t[train], next_t[train], args.updates, gen)
    quality = sta_quality(sta, obs_t[hold], act_t[hold], next_t[hold], gen)
    summary = {
        "env": args.env,
        "steps": args.steps,
        "seed": args.seed,
        "updates": args.updates,
        "train_transitions": int(train.numel()),
        "heldout_transitions": int(n_hold),
        "nan_dropped": int((~finite).sum()),
        "backend_faults": faults,
        "episodes": episode,
        "final_train_loss": fit["sta_loss"],
        **{f"heldout_{k}": v for k, v in quality.items()},
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    payload = sta.to_payload(
        extra={
            "env": args.env,
            "steps": args.steps,
            "seed": args.seed,
            "sta_config": dataclasses.asdict(sta_config),
            "quality": {k: float(v) for k, v in quality.items()},
        }
    )
    torch.save(payload, out)
    print(json.dumps({**summary, "out": str(out)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
