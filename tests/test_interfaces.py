"""The message packages without a wheel (vision_msgs, tf2_msgs): one set of ``.msg`` files, built into the venv by
``make install`` (msg_bridge/interfaces/build.py), importable with nothing sourced, with the type hashes of the
upstream definitions, and exchanged between two rclpy processes."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from ros_harness import Harness, RefinerProcess, pick_domain_id, ros_env, wait_until
from rosbags.typesys import Stores, get_typestore

from msg_bridge.interfaces import PACKAGES, msg_definitions
from msg_bridge.interfaces import build as msgs_build
from msg_bridge.types import rosbags_types
from msg_bridge.vision_msgs_defs import MSG_DEFINITIONS

#: vision_msgs 4.1's messages and their fields (upstream ``vision_msgs/msg``), as ``type name`` per line
VISION_MSGS_FIELDS = {
    "Point2D": ["float64 x", "float64 y"],
    "Pose2D": ["vision_msgs/Point2D position", "float64 theta"],
    "BoundingBox2D": ["vision_msgs/Pose2D center", "float64 size_x", "float64 size_y"],
    "BoundingBox2DArray": ["std_msgs/Header header", "vision_msgs/BoundingBox2D[] boxes"],
    "BoundingBox3D": ["geometry_msgs/Pose center", "geometry_msgs/Vector3 size"],
    "BoundingBox3DArray": ["std_msgs/Header header", "vision_msgs/BoundingBox3D[] boxes"],
    "ObjectHypothesis": ["string class_id", "float64 score"],
    "ObjectHypothesisWithPose": ["ObjectHypothesis hypothesis", "geometry_msgs/PoseWithCovariance pose"],
    "Classification": ["std_msgs/Header header", "ObjectHypothesis[] results"],
    "Detection2D": ["std_msgs/Header header", "ObjectHypothesisWithPose[] results", "BoundingBox2D bbox", "string id"],
    "Detection2DArray": ["std_msgs/Header header", "Detection2D[] detections"],
    "Detection3D": ["std_msgs/Header header", "ObjectHypothesisWithPose[] results", "BoundingBox3D bbox", "string id"],
    "Detection3DArray": ["std_msgs/Header header", "Detection3D[] detections"],
    "VisionClass": ["uint16 class_id", "string class_name"],
    "LabelInfo": ["std_msgs/Header header", "vision_msgs/VisionClass[] class_map", "float32 threshold"],
    "VisionInfo": ["std_msgs/Header header", "string method", "string database_location", "int32 database_version"],
}

TF_MESSAGE = "tf2_msgs/msg/TFMessage"

_ECHO = """\
import rclpy
from rclpy.executors import ExternalShutdownException
from tf2_msgs.msg import TFMessage
from vision_msgs.msg import Detection3DArray

rclpy.init()
node = rclpy.create_node("interfaces_echo")
for name, cls in (("detections", Detection3DArray), ("tf", TFMessage)):
    pub = node.create_publisher(cls, "echo/" + name, 10)
    node.create_subscription(cls, "ping/" + name, pub.publish, 10)
print("echo ready", flush=True)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
rclpy.try_shutdown()
"""


def _fields(text: str) -> list[str]:
    return [line.split("#")[0].strip() for line in text.splitlines() if line.split("#")[0].strip()]


def test_the_definitions_are_the_upstream_fields_read_from_the_package_data():
    assert msg_definitions("vision_msgs") == MSG_DEFINITIONS
    assert {name.rsplit("/", 1)[1]: _fields(text) for name, text in MSG_DEFINITIONS.items()} == VISION_MSGS_FIELDS
    assert set(MSG_DEFINITIONS) <= set(rosbags_types().typestore.types)  # the store bags are written with
    (tf_name, tf_text), *more = msg_definitions("tf2_msgs").items()
    assert (tf_name, _fields(tf_text), more) == (TF_MESSAGE, ["geometry_msgs/TransformStamped[] transforms"], [])
    upstream = get_typestore(Stores.ROS2_JAZZY)  # rosbags' bundled Jazzy definitions
    assert upstream.generate_msgdef(TF_MESSAGE, ros_version=2)[0].startswith(tf_text)


def _expected_hash(typename: str) -> str:
    """RIHS01 hash by rosbags: vision_msgs' from our ``.msg`` files (registered in the bags' store), tf2_msgs'
    from rosbags' bundled Jazzy store (the upstream definition)."""
    if typename.startswith("vision_msgs/"):
        return rosbags_types().typestore.hash_rihs01(typename)
    return get_typestore(Stores.ROS2_JAZZY).hash_rihs01(typename)


