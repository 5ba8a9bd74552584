"""The managed node (``python -m spore_ros.node.lifecycle``) driven over its lifecycle services from this process,
as a launch system does (lifecycle_msgs GetState / ChangeState): unconfigured at start, refining only while active,
back to unconfigured on cleanup."""

from __future__ import annotations

import sys

import pytest
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from ros_harness import (
    NODE_NAME,
    Harness,
    RefinerProcess,
    bag_frames,
    frame_msgs,
    now_ns,
    pick_domain_id,
    ros_env,
    set_stamp,
    wait_until,
)

TIMEOUT_S = 60.0


def _state(harness: Harness) -> int:
    return harness.call(GetState, f"/{NODE_NAME}/get_state", GetState.Request()).current_state.id


def _change(harness: Harness, transition: int) -> bool:
    request = ChangeState.Request(transition=Transition(id=transition))
    return harness.call(ChangeState, f"/{NODE_NAME}/change_state", request).success


@pytest.mark.ros
@pytest.mark.slow
def test_the_managed_node_refines_only_while_active(tmp_path):
    domain = pick_domain_id()
    harness = Harness(domain)
    proc = RefinerProcess(
        tmp_path / "lifecycle.log",
        ros_env(domain),
        ["-p", "refiner.backend:=init", "-p", "refiner.worker:=thread", "-p", "sync.max_input_age_s:=0.0"],
        cmd=[sys.executable, "-m", "spore_ros.node.lifecycle"],
    )
    frames = bag_frames()
    inputs = list(harness.pubs.values())

    def frame(t: int) -> None:
        harness.publish(set_stamp(frame_msgs(frames[0]), t))

    def refined(what: str) -> int:
        """A frame stamped now, again every 5 s until it comes back refined (best-effort subscriptions)."""
        sent: list[int] = []

        def publish() -> None:
            sent.append(now_ns())
            frame(sent[-1])

        harness.publish_until(publish, lambda: harness.poses_at(sent[-1]), what, 5.0, TIMEOUT_S)
        return sent[-1]

    try:
        proc.wait_log("unconfigured: configure, then activate", 90)
        assert _state(harness) == State.PRIMARY_STATE_UNCONFIGURED
        assert _change(harness, Transition.TRANSITION_CONFIGURE)
        assert _state(harness) == State.PRIMARY_STATE_INACTIVE
        assert all(p.get_subscription_count() == 0 for p in inputs)  # inactive: not subscribed

        assert _change(harness, Transition.TRANSITION_ACTIVATE)
        harness.wait_connected(30)
        refined("a frame refined while active")

        assert _change(harness, Transition.TRANSITION_DEACTIVATE)
        assert _state(harness) == State.PRIMARY_STATE_INACTIVE
        wait_until(lambda: all(p.get_subscription_count() == 0 for p in inputs), 30, "the subscriptions gone")
        inactive = now_ns()
        frame(inactive)  # nobody listens: never refined

        assert _change(harness, Transition.TRANSITION_ACTIVATE)
        harness.wait_connected(30)
        refined("a frame refined after activate")
        assert harness.poses_at(inactive) is None

        assert _change(harness, Transition.TRANSITION_DEACTIVATE)
        assert _change(harness, Transition.TRANSITION_CLEANUP)
        assert _state(harness) == State.PRIMARY_STATE_UNCONFIGURED
        assert _change(harness, Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert _state(harness) == State.PRIMARY_STATE_FINALIZED
    finally:
        harness.close()
        code = proc.stop()
    log = proc.log()
    assert code == 0 and "Traceback" not in log, log
