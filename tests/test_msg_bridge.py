"""msg_bridge: exact round trips on rclpy and rosbags messages, byte-level checks, every bad-input error."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from msg_bridge.camera_info import CameraInfoError, K_to_camera_info, camera_info_to_K, validate_intrinsics
from msg_bridge.diagnostics import OK, WARN, DiagnosticsError, ObjectDiagnostic, build_diagnostics, diagnostics_to_dicts
from msg_bridge.headers import make_header, ns_to_stamp, stamp_to_ns
from msg_bridge.images import (
    LABEL_ENCODINGS,
    ImageError,
    depth_to_image,
    image_to_depth,
    image_to_labels,
    labels_to_image,
)
from msg_bridge.markers import (
    MARKER_DELETEALL,
    MARKER_POINTS,
    MARKER_TRIANGLE_LIST,
    PLAUSIBILITY_COLORS,
    ObjectMarker,
    build_markers,
    decimate_mesh,
    plane_marker,
)
from msg_bridge.poses import PoseError, matrices_to_pose_array, pose_array_to_matrices
from msg_bridge.types import RCLPY_TYPES, byte_value, rosbags_types
from spore_core.frame import YCBV_K, YCBV_SIZE
from spore_core.geometry import axis_angle_to_matrix, make_pose, quaternion_to_matrix

ROSBAGS = rosbags_types()
TYPES = [RCLPY_TYPES, ROSBAGS]
IDS = ["rclpy", "rosbags"]
FAST = settings(max_examples=25, deadline=None)


def cdr_round_trip(msg, typename):
    """Serialise + deserialise a rosbags message: what a bag reader hands back."""
    ts = ROSBAGS.typestore
    return ts.deserialize_cdr(ts.serialize_cdr(msg, typename), typename)


def header(types, stamp_ns=1_700_000_000_123_456_789, frame_id="cam"):
    return make_header(types, stamp_ns, frame_id)


# ---------------------------------------------------------------- images
image_shape = st.tuples(st.integers(1, 7), st.integers(1, 9))


@pytest.mark.parametrize("types", TYPES, ids=IDS)
@FAST
@given(shape=image_shape, padding=st.integers(0, 5), big=st.booleans(), seed=st.integers(0, 2**31))
def test_depth_16uc1_round_trip_exact(types, shape, padding, big, seed):
    mm = np.random.default_rng(seed).integers(0, 65536, shape)
    depth = image_to_depth(depth_to_image(types, (mm / 1000.0).astype(np.float64), header(types), "16UC1"))
    msg = depth_to_image(types, depth, header(types), "16UC1", is_bigendian=big, row_padding=padding)
    assert msg.step == shape[1] * 2 + padding
    back = image_to_depth(msg)
    assert back.dtype == np.float32 and back.shape == shape
    np.testing.assert_array_equal(back, depth)
    np.testing.assert_array_equal(np.rint(back.astype(np.float64) * 1000).astype(np.int64), mm)


@pytest.mark.parametrize("types", TYPES, ids=IDS)
@FAST
@given(shape=image_shape, padding=st.integers(0, 5), big=st.booleans(), seed=st.integers(0, 2**31))
def test_depth_32fc1_round_trip_exact(types, shape, padding, big, seed):
    depth = np.random.default_rng(seed).uniform(0.0, 5.0, shape).astype(np.float32)
    msg = depth_to_image(types, depth, header(types), "32FC1", is_bigendian=big, row_padding=padding)
    np.testing.assert_array_equal(image_to_depth(msg), depth)


@pytest.mark.parametrize("types", TYPES, ids=IDS)
@FAST
@given(
    shape=image_shape,
    padding=st.integers(0, 5),
    big=st.booleans(),
    seed=st.integers(0, 2**31),
    encoding=st.sampled_from(sorted(LABEL_ENCODINGS)),
)
def test_labels_round_trip_exact(types, shape, padding, big, seed, encoding):
    top = 255 if LABEL_ENCODINGS[encoding].itemsize == 1 else 70000 if encoding == "32SC1" else 65535
    labels = np.random.default_rng(seed).integers(0, top + 1, shape)
    msg = labels_to_image(types, labels, header(types), encoding, is_bigendian=big, row_padding=padding)
    back = image_to_labels(msg)
    assert back.dtype == np.int64
    np.testing.assert_array_equal(back, labels)


def test_rosbags_messages_survive_cdr_and_decode_the_same():
    depth = np.array([[0.0, 1.234], [2.5, 0.001]])
    labels = np.array([[0, 3], [21, 3]])
    d = cdr_round_trip(depth_to_image(ROSBAGS, depth, header(ROSBAGS), "16UC1", True, 3), "sensor_msgs/msg/Image")
    m = cdr_round_trip(labels_to_image(ROSBAGS, labels, header(ROSBAGS), "mono16", False, 2), "sensor_msgs/msg/Image")
    np.testing.assert_allclose(image_to_depth(d), depth, atol=1e-6)
    np.testing.assert_array_equal(image_to_labels(m), labels)
    assert stamp_to_ns(d.header.stamp) == 1_700_000_000_123_456_789


@pytest.mark.parametrize("types", TYPES, ids=IDS)
def test_hand_built_big_endian_and_padded_image_decodes(types):
    # bytes written independently of the encoder: rows of 2 big-endian uint16 + 3 padding bytes
    values = np.array([[1000, 258], [65535, 0]], dtype=">u2")
    rows = [values[r].tobytes() + b"\xaa\xbb\xcc" for r in range(2)]
    msg = types.new(
        "sensor_msgs/msg/Image",
        header=header(types),
        height=2,
        width=2,
        encoding="16UC1",
        is_bigendian=1,
        step=7,
        data=types.uint8_array(b"".join(rows)),
    )
    np.testing.assert_allclose(image_to_depth(msg), [[1.0, 0.258], [65.535, 0.0]], rtol=1e-6)
    msg.encoding = "mono16"
    np.testing.assert_array_equal(image_to_labels(msg), [[1000, 258], [65535, 0]])


@pytest.mark.parametrize("types", TYPES, ids=IDS)
def test_32fc1_nan_inf_negative_mean_no_measurement(types):
    raw = np.array([[np.nan, np.inf, -np.inf], [-1.0, 0.0, 0.75]], dtype=np.float32)
    data = raw.astype("<f4").tobytes()
    msg = types.new(
        "sensor_msgs/msg/Image",
        header=header(types),
        height=2,
        width=3,
        encoding="32FC1",
        is_bigendian=0,
        step=12,
        data=types.uint8_array(data),
    )
    np.testing.assert_array_equal(image_to_depth(msg), [[0, 0, 0], [0, 0, 0.75]])


def _raw_image(types, **over):
    fields = dict(
        header=header(types),
        height=2,
        width=3,
        encoding="16UC1",
        is_bigendian=0,
        step=6,
        data=types.uint8_array(bytes(12)),
    )
    fields.update(over)
    return types.new("sensor_msgs/msg/Image", **fields)


BAD_IMAGES = [
    ("bad_encoding", dict(encoding="rgb8")),
    ("bad_encoding", dict(encoding="")),
    ("bad_data_length", dict(data=bytes(11))),
    ("bad_data_length", dict(data=bytes(13))),
    ("bad_data_length", dict(step=5, data=bytes(10))),  # step < width * 2 bytes
    ("empty_image", dict(height=0, step=6, data=b"")),
    ("empty_image", dict(width=0, step=0, data=b"")),
    ("too_many_pixels", dict(height=65537, width=65536, step=131072, data=b"")),
]


@pytest.mark.parametrize("types", TYPES, ids=IDS)
@pytest.mark.parametrize("code,over", BAD_IMAGES)
def test_bad_images_raise_specific_errors(types, code, over):
    if "data" in over:
        over = dict(over, data=types.uint8_array(over["data"]))
    msg = _raw_image(types, **over)
    for decode in (image_to_depth, image_to_labels):  # 16UC1 is both a depth and a label encoding
        with pytest.raises(ImageError) as info:
            decode(msg)
        assert info.value.code == code


def test_pixel_limit_is_a_parameter():
    msg = _raw_image(ROSBAGS)
    assert image_to_depth(msg, max_pixels=6).shape == (2, 3)
    with pytest.raises(ImageError, match="exceeds the limit 5") as info:
        image_to_depth(msg, max_pixels=5)
    assert info.value.code == "too_many_pixels"


def test_encoders_reject_bad_arrays():
    with pytest.raises(ValueError, match="non-empty"):
        depth_to_image(ROSBAGS, np.zeros((0, 3)), header(ROSBAGS))
    with pytest.raises(ValueError, match="depth encoding"):
        depth_to_image(ROSBAGS, np.zeros((2, 3)), header(ROSBAGS), "mono8")
    with pytest.raises(ValueError, match="do not fit mono8"):
        labels_to_image(ROSBAGS, np.array([[256]]), header(ROSBAGS), "mono8")
    with pytest.raises(ValueError, match="row_padding"):
        labels_to_image(ROSBAGS, np.array([[1]]), header(ROSBAGS), "mono8", row_padding=-1)


def test_16uc1_encoder_drops_unrepresentable_depth():
    msg = depth_to_image(ROSBAGS, np.array([[np.nan, -1.0, 70.0, 1.0]]), header(ROSBAGS))
    np.testing.assert_array_equal(image_to_depth(msg), [[0, 0, 0, 1.0]])


# ---------------------------------------------------------------- camera info
@pytest.mark.parametrize("types", TYPES, ids=IDS)
def test_camera_info_round_trip(types):
    msg = K_to_camera_info(types, YCBV_K, YCBV_SIZE, header(types))
    if types is ROSBAGS:
        msg = cdr_round_trip(msg, "sensor_msgs/msg/CameraInfo")
    K, size = camera_info_to_K(msg)
    np.testing.assert_array_equal(K, YCBV_K)
    assert size == YCBV_SIZE
    validate_intrinsics(K, size, YCBV_SIZE)


def _K(fx=500.0, fy=500.0, cx=320.0, cy=240.0):
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


@pytest.mark.parametrize(
    "K,size,image_size,code",
    [
        (_K(fx=0.0), (480, 640), None, "bad_intrinsics"),
        (_K(fy=-1.0), (480, 640), None, "bad_intrinsics"),
        (_K(cx=np.nan), (480, 640), None, "bad_intrinsics"),
        (_K(fx=np.inf), (480, 640), None, "bad_intrinsics"),
        (_K(cx=640.0), (480, 640), None, "bad_intrinsics"),
        (_K(cy=-0.5), (480, 640), None, "bad_intrinsics"),
        (_K(), (0, 640), None, "bad_intrinsics"),
        (_K(), (480, 640), (240, 320), "size_mismatch"),
    ],
)
def test_bad_intrinsics(K, size, image_size, code):
    with pytest.raises(CameraInfoError) as info:
        validate_intrinsics(K, size, image_size)
    assert info.value.code == code


def test_camera_info_with_wrong_k_length():
    class Info:
        k = [1.0] * 8
        height, width = 480, 640

    with pytest.raises(CameraInfoError, match="8 values"):
        camera_info_to_K(Info())


# ---------------------------------------------------------------- poses
unit3 = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3)


@pytest.mark.parametrize("types", TYPES, ids=IDS)
@FAST
@given(axes=st.lists(unit3, min_size=0, max_size=5), angle=st.floats(0, np.pi), t=st.tuples(*[st.floats(-3, 3)] * 3))
def test_pose_array_round_trip(types, axes, angle, t):
    T = (
        np.stack(
            [
                make_pose(axis_angle_to_matrix(np.array(a), angle * (i + 1) / 5), np.array(t) * i)
                for i, a in enumerate(axes)
            ]
        )
        if axes
        else np.zeros((0, 4, 4))
    )
    msg = matrices_to_pose_array(types, T, header(types))
    if types is ROSBAGS:
        msg = cdr_round_trip(msg, "geometry_msgs/msg/PoseArray")
    back = pose_array_to_matrices(msg)
    assert back.shape == T.shape
    np.testing.assert_allclose(back, T, atol=1e-12)
    assert msg.header.frame_id == "cam"


def _pose_array(types, quats, positions=None):
    poses = []
    for i, q in enumerate(quats):
        p = positions[i] if positions is not None else (0.0, 0.0, 1.0)
        poses.append(
            types.new(
                "geometry_msgs/msg/Pose",
                position=types.new("geometry_msgs/msg/Point", x=p[0], y=p[1], z=p[2]),
                orientation=types.new("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]),
            )
        )
    return types.new("geometry_msgs/msg/PoseArray", header=header(types), poses=poses)


@pytest.mark.parametrize("types", TYPES, ids=IDS)
def test_slightly_off_unit_quaternion_is_normalised(types):
    q = np.array([0.1, 0.2, 0.3, 0.9])
    q = q / np.linalg.norm(q) * (1 + 9e-4)
    T = pose_array_to_matrices(_pose_array(types, [(0, 0, 0, 1), tuple(q)]))
    np.testing.assert_allclose(T[1, :3, :3], quaternion_to_matrix(q / np.linalg.norm(q)), atol=1e-12)
    np.testing.assert_allclose(T[1, :3, :3] @ T[1, :3, :3].T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("types", TYPES, ids=IDS)
@pytest.mark.parametrize(
    "quat,position,code",
    [
        ((0, 0, 0, 1.01), None, "bad_quaternion"),
        ((0, 0, 0, 0), None, "bad_quaternion"),
        ((0, 0, 0, 0.5), None, "bad_quaternion"),
        ((np.nan, 0, 0, 1), None, "non_finite_pose"),
        ((0, 0, 0, 1), (0, np.inf, 1), "non_finite_pose"),
    ],
)
def test_bad_poses_name_the_index(types, quat, position, code):
    msg = _pose_array(
        types, [(0, 0, 0, 1), (0, 0, 0, 1), quat], None if position is None else [(0, 0, 1), (0, 0, 1), position]
    )
    with pytest.raises(PoseError, match="pose 2") as info:
        pose_array_to_matrices(msg)
    assert info.value.code == code and info.value.index == 2


def test_pose_encoder_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(M, 4, 4\)"):
        matrices_to_pose_array(ROSBAGS, np.zeros((2, 3, 4)), header(ROSBAGS))
    bad = np.stack([np.eye(4)] * 2)
    bad[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="pose 1"):
        matrices_to_pose_array(ROSBAGS, bad, header(ROSBAGS))


# ---------------------------------------------------------------- headers
@pytest.mark.parametrize("types", TYPES, ids=IDS)
@FAST
@given(ns=st.integers(0, (2**31 - 1) * 10**9 + 999_999_999))
def test_stamp_round_trip(types, ns):
    assert stamp_to_ns(ns_to_stamp(types, ns)) == ns


@pytest.mark.parametrize("ns", [-1, 2**31 * 10**9])
def test_stamp_out_of_range(ns):
    with pytest.raises(ValueError, match="outside"):
        ns_to_stamp(ROSBAGS, ns)


# ---------------------------------------------------------------- diagnostics
OBJECTS = [
    ObjectDiagnostic(5, "006_mustard_bottle", "plausible", 0.8123, 7, 3.25, 1.5),
    ObjectDiagnostic(13, "024_bowl", "floating", None, 0, 0.0, 0.0, refined=False, note="12 mask pixels"),
]


@pytest.mark.parametrize("types", TYPES, ids=IDS)
def test_diagnostics_round_trip(types):
    msg = build_diagnostics(
        types, header(types), OBJECTS, "spore_refiner", WARN, "2 objects", {"frames_in": 3, "backend": "icp"}
    )
    if types is ROSBAGS:
        msg = cdr_round_trip(msg, "diagnostic_msgs/msg/DiagnosticArray")
    d = diagnostics_to_dicts(msg)
    assert [s["level"] for s in d] == [WARN, OK, WARN]
    assert d[0]["values"] == {"frames_in": "3", "backend": "icp"} and d[0]["message"] == "2 objects"
    first, second = d[1]["values"], d[2]["values"]
    assert first["object_id"] == "5" and first["name"] == "006_mustard_bottle" and first["score"] == "0.8123"
    assert first["chosen_iteration"] == "7" and float(first["translation_change_mm"]) == 3.25
    assert float(first["rotation_change_deg"]) == 1.5 and first["refined"] == "true"
    assert second["plausibility"] == "floating" and second["score"] == "" and second["refined"] == "false"
    assert "12 mask pixels" in d[2]["message"]


def test_diagnostics_bad_level_and_byte_values():
    with pytest.raises(DiagnosticsError, match="level"):
        build_diagnostics(ROSBAGS, header(ROSBAGS), [], "n", node_level=7)
    assert byte_value(b"\x02") == 2 and byte_value(3) == 3
    with pytest.raises(ValueError, match="one byte"):
        byte_value(b"\x01\x02")


# ---------------------------------------------------------------- markers
def test_decimate_keeps_a_real_mesh_under_the_budget():
    from spore_core.objects.ycbv_models import ycbv_mesh

    mesh = max((ycbv_mesh(i) for i in (1, 5, 14)), key=lambda m: len(m.faces))
    mesh = mesh.subdivide() if len(mesh.faces) <= 2000 else mesh  # make sure decimation has work to do
    assert len(mesh.faces) > 2000
    tri = decimate_mesh(mesh.vertices, mesh.faces, 2000)
    assert tri.ndim == 3 and tri.shape[1:] == (3, 3) and 100 < len(tri) <= 2000
    # the decimated shape stays where the mesh is: bounding boxes agree to a few mm
    np.testing.assert_allclose(tri.reshape(-1, 3).min(0), mesh.bounds[0], atol=0.01)
    np.testing.assert_allclose(tri.reshape(-1, 3).max(0), mesh.bounds[1], atol=0.01)
    small = decimate_mesh(mesh.vertices, mesh.faces[:10], 2000)
    np.testing.assert_array_equal(small, mesh.vertices[mesh.faces[:10]])


@pytest.mark.parametrize("types", TYPES, ids=IDS)
def test_markers_delete_all_first_coloured_by_status(types):
    T = make_pose(np.eye(3), np.array([0.1, 0.0, 0.8]))
    tri = np.random.default_rng(0).normal(size=(4, 3, 3))
    objs = [
        ObjectMarker(3, T, "plausible", triangles=tri),
        ObjectMarker(7, T, "intersecting", points=tri[0]),
        ObjectMarker(9, T, "no-such-status", points=tri[1]),
    ]
    msg = build_markers(types, header(types), objs)
    if types is ROSBAGS:
        msg = cdr_round_trip(msg, "visualization_msgs/msg/MarkerArray")
    m = msg.markers
    assert m[0].action == MARKER_DELETEALL and len(m) == 4
    assert [x.id for x in m[1:]] == [3, 7, 9]
    assert [x.type for x in m[1:]] == [MARKER_TRIANGLE_LIST, MARKER_POINTS, MARKER_POINTS]
    assert len(m[1].points) == 12
    np.testing.assert_allclose([[p.x, p.y, p.z] for p in m[1].points], tri.reshape(-1, 3))
    for marker, status in zip(m[1:], ["plausible", "intersecting", "unknown"]):
        c = marker.color
        np.testing.assert_allclose([c.r, c.g, c.b, c.a], PLAUSIBILITY_COLORS[status], atol=1e-6)
    assert m[1].pose.position.z == pytest.approx(0.8)


@FAST
@given(n=unit3, d=st.floats(0.2, 2.0), anchor=st.tuples(*[st.floats(-1, 1)] * 3))
def test_plane_marker_lies_on_the_plane(n, d, anchor):
    n = np.array(n) / np.linalg.norm(n)
    msg = plane_marker(ROSBAGS, header(ROSBAGS), np.concatenate([n, [d]]), np.array(anchor))
    c = np.array([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z])
    assert abs(c @ n + d) < 1e-9
    o = msg.pose.orientation
    R = quaternion_to_matrix(np.array([o.x, o.y, o.z, o.w]))
    np.testing.assert_allclose(R[:, 2], n, atol=1e-9)


def test_msg_types_reject_unknown_fields_and_names():
    with pytest.raises(ValueError, match="no field"):
        ROSBAGS.new("std_msgs/msg/Header", frame="x")
    with pytest.raises(ValueError, match="pkg/msg/Name"):
        RCLPY_TYPES.cls("sensor_msgs/Image")
    with pytest.raises(ValueError, match="not in the rosbags typestore"):
        ROSBAGS.cls("foo_msgs/msg/Bar")


def test_a_detection_alone_decodes_and_its_faults_name_the_reason_and_stamp():
    from msg_bridge.frame import detection_from_messages
    from spore_core.refiner_api import FrameError

    types = rosbags_types()
    labels = np.zeros((4, 5), np.int32)
    labels[1, 1], labels[2, 3] = 7, 3
    mask = labels_to_image(types, labels, header(types))
    poses = _pose_array(types, [(0.0, 0.0, 0.0, 1.0)] * 2)
    stamp, got, ids, T, classes = detection_from_messages(mask, poses, "cam")
    assert stamp == 1_700_000_000_123_456_789 and ids.tolist() == [3, 7] and T.shape == (2, 4, 4) and classes is None
    np.testing.assert_array_equal(got, labels)
    assert detection_from_messages(mask, poses, "")[2].tolist() == [3, 7]  # no depth frame_id: any is accepted
    for args, reason in (
        ((mask, poses, "other_cam"), "frame_mismatch"),
        ((mask, None, "cam"), "missing_poses"),
        ((mask, _pose_array(types, [(0.0, 0.0, 0.0, 1.0)]), "cam"), "pose_count_mismatch"),
    ):
        with pytest.raises(FrameError) as err:
            detection_from_messages(*args)
        assert err.value.reason == reason
        assert err.value.stamp_ns == (0 if reason == "missing_poses" else stamp)
