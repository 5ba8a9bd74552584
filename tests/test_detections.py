"""``refined_detections`` (vision_msgs/Detection3DArray): built from the vision_msgs 4.1 definitions for rosbags,
carried by replay bags with a ``ros2msg`` schema that ``mcap_ros2`` decodes, equal to what the other outputs say
(ids, names, poses, scores, header), with the mesh bounding box around the posed mesh; absent, without an error,
where the types cannot be built (rclpy without vision_msgs, a store with another vision_msgs)."""

from __future__ import annotations

import copy
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from msg_bridge import contract
from msg_bridge.detections import DETECTION3D_ARRAY, available, detections_message
from msg_bridge.diagnostics import diagnostics_to_dicts
from msg_bridge.headers import make_header
from msg_bridge.poses import pose_array_to_matrices, pose_to_matrix
from msg_bridge.types import RCLPY_TYPES, MsgTypes, rosbags_types
from msg_bridge.vision_msgs_defs import MSG_DEFINITIONS, register, registered
from spore_core.refiner_api import RefineResult
from spore_ros.pipeline import PipelineParams, RefinePipeline, build_outputs
from spore_ros.tools.bag_io import OUTPUT_TOPICS, bag_frame_to_frame, read_frames
from spore_ros.tools.cli import main

DEMO_BAG = Path(__file__).resolve().parents[1] / "bags" / "demo.mcap"
ROSBAGS = rosbags_types()
TOPIC = contract.bag_topic(contract.TOPIC_DETECTIONS)


@pytest.fixture(scope="module")
def replayed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("detections") / "replayed.mcap"
    assert main(["replay", str(DEMO_BAG), "--out", str(out), "--backend", "init"]) == 0
    return out


