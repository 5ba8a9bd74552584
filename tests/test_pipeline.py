"""RefinePipeline on frames of the bundled demo bag: refinement, order/header, every rejection reason, recovery."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from msg_bridge.contract import TOPIC_DIAGNOSTICS, TOPIC_MARKERS, TOPIC_REFINED_POSES
from msg_bridge.diagnostics import ERROR, diagnostics_to_dicts
from msg_bridge.headers import ns_to_stamp, stamp_to_ns
from msg_bridge.images import image_to_labels, labels_to_image
from msg_bridge.poses import pose_array_to_matrices
from msg_bridge.types import RCLPY_TYPES, rosbags_types
from spore_core.metrics import add
from spore_core.refine.backends import BACKEND_NAMES, BackendError, make_backend
from spore_core.refine.frame_refine import FLAG_BACKEND_FAILED, FLAG_TINY_MASK, FLAG_UNKNOWN_ID
from spore_core.refiner_api import RefineResult, RejectReason
from spore_ros.pipeline import PipelineParams, RefinePipeline, build_outputs, make_pipeline
from spore_ros.tools.bag_io import bag_frame_to_frame
from spore_ros.tools.bag_writer import frame_messages

ROSBAGS = rosbags_types()


class RecordingRefiner:
    """Pass-through backend that records what it was given and moves every pose 1 mm along x (so that
    "refined" is observable), or raises when ``fail`` is set."""

    name = "recording"

    def __init__(self) -> None:
        self.calls: list = []
        self.fail = False

    def refine(self, frame, registry):
        self.calls.append(frame)
        if self.fail:
            raise RuntimeError("backend exploded")
        poses = np.array(frame.init_poses, copy=True)
        poses[:, 0, 3] += 0.001
        m = len(frame.object_ids)
        return RefineResult(
            poses=poses,
            chosen_iteration=np.full(m, 3),
            scores=np.full(m, 0.5),
            refined_mask=np.ones(m, bool),
            notes=[""] * m,
        )


def msgs_of(bf):
    return [copy.deepcopy(m) for m in (bf.depth, bf.camera_info, bf.masks, bf.initial_poses)]


def with_stamp(msgs, stamp_ns):
    out = [copy.deepcopy(m) for m in msgs]
    for m in out:
        if m is not None:
            m.header.stamp = ns_to_stamp(ROSBAGS, stamp_ns)
    return out


def fast_pipeline(registry, **params):
    params.setdefault("evaluate_plausibility", False)
    return RefinePipeline(registry, RecordingRefiner(), PipelineParams(**params))


def test_icp_refines_a_demo_frame_and_keeps_order_and_header(registry, bag_frames):
    bf = bag_frames[0]
    frame = bag_frame_to_frame(bf)
    pipe = RefinePipeline(registry, make_backend("icp", registry), PipelineParams())
    res = pipe.process(*msgs_of(bf))
    assert res.ok, (res.reason, res.detail)
    np.testing.assert_array_equal(res.object_ids, frame.object_ids)
    refined = [i for i, f in enumerate(res.per_object_flags) if f == ""]
    assert refined, res.per_object_flags
    err_init = [add(frame.init_poses[i], frame.gt_poses[i], registry[int(frame.object_ids[i])].points) for i in refined]
    err_ref = [add(res.result.poses[i], frame.gt_poses[i], registry[int(frame.object_ids[i])].points) for i in refined]
    assert np.mean(err_ref) < np.mean(err_init)
    assert res.plausibility is not None and len(res.plausibility) == len(frame.object_ids)

    out = build_outputs(res, ROSBAGS)
    poses_msg = out[TOPIC_REFINED_POSES]
    assert stamp_to_ns(poses_msg.header.stamp) == stamp_to_ns(bf.initial_poses.header.stamp)
    assert poses_msg.header.frame_id == bf.initial_poses.header.frame_id
    np.testing.assert_allclose(pose_array_to_matrices(poses_msg), res.result.poses, atol=1e-9)
    diag = diagnostics_to_dicts(out[TOPIC_DIAGNOSTICS])
    assert [int(d["values"]["object_id"]) for d in diag[1:]] == frame.object_ids.tolist()
    assert [d["values"]["plausibility"] for d in diag[1:]] == [p.status for p in res.plausibility]
    markers = out[TOPIC_MARKERS].markers
    assert [m.id for m in markers[1:]] == frame.object_ids.tolist()
    assert all(len(m.points) <= 3 * 2000 for m in markers[1:])


def test_rclpy_messages_give_the_same_frame(registry, bag_frames):
    frame = bag_frame_to_frame(bag_frames[1])
    rclpy_msgs = frame_messages(RCLPY_TYPES, frame)
    pipe = fast_pipeline(registry)
    res = pipe.process(rclpy_msgs.depth, rclpy_msgs.camera_info, rclpy_msgs.masks, rclpy_msgs.initial_poses)
    assert res.ok, res.detail
    np.testing.assert_array_equal(res.frame.labels, frame.labels)
    np.testing.assert_allclose(res.frame.depth, frame.depth, atol=1e-6)
    np.testing.assert_allclose(res.frame.init_poses, frame.init_poses, atol=1e-9)
    out = build_outputs(res, RCLPY_TYPES)
    assert type(out[TOPIC_REFINED_POSES]).__module__.startswith("geometry_msgs")
    np.testing.assert_allclose(pose_array_to_matrices(out[TOPIC_REFINED_POSES]), res.result.poses, atol=1e-9)


# ------------------------------------------------------------------ rejections
def _depth(msgs, **over):
    for k, v in over.items():
        setattr(msgs[0], k, ROSBAGS.uint8_array(v) if k == "data" else v)
    return msgs


def _info_k(msgs, index, value):
    k = np.array(msgs[1].k, dtype=np.float64)
    k[index] = value
    msgs[1].k = k
    return msgs


def _drop_last_pose(msgs):
    msgs[3].poses = msgs[3].poses[:-1]
    return msgs


def _many_ids(msgs, n):
    from msg_bridge.images import image_to_labels

    labels = image_to_labels(msgs[2])
    labels[0, :n] = np.arange(100, 100 + n)
    msgs[2] = labels_to_image(ROSBAGS, labels, msgs[2].header)
    return msgs


def _unknown_id(msgs):
    from msg_bridge.images import image_to_labels

    labels = image_to_labels(msgs[2])
    labels[:5, :5] = 99
    msgs[2] = labels_to_image(ROSBAGS, labels, msgs[2].header)
    msgs[3].poses = list(msgs[3].poses) + [copy.deepcopy(msgs[3].poses[0])]
    return msgs


def _quat(msgs, w):
    msgs[3].poses[1].orientation.w = w
    return msgs


def _nan_position(msgs):
    msgs[3].poses[0].position.y = float("nan")
    return msgs


def _no_objects(msgs):
    from msg_bridge.images import image_to_labels

    msgs[2] = labels_to_image(ROSBAGS, np.zeros_like(image_to_labels(msgs[2])), msgs[2].header)
    msgs[3].poses = []
    return msgs


def _small_mask(msgs):
    from msg_bridge.images import image_to_labels

    msgs[2] = labels_to_image(ROSBAGS, image_to_labels(msgs[2])[:240, :320], msgs[2].header)
    return msgs


def _zero_quat(msgs):
    q = msgs[3].poses[1].orientation
    q.x = q.y = q.z = q.w = 0.0
    return msgs


def _none(i):
    def f(msgs):
        msgs[i] = None
        return msgs

    return f


CASES = [
    ("missing_depth", _none(0), "depth"),
    ("missing_camera_info", _none(1), "camera info"),
    ("missing_mask", _none(2), "mask"),
    ("missing_poses", _none(3), "initial_poses"),
    ("bad_encoding", lambda m: _depth(m, encoding="bgr8"), "'bgr8'"),
    ("bad_data_length", lambda m: _depth(m, data=bytes(100)), "100 bytes"),
    ("empty_image", lambda m: _depth(m, height=0, data=b""), "zero size"),
    ("too_many_pixels", lambda m: _depth(m, height=65537, width=65536, step=131072), "exceeds the limit"),
    ("size_mismatch", _small_mask, "mask is 320 x 240"),
    ("size_mismatch", lambda m: setattr(m[1], "height", 240) or m, "camera_info is 640 x 240"),
    ("bad_intrinsics", lambda m: _info_k(m, 0, 0.0), "fx=0"),
    ("bad_intrinsics", lambda m: _info_k(m, 2, 900.0), "principal point"),
    ("bad_intrinsics", lambda m: _info_k(m, 4, float("nan")), "non-finite"),
    ("pose_count_mismatch", _drop_last_pose, "but initial_poses has"),
    ("bad_intrinsics", lambda m: _info_k(m, 1, 1e308), "no skew"),
    ("bad_intrinsics", lambda m: _info_k(m, 8, 0.0), "no skew"),
    ("bad_intrinsics", lambda m: _info_k(_info_k(m, 0, 5e-324), 4, 5e-324), "focal lengths must be in"),
    ("frame_mismatch", lambda m: setattr(m[3].header, "frame_id", "base_link") or m, "'base_link'"),
    ("frame_mismatch", lambda m: setattr(m[1].header, "frame_id", "other_cam") or m, "camera_info frame_id"),
    ("too_many_objects", lambda m: _many_ids(m, 70), "ids), more than limits.max_objects 64"),
    ("bad_quaternion", lambda m: _quat(m, 2.0), "pose 1"),
    ("bad_quaternion", _zero_quat, "pose 1"),
    ("non_finite_pose", _nan_position, "pose 0"),
]


@pytest.mark.parametrize("reason,mangle,needle", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_bad_input_is_rejected_and_the_next_frame_refined(registry, bag_frames, reason, mangle, needle):
    pipe = fast_pipeline(registry)
    good = msgs_of(bag_frames[0])
    res = pipe.process(*mangle(msgs_of(bag_frames[0])))
    assert not res.ok and res.reason == reason, (res.reason, res.detail)
    assert isinstance(res.reason, RejectReason) and needle in res.detail, res.detail
    assert pipe.refiner.calls == []
    if res.header is not None:
        out = build_outputs(res, ROSBAGS)
        assert list(out) == [TOPIC_DIAGNOSTICS]
        node = diagnostics_to_dicts(out[TOPIC_DIAGNOSTICS])[0]
        assert node["level"] == ERROR and node["message"].startswith(reason)
    after = pipe.process(*good)
    assert after.ok, after.detail
    assert len(pipe.refiner.calls) == 1
    np.testing.assert_allclose(
        after.result.poses[:, 0, 3] - after.frame.init_poses[:, 0, 3], 0.001, atol=5e-7
    )  # 1e-7 pose grid
    assert pipe.stats.frames_in == 2 and pipe.stats.frames_ok == 1 and pipe.stats.rejected == {reason: 1}


def test_pose_count_mismatch_names_ids_and_counts(registry, bag_frames):
    bf = bag_frames[0]
    ids = bag_frame_to_frame(bf).object_ids.tolist()
    res = fast_pipeline(registry).process(*_drop_last_pose(msgs_of(bf)))
    assert res.detail == f"mask has {len(ids)} object ids {ids} but initial_poses has {len(ids) - 1} poses"


def test_stamp_out_of_order_then_recovers(registry, bag_frames):
    pipe = fast_pipeline(registry)
    msgs = msgs_of(bag_frames[0])
    s = stamp_to_ns(msgs[0].header.stamp)
    assert pipe.process(*with_stamp(msgs, s + 10**9)).ok
    res = pipe.process(*with_stamp(msgs, s))
    assert res.reason == "stamp_out_of_order" and str(s) in res.detail
    assert pipe.process(*with_stamp(msgs, s + 2 * 10**9)).ok
    pipe.reset()  # a looped bag: the node resets on the clock jump and takes old stamps again
    assert pipe.process(*with_stamp(msgs, s)).ok


def test_a_failing_backend_passes_the_objects_through_logged_and_flagged(registry, bag_frames, caplog):
    pipe = fast_pipeline(registry)
    pipe.refiner.fail = True
    res = pipe.process(*msgs_of(bag_frames[0]))
    assert res.ok, res.detail  # the frame is not lost: every object keeps its initial pose, flagged
    assert res.per_object_flags == [FLAG_BACKEND_FAILED] * len(res.object_ids)
    np.testing.assert_array_equal(res.result.poses, res.frame.init_poses)
    assert all("backend exploded" in n for n in res.result.notes)
    assert any("Traceback" in (r.exc_text or "") or r.exc_info for r in caplog.records)
    assert pipe.stats.passed_through[FLAG_BACKEND_FAILED] == len(res.object_ids)
    pipe.refiner.fail = False
    res = pipe.process(*msgs_of(bag_frames[1]))
    assert res.ok and all(f == "" for f in res.per_object_flags)


def test_one_object_the_backend_fails_on_does_not_cost_the_others(registry, bag_frames):
    """The backend returns garbage whenever one given id is in its frame: retried object by object, that
    object keeps its initial pose (flagged, with the backend's message), the others are refined together."""
    pipe = fast_pipeline(registry)
    victim = int(bag_frame_to_frame(bag_frames[0]).object_ids[1])

    class GarbageOnOne(RecordingRefiner):
        def refine(self, frame, registry):
            r = super().refine(frame, registry)
            if victim in frame.object_ids:
                r.poses[list(frame.object_ids).index(victim), 0, 0] = np.nan
            return r

    pipe.refiner = GarbageOnOne()
    res = pipe.process(*msgs_of(bag_frames[0]))
    assert res.ok, res.detail
    i = list(res.object_ids).index(victim)
    assert res.per_object_flags[i] == FLAG_BACKEND_FAILED and "finite" in res.result.notes[i]
    np.testing.assert_array_equal(res.result.poses[i], res.frame.init_poses[i])
    others = [j for j in range(len(res.object_ids)) if j != i]
    assert all(res.per_object_flags[j] == "" for j in others)
    assert not np.allclose(res.result.poses[others], res.frame.init_poses[others])  # refined (moved 1 mm)
    assert pipe.refiner.calls[-1].object_ids.tolist() == res.object_ids[others].tolist()  # together again


def test_an_unknown_id_is_passed_through_and_the_known_objects_refined(registry, bag_frames):
    pipe = RefinePipeline(registry, RecordingRefiner(), PipelineParams())  # with plausibility and markers
    res = pipe.process(*_unknown_id(msgs_of(bag_frames[0])))
    assert res.ok, res.detail
    assert res.object_ids[-1] == 99 and res.per_object_flags[-1] == FLAG_UNKNOWN_ID
    assert res.result.notes[-1] == "id 99 is not in the object registry"
    np.testing.assert_array_equal(res.result.poses[-1], res.frame.init_poses[-1])
    assert all(f == "" for f in res.per_object_flags[:-1])
    assert 99 not in pipe.refiner.calls[0].object_ids
    assert res.plausibility[-1].status == "unknown" and len(res.plausibility) == len(res.object_ids)
    out = build_outputs(res, ROSBAGS)
    diag = diagnostics_to_dicts(out[TOPIC_DIAGNOSTICS])
    assert diag[-1]["values"]["object_id"] == "99" and diag[-1]["values"]["refined"] == "false"
    assert [m.id for m in out[TOPIC_MARKERS].markers[1:]] == res.object_ids[:-1].tolist()  # no model to draw
    assert pipe.stats.passed_through[FLAG_UNKNOWN_ID] == 1
    assert diag[0]["values"]["passed_through.unknown_id"] == "1"


def test_poses_in_the_wrong_order_warn_init_outside_mask(registry, bag_frames):
    msgs = msgs_of(bag_frames[0])
    pipe = fast_pipeline(registry)
    res = pipe.process(*msgs)
    fine = res.frame_result.init_in_mask
    assert np.all(fine > 0.2), fine  # the demo's inits lie on their objects (0.28 for the most occluded one)
    diag = diagnostics_to_dicts(build_outputs(res, ROSBAGS)[TOPIC_DIAGNOSTICS])
    assert all(d["values"]["warnings"] == "" for d in diag[1:])
    swapped = with_stamp(msgs, stamp_to_ns(msgs[0].header.stamp) + 10**8)
    poses = list(swapped[3].poses)
    swapped[3].poses = poses[1:] + poses[:1]  # every pose given to another object
    res = pipe.process(*swapped)
    assert res.ok
    frac = res.frame_result.init_in_mask
    diag = diagnostics_to_dicts(build_outputs(res, ROSBAGS)[TOPIC_DIAGNOSTICS])
    flagged = [d["values"]["warnings"] == "init_outside_mask" for d in diag[1:]]
    assert flagged == [f < 0.1 for f in frac] and sum(flagged) >= len(frac) - 1, frac
    assert pipe.stats.warnings["init_outside_mask"] == sum(flagged)


def test_distortion_is_counted_and_warned_once(registry, bag_frames, caplog):
    pipe = fast_pipeline(registry)
    for k in range(2):
        msgs = with_stamp(msgs_of(bag_frames[0]), stamp_to_ns(bag_frames[0].depth.header.stamp) + k)
        msgs[1].d = np.array([0.1, -0.02, 0.0, 0.0, 0.0])
        assert pipe.process(*msgs).ok
    assert pipe.stats.warnings["distortion_ignored"] == 2
    assert sum("non-zero distortion" in r.getMessage() for r in caplog.records) == 1


def test_a_huge_label_image_gives_a_bounded_rejection(registry, bag_frames):
    """A 32SC1 mask of a million distinct labels: rejected too_many_objects with a detail of bounded size,
    and the /diagnostics message stays small."""
    from msg_bridge.images import image_to_labels

    msgs = msgs_of(bag_frames[0])
    labels = np.arange(1, image_to_labels(msgs[2]).size + 1, dtype=np.int32).reshape(image_to_labels(msgs[2]).shape)
    msgs[2] = labels_to_image(ROSBAGS, labels, msgs[2].header, encoding="32SC1")
    pipe = fast_pipeline(registry)
    res = pipe.process(*msgs)
    assert res.reason == "too_many_objects" and len(res.detail) < 300, res.detail
    diag = build_outputs(res, ROSBAGS)[TOPIC_DIAGNOSTICS]
    assert len(ROSBAGS.typestore.serialize_cdr(diag, diag.__msgtype__)) < 2000


def test_tiny_mask_object_is_passed_through_not_rejected(registry, bag_frames):
    from msg_bridge.images import image_to_labels

    msgs = msgs_of(bag_frames[0])
    labels = image_to_labels(msgs[2])
    ids = np.unique(labels)[1:]
    victim = int(ids[0])
    v, u = np.nonzero(labels == victim)
    labels[v[10:], u[10:]] = 0  # keep 10 pixels of the first object
    msgs[2] = labels_to_image(ROSBAGS, labels, msgs[2].header)
    pipe = fast_pipeline(registry, min_mask_pixels=50)
    res = pipe.process(*msgs)
    assert res.ok, res.detail
    assert res.per_object_flags == [FLAG_TINY_MASK] + [""] * (len(ids) - 1)
    np.testing.assert_array_equal(res.result.poses[0], res.frame.init_poses[0])
    assert not res.result.refined_mask[0] and res.result.refined_mask[1:].all()
    assert pipe.refiner.calls[0].object_ids.tolist() == ids[1:].tolist()
    diag = diagnostics_to_dicts(build_outputs(res, ROSBAGS)[TOPIC_DIAGNOSTICS])
    assert diag[1]["values"]["refined"] == "false" and "min_mask_pixels 50" in diag[1]["values"]["note"]
    assert pipe.stats.objects_passed_through == 1


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    field=st.sampled_from(["height", "width", "step", "is_bigendian", "encoding", "data"]),
    which=st.integers(0, 2),
    value=st.one_of(st.integers(0, 2**20), st.sampled_from(["", "32FC1", "mono8", "rgb8", "16UC1"])),
)
def test_fuzzed_images_never_raise(registry, bag_frames, field, which, value):
    pipe = fast_pipeline(registry)
    msgs = msgs_of(bag_frames[1])
    target = msgs[2 if which == 2 else 0]
    if field == "encoding":
        target.encoding = str(value)
    elif field == "data":
        target.data = ROSBAGS.uint8_array(bytes(int(value) % 5000 if isinstance(value, int) else 3))
    elif isinstance(value, int):
        setattr(target, field, value if field != "is_bigendian" else value % 2)
    res = pipe.process(*msgs)
    assert res.ok or isinstance(res.reason, RejectReason)
    assert pipe.process(*msgs_of(bag_frames[1])).ok


