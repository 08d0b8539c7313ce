"""One learner shared by several entities whose spaces differ (the signals of a network).

:class:`SharedLearner` builds one discrete agent over a padded space: entity ``k``'s observation
zero-padded to the largest, then a one-hot of ``k`` (the entity's identity as an input), then one
mask component per action of the largest action set (1 where the action is the entity's and
feasible now, from its own mask where its space has one). The agent honours that mask, so entity
``k`` is only ever given one of its own actions. :meth:`SharedLearner.view` is entity ``k``'s
:class:`~cea_ros.core.agent.Agent`: it pads what goes in, keeps the entity's own n-step chain
(each chain follows one entity's trajectory) and hands everything to the one agent. Every
entity's transition is stored and counts for the update schedule; with ``updates`` ``decision``
(the default) only the first entity's view runs the learning due, so a network decision costs one
round of gradient steps whatever the number of entities (more entities: more data per step);
``transition``: every view runs it, one round per transition, as each entity's own learner would.

A view's ``state_dict`` is the whole shared agent's, with its own n-step chain and a ``shared``
record (the entities, in order, and their spaces' sizes); the first view restored in a sitting
loads the agent, the others only their chains.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import numpy as np

from cea_ros.core.agent import Agent, Transition
from cea_ros.core.spaces import SpaceSpec


def padded_space(spaces: Mapping[str, SpaceSpec]) -> SpaceSpec:
    """The shared agent's space for entities with ``spaces`` (ValueError unless all are discrete)."""
    if not spaces or any(not s.discrete for s in spaces.values()):
        raise ValueError("a shared learner needs one or more entities with discrete actions")
    obs = max(s.obs_size for s in spaces.values())
    n = max(s.action_n for s in spaces.values())
    k = len(spaces)
    return SpaceSpec(
        obs_size=obs + k + n,
        action_kind="discrete",
        action_n=n,
        action_mask=tuple(range(obs + k, obs + k + n)),
    )


UPDATES = ("decision", "transition")
"""When a shared learner learns: once per network decision, or once per entity's transition."""


class SharedLearner:
    """One agent for every entity of ``spaces`` (see the module docstring)."""

    def __init__(self, agent: Agent, spaces: Mapping[str, SpaceSpec], updates: str = "decision") -> None:
        if updates not in UPDATES:
            raise ValueError(f"updates must be one of {', '.join(UPDATES)}, got {updates!r}")
        self.updates = updates
        self.spaces = dict(spaces)
        self.names = list(spaces)
        self.space = padded_space(spaces)
        self.agent = agent
        self._obs_max = max(s.obs_size for s in spaces.values())
        self._restored = False
        self._views: dict[str, SharedView] = {}

    def pad(self, name: str, obs: np.ndarray) -> np.ndarray:
        """Entity ``name``'s observation in the shared space."""
        space, k = self.spaces[name], self.names.index(name)
        out = np.zeros(self.space.obs_size)
        obs = np.asarray(obs, dtype=np.float64).reshape(-1)
        out[: space.obs_size] = obs
        out[self._obs_max + k] = 1.0
        mask = space.feasible(obs) if space.action_mask else np.ones(space.action_n, dtype=bool)
        start = self._obs_max + len(self.names)
        out[start : start + space.action_n] = mask
        return out

    def view(self, name: str) -> SharedView:
        """Entity ``name``'s agent (one per entity; the same object when asked twice)."""
        if name not in self.spaces:
            raise ValueError(f"no entity {name!r} in this shared learner; it has {', '.join(self.names)}")
        if name not in self._views:
            self._views[name] = SharedView(self, name)
        return self._views[name]

    def record(self) -> dict[str, Any]:
        """What a checkpoint says of the sharing (to rebuild the learner from the entities' specs)."""
        return {
            "entities": self.names,
            "obs_sizes": [self.spaces[n].obs_size for n in self.names],
            "updates": self.updates,
        }


class SharedView:
    """Entity ``name``'s :class:`~cea_ros.core.agent.Agent` over a :class:`SharedLearner`."""

    def __init__(self, learner: SharedLearner, name: str) -> None:
        self.learner = learner
        self.name = name
        agent: Any = learner.agent
        nstep = getattr(agent, "nstep", None)
        self._chain = None if nstep is None else type(nstep)(nstep.n, nstep.gamma)

    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        """The shared agent's action for this entity's observation (one of its own actions)."""
        return self.learner.agent.act(self.learner.pad(self.name, obs), explore)

    def observe(self, transition: Transition) -> None:
        """This entity's transition, padded, on its own n-step chain."""
        t = transition
        padded = Transition(
            self.learner.pad(self.name, t.obs), t.action, t.reward, self.learner.pad(self.name, t.next_obs),
            t.terminated, t.truncated,
        )  # fmt: skip
        with self._own_chain():
            self.learner.agent.observe(padded)

    def update(self) -> dict[str, float]:
        """The learning due now (the schedule counts every entity's transitions); with ``updates``
        ``decision`` only the first entity's view runs it."""
        if self.learner.updates == "decision" and self.name != self.learner.names[0]:
            return {}
        return self.learner.agent.update()

    def state_dict(self) -> dict[str, Any]:
        """The shared agent's state, with this entity's chain and the sharing's record."""
        with self._own_chain():
            state = dict(self.learner.agent.state_dict())
        state["shared"] = {**self.learner.record(), "entity": self.name}
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """The first view restored loads the agent; each takes its own chain."""
        shared = state.get("shared")
        if not shared or list(shared.get("entities", [])) != self.learner.names:
            raise ValueError(
                f"not a checkpoint of this shared learner (entities {self.learner.names}): "
                f"{shared.get('entities') if shared else 'an independent learner'}"
            )
        agent: Any = self.learner.agent
        body = {k: v for k, v in state.items() if k != "shared"}
        if not self.learner._restored:
            agent.load_state_dict(body)
            self.learner._restored = True
        if self._chain is not None and body.get("nstep") is not None:
            self._chain.load_state_dict(body["nstep"])

    @contextmanager
    def _own_chain(self) -> Iterator[None]:
        """The agent works on this entity's n-step chain meanwhile."""
        agent: Any = self.learner.agent
        if self._chain is None:
            yield
            return
        saved, agent.nstep = agent.nstep, self._chain
        try:
            yield
        finally:
            self._chain, agent.nstep = agent.nstep, saved
