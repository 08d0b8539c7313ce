"""CTP augmentation: counterfactual transitions matched to the closest real transition pair.

A round draws real transitions not yet used for augmentation, builds every counterfactual
``(s, â)`` (untaken discrete actions, or maximum-entropy continuous samples), predicts
``ŝ' = s + d̂`` with the STA, finds for each ``ŝ'`` the nearest real next state in the buffer
(L2 or L1; counterfactual rows are never matched), keeps the closest ``threshold_ratio`` of the
pairs, copies reward and done from the matched real transition and stores ``(s, â, r*, ŝ')``
flagged counterfactual. The search is :mod:`cea_ros.core.nn_search`.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from cea_ros.core.agent import Transition
from cea_ros.core.buffers.base import ReplayBuffer
from cea_ros.core.cea_config import CEAConfig, cea_config_from_overrides, config_to_dict
from cea_ros.core.counterfactual import discrete_counterfactuals, max_entropy_actions
from cea_ros.core.nn_search import TargetCache, nearest_real, resolve_backend
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.sta import ActionDeterminedMap, StateTransitionAutoencoder

DIAGNOSTIC_KEYS = (
    "aug_ms",
    "n_cf_added",
    "n_sources",
    "n_queries",
    "sta_loss",
    "sta_pretrained",
    "nan_rejected",
    "cf_fraction",
    "infeasible_dropped",
    "self_match_kept",
    "self_match_excluded",
)
"""Keys of the dict returned by :meth:`CounterfactualAugmenter.on_env_step` (always all of them)."""
STA_CHUNK = 4096
"""Rows per STA sampling call inside a round."""


def self_matches(buffer: ReplayBuffer, sources: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Which pairs are trivial: the target is the source's own row, or its next state equals the
    source state (the source's predecessor, or a state that did not change). ``targets`` < 0: no."""
    ok = targets >= 0
    t = np.where(ok, targets, 0)
    same = (buffer.next_obs[t] == buffer.obs[sources]).all(1)
    return ok & ((t == sources) | same)


