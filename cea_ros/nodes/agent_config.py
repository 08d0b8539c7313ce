"""The agent node's parameters, its algorithm names and the factory that builds its agent."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cea_ros.core.agent import Agent
from cea_ros.core.algos import uses_torch_adam
from cea_ros.core.checkpoint import CheckpointError, Envelope
from cea_ros.core.spaces import SpaceSpec
from cea_ros.nodes.convert import resolve_algo, space_from_spec, spec_overrides
from msgs_py.spec import EnvSpec, check_stream

AgentFactory = Callable[[SpaceSpec, int], Agent]
"""(space, seed) -> agent. The node calls it once, when the spec arrives."""

STAND_IN_ALGOS = ("random",)
"""Agents available without the learning core: the random stand-in (tests, foundation)."""


def imports_torch_ahead(algo: str) -> bool:
    """Whether the agent node imports ``torch._dynamo`` on a thread while the bridge starts: for
    ``auto`` (a CEA algo) and the algos with torch's own Adam (:func:`uses_torch_adam`); never for
    the stand-ins, nor for the learners with FlatAdam alone, which never import it."""
    return algo == "auto" or (algo not in STAND_IN_ALGOS and uses_torch_adam(algo))


@dataclass(frozen=True)
class AgentNodeConfig:
    """Parameters of the agent node (each is a ROS parameter of the same name)."""

    ns: str = ""
    """Namespace of the entity's topics (the bridge's namespace); required."""
    algo: str = "auto"
    """Which agent to build from the spec: ``auto`` (rdqn for discrete actions, ddpg for box
    actions: CEA's backbones, see convert.AUTO_ALGO), an algo of cea_ros.core.factory.ALGOS, or
    ``random`` (the stand-in, for tests)."""
    overrides: str = ""
    """JSON object of config overrides for the algorithm (e.g. '{"lr": 0.0005, "cea": {...}}')."""
    seed: int = 0
    """Seed of the agent's RNGs."""
    explore: bool = True
    """Act with exploration (training); False for evaluation / deployment."""
    learn: bool = True
    """Record transitions and run the agent's updates."""
    learn_from_fallback: bool = True
    """Learn from steps where the bridge applied its fallback (the executed action is used)."""
    learn_in_background: bool = False
    """Run observe + update on the node's learner thread (its own "callback group") instead of
    right after publishing the action. Either way the order is fixed: act(t), then learn from
    transition t-1, then act(t+1). Off by default: on 2 cores the thread's GIL hand-offs made
    acting slower (SUMO act latency p99 22.7 ms threaded vs 1.6 ms inline, Pendulum stack/direct
    1.55 vs 0.96; benchmarks/bench_stack.py)."""
    stats_period_s: float = 1.0
    """Period of the stats topic (wall clock)."""
    eval_every: int = 0
    """After every N training steps the next episode is a greedy evaluation episode (no
    exploration, no learning); the trainer, given the same N, logs it apart. 0 = never."""
    torch_threads: int = 1
    """torch intra-op threads of the agent's process (0 = torch's default, one per core). One is
    faster for these small networks and leaves the other core to the simulator."""
    exclusive_roles: bool = False
    """Stop, and exit 1, when a second publisher appears on a topic this node takes a role's messages
    from (deployments); False: log it once, naming both, and show it on the stats."""
    wait_for_restore: bool = False
    """Do not act until a checkpoint arrived on agent/restore (resume, deployment)."""
    stream: str = ""
    """The run's stream id: take only the spec of this stream (and then only its tagged messages);
    empty = the stream of the first spec that arrives."""
    run_token_file: str = ""
    """A file (mode 600) holding the run token shared with the trainer: the state on agent/state is
    then sealed, and only a checkpoint sealed with the same token, and only one (with
    wait_for_restore), is restored; others are refused and counted. Empty: nothing sealed."""

    def __post_init__(self) -> None:
        check_stream(self.stream)
        if not self.ns:
            raise ValueError("ns is empty: set -p ns:=<namespace of the bridge> (e.g. fake, ego, a signal id)")
        if not self.stats_period_s > 0:
            raise ValueError(f"stats_period_s must be > 0, got {self.stats_period_s}")
        if self.eval_every < 0:
            raise ValueError(f"eval_every must be >= 0 (0 = no evaluation), got {self.eval_every}")
        if self.torch_threads < 0:
            raise ValueError(f"torch_threads must be >= 0 (0 = torch's default), got {self.torch_threads}")
        check_algo(self.algo)
        from cea_ros.core.algos import OFFLINE_ALGOS

        if self.algo in OFFLINE_ALGOS and (self.learn or not self.wait_for_restore):
            raise ValueError(
                f"algo {self.algo} learns offline (cea-train-rollout): run it with -p learn:=false "
                "-p wait_for_restore:=true and send it its checkpoint (run_stack.py --live --checkpoint F does)"
            )
        try:
            parsed = json.loads(self.overrides) if self.overrides else {}
        except json.JSONDecodeError as exc:
            raise ValueError(f"overrides is not valid JSON ({exc}); give a JSON object") from None
        if not isinstance(parsed, dict):
            raise ValueError("overrides must be a JSON object, e.g. '{\"lr\": 0.0005}'")

    def override_dict(self) -> dict[str, Any]:
        """The parsed ``overrides``."""
        return json.loads(self.overrides) if self.overrides else {}


def check_algo(algo: str) -> None:
    """ValueError listing the valid names unless ``algo`` is one."""
    from cea_ros.core.algos import ALGOS

    valid = ("auto",) + STAND_IN_ALGOS + tuple(ALGOS)
    if algo not in valid:
        raise ValueError(f"algo {algo!r} is not valid; choose one of: {', '.join(valid)}")


def default_agent_factory(algo: str, spec: EnvSpec, overrides: dict[str, Any] | None = None) -> AgentFactory:
    """Factory for ``algo`` on this spec: the random stand-in, or an algorithm of the learning core
    (``auto`` resolved by action kind; the spec's own overrides, then ``overrides``, applied)."""
    check_algo(algo)
    if algo == "random":
        from cea_ros.core.random_agent import RandomAgent

        return lambda space, seed: RandomAgent(space, seed)
    from cea_ros.core.factory import build_agent

    name = resolve_algo(algo, spec)
    opts = {**spec_overrides(name, spec), **(overrides or {})}
    return lambda space, seed: build_agent(name, space, seed, opts)


def detector_mismatch(theirs: EnvSpec, spec: EnvSpec) -> str:
    """Why a SUMO controller trained on ``theirs`` would misread ``spec``'s observation although the
    labels match: its detectors covered another number of upstream lanes (a checkpoint from before
    ``--detection``, or another ``--detection``). Empty when they agree."""
    had, has = int(theirs.extra.get("upstream_lanes", 0)), int(spec.extra.get("upstream_lanes", 0))
    if had == has:
        return ""
    was = theirs.extra.get("detection", "lane")
    return (
        f"it was trained with {had} upstream lane(s) in its detectors (detection {was}) and the bridge has "
        f"{has} (detection {spec.extra.get('detection', 'lane')}); pass --detection {was}"
    )


def check_restorable(envelope: Envelope, spec: EnvSpec, algo: str) -> None:
    """CheckpointError naming both sides unless the checkpoint is of ``algo`` on this spec's spaces
    (and, for SUMO, the same detectors)."""
    theirs = EnvSpec.from_json(envelope.spec_json)
    if space_from_spec(theirs) != space_from_spec(spec):
        raise CheckpointError(
            f"the checkpoint is for {theirs.env} (obs {theirs.obs_size}, action {theirs.action_kind} "
            f"{theirs.action_n or theirs.action_size}) but the bridge speaks {spec.env} "
            f"(obs {spec.obs_size}, action {spec.action_kind} {spec.action_n or spec.action_size})"
        )
    why = detector_mismatch(theirs, spec)
    if why:
        raise CheckpointError(f"the checkpoint does not fit this bridge: {why}")
    if envelope.algo != algo:
        raise CheckpointError(f"the checkpoint is of algo {envelope.algo!r}, this agent runs {algo!r}")


def shared_agent_factories(
    algo: str, specs: dict[str, EnvSpec], overrides: dict[str, Any] | None = None, seed: int = 0
) -> dict[str, AgentFactory]:
    """One learner of ``algo`` shared by the entities of ``specs`` (by namespace), as each
    entity's agent factory (``cea_ros.core.shared``): its C51 support from the first spec's value
    range. ValueError for the random stand-in, a box task, or a space that is not its entity's."""
    from cea_ros.core.factory import build_agent
    from cea_ros.core.shared import SharedLearner, padded_space

    check_algo(algo)
    if algo == "random" or not specs:
        raise ValueError("a shared learner is a learning algorithm over one or more entities; got " + algo)
    first = next(iter(specs.values()))
    name = resolve_algo(algo, first)
    spaces = {ns: space_from_spec(s) for ns, s in specs.items()}
    agent = build_agent(name, padded_space(spaces), seed, {**spec_overrides(name, first), **(overrides or {})})
    learner = SharedLearner(agent, spaces)

    def factory(ns: str) -> AgentFactory:
        def make(space: Any, _seed: int) -> Any:
            if space != spaces[ns]:
                raise ValueError(f"the spec on {ns} is not the one the shared learner was built for")
            return learner.view(ns)

        return make

    return {ns: factory(ns) for ns in specs}
