"""Counterfactual fidelity on SUMO: the STA's next states and CTP's copied rewards against the truth.

    cea-cf-fidelity --checkpoint runs/cea-s0/checkpoints/step-000010000.ckpt \\
        --observation traffic --action-mask --reward halting --demand-per-episode --min-phase-s 20 \\
        --detection-m 300 --json

A CEA checkpoint (agent, replay buffer and augmenter) drives the SUMO backend greedily on demand
seeds used neither for training nor for evaluation. Its real transitions go on into its buffer, as
in training. At every ``--every``-th decision where a change is allowed, each action is simulated
in a forked copy of the SUMO worker (``SumoBackend.outcomes``), which gives the true next state
and reward of every counterfactual action. Beside them: the STA's ``ŝ'`` (as an augmentation round builds it),
CTP's reward (copied from the nearest real next state in the buffer, with and without the
exclusion of trivial matches), and a reward computed from ``ŝ'`` by a linear model fitted on the
buffer. Baselines: copy the state (``ŝ' = s``), copy the factual next state and reward (what a
match to the source's own row gives). Check: the probe of the taken action against the real step
(``replay_max_abs_*``, 0 when the probes are exact). "Kept" = the ``threshold_ratio`` closest pairs, as
an augmentation round keeps them. docs/cf_fidelity.md reads the figures.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cea_app.cli import OneLineParser, add_sumo_args, sumo_backend_options, take_task_from

RULE_PREFIXES = ("phase:", "min_green", "elapsed", "mask:")
"""Observation components that follow from the action and the time in phase by rule."""


def within_tol(err: np.ndarray, truth: np.ndarray, rel: float = 0.1, absolute: float = 0.1) -> np.ndarray:
    """Whether each reward error is within ``rel`` of the true reward or ``absolute``."""
    return (np.abs(err) <= rel * np.abs(truth)) | (np.abs(err) <= absolute)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root mean square difference over every element (NaN when empty)."""
    return float(np.sqrt(np.mean((a - b) ** 2))) if a.size else math.nan