def test_params_validation_and_params_file(tmp_path, registry):
    from spore_ros.params import tool_params

    with pytest.raises(ValueError, match="marker_mode"):
        PipelineParams(marker_mode="fancy")
    with pytest.raises(ValueError, match="min_mask_pixels"):
        PipelineParams(min_mask_pixels=-1)
    with pytest.raises(ValueError, match="unknown pipeline parameter"):
        PipelineParams.from_dict({"min_mask_pixel": 3})
    path = tmp_path / "p.yaml"
    path.write_text(
        "/**:\n  ros__parameters:\n    refiner: {backend: init}\n    limits: {min_mask_pixels: 7}\n"
        "    outputs: {marker_mode: none, plane: false}\n"
    )
    p = tool_params(path)
    assert p.min_mask_pixels == 7 and p.marker_mode == "none" and not p.publish_plane
    assert p.backend == "init"
    pipe = make_pipeline(p, "n", registry=registry)
    assert (pipe.params.min_mask_pixels, pipe.params.marker_mode, pipe.params.publish_plane) == (7, "none", False)


@pytest.mark.parametrize(
    "body, named",
    [
        ("outputs: {markers: false}", "outputs.markers"),  # a key the node does not have (was: silently mapped)
        ("limits: {slop_s: 0.1}", "limits.slop_s"),  # a known last segment under the wrong section
        ("refiner: {iterations: 5}", "refiner.iterations"),  # never a node parameter
        ("sync: {slop_s: fast}", "sync.slop_s"),  # wrong type
    ],
)
def test_params_file_with_an_unknown_or_bad_key_is_an_error_naming_it(tmp_path, body, named):
    from spore_ros.params import tool_params

    path = tmp_path / "p.yaml"
    path.write_text(f"/**:\n  ros__parameters:\n    {body}\n")
    with pytest.raises(ValueError, match=named.replace(".", r"\.")):
        tool_params(path)