def _row_keys(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    return a.view(np.dtype((np.void, a.dtype.itemsize * a.shape[1]))).reshape(-1)


def trivial_targets(buffer: ReplayBuffer, sources: np.ndarray) -> np.ndarray:
    """``(size,)`` bool: the rows a round on ``sources`` may not match with ``exclude_self_match``:
    the sources themselves and every row whose next state equals a source state."""
    n = len(buffer)
    out = np.isin(_row_keys(buffer.next_obs[:n]), _row_keys(buffer.obs[sources]))
    out[sources] = True
    return out


def _finite_rows(*arrays: np.ndarray) -> np.ndarray:
    ok = np.ones(len(arrays[0]), dtype=bool)
    for a in arrays:
        ok &= np.isfinite(a).all(axis=tuple(range(1, a.ndim))) if a.ndim > 1 else np.isfinite(a)
    return ok


class CounterfactualAugmenter:
    """Adds counterfactual transitions to a :class:`ReplayBuffer` it wraps (it does not fork it).

    Call :meth:`on_env_step` once per real environment step, after the real transition was
    stored in the buffer: it pre-trains the STA on the first ``pretrain_transitions`` real
    transitions (unless a pre-trained STA was loaded with :meth:`load_sta`; at most
    ``pretrain_updates_per_step`` gradient steps per call, so acting is never held up long), fine-tunes it online
    when configured, and runs an augmentation round (:meth:`augment`) every ``interval_steps``
    steps until the buffer is full (or on, with ``augment_when_full``).
    """

    def __init__(
        self,
        space: SpaceSpec,
        buffer: ReplayBuffer,
        sta: StateTransitionAutoencoder,
        config: CEAConfig,
        generator: torch.Generator,
    ) -> None:
        if buffer.obs_size != space.obs_size:
            raise ValueError(f"buffer obs_size {buffer.obs_size} != spec obs_size {space.obs_size}")
        if buffer.action_size != space.action_size:
            raise ValueError(
                f"buffer action_size {buffer.action_size} != spec action dimension {space.action_size}; "
                "build the buffer with action_size=space.action_size"
            )
        if config.sta.set_action_determined and not space.discrete:
            raise ValueError("sta.set_action_determined needs a discrete action space; turn it off for box actions")
        self.space = space
        self.buffer = buffer
        self.sta = sta
        self.config = config
        self.generator = generator
        self.ad_map: ActionDeterminedMap | None = None
        if config.sta.set_action_determined and space.action_determined:
            self.ad_map = ActionDeterminedMap(space.action_determined, space.action_n)
        self.steps = 0
        self.real_seen = 0
        self.sta_ready = config.pretrain_transitions == 0
        self.rounds = 0
        self.cf_added_total = 0
        self.nan_rejected = 0
        self.infeasible_dropped = 0
        """Counterfactual actions not built because the source state marks them infeasible."""
        self.self_match_kept = 0
        """Kept pairs matched to their source's next state or to the source state itself."""
        self.reward_model_r2 = math.nan
        """R² of the last ``cf_reward="linear"`` fit on its rows."""
        self.self_match_excluded = 0
        """Real rows not matched in a round because ``exclude_self_match`` made them trivial there."""
        self.episodes = 0
        """Episodes finished (counted for ``interval_episodes``)."""
        self.empty_used_upto = 0
        """``expand_empty_slots``: the unfilled slots below this one were sources of a round already."""
        self._pretrain_rows: np.ndarray | None = None
        """Rows of the pre-training in progress (spread over steps); None when none is."""
        self._pretrain_left = 0
        self.last_sta_loss = 0.0
        self.nn_backend = resolve_backend(config.nn_backend, config.distance)
        self.target_cache = (
            TargetCache(space.obs_size, config.nn_cache_mb << 20, self.nn_backend)
            if config.distance == "l2" and config.nn_cache_mb
            else None
        )
        self._low = torch.as_tensor(space.action_low, dtype=torch.float32)
        self._high = torch.as_tensor(space.action_high, dtype=torch.float32)

    # --- the per-step entry point -------------------------------------------------------------
    def on_env_step(self, transition: Transition) -> dict[str, float]:
        """Account for one real step; train the STA / augment when due. Returns diagnostics."""
        self.steps += 1
        out = dict.fromkeys(DIAGNOSTIC_KEYS, 0.0)
        arrays = tuple(
            np.asarray(x, dtype=np.float64)
            for x in (transition.obs, transition.action, transition.next_obs, [transition.reward])
        )
        if all(np.isfinite(a).all() for a in arrays):
            self.real_seen += 1
            if self.ad_map is not None and self.sta_ready:  # before pre-training it learns from the buffer
                self.ad_map.update(torch.from_numpy(arrays[1]), torch.from_numpy(arrays[2])[None])
        else:
            self.nan_rejected += 1  # the buffer row is skipped by every round and by STA training
        if not self.sta_ready and (
            self._pretrain_rows is not None or self.real_seen >= self.config.pretrain_transitions
        ):
            if self._pretrain_rows is None and len(self._real_finite()):  # else nothing stored yet: next step
                self._begin_pretraining()
            if self._pretrain_rows is not None:
                out["sta_loss"] = self._pretrain_slice()
                out["sta_pretrained"] = float(self.sta_ready)
        elif self.sta_ready and self.config.finetune_every and self.steps % self.config.finetune_every == 0:
            out["sta_loss"] = self.finetune()
        c = self.config
        if c.interval_episodes:
            ended = bool(transition.terminated or transition.truncated)
            self.episodes += ended
            due = ended and (self.episodes - 1) % c.interval_episodes == 0  # after episode 0, N, 2N, ...
        else:
            due = self.steps % c.interval_steps == 0
        if self.sta_ready and due and (c.augment_when_full or not self.buffer.full):
            out.update(self.augment())
        out["sta_loss"] = out["sta_loss"] or self.last_sta_loss
        out["nan_rejected"] = float(self.nan_rejected)
        out["infeasible_dropped"] = float(self.infeasible_dropped)
        out["self_match_kept"] = float(self.self_match_kept)
        out["self_match_excluded"] = float(self.self_match_excluded)
        out["cf_fraction"] = self.buffer.n_cf / max(1, len(self.buffer))
        return out

    # --- STA training ---------------------------------------------------------------------------
    def _real_finite(self) -> np.ndarray:
        b = self.buffer
        idx = b.real_indices()
        return idx[_finite_rows(b.obs[idx], b.action[idx], b.next_obs[idx], b.reward[idx])]

    def _begin_pretraining(self) -> None:
        """Fix the pre-training rows (every real, finite row now) and the standardisation."""
        idx = self._real_finite()
        b = self.buffer
        self.sta.fit_standardization(torch.from_numpy(b.obs[idx]), torch.from_numpy(b.next_obs[idx]))
        self._pretrain_rows = idx
        self._pretrain_left = self.config.pretrain_updates

    def _pretrain_slice(self) -> float:
        """The next ``pretrain_updates_per_step`` pre-training steps; the last one makes the STA ready."""
        assert self._pretrain_rows is not None
        b, idx, c = self.buffer, self._pretrain_rows, self.config
        todo = (
            self._pretrain_left
            if c.pretrain_updates_per_step == 0
            else min(self._pretrain_left, c.pretrain_updates_per_step)
        )
        bs = min(c.sta.batch_size, len(idx))
        for _ in range(todo):
            rows = idx[torch.randint(0, len(idx), (bs,), generator=self.generator).numpy()]
            self.last_sta_loss = self.sta.train_step(
                torch.from_numpy(b.obs[rows]),
                torch.from_numpy(b.action[rows]),
                torch.from_numpy(b.next_obs[rows]),
                self.generator,
            )["sta_loss"]
        self._pretrain_left -= todo
        if self._pretrain_left == 0:
            if self.ad_map is not None:
                self.ad_map.update(torch.from_numpy(b.action[idx, 0]), torch.from_numpy(b.next_obs[idx]))
            self.sta_ready = True
            self._pretrain_rows = None
        return self.last_sta_loss

    def pretrain_from_buffer(self) -> float:
        """Pre-train the STA (and learn the action-determined map) on every real, finite transition
        in the buffer; returns the final loss."""
        idx = self._real_finite()
        if len(idx) == 0:
            raise ValueError("no finite real transition in the buffer to pre-train the STA on")
        b = self.buffer
        stats = self.sta.fit(
            torch.from_numpy(b.obs[idx]),
            torch.from_numpy(b.action[idx]),
            torch.from_numpy(b.next_obs[idx]),
            self.config.pretrain_updates,
            self.generator,
        )
        if self.ad_map is not None:
            self.ad_map.update(torch.from_numpy(b.action[idx, 0]), torch.from_numpy(b.next_obs[idx]))
        self.sta_ready = True
        self.last_sta_loss = stats["sta_loss"]
        return self.last_sta_loss

    def finetune(self) -> float:
        """``finetune_updates`` STA steps on minibatches of real, finite buffer rows."""
        b = self.buffer
        bs = self.config.sta.batch_size
        loss = self.last_sta_loss
        for _ in range(self.config.finetune_updates):
            cand = torch.randint(0, len(b), (4 * bs,), generator=self.generator).numpy()
            cand = cand[~b.is_cf[cand]]
            cand = cand[_finite_rows(b.obs[cand], b.action[cand], b.next_obs[cand], b.reward[cand])][:bs]
            if len(cand) == 0:
                break
            loss = self.sta.train_step(
                torch.from_numpy(b.obs[cand]),
                torch.from_numpy(b.action[cand]),
                torch.from_numpy(b.next_obs[cand]),
                self.generator,
            )["sta_loss"]
        self.last_sta_loss = loss
        return loss

    def load_sta(self, state_dict: dict[str, Any]) -> None:
        """Use a pre-trained STA (a ``to_payload`` dict or a bare module state dict); skips pre-training."""
        self.sta.load_payload(state_dict)
        self.sta_ready = True

    # --- one augmentation round -------------------------------------------------------------------
    def counterfactual_actions(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(rows, cf_actions)`` for source actions ``(k, action_size)``: source row of each query
        and its counterfactual action ``(Q, action_size)``."""
        if self.space.discrete:
            rows, cf = discrete_counterfactuals(actions[:, 0].round().long(), self.space.action_n)
            return rows, cf.to(torch.float32)[:, None]
        c = self.config
        new = max_entropy_actions(
            actions,
            self._low,
            self._high,
            c.n_new_actions,
            self.generator,
            bandwidth=c.bandwidth,
            steps=c.entropy_steps,
            lr=c.entropy_lr,
            estimator=c.entropy_estimator,
            grid_points=c.grid_points,
            mc_points=c.mc_points,
            normalize=c.entropy_normalize,
            init=c.entropy_init,
        )
        k = actions.shape[0]
        rows = torch.arange(k).repeat_interleave(c.n_new_actions)
        return rows, new.reshape(k * c.n_new_actions, self.space.action_size)

    def predict_next(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``ŝ' = s + d̂`` for ``(Q, O)`` states and ``(Q, action_size)`` actions: an STA sample,
        then the action-determined components set by rule when configured."""
        nxt = torch.empty_like(obs)
        for i in range(0, len(obs), STA_CHUNK):  # chunks keep the MLP's activations in cache
            nxt[i : i + STA_CHUNK] = obs[i : i + STA_CHUNK] + self.sta.sample(
                obs[i : i + STA_CHUNK], actions[i : i + STA_CHUNK], self.generator
            )
        if self.ad_map is not None:
            self.ad_map.apply(nxt, actions)
        return nxt

    def reward_model(self, max_rows: int = 8192) -> np.ndarray | None:
        """Least-squares ``reward ~ [s', 1]`` over (at most ``max_rows``, drawn at random, of) the
        buffer's real, finite rows: ``(obs_size + 1,)`` coefficients, or None with too few rows.
        Also sets :attr:`reward_model_r2` (on those rows)."""
        idx = self._real_finite()
        if len(idx) <= self.space.obs_size:
            return None
        if len(idx) > max_rows:
            idx = idx[torch.randperm(len(idx), generator=self.generator)[:max_rows].numpy()]
        b = self.buffer
        x = np.hstack([b.next_obs[idx].astype(np.float64), np.ones((len(idx), 1))])
        y = b.reward[idx].astype(np.float64)
        coef = np.linalg.lstsq(x, y, rcond=None)[0]
        var = float(np.var(y))
        self.reward_model_r2 = 1.0 - float(np.mean((y - x @ coef) ** 2)) / var if var > 0 else 1.0
        return coef

    def _budget(self, n_queries: int, n_sources: int) -> int:
        """How many pairs this round may keep: the ratio, the free slots (with ``augment_when_full``:
        the slots that are not the round's sources), the counterfactual cap."""
        b, c = self.buffer, self.config
        ratio = c.threshold_ratio * ((1.0 - b.n_real / b.capacity) if c.anneal else 1.0)
        k = int(math.floor(ratio * n_queries + 1e-9))
        k = min(k, b.capacity - n_sources) if c.augment_when_full else min(k, b.capacity - len(b))
        if c.max_cf_fraction < 1.0:
            allowed = (c.max_cf_fraction * len(b) - b.n_cf) / (1.0 - c.max_cf_fraction)
            k = min(k, int(math.floor(allowed + 1e-9)))
        return max(k, 0)

    def augment(self, sources: np.ndarray | None = None) -> dict[str, float]:
        """Run one round on ``sources`` (default: every real row not yet used; at most
        ``rows_per_round`` / ``max_rows_per_round``, drawn at random). Returns ``aug_ms``,
        ``n_cf_added``, ``n_sources``, ``n_queries``."""
        t0 = time.perf_counter()
        b, c = self.buffer, self.config
        res = {"aug_ms": 0.0, "n_cf_added": 0.0, "n_sources": 0.0, "n_queries": 0.0}
        if b.full and not c.augment_when_full:
            return res
        if sources is None:
            src = self._empty_slot_sources() if c.expand_empty_slots else b.unused_real_indices()
        else:
            src = np.unique(np.asarray(sources, dtype=np.int64))
            if len(src) and (src.min() < 0 or src.max() >= len(b) or b.is_cf[src].any()):
                raise ValueError("augment sources must be filled, real rows of the buffer")
        ok = _finite_rows(b.obs[src], b.action[src], b.next_obs[src], b.reward[src])
        b.used_for_aug[src[~ok]] = True  # never a source: rows with NaN/inf
        src = src[ok]
        limit = min(c.rows_per_round or c.max_rows_per_round, c.max_rows_per_round)
        if len(src) > limit:
            pick = torch.randperm(len(src), generator=self.generator)[:limit].numpy()
            src = np.sort(src[pick])
        per_row = (self.space.action_n - 1) if self.space.discrete else c.n_new_actions
        keep = self._budget(len(src) * per_row, len(src))
        if len(src) == 0 or keep == 0:
            return res  # sources stay unused for a later round
        obs = torch.from_numpy(b.obs[src])
        rows, cf_act = self.counterfactual_actions(torch.from_numpy(b.action[src]))
        q_obs = obs[rows]
        cf_next = self.predict_next(q_obs, cf_act)
        finite = np.isfinite(cf_next.numpy()).all(1)  # numpy: ~10x faster than torch here
        if self.space.discrete and self.space.action_mask:  # an action the state refuses never ran
            feasible = self.space.feasible(b.obs[src])[rows.numpy(), cf_act[:, 0].long().numpy()]
            self.infeasible_dropped += int((~feasible).sum())
            finite &= feasible
        qrows = torch.from_numpy(np.flatnonzero(finite))
        n = len(b)
        queries = cf_next[qrows]
        if c.expand_empty_slots:  # the authors' targets: the first size - 1 non-counterfactual slots
            targets = self._empty_slot_targets()
            valid = np.zeros(int(targets[-1]) + 1 if len(targets) else 0, dtype=bool)
            valid[targets] = True
            m = nearest_real(
                queries, b.next_obs[: len(valid)], valid, c.distance, keep, c.nn_block_elems, backend=self.nn_backend
            )
        elif c.exclude_self_match:  # one search without the round's trivial targets (not cached)
            valid = ~b.is_cf[:n] & ~trivial_targets(b, src)
            self.self_match_excluded += int((~b.is_cf[:n]).sum() - valid.sum())
            m = nearest_real(
                queries, b.next_obs[:n], valid, c.distance, keep, c.nn_block_elems, backend=self.nn_backend
            )
        else:
            if self.target_cache is not None and len(queries):
                self.target_cache.update(b, queries.mean(0))
            m = nearest_real(
                queries,
                b.next_obs[:n],
                ~b.is_cf[:n],
                c.distance,
                keep,
                c.nn_block_elems,
                prepared=self.target_cache,
                backend=self.nn_backend,
            )
        q_src = src[rows.numpy()[qrows.numpy()[m.query.numpy()]]]
        self.self_match_kept += int(self_matches(b, q_src, m.target.numpy()).sum())
        kept = qrows[m.query].numpy()
        tgt = m.target.numpy()
        b.used_for_aug[src] = True  # an empty slot's flag lasts until a row is written there
        if c.expand_empty_slots and len(src):
            self.empty_used_upto = max(self.empty_used_upto, int(src.max()) + 1)
        if len(kept):
            reward = b.reward[q_src if c.cf_reward == "source" else tgt].copy()
            if c.cf_reward == "linear":
                coef = self.reward_model()
                if coef is not None:
                    nxt = cf_next.numpy()[kept].astype(np.float64)
                    reward = (nxt @ coef[:-1] + coef[-1]).astype(np.float32)
            done = np.zeros(len(kept), dtype=np.float32) if c.cf_done == "zero" else b.done[tgt].copy()
            actions = cf_act.numpy()[kept]
            if c.cf_action_index and not self.space.discrete:  # the authors' argmax(dim=1), as they store it
                actions = np.repeat(actions.argmax(1)[:, None], actions.shape[1], 1).astype(np.float32)
            b.add_batch(q_obs.numpy()[kept], actions, reward, cf_next.numpy()[kept], done, is_cf=True)
        self.rounds += 1
        self.cf_added_total += len(kept)
        res.update(
            aug_ms=(time.perf_counter() - t0) * 1e3,
            n_cf_added=float(len(kept)),
            n_sources=float(len(src)),
            n_queries=float(len(rows)),
        )
        return res

    def _empty_slot_sources(self) -> np.ndarray:
        """``expand_empty_slots``: the first ``size - 1`` slots of the whole capacity that are not
        counterfactual and not yet used, unfilled (all-zero) slots included, as the authors' buffer
        takes them. The empty slots used before are ``[size, empty_used_upto)``."""
        b = self.buffer
        free = ~b.is_cf & ~b.used_for_aug
        free[len(b) : self.empty_used_upto] = False
        return np.flatnonzero(free)[: max(len(b) - 1, 0)]

    def _empty_slot_targets(self) -> np.ndarray:
        """``expand_empty_slots``: the match targets, the first ``size - 1`` non-counterfactual slots
        of the whole capacity (unfilled ones included)."""
        b = self.buffer
        return np.flatnonzero(~b.is_cf)[: max(len(b) - 1, 0)]

    # --- persistence ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """STA weights and optimiser, RNG, counters, learned action map (tensors/numbers/strings)."""
        return {
            "config": config_to_dict(self.config),
            "sta": self.sta.to_payload(),
            "sta_optimizer": self.sta.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "steps": self.steps,
            "real_seen": self.real_seen,
            "sta_ready": self.sta_ready,
            "rounds": self.rounds,
            "cf_added_total": self.cf_added_total,
            "nan_rejected": self.nan_rejected,
            "infeasible_dropped": self.infeasible_dropped,
            "self_match_kept": self.self_match_kept,
            "self_match_excluded": self.self_match_excluded,
            "empty_used_upto": self.empty_used_upto,
            "episodes": self.episodes,
            "pretrain_rows": None if self._pretrain_rows is None else torch.from_numpy(self._pretrain_rows.copy()),
            "pretrain_left": self._pretrain_left,
            "last_sta_loss": self.last_sta_loss,
            "ad_map": None if self.ad_map is None else self.ad_map.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict` (the buffer is restored separately, by its owner)."""
        self.sta.load_payload(state["sta"])
        self.sta.optimizer.load_state_dict(state["sta_optimizer"])
        self.generator.set_state(state["generator"])
        self.steps = int(state["steps"])
        self.real_seen = int(state["real_seen"])
        self.sta_ready = bool(state["sta_ready"])
        self.rounds = int(state["rounds"])
        self.cf_added_total = int(state["cf_added_total"])
        self.nan_rejected = int(state["nan_rejected"])
        self.infeasible_dropped = int(state.get("infeasible_dropped", 0))
        self.self_match_kept = int(state.get("self_match_kept", 0))
        self.self_match_excluded = int(state.get("self_match_excluded", 0))
        self.empty_used_upto = int(state.get("empty_used_upto", 0))
        self.episodes = int(state.get("episodes", 0))
        rows = state.get("pretrain_rows")
        self._pretrain_rows = None if rows is None else np.asarray(rows, dtype=np.int64)
        self._pretrain_left = int(state.get("pretrain_left", 0))
        self.last_sta_loss = float(state["last_sta_loss"])
        if self.ad_map is not None and state.get("ad_map") is not None:
            self.ad_map.load_state_dict(state["ad_map"])


def build_augmenter(
    space: SpaceSpec, buffer: ReplayBuffer, seed: int, overrides: dict[str, Any] | None = None
) -> CounterfactualAugmenter:
    """A :class:`CounterfactualAugmenter` with a fresh STA, configured by ``overrides``.

    ``overrides``: :class:`CEAConfig` field names (``"sta"``: a dict of STA options). The STA's
    weights and every random draw of the augmenter come from one ``torch.Generator`` seeded with
    ``seed``.
    """
    config = cea_config_from_overrides(overrides)
    gen = torch.Generator().manual_seed(int(seed))
    sta = StateTransitionAutoencoder(space, config.sta, gen)
    augmenter = CounterfactualAugmenter(space, buffer, sta, config, gen)
    if config.sta_file:
        augmenter.load_sta(read_sta_file(config.sta_file))
    return augmenter


def read_sta_file(path: str) -> dict[str, Any]:
    """The payload of a pre-trained STA file (``torch.load(weights_only=True)``); ValueError naming
    the file and the fix when it is missing or is not one."""
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise ValueError(f"sta_file {path!r} does not exist; write one with cea-train-sta") from None
    except Exception as exc:  # a truncated file, another format, a pickle that needs code
        raise ValueError(
            f"sta_file {path!r} is not a readable STA file ({type(exc).__name__}: {exc}); write one with cea-train-sta"
        ) from None
    if not isinstance(payload, dict) or "weights" not in payload:
        raise ValueError(f"sta_file {path!r} holds no STA weights; write one with cea-train-sta")
    return payload
