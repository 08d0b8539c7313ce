"""A Gymnasium env over the topic contract: one namespace of a bridge whose episodes begin on request.

    env = ContractEnv.with_bridge("cartpole")           # its own bridge, in this process
    env = ContractEnv("/sumo")                          # a running one: cea-bridge -p episode_start:=request
    obs, info = env.reset(seed=3)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

``reset`` sends a reset request on ``/<ns>/reset`` (with its seed) and returns the first observation
of the episode it begins; ``step`` publishes the action for (episode, step) and returns once reward
(e, t) and observation (e, t + 1) are in, paired by their ids, as the agent node pairs them. The
spaces come from the latched spec; with an action mask, ``info["action_mask"]`` says which actions
are feasible now. Everything runs on the calling thread: the env spins its own rclpy context (and
the bridge it started) inside ``reset`` and ``step``, so nothing moves between calls.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from std_msgs.msg import Float64MultiArray, String

from msgs_py import codecs
from msgs_py.codecs import Action, Observation, ResetRequest, Reward, StepId
from msgs_py.errors import REJECT_KINDS, ContractError
from msgs_py.spec import EnvSpec
from msgs_py.topics import HOT_QOS, REWARD_QOS, SPEC_READER_QOS, Topics

REQUEST = "request"
"""``spec.extra["episode_start"]`` of a bridge that takes reset requests."""


class ContractEnv(gym.Env):
    """A ``gymnasium.Env`` for one namespace of the topic contract (see the module's docstring).

    ``namespace``: the bridge's (``/cartpole``, ``/sumo``, ...); ``stream``: take only that run's
    messages (empty: the first spec heard, and its stream); ``timeout_s``: the longest wait for the
    spec, a reset's first observation or a step's reward. The bridge must begin its episodes on
    request (``-p episode_start:=request``); a bridge that begins them by itself is refused, since
    a reset could not choose the episode, nor its seed.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        namespace: str,
        stream: str = "",
        timeout_s: float = 30.0,
        _bridge: Callable[[Any], Any] | None = None,
    ) -> None:
        import rclpy

        from node_common.runtime import make_executor

        self.topics = Topics.of(namespace)
        self.timeout_s = timeout_s
        self.drops: dict[str, int] = {k: 0 for k in REJECT_KINDS}
        """Messages not taken, by kind (another run's stream, malformed, an old step)."""
        self._ctx = rclpy.Context()
        rclpy.init(context=self._ctx)
        self._closed = False
        self._bridge: Any = None
        try:
            self._node = rclpy.create_node(f"gym_env_{uuid.uuid4().hex[:8]}", context=self._ctx)
            self._executor = make_executor("events", self._ctx)  # a fifth of the single-threaded one's cost
            self._executor.add_node(self._node)
            if _bridge is not None:
                self._bridge = _bridge(self._ctx)
                self._executor.add_node(self._bridge)
            self._stream = stream
            self._spec: EnvSpec | None = None
            self._obs: dict[StepId, Observation] = {}
            self._rewards: dict[StepId, Reward] = {}
            self._node.create_subscription(String, self.topics.spec, self._on_spec, SPEC_READER_QOS)
            self._node.create_subscription(Float64MultiArray, self.topics.observation, self._on_obs, HOT_QOS)
            self._node.create_subscription(Float64MultiArray, self.topics.reward, self._on_reward, REWARD_QOS)
            self._action_pub = self._node.create_publisher(Float64MultiArray, self.topics.action, HOT_QOS)
            self._reset_pub = self._node.create_publisher(Float64MultiArray, self.topics.reset, HOT_QOS)
            self._spin_until(lambda: self._spec is not None, f"no spec on {self.topics.spec}")
            spec = self.contract_spec
            if spec.extra.get("episode_start") != REQUEST:
                raise ValueError(
                    f"the bridge on {self.topics.ns} begins its episodes by itself: start it with "
                    "-p episode_start:=request for a Gymnasium env (or use ContractEnv.with_bridge)"
                )
        except BaseException:
            self.close()
            raise
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (spec.obs_size,), np.float32)
        self.action_space: gym.spaces.Space[Any]
        if spec.action_kind == "discrete":
            self.action_space = gym.spaces.Discrete(spec.action_n)
        else:
            low, high = np.array(spec.action_low, np.float32), np.array(spec.action_high, np.float32)
            self.action_space = gym.spaces.Box(low, high, dtype=np.float32)
        self._newest: int | None = None  # the newest episode seen begin
        self._at: StepId | None = None  # the step whose action is awaited (None: no episode in progress)
        self._after: int | None = None  # the newest episode when the pending reset was sent
        self._pending: StepId | None = None  # the step whose action was sent, its reply not yet in
        self._first: tuple[np.ndarray, dict] = (np.zeros(0, np.float32), {})
        self._last_reply: tuple[np.ndarray, float, bool, bool, dict] | None = None

    @classmethod
    def with_bridge(
        cls,
        env: str,
        backend_options: dict[str, Any] | None = None,
        timeout_s: float = 30.0,
        **bridge: Any,
    ) -> ContractEnv:
        """An env with its own bridge node for ``env`` (``fake``, ``cartpole``, ``pendulum``,
        ``lunar``, ``highway``, ``sumo``), in this process, on a stream of its own. ``bridge``: more
        of the bridge's parameters (``ns``, ``episode_seeds``, ...); it never falls back or re-sends,
        since it only steps while the env waits for it, and it publishes a step's reward before the
        next observation (``overlap_metrics`` off; a running SUMO bridge with it on sends the reward
        one watchdog tick, 25 ms, later)."""
        from sim_bridge.node import BridgeNode

        stream = f"gym-{uuid.uuid4().hex[:12]}"
        params = {
            "env": env,
            **bridge,
            "episode_start": REQUEST,
            "stream": stream,
            "wait_for_agent_s": 0.0,
            "min_reward_readers": 0,
            "resend_after_s": 1e9,
            "fallback_after_s": 1e9,
            "overlap_metrics": False,  # the reward first: a step needs both, not the next action
        }

        from sim_bridge.config import BridgeConfig

        ns = BridgeConfig(**{k: v for k, v in params.items() if k in ("env", "ns")}).namespace

        def make(ctx: Any) -> Any:  # in the namespace: several in one process log apart (ns.bridge)
            return BridgeNode(config=params, backend_options=backend_options, context=ctx, namespace=ns)

        return cls(ns, stream=stream, timeout_s=timeout_s, _bridge=make)

    @property
    def episode(self) -> int | None:
        """The bridge's id of the newest episode begun (None before the first reset)."""
        return self._newest

    @property
    def contract_spec(self) -> EnvSpec:
        """The contract's spec of the namespace (``spec`` is gymnasium's registration, None here)."""
        assert self._spec is not None
        return self._spec

    # ---------------------------------------------------------------- gymnasium

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Begin an episode (the one in progress is abandoned), reset with ``seed`` (None: the
        bridge's own, its seed + episode); its first observation and info."""
        super().reset(seed=seed)  # gymnasium's own check: a non-negative int
        self._send_reset(seed)
        self._spin_until(lambda: self._reset_reply() is not None, f"no first observation on {self.topics.observation}")
        return self._first

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Publish ``action`` for the awaited step; the next observation, the reward, terminated,
        truncated and info (``fallback``: the bridge applied its own action, ``metrics``)."""
        sid = self._send_action(action)
        self._spin_until(lambda: self._step_reply() is not None, f"no reward for {sid} on {self.topics.reward}")
        assert self._last_reply is not None
        return self._last_reply

    # A request and its reply apart, so that several envs can have theirs in flight at once
    # (ContractParallelEnv): send, then spin each until every reply is in.

    def _send_reset(self, seed: int | None) -> None:
        self._spin_until(
            lambda: self._reset_pub.get_subscription_count() > 0,
            f"no bridge reads {self.topics.reset} (is it started with -p episode_start:=request?)",
        )
        self._expect_reset()
        self._reset_pub.publish(codecs.encode_reset(ResetRequest(self._after, seed), self._stream))

    def _expect_reset(self) -> None:
        """Wait for the next episode's first observation (a reset this env, or another entity of
        the same network bridge, asks for)."""
        self._after, self._at, self._pending = self._newest, None, None
        self._obs.clear()
        self._rewards.clear()

    def _reset_reply(self) -> tuple[np.ndarray, dict] | None:
        """The first observation the reset asked for, once it is in (None before)."""
        if self._at is not None:
            return self._first
        for o in self._obs.values():
            if o.step == 0 and not o.final and (self._after is None or o.episode > self._after):
                self._newest, self._at = o.episode, o.id
                self._first = (self._observe(o), self._info(o))
                break
        else:
            return None
        return self._first

    def _send_action(self, action: Any) -> StepId:
        if self._at is None:
            raise RuntimeError("no episode in progress: call reset() first (after one ends too)")
        values = self._action_values(action)
        sid = self._pending = self._at
        self._action_pub.publish(codecs.encode_action(Action(sid.episode, sid.step, values), self._stream))
        return sid

    def _step_reply(self) -> tuple[np.ndarray, float, bool, bool, dict] | None:
        """The step's outcome once its reward and next observation are in (None before)."""
        sid = self._pending
        if sid is None:
            return self._last_reply
        nxt = StepId(sid.episode, sid.step + 1)
        if sid not in self._rewards or nxt not in self._obs:
            return None
        rew, obs = self._rewards.pop(sid), self._obs.pop(nxt)
        self._obs.pop(sid, None)
        self._pending, self._at = None, None if rew.done else nxt
        info = self._info(obs)
        info.update(fallback=rew.fallback, metrics=rew.metrics)
        self._last_reply = (self._observe(obs), rew.reward, rew.terminated, rew.truncated, info)
        return self._last_reply

    def close(self) -> None:
        """Stop the bridge started here (if any) and the env's ROS context; twice is harmless."""
        if self._closed:
            return
        self._closed = True
        import rclpy

        try:
            if getattr(self, "_executor", None) is not None:
                self._executor.shutdown(timeout_sec=1.0)
            if self._bridge is not None:
                self._bridge.destroy_node()
            if getattr(self, "_node", None) is not None:
                self._node.destroy_node()
        finally:
            if self._ctx.ok():
                rclpy.shutdown(context=self._ctx)

    # ---------------------------------------------------------------- internals

    def _observe(self, obs: Observation) -> np.ndarray:
        return np.asarray(obs.values, dtype=np.float32)

    def _info(self, obs: Observation) -> dict[str, Any]:
        info: dict[str, Any] = {}  # the ids are the env's (episode, step): they differ between equal runs
        if self.contract_spec.action_mask:
            # int8, 1 = feasible: gymnasium's form (Discrete.sample(mask=...))
            info["action_mask"] = (obs.values[list(self.contract_spec.action_mask)] >= 0.5).astype(np.int8)
        return info

    def _action_values(self, action: Any) -> np.ndarray:
        if self.contract_spec.action_kind == "discrete":
            a = np.asarray(action).reshape(-1)
            if a.size != 1 or not float(a[0]).is_integer() or not 0 <= a[0] < self.contract_spec.action_n:
                raise ValueError(f"action must be an integer in [0, {self.contract_spec.action_n}), got {action!r}")
            return np.array([float(a[0])])
        values = np.asarray(action, dtype=np.float64).reshape(-1)
        low, high = np.array(self.contract_spec.action_low), np.array(self.contract_spec.action_high)
        if values.shape != low.shape or not np.all((values >= low) & (values <= high)):
            raise ValueError(
                f"action must be {low.size} values within [{low.tolist()}, {high.tolist()}], got {action!r}"
            )
        return values

    def _spin_until(self, done: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + self.timeout_s
        while not done():
            if time.monotonic() > deadline:
                raise TimeoutError(f"{what} within {self.timeout_s:g} s")
            self._executor.spin_once(timeout_sec=0.05)

    def _on_spec(self, msg: String) -> None:
        try:
            spec = codecs.decode_spec(msg)
        except ContractError as exc:
            self.drops[exc.kind] += 1
            return
        if self._spec is None and (not self._stream or spec.stream == self._stream):
            self._spec, self._stream = spec, spec.stream
        elif spec.stream != self._stream:
            self.drops["foreign"] += 1

    def _on_obs(self, msg: Float64MultiArray) -> None:
        self._keep(msg, "observation", codecs.decode_observation, self._obs)

    def _on_reward(self, msg: Float64MultiArray) -> None:
        self._keep(msg, "reward", codecs.decode_reward, self._rewards)

    def _keep(self, msg: Float64MultiArray, what: str, decode: Callable[..., Any], into: dict[StepId, Any]) -> None:
        """Decode a hot message of this run into ``into`` by its id; count what is not taken (another
        stream, malformed, a re-sent copy of a step already answered)."""
        if self._spec is None:
            return
        try:
            codecs.check_stream_tag(msg, self._stream, what)
            item = decode(msg, self._spec)
        except ContractError as exc:
            self.drops[exc.kind] += 1
            return
        if self._at is not None and item.id < self._at:
            self.drops["stale"] += 1
            return
        into[item.id] = item