def linear_reward_model(next_obs: np.ndarray, reward: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares ``reward ~ [s', 1]``: the coefficients and R² on the data."""
    x = np.hstack([next_obs, np.ones((len(next_obs), 1))]).astype(np.float64)
    coef, *_ = np.linalg.lstsq(x, reward.astype(np.float64), rcond=None)
    res = reward - x @ coef
    var = float(np.var(reward))
    return coef, (1.0 - float(np.mean(res**2)) / var) if var > 0 else math.nan


def build_parser() -> OneLineParser:
    """The command line."""
    p = OneLineParser(prog="cea-cf-fidelity", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--checkpoint", required=True, help="a -cea checkpoint file (step-*.ckpt)")
    p.add_argument("--samples", type=int, default=150, help="states probed (default 150)")
    p.add_argument("--every", type=int, default=3, help="probe every k-th decision that may change (default 3)")
    p.add_argument(
        "--seed",
        type=int,
        default=20_000,
        help="first demand seed of the probe episodes (default 20000: neither training nor evaluation)",
    )
    add_sumo_args(p)
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    p.add_argument("--out", default="", help="also write the summary (JSON) to this file")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 2 on bad arguments, 1 when nothing could be probed."""
    args = build_parser().parse_args(argv)
    if args.samples < 1 or args.every < 1:
        print("cea-cf-fidelity: error: --samples and --every must be >= 1", file=sys.stderr)
        return 2
    import torch

    from cea_app.evaluate import load_checkpoint_agent
    from cea_ros.core.augmenter import self_matches, trivial_targets
    from cea_ros.core.nn_search import nearest_real
    from sim_bridge.backends import make_backend
    from sim_bridge.backends.sumo import SumoBackend

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        take_task_from(args, Path(args.checkpoint))
        backend = make_backend("sumo", sumo_backend_options(args))
        assert isinstance(backend, SumoBackend)
    except ValueError as exc:
        print(f"cea-cf-fidelity: error: {exc}", file=sys.stderr)
        return 2
    try:
        spec = backend.spec
        try:
            agent = load_checkpoint_agent(Path(args.checkpoint), spec)
        except (ValueError, OSError) as exc:
            print(f"cea-cf-fidelity: error: {exc}", file=sys.stderr)
            return 2
        aug = getattr(agent, "augmenter", None)
        if aug is None or not aug.sta_ready:
            print(
                f"cea-cf-fidelity: error: {args.checkpoint} has no trained CEA augmenter; pass a -cea "
                "checkpoint taken after the STA's pre-training",
                file=sys.stderr,
            )
            return 2
        buf, n_act = agent.buffer, spec.action_n
        labels = list(spec.obs_labels)
        rule = np.array([lab.startswith(RULE_PREFIXES) for lab in labels])
        real = buf.real_indices()
        coef, r2 = linear_reward_model(buf.next_obs[real], buf.reward[real])
        rec: dict[str, list[Any]] = {
            k: []
            for k in (
                "s",
                "s_fact",
                "r_fact",
                "s_true",
                "r_true",
                "s_hat",
                "r_ctp",
                "d_ctp",
                "self_ctp",
                "r_ctp_x",
                "d_ctp_x",
                "r_model",
                "floor_s",
                "floor_r",
            )
        }
        seed, episodes = args.seed, 0
        while len(rec["floor_r"]) < args.samples and episodes < 20:
            obs, done, k = backend.reset(seed + episodes), False, 0
            episodes += 1
            while not done and len(rec["floor_r"]) < args.samples:
                a = int(np.asarray(agent.act(obs, explore=False)).reshape(-1)[0])
                feasible = agent.space.feasible(obs)
                cf = [b for b in range(n_act) if b != a and feasible[b]]
                probe = bool(cf) and k % args.every == 0
                k += bool(cf)
                truth = backend.outcomes(np.arange(n_act)) if probe else []
                r = backend.step(np.array([a]))
                done = r.terminated or r.truncated
                executed = float(np.asarray(r.executed_action).reshape(-1)[0])
                slot = int(
                    buf.add(
                        obs.astype(np.float32),
                        np.array([executed], np.float32),
                        float(r.reward),
                        r.observation.astype(np.float32),
                        bool(r.terminated),
                    )
                )
                if probe:
                    src = torch.as_tensor(np.repeat(obs[None], len(cf), 0), dtype=torch.float32)
                    acts = torch.tensor([[float(b)] for b in cf])
                    s_hat = aug.predict_next(src, acts)
                    n = len(buf)
                    m = nearest_real(s_hat, buf.next_obs[:n], ~buf.is_cf[:n], aug.config.distance)
                    valid = ~buf.is_cf[:n] & ~trivial_targets(buf, np.array([slot]))
                    mx = nearest_real(s_hat, buf.next_obs[:n], valid, aug.config.distance)
                    t, tx = m.target.numpy(), mx.target.numpy()
                    rec["s"] += [obs] * len(cf)
                    rec["s_fact"] += [r.observation] * len(cf)
                    rec["r_fact"] += [r.reward] * len(cf)
                    rec["s_true"] += [truth[b].observation for b in cf]
                    rec["r_true"] += [truth[b].reward for b in cf]
                    rec["s_hat"] += list(s_hat.numpy())
                    rec["r_ctp"] += list(buf.reward[t])
                    rec["d_ctp"] += list(m.dist.numpy())
                    rec["self_ctp"] += list(self_matches(buf, np.full(len(cf), slot), t))
                    rec["r_ctp_x"] += list(buf.reward[tx])
                    rec["d_ctp_x"] += list(mx.dist.numpy())
                    rec["r_model"] += list(np.hstack([s_hat.numpy(), np.ones((len(cf), 1))]) @ coef)
                    rec["floor_s"].append(float(np.abs(truth[a].observation - r.observation).max()))
                    rec["floor_r"].append(truth[a].reward - r.reward)
                obs = r.observation
    finally:
        backend.close()
    if not rec["r_true"]:
        print("cea-cf-fidelity: error: no state allowed a change: nothing was probed", file=sys.stderr)
        return 1
    a_ = {k: np.asarray(v, dtype=np.float64) for k, v in rec.items()}
    q = len(a_["r_true"])
    ratio = aug.config.threshold_ratio
    kept = np.argsort(a_["d_ctp"], kind="stable")[: max(1, int(math.floor(ratio * q)))]
    kept_x = np.argsort(a_["d_ctp_x"], kind="stable")[: max(1, int(math.floor(ratio * q)))]
    tr = ~rule

    def share(err: np.ndarray, truth: np.ndarray) -> float:
        return float(within_tol(err, truth).mean())

    s, st, sh = a_["s"], a_["s_true"], a_["s_hat"]
    summary = {
        "checkpoint": args.checkpoint,
        "samples": len(a_["floor_r"]),
        "queries": q,
        "kept": len(kept),
        "episodes": episodes,
        "seed": args.seed,
        "threshold_ratio": ratio,
        "state_rmse_traffic": {
            "sta": rmse(sh[:, tr], st[:, tr]),
            "copy_state": rmse(s[:, tr], st[:, tr]),
            "copy_factual_next": rmse(a_["s_fact"][:, tr], st[:, tr]),
            "sta_kept": rmse(sh[kept][:, tr], st[kept][:, tr]),
            "copy_state_kept": rmse(s[kept][:, tr], st[kept][:, tr]),
        },
        "state_rmse_rule": {"sta": rmse(sh[:, rule], st[:, rule]), "copy_state": rmse(s[:, rule], st[:, rule])},
        "replay_max_abs_obs": float(np.max(a_["floor_s"])),
        "replay_max_abs_reward": float(np.max(np.abs(a_["floor_r"]))),
        "reward_within_tol": {
            "ctp_kept": share(a_["r_ctp"][kept] - a_["r_true"][kept], a_["r_true"][kept]),
            "ctp_all": share(a_["r_ctp"] - a_["r_true"], a_["r_true"]),
            "ctp_excl_kept": share(a_["r_ctp_x"][kept_x] - a_["r_true"][kept_x], a_["r_true"][kept_x]),
            "ctp_excl_all": share(a_["r_ctp_x"] - a_["r_true"], a_["r_true"]),
            "model_from_s_hat_all": share(a_["r_model"] - a_["r_true"], a_["r_true"]),
            "model_from_s_hat_kept": share(a_["r_model"][kept] - a_["r_true"][kept], a_["r_true"][kept]),
            "copy_factual_all": share(a_["r_fact"] - a_["r_true"], a_["r_true"]),
        },
        "reward_mae": {
            "ctp_kept": float(np.abs(a_["r_ctp"][kept] - a_["r_true"][kept]).mean()),
            "ctp_all": float(np.abs(a_["r_ctp"] - a_["r_true"]).mean()),
            "ctp_excl_kept": float(np.abs(a_["r_ctp_x"][kept_x] - a_["r_true"][kept_x]).mean()),
            "model_from_s_hat_all": float(np.abs(a_["r_model"] - a_["r_true"]).mean()),
            "copy_factual_all": float(np.abs(a_["r_fact"] - a_["r_true"]).mean()),
        },
        "reward_true_mean_abs": float(np.abs(a_["r_true"]).mean()),
        "reward_model_r2": r2,
        "self_match_share_kept": float(a_["self_ctp"][kept].mean()),
        "self_match_share_all": float(a_["self_ctp"].mean()),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    text = json.dumps(summary)
    if args.out:
        Path(args.out).write_text(text + "\n")
    if args.json:
        print(text)
    else:
        for key, val in summary.items():
            print(f"{key}: {json.dumps(val)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