def test_make_backend(registry):
    assert make_backend("init", registry).name == "init"
    assert make_backend("icp", registry, weights=None, device="cpu").name == "icp"
    with pytest.raises(BackendError, match="unknown backend 'magic'; expected one of 'spore_icp', 'spore'"):
        make_backend("magic", registry)


def test_make_backend_spore_icp_is_the_policy_with_its_icp_polish(registry):
    spore, polished = make_backend("spore", registry), make_backend("spore_icp", registry)
    assert (spore.name, spore.params.polish_icp) == ("spore", False)
    assert (polished.name, polished.params.polish_icp) == ("spore_icp", True)


def test_tool_params_explicit_arguments_win_over_the_params_file(tmp_path):
    from spore_core.refine.backends import SporeSettings
    from spore_ros.params import tool_params
    from spore_ros.pipeline import backend_settings

    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters:\n    refiner:\n      backend: spore_icp\n      weights: w.safetensors\n")
    from_file = tool_params(f, None, None)
    assert (from_file.backend, from_file.device) == ("spore_icp", "cpu")
    settings = backend_settings(from_file)
    assert isinstance(settings, SporeSettings) and settings.weights == "w.safetensors"  # the node's weights
    assert settings.refine.polish_icp  # spore_icp's section of config/backends.yaml
    explicit = tool_params(f, "icp", "cpu")
    assert explicit.backend == "icp" and not isinstance(backend_settings(explicit), SporeSettings)
    assert tool_params(None, None, None).backend == "spore_icp"  # the node's default


