"""The agent node's logic without ROS: build the agent from the spec, answer observations, pair
transitions and learn from them (inline or on one learner thread), pack and restore checkpoints,
count. The node (``cea_ros/nodes/agent_node.py``) only decodes, calls this and publishes.
Tested without ROS in tests/unit/test_agent_session.py.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from cea_ros.core.agent import Agent, Transition
from cea_ros.core.checkpoint import CheckpointError, Envelope
from cea_ros.nodes.agent_config import AgentFactory, AgentNodeConfig, check_restorable, default_agent_factory
from cea_ros.nodes.convert import AUTO_WHY, resolve_algo, space_from_spec
from cea_ros.pairing import ObservationGate, TransitionAssembler
from msgs_py.codecs import Action, Observation, Reward
from msgs_py.errors import REJECT_KINDS, ContractError
from msgs_py.seal import RESTORE, STATE, RunSeal, SealError, is_sealed
from msgs_py.spec import EnvSpec, foreign_spec
from node_common.window import RecentWindow

Log = Callable[[str], None]
"""A logger method (the node passes its throttled rclpy logger's)."""


class AgentSession:
    """One agent's state between the topics: ``send`` publishes an action, ``warn``/``error``/
    ``info`` log (the node's logger)."""

    def __init__(
        self,
        cfg: AgentNodeConfig,
        send: Callable[[Action], None],
        warn: Log,
        error: Log,
        info: Log,
        factory: AgentFactory | None = None,
        spec_topic: str = "spec",
        restore_topic: str = "agent/restore",
        seal: RunSeal | None = None,
    ) -> None:
        self.cfg = cfg
        self.seal = seal  # the run token's: the state goes out sealed, only a sealed restore comes in
        self._send, self._warn, self._error, self._info = send, warn, error, info
        self._factory = factory
        self._spec_topic, self._restore_topic = spec_topic, restore_topic
        self.spec: EnvSpec | None = None
        self.agent: Agent | None = None
        self.algo_name = cfg.algo  # resolved ("auto" -> the CEA algo) when the spec arrives
        self._restore_bytes: bytes | None = None  # a checkpoint that came before the spec
        self.restored = False
        self.restore_error = ""
        self.refused_restore = 0  # restores refused for their seal (run token), or unexpected under one
        self.save_calls = 0
        self.actions_sent = 0
        self.answers_resent = 0
        self.transitions = 0
        self.eval_actions = 0
        self.drops: dict[str, int] = {k: 0 for k in REJECT_KINDS}
        self.drops_no_spec = 0
        self.drops_waiting_restore = 0
        self.spec_mismatch = 0
        self.learn_errors = 0
        self.last_losses: dict[str, float] = {}
        self.gate = ObservationGate(cfg.eval_every)
        self.pairing = TransitionAssembler(cfg.learn_from_fallback)
        self._answer: Action | None = None  # the last action sent (for a re-sent observation)
        self._latency_ms = RecentWindow(1000)
        self._created_at = time.monotonic()
        self._learner = ThreadPoolExecutor(1, thread_name_prefix="learner") if cfg.learn_in_background else None
        self._learning: Future[None] | None = None

    # ------------------------------------------------------------ spec and checkpoints

    def on_spec(self, spec: EnvSpec) -> bool:
        """Build the agent for the first spec (True when it was built now); a different later spec
        is counted and ignored, a repeat of the first ignored; a spec of another stream than the
        configured (or the bound) one is dropped as ``foreign``."""
        foreign = foreign_spec(spec, self.cfg.stream or (self.spec.stream if self.spec else None), self._spec_topic)
        if foreign:
            self.drop("foreign", foreign)
            return False
        if self.spec is not None:
            if spec != self.spec:
                self.spec_mismatch += 1
                self._error(
                    f"a different spec arrived on {self._spec_topic} ({spec.env}, obs {spec.obs_size}) "
                    f"while the agent is built for ({self.spec.env}, obs {self.spec.obs_size}); ignored"
                )
            return False
        factory = self._factory or default_agent_factory(self.cfg.algo, spec, self.cfg.override_dict())
        try:
            agent = factory(space_from_spec(spec), self.cfg.seed)
        except (ValueError, NotImplementedError) as exc:
            self.spec_mismatch += 1
            self._error(f"cannot build {self.cfg.algo!r} for {spec.env}: {exc}")
            return False
        self.spec, self.agent = spec, agent
        self.algo_name = resolve_algo(self.cfg.algo, spec) if self._factory is None else self.cfg.algo
        backend = getattr(getattr(agent, "augmenter", None), "nn_backend", None)
        search = f"; CEA nearest-neighbour search: {backend}" if backend else ""
        if self.cfg.algo == "auto" and self._factory is None:
            search += f"; algo auto runs {self.algo_name}: {AUTO_WHY}; --algo {self.algo_name}-cea runs CEA"
        self._info(
            f"spec received: env {spec.env}, obs {spec.obs_size}, action {spec.action_kind}; agent ready{search}"
        )
        if self._restore_bytes is not None:
            self._load(self._restore_bytes)
        return True

    def pack(self) -> bytes:
        """The agent's whole state, serialised (the learning in flight is finished first); sealed
        under the run token when there is one."""
        self.save_calls += 1
        if self.agent is None or self.spec is None:
            raise RuntimeError(f"no agent yet: waiting for {self._spec_topic}")
        self.wait_for_learning()
        node = {"actions": self.actions_sent, "transitions": self.transitions}
        data = Envelope(self.algo_name, self.spec.to_json(), self.agent.state_dict(), node).pack()
        return data if self.seal is None else self.seal.seal(STATE, data)

    def _unseal(self, data: bytes) -> bytes | None:
        """The checkpoint in a restore message, or None when its seal refuses it (counted, logged)."""
        why = ""
        if self.seal is not None:
            if not self.cfg.wait_for_restore:
                why = "not expected: under a run token the agent restores only with -p wait_for_restore:=true"
            elif self.restored or self._restore_bytes is not None:
                why = "the agent already took one (under a run token it takes one per start): a replay?"
            else:
                try:
                    return self.seal.open(RESTORE, data)
                except SealError as exc:
                    why = str(exc)
        elif is_sealed(data):
            why = "sealed with a run token: give this agent the trainer's run_token_file"
        else:
            return data
        self.refused_restore += 1
        self.restore_error = why
        self._error(f"checkpoint on {self._restore_topic} refused: {why}")
        return None

    def restore(self, data: bytes) -> None:
        """Load a checkpoint (kept until the agent exists); a refused one is logged and remembered."""
        opened = self._unseal(data)
        if opened is None:
            return
        if self.agent is None or self.spec is None:
            self._restore_bytes = opened
            return
        self._load(opened)

    def _load(self, data: bytes) -> None:
        self._restore_bytes = None
        assert self.agent is not None and self.spec is not None, "the agent is built first"
        try:
            env = Envelope.unpack(data)
            check_restorable(env, self.spec, self.algo_name)
            self.wait_for_learning()
            self.agent.load_state_dict(env.agent)
        except (CheckpointError, ContractError, KeyError, ValueError) as exc:
            self.restore_error = str(exc)
            self._error(f"checkpoint refused: {exc}")
            return
        self.actions_sent = env.node.get("actions", 0)
        self.transitions = env.node.get("transitions", 0)
        self.restored, self.restore_error = True, ""
        self._info(f"restored from a checkpoint ({len(data)} bytes, {self.transitions} transitions)")

    # ------------------------------------------------------------ messages

    def ready(self) -> bool:
        """Whether an observation would be acted on now (counted and logged when not)."""
        if self.spec is None or self.agent is None:
            self.drops_no_spec += 1
            self._warn(f"observation before the spec: waiting for {self._spec_topic}")
            return False
        if self.cfg.wait_for_restore and not self.restored:
            self.drops_waiting_restore += 1
            refused = f" (last one refused: {self.restore_error})" if self.restore_error else ""
            self._warn(f"not acting: waiting for a checkpoint on {self._restore_topic}{refused}")
            return False
        return True

    def on_observation(self, obs: Observation) -> None:
        """Answer the newest observation (send first, then learn from what it completed); answer a
        re-sent one again; drop and count older ones."""
        t0 = time.perf_counter()
        assert self.agent is not None, "call ready() first"
        newest = self.gate.latest
        kind, evaluating = self.gate.classify(obs)
        if kind == "resend":
            self.answers_resent += 1  # the bridge re-sent: our action may have been lost
            assert self._answer is not None
            self._send(self._answer)
            return
        if kind != "act":
            self.drop(kind, f"observation {obs.id} is not newer than {newest}")
            return
        if not obs.final:
            self.wait_for_learning()
            values = self.agent.act(obs.values, explore=self.cfg.explore and not evaluating)
            self.eval_actions += int(evaluating)
            self._answer = Action(obs.episode, obs.step, np.asarray(values, dtype=np.float64))
            self._send(self._answer)
            self.gate.answered = obs.id
            self.actions_sent += 1
            self._latency_ms.add((time.perf_counter() - t0) * 1e3)
        if self.cfg.learn and not evaluating:
            for tr in self.pairing.observation(obs):
                self._learn_from(tr)

    def on_reward(self, rew: Reward) -> None:
        """Pair a reward into its transition (not in evaluation episodes or without learning)."""
        if not self.cfg.learn or self.gate.is_eval_episode(rew.episode):
            return
        dropped, tr = self.pairing.reward(rew, self.gate.latest)
        if dropped:
            self.drop(dropped, f"reward {rew.id} already handled")
            return
        self._learn_from(tr)

    def drop(self, kind: str, reason: str) -> None:
        """Count a rejected message of ``kind`` (one of :data:`REJECT_KINDS`) and log why."""
        self.drops[kind] += 1
        self._warn(f"dropped ({kind}): {reason}")

    # ------------------------------------------------------------ learning

    def _learn_from(self, tr: Transition | None) -> None:
        if tr is None:
            return
        self.transitions += 1
        if self._learner is None:
            self._learn(tr)
        else:
            self.wait_for_learning()
            self._learning = self._learner.submit(self._learn, tr)

    def _learn(self, tr: Transition) -> None:
        assert self.agent is not None
        self.agent.observe(tr)
        losses = self.agent.update()
        if losses:
            self.last_losses = losses

    def wait_for_learning(self) -> None:
        """Block until the learning submitted so far is done (errors are logged and counted)."""
        fut, self._learning = self._learning, None
        if fut is None:
            return
        try:
            fut.result()
        except Exception as exc:  # a learning failure must not take the acting path down
            self.learn_errors += 1
            self._error(f"learning step failed: {exc!r}")

    def close(self) -> None:
        """Finish the learning in flight and stop the learner thread."""
        self.wait_for_learning()
        if self._learner is not None:
            self._learner.shutdown(wait=True)

    # ------------------------------------------------------------ stats

    def latency_ms(self, q: float) -> float:
        """Quantile ``q`` of the recent observation -> action latencies (ms); NaN if none."""
        return self._latency_ms.quantile(q)

    def state(self) -> str:
        """What the agent is doing, in words (the stats' ``state``)."""
        if self.spec is None:
            return f"waiting for {self._spec_topic} ({time.monotonic() - self._created_at:.0f} s)"
        if self.cfg.wait_for_restore and not self.restored:
            refused = f" (refused: {self.restore_error})" if self.restore_error else ""
            return f"waiting for {self._restore_topic}{refused}"
        return "running"

    def stats(self) -> dict[str, float | int | str]:
        """Current counters (the agent's part of the stats topic)."""
        d: dict[str, float | int | str] = {
            "state": self.state(),
            "stream": self.spec.stream if self.spec else "",
            "algo": self.algo_name,
            "actions": self.actions_sent,
            "answers_resent": self.answers_resent,
            "transitions": self.transitions,
            "skipped_fallback": self.pairing.skipped_fallback,
            "learn_errors": self.learn_errors,
            "eval_actions": self.eval_actions,
            "dropped_no_spec": self.drops_no_spec,
            "dropped_waiting_restore": self.drops_waiting_restore,
            "restored": int(self.restored),
            "refused_restore": self.refused_restore,
            "save_calls": self.save_calls,
            "spec_mismatch": self.spec_mismatch,
            "act_latency_ms_p50": round(self.latency_ms(0.5), 4),
            "act_latency_ms_p99": round(self.latency_ms(0.99), 4),
        }
        d.update({f"dropped_{k}": v for k, v in self.drops.items()})
        d.update({f"loss_{k}": v for k, v in self.last_losses.items()})
        return d