@pytest.mark.ros
@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_package_imports_from_the_venv_with_nothing_sourced(package):
    """Built into the venv: imports (every message's type support loaded) in a clean environment, from the venv.
    Where a ROS install provides the package (sourced), the venv holds no build of it that could shadow it."""
    pkg, prefix = PACKAGES[package], Path(sys.prefix)
    found = msgs_build.probe(pkg, dict(os.environ))
    assert found is not None, f"{package} does not import: run make install"
    if found.resolve().is_relative_to(prefix.resolve()):
        assert msgs_build.probe(pkg, msgs_build.clean_env(prefix)) == found
        assert msgs_build.up_to_date(pkg, prefix)  # built from the .msg files of this tree
    else:  # a ROS install's package
        assert not (prefix / "share" / package / "msg").exists()
    assert not msgs_build.needs_build(pkg, prefix)  # make install again: nothing to do


@pytest.mark.ros
def test_rclpy_type_hashes_are_those_of_the_definitions():
    """rclpy's type hash of each type (what DDS discovery matches on) is the RIHS01 hash rosbags computes from the
    ``.msg`` files, and TFMessage's is upstream's (rosbags' bundled Jazzy store)."""
    import rclpy
    from tf2_msgs.msg import TFMessage
    from vision_msgs.msg import Detection3DArray

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=pick_domain_id())
    node = rclpy.create_node("interfaces_hash", context=ctx)
    try:
        for cls, typename in (
            (Detection3DArray, "vision_msgs/msg/Detection3DArray"),
            (TFMessage, "tf2_msgs/msg/TFMessage"),
        ):
            topic = typename.replace("/", "_")
            node.create_publisher(cls, topic, 1)
            info = wait_until(lambda t=topic: node.get_publishers_info_by_topic(t), 10, f"the {topic} publisher")
            th = info[0].topic_type_hash
            assert f"RIHS{th.version:02d}_{th.value.hex()}" == _expected_hash(typename), typename
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


@pytest.mark.ros
@pytest.mark.slow
def test_detections_and_tf_round_trip_between_two_processes(tmp_path):
    """A Detection3DArray and a TFMessage published here come back, field for field, from an echo node in a
    separate process that subscribes and republishes them with the venv's vision_msgs / tf2_msgs."""
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage
    from vision_msgs.msg import Detection3D, Detection3DArray, ObjectHypothesisWithPose

    domain = pick_domain_id()
    harness = Harness(domain)
    echo = RefinerProcess(tmp_path / "echo.log", ros_env(domain), [], cmd=[sys.executable, "-c", _ECHO])
    det = Detection3DArray()
    det.header.frame_id, det.header.stamp.sec = "camera", 7
    for i, name in enumerate(("002_master_chef_can", "035_power_drill")):
        hyp = ObjectHypothesisWithPose()
        hyp.hypothesis.class_id, hyp.hypothesis.score = name, 0.5 + i / 4
        hyp.pose.pose.position.z = 0.7 + i
        d = Detection3D(results=[hyp], id=f"track-{i}")
        d.bbox.size.x = 0.1 * (i + 1)
        det.detections.append(d)
    tf = TFMessage(transforms=[TransformStamped()])
    tf.transforms[0].header.frame_id, tf.transforms[0].child_frame_id = "world", "camera"
    tf.transforms[0].transform.rotation.w = 1.0
    try:
        echo.wait_log("echo ready", 60)
        for name, msg in (("detections", det), ("tf", tf)):
            got: list = []
            pub = harness.node.create_publisher(type(msg), f"ping/{name}", 10)
            harness.node.create_subscription(type(msg), f"echo/{name}", harness._rec(got), 10)
            harness.publish_until(lambda p=pub, m=msg: p.publish(m), lambda g=got: g, f"echo/{name}", 1.0, 60)
            assert got[0] == msg, name
    finally:
        harness.close()
        code = echo.stop()
    assert code == 0, echo.log()


