"""Configuration of the CEA half of the core: the STA and the counterfactual augmenter.

Defaults are the paper's behaviour (or, where the paper is silent, the authors' code); every
improvement over it is an option that is off by default. Build with overrides through
:func:`cea_config_from_overrides`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

DISTANCES = ("l2", "l1")
ESTIMATORS = ("auto", "grid", "mc")
INITS = ("uniform", "stratified", "grid")
CF_REWARDS = ("ctp", "linear", "source")
"""Valid ``CEAConfig.cf_reward`` values."""
CF_DONES = ("copy", "zero")
"""Valid ``CEAConfig.cf_done`` values."""
NN_BACKENDS = ("auto", "torch", "amx")
"""Nearest-neighbour search backends (CEAConfig.nn_backend)."""


@dataclass(frozen=True)
class STAConfig:
    """The state transition autoencoder (a conditional VAE over ``d = s' - s``)."""

    hidden: int = 128
    """Width of the two hidden layers of the encoder and of the decoder (paper: 128)."""
    latent: int = 0
    """Size of the latent ``z``; 0 means the observation size (paper)."""
    lr: float = 1e-3
    """Adam learning rate of the STA."""
    batch_size: int = 128
    """Minibatch size of STA pre-training and fine-tuning."""
    condition_on_state: bool = False
    """Condition encoder and decoder on ``s`` as well as on the action (off = paper: ``p(d | a)``)."""
    set_action_determined: bool = False
    """Set the spec's ``action_determined`` components of ``ŝ'`` from the counterfactual action
    (the mean value they take after that action in real data) instead of ``s + d̂`` (off = paper).
    Discrete actions only."""
    standardize: bool = False
    """Train on ``d`` standardised per component (mean/std of the pre-training data); off = paper."""

    def __post_init__(self) -> None:
        if self.hidden < 1:
            raise ValueError(f"sta.hidden must be >= 1 (paper: 128), got {self.hidden}")
        if self.latent < 0:
            raise ValueError(f"sta.latent must be >= 0 (0 = observation size), got {self.latent}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"sta.lr must be a finite number > 0, got {self.lr}")
        if self.batch_size < 1:
            raise ValueError(f"sta.batch_size must be >= 1, got {self.batch_size}")


@dataclass(frozen=True)
class CEAConfig:
    """Counterfactual experience augmentation: schedule, CTP matching and action sampling."""

    threshold_ratio: float = 0.1
    """Fraction of the counterfactual pairs of a round that are kept: the closest ones (paper: 0.1).
    Valid: ``0 < threshold_ratio <= 1``."""
    distance: str = "l2"
    """Metric of the closest-transition-pair search: ``l2`` (Euclidean) or ``l1`` (Manhattan)."""
    interval_steps: int = 256
    """Environment steps between two augmentation rounds (authors' code: 2 x batch size 128)."""
    interval_episodes: int = 0
    """Rounds after finished episodes instead: after episode 0, N, 2N, ... (the CEA authors' DDPG
    script: 20); 0 = every ``interval_steps`` steps."""
    rows_per_round: int = 0
    """Real source transitions drawn per round; 0 = every real transition not yet used."""
    max_rows_per_round: int = 32768
    """Upper bound on the source transitions of one round (bounds the memory of a round)."""
    max_cf_fraction: float = 1.0
    """Cap on the counterfactual share of the stored transitions, in ``(0, 1]`` (1 = no cap)."""
    anneal: bool = False
    """Scale ``threshold_ratio`` by ``1 - n_real / capacity``, so that fewer counterfactual
    transitions are added as real experience grows (off = a constant ratio)."""
    n_new_actions: int = 3
    """Continuous actions: new counterfactual actions sampled per real action (paper figure: 3)."""
    bandwidth: float = 0.4472135955
    """Continuous actions: KDE kernel *standard deviation*, in the action box normalised to
    ``[-1, 1]`` per dimension. Default ``sqrt(0.2)``: the paper's variance 0.2 on a ``[-1, 1]`` box."""
    entropy_steps: int = 20
    """Continuous actions: Adam steps of gradient ascent on the estimated entropy (paper: 20)."""
    entropy_lr: float = 0.08
    """Continuous actions: Adam learning rate of the entropy ascent (paper: 0.08)."""
    entropy_estimator: str = "auto"
    """``grid`` (trapezoid rule over a grid, cheap up to 3 dimensions), ``mc`` (Monte Carlo over
    uniform points in the box), or ``auto``: grid for dimension <= 3, mc beyond."""
    grid_points: int = 0
    """Grid points per dimension of the grid estimator; 0 = automatic (100, 32, 12 for 1, 2, 3-D)."""
    mc_points: int = 512
    """Uniform points per ascent step of the Monte Carlo estimator (fresh points every step)."""
    entropy_normalize: bool = False
    """Renormalise the KDE to a density on the box before taking its entropy. Off = the paper's
    plain box integral, which rewards pushing kernels out of small boxes (samples stack on the
    bounds); on removes that reward (measured in tests/unit/test_counterfactual.py)."""
    entropy_init: str = "uniform"
    """Start of the new samples: ``uniform`` (independent draws), ``stratified`` (a Latin
    hypercube) or ``grid`` (k evenly spaced values per dimension, bounds included, so
    ``n_new_actions`` must be k to the action dimension: the CEA authors' DDPG script)."""
    cf_action_index: bool = False
    """Reproduce a defect of the CEA authors' DDPG script: a continuous counterfactual row stores,
    in every action component, the index of the largest component of its action (0, 1, ...)
    instead of the action. For reproducing their numbers only (``--preset paper``)."""
    nn_block_elems: int = 1 << 19
    """Distance-matrix elements computed at once by the nearest-neighbour search (4 bytes each);
    bounds its working memory independently of the buffer size."""
    nn_cache_mb: int = 64
    """L2 search: megabytes of prepared target rows (the next states in the form the distance
    product needs) kept between rounds, so each round prepares only the rows added since; rows
    beyond it are prepared per round as without a cache. 0 = no cache."""
    nn_backend: str = "auto"
    """Nearest-neighbour search: ``torch`` (float32 matrix products of the expanded distance, whose
    rounding, ~1e-7 of ``|q - c|^2 + |t - c|^2``, can pick a near-tie among rows that close),
    ``amx`` (Intel AMX bf16 tiles as a filter, then direct float32 distances: the float32 nearest row; L2 only; needs
    ``scripts/build_native.py``), or ``auto`` = amx where it runs, else torch."""
    pretrain_transitions: int = 500
    """Real transitions to collect before the STA is pre-trained on them, when no pre-trained STA
    was loaded (``sta_file``). Augmentation starts after pre-training; 500 lets the default
    2000-decision run augment (it was 2000, and that run never did)."""
    pretrain_updates: int = 2000
    """Gradient steps of that pre-training (minibatches of ``sta.batch_size``)."""
    pretrain_updates_per_step: int = 100
    """At most this many of those steps per environment step, so that pre-training never holds up
    acting for long (2000 in one call blocked the agent for 3-10 s, and the lockstep bridge applied
    fallbacks); 0 = all of them in the step that starts pre-training."""
    finetune_every: int = 0
    """Online fine-tuning of the STA: environment steps between fine-tuning bursts; 0 = off."""
    finetune_updates: int = 1
    """Gradient steps per fine-tuning burst."""
    sta_file: str = ""
    """A pre-trained STA (the file ``cea-train-sta`` writes, e.g. on random-policy data as
    the paper does): loaded when the augmenter is built, instead of pre-training on the first
    transitions; "" = pre-train online. Its options must match ``sta``."""
    augment_when_full: bool = False
    """Go on augmenting once the buffer is full, each round's rows replacing the oldest ones (the
    schedule, cap and annealing still apply); off = stop when full (the paper's code)."""
    exclude_self_match: bool = False
    """Never pair a counterfactual with a trivial target: a round's own sources and the rows whose
    next state equals a source state (a source's predecessor) are not matched in that round (such
    a match copies a factual reward). Off = the paper's matching; either way ``self_match_kept``
    counts the kept pairs matched to their own source or to a next state equal to it."""
    cf_reward: str = "ctp"
    """Reward of a kept counterfactual row: ``ctp`` copies the matched real transition's (the
    paper); ``linear`` computes it from ``ŝ'`` with a least-squares fit of reward on next state over
    the buffer's real rows, refitted each round (for rewards that are a function of the next
    state; ``cea-cf-fidelity`` measures both); ``source``: the source row's own reward, the reward of
    the action actually taken from that state (for rewards that depend on the state more than on
    the action: on Pendulum CTP's copy is off by about 0.46 a step, the source's by 0.002;
    benchmarks/bench_cf_gym.py measures both)."""
    cf_done: str = "copy"
    """Done flag of a kept counterfactual row: ``copy`` the matched real transition's (CTP, as for
    the reward), or ``zero``: never terminal (the CEA authors' Rainbow scripts)."""
    expand_empty_slots: bool = False
    """Reproduce a defect of the CEA authors' Rainbow buffer: its unfilled slots (all-zero rows)
    count as real experience not yet used, so a round's sources and its match targets are the first
    ``size - 1`` non-counterfactual slots of the whole capacity, empty ones included. Rounds then
    grow and fill the buffer with rows of all-zero states. For reproducing their numbers only
    (``cea-grid --preset paper``); off = only filled rows."""
    sta: STAConfig = field(default_factory=STAConfig)
    """The state transition autoencoder."""

    def __post_init__(self) -> None:
        if self.cf_reward not in CF_REWARDS:
            raise ValueError(f"cf_reward must be one of {CF_REWARDS}, got {self.cf_reward!r}")
        if self.cf_done not in CF_DONES:
            raise ValueError(f"cf_done must be one of {CF_DONES}, got {self.cf_done!r}")
        if not isinstance(self.cf_action_index, bool):
            raise ValueError(f"cf_action_index must be True or False, got {self.cf_action_index!r}")
        if not isinstance(self.expand_empty_slots, bool):
            raise ValueError(f"expand_empty_slots must be True or False, got {self.expand_empty_slots!r}")
        if not (math.isfinite(self.threshold_ratio) and 0.0 < self.threshold_ratio <= 1.0):
            raise ValueError(f"threshold_ratio must be in (0, 1] (paper: 0.1), got {self.threshold_ratio}")
        if self.distance not in DISTANCES:
            raise ValueError(f"distance must be one of {DISTANCES}, got {self.distance!r}")
        if self.nn_backend not in NN_BACKENDS:
            raise ValueError(f"nn_backend must be one of {NN_BACKENDS}, got {self.nn_backend!r}")
        if self.entropy_init not in INITS:
            raise ValueError(f"entropy_init must be one of {INITS}, got {self.entropy_init!r}")
        if self.entropy_estimator not in ESTIMATORS:
            raise ValueError(f"entropy_estimator must be one of {ESTIMATORS}, got {self.entropy_estimator!r}")
        for name in ("interval_steps", "max_rows_per_round", "n_new_actions", "mc_points", "nn_block_elems"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "rows_per_round",
            "grid_points",
            "nn_cache_mb",
            "pretrain_transitions",
            "pretrain_updates",
            "pretrain_updates_per_step",
            "entropy_steps",
            "finetune_every",
            "finetune_updates",
            "interval_episodes",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 (sizes cannot be negative), got {getattr(self, name)}")
        if self.grid_points == 1:
            raise ValueError("grid_points must be 0 (automatic) or >= 2 (the trapezoid rule needs 2)")
        if not (math.isfinite(self.bandwidth) and self.bandwidth > 0):
            raise ValueError(
                f"bandwidth is a kernel standard deviation and must be > 0 (default {math.sqrt(0.2):.4f}), "
                f"got {self.bandwidth}"
            )
        if not (math.isfinite(self.entropy_lr) and self.entropy_lr > 0):
            raise ValueError(f"entropy_lr must be > 0 (paper: 0.08), got {self.entropy_lr}")
        if not (math.isfinite(self.max_cf_fraction) and 0.0 < self.max_cf_fraction <= 1.0):
            raise ValueError(f"max_cf_fraction must be in (0, 1] (1 = no cap), got {self.max_cf_fraction}")
        if not isinstance(self.sta, STAConfig):
            raise ValueError("sta must be an STAConfig (pass a dict under 'sta' to cea_config_from_overrides)")


def cea_config_from_overrides(overrides: dict[str, Any] | None = None) -> CEAConfig:
    """Build a :class:`CEAConfig` from defaults plus ``overrides`` (field name -> value).

    ``overrides["sta"]`` may be a dict of :class:`STAConfig` fields. Unknown names raise
    ``ValueError`` listing the valid ones.
    """
    overrides = dict(overrides or {})
    valid = {f.name for f in dataclasses.fields(CEAConfig)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"unknown CEA option(s) {unknown}; valid: {sorted(valid)}")
    sta = overrides.pop("sta", None)
    if isinstance(sta, dict):
        sta_valid = {f.name for f in dataclasses.fields(STAConfig)}
        bad = sorted(set(sta) - sta_valid)
        if bad:
            raise ValueError(f"unknown STA option(s) {bad}; valid: {sorted(sta_valid)}")
        overrides["sta"] = STAConfig(**sta)
    elif sta is not None:
        overrides["sta"] = sta
    return CEAConfig(**overrides)


def config_to_dict(config: CEAConfig) -> dict[str, Any]:
    """Plain dict (numbers, strings, bools, a nested dict) of a :class:`CEAConfig`."""
    return dataclasses.asdict(config)
