"""What both bridge nodes share (one entity: ``node.BridgeNode``; a network: ``network_node``):
their parameters, the simulator's lifetime, the watchdog timer, logging, halting."""

from __future__ import annotations

from typing import Any

from msgs_py import codecs
from node_common.lifecycle import ManagedNode
from node_common.logs import KeyedLog
from node_common.params import declare_config
from sim_bridge.backends import options_class
from sim_bridge.config import BridgeConfig


class BridgeBase(ManagedNode):
    """A lifecycle node owning a simulator through a stepper (``self.stepper``, made by the
    subclass's ``configure``, with ``self.roles``, ``self._clock_pub`` and ``self.backend``)."""

    stepper: Any
    roles: Any
    backend: Any
    _clock_pub: Any

    def __init__(
        self, backend: Any = None, config: dict[str, Any] | None = None,
        backend_options: dict[str, Any] | None = None, **node_kwargs: Any,
    ) -> None:  # fmt: skip
        super().__init__("bridge", **node_kwargs)
        self.cfg = declare_config(self, BridgeConfig, config)
        self._options = declare_config(self, options_class(self.cfg.env), backend_options)
        self._given_backend = backend
        self._log = KeyedLog(self.get_logger())

    def release(self) -> None:
        """Close the simulator (once)."""
        backend = self.__dict__.pop("backend", None)
        if backend is not None:
            backend.close()

    @property
    def finished(self) -> bool:
        """The run reached its limits (or the simulator could not be reset); False before configure."""
        return bool(self.configured and self.stepper.finished)

    @property
    def role_failure(self) -> str:
        """With ``exclusive_roles``: the second publisher that stopped the bridge ("" if none)."""
        return str(self.roles.conflict) if self.configured and self.roles.fatal else ""

    def done(self) -> None:
        """The run is finished: the stats go out now."""
        self.publish_stats()

    def publish_stats(self) -> None:
        """Publish the stats topic(s) now."""
        raise NotImplementedError

    def log(self, level: str, msg: str, throttle: str = "") -> None:
        """Log through the node's logger; a ``throttle`` key logs at most once a second."""
        self._log(level, msg, throttle)

    def _publish_clock(self) -> None:
        self._clock_pub.publish(codecs.encode_clock(self.stepper.clock_s))

    def _on_tick(self) -> None:
        if self.active:
            self.stepper.tick()

    def halt(self) -> None:
        """Take no more steps (before a shutdown), so the counts the trainer's final checkpoint is
        taken at stay the last ones."""
        self.stepper.halt()

    def destroy_node(self) -> None:
        """Close the simulator, then the node."""
        try:
            self.release()
        finally:
            super().destroy_node()