def test_up_to_date_compares_the_installed_msg_files_with_ours(tmp_path):
    pkg = PACKAGES["vision_msgs"]
    installed = tmp_path / "share" / pkg.name / "msg"
    assert not msgs_build.up_to_date(pkg, tmp_path)  # nothing installed
    installed.mkdir(parents=True)
    for p in pkg.msg_files():
        (installed / p.name).write_bytes(p.read_bytes())
    assert msgs_build.up_to_date(pkg, tmp_path)
    (installed / "Point2D.msg").write_text("float32 x\nfloat32 y\n")  # built from other definitions: rebuilt
    assert not msgs_build.up_to_date(pkg, tmp_path)


def test_export_paths_of_the_wheels_point_at_this_interpreter_once(tmp_path):
    import sysconfig

    import numpy

    export = tmp_path / "share" / "geometry_msgs" / "cmake" / "export_geometry_msgs__rosidl_generator_pyExport.cmake"
    export.parent.mkdir(parents=True)
    wheel = "/opt/python/cp311-cp311"
    export.write_text(
        f'  INTERFACE_INCLUDE_DIRECTORIES "{wheel}/include/python3.11;'
        f'{wheel}/lib/python3.11/site-packages/numpy/_core/include;${{_IMPORT_PREFIX}}/include/geometry_msgs"\n'
    )
    assert msgs_build.fix_export_paths(tmp_path) == [export]
    want = f'"{sysconfig.get_paths()["include"]};{numpy.get_include()};${{_IMPORT_PREFIX}}/include/geometry_msgs"'
    assert want in export.read_text()
    assert msgs_build.fix_export_paths(tmp_path) == []  # idempotent: nothing left to fix


def test_generated_package_is_an_interface_package_of_all_messages(tmp_path):
    pkg = PACKAGES["vision_msgs"]
    msgs_build.write_sources(pkg, tmp_path / "src")
    xml = (tmp_path / "src" / "package.xml").read_text()
    assert "<member_of_group>rosidl_interface_packages</member_of_group>" in xml
    assert "<build_type>ament_cmake</build_type>" in xml and "<depend>geometry_msgs</depend>" in xml
    cmake = (tmp_path / "src" / "CMakeLists.txt").read_text()
    assert all(f'"msg/{p.name}"' in cmake for p in pkg.msg_files()) and "DEPENDENCIES std_msgs geometry_msgs" in cmake
    assert sorted(p.name for p in (tmp_path / "src" / "msg").iterdir()) == [p.name for p in pkg.msg_files()]


def test_a_failed_build_is_one_line_naming_the_step_and_the_log(tmp_path):
    """Against a prefix without the ROS wheels CMake cannot find ament_cmake: the step and the kept log named."""
    with pytest.raises(msgs_build.BuildError, match="tf2_msgs: cmake configure exited with status") as err:
        msgs_build.build(PACKAGES["tf2_msgs"], tmp_path / "prefix", tmp_path / "work")
    assert "\n" not in str(err.value)
    assert "ament_cmake" in (tmp_path / "work" / "tf2_msgs.log").read_text()