@pytest.mark.parametrize("name", BACKEND_NAMES)
def test_every_backend_publishes_every_output_topic_of_the_contract(registry, bag_frames, name):
    """The node's default parameters (markers and plane on) on a demo frame with a table: each backend's
    outputs are exactly the contract's topics, each of its type, stamped with the input header, and the plane
    marker is the plane the plausibility was judged against (the learned backends once lost it: their result
    type had no plane, so 'plane' was never published). rosbags types also build the optional outputs
    (refined_detections: vision_msgs is defined for rosbags)."""
    from msg_bridge.contract import OPTIONAL_OUTPUTS, OUTPUTS, TOPIC_PLANE, TOPIC_TF
    from spore_ros.params import tool_params

    pipe = make_pipeline(tool_params(None, name), "spore_refiner", registry=registry)
    bf = bag_frames[0]
    res = pipe.process(*msgs_of(bf))
    assert res.ok, (res.reason, res.detail)
    assert res.plane is not None and res.result.plane is not None
    assert res.plausibility is not None and len(res.plausibility) == len(res.object_ids)
    out = build_outputs(res, ROSBAGS)
    expected = {**OUTPUTS, **OPTIONAL_OUTPUTS}
    if "" not in res.per_object_flags:  # /tf carries the refined objects only ('init' refines none)
        expected.pop(TOPIC_TF)
    assert set(out) == set(expected)
    for topic, msg in out.items():
        assert msg.__msgtype__ == expected[topic], topic
        header = msg.header if hasattr(msg, "header") else getattr(msg, "markers", None) or msg.transforms
        header = header if hasattr(header, "stamp") else header[0].header
        assert stamp_to_ns(header.stamp) == stamp_to_ns(bf.initial_poses.header.stamp), topic
        assert header.frame_id == bf.initial_poses.header.frame_id, topic
    centre = out[TOPIC_PLANE].pose.position  # the marker lies on the plane the objects were judged against
    n, d = res.plane[:3] / np.linalg.norm(res.plane[:3]), res.plane[3] / np.linalg.norm(res.plane[:3])
    assert abs(n @ [centre.x, centre.y, centre.z] + d) < 1e-6
    values = {kv.key: kv.value for kv in out[TOPIC_DIAGNOSTICS].status[0].values}
    assert values["backend"] == name
    if name != "init":  # every refining backend's plausibility time is reported, wherever it was computed
        assert float(values["ms_plausibility"]) > 0.0


