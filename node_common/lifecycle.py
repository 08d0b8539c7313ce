"""Managed (lifecycle) nodes: resources are made on ``configure`` and work starts on ``activate``.

With ``autostart`` (the default of the bridge and the trainer) a node configures and activates
itself when it is built, raising what its configuration raised; without it, it waits for a
lifecycle manager: ``ros2 lifecycle set /bridge configure``, then ``activate``.
"""

from __future__ import annotations

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn


class ManagedNode(LifecycleNode):
    """A lifecycle node whose subclass makes its resources in :meth:`configure` and frees them in
    :meth:`release`; ``configured`` and ``active`` say which state it is in."""

    active = False
    configured = False
    configure_error: BaseException | None = None
    _starting = False  # in start(): the caller gets the error, so it is not logged here too

    def configure(self) -> None:
        """Make the node's resources (publishers, subscriptions, timers, files, the simulator)."""
        raise NotImplementedError

    def release(self) -> None:
        """Free what :meth:`configure` made that destroying the node does not (default: nothing)."""

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Run :meth:`configure`; a failure is kept in ``configure_error``, logged (unless
        :meth:`start` raises it) and refused."""
        try:
            self.configure()
        except Exception as exc:  # rclpy would swallow it: keep it for start() and the log
            self.configure_error = exc
            if not self._starting:
                self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        self.configure_error, self.configured = None, True
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start working."""
        self.active = True
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Pause (the resources stay)."""
        self.active = False
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Free the resources (:meth:`release`); configure may run again."""
        self.release()
        self.configured = False
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop and free the resources."""
        self.active = False
        self.release()
        self.configured = False
        return TransitionCallbackReturn.SUCCESS

    def start(self) -> None:
        """Configure and activate now (autostart); raises what :meth:`configure` raised."""
        self._starting = True
        try:
            configured = self.trigger_configure()
        finally:
            self._starting = False
        if configured != TransitionCallbackReturn.SUCCESS:
            raise self.configure_error or RuntimeError(f"{self.get_name()}: configure failed")
        self.trigger_activate()
