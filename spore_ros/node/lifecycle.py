"""The managed refiner node, ``refiner_lifecycle``: the same node (name ``spore_refiner``, parameters, topics) as
:class:`spore_ros.node.refiner.RefinerNode`, as an ``rclpy.lifecycle`` node a launch system configures, activates,
deactivates and cleans up (lifecycle_msgs ChangeState / GetState on ``<node>/change_state``, ``<node>/get_state``).

- unconfigured at start: parameters declared (``ros2 param set`` takes any valid value), nothing loaded; what the
  node was given that is wrong (unknown names, wrong types, values out of range) is logged at once;
- configure: the parameters checked (every problem in one error: the transition fails, the node stays
  unconfigured), the registry and backend loaded, the worker started (:meth:`RefinerParts._configure`);
- activate: subscriptions, publishers and timers made (:meth:`RefinerParts._activate`): refining;
- deactivate: they are destroyed; a frame still in the worker is dropped, counted ``rejected.inactive``;
- cleanup: the worker freed, back to unconfigured (a read-only parameter may be changed now);
- shutdown, from any state: deactivated and cleaned up as needed.

Run: ``ros2 run spore_ros refiner_lifecycle`` or ``python -m spore_ros.node.lifecycle`` (the same ``--ros-args``
as ``refiner``), then e.g. ``ros2 lifecycle set /spore_refiner configure`` and ``... activate``.
"""

from __future__ import annotations

import os
import sys
from typing import Any

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from msg_bridge.contract import NODE_NAME
from spore_ros import params as node_params
from spore_ros.node.refiner import RefinerParts
from spore_ros.node.startup import run_node

#: what takes a read-only parameter's new value, in the refusal of a change
RESTART = "deactivate and clean up the node (or restart it)"


class RefinerLifecycleNode(RefinerParts, LifecycleNode):
    """The managed refiner node (module docstring). Args as :class:`spore_ros.node.refiner.RefinerNode`."""

    def __init__(
        self, node_name: str = NODE_NAME, *, registry: Any = None, backend: Any = None, **node_kwargs: Any
    ) -> None:
        node_kwargs.update(automatically_declare_parameters_from_overrides=True, allow_undeclared_parameters=True)
        super().__init__(node_name, **node_kwargs)
        self._objects = {"registry": registry, "backend": backend}
        self._given_problems = self._declare(RESTART)
        if self._given_problems:
            self.get_logger().error(f"bad parameters (configure will fail): {'; '.join(self._given_problems)}")
        self.get_logger().info("unconfigured: configure, then activate, to refine")

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.params = node_params.node_params(self, self._given_problems)
            self._configure(**self._objects)
        except Exception as err:  # noqa: BLE001 - a configuration error: reported, the node stays unconfigured
            self.get_logger().error(f"configure failed: {type(err).__name__}: {err}")
            self._cleanup()
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._activate()
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    def _deactivate(self) -> None:
        """Stop taking input and publishing: a frame still in the worker is dropped (rejected ``inactive``)."""
        with self._publish_lock:
            self._active = False
            pubs, self._pubs = self._pubs, {}
        for timer in self._own_timers:
            self.destroy_timer(timer)
        self._inputs.close()
        for pub in pubs.values():
            self.destroy_publisher(pub)
        self._own_timers, self._subs = [], {}


def main(args: list[str] | None = None) -> int:
    """Entry point of ``refiner_lifecycle`` / ``python -m spore_ros.node.lifecycle``; returns the exit status."""
    return run_node(RefinerLifecycleNode, args, "refiner_lifecycle")


if __name__ == "__main__":
    status = main()
    sys.stdout.flush(), sys.stderr.flush()
    os._exit(status)  # as refiner's: no interpreter teardown