def test_a_late_detection_reinitialises_and_a_broken_one_is_counted_without_costing_the_frame(registry, bag_frames):
    """Tracking on: the late mask + poses of an earlier frame, given with a depth-only frame, are refined on that
    earlier frame's depth with their own mask, and re-initialise the ids they name; one whose pose count does not
    match its mask is counted as a warning and the frame is tracked all the same."""
    from spore_core.tracking.state import TrackingParams

    pipe = fast_pipeline(registry, tracking=TrackingParams())
    msgs = msgs_of(bag_frames[0])
    n = len(msgs[3].poses)
    assert pipe.process(*with_stamp(msgs, 1_000_000_000)).ok
    depth_only = with_stamp(msgs, 1_066_666_667)[:2] + [None, None]
    res = pipe.process(*depth_only, *_drop_last_pose(with_stamp(msgs, 1_033_333_333))[2:])
    assert res.ok and set(res.track_states) <= {"tracking", "lost"}
    assert pipe.stats.warnings["late_detection_pose_count_mismatch"] == 1
    calls = len(pipe.refiner.calls)
    res = pipe.process(*with_stamp(msgs, 1_133_333_334)[:2], None, None, *with_stamp(msgs, 1_066_666_667)[2:])
    assert res.ok and res.track_states == ["reinitialised"] * n and pipe.stage.tracker.late_reinits == n
    late, now = pipe.refiner.calls[calls:]  # the late detection on its own frame, then this frame
    assert (late.stamp_ns, now.stamp_ns) == (1_066_666_667, 1_133_333_334)
    np.testing.assert_array_equal(late.labels, image_to_labels(msgs[2]))
    np.testing.assert_allclose(late.init_poses, pose_array_to_matrices(msgs[3]))