def _fresh_store() -> Any:
    """A Jazzy store of our own (not the cached one the writer used) with the vision_msgs definitions."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    assert register(store) and registered(store)
    return store


def _decode(path: Path) -> tuple[dict[str, list[tuple[Any, Any]]], dict[str, str]]:
    """topic -> [(mcap_ros2 message, rosbags message)], and schema name -> (encoding, text)."""
    store, out = _fresh_store(), {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((decoded, store.deserialize_cdr(message.data, schema.name)))
        schemas = {s.name: (s.encoding, s.data.decode()) for s in reader.get_summary().schemas.values()}
    return out, schemas


def _xyz(v: Any) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=np.float64)


def _check_detection(det: Any, obj_id: int, T_ref: np.ndarray, header: Any, registry: Any, score: float) -> None:
    """One Detection3D against the object it stands for."""
    assert det.id == str(obj_id)
    assert (det.header.stamp.sec, det.header.stamp.nanosec, det.header.frame_id) == (
        header.stamp.sec,
        header.stamp.nanosec,
        header.frame_id,
    )
    (res,) = det.results
    assert res.hypothesis.class_id == registry[obj_id].name
    assert res.hypothesis.score == score
    T = pose_to_matrix(res.pose.pose)
    np.testing.assert_allclose(T, T_ref, atol=1e-12)
    assert np.all(np.asarray(res.pose.covariance, dtype=np.float64) == 0.0) and len(res.pose.covariance) == 36
    v = np.asarray(registry[obj_id].mesh.vertices, dtype=np.float64)
    size = _xyz(det.bbox.size)
    np.testing.assert_allclose(size, v.max(axis=0) - v.min(axis=0), atol=1e-12)  # the mesh extents
    T_box = pose_to_matrix(det.bbox.center)
    np.testing.assert_allclose(T_box[:3, :3], T[:3, :3], atol=1e-9)  # axis-aligned in the object frame
    # the whole posed mesh lies in the box, and touches each of its six faces: the box is the mesh's own
    p_cam = v @ T[:3, :3].T + T[:3, 3]
    p_box = (p_cam - T_box[:3, 3]) @ T_box[:3, :3]
    assert np.all(np.abs(p_box) <= size / 2 + 1e-9), obj_id
    np.testing.assert_allclose(p_box.max(axis=0), size / 2, atol=1e-9)
    np.testing.assert_allclose(p_box.min(axis=0), -size / 2, atol=1e-9)


def test_replay_bag_carries_detections_that_both_decoders_read(replayed: Path, registry: Any) -> None:
    decoded, schemas = _decode(replayed)
    encoding, text = schemas[DETECTION3D_ARRAY]
    assert encoding == "ros2msg"
    for needed in (
        "vision_msgs/Detection3D[] detections",
        "MSG: vision_msgs/Detection3D",
        "string id",
        "MSG: vision_msgs/ObjectHypothesisWithPose",
        "geometry_msgs/PoseWithCovariance pose",
        "MSG: vision_msgs/BoundingBox3D",
        "geometry_msgs/Vector3 size",
        "builtin_interfaces/Time stamp",
    ):
        assert needed in text, needed
    refined = decoded[OUTPUT_TOPICS[contract.TOPIC_REFINED_POSES]]
    dets = decoded[TOPIC]
    assert len(dets) == len(refined) == len(decoded["/depth"]) >= 2  # every refined frame of the demo bag
    frames = [bag_frame_to_frame(bf) for bf in read_frames(replayed)]
    diags = decoded[OUTPUT_TOPICS[contract.TOPIC_DIAGNOSTICS]]
    for frame, (inp, _), (poses, _), (mine, theirs), (diag, _) in zip(
        frames, decoded["/initial_poses"], refined, dets, diags
    ):
        T_ref = pose_array_to_matrices(poses)
        assert len(mine.detections) == len(theirs.detections) == len(frame.object_ids) == len(T_ref)
        scores = {
            int(d["values"]["object_id"]): d["values"]["score"]
            for d in diagnostics_to_dicts(diag)
            if d["name"] != contract.NODE_NAME
        }
        for msg in (mine, theirs):  # mcap_ros2 (the schema text) and rosbags (our definitions) alike
            assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (
                inp.header.stamp.sec,
                inp.header.stamp.nanosec,
                inp.header.frame_id,
            )
            for det, obj_id, T in zip(msg.detections, frame.object_ids, T_ref):
                expected = float(scores[int(obj_id)]) if scores[int(obj_id)] not in ("", None) else 0.0
                _check_detection(det, int(obj_id), T, inp.header, registry, expected)


class ScoringRefiner:
    """Moves every pose 2 mm along z; scores 0.25, 0.5, ... with the second object unscored (NaN)."""

    name = "scoring"

    def refine(self, frame, registry):
        poses = np.array(frame.init_poses, copy=True)
        poses[:, 2, 3] += 0.002
        m = len(frame.object_ids)
        scores = 0.25 * np.arange(1, m + 1, dtype=np.float64)
        scores[1] = np.nan
        return RefineResult(
            poses=poses,
            chosen_iteration=np.zeros(m, int),
            scores=np.minimum(scores, 1.0),
            refined_mask=np.ones(m, bool),
            notes=[""] * m,
        )


def _process(registry: Any, bf: Any, **params: Any) -> Any:
    params.setdefault("evaluate_plausibility", False)
    pipe = RefinePipeline(registry, ScoringRefiner(), PipelineParams(**params))
    res = pipe.process(*[copy.deepcopy(m) for m in (bf.depth, bf.camera_info, bf.masks, bf.initial_poses)])
    assert res.ok, (res.reason, res.detail)
    return res


def _off_centre(registry: Any, ids: Any) -> Any:
    """The models of ``ids`` with their meshes moved off the object origin (the YCB-V stand-ins are centred, so
    a box centre that forgot the pose's rotation would go unnoticed with them)."""
    from spore_core.objects.registry import ObjectRegistry, make_object_model

    out = ObjectRegistry()
    for k, i in enumerate(int(i) for i in ids):
        mesh = registry[i].mesh.copy()
        mesh.apply_translation([0.03, -0.02 * k, 0.01])
        out.add(make_object_model(i, registry[i].name, mesh, n_points=256))
    return out


def test_scores_and_boxes_of_off_centre_meshes(registry: Any, bag_frames: list) -> None:
    bf = bag_frames[0]
    registry = _off_centre(registry, bag_frame_to_frame(bf).object_ids)
    res = _process(registry, bf)
    out = build_outputs(res, ROSBAGS)
    msg = out[contract.TOPIC_DETECTIONS]
    assert msg.__msgtype__ == contract.OPTIONAL_OUTPUTS[contract.TOPIC_DETECTIONS]
    T = pose_array_to_matrices(out[contract.TOPIC_REFINED_POSES])
    want = np.minimum(0.25 * np.arange(1, len(T) + 1), 1.0)
    want[1] = 0.0
    for det, obj_id, T_i, s in zip(msg.detections, res.object_ids, T, want):
        _check_detection(det, int(obj_id), T_i, bf.initial_poses.header, registry, float(s))


def test_unknown_id_gets_its_number_and_a_box_of_no_size_at_the_pose() -> None:
    T = np.eye(4)[None].repeat(2, axis=0)
    T[1, :3, 3] = [0.1, -0.2, 0.8]
    header = make_header(ROSBAGS, 5_000_000_123, "cam")
    msg = detections_message(
        ROSBAGS,
        header,
        [2, 99],
        ["002_master_chef_can", "99"],
        T,
        None,
        np.array([[0.0, 0.0, 0.01], [0.0, 0.0, 0.0]]),
        np.array([[0.1, 0.1, 0.14], [0, 0, 0]]),
    )
    a, b = msg.detections
    assert (a.id, a.results[0].hypothesis.class_id, b.id, b.results[0].hypothesis.class_id) == (
        "2",
        "002_master_chef_can",
        "99",
        "99",
    )
    assert a.results[0].hypothesis.score == b.results[0].hypothesis.score == 0.0  # no scores: 0.0
    np.testing.assert_allclose(_xyz(a.bbox.center.position), [0.0, 0.0, 0.01])  # the pose composed with it
    np.testing.assert_allclose(_xyz(b.bbox.size), 0.0)
    np.testing.assert_allclose(pose_to_matrix(b.bbox.center), T[1])
    assert msg.header.frame_id == "cam" and msg.header.stamp.nanosec == 123
    data = ROSBAGS.typestore.serialize_cdr(msg, DETECTION3D_ARRAY)  # and it serialises
    assert ROSBAGS.typestore.deserialize_cdr(data, DETECTION3D_ARRAY).detections[1].id == "99"
    with pytest.raises(ValueError, match="bbox_size"):
        detections_message(ROSBAGS, header, [2], ["x"], T[:1], None, np.zeros((1, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="names"):
        detections_message(ROSBAGS, header, [2, 3], ["x"], T, None, np.zeros((2, 3)), np.zeros((2, 3)))
    empty = detections_message(ROSBAGS, header, [], [], np.zeros((0, 4, 4)), None, np.zeros((0, 3)), np.zeros((0, 3)))
    assert list(empty.detections) == []


def test_unknown_id_in_a_frame_is_published_with_its_number(registry: Any, bag_frames: list) -> None:
    from spore_core.objects.registry import ObjectRegistry

    bf = bag_frames[0]
    ids = bag_frame_to_frame(bf).object_ids
    partial = ObjectRegistry({int(i): registry[int(i)] for i in ids[1:]})  # the first id unknown
    res = _process(partial, bf)
    msg = build_outputs(res, ROSBAGS)[contract.TOPIC_DETECTIONS]
    first = msg.detections[0]
    assert (first.id, first.results[0].hypothesis.class_id) == (str(ids[0]), str(ids[0]))
    assert _xyz(first.bbox.size).tolist() == [0.0, 0.0, 0.0]
    assert [d.results[0].hypothesis.class_id for d in msg.detections[1:]] == [registry[int(i)].name for i in ids[1:]]


def test_rclpy_without_vision_msgs_has_no_detections_topic(registry: Any, bag_frames: list, monkeypatch) -> None:
    """rclpy where vision_msgs does not import (a ROS install without ros-jazzy-vision-msgs, a venv whose message
    build did not run): the outputs lack the detections topic only."""
    for name in ("vision_msgs", "vision_msgs.msg"):
        monkeypatch.setitem(sys.modules, name, None)  # importing it raises ImportError, as where it is missing
    rclpy_types = MsgTypes("rclpy")  # a fresh source: RCLPY_TYPES may hold the class already
    assert not available(rclpy_types)
    assert available(ROSBAGS)
    res = _process(registry, bag_frames[0])
    out = build_outputs(res, rclpy_types)  # no exception, no detections; the rest as for rosbags
    with_detections = set(build_outputs(res, ROSBAGS))
    assert contract.TOPIC_DETECTIONS in with_detections and contract.TOPIC_REFINED_POSES in out
    assert set(out) == with_detections - {contract.TOPIC_DETECTIONS}


def test_rclpy_builds_the_detections_with_the_venv_vision_msgs(registry: Any, bag_frames: list) -> None:
    """make install builds vision_msgs into the venv: rclpy outputs carry the detections, one per object."""
    out = build_outputs(_process(registry, bag_frames[0]), RCLPY_TYPES)
    msg = out[contract.TOPIC_DETECTIONS]
    assert type(msg).__module__.startswith("vision_msgs.msg")
    assert len(msg.detections) == len(out[contract.TOPIC_REFINED_POSES].poses) > 0
    assert msg.header == out[contract.TOPIC_REFINED_POSES].header


def test_a_store_with_another_vision_msgs_keeps_it_and_builds_no_detections(registry: Any, bag_frames: list) -> None:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)  # vision_msgs 3.x: ObjectHypothesis had ``string id``, no class_id
    store.register(get_types_from_msg("string id\nfloat64 score\n", "vision_msgs/msg/ObjectHypothesis"))
    types = rosbags_types(store)
    assert not registered(store) and not available(types)
    assert [n for n, _ in store.fielddefs["vision_msgs/msg/ObjectHypothesis"][1]] == ["id", "score"]
    res = _process(registry, bag_frames[0])
    out = build_outputs(res, types)
    assert set(out) == set(build_outputs(res, ROSBAGS)) - {contract.TOPIC_DETECTIONS}
    assert not available(MsgTypes("rosbags", get_typestore(Stores.EMPTY)))  # no std_msgs / geometry_msgs
    assert set(MSG_DEFINITIONS) <= set(ROSBAGS.typestore.types)
