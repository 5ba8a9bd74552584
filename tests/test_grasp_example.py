"""examples/grasp_target.py: the choice on real pipeline outputs of the bundled bag, and the example run as a
ROS process that hears refined_poses + /diagnostics and prints the grasp target."""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from ros_harness import ROOT, bag_frames, pick_domain_id, ros_env

from msg_bridge.types import RCLPY_TYPES
from spore_core.objects.ycbv_models import ycbv_registry
from spore_core.refine.backends import make_backend
from spore_ros.node.qos import make_qos
from spore_ros.pipeline import RefinePipeline

spec = importlib.util.spec_from_file_location("grasp_target", ROOT / "examples" / "grasp_target.py")
grasp = importlib.util.module_from_spec(spec)
sys.modules["grasp_target"] = grasp  # dataclasses look their module up there
spec.loader.exec_module(grasp)


@pytest.fixture(scope="module")
def outputs():
    """(refined_poses, diagnostics) of each bag frame, refined by ICP through the node's pipeline."""
    registry = ycbv_registry()
    pipe = RefinePipeline(registry, make_backend("icp", registry))
    out = []
    for bf in bag_frames():
        res = pipe.process(bf.depth, bf.camera_info, bf.masks, bf.initial_poses)
        assert res.ok, res.detail
        msgs = pipe.build_outputs(res, RCLPY_TYPES)
        out.append((msgs["refined_poses"], msgs["/diagnostics"]))
    return out


def _set(diag, obj_index: int, key: str, value: str) -> None:
    st = [s for s in diag.status if any(kv.key == "object_id" for kv in s.values)][obj_index]
    next(kv for kv in st.values if kv.key == key).value = value


@pytest.mark.slow
def test_choice_is_a_refined_plausible_object(outputs):
    chosen = 0
    for poses, diag in outputs:
        statuses = grasp.object_statuses(diag)
        target = grasp.choose_target(poses, diag)
        ok = [
            i
            for i, s in enumerate(statuses)
            if s["values"]["plausibility"] == "plausible" and s["values"]["refined"] == "true"
        ]
        if not ok:
            assert target is None
            continue
        chosen += 1
        i = next(i for i, s in enumerate(statuses) if int(s["values"]["object_id"]) == target.obj_id)
        assert i in ok
        p = poses.poses[i].position
        np.testing.assert_allclose(target.position, [p.x, p.y, p.z])
        dists = [
            np.linalg.norm([poses.poses[j].position.x, poses.poses[j].position.y, poses.poses[j].position.z])
            for j in ok
        ]
        if not statuses[i]["values"]["score"]:  # unscored backend: the nearest plausible object
            assert np.isclose(np.linalg.norm(target.position), min(dists))
        # the pre-grasp point is 10 cm closer to the camera on the line of sight
        assert np.isclose(np.linalg.norm(target.position) - np.linalg.norm(target.pregrasp), 0.10)
        assert abs(np.linalg.norm(target.orientation) - 1) < 1e-6
    assert chosen > 0, "no frame of the bag had a plausible refined object"


@pytest.mark.slow
def test_choice_follows_plausibility_and_score(outputs):
    poses, diag = next((p, d) for p, d in outputs if len(p.poses) >= 2)
    diag = copy.deepcopy(diag)
    n = len(poses.poses)
    for i in range(n):
        _set(diag, i, "plausibility", "intersecting")
    assert grasp.choose_target(poses, diag) is None  # nothing plausible: no target
    _set(diag, n - 1, "plausibility", "plausible")
    _set(diag, n - 1, "refined", "true")
    assert grasp.choose_target(poses, diag).obj_id == int(grasp.object_statuses(diag)[n - 1]["values"]["object_id"])
    _set(diag, 0, "plausibility", "plausible")
    _set(diag, 0, "refined", "true")
    _set(diag, 0, "score", "0.9")
    _set(diag, n - 1, "score", "0.2")
    assert grasp.choose_target(poses, diag).obj_id == int(grasp.object_statuses(diag)[0]["values"]["object_id"])
    _set(diag, 0, "refined", "false")  # passed through unrefined: never a grasp target
    assert grasp.choose_target(poses, diag).obj_id != int(grasp.object_statuses(diag)[0]["values"]["object_id"])


@pytest.mark.slow
def test_mismatched_messages_are_refused(outputs):
    (poses, diag), (poses2, _) = outputs[0], outputs[1]
    with pytest.raises(ValueError, match="stamp"):
        grasp.choose_target(poses2, diag)
    short = copy.deepcopy(poses)
    short.poses = short.poses[:-1]
    with pytest.raises(ValueError, match="object statuses"):
        grasp.choose_target(short, diag)


@pytest.mark.ros
@pytest.mark.slow
def test_example_process_prints_the_grasp_target(outputs, tmp_path):
    poses, diag = next((p, d) for p, d in outputs if grasp.choose_target(p, d) is not None)
    want = grasp.choose_target(poses, diag)
    domain = pick_domain_id()
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "examples" / "grasp_target.py"), "--count", "1"],
        env=ros_env(domain),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node("grasp_test_publisher", context=ctx)
    qos = make_qos("reliable", 10)
    pub_poses = node.create_publisher(PoseArray, "refined_poses", qos)
    pub_diag = node.create_publisher(DiagnosticArray, "/diagnostics", qos)
    try:
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline:
            if pub_poses.get_subscription_count() and pub_diag.get_subscription_count():
                pub_diag.publish(diag)  # diagnostics first: the example must pair by stamp, not by arrival
                pub_poses.publish(poses)
            with contextlib.suppress(subprocess.TimeoutExpired):  # until it exits, the pair again every 0.5 s
                proc.wait(0.5)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert proc.returncode == 0, out
    assert f"grasp target @ {want.stamp_ns}: object {want.obj_id} {want.name}" in out, out