def test_a_late_detection_of_the_wrong_size_is_refused_and_one_with_a_rejected_frame_is_still_used(
    registry, bag_frames
):
    """A late mask not the size of its frame's depth image is refused as an on-time frame's ``size_mismatch``
    would be (counted, nothing re-initialised); a late detection handed over with a frame that is itself rejected
    is not lost with it: the tracker takes it against the newest frame kept; with no frame kept it is counted."""
    from spore_core.tracking.state import TrackingParams

    pipe = fast_pipeline(registry, tracking=TrackingParams())
    msgs = msgs_of(bag_frames[0])
    n = len(msgs[3].poses)
    late = with_stamp(msgs, 1_000_000_000)[2:]
    assert not pipe.process(*_depth(with_stamp(msgs, 1_033_333_333)[:2], encoding="rgb8"), None, None, *late).ok
    assert pipe.stats.warnings["late_detection_frame_rejected"] == 1 and pipe.stage.tracker.late_reinits == 0
    assert pipe.process(*with_stamp(msgs, 1_066_666_667)).ok  # kept, and tracked from here
    small = with_stamp(msgs, 1_100_000_000)[2:]  # a detector that ran at half the resolution: every id in it
    small[0] = labels_to_image(ROSBAGS, image_to_labels(small[0])[::2, ::2], small[0].header)
    res = pipe.process(*with_stamp(msgs, 1_100_000_000)[:2], None, None, *small)
    assert res.ok and pipe.stats.warnings["late_detection_size_mismatch"] == 1 and pipe.stage.tracker.late_reinits == 0
    assert "reinitialised" not in res.track_states
    bad_depth = _depth(with_stamp(msgs, 1_133_333_334)[:2], encoding="rgb8")
    assert not pipe.process(*bad_depth, None, None, *with_stamp(msgs, 1_100_000_000)[2:]).ok
    assert pipe.stats.warnings["late_detection_frame_rejected"] == 1  # taken, not counted
    res = pipe.process(*with_stamp(msgs, 1_166_666_667)[:2], None, None)
    assert res.ok and res.track_states == ["reinitialised"] * n and pipe.stage.tracker.late_reinits == n
    assert pipe.stage.late_unrefined == 0  # each of them found its own frame
    res = pipe.process(*with_stamp(msgs, 1_200_000_000)[:2], None, None, *with_stamp(msgs, 1_000)[2:])
    assert res.ok and pipe.stage.late_unrefined == 1  # its frame is long gone: handed over as it came, and counted
    values = {kv.key: kv.value for kv in build_outputs(res, ROSBAGS)[TOPIC_DIAGNOSTICS].status[0].values}
    assert values["track.late_unrefined"] == "1"


