"""Configurations of the learning backbones: frozen dataclasses, paper defaults, checked on creation.

Defaults are the paper's appendix table where it gives a value; other values are stated with the
reason in the field's docstring. Build a variant with ``dataclasses.replace(cfg, field=value)`` or
:func:`config_with_overrides` (which names the valid fields when a key is wrong).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, TypeVar


def _positive_int(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


def _nonneg_int(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")


def _in_range(name: str, value: float, lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > lo if lo_open else value >= lo) and (value < hi if hi_open else value <= hi)
    if not ok:
        lb = "(" if lo_open else "["
        rb = ")" if hi_open else "]"
        raise ValueError(f"{name} must be a finite number in {lb}{lo}, {hi}{rb}, got {value!r}")


@dataclass(frozen=True)
class PERConfig:
    """Prioritised replay, the block every replay-based backbone shares (Rainbow, DDPG, SAC, MBPO)."""

    per: bool = False
    """Prioritised replay (the ``-per`` algos). Set by the factory from the algo name."""
    alpha: float = 0.2
    """PER priority exponent (the paper's Rainbow: 0.2). 0 = uniform."""
    beta: float = 0.6
    """PER importance-sampling exponent at the start (the paper's Rainbow: 0.6), in [0, 1]."""
    prior_eps: float = 1e-6
    """Added to every priority (the row's |TD error|) so that no row gets probability 0 (paper: 1e-6)."""
    beta_anneal_steps: int = 0
    """Gradient steps over which beta rises linearly to 1; 0 keeps it at ``beta`` (the default,
    since the paper gives a fixed beta)."""

    def __post_init__(self) -> None:
        if not isinstance(self.per, bool):
            raise ValueError(f"per must be True or False, got {self.per!r}")
        _in_range("alpha", self.alpha, 0.0, math.inf, hi_open=True)
        _in_range("beta", self.beta, 0.0, 1.0)
        _in_range("prior_eps", self.prior_eps, 0.0, math.inf, lo_open=True, hi_open=True)
        _nonneg_int("beta_anneal_steps", self.beta_anneal_steps)


@dataclass(frozen=True)
class RainbowConfig(PERConfig):
    """Rainbow DQN: dueling, noisy (factorised Gaussian), C51, n-step, double Q; PER optional."""

    gamma: float = 0.99
    """Discount factor (paper: 0.99). Must be in [0, 1)."""
    lr: float = 1e-3
    """Adam learning rate. The paper's table gives none; 1e-3 is Adam's default, which the Rainbow
    code the CEA authors build on uses."""
    hidden: int = 128
    """Width of the feature layer and of each dueling stream's hidden layer."""
    atoms: int = 51
    """Number of atoms of the C51 return distribution (paper: 51). At least 2."""
    v_min: float = 0.0
    """Lowest atom (paper: 0). Set it below the smallest discounted return for negative rewards."""
    v_max: float = 200.0
    """Highest atom (paper: 200). Must exceed ``v_min``."""
    noisy_std: float = 0.5
    """Initial sigma of the factorised noisy layers (Fortunato et al.: 0.5). Must be > 0."""
    n_step: int = 3
    """Steps summed into the n-step return (1 turns n-step off). The loss is the 1-step C51 loss
    plus the n-step one, each row's n-step view bootstrapping with its own ``gamma^k``."""
    truncation_is_terminal: bool = False
    """Store an episode cut by its time limit (truncated) as terminal, so that nothing bootstraps
    from its last state. Wrong for a time limit the state does not show; the CEA authors' scripts
    do it (``done = terminated or truncated``) and the ``paper`` preset keeps it."""
    prob_floor: float = 0.0
    """Raise atom probabilities below this to it, without renormalising, before their log and the
    Q-values (0: off). The CEA authors' network clamps at 1e-3: a clamped atom passes no gradient,
    so a row whose target sits on atoms the network has pushed below the floor (a crash, once the
    state looks safe) teaches it nothing. A defect; the ``paper`` preset keeps it."""
    projection_drops_exact: bool = False
    """Project C51 targets as the CEA authors' code does: a shifted atom that lands exactly on an
    atom (floor = ceil) loses its mass, so a terminal row with reward 0 gets an all-zero target and
    no loss. A defect; the ``paper`` preset keeps it."""
    per_weights_batch_mean: bool = False
    """Weight the loss by the batch mean of the importance weights times the mean loss, as the CEA
    authors' ``(B, 1) x (B,)`` broadcast does, instead of row by row. A defect; ``paper`` keeps it."""
    memory_size: int = 20000
    """Replay capacity in transitions, real and counterfactual together (paper: 20000)."""
    batch_size: int = 128
    """Transitions per gradient step (paper: 128)."""
    target_update: int = 100
    """Gradient steps between hard copies of the online network into the target (paper: 100)."""
    warmup: int = 128
    """Real transitions to collect before the first gradient step (the reference code starts once
    the buffer holds one batch). Never fewer than ``batch_size`` are used."""
    train_every: int = 1
    """Env steps per training round (1 = a round after every env step, as in the paper)."""
    gradient_steps: int = 1
    """Gradient steps in one training round: the most work one ``update()`` call does."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip (the reference code: 10). 0 disables clipping."""

    def __post_init__(self) -> None:
        _in_range("gamma", self.gamma, 0.0, 1.0, hi_open=True)
        _in_range("lr", self.lr, 0.0, math.inf, lo_open=True, hi_open=True)
        for name in ("hidden", "n_step", "memory_size", "batch_size", "target_update", "train_every", "gradient_steps"):
            _positive_int(name, getattr(self, name))
        _nonneg_int("warmup", self.warmup)
        if isinstance(self.atoms, bool) or not isinstance(self.atoms, int) or self.atoms < 2:
            raise ValueError(f"atoms must be an integer >= 2, got {self.atoms!r}")
        _in_range("v_min", self.v_min, -math.inf, math.inf, lo_open=True, hi_open=True)
        _in_range("v_max", self.v_max, -math.inf, math.inf, lo_open=True, hi_open=True)
        if self.v_max <= self.v_min:
            raise ValueError(f"v_max ({self.v_max}) must be greater than v_min ({self.v_min})")
        _in_range("noisy_std", self.noisy_std, 0.0, math.inf, lo_open=True, hi_open=True)
        _in_range("max_grad_norm", self.max_grad_norm, 0.0, math.inf, hi_open=True)
        for name in ("truncation_is_terminal", "projection_drops_exact", "per_weights_batch_mean"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        _in_range("prob_floor", self.prob_floor, 0.0, 1.0 / self.atoms, hi_open=True)
        if self.batch_size > self.memory_size:
            raise ValueError(f"batch_size ({self.batch_size}) must not exceed memory_size ({self.memory_size})")
        super().__post_init__()


@dataclass(frozen=True)
class DDPGConfig(PERConfig):
    """DDPG with Gaussian exploration noise and soft-updated target networks; PER optional."""

    actor_lr: float = 2e-4
    """Actor Adam learning rate (paper: 2e-4)."""
    critic_lr: float = 2e-4
    """Critic Adam learning rate (paper: 2e-4)."""
    hidden: int = 128
    """Width of each hidden layer of actor and critic (paper: 128)."""
    hidden_layers: int = 2
    """Hidden layers in actor and critic (the paper gives the width only; 2 is the DDPG norm)."""
    buffer_size: int = 50000
    """Replay capacity in transitions, real and counterfactual together (paper: 5e4)."""
    warmup: int = 5000
    """Real transitions before the first gradient step (paper's "minimal size": 5e3)."""
    random_warmup: bool = True
    """Act uniformly at random over the box until ``warmup`` transitions are stored (with the
    paper's small sigma, the untrained actor alone explores little)."""
    gamma: float = 0.98
    """Discount factor (paper: 0.98). Must be in [0, 1)."""
    sigma: float = 0.01
    """Exploration noise std as a fraction of the half-width of the action box (paper: 0.01):
    the noise std in dimension i is ``sigma * (high_i - low_i) / 2``."""
    tau: float = 0.005
    """Soft target update rate (paper: 0.005), in (0, 1]."""
    batch_size: int = 128
    """Transitions per gradient step (paper: 128)."""
    train_every: int = 1
    """Env steps per training round (1 = a round after every env step, as in the paper)."""
    gradient_steps: int = 1
    """Gradient steps in one training round: the most work one ``update()`` call does."""
    max_grad_norm: float = 0.0
    """Gradient-norm clip for actor and critic; 0 (the default) disables it."""
    truncation_is_terminal: bool = False
    """Store an episode cut by its time limit as terminal (no bootstrap from its last state); the
    CEA authors' DDPG update does it (``1 - dones | truncated``) and the ``paper`` preset keeps it."""

    def __post_init__(self) -> None:
        for name in ("actor_lr", "critic_lr"):
            _in_range(name, getattr(self, name), 0.0, math.inf, lo_open=True, hi_open=True)
        for name in ("hidden", "hidden_layers", "buffer_size", "batch_size", "train_every", "gradient_steps"):
            _positive_int(name, getattr(self, name))
        _nonneg_int("warmup", self.warmup)
        _in_range("gamma", self.gamma, 0.0, 1.0, hi_open=True)
        _in_range("sigma", self.sigma, 0.0, math.inf, hi_open=True)
        _in_range("tau", self.tau, 0.0, 1.0, lo_open=True)
        _in_range("max_grad_norm", self.max_grad_norm, 0.0, math.inf, hi_open=True)
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size ({self.batch_size}) must not exceed buffer_size ({self.buffer_size})")
        if not isinstance(self.random_warmup, bool):
            raise ValueError(f"random_warmup must be True or False, got {self.random_warmup!r}")
        if not isinstance(self.truncation_is_terminal, bool):
            raise ValueError(f"truncation_is_terminal must be True or False, got {self.truncation_is_terminal!r}")
        super().__post_init__()


@dataclass(frozen=True)
class SACConfig(PERConfig):
    """Soft actor-critic: twin Q critics with soft targets and a learned temperature; a softmax
    policy for discrete actions (SAC-discrete), a tanh-squashed Gaussian for boxes; PER optional.
    Defaults: the paper's SAC-discrete table, for both action kinds."""

    actor_lr: float = 5e-4
    """Actor Adam learning rate (paper: 5e-4)."""
    critic_lr: float = 5e-3
    """Critic Adam learning rate (paper: 5e-3)."""
    alpha_lr: float = 1e-3
    """Adam learning rate of log(alpha), the temperature (paper: 1e-3)."""
    init_alpha: float = 0.01
    """Starting temperature (the paper's table gives none; a small one keeps the entropy bonus from
    swamping the first rewards)."""
    hidden: int = 128
    """Width of each hidden layer of actor and critics (paper: 128)."""
    hidden_layers: int = 2
    """Hidden layers in actor and critics (the paper gives the width only)."""
    gamma: float = 0.98
    """Discount factor (paper: 0.98). Must be in [0, 1)."""
    tau: float = 0.005
    """Soft target update rate (paper: 0.005), in (0, 1]."""
    buffer_size: int = 20000
    """Replay capacity in transitions, real and counterfactual together (paper: 20000)."""
    warmup: int = 500
    """Real transitions before the first gradient step (paper's "minimal size": 500)."""
    batch_size: int = 64
    """Transitions per gradient step (paper: 64)."""
    target_entropy_ratio: float = 0.98
    """Discrete: the target entropy is this fraction of the uniform policy's, log(n) (paper: 0.98).
    Box: the target entropy is minus the action dimension (the SAC paper's rule)."""
    train_every: int = 1
    """Env steps per training round (1 = a round after every env step)."""
    gradient_steps: int = 1
    """Gradient steps in one training round: the most work one ``update()`` call does."""
    max_grad_norm: float = 0.0
    """Gradient-norm clip for actor and critics; 0 (the default) disables it."""

    def __post_init__(self) -> None:
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha"):
            _in_range(name, getattr(self, name), 0.0, math.inf, lo_open=True, hi_open=True)
        for name in ("hidden", "hidden_layers", "buffer_size", "batch_size", "train_every", "gradient_steps"):
            _positive_int(name, getattr(self, name))
        _nonneg_int("warmup", self.warmup)
        _in_range("gamma", self.gamma, 0.0, 1.0, hi_open=True)
        _in_range("tau", self.tau, 0.0, 1.0, lo_open=True)
        _in_range("target_entropy_ratio", self.target_entropy_ratio, 0.0, 1.0)
        _in_range("max_grad_norm", self.max_grad_norm, 0.0, math.inf, hi_open=True)
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size ({self.batch_size}) must not exceed buffer_size ({self.buffer_size})")
        super().__post_init__()


@dataclass(frozen=True)
class PPOConfig:
    """PPO with a clipped surrogate, separate actor and critic, and GAE advantages; a softmax policy
    for discrete actions, a tanh-squashed Gaussian (state-independent spread) for boxes."""

    actor_lr: float = 3e-4
    """Actor Adam learning rate (paper: 3e-4)."""
    critic_lr: float = 3e-4
    """Critic Adam learning rate (paper: 3e-4)."""
    gamma: float = 0.99
    """Discount factor (paper: 0.99). Must be in [0, 1)."""
    clip: float = 0.2
    """Clip range of the probability ratio (paper: 0.2)."""
    epochs: int = 10
    """Passes over each rollout (paper: 10)."""
    rollout_steps: int = 2048
    """Transitions per rollout. The paper prints "100 episodes per iteration", a size that depends on
    the task's episode length; a fixed number of steps (PPO's usual 2048) bounds each update's work."""
    minibatch_size: int = 64
    """Transitions per gradient step within an epoch."""
    gae_lambda: float = 0.95
    """GAE's lambda (1 = Monte-Carlo returns, 0 = one-step TD)."""
    hidden: int = 128
    """Width of each hidden layer of actor and critic (as the paper's other backbones: 128)."""
    hidden_layers: int = 2
    """Hidden layers in actor and critic."""
    entropy_coef: float = 0.0
    """Weight of the policy's entropy bonus in the actor loss (0: none)."""
    init_log_std: float = 0.0
    """Box: the starting log standard deviation of the Gaussian before the squash."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip for actor and critic (PPO's usual 0.5); 0 disables it."""
    minibatches_per_step: int = 32
    """Minibatch steps of a rollout's update done per env step, so that the update (epochs x
    rollout_steps / minibatch_size steps) is spread over the next env steps instead of holding one
    decision (a lockstep bridge falls back after 2 s); 0 = the whole update at once. The default, one
    epoch per step, spreads the paper's update over 10 decisions, acted by the policy being updated."""

    def __post_init__(self) -> None:
        _nonneg_int("minibatches_per_step", self.minibatches_per_step)
        for name in ("actor_lr", "critic_lr"):
            _in_range(name, getattr(self, name), 0.0, math.inf, lo_open=True, hi_open=True)
        for name in ("epochs", "rollout_steps", "minibatch_size", "hidden", "hidden_layers"):
            _positive_int(name, getattr(self, name))
        _in_range("gamma", self.gamma, 0.0, 1.0, hi_open=True)
        _in_range("clip", self.clip, 0.0, 1.0, lo_open=True)
        _in_range("gae_lambda", self.gae_lambda, 0.0, 1.0)
        _in_range("entropy_coef", self.entropy_coef, 0.0, math.inf, hi_open=True)
        _in_range("init_log_std", self.init_log_std, -5.0, 2.0)
        _in_range("max_grad_norm", self.max_grad_norm, 0.0, math.inf, hi_open=True)
        if self.minibatch_size > self.rollout_steps:
            raise ValueError(
                f"minibatch_size ({self.minibatch_size}) must not exceed rollout_steps ({self.rollout_steps})"
            )


@dataclass(frozen=True)
class MBPOConfig(SACConfig):
    """MBPO: SAC (the fields above, the paper's SAC-discrete settings) trained on a mix of real rows
    and one-step rollouts of a learned ensemble model of next state, reward and termination."""

    real_ratio: float = 0.5
    """Share of real rows in each SAC batch; the rest come from the model's rollouts (paper: 0.5)."""
    rollout_batch: int = 1000
    """Real states rolled out through the model per rollout round (paper: 1000)."""
    rollout_length: int = 1
    """Model steps per rollout (paper: 1)."""
    model_alpha: float = 0.01
    """Weight of the ensemble's log-variance bounds in its loss (paper: 0.01)."""
    ensemble_size: int = 5
    """Members of the model ensemble; a rollout row uses one drawn at random."""
    model_hidden: int = 200
    """Width of the model's hidden layers (MBPO's usual 200)."""
    model_lr: float = 1e-3
    """Adam learning rate of the model."""
    model_every: int = 250
    """Env steps between model training and rollout rounds (MBPO's usual 250)."""
    model_updates: int = 100
    """Minibatch steps of model training per round."""
    model_batch: int = 256
    """Real rows per model minibatch."""
    model_pool_rounds: int = 10
    """Rollout rounds the model pool keeps (its capacity: this x rollout_batch x rollout_length)."""
    model_updates_per_step: int = 10
    """Model minibatch steps per env step while a round trains; its rollout follows the last one.
    0 = the whole round in one step, as MBPO's code does: on the SUMO task a round then held one
    decision past the lockstep bridge's 2 s fallback (84-88 fallbacks in a 20k run)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _nonneg_int("model_updates_per_step", self.model_updates_per_step)
        _in_range("real_ratio", self.real_ratio, 0.0, 1.0)
        _in_range("model_alpha", self.model_alpha, 0.0, math.inf, hi_open=True)
        _in_range("model_lr", self.model_lr, 0.0, math.inf, lo_open=True, hi_open=True)
        for name in (
            "rollout_batch", "rollout_length", "ensemble_size", "model_hidden", "model_every",
            "model_updates", "model_batch", "model_pool_rounds",
        ):  # fmt: skip
            _positive_int(name, getattr(self, name))


@dataclass(frozen=True)
class RolloutQConfig:
    """The ``rollout`` controller (``cea_ros.core.rollout_q``): its cost network and its fit."""

    hidden: int = 128
    """Width of each of the two hidden layers."""
    lr: float = 1e-3
    """Adam's learning rate."""
    weight_decay: float = 1e-5
    """Adam's weight decay."""
    epochs: int = 60
    """Passes over the training share; the weights of the epoch with the lowest validation loss are kept."""
    batch_size: int = 64
    """Rows per gradient step."""
    cost_scale: float = 100.0
    """Vehicle-seconds per unit of the regression target."""
    val_share: float = 0.2
    """Share of the states held out for validation (and the choice of epoch)."""

    def __post_init__(self) -> None:
        for name in ("hidden", "epochs", "batch_size"):
            _positive_int(name, getattr(self, name))
        if not (self.lr > 0 and self.cost_scale > 0 and self.weight_decay >= 0):
            raise ValueError("lr and cost_scale must be > 0 and weight_decay >= 0")
        if not 0 < self.val_share < 1:
            raise ValueError(f"val_share must lie in (0, 1), got {self.val_share}")


C = TypeVar("C", RainbowConfig, DDPGConfig, SACConfig, PPOConfig, MBPOConfig, RolloutQConfig)

BACKBONE_CONFIGS: dict[str, type[RainbowConfig | DDPGConfig | SACConfig | PPOConfig | MBPOConfig | RolloutQConfig]] = {
    "rdqn": RainbowConfig,
    "ddpg": DDPGConfig,
    "sac": SACConfig,
    "ppo": PPOConfig,
    "mbpo": MBPOConfig,
    "rollout": RolloutQConfig,
}
"""Backbone name (:func:`cea_ros.core.algos.parse_algo`) -> its config class: what the factory
builds it with and what a preset's overrides are checked against."""


def config_with_overrides(config: C, overrides: dict[str, Any] | None) -> C:
    """``dataclasses.replace`` that names the valid fields when a key is unknown.

    Integers are accepted for float fields (``lr=1`` means 1.0).
    """
    if not overrides:
        return config
    fields = {f.name: f for f in dataclasses.fields(config)}
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        shared = [f.name for f in dataclasses.fields(PERConfig)] if isinstance(config, PERConfig) else []
        names = [n for n in fields if n not in shared] + shared  # the algorithm's own first
        raise ValueError(f"unknown {type(config).__name__} option(s) {unknown}; valid: {', '.join(names)}")
    values = {}
    for k, v in overrides.items():
        default = getattr(config, k)
        if isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        values[k] = v
    return dataclasses.replace(config, **values)


def config_to_dict(config: RainbowConfig | DDPGConfig | SACConfig | PPOConfig) -> dict[str, Any]:
    """Plain dict of the fields (saveable with ``torch.save``, JSON-serialisable)."""
    return dataclasses.asdict(config)