def test_an_unjudged_object_is_unknown_and_no_obstacle_of_the_others(registry, bag_frames):
    """refine_frame(unjudged=...): tracking's lost objects (poses nothing observes) get "unknown" records and
    change no other object's record, as if they were not in the frame; judged, the same object put into its
    neighbour makes that neighbour intersect. One with its mask (given to the backend) is judged as any other."""
    from spore_core.refine.frame_refine import refine_frame

    frame = bag_frame_to_frame(bag_frames[0])
    statuses = lambda fr: [p.status for p in fr.result.plausibility]  # noqa: E731
    init = make_backend("init", registry)
    everyone = np.ones(len(frame.object_ids), dtype=bool)
    assert statuses(refine_frame(frame, init, registry, unjudged=everyone)) == statuses(
        refine_frame(frame, init, registry)
    )
    size = [registry[int(i)].diameter for i in frame.object_ids]
    ghost, target = int(np.argmax(size)), int(np.argmin(size))  # the largest, without a mask, put over the smallest
    labels = np.where(frame.labels == frame.object_ids[ghost], 0, frame.labels)
    poses = frame.init_poses.copy()
    poses[ghost] = poses[target]
    frame = replace(frame, labels=labels, init_poses=poses)
    mask = np.arange(len(frame.object_ids)) == ghost
    left_out = refine_frame(frame, init, registry, unjudged=mask).result.plausibility
    without = refine_frame(frame.subset(~mask), init, registry).result.plausibility
    judged = refine_frame(frame, init, registry).result.plausibility
    assert left_out[ghost].status == "unknown"
    assert left_out[:ghost] + left_out[ghost + 1 :] == without  # every record, counts and margins included
    assert judged[ghost].status == "intersecting" and judged[target] != left_out[target]  # it touches the target
